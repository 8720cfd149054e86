// The sensitivity recursion's costliest loop (Q = A1 P(k-1) + A2 P(k-2), ||Q||^2, P(k) = Q +
// delta h; rnnctl.control.compensator, Eq. 20) alone, float64, in four C++ forms, to size what
// a hand-written kernel would gain over inductor's (docs/speed.md, ninth session) and what the
// anchor's batch-minor layout would gain over rnnctl's batch-major one (sixteenth session):
//
//   0  inductor's form: for each rollout, output row n and vector of 8 of the 300 columns,
//      the 12 terms read from P(k-1) and P(k-2), multiplied and added (the loop nest inductor
//      generates for the traced product, ops.matmul);
//   1  the same loop over a blocked layout (B, i, j / 8, n, 8), 50 columns padded to 56, so
//      that a block's 12 rows of P stay in L1 while the 6 rows of Q read them;
//   2  register-blocked: the 12 vectors of P read once for all 6 rows of Q, in 12
//      accumulators, with fused multiply-adds (what inductor's loops cannot express; the form
//      of rnnctl/sim/nest.cpp);
//   3  batch-minor, the anchor's layout: the batch cut into chunks of C rollouts, each chunk's
//      arrays (element, C) with the rollouts as the contiguous last axis, 4 rollouts a vector.
//      A differs by rollout, so its 72 coefficients are vectors loaded (not scalars broadcast):
//      for each 2 columns of P, the 12 x 2 vectors of P and the 72 of A loaded for 6 x 2
//      accumulators, with fused multiply-adds. Run with B = C for the scan's order (one chunk
//      through all steps, its buffers in L2).
//
//   g++ -O3 -march=native -o /tmp/q_nest_probe benchmarks/q_nest_probe.cpp
//   /tmp/q_nest_probe [B=16] [steps=4000] [rounds=3] [C]   (C: a multiple of 4 up to 256 dividing B;
//   default the largest of 16, 8, 4 dividing B, and form 3 left out where none does)
//
// So built (GCC's GNU dialect contracts by default), forms 0 and 1 have their multiplies and
// adds fused as rnnctl's replay now builds them (rnnctl.sim.scan.FUSED_MULTIPLY_ADDS); add
// -ffp-contract=off for inductor's own default.
//
// Prints microseconds per rollout-step for each form, in turns, after checking that the four
// give the same P and ||Q||^2 to 1e-12 (relative). Shapes (forms 0 and 2; form 1 as above, form
// 3 each chunk's A (72, C), P (1800, C), h (50, C)): A (B, 6, 12) (A1 | A2), P (B, 6, 300)
// (row n, then i * 50 + j), h (B, 50); one thread.
#include <immintrin.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <random>
#include <vector>

