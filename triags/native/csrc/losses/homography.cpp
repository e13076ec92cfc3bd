// PGSR's plane-induced homographies (triags/losses/multiview.py, ncc_homography_loss), forward
// and reverse mode. For reference pixel (u, v) with depth d and camera-space normal n:
//   r    = K^-1 (u, v, 1)                the pixel's ray (z = 1 for a pinhole K);
//   dist = max(d |n . r|, 1e-8)          the plane n . X = -dist through the surface point;
//   H    = Kn (M - b (n / dist)^T) K^-1  with M = Rn R^T, b = tn - M t,
// written as H = A - b' c^T with A = Kn M K^-1, b' = Kn b and c = K^-T n / dist. The backward
// maps dL/dH to dL/dd and dL/dn and, when asked, to the relative pose: dL/dM = Kn^T G K^-T and
// dL/db = -Kn^T G c, summed over the pixels (the intrinsics are constants: the PyTorch
// definition runs when they carry gradient). Double inside; a few thousand patches, one thread.
#include <cmath>
#include <cstdint>

#include "losses_cpu.h"

namespace triags {
namespace {

struct Planes {
  double Ki[3][3];  // K^-1
  double A[3][3];   // Kn M K^-1
  double b[3];      // Kn b
  double Kn[3][3];
};

void inverse3(const double m[3][3], double out[3][3]) {
  const double c00 = m[1][1] * m[2][2] - m[1][2] * m[2][1];
  const double c01 = m[1][2] * m[2][0] - m[1][0] * m[2][2];
  const double c02 = m[1][0] * m[2][1] - m[1][1] * m[2][0];
  const double det = m[0][0] * c00 + m[0][1] * c01 + m[0][2] * c02;
  const double id = 1.0 / det;
  out[0][0] = c00 * id;
  out[1][0] = c01 * id;
  out[2][0] = c02 * id;
  out[0][1] = (m[0][2] * m[2][1] - m[0][1] * m[2][2]) * id;
  out[1][1] = (m[0][0] * m[2][2] - m[0][2] * m[2][0]) * id;
  out[2][1] = (m[0][1] * m[2][0] - m[0][0] * m[2][1]) * id;
  out[0][2] = (m[0][1] * m[1][2] - m[0][2] * m[1][1]) * id;
  out[1][2] = (m[0][2] * m[1][0] - m[0][0] * m[1][2]) * id;
  out[2][2] = (m[0][0] * m[1][1] - m[0][1] * m[1][0]) * id;
}

Planes load(const float* K, const float* V, const float* Kn, const float* Vn) {
  Planes p;
  double k[3][3], kn[3][3], M[3][3], b[3], KnM[3][3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) k[i][j] = K[3 * i + j], kn[i][j] = Kn[3 * i + j];
  inverse3(k, p.Ki);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) p.Kn[i][j] = kn[i][j];
  relative_pose(V, Vn, M, b);
  for (int i = 0; i < 3; ++i) {
    p.b[i] = kn[i][0] * b[0] + kn[i][1] * b[1] + kn[i][2] * b[2];
    for (int j = 0; j < 3; ++j)
      KnM[i][j] = kn[i][0] * M[0][j] + kn[i][1] * M[1][j] + kn[i][2] * M[2][j];
  }
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      p.A[i][j] = KnM[i][0] * p.Ki[0][j] + KnM[i][1] * p.Ki[1][j] + KnM[i][2] * p.Ki[2][j];
  return p;
}

struct Pixel {
  double r[3], s, dist, n[3];
  bool clamped;
};

inline Pixel pixel(const Planes& p, const float* uv, float d, const float* n) {
  Pixel q;
  const double u = uv[0], v = uv[1];
  for (int i = 0; i < 3; ++i) q.r[i] = p.Ki[i][0] * u + p.Ki[i][1] * v + p.Ki[i][2], q.n[i] = n[i];
  q.s = q.n[0] * q.r[0] + q.n[1] * q.r[1] + q.n[2] * q.r[2];
  const double raw = (double)d * std::fabs(q.s);
  q.clamped = !(raw > 1e-8);
  q.dist = q.clamped ? 1e-8 : raw;
  return q;
}

}  // namespace

