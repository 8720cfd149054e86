// The rigid-body model's M(q) and bias C(q, qd) qd + G(q) (+ damping qd) of
// rnnctl.robots.rigid_body.RigidBodyModel (CRBA and RNEA in the world frame, docs/model.md §6),
// written by hand for the replay (rnnctl.sim.rigid, issue 18):
//
//   kinematics  R_b = R_p(b) R_rel,b rot_b(q),  x_b = x_p(b) + R_p(b) pos_b (+ the joint's offset)
//   motion      S_i = (a_i, p_i x a_i) (hinge), (0, a_i) (slide), world axis a and anchor p
//   inertia     I_b = [[Ic - m [c]x [c]x, m [c]x], [-m [c]x, m 1]] about the world origin,
//               kept as (Ic', h = m c, m): I (w, v) = (Ic' w + h x v, m v - h x w)
//   CRBA        M_ij = S_i . (sum of I_d over the subtree of j's link) S_j, i on the path to j
//   RNEA        V_b = V_p + S qd,  A_b = A_p + V_b x S qd (A_0 = (0, -g)),
//               f_b = I_b A_b + V_b x* I_b V_b,  bias_i = S_i . (sum of f_d over the subtree)
//
// Why by hand: traced as broadcasts and sums, these terms were about half of the Panda's
// replayed step's graph, and so of its cold compile (docs/speed.md). Here they are one loop over
// the rollouts, W at a time in the lanes of one vector (GCC's vector extension: each line below
// computes W rollouts), with the robot's tree and parameters built in as constants.
//
// Built per robot, dtype and batch (rnnctl.sim.rigid.library): the generated source defines
// RNNCTL_T, RNNCTL_B and the model's constants (NL links, NJ joints, PARENT, JOINT, OWNER,
// HINGE, DOF_ANC, RREL, POS, AXIS, ANCHOR, K, KK, QPOS0, MASS, COM, INERTIA, ARMATURE, DAMPING,
// GRAVITY; RNNCTL_DAMPED) before this file's text. Arrays are contiguous: q, qd (B, NJ), scale
// (B, NL) (the link scales; ones for the nominal robot: times 1 is exact), out M (B, NJ, NJ) and
// bias (B, NJ).
#include <cmath>
#include <cstring>

#ifndef RNNCTL_T
#error "built by rnnctl.sim.rigid.library, which defines the robot's constants first"
#endif

namespace {

using T = RNNCTL_T;
constexpr int B = RNNCTL_B;
constexpr int VB = 32;  // bytes a vector (AVX2; GCC splits or widens it for other ISAs)
constexpr int W = VB / static_cast<int>(sizeof(T));  // rollouts a vector
typedef T vec __attribute__((vector_size(VB)));

inline vec splat(T x) { return vec{} + x; }

inline void cross(const vec* a, const vec* b, vec* out) {  // out = a x b (3)
  out[0] = a[1] * b[2] - a[2] * b[1];
  out[1] = a[2] * b[0] - a[0] * b[2];
  out[2] = a[0] * b[1] - a[1] * b[0];
}

// out = R v for a rotation R (9, row-major) of the lanes and a constant vector v (3).
inline void rotate(const vec* R, const T* v, vec* out) {
  for (int i = 0; i < 3; ++i) out[i] = R[3 * i] * v[0] + R[3 * i + 1] * v[1] + R[3 * i + 2] * v[2];
}

// out = A C for A (9) of the lanes and a constant C (9), both row-major.
inline void times_const(const vec* A, const T* C, vec* out) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      out[3 * i + j] = A[3 * i] * C[j] + A[3 * i + 1] * C[3 + j] + A[3 * i + 2] * C[6 + j];
}

// out = A C for A, C (9) of the lanes.
inline void times(const vec* A, const vec* C, vec* out) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      out[3 * i + j] = A[3 * i] * C[j] + A[3 * i + 1] * C[3 + j] + A[3 * i + 2] * C[6 + j];
}

// A spatial inertia about the origin: Ic' (9, symmetric), h = m c (3), m.
struct Inertia {
  vec I[9], h[3], m;
};

// (n, f) = I (w, v): n = Ic' w + h x v, f = m v - h x w.
inline void apply(const Inertia& I, const vec* x, vec* out) {
  vec hv[3], hw[3];
  cross(I.h, x + 3, hv);
  cross(I.h, x, hw);
  for (int i = 0; i < 3; ++i) {
    out[i] = I.I[3 * i] * x[0] + I.I[3 * i + 1] * x[1] + I.I[3 * i + 2] * x[2] + hv[i];
    out[3 + i] = I.m * x[3 + i] - hw[i];
  }
}

