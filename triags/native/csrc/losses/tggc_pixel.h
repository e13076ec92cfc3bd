// Per-pixel pieces of the TGGC term, shared by the batched kernels (tggc_obs.cpp,
// consensus.cpp) and the fused loss (tggc_loss.cpp): a neighbour's observation of a reference
// point and its reverse mode, and the conditioned normal-equation solve, its re-weighting and
// its reverse mode. See those files for the arithmetic they define.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "../cpu/simd.h"

namespace triags {
namespace tggc {

struct View {
  double R[3][3], t[3], fx, fy, cx, cy, sk, C[3];
  int W, H;
};

inline View load_view(const float* K, const float* V, int W, int H) {
  View v;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) v.R[i][j] = V[4 * i + j];
    v.t[i] = V[4 * i + 3];
  }
  v.fx = K[0];
  v.sk = K[1];
  v.cx = K[2];
  v.fy = K[4];
  v.cy = K[5];
  for (int i = 0; i < 3; ++i)  // C = -R^T t
    v.C[i] = -(v.R[0][i] * v.t[0] + v.R[1][i] * v.t[1] + v.R[2][i] * v.t[2]);
  v.W = W;
  v.H = H;
  return v;
}

inline void to_cam(const View& v, const double X[3], double Xc[3]) {
  for (int i = 0; i < 3; ++i)
    Xc[i] = v.R[i][0] * X[0] + v.R[i][1] * X[1] + v.R[i][2] * X[2] + v.t[i];
}

// pixel of a camera-frame point (z clamped away from 0 as cameras.project does)
inline void pix(const View& v, const double Xc[3], double& u, double& w) {
  const double z = std::fabs(Xc[2]) < 1e-12 ? 1e-12 : Xc[2];
  u = v.fx * Xc[0] / z + v.sk * Xc[1] / z + v.cx;
  w = v.fy * Xc[1] / z + v.cy;
}

// camera-frame gradient of (g_u, g_v) at camera-frame point Xc
inline void pix_grad_cam(const View& v, const double Xc[3], double gu, double gv, double gc[3]) {
  const double iz = 1.0 / Xc[2];
  gc[0] = gu * v.fx * iz;
  gc[1] = (gu * v.sk + gv * v.fy) * iz;
  gc[2] = -(gu * (v.fx * Xc[0] + v.sk * Xc[1]) + gv * v.fy * Xc[1]) * iz * iz;
}

// world-space gradient R^T g of a camera-frame gradient g
inline void to_world(const View& v, const double gc[3], double g[3]) {
  for (int i = 0; i < 3; ++i) g[i] = v.R[0][i] * gc[0] + v.R[1][i] * gc[1] + v.R[2][i] * gc[2];
}

// Gradient with respect to a view's [R | t] (world to camera), accumulated.
struct CamGrad {
  double R[3][3] = {}, t[3] = {};
  // Xc = R X + t with camera-frame gradient gc
  void add_point(const double gc[3], const double X[3]) {
    for (int a = 0; a < 3; ++a) {
      for (int b = 0; b < 3; ++b) R[a][b] += gc[a] * X[b];
      t[a] += gc[a];
    }
  }
  // the centre C = -R^T t with world gradient gC
  void add_centre(const View& v, const double gC[3]) {
    for (int a = 0; a < 3; ++a) {
      double s = 0.0;
      for (int b = 0; b < 3; ++b) {
        R[a][b] -= v.t[a] * gC[b];
        s += v.R[a][b] * gC[b];
      }
      t[a] -= s;
    }
  }
  void add_to(double* out) const {  // (3, 4) row-major
    for (int a = 0; a < 3; ++a) {
      for (int b = 0; b < 3; ++b) out[4 * a + b] += R[a][b];
      out[4 * a + 3] += t[a];
    }
  }
};

// Everything the forward computes for one pair; the backward recomputes it.
struct Pair {
  bool ok;
  double Xc[3];      // X_r in camera j
  double ax, ay;     // bilinear weights
  double inv[4];     // 1 / taps
  double sinv, dj;   // interpolated inverse depth, depth
  double q;          // d_j / z_j
  double Xj[3], Y[3], Yc[3], tt;
  int64_t base;      // y0 * W + x0 (clamped into the map)
};