namespace {

constexpr int Y = 6, H = 50, X = Y * H, HB = 56, XB = Y * HB;  // XB: a rollout's blocked P

// Q[n, x] of one rollout at one column x, one number at a time (the columns past the last 8).
double q_at(const double* a, const double* p1, const double* p2, int n, int x) {
  double v = 0;
  for (int m = 0; m < 12; ++m) v += a[n * 12 + m] * (m < Y ? p1[m * X + x] : p2[(m - Y) * X + x]);
  return v;
}

// Rollout b in the row layout: its rows of A, P(k-1), P(k-2) and P(k), and the sums of ||Q||^2.
struct Rollout {
  const double *a, *p1, *p2;
  double* p;
  __m256d s0 = _mm256_setzero_pd(), s1 = _mm256_setzero_pd();
  double tail = 0;  // the columns past the last 8
  Rollout(int b, const double* A, const double* P1, const double* P2, double* P)
      : a(A + b * Y * 12), p1(P1 + b * Y * X), p2(P2 + b * Y * X), p(P + b * Y * X) {}
  void scalar_column(int n, int x) {  // Q[n, x] one number at a time, into p and the sums
    double v = q_at(a, p1, p2, n, x);
    p[n * X + x] = v;
    tail += v * v;
  }
  void finish(const double* h, double* sq) {  // ||Q||^2, then P = Q + delta h
    double u[4];
    _mm256_storeu_pd(u, _mm256_add_pd(s0, s1));
    *sq = u[0] + u[1] + u[2] + u[3] + tail;
    for (int n = 0; n < Y; ++n)
      for (int j = 0; j < H; ++j) p[n * X + n * H + j] += h[j];
  }
};

// 0: inductor's form (vectors of 8 as two AVX2 registers, as at::vec::VectorizedN<double, 2>).
void inductor_form(int B, const double* A, const double* P1, const double* P2, const double* h, double* P,
                   double* sq) {
  for (int b = 0; b < B; ++b) {
    Rollout r(b, A, P1, P2, P);
    const double *a = r.a, *p1 = r.p1, *p2 = r.p2;  // (its P(k) and sums: r.p, r.s0, r.s1)
    for (int n = 0; n < Y; ++n) {
      int x = 0;
      for (; x + 8 <= X; x += 8) {
        __m256d lo = _mm256_setzero_pd(), hi = _mm256_setzero_pd();
        for (int m = 0; m < 12; ++m) {
          const double* q = (m < Y ? p1 + m * X : p2 + (m - Y) * X) + x;
          __m256d c = _mm256_set1_pd(a[n * 12 + m]);
          lo = _mm256_add_pd(lo, _mm256_mul_pd(c, _mm256_loadu_pd(q)));
          hi = _mm256_add_pd(hi, _mm256_mul_pd(c, _mm256_loadu_pd(q + 4)));
        }
        _mm256_storeu_pd(r.p + n * X + x, lo);
        _mm256_storeu_pd(r.p + n * X + x + 4, hi);
        r.s0 = _mm256_add_pd(r.s0, _mm256_mul_pd(lo, lo));
        r.s1 = _mm256_add_pd(r.s1, _mm256_mul_pd(hi, hi));
      }
      for (; x < X; ++x) r.scalar_column(n, x);
    }
    r.finish(h + b * H, sq + b);
  }
}

// 1: inductor's form over the blocked layout: P[b][i][j / 8][n][j % 8], j padded to 56 (zeros).
void inductor_form_blocked(int B, const double* A, const double* P1, const double* P2, const double* h,
                           double* P, double* sq) {
  for (int b = 0; b < B; ++b) {
    const double* a = A + b * Y * 12;
    __m256d s0 = _mm256_setzero_pd(), s1 = _mm256_setzero_pd();
    for (int blk = 0; blk < Y * (HB / 8); ++blk) {
      const double *p1 = P1 + b * Y * XB + blk * Y * 8, *p2 = P2 + b * Y * XB + blk * Y * 8;
      double* p = P + b * Y * XB + blk * Y * 8;
      for (int n = 0; n < Y; ++n) {
        __m256d lo = _mm256_setzero_pd(), hi = _mm256_setzero_pd();
        for (int m = 0; m < 12; ++m) {
          const double* q = m < Y ? p1 + m * 8 : p2 + (m - Y) * 8;
          __m256d c = _mm256_set1_pd(a[n * 12 + m]);
          lo = _mm256_add_pd(lo, _mm256_mul_pd(c, _mm256_loadu_pd(q)));
          hi = _mm256_add_pd(hi, _mm256_mul_pd(c, _mm256_loadu_pd(q + 4)));
        }
        _mm256_storeu_pd(p + n * 8, lo);
        _mm256_storeu_pd(p + n * 8 + 4, hi);
        s0 = _mm256_add_pd(s0, _mm256_mul_pd(lo, lo));
        s1 = _mm256_add_pd(s1, _mm256_mul_pd(hi, hi));
      }
    }
    double u[4];
    _mm256_storeu_pd(u, _mm256_add_pd(s0, s1));
    sq[b] = u[0] + u[1] + u[2] + u[3];
    for (int i = 0; i < Y; ++i)
      for (int j = 0; j < H; ++j) P[b * Y * XB + (i * (HB / 8) + j / 8) * Y * 8 + i * 8 + j % 8] += h[b * H + j];
  }
}

// 2: register-blocked, fused multiply-adds: for each 8 columns, 12 x 2 loads, 6 x 2 accumulators.
void register_blocked(int B, const double* A, const double* P1, const double* P2, const double* h, double* P,
                      double* sq) {
  for (int b = 0; b < B; ++b) {
    Rollout r(b, A, P1, P2, P);
    const double *a = r.a, *p1 = r.p1, *p2 = r.p2;  // (its P(k) and sums: r.p, r.s0, r.s1)
    int x = 0;
    for (; x + 8 <= X; x += 8) {
      __m256d lo[Y], hi[Y];
      for (int n = 0; n < Y; ++n) lo[n] = hi[n] = _mm256_setzero_pd();
      for (int m = 0; m < 12; ++m) {
        const double* q = (m < Y ? p1 + m * X : p2 + (m - Y) * X) + x;
        __m256d v = _mm256_loadu_pd(q), w = _mm256_loadu_pd(q + 4);
        for (int n = 0; n < Y; ++n) {
          __m256d c = _mm256_broadcast_sd(a + n * 12 + m);
          lo[n] = _mm256_fmadd_pd(c, v, lo[n]);
          hi[n] = _mm256_fmadd_pd(c, w, hi[n]);
        }
      }
      for (int n = 0; n < Y; ++n) {
        _mm256_storeu_pd(r.p + n * X + x, lo[n]);
        _mm256_storeu_pd(r.p + n * X + x + 4, hi[n]);
        r.s0 = _mm256_fmadd_pd(lo[n], lo[n], r.s0);
        r.s1 = _mm256_fmadd_pd(hi[n], hi[n], r.s1);
      }
    }
    for (; x < X; ++x)
      for (int n = 0; n < Y; ++n) r.scalar_column(n, x);
    r.finish(h + b * H, sq + b);
  }
}

// 3: batch-minor chunks of C rollouts (the anchor's layout): A (72, C), P (Y X, C), h (H, C) a
// chunk, element-major. For each pair of P's columns, and in it each vector of 4 rollouts (a
// chunk's A, 72 C numbers, stays in L1), the 12 x 2 vectors of P(k-1), P(k-2) and the 72 of A
// loaded for 6 x 2 accumulators. (Each 4 rollouts through all columns in turn instead, so that
// only their 72 vectors of A are read, was slower: 3.9-4.0 against 2.9-3.0 us at C = 16.)
int C = 16;  // rollouts a chunk (main sets it)

void batch_minor(int B, const double* A, const double* P1, const double* P2, const double* h, double* P,
                 double* sq) {
  for (int c0 = 0; c0 < B; c0 += C) {
    const double* a = A + static_cast<std::size_t>(c0) * Y * 12;
    const double *p1 = P1 + static_cast<std::size_t>(c0) * Y * X, *p2 = P2 + static_cast<std::size_t>(c0) * Y * X;
    double* p = P + static_cast<std::size_t>(c0) * Y * X;
    __m256d s[64];  // ||Q||^2 of each 4 rollouts (C <= 256)
    for (int g = 0; g < C / 4; ++g) s[g] = _mm256_setzero_pd();
    for (int x = 0; x < X; x += 2) {
      for (int g = 0; g < C; g += 4) {
        __m256d q0[Y], q1[Y];
        for (int n = 0; n < Y; ++n) q0[n] = q1[n] = _mm256_setzero_pd();
        for (int m = 0; m < 12; ++m) {
          const double* row = m < Y ? p1 + static_cast<std::size_t>(m * X + x) * C : p2 + static_cast<std::size_t>((m - Y) * X + x) * C;
          __m256d v = _mm256_loadu_pd(row + g), w = _mm256_loadu_pd(row + C + g);
          for (int n = 0; n < Y; ++n) {
            __m256d an = _mm256_loadu_pd(a + (n * 12 + m) * C + g);
            q0[n] = _mm256_fmadd_pd(an, v, q0[n]);
            q1[n] = _mm256_fmadd_pd(an, w, q1[n]);
          }
        }
        __m256d t = s[g / 4];
        for (int n = 0; n < Y; ++n) {
          _mm256_storeu_pd(p + static_cast<std::size_t>(n * X + x) * C + g, q0[n]);
          _mm256_storeu_pd(p + static_cast<std::size_t>(n * X + x + 1) * C + g, q1[n]);
          t = _mm256_fmadd_pd(q0[n], q0[n], t);
          t = _mm256_fmadd_pd(q1[n], q1[n], t);
        }
        s[g / 4] = t;
      }
    }
    for (int g = 0; g < C; g += 4) {
      double u[4];
      _mm256_storeu_pd(u, s[g / 4]);
      for (int w = 0; w < 4; ++w) sq[c0 + g + w] = u[w];
    }
    for (int n = 0; n < Y; ++n)
      for (int j = 0; j < H; ++j)
        for (int g = 0; g < C; g += 4) {
          double* at = p + static_cast<std::size_t>(n * X + n * H + j) * C + g;
          _mm256_storeu_pd(at, _mm256_add_pd(_mm256_loadu_pd(at), _mm256_loadu_pd(h + static_cast<std::size_t>(c0) * H + j * C + g)));
        }
  }
}

using Form = void (*)(int, const double*, const double*, const double*, const double*, double*, double*);

struct Run {
  std::vector<double> buf[3], sq;
};

enum Layout { ROWS, BLOCKED, MINOR };  // forms 0 and 2; form 1; form 3

// Where rollout b's element e of an array of `per` numbers a rollout lies (P: e = its flat index
// n X + i H + j in the row layout).
std::size_t at(Layout l, int b, int e, int per) {
  if (l == MINOR) return static_cast<std::size_t>(b / C) * per * C + static_cast<std::size_t>(e) * C + b % C;
  if (l == BLOCKED && per == Y * X) {
    int nn = e / X, i = (e % X) / H, j = e % H;
    return static_cast<std::size_t>(b) * Y * XB + (i * (HB / 8) + j / 8) * Y * 8 + nn * 8 + j % 8;
  }
  return static_cast<std::size_t>(b) * per + e;
}

// steps of the recursion from P(-1) = P(-2) = p0 (in the form's layout), each step's output the
// next step's P(k-1), as the scan's rings pass them on.
double run(Form f, Layout l, int B, int steps, const std::vector<double>& A, const std::vector<double>& h,
           const std::vector<double>& p0, Run& r) {
  std::size_t n = static_cast<std::size_t>(B) * Y * (l == BLOCKED ? XB : X);
  for (auto& b : r.buf) b.assign(n, 0.0);
  std::vector<double> a(A.size()), hh(h.size());
  for (int b = 0; b < B; ++b) {
    for (int e = 0; e < Y * 12; ++e) a[at(l, b, e, Y * 12)] = A[at(ROWS, b, e, Y * 12)];
    for (int e = 0; e < H; ++e) hh[at(l, b, e, H)] = h[at(ROWS, b, e, H)];
    for (int k = 0; k < Y * X; ++k) r.buf[0][at(l, b, k, Y * X)] = r.buf[1][at(l, b, k, Y * X)] = p0[at(ROWS, b, k, Y * X)];
  }
  r.sq.assign(B, 0.0);
  auto t0 = std::chrono::steady_clock::now();
  for (int s = 0; s < steps; ++s) {
    double* p2 = r.buf[s % 3].data();
    double* p1 = r.buf[(s + 1) % 3].data();
    double* p = r.buf[(s + 2) % 3].data();
    f(B, a.data(), p1, p2, hh.data(), p, r.sq.data());
  }
  double dt = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return dt / steps / B * 1e6;
}

double value(const Run& r, Layout l, int steps, int b, int k) {  // P(steps - 1)[b] at flat k
  return r.buf[(steps - 1 + 2) % 3][at(l, b, k, Y * X)];
}

}  // namespace

