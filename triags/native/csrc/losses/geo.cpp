// PGSR's forward-backward reprojection error (triags/losses/multiview.py, forward_backward),
// fused, forward and reverse mode, eight reference pixels at a time. For pixel (u, v) with
// reference depth d:
//   X   = d K^-1 (u, v, 1)             the surface point in the reference camera frame;
//   Xn  = M X + b                       the same point in the neighbour's frame (M = Rn R^T,
//                                       b = tn - M t), projected to (un, vn);
//   zn  = 1 / bilinear(1 / Dn)(un, vn)  the neighbour's depth there, interpolated in inverse
//                                       depth (grid_sample: border padding for the values,
//                                       every weighted tap positive);
//   Xb  = M^T (zn Kn^-1 (un, vn, 1) - b) the neighbour's surface point, back in the reference
//                                       frame, projected to (ub, vb);
//   err = |(ub, vb) - (u, v)|, zero where the pixel is not valid (d, the depth in the
//         neighbour and zn above min_depth, (un, vn) at least half a pixel inside, taps full).
// The backward reaches d and the neighbour's depth map (four taps per pixel) and, when asked,
// the relative pose (M, b), summed over the pixels; the intrinsics are constants here (the
// PyTorch definition runs when they carry gradient). Double inside.
#include <cmath>
#include <cstdint>

#include "../cpu/simd.h"
#include "losses_cpu.h"

namespace triags {
namespace {

struct Rig {
  double fx, fy, cx, cy, sk;      // reference intrinsics
  double nfx, nfy, ncx, ncy, nsk;  // neighbour intrinsics
  double M[3][3], b[3];
};

inline Rig load_rig(const float* K, const float* V, const float* Kn, const float* Vn) {
  Rig r;
  r.fx = K[0], r.sk = K[1], r.cx = K[2], r.fy = K[4], r.cy = K[5];
  r.nfx = Kn[0], r.nsk = Kn[1], r.ncx = Kn[2], r.nfy = Kn[4], r.ncy = Kn[5];
  relative_pose(V, Vn, r.M, r.b);
  return r;
}

// Gradient of (g_u, g_v) at the pixel of camera-frame point X (intrinsics f, s, with z != 0).
inline void pix_grad(double fx, double fy, double sk, const double X[3], double gu, double gv,
                     double g[3]) {
  const double iz = 1.0 / X[2];
  g[0] = gu * fx * iz;
  g[1] = (gu * sk + gv * fy) * iz;
  g[2] = -(gu * (fx * X[0] + sk * X[1]) + gv * fy * X[1]) * iz * iz;
}

struct Eval {
  bool valid;
  double err;
  double r[3], X[3], Xn[3], un, vn, ax, ay, inv[4], zn, rn[3], Xb[3], ub, vb;
  int64_t idx[4];  // the taps' flat indices (border-clamped)
  bool pos[4];
};

// The forward of eight pixels at once, in double vectors (lanes past the pixels hold d = 0, so
// they are invalid); a pixel's Eval is read back with lane(). A lane that fails a test keeps
// computing on finite stand-ins and comes out invalid; the taps are read lane by lane.
struct Eval8 {
  v8l valid;
  v8d err, r0, r1, X[3], Xn[3], un, vn, ax, ay, inv[4], zn, rn0, rn1, Xb[3], ub, vb;
  int64_t idx[4][8];
  bool pos[4][8];

