// x = M^-1 rhs for symmetric positive definite M (B, N, N) and rhs (B, N), by Cholesky, written
// by hand for the replay (rnnctl.sim.solve, issue 18): the recurrence of rnnctl.ops'
// _cholesky_solve_unrolled (the plant's solve as torch.compile traces it, Eq. 11), in the same
// order of operations, W rollouts in the lanes of one vector (GCC's vector extension):
//
//   L_jj = sqrt(M_jj - sum_k<j L_jk^2),  L_ij = (M_ij - sum_k<j L_ik L_jk) / L_jj  (i > j)
//   y_i = (rhs_i - sum_k<i L_ik y_k) / L_ii,  x_i = (y_i - sum_k>i L_ki x_k) / L_ii
//
// A non-positive pivot gives sqrt(< 0) = NaN or a division by zero, so the rollout's row
// becomes non-finite (its divergence check catches it), as the traced form's does.
//
// Why by hand: unrolled, the two solves a step were about two fifths of the biped's traced
// graph (212 of its 551 ops; the Panda's 302), and so of its cold compile; inductor ran them one
// rollout at a time. Built per dtype, batch and size (rnnctl.sim.solve.library) with RNNCTL_T,
// RNNCTL_B and RNNCTL_N defined. Arrays are contiguous: M (B, N, N) (its lower triangle is
// read), rhs (B, N), out x (B, N).
#include <cmath>

#ifndef RNNCTL_T
#error "build with -DRNNCTL_T=double (or float) -DRNNCTL_B=... -DRNNCTL_N=..."
#endif

namespace {

using T = RNNCTL_T;
constexpr int B = RNNCTL_B, N = RNNCTL_N;
constexpr int VB = 32;  // bytes a vector (AVX2; GCC splits or widens it for other ISAs)
constexpr int W = VB / static_cast<int>(sizeof(T));  // rollouts a vector
typedef T vec __attribute__((vector_size(VB)));

inline vec root(vec v) {
  vec r;
  for (int w = 0; w < W; ++w) r[w] = std::sqrt(v[w]);
  return r;
}

inline void rollouts(const T* M, const T* rhs, T* x, int b0) {
  vec L[N][N], y[N], xv[N], r[N];
  for (int w = 0; w < W; ++w) {
    const int b = b0 + w < B ? b0 + w : B - 1;  // (lanes past the batch repeat its last rollout)
    for (int i = 0; i < N; ++i) {
      for (int j = 0; j <= i; ++j) L[i][j][w] = M[(b * N + i) * N + j];
      r[i][w] = rhs[b * N + i];
    }
  }
  for (int j = 0; j < N; ++j) {  // (in place: L[i][j] holds M_ij until it is computed)
    vec acc = L[j][j];
    for (int k = 0; k < j; ++k) acc = acc - L[j][k] * L[j][k];
    L[j][j] = root(acc);
    for (int i = j + 1; i < N; ++i) {
      vec a = L[i][j];
      for (int k = 0; k < j; ++k) a = a - L[i][k] * L[j][k];
      L[i][j] = a / L[j][j];
    }
  }
  for (int i = 0; i < N; ++i) {
    vec acc = r[i];
    for (int k = 0; k < i; ++k) acc = acc - L[i][k] * y[k];
    y[i] = acc / L[i][i];
  }
  for (int i = N - 1; i >= 0; --i) {
    vec acc = y[i];
    for (int k = i + 1; k < N; ++k) acc = acc - L[k][i] * xv[k];
    xv[i] = acc / L[i][i];
  }
  const int valid = B - b0 < W ? B - b0 : W;
  for (int w = 0; w < valid; ++w)
    for (int i = 0; i < N; ++i) x[(b0 + w) * N + i] = xv[i][w];
}

}  // namespace

extern "C" void kernel(const T* M, const T* rhs, T* x) {
  for (int b0 = 0; b0 < B; b0 += W) rollouts(M, rhs, x, b0);
}