void plane_homographies(int64_t P, const float* uv, const float* d, const float* n,
                        const float* K, const float* V, const float* Kn, const float* Vn,
                        float* H) {
  const Planes p = load(K, V, Kn, Vn);
  for (int64_t i = 0; i < P; ++i) {
    const Pixel q = pixel(p, uv + 2 * i, d[i], n + 3 * i);
    double c[3];
    for (int j = 0; j < 3; ++j)  // c = K^-T n / dist
      c[j] = (p.Ki[0][j] * q.n[0] + p.Ki[1][j] * q.n[1] + p.Ki[2][j] * q.n[2]) / q.dist;
    float* h = H + 9 * i;
    for (int a = 0; a < 3; ++a)
      for (int j = 0; j < 3; ++j) h[3 * a + j] = (float)(p.A[a][j] - p.b[a] * c[j]);
  }
}

void plane_homographies_backward(int64_t P, const float* uv, const float* d, const float* n,
                                 const float* K, const float* V, const float* Kn,
                                 const float* Vn, const float* g_H, float* g_d, float* g_n,
                                 double* g_rel) {
  const Planes p = load(K, V, Kn, Vn);
  double sG[3][3] = {}, sGc[3] = {};  // sums over the pixels of G and G c
  for (int64_t i = 0; i < P; ++i) {
    const Pixel q = pixel(p, uv + 2 * i, d[i], n + 3 * i);
    const float* G = g_H + 9 * i;
    if (g_rel != nullptr) {
      double c[3];
      for (int j = 0; j < 3; ++j)
        c[j] = (p.Ki[0][j] * q.n[0] + p.Ki[1][j] * q.n[1] + p.Ki[2][j] * q.n[2]) / q.dist;
      for (int a = 0; a < 3; ++a)
        for (int j = 0; j < 3; ++j) {
          sG[a][j] += G[3 * a + j];
          sGc[a] += G[3 * a + j] * c[j];
        }
    }
    double gc[3], ga[3];
    for (int j = 0; j < 3; ++j)  // dL/dc = -G^T b'
      gc[j] = -(G[j] * p.b[0] + G[3 + j] * p.b[1] + G[6 + j] * p.b[2]);
    for (int j = 0; j < 3; ++j)  // a = n / dist, c = K^-T a: dL/da = K^-1 dL/dc
      ga[j] = p.Ki[j][0] * gc[0] + p.Ki[j][1] * gc[1] + p.Ki[j][2] * gc[2];
    const double gan = ga[0] * q.n[0] + ga[1] * q.n[1] + ga[2] * q.n[2];
    const double g_dist = q.clamped ? 0.0 : -gan / (q.dist * q.dist);
    const double sgn = q.s > 0 ? 1.0 : (q.s < 0 ? -1.0 : 0.0);
    g_d[i] = (float)(g_dist * std::fabs(q.s));
    for (int j = 0; j < 3; ++j)
      g_n[3 * i + j] = (float)(ga[j] / q.dist + g_dist * d[i] * sgn * q.r[j]);
  }
  if (g_rel == nullptr) return;
  // A = Kn M K^-1: dL/dM = Kn^T sG K^-T; b' = Kn b: dL/db = -Kn^T sGc
  double T[3][3];  // Kn^T sG
  for (int a = 0; a < 3; ++a)
    for (int j = 0; j < 3; ++j) T[a][j] = p.Kn[0][a] * sG[0][j] + p.Kn[1][a] * sG[1][j] + p.Kn[2][a] * sG[2][j];
  for (int a = 0; a < 3; ++a) {
    for (int j = 0; j < 3; ++j)
      g_rel[3 * a + j] = T[a][0] * p.Ki[j][0] + T[a][1] * p.Ki[j][1] + T[a][2] * p.Ki[j][2];
    g_rel[9 + a] = -(p.Kn[0][a] * sGc[0] + p.Kn[1][a] * sGc[1] + p.Kn[2][a] * sGc[2]);
  }
}

}  // namespace triags
