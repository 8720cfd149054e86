// The sensitivity recursion's costliest loop nests (Eq. 20; rnnctl.control.compensator's
// _recurrent_columns and _sensitivity_fused), written by hand for the replay (rnnctl.sim.nest,
// issue 18):
//
//   A       = V diag(lambda h (1 - h)) W[:, 2U:]   (Y x 2Y per rollout: A = [A1 | A2], the
//                                                    columns of the Jacobian of the network's
//                                                    output by its recurrent inputs)
//   Q(k)    = A1 P(k-1) + A2 P(k-2)            (Y x Y H)
//   P(k)    = Q(k) + delta_ni h_j               (the delta on the diagonal blocks)
//   S       = sum_i Q[:, i, :]                  (Y x H)
//   terms   = (||Q||^2, sum_n Q[n, n, :] . h, ||S||^2)
//
// Why by hand: inductor's loops compute one output vector at a time, so for each of the Y rows
// of Q it loads the same 2Y vectors of P(k-1) and P(k-2) again (and for A it computed
// V_nj h_j (1 - h_j) again for each vector of W's row). Here each block of columns of P(k-1) and
// P(k-2) is loaded once for all Y rows of Q, which stay in Y x NV registers, with fused
// multiply-adds (benchmarks/q_nest_probe.cpp measured the Q loop alone).
//
// Built per configuration (rnnctl.sim.nest.library) with the element type, the sizes and lambda
// as definitions, so that every loop bound is a constant and every argument a pointer: the
// replay's loop (replay.cpp) calls this `kernel` exactly as it calls inductor's. Arrays are
// contiguous: V (B, Y, H), W (B, H, 2U + 2Y), h (B, H), P1 = P(k-1) and P2 = P(k-2)
// (B, Y, Y H); out P (B, Y, Y H), terms (B, 3), S (B, Y, H).
#include <cstring>

#ifndef RNNCTL_T
#error "build with -DRNNCTL_T=double (or float) -DRNNCTL_B=... -DRNNCTL_Y=... -DRNNCTL_H=... -DRNNCTL_U=... -DRNNCTL_LAM=..."
#endif