int main(int argc, char** argv) {
  int B = argc > 1 ? std::atoi(argv[1]) : 16, steps = argc > 2 ? std::atoi(argv[2]) : 4000;
  int rounds = argc > 3 ? std::atoi(argv[3]) : 3;
  // C: given, or the largest of 16, 8, 4 that divides B (none: form 3 is left out, as for B = 1)
  C = argc > 4 ? std::atoi(argv[4]) : B % 16 == 0 ? 16 : B % 8 == 0 ? 8 : B % 4 == 0 ? 4 : 0;
  if (B < 1 || steps < 1 || rounds < 1 || (argc > 4 && (C < 4 || C > 256 || C % 4 != 0 || B % C != 0))) {
    std::fprintf(stderr, "usage: q_nest_probe [B >= 1] [steps >= 1] [rounds >= 1] [C: a multiple of 4 up to 256 that divides B]\n");
    return 2;
  }
  std::mt19937_64 g(0);
  std::uniform_real_distribution<double> u(-1.0, 1.0);
  // A of a stable recursion (|entries| <= 0.07: row sums of |A| under 1), h in (0, 1)
  std::vector<double> A(static_cast<std::size_t>(B) * Y * 12), h(static_cast<std::size_t>(B) * H),
      p0(static_cast<std::size_t>(B) * Y * X);
  for (auto& x : A) x = 0.07 * u(g);
  for (auto& x : h) x = 0.5 + 0.5 * u(g);
  for (auto& x : p0) x = 0.1 * u(g);
  const int NF = C ? 4 : 3;  // (form 3 needs whole chunks)
  if (!C) std::printf("B = %d is not a multiple of 4: the batch-minor form is left out\n", B);
  const Form forms[4] = {inductor_form, inductor_form_blocked, register_blocked, batch_minor};
  const Layout layout[4] = {ROWS, BLOCKED, ROWS, MINOR};
  char minor[64];
  std::snprintf(minor, sizeof minor, "batch-minor, chunks of %d, FMA", C);
  const char* names[4] = {"inductor's form", "inductor's form, blocked layout", "register-blocked, FMA", minor};
  Run r[4];
  for (int f = 0; f < NF; ++f) run(forms[f], layout[f], B, 50, A, h, p0, r[f]);
  double worst = 0;
  for (int f = 1; f < NF; ++f) {
    for (int b = 0; b < B; ++b) {
      worst = std::fmax(worst, std::fabs(r[f].sq[b] - r[0].sq[b]) / std::fabs(r[0].sq[b]));
      for (int k = 0; k < Y * X; ++k) {
        double a = value(r[0], ROWS, 50, b, k), c = value(r[f], layout[f], 50, b, k);
        worst = std::fmax(worst, std::fabs(c - a) / std::fmax(1.0, std::fabs(a)));
      }
    }
  }
  std::printf("B = %d, %d steps; largest relative difference between the forms after 50 steps: %.2e\n", B, steps,
              worst);
  if (!(worst < 1e-12)) {
    std::fprintf(stderr, "the forms disagree\n");
    return 1;
  }
  for (int k = 0; k < rounds; ++k)
    for (int f = 0; f < NF; ++f)
      std::printf("round %d  %-34s %7.3f us per rollout-step\n", k + 1, names[f], run(forms[f], layout[f], B, steps, A, h, p0, r[f]));
  return 0;
}
