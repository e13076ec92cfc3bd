// The TGGC neighbour observations (triags/losses/triangulation.py, tggc_loss, mode "consensus"),
// forward and reverse mode, one (pixel, neighbour) pair per inner iteration. For the reference
// point X_r of pixel p and neighbour j:
//   uv_j = pi_j(X_r), z_j its depth in j;
//   d_j = the neighbour's depth at uv_j, bilinear in inverse depth from the four taps around it;
//   X_j = C_j + (d_j / z_j) (X_r - C_j): the neighbour's own surface point on its ray through
//         X_r (the same point as backprojecting d_j at uv_j);
//   t = (X_j - C_r) . ray, Y_j = C_r + t ray: the point of the reference ray nearest to X_j;
//   o_j = pi_j(Y_j): the neighbour's observation of the reference pixel's surface point.
// The view is gated out (ok = 0) when uv_j leaves the image or z_j <= 0, when a tap is outside,
// non-positive or the taps differ by more than 1 + rel (a depth edge), when t <= 0 or Y_j is
// behind camera j, or when X_j projects back into the reference more than occ_px pixels away
// from the pixel (an occlusion). PyTorch definition: _project_many, _sample_depth_many,
// _backproject_many and the gating in tggc_loss; tests hold the two together. Arithmetic in
// double; inputs and outputs float32.
#include <algorithm>
#include <cmath>
#include <vector>

#include "losses_cpu.h"