// Up to eight neighbour views and their depth maps as structure of arrays: eval_pairs runs a
// pixel's pairs with a whole group in each vector operation. Unused lanes repeat lane 0.
struct ViewGroup {
  v8d R[3][3], t[3], fx, fy, cx, cy, sk, C[3], W, H;
  v8l Wl, Hl;
  const float* map[8];
  int n;
};

inline std::vector<ViewGroup> group_views(const std::vector<View>& nbs, const int64_t* maps) {
  const int k = (int)nbs.size();
  std::vector<ViewGroup> gs((k + 7) / 8);
  for (int gi = 0; gi < (int)gs.size(); ++gi) {
    ViewGroup& g = gs[gi];
    g.n = std::min(8, k - 8 * gi);
    for (int l = 0; l < 8; ++l) {
      const int j = 8 * gi + (l < g.n ? l : 0);
      const View& v = nbs[j];
      for (int a = 0; a < 3; ++a) {
        for (int b = 0; b < 3; ++b) g.R[a][b][l] = v.R[a][b];
        g.t[a][l] = v.t[a];
        g.C[a][l] = v.C[a];
      }
      g.fx[l] = v.fx, g.fy[l] = v.fy, g.cx[l] = v.cx, g.cy[l] = v.cy, g.sk[l] = v.sk;
      g.W[l] = v.W, g.H[l] = v.H, g.Wl[l] = v.W, g.Hl[l] = v.H;
      g.map[l] = reinterpret_cast<const float*>(maps[j]);
    }
  }
  return gs;
}