namespace {

using T = RNNCTL_T;
constexpr int B = RNNCTL_B, Y = RNNCTL_Y, H = RNNCTL_H, X = Y * H, M = 2 * Y;
constexpr int NX = 2 * RNNCTL_U + 2 * Y, FIRST = 2 * RNNCTL_U;  // W's columns; A's first among them
constexpr T LAM = static_cast<T>(RNNCTL_LAM);  // lambda, the sigmoid's slope (a hex literal: exact)
constexpr int VB = 32;  // bytes a vector (AVX2; GCC splits or widens it for other ISAs)
constexpr int L = VB / static_cast<int>(sizeof(T));  // lanes a vector
// Vectors of columns a block: Y NV accumulators, NV loaded vectors and one broadcast in 16
// registers (AVX2 has 16): 2 for the biped's Y = 6, 1 for the Panda's 7.
constexpr int NV = (15 / (Y + 1)) < 1 ? 1 : ((15 / (Y + 1)) > 4 ? 4 : 15 / (Y + 1));
typedef T vec __attribute__((vector_size(VB)));

inline vec load(const T* p) {
  vec v;
  std::memcpy(&v, p, sizeof v);  // (an unaligned load)
  return v;
}

inline void store(T* p, vec v) { std::memcpy(p, &v, sizeof v); }

inline T sum(vec v) {
  T s = 0;
  for (int i = 0; i < L; ++i) s += v[i];
  return s;
}

// Q's columns [x, x + W L) of one rollout into p: each of the 2Y rows' W vectors loaded once
// for all Y rows of Q, which stay in Y W registers.
template <int W>
inline void block(const T* a, const T* p1, const T* p2, T* p, int x) {
  vec acc[Y][W] = {};
#pragma GCC unroll 16
  for (int m = 0; m < M; ++m) {
    const T* row = (m < Y ? p1 + m * X : p2 + (m - Y) * X) + x;
    vec v[W];
#pragma GCC unroll 4
    for (int k = 0; k < W; ++k) v[k] = load(row + k * L);
#pragma GCC unroll 16
    for (int n = 0; n < Y; ++n) {
      const T c = a[n * M + m];
#pragma GCC unroll 4
      for (int k = 0; k < W; ++k) acc[n][k] += c * v[k];
    }
  }
#pragma GCC unroll 16
  for (int n = 0; n < Y; ++n) {
#pragma GCC unroll 4
    for (int k = 0; k < W; ++k) store(p + n * X + x + k * L, acc[n][k]);
  }
}

// A = V diag(lambda h (1 - h)) W[:, FIRST:] (Y x M) of one rollout into a: each row of A's M
// columns in NA vectors (the last one ending at column M, overlapping the one before where L
// does not divide M: the overlapped columns are computed alike twice), RA rows at a time, so
// that each vector of W's row is loaded once for RA rows and their RA NA sums (at most 12
// registers) advance side by side: one row at a time, the H dependent multiply-adds of each
// sum were the loop's bound, not their number.
constexpr int NA = (M + L - 1) / L;
constexpr int RA = (12 / NA) < 1 ? 1 : ((12 / NA) > Y ? Y : 12 / NA);
constexpr int at(int k) { return k * L + L <= M ? k * L : M - L; }

template <int R>
inline void rows_of_a(const T* V, const T* W, const T* g, T* a, int n0) {
  vec acc[R][NA] = {};
  for (int j = 0; j < H; ++j) {
    const T* w = W + j * NX + FIRST;
    vec wv[NA];
#pragma GCC unroll 8
    for (int k = 0; k < NA; ++k) wv[k] = load(w + at(k));
#pragma GCC unroll 16
    for (int r = 0; r < R; ++r) {
      const T c = V[(n0 + r) * H + j] * g[j];
#pragma GCC unroll 8
      for (int k = 0; k < NA; ++k) acc[r][k] += c * wv[k];
    }
  }
#pragma GCC unroll 16
  for (int r = 0; r < R; ++r) {
#pragma GCC unroll 8
    for (int k = 0; k < NA; ++k) store(a + (n0 + r) * M + at(k), acc[r][k]);
  }
}

inline void recurrent_columns(const T* V, const T* W, const T* h, T* a) {
  T g[H];
  for (int j = 0; j < H; ++j) g[j] = LAM * h[j] * (1 - h[j]);  // H'(W x)
  if constexpr (M >= L) {
    int n = 0;
    for (; n + RA <= Y; n += RA) rows_of_a<RA>(V, W, g, a, n);
    if constexpr (Y % RA != 0) rows_of_a<Y % RA>(V, W, g, a, n);
  } else {  // (fewer columns than a vector's lanes)
    for (int n = 0; n < Y; ++n)
      for (int m = 0; m < M; ++m) {
        T v = 0;
        for (int j = 0; j < H; ++j) v += V[n * H + j] * g[j] * W[j * NX + FIRST + m];
        a[n * M + m] = v;
      }
  }
}

void rollout(const T* V, const T* W, const T* h, const T* p1, const T* p2, T* p, T* terms, T* S) {
  T a[Y * M];
  recurrent_columns(V, W, h, a);
  int x = 0;
  for (; x + NV * L <= X; x += NV * L) block<NV>(a, p1, p2, p, x);
  for (; x + L <= X; x += L) block<1>(a, p1, p2, p, x);
  if (x < X) {  // the last columns: one more vector ending at column X (overlapping: the same values)
    if constexpr (X >= L) {
      block<1>(a, p1, p2, p, X - L);
    } else {
      for (; x < X; ++x)
        for (int n = 0; n < Y; ++n) {
          T v = 0;
          for (int m = 0; m < Y; ++m) v += a[n * M + m] * p1[m * X + x] + a[n * M + Y + m] * p2[m * X + x];
          p[n * X + x] = v;
        }
    }
  }
  // One pass over Q (in p, still in L1) for ||Q||^2, S, s and ||S||^2, adding the delta on the
  // way: P = Q + delta_ni h_j. (The squares are summed here, not in block, where their
  // accumulator would take a register the multiply-adds need; in Y sums side by side, one per
  // block of Q's row, since one sum's chain of dependent multiply-adds bound this pass.)
  vec q2v[Y] = {}, s2v = {}, sv = {};
  T q2 = 0, s2 = 0, s = 0;
  for (int n = 0; n < Y; ++n) {
    T* row = p + n * X;
    T* d = row + n * H;  // Q[n, n, :]
    int j = 0;
    for (; j + L <= H; j += L) {
      vec q = load(row + j);
      q2v[0] += q * q;
#pragma GCC unroll 16
      for (int i = 1; i < Y; ++i) {
        vec v = load(row + i * H + j);
        q2v[i] += v * v;
        q += v;
      }
      store(S + n * H + j, q);
      s2v += q * q;
      vec dv = load(d + j), hv = load(h + j);
      sv += dv * hv;
      store(d + j, dv + hv);
    }
    for (; j < H; ++j) {
      T q = 0;
      for (int i = 0; i < Y; ++i) {
        T v = row[i * H + j];
        q2 += v * v;
        q += v;
      }
      S[n * H + j] = q;
      s2 += q * q;
      s += d[j] * h[j];
      d[j] += h[j];
    }
  }
#pragma GCC unroll 16
  for (int i = 1; i < Y; ++i) q2v[0] += q2v[i];
  terms[0] = sum(q2v[0]) + q2;
  terms[1] = sum(sv) + s;
  terms[2] = sum(s2v) + s2;
}

}  // namespace

extern "C" void kernel(const T* V, const T* W, const T* h, const T* P1, const T* P2, T* P, T* terms, T* S) {
  for (int b = 0; b < B; ++b)
    rollout(V + b * Y * H, W + b * H * NX, h + b * H, P1 + b * Y * X, P2 + b * Y * X, P + b * Y * X, terms + b * 3,
            S + b * Y * H);
}