inline vec dot6(const vec* a, const vec* b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3] + a[4] * b[4] + a[5] * b[5];
}

// W rollouts from b0 (lanes past the batch repeat its last rollout and are not stored).
inline void rollouts(const T* q, const T* qd, const T* scale, T* M, T* bias, int b0) {
  vec qv[NJ], qdv[NJ];
  for (int w = 0; w < W; ++w) {
    const int b = b0 + w < B ? b0 + w : B - 1;
    for (int j = 0; j < NJ; ++j) {
      qv[j][w] = q[b * NJ + j];
      qdv[j][w] = qd[b * NJ + j];
    }
  }
  // ---- kinematics: each link's world rotation and origin
  vec R[NL][9], X[NL][3];
  for (int l = 0; l < NL; ++l) {
    vec R0[9], x0[3];
    const int p = PARENT[l];
    if (p < 0) {
      for (int i = 0; i < 9; ++i) R0[i] = splat(RREL[l][i]);
      for (int i = 0; i < 3; ++i) x0[i] = splat(POS[l][i]);
    } else {
      times_const(R[p], RREL[l], R0);
      rotate(R[p], POS[l], x0);
      for (int i = 0; i < 3; ++i) x0[i] = X[p][i] + x0[i];
    }
    const int j = JOINT[l];
    if (j >= 0 && HINGE[j]) {  // about the axis through the anchor, both in the link's frame
      const vec angle = qv[j] - QPOS0[j];
      vec s, c;
      for (int w = 0; w < W; ++w) {
        s[w] = std::sin(angle[w]);
        c[w] = std::cos(angle[w]);
      }
      const vec one_c = 1 - c;
      vec rot[9];
      for (int i = 0; i < 9; ++i) rot[i] = (i % 4 == 0 ? T(1) : T(0)) + s * K[j][i] + one_c * KK[j][i];
      times(R0, rot, R[l]);
      vec r0a[3], ra[3];
      rotate(R0, ANCHOR[j], r0a);
      rotate(R[l], ANCHOR[j], ra);
      for (int i = 0; i < 3; ++i) X[l][i] = x0[i] + (r0a[i] - ra[i]);
    } else if (j >= 0) {  // slide along the axis
      vec r0a[3];
      rotate(R0, AXIS[j], r0a);
      const vec d = qv[j] - QPOS0[j];
      for (int i = 0; i < 9; ++i) R[l][i] = R0[i];
      for (int i = 0; i < 3; ++i) X[l][i] = x0[i] + r0a[i] * d;
    } else {
      for (int i = 0; i < 9; ++i) R[l][i] = R0[i];
      for (int i = 0; i < 3; ++i) X[l][i] = x0[i];
    }
  }
  // ---- joint motion vectors
  vec S[NJ][6];
  for (int j = 0; j < NJ; ++j) {
    const int l = OWNER[j];
    vec a[3];
    rotate(R[l], AXIS[j], a);
    if (HINGE[j]) {
      vec p[3];
      rotate(R[l], ANCHOR[j], p);
      for (int i = 0; i < 3; ++i) p[i] = X[l][i] + p[i];
      for (int i = 0; i < 3; ++i) S[j][i] = a[i];
      cross(p, a, S[j] + 3);
    } else {
      for (int i = 0; i < 3; ++i) {
        S[j][i] = splat(0);
        S[j][3 + i] = a[i];
      }
    }
  }
  // ---- link inertias about the origin
  Inertia I[NL];
  for (int l = 0; l < NL; ++l) {
    vec c[3], RI[9], Ic[9];
    rotate(R[l], COM[l], c);
    for (int i = 0; i < 3; ++i) c[i] = X[l][i] + c[i];
    times_const(R[l], INERTIA[l], RI);
    for (int i = 0; i < 3; ++i)  // Ic = (R I) R^T
      for (int k = 0; k < 3; ++k)
        Ic[3 * i + k] = RI[3 * i] * R[l][3 * k] + RI[3 * i + 1] * R[l][3 * k + 1] + RI[3 * i + 2] * R[l][3 * k + 2];
    vec m = splat(MASS[l]);
    vec sc;
    for (int w = 0; w < W; ++w) sc[w] = scale[(b0 + w < B ? b0 + w : B - 1) * NL + l];
    for (int i = 0; i < 9; ++i) Ic[i] = Ic[i] * sc;
    m = m * sc;
    // Ic' = Ic - m [c]x [c]x, and [c]x [c]x = c c^T - |c|^2 1
    const vec cc = c[0] * c[0] + c[1] * c[1] + c[2] * c[2];
    for (int i = 0; i < 3; ++i)
      for (int k = 0; k < 3; ++k) I[l].I[3 * i + k] = Ic[3 * i + k] - m * (c[i] * c[k] - (i == k ? cc : splat(0)));
    for (int i = 0; i < 3; ++i) I[l].h[i] = m * c[i];
    I[l].m = m;
  }
  // ---- CRBA: composite inertias of the subtrees (children after their parents), then M
  Inertia C[NL];
  for (int l = 0; l < NL; ++l) C[l] = I[l];
  for (int l = NL - 1; l >= 0; --l) {
    const int p = PARENT[l];
    if (p < 0) continue;
    for (int i = 0; i < 9; ++i) C[p].I[i] += C[l].I[i];
    for (int i = 0; i < 3; ++i) C[p].h[i] += C[l].h[i];
    C[p].m += C[l].m;
  }
  vec Mv[NJ][NJ];
  for (int j = 0; j < NJ; ++j) {
    vec F[6];
    apply(C[OWNER[j]], S[j], F);
    for (int i = 0; i < NJ; ++i) {
      if (i == j) {
        Mv[j][j] = dot6(S[j], F) + ARMATURE[j];
      } else if (DOF_ANC[i][j]) {
        Mv[i][j] = Mv[j][i] = dot6(S[i], F);
      } else if (!DOF_ANC[j][i]) {
        Mv[i][j] = splat(0);
      }
    }
  }
  // ---- RNEA at qdd = 0, gravity as the base's acceleration
  vec Vl[NL][6], Al[NL][6], f[NL][6];
  for (int l = 0; l < NL; ++l) {
    const int p = PARENT[l], j = JOINT[l];
    for (int i = 0; i < 6; ++i) {
      Vl[l][i] = p < 0 ? splat(0) : Vl[p][i];
      Al[l][i] = p < 0 ? splat(i < 3 ? 0 : -GRAVITY[i - 3]) : Al[p][i];
    }
    if (j >= 0) {
      vec sq[6], vx[6], t[3];
      for (int i = 0; i < 6; ++i) sq[i] = S[j][i] * qdv[j];
      for (int i = 0; i < 6; ++i) Vl[l][i] = Vl[l][i] + sq[i];
      // V x Sqd = (w x s_a, w x s_l + v x s_a)
      cross(Vl[l], sq, vx);
      cross(Vl[l], sq + 3, vx + 3);
      cross(Vl[l] + 3, sq, t);
      for (int i = 0; i < 3; ++i) vx[3 + i] = vx[3 + i] + t[i];
      for (int i = 0; i < 6; ++i) Al[l][i] = Al[l][i] + vx[i];
    }
    vec IA[6], IV[6], t1[3], t2[3];
    apply(I[l], Al[l], IA);
    apply(I[l], Vl[l], IV);
    // V x* (n, f) = (w x n + v x f, w x f)
    cross(Vl[l], IV, t1);
    cross(Vl[l] + 3, IV + 3, t2);
    for (int i = 0; i < 3; ++i) f[l][i] = IA[i] + (t1[i] + t2[i]);
    cross(Vl[l], IV + 3, t1);
    for (int i = 0; i < 3; ++i) f[l][3 + i] = IA[3 + i] + t1[i];
  }
  for (int l = NL - 1; l >= 0; --l) {
    const int p = PARENT[l];
    if (p >= 0)
      for (int i = 0; i < 6; ++i) f[p][i] += f[l][i];
  }
  vec bv[NJ];
  for (int j = 0; j < NJ; ++j) {
    bv[j] = dot6(S[j], f[OWNER[j]]);
#if RNNCTL_DAMPED
    bv[j] = bv[j] + DAMPING[j] * qdv[j];
#endif
  }
  const int valid = B - b0 < W ? B - b0 : W;
  for (int w = 0; w < valid; ++w) {
    T* Mb = M + (b0 + w) * NJ * NJ;
    for (int i = 0; i < NJ; ++i)
      for (int j = 0; j < NJ; ++j) Mb[i * NJ + j] = Mv[i][j][w];
    for (int j = 0; j < NJ; ++j) bias[(b0 + w) * NJ + j] = bv[j][w];
  }
}

}  // namespace

extern "C" void kernel(const T* q, const T* qd, const T* scale, T* M, T* bias) {
  for (int b0 = 0; b0 < B; b0 += W) rollouts(q, qd, scale, M, bias, b0);
}