// The pairs of reference point Xr (unit ray, pixel uvr) with every view of group g, written
// to out[0 .. g.n): the neighbour observation of tggc_obs.cpp, lane by lane. Pixel of a
// camera-frame point as cameras.project (z clamped away from 0); a failed gate leaves ok
// false and only Xc, ax, ay and base set.
inline void eval_pairs(const ViewGroup& g, const View& ref, const double Xr[3],
                       const double ray[3], const double uvr[2], double rel, double occ,
                       Pair* out) {
  v8d Xc[3];
  for (int i = 0; i < 3; ++i)
    Xc[i] = g.R[i][0] * Xr[0] + g.R[i][1] * Xr[1] + g.R[i][2] * Xr[2] + g.t[i];
  const v8d z = select(vabs(Xc[2]) < 1e-12, v8d{} + 1e-12, Xc[2]);
  const v8d u = g.fx * Xc[0] / z + g.sk * Xc[1] / z + g.cx;
  const v8d v = g.fy * Xc[1] / z + g.cy;
  const v8l inside = (u >= 0.5) & (v >= 0.5) & (u <= g.W - 0.5) & (v <= g.H - 0.5);
  const v8d fu = u - 0.5, fv = v - 0.5;
  const v8d x0f = floor_(fu), y0f = floor_(fv);
  const v8d ax = fu - x0f, ay = fv - y0f;
  // the tap's column and row: clamped to +-1e9, -1 where not finite (defined int conversion)
  auto index = [](v8d f) {
    const v8l fin = vabs(f) <= 1.7976931348623157e308;  // false for NaN and +-inf
    const v8d c =
        select(fin, select(f < -1e9, v8d{} - 1e9, select(f > 1e9, v8d{} + 1e9, f)), v8d{} - 1.0);
    return __builtin_convertvector(c, v8l);
  };
  v8l x0 = index(x0f), y0 = index(y0f);
  const v8l taps_in = (x0 >= 0) & (x0 + 1 < g.Wl) & (y0 >= 0) & (y0 + 1 < g.Hl);
  const v8l xmax = select(g.Wl - 2 > 0, g.Wl - 2, v8l{});
  const v8l ymax = select(g.Hl - 2 > 0, g.Hl - 2, v8l{});
  x0 = select(x0 < 0, v8l{}, select(x0 > xmax, xmax, x0));
  y0 = select(y0 < 0, v8l{}, select(y0 > ymax, ymax, y0));
  const v8l base = y0 * g.Wl + x0;
  const v8l reads = inside & (Xc[2] > 0.0) & taps_in;
  alignas(64) double tp[4][8];
  for (int l = 0; l < 8; ++l) {
    if (l < g.n && reads[l]) {
      const float* m = g.map[l] + base[l];
      const int64_t W = g.Wl[l];
      tp[0][l] = m[0], tp[1][l] = m[1], tp[2][l] = m[W], tp[3][l] = m[W + 1];
    } else {
      tp[0][l] = tp[1][l] = tp[2][l] = tp[3][l] = 1.0;  // keeps the lane's arithmetic finite
    }
  }
  v8d tap[4], lo = v8d{} + 1e300, hi = v8d{} - 1e300;
  for (int i = 0; i < 4; ++i) {
    __builtin_memcpy(&tap[i], tp[i], sizeof(v8d));
    lo = select(tap[i] < lo, tap[i], lo);
    hi = select(hi < tap[i], tap[i], hi);
  }
  // (float) as the PyTorch gate, which compares float32 values
  const v8f hif = __builtin_convertvector(hi, v8f);
  const v8f lof = __builtin_convertvector((1.0 + rel) * lo, v8f);
  const v8l gate = reads & (lo > 0.0) & __builtin_convertvector((v8i)(hif <= lof), v8l);
  const v8d w4[4] = {(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay};
  v8d inv[4], sinv = v8d{};
  for (int i = 0; i < 4; ++i) {
    inv[i] = 1.0 / tap[i];
    sinv += w4[i] * inv[i];
  }
  const v8d dj = 1.0 / sinv;
  const v8d q = dj / Xc[2];
  v8d Xj[3], Y[3], Yc[3], Xjc[3], tt = v8d{};
  for (int i = 0; i < 3; ++i) Xj[i] = g.C[i] + q * (Xr[i] - g.C[i]);
  for (int i = 0; i < 3; ++i) tt += (Xj[i] - ref.C[i]) * ray[i];
  for (int i = 0; i < 3; ++i) Y[i] = ref.C[i] + tt * ray[i];
  for (int i = 0; i < 3; ++i) {
    Yc[i] = g.R[i][0] * Y[0] + g.R[i][1] * Y[1] + g.R[i][2] * Y[2] + g.t[i];
    Xjc[i] = ref.R[i][0] * Xj[0] + ref.R[i][1] * Xj[1] + ref.R[i][2] * Xj[2] + ref.t[i];
  }
  const v8d zr = select(vabs(Xjc[2]) < 1e-12, v8d{} + 1e-12, Xjc[2]);
  const v8d bu = ref.fx * Xjc[0] / zr + ref.sk * Xjc[1] / zr + ref.cx;
  const v8d bv = ref.fy * Xjc[1] / zr + ref.cy;
  const v8d fb = sqrt_((bu - uvr[0]) * (bu - uvr[0]) + (bv - uvr[1]) * (bv - uvr[1]));
  const v8l ok = gate & (tt > 0.0) & (Yc[2] > 0.0) & (fb < occ);
  for (int l = 0; l < g.n; ++l) {
    Pair& p = out[l];
    p.ok = ok[l] != 0;
    for (int i = 0; i < 3; ++i) p.Xc[i] = Xc[i][l];
    p.ax = ax[l];
    p.ay = ay[l];
    p.base = base[l];
    if (!p.ok) continue;
    for (int i = 0; i < 4; ++i) p.inv[i] = inv[i][l];
    p.sinv = sinv[l];
    p.dj = dj[l];
    p.q = q[l];
    p.tt = tt[l];
    for (int i = 0; i < 3; ++i) {
      p.Xj[i] = Xj[i][l];
      p.Y[i] = Y[i][l];
      p.Yc[i] = Yc[i][l];
    }
  }
}

// The pairs of a reference point with all k neighbours, group by group (out[0 .. k)).
inline void eval_all_pairs(const std::vector<ViewGroup>& gs, const View& ref, const double Xr[3],
                           const double ray[3], const double uvr[2], double rel, double occ,
                           Pair* out) {
  for (std::size_t gi = 0; gi < gs.size(); ++gi)
    eval_pairs(gs[gi], ref, Xr, ray, uvr, rel, occ, out + 8 * gi);
}

inline std::vector<View> load_neighbours(int k, const float* Ks, const float* Vs, const int* sizes) {
  std::vector<View> nbs(k);
  for (int j = 0; j < k; ++j) nbs[j] = load_view(Ks + 9 * j, Vs + 16 * j, sizes[2 * j], sizes[2 * j + 1]);
  return nbs;
}

// reference point, unit ray and pixel of pixel p, in double
inline void load_pixel(int64_t p, const float* Xr, const float* ray, const float* uv, double X[3],
                       double r[3], double uvr[2]) {
  for (int i = 0; i < 3; ++i) {
    X[i] = Xr[3 * p + i];
    r[i] = ray[3 * p + i];
  }
  uvr[0] = uv[2 * p];
  uvr[1] = uv[2 * p + 1];
}

// Reverse mode of eval_pair followed by o = pi_j(Y) for an ok pair: (g_u, g_v) of o to the
// reference point (accumulated into gX) and the four taps (written to g_taps). With cam set,
// also to the neighbour's [R | t] (cam->nb) and to the reference centre and unit ray
// (cam->gCr, cam->gray), which the consensus treats as constants of the pixel otherwise.
struct PairCamGrad {
  CamGrad* nb;
  double* gCr;
  double* gray;
  const double* Cr;
};

inline void pair_backward(const View& nb, const Pair& q, const double X[3], const double r[3],
                          double gu, double gv, double gX[3], float g_taps[4],
                          const PairCamGrad* cam = nullptr) {
  // o = pi_j(Y), Yc = R_j Y + t_j
  double gcY[3], gY[3];
  pix_grad_cam(nb, q.Yc, gu, gv, gcY);
  to_world(nb, gcY, gY);
  // Y = C_r + t ray; t = (X_j - C_r) . ray  ->  g_Xj = (g_Y . ray) ray
  const double gt = gY[0] * r[0] + gY[1] * r[1] + gY[2] * r[2];
  const double gXj[3] = {gt * r[0], gt * r[1], gt * r[2]};
  // X_j = C_j + q (X_r - C_j)
  double gq = 0.0;
  for (int i = 0; i < 3; ++i) {
    gX[i] += q.q * gXj[i];
    gq += gXj[i] * (X[i] - nb.C[i]);
  }
  // q = d_j / z_j, z_j = R_j[2] . X_r + t_j[2]
  const double z = q.Xc[2];
  const double gdj = gq / z;
  const double gz = -gq * q.dj / (z * z);
  // d_j = 1 / sinv, sinv = sum_i w_i(ax, ay) / tap_i
  const double gs = -gdj * q.dj * q.dj;
  const double ax = q.ax, ay = q.ay;
  const double w4[4] = {(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay};
  for (int i = 0; i < 4; ++i) g_taps[i] = (float)(-gs * w4[i] * q.inv[i] * q.inv[i]);
  const double gax = gs * (-(1 - ay) * q.inv[0] + (1 - ay) * q.inv[1] - ay * q.inv[2] + ay * q.inv[3]);
  const double gay = gs * (-(1 - ax) * q.inv[0] - ax * q.inv[1] + (1 - ax) * q.inv[2] + ax * q.inv[3]);
  // ax = u_j - 0.5 - floor(.), u_j = pi_j(X_r); with z_j, the camera-frame gradient of X_r in j
  double gcU[3], gU[3];
  pix_grad_cam(nb, q.Xc, gax, gay, gcU);
  gcU[2] += gz;
  to_world(nb, gcU, gU);
  for (int i = 0; i < 3; ++i) gX[i] += gU[i];
  if (cam == nullptr) return;
  cam->nb->add_point(gcY, q.Y);
  cam->nb->add_point(gcU, X);
  const double gCj[3] = {(1 - q.q) * gXj[0], (1 - q.q) * gXj[1], (1 - q.q) * gXj[2]};
  cam->nb->add_centre(nb, gCj);
  for (int i = 0; i < 3; ++i) {
    cam->gCr[i] += gY[i] - gt * r[i];
    cam->gray[i] += q.tt * gY[i] + gt * (q.Xj[i] - cam->Cr[i]);
  }
}

struct Rows {
  double r[2][4];
  double p3[4];  // the third row of P_v T_p (what du and dv multiply)
  double n2;     // squared Frobenius norm of the 2x4 block
};

// Conditioned DLT rows of observation (u, v) in view P (3x4 row-major, float).
inline Rows conditioned_rows(const float* P, const double X0[3], double s, double u, double v) {
  double Pc[3][4];
  for (int i = 0; i < 3; ++i) {
    const float* row = P + 4 * i;
    Pc[i][0] = s * row[0];
    Pc[i][1] = s * row[1];
    Pc[i][2] = s * row[2];
    Pc[i][3] = row[0] * X0[0] + row[1] * X0[1] + row[2] * X0[2] + row[3];
  }
  Rows R;
  R.n2 = 0.0;
  for (int k = 0; k < 4; ++k) {
    R.r[0][k] = u * Pc[2][k] - Pc[0][k];
    R.r[1][k] = v * Pc[2][k] - Pc[1][k];
    R.p3[k] = Pc[2][k];
    R.n2 += R.r[0][k] * R.r[0][k] + R.r[1][k] * R.r[1][k];
  }
  R.n2 = std::max(R.n2, 1e-60);  // dlt_rows clamps the norm at 1e-30
  return R;
}

// The rows of every view of a pixel with a positive weight: they stay the same through the
// re-weighted solves and the backward, which only change the weights.
inline void build_rows(int V, const float* P, const float* O, const float* w, const double X0[3],
                       double s, Rows* R) {
  for (int v = 0; v < V; ++v)
    if (w[v] > 0.f) R[v] = conditioned_rows(P + 12 * v, X0, s, O[2 * v], O[2 * v + 1]);
}

// The solve of rows R (from build_rows with weights positive wherever w is); returns false for
// a singular 3x3 block (as _solve3's test). Only the entries it reads (M[:3, :3], symmetric,
// and M[:3, 3]) are accumulated.
inline bool solve_rows(int V, const Rows* R, const float* w, double x[3], double Minv[3][3]) {
  double M[3][4] = {};
  for (int v = 0; v < V; ++v) {
    const double wv = std::max((double)w[v], 0.0);
    if (wv == 0.0) continue;
    const double c = wv / R[v].n2;
    for (int j = 0; j < 2; ++j) {
      const double* r = R[v].r[j];
      for (int a = 0; a < 3; ++a) {
        const double cr = c * r[a];
        for (int b = a; b < 4; ++b) M[a][b] += cr * r[b];
      }
    }
  }
  M[1][0] = M[0][1];
  M[2][0] = M[0][2];
  M[2][1] = M[1][2];
  const double c0[3] = {M[1][1] * M[2][2] - M[1][2] * M[2][1], M[1][2] * M[2][0] - M[1][0] * M[2][2],
                        M[1][0] * M[2][1] - M[1][1] * M[2][0]};
  const double det = M[0][0] * c0[0] + M[0][1] * c0[1] + M[0][2] * c0[2];
  const double tr = (std::fabs(M[0][0]) + std::fabs(M[1][1]) + std::fabs(M[2][2])) / 3.0;
  if (!(std::fabs(det) > 1e-10 * tr * tr * tr)) {
    x[0] = x[1] = x[2] = 0.0;
    return false;
  }
  // inverse of the symmetric 3x3 block by cofactors
  const double idet = 1.0 / det;
  Minv[0][0] = c0[0] * idet;
  Minv[0][1] = (M[0][2] * M[2][1] - M[0][1] * M[2][2]) * idet;
  Minv[0][2] = (M[0][1] * M[1][2] - M[0][2] * M[1][1]) * idet;
  Minv[1][0] = c0[1] * idet;
  Minv[1][1] = (M[0][0] * M[2][2] - M[0][2] * M[2][0]) * idet;
  Minv[1][2] = (M[0][2] * M[1][0] - M[0][0] * M[1][2]) * idet;
  Minv[2][0] = c0[2] * idet;
  Minv[2][1] = (M[0][1] * M[2][0] - M[0][0] * M[2][1]) * idet;
  Minv[2][2] = (M[0][0] * M[1][1] - M[0][1] * M[1][0]) * idet;
  for (int a = 0; a < 3; ++a)
    x[a] = Minv[a][0] * M[0][3] + Minv[a][1] * M[1][3] + Minv[a][2] * M[2][3];
  return true;
}

// The re-weighted solve of one pixel (consensus_irls) on its rows R (built with w_in): wp the
// last solve's weights (written), Y (V - 1, 3) the views' points on the reference ray. Returns
// the last solve's success; x and Minv are its solution and inverse.
inline bool irls_rows(int V, const Rows* R, const float* w_in, float* wp, const float X0f[3],
                      float s, const float* Y, float scale, int iters, double x[3],
                      double Minv[3][3]) {
  for (int v = 0; v < V; ++v) wp[v] = w_in[v];
  bool good = solve_rows(V, R, wp, x, Minv);
  for (int it = 0; it < iters; ++it) {
    float xf[3] = {(float)x[0], (float)x[1], (float)x[2]};
    const float xx = xf[0] * xf[0] + xf[1] * xf[1] + xf[2] * xf[2];
    const bool use = good && xx < 1e12f;
    float Xs[3];
    for (int a = 0; a < 3; ++a) Xs[a] = X0f[a] - s * (use ? xf[a] : 0.0f);
    for (int v = 1; v < V; ++v) {
      const float* y = Y + 3 * (v - 1);
      const float e0 = Xs[0] - y[0], e1 = Xs[1] - y[1], e2 = Xs[2] - y[2];
      const float r = std::sqrt(e0 * e0 + e1 * e1 + e2 * e2) / scale;
      wp[v] = w_in[v] / (1.0f + r * r);
    }
    good = solve_rows(V, R, wp, x, Minv);
  }
  return good;
}

// Reverse mode of a successful solve on rows R (x, Minv from solve_rows with the weights wp):
// g_x (3) to g_O (V, 2); rows of zero-weight views get 0. gP, when given, accumulates the
// gradient with respect to the views' projection matrices P (V, 3, 4), with X, s the pixel's
// conditioning.
inline void solve_backward_rows(int V, const Rows* Rs, const float* Op, const float* wp,
                                const double X[3], double s, const double x[3],
                                const double Minv[3][3], const double g_x[3], float* gOp,
                                double* gP = nullptr) {
  for (int k = 0; k < 2 * V; ++k) gOp[k] = 0.f;
  // x = M33^-1 m: with lam = M33^-1 g_x, dL/dM33 = -lam x^T and dL/dm = lam; G holds dL/dM
  // for the entries the solve reads (M[:3, :3] and M[:3, 3]), zero elsewhere. Its rank one
  // form is used directly: with beta = r[3] - x . r[:3] and gamma = lam . r[:3] for a row r,
  // G r = beta (lam, 0), G^T r = gamma (-x, 1) and r^T G r = beta gamma.
  double lam[3];
  for (int a = 0; a < 3; ++a) lam[a] = Minv[a][0] * g_x[0] + Minv[a][1] * g_x[1] + Minv[a][2] * g_x[2];
  for (int v = 0; v < V; ++v) {
    const double wv = std::max((double)wp[v], 0.0);
    if (wv == 0.0) continue;
    const Rows& R = Rs[v];
    // T = wv / n2 * sum_j r_j^T G r_j; dT/dr_i = wv/n2 (G + G^T) r_i - 2 wv T' r_i / n2^2
    double beta[2], gamma[2];
    for (int j = 0; j < 2; ++j) {
      const double* r = R.r[j];
      beta[j] = r[3] - (x[0] * r[0] + x[1] * r[1] + x[2] * r[2]);
      gamma[j] = lam[0] * r[0] + lam[1] * r[1] + lam[2] * r[2];
    }
    const double quad = beta[0] * gamma[0] + beta[1] * gamma[1];
    const double c1 = wv / R.n2, c2 = 2.0 * wv * quad / (R.n2 * R.n2);
    double gPc[3][4] = {};  // of P_v T_p
    for (int j = 0; j < 2; ++j) {
      double gr[4];
      for (int a = 0; a < 3; ++a)
        gr[a] = c1 * (beta[j] * lam[a] - gamma[j] * x[a]) - c2 * R.r[j][a];
      gr[3] = c1 * gamma[j] - c2 * R.r[j][3];
      // r_j = o_j P3 - P_j: d r_j / d o_j = P3
      gOp[2 * v + j] =
          (float)(gr[0] * R.p3[0] + gr[1] * R.p3[1] + gr[2] * R.p3[2] + gr[3] * R.p3[3]);
      if (gP == nullptr) continue;
      for (int a = 0; a < 4; ++a) {
        gPc[2][a] += Op[2 * v + j] * gr[a];
        gPc[j][a] -= gr[a];
      }
    }
    if (gP == nullptr) continue;
    // P_v T_p = [s P[:, :3], P[:, :3] X0 + P[:, 3]] (T_p a constant of the pixel)
    double* out = gP + 12 * v;
    for (int i = 0; i < 3; ++i) {
      for (int a = 0; a < 3; ++a) out[4 * i + a] += s * gPc[i][a] + X[a] * gPc[i][3];
      out[4 * i + 3] += gPc[i][3];
    }
  }
}

}  // namespace tggc
}  // namespace triags