  Eval lane(int l) const {
    Eval e;
    e.valid = valid[l] != 0;
    e.err = err[l];
    e.r[0] = r0[l], e.r[1] = r1[l], e.r[2] = 1.0;
    e.rn[0] = rn0[l], e.rn[1] = rn1[l], e.rn[2] = 1.0;
    for (int i = 0; i < 3; ++i) e.X[i] = X[i][l], e.Xn[i] = Xn[i][l], e.Xb[i] = Xb[i][l];
    e.un = un[l], e.vn = vn[l], e.ax = ax[l], e.ay = ay[l], e.zn = zn[l];
    e.ub = ub[l], e.vb = vb[l];
    for (int q = 0; q < 4; ++q) e.inv[q] = inv[q][l], e.idx[q] = idx[q][l], e.pos[q] = pos[q][l];
    return e;
  }
};

inline v8d zsafe8(v8d z) { return select(vabs(z) < 1e-12, v8d{} + 1e-12, z); }

inline void eval8(const Rig& g, const double* uu, const double* vv, const double* dd,
                  const float* Dn, int Wn, int Hn, double min_depth, Eval8& e) {
  v8d u, v, d;
  __builtin_memcpy(&u, uu, sizeof(v8d));
  __builtin_memcpy(&v, vv, sizeof(v8d));
  __builtin_memcpy(&d, dd, sizeof(v8d));
  const v8d y = (v - g.cy) / g.fy;
  e.r0 = (u - g.cx - g.sk * y) / g.fx;
  e.r1 = y;
  e.X[0] = d * e.r0, e.X[1] = d * e.r1, e.X[2] = d * 1.0;
  for (int i = 0; i < 3; ++i)
    e.Xn[i] = g.M[i][0] * e.X[0] + g.M[i][1] * e.X[1] + g.M[i][2] * e.X[2] + g.b[i];
  const v8d z = zsafe8(e.Xn[2]);
  e.un = g.nfx * e.Xn[0] / z + g.nsk * e.Xn[1] / z + g.ncx;
  e.vn = g.nfy * e.Xn[1] / z + g.ncy;
  const v8l inside = (d > min_depth) & (e.Xn[2] > min_depth) & (e.un >= 0.5) &
                     (e.un <= Wn - 0.5) & (e.vn >= 0.5) & (e.vn <= Hn - 0.5);
  const v8d fu = e.un - 0.5, fv = e.vn - 0.5;
  const v8d x0f = floor_(fu), y0f = floor_(fv);
  e.ax = fu - x0f;
  e.ay = fv - y0f;
  const v8d w4[4] = {(1 - e.ax) * (1 - e.ay), e.ax * (1 - e.ay), (1 - e.ax) * e.ay,
                     e.ax * e.ay};
  // the taps, lane by lane (outside lanes read nothing and keep finite values)
  alignas(64) double full_a[8], sinv_a[8];
  for (int l = 0; l < 8; ++l) {
    full_a[l] = 0.0;
    sinv_a[l] = 1.0;
    for (int q = 0; q < 4; ++q) e.idx[q][l] = 0, e.pos[q][l] = false, e.inv[q][l] = 0.0;
    if (!inside[l]) continue;
    const int64_t x0 = (int64_t)x0f[l], y0 = (int64_t)y0f[l];
    const int64_t xs[2] = {x0, x0 + 1}, ys[2] = {y0, y0 + 1};
    double full = 0.0, sinv = 0.0;
    for (int q = 0; q < 4; ++q) {
      const int64_t xq = xs[q & 1], yq = ys[q >> 1];
      const bool in = xq >= 0 && xq < Wn && yq >= 0 && yq < Hn;
      const int64_t xc = xq < 0 ? 0 : (xq >= Wn ? Wn - 1 : xq);
      const int64_t yc = yq < 0 ? 0 : (yq >= Hn ? Hn - 1 : yq);
      e.idx[q][l] = yc * Wn + xc;
      const double t = Dn[e.idx[q][l]];
      e.pos[q][l] = t > 0.0;
      e.inv[q][l] = e.pos[q][l] ? 1.0 / t : 0.0;
      if (in && e.pos[q][l]) full += w4[q][l];
      sinv += w4[q][l] * e.inv[q][l];
    }
    full_a[l] = full;
    sinv_a[l] = sinv;
  }
  v8d full, sinv;
  __builtin_memcpy(&full, full_a, sizeof(v8d));
  __builtin_memcpy(&sinv, sinv_a, sizeof(v8d));
  const v8l taps_ok = inside & (full > 1.0 - 1e-6) & (sinv > 0.0);
  e.zn = 1.0 / select(taps_ok, sinv, v8d{} + 1.0);
  const v8d yn = (e.vn - g.ncy) / g.nfy;
  e.rn0 = (e.un - g.ncx - g.nsk * yn) / g.nfx;
  e.rn1 = yn;
  const v8d q[3] = {e.zn * e.rn0 - g.b[0], e.zn * e.rn1 - g.b[1], e.zn * 1.0 - g.b[2]};
  for (int i = 0; i < 3; ++i) e.Xb[i] = g.M[0][i] * q[0] + g.M[1][i] * q[1] + g.M[2][i] * q[2];
  const v8d zb = zsafe8(e.Xb[2]);
  e.ub = g.fx * e.Xb[0] / zb + g.sk * e.Xb[1] / zb + g.cx;
  e.vb = g.fy * e.Xb[1] / zb + g.cy;
  e.valid = taps_ok & (e.zn > min_depth);
  e.err = select(e.valid, sqrt_((e.ub - u) * (e.ub - u) + (e.vb - v) * (e.vb - v)), v8d{});
}

// Eight pixels' inputs from pixel b on (n <= 8 of them), in double.
inline void load8(int64_t b, int n, const float* uv, const float* d, double* u, double* v,
                  double* dd) {
  for (int l = 0; l < 8; ++l) {
    const bool on = l < n;
    u[l] = on ? uv[2 * (b + l)] : 0.5;
    v[l] = on ? uv[2 * (b + l) + 1] : 0.5;
    dd[l] = on ? d[b + l] : 0.0;
  }
}

// Every block of eight pixels in parallel: its forward, handed to f(b, n, u, v, e) (pixels
// b .. b + n, their coordinates u, v in double).
template <class Fn>
void each_block8(int64_t P, const float* uv, const float* d, const Rig& g, const float* Dn,
                 int Wn, int Hn, double min_depth, int nthreads, Fn&& f) {
#pragma omp parallel for num_threads(nthreads) schedule(static)
  for (int64_t b = 0; b < P; b += 8) {
    const int n = (int)(P - b < 8 ? P - b : 8);
    alignas(64) double u[8], v[8], dd[8];
    load8(b, n, uv, d, u, v, dd);
    Eval8 e;
    eval8(g, u, v, dd, Dn, Wn, Hn, min_depth, e);
    f(b, n, u, v, e);
  }
}

}  // namespace

void geo_forward(int64_t P, const float* uv, const float* d, const float* K, const float* V,
                 const float* Kn, const float* Vn, const float* Dn, int Wn, int Hn,
                 float min_depth, float* err, uint8_t* valid, int nthreads) {
  const Rig g = load_rig(K, V, Kn, Vn);
  each_block8(P, uv, d, g, Dn, Wn, Hn, min_depth, nthreads,
              [&](int64_t b, int n, const double*, const double*, const Eval8& e) {
                for (int l = 0; l < n; ++l) {
                  err[b + l] = e.valid[l] ? (float)e.err[l] : 0.0f;
                  valid[b + l] = e.valid[l] != 0;
                }
              });
}

void geo_backward(int64_t P, const float* uv, const float* d, const float* K, const float* V,
                  const float* Kn, const float* Vn, const float* Dn, int Wn, int Hn,
                  float min_depth, const float* g_err, float* g_d, float* g_Dn, double* g_rel,
                  int nthreads) {
  const Rig g = load_rig(K, V, Kn, Vn);
  for (int64_t i = 0; i < (int64_t)Wn * Hn; ++i) g_Dn[i] = 0.0f;
  // per pixel in parallel, the taps' gradients added afterwards in pixel order (no races, the
  // same sums for any thread count); the pose's per pixel too, for the same reason
  float* taps = new float[4 * P + 1];
  int64_t* where = new int64_t[4 * P + 1];
  double* rel = g_rel != nullptr ? new double[12 * P + 1] : nullptr;
  each_block8(P, uv, d, g, Dn, Wn, Hn, min_depth, nthreads,
              [&](int64_t b, int n, const double* u8, const double* v8, const Eval8& e8) {
    for (int l = 0; l < n; ++l) {
      const int64_t p = b + l;
      if (rel != nullptr)
        for (int i = 0; i < 12; ++i) rel[12 * p + i] = 0.0;
      g_d[p] = 0.0f;
      for (int q = 0; q < 4; ++q) taps[4 * p + q] = 0.0f, where[4 * p + q] = -1;
      const double gerr = g_err[p];
      if (gerr == 0.0) continue;
      const double u = u8[l], v = v8[l];
      // |.| at 0: no gradient (as torch's norm)
      if (!e8.valid[l] || !(e8.err[l] > 0.0)) continue;
      const Eval e = e8.lane(l);
      const double gub = gerr * (e.ub - u) / e.err, gvb = gerr * (e.vb - v) / e.err;
      double gXb[3];
      pix_grad(g.fx, g.fy, g.sk, e.Xb, gub, gvb, gXb);
      double gq[3];  // Xb = M^T q  ->  g_q = M g_Xb
      for (int i = 0; i < 3; ++i)
        gq[i] = g.M[i][0] * gXb[0] + g.M[i][1] * gXb[1] + g.M[i][2] * gXb[2];
      // q = zn rn - b; rn = ((un - ncx - nsk yn) / nfx, yn, 1), yn = (vn - ncy) / nfy
      const double gzn = gq[0] * e.rn[0] + gq[1] * e.rn[1] + gq[2];
      const double grx = e.zn * gq[0], gry = e.zn * gq[1] - e.zn * gq[0] * g.nsk / g.nfx;
      double gun = grx / g.nfx, gvn = gry / g.nfy;
      // zn = 1 / sinv, sinv = sum w_q(ax, ay) inv_q
      const double gs = -gzn * e.zn * e.zn;
      const double ax = e.ax, ay = e.ay;
      const double w4[4] = {(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay};
      const double* iv = e.inv;
      gun += gs * ((1 - ay) * (iv[1] - iv[0]) + ay * (iv[3] - iv[2]));
      gvn += gs * ((1 - ax) * (iv[2] - iv[0]) + ax * (iv[3] - iv[1]));
      for (int q = 0; q < 4; ++q) {
        if (!e.pos[q]) continue;  // inv = 0 there, a constant
        const double t = Dn[e.idx[q]];
        taps[4 * p + q] = (float)(-gs * w4[q] / (t * t));
        where[4 * p + q] = e.idx[q];
      }
      // (un, vn) = pi_n(Xn), Xn = M X + b, X = d r
      double gXn[3];
      pix_grad(g.nfx, g.nfy, g.nsk, e.Xn, gun, gvn, gXn);
      double gd = 0.0;
      for (int j = 0; j < 3; ++j) {
        const double gX = g.M[0][j] * gXn[0] + g.M[1][j] * gXn[1] + g.M[2][j] * gXn[2];
        gd += gX * e.r[j];
      }
      g_d[p] = (float)gd;
      if (rel == nullptr) continue;
      // Xn = M X + b; q = zn rn - b; Xb = M^T q
      double* gr = rel + 12 * p;
      for (int a = 0; a < 3; ++a) {
        const double qa = e.zn * e.rn[a] - g.b[a];
        for (int j = 0; j < 3; ++j) gr[3 * a + j] = gXn[a] * e.X[j] + qa * gXb[j];
        gr[9 + a] = gXn[a] - gq[a];
      }
    }
  });
  for (int64_t i = 0; i < 4 * P; ++i)
    if (where[i] >= 0) g_Dn[where[i]] += taps[i];
  if (rel != nullptr) {
    for (int i = 0; i < 12; ++i) g_rel[i] = 0.0;
    for (int64_t p = 0; p < P; ++p)
      for (int i = 0; i < 12; ++i) g_rel[i] += rel[12 * p + i];
    delete[] rel;
  }
  delete[] taps;
  delete[] where;
}

}  // namespace triags