namespace triags {
namespace {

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

// world-space gradient of (g_u, g_v) at camera-frame point Xc
inline void pix_grad(const View& v, const double Xc[3], double gu, double gv, double g[3]) {
  const double z = Xc[2];
  const double iz = 1.0 / z;
  const double gc[3] = {gu * v.fx * iz, (gu * v.sk + gv * v.fy) * iz,
                        -(gu * (v.fx * Xc[0] + v.sk * Xc[1]) + gv * v.fy * Xc[1]) * iz * iz};
  for (int i = 0; i < 3; ++i) g[i] = v.R[0][i] * gc[0] + v.R[1][i] * gc[1] + v.R[2][i] * gc[2];
}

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

inline Pair eval_pair(const View& nb, const float* map, const View& ref, const double Xr[3],
                      const double ray[3], const double uvr[2], double rel, double occ) {
  Pair p;
  p.ok = false;
  to_cam(nb, Xr, p.Xc);
  double u, v;
  pix(nb, p.Xc, u, v);
  const bool inside = u >= 0.5 && v >= 0.5 && u <= nb.W - 0.5 && v <= nb.H - 0.5;
  const double fu = u - 0.5, fv = v - 0.5;
  const double x0f = std::floor(fu), y0f = std::floor(fv);
  p.ax = fu - x0f;
  p.ay = fv - y0f;
  int64_t x0 = std::isfinite(x0f) ? (int64_t)std::max(std::min(x0f, 1e9), -1e9) : -1;
  int64_t y0 = std::isfinite(y0f) ? (int64_t)std::max(std::min(y0f, 1e9), -1e9) : -1;
  const bool taps_in = x0 >= 0 && x0 + 1 < nb.W && y0 >= 0 && y0 + 1 < nb.H;
  x0 = std::max<int64_t>(0, std::min<int64_t>(x0, std::max(nb.W - 2, 0)));
  y0 = std::max<int64_t>(0, std::min<int64_t>(y0, std::max(nb.H - 2, 0)));
  p.base = y0 * nb.W + x0;
  if (!(inside && p.Xc[2] > 0 && taps_in)) return p;
  const int64_t offs[4] = {0, 1, nb.W, nb.W + 1};
  double lo = 1e300, hi = -1e300, tap[4];
  for (int i = 0; i < 4; ++i) {
    tap[i] = map[p.base + offs[i]];
    lo = std::min(lo, tap[i]);
    hi = std::max(hi, tap[i]);
  }
  // (float) as the PyTorch gate, which compares float32 values
  if (!(lo > 0 && (float)hi <= (float)((1.0 + rel) * lo))) return p;
  const double w4[4] = {(1 - p.ax) * (1 - p.ay), p.ax * (1 - p.ay), (1 - p.ax) * p.ay, p.ax * p.ay};
  p.sinv = 0.0;
  for (int i = 0; i < 4; ++i) {
    p.inv[i] = 1.0 / tap[i];
    p.sinv += w4[i] * p.inv[i];
  }
  p.dj = 1.0 / p.sinv;
  p.q = p.dj / p.Xc[2];
  for (int i = 0; i < 3; ++i) p.Xj[i] = nb.C[i] + p.q * (Xr[i] - nb.C[i]);
  p.tt = 0.0;
  for (int i = 0; i < 3; ++i) p.tt += (p.Xj[i] - ref.C[i]) * ray[i];
  for (int i = 0; i < 3; ++i) p.Y[i] = ref.C[i] + p.tt * ray[i];
  to_cam(nb, p.Y, p.Yc);
  double Xjc[3], bu, bv;
  to_cam(ref, p.Xj, Xjc);
  pix(ref, Xjc, bu, bv);
  const double fb = std::sqrt((bu - uvr[0]) * (bu - uvr[0]) + (bv - uvr[1]) * (bv - uvr[1]));
  p.ok = p.tt > 0 && p.Yc[2] > 0 && fb < occ;
  return p;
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

}  // namespace

void tggc_observations(int64_t Pn, int k, const float* Xr, const float* ray, const float* uv,
                       const float* Kref, const float* Vref, const float* Ks, const float* Vs,
                       const int64_t* maps, const int* sizes, float rel, float occ_px, float* o,
                       float* Y, uint8_t* ok, int nt) {
  const View ref = load_view(Kref, Vref, 0, 0);
  const std::vector<View> nbs = load_neighbours(k, Ks, Vs, sizes);
#pragma omp parallel for schedule(static) num_threads(nt)
  for (int64_t p = 0; p < Pn; ++p) {
    double X[3], r[3], uvr[2];
    load_pixel(p, Xr, ray, uv, X, r, uvr);
    for (int j = 0; j < k; ++j) {
      const Pair q = eval_pair(nbs[j], reinterpret_cast<const float*>(maps[j]), ref, X, r, uvr, rel,
                               occ_px);
      const int64_t e = p * k + j;
      ok[e] = q.ok ? 1 : 0;
      if (q.ok) {
        double u, v;
        pix(nbs[j], q.Yc, u, v);
        o[2 * e] = (float)u;
        o[2 * e + 1] = (float)v;
        for (int i = 0; i < 3; ++i) Y[3 * e + i] = (float)q.Y[i];
      } else {  // gated out: the reference pixel and point (finite, and weighted 0 downstream)
        o[2 * e] = uv[2 * p];
        o[2 * e + 1] = uv[2 * p + 1];
        for (int i = 0; i < 3; ++i) Y[3 * e + i] = Xr[3 * p + i];
      }
    }
  }
}

// g_o (Pn, k, 2) -> g_Xr (Pn, 3), and per pair the gradient of the four taps g_taps (Pn, k, 4)
// with the flat index of the first tap, base (Pn, k) (taps at base + {0, 1, W, W + 1}).
void tggc_observations_backward(int64_t Pn, int k, const float* Xr, const float* ray,
                                const float* uv, const float* Kref, const float* Vref,
                                const float* Ks, const float* Vs, const int64_t* maps,
                                const int* sizes, float rel, float occ_px, const float* g_o,
                                float* g_Xr, float* g_taps, int64_t* base, int nt) {
  const View ref = load_view(Kref, Vref, 0, 0);
  const std::vector<View> nbs = load_neighbours(k, Ks, Vs, sizes);
#pragma omp parallel for schedule(static) num_threads(nt)
  for (int64_t p = 0; p < Pn; ++p) {
    double X[3], r[3], uvr[2];
    load_pixel(p, Xr, ray, uv, X, r, uvr);
    double gX[3] = {0, 0, 0};
    for (int j = 0; j < k; ++j) {
      const View& nb = nbs[j];
      const Pair q = eval_pair(nb, reinterpret_cast<const float*>(maps[j]), ref, X, r, uvr, rel, occ_px);
      const int64_t e = p * k + j;
      base[e] = q.base;
      for (int i = 0; i < 4; ++i) g_taps[4 * e + i] = 0.f;
      if (!q.ok) continue;
      // o = pi_j(Y)
      double gY[3];
      pix_grad(nb, q.Yc, g_o[2 * e], g_o[2 * e + 1], gY);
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
      for (int i = 0; i < 3; ++i) gX[i] += gz * nb.R[2][i];
      // d_j = 1 / sinv, sinv = sum_i w_i(ax, ay) / tap_i
      const double gs = -gdj * q.dj * q.dj;
      const double ax = q.ax, ay = q.ay;
      const double w4[4] = {(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay};
      for (int i = 0; i < 4; ++i) g_taps[4 * e + i] = (float)(-gs * w4[i] * q.inv[i] * q.inv[i]);
      const double gax = gs * (-(1 - ay) * q.inv[0] + (1 - ay) * q.inv[1] - ay * q.inv[2] + ay * q.inv[3]);
      const double gay = gs * (-(1 - ax) * q.inv[0] - ax * q.inv[1] + (1 - ax) * q.inv[2] + ax * q.inv[3]);
      // ax = u_j - 0.5 - floor(.), u_j = pi_j(X_r)
      double gU[3];
      pix_grad(nb, q.Xc, gax, gay, gU);
      for (int i = 0; i < 3; ++i) gX[i] += gU[i];
    }
    for (int i = 0; i < 3; ++i) g_Xr[3 * p + i] = (float)gX[i];
  }
}

}  // namespace triags
