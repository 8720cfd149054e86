// The sensitivity recursion's costliest loop nest (Eq. 20; rnnctl.control.compensator's
// _sensitivity_fused), written by hand for the replay (rnnctl.sim.nest, issue 18):
//
//   Q(k)    = A1 P(k-1) + A2 P(k-2)            (Y x Y H per rollout; A = [A1 | A2], Y x 2Y)
//   P(k)    = Q(k) + delta_ni h_j               (the delta on the diagonal blocks)
//   S       = sum_i Q[:, i, :]                  (Y x H)
//   terms   = (||Q||^2, sum_n Q[n, n, :] . h, ||S||^2)
//
// Why by hand: inductor's loops compute one output vector at a time, so for each of the Y rows
// of Q it loads the same 2Y vectors of P(k-1) and P(k-2) again. Here each block of columns of
// P(k-1) and P(k-2) is loaded once for all Y rows of Q, which stay in Y x NV registers, with
// fused multiply-adds (benchmarks/q_nest_probe.cpp measured the loop alone).
//
// Built per configuration (rnnctl.sim.nest.library) with the element type and the sizes as
// definitions, so that every loop bound is a constant and every argument a pointer: the
// replay's loop (replay.cpp) calls this `kernel` exactly as it calls inductor's. Arrays are
// contiguous: A (B, Y, 2Y), P1 = P(k-1) and P2 = P(k-2) (B, Y, Y H), h (B, H); out P (B, Y, Y H),
// terms (B, 3), S (B, Y, H).
#include <cstring>

#ifndef RNNCTL_T
#error "build with -DRNNCTL_T=double (or float) -DRNNCTL_B=... -DRNNCTL_Y=... -DRNNCTL_H=..."
#endif

namespace {

using T = RNNCTL_T;
constexpr int B = RNNCTL_B, Y = RNNCTL_Y, H = RNNCTL_H, X = Y * H, M = 2 * Y;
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

void rollout(const T* a, const T* p1, const T* p2, const T* h, T* p, T* terms, T* S) {
  int x = 0;
  for (; x + NV * L <= X; x += NV * L) block<NV>(a, p1, p2, p, x);
  for (; x + L <= X; x += L) block<1>(a, p1, p2, p, x);
  for (; x < X; ++x) {  // the last columns, one number at a time
    for (int n = 0; n < Y; ++n) {
      T v = 0;
      for (int m = 0; m < Y; ++m) v += a[n * M + m] * p1[m * X + x] + a[n * M + Y + m] * p2[m * X + x];
      p[n * X + x] = v;
    }
  }
  // One pass over Q (in p, still in L1) for ||Q||^2, S, s and ||S||^2, adding the delta on the
  // way: P = Q + delta_ni h_j. (The squares are summed here, not in block, where their
  // accumulator would take a register the multiply-adds need.)
  vec q2v = {}, s2v = {}, sv = {};
  T q2 = 0, s2 = 0, s = 0;
  for (int n = 0; n < Y; ++n) {
    T* row = p + n * X;
    T* d = row + n * H;  // Q[n, n, :]
    int j = 0;
    for (; j + L <= H; j += L) {
      vec q = load(row + j);
      q2v += q * q;
#pragma GCC unroll 16
      for (int i = 1; i < Y; ++i) {
        vec v = load(row + i * H + j);
        q2v += v * v;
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
  terms[0] = sum(q2v) + q2;
  terms[1] = sum(sv) + s;
  terms[2] = sum(s2v) + s2;
}

}  // namespace

extern "C" void kernel(const T* A, const T* P1, const T* P2, const T* h, T* P, T* terms, T* S) {
  for (int b = 0; b < B; ++b)
    rollout(A + b * Y * M, P1 + b * Y * X, P2 + b * Y * X, h + b * H, P + b * Y * X, terms + b * 3, S + b * Y * H);
}
