// Math of the RaDe-GS rasterizer shared by the CPU kernels and the (later) CUDA kernels.
//
// Plain inline functions, no std:: containers and no torch types, so nvcc can compile them for
// the device. Most per-pixel and per-Gaussian functions are templates on the number type F:
// the CPU kernels instantiate them with a 16-lane GCC vector (one tile row, or sixteen
// Gaussians) and CUDA with float. Conventions are
// those of triags/render/__init__.py: pixel centres at +0.5, d = pixel - mean2d,
// power = -0.5 (A dx^2 + C dy^2) - B dx dy, alpha = min(0.99, o exp(power)), inverse plane depth
// affine in (u, v): 1/z = a u + b v + c, clamped to [lo, hi].
#pragma once

#include <cstdint>

#if defined(__CUDACC__)
#define TRIAGS_HD __host__ __device__ __forceinline__
#else
#define TRIAGS_HD inline __attribute__((always_inline))
#endif

namespace triags {

constexpr int kTile = 16;                   // tile side in pixels
constexpr float kAlphaMin = 1.0f / 255.0f;  // skip a Gaussian below this alpha
constexpr float kAlphaMax = 0.99f;          // alpha cap
constexpr float kTStop = 1e-4f;             // stop before T (1 - alpha) falls below this
constexpr float kMedianT = 0.5f;            // median: last contributor with T_before > 0.5
constexpr float kNormalEps = 1e-12f;        // floor of |sum w n| when normalising

// Per-Gaussian screen-space record the compositing loops read (one 64-byte cache line).
struct alignas(64) Splat {
  float mx, my;        // projected centre (pixels, continuous)
  float A, B, C;       // conic
  float o;             // opacity after filters
  float pa, pb, pc;    // inverse depth plane: 1/z = pa u + pb v + pc
  float lo, hi;        // clamp of the inverse depth
  float nx, ny, nz;    // camera-space unit normal (faces the camera)
  float y0, y1;        // rows (pixel-centre v) outside [y0, y1] cannot reach alpha >= 1/255
};

// Per-pixel outputs of the forward pass, which the backward pass reads back: one layout for the
// CPU and CUDA backends. Device pointers under CUDA, host pointers on the CPU.
struct ForwardOut {
  float* color;      // (HW, C)
  float* alpha;      // (HW)
  float* depth;      // (HW)
  float* median;     // (HW)
  float* normal;     // (HW, 3)
  float* t_final;    // (HW)
  float* nnorm;      // (HW): |sum w n| (unfloored)
  int32_t* last;     // (HW): 1 + list position of the last contributor (0: none)
  int32_t* medpos;   // (HW): list position of the median contributor (-1: none)
  int64_t* stats = nullptr;  // optional (3), CPU only: lanes of the rows that blended, pairs
                             // composited, all lanes evaluated
};

// Falloff exponent at offset (dx, dy).
// Number conversion; the CPU SIMD header specialises it for its vector types.
template <class To, class From>
TRIAGS_HD To cvt(From x) {
  return static_cast<To>(x);
}

template <class F>
TRIAGS_HD F falloff_power(F dx, F dy, float A, float B, float C) {
  return -0.5f * (A * dx * dx + C * dy * dy) - B * dx * dy;
}

// d power / d(dx), d power / d(dy).
template <class F>
TRIAGS_HD void falloff_power_grad(F dx, F dy, float A, float B, float C, F& gdx, F& gdy) {
  gdx = -(A * dx + B * dy);
  gdy = -(C * dy + B * dx);
}

// Half-height of the rows (in pixels) where alpha can reach kAlphaMin: the ellipse
// d^T Q d <= 2 ln(255 o) has |dy| <= sqrt(2 ln(255 o) Sigma_yy), Sigma_yy = A / det(conic).
// Returns a negative value when the Gaussian can never reach kAlphaMin.
TRIAGS_HD float alpha_extent_y(float A, float B, float C, float o) {
  float k = 2.0f * __builtin_logf(o / kAlphaMin);
  float det = A * C - B * B;
  if (!(k > 0.0f) || !(det > 0.0f)) return -1.0f;
  // The relative margin keeps the row cut conservative against rounding in the kernels.
  return __builtin_sqrtf(k * A / det) * 1.001f + 1e-3f;
}

// The Splat of Gaussian i from the projection's per-Gaussian arrays, with its row extent. Shared by
// the CPU pack loop and the CUDA pack kernel so both lay the record out identically.
TRIAGS_HD Splat make_splat(long long i, const float* means2d, const float* conic, const float* opac,
                           const float* plane, const float* bounds, const float* normal) {
  Splat s;
  s.mx = means2d[2 * i];
  s.my = means2d[2 * i + 1];
  s.A = conic[3 * i];
  s.B = conic[3 * i + 1];
  s.C = conic[3 * i + 2];
  s.o = opac[i];
  s.pa = plane[3 * i];
  s.pb = plane[3 * i + 1];
  s.pc = plane[3 * i + 2];
  s.lo = bounds[2 * i];
  s.hi = bounds[2 * i + 1];
  s.nx = normal[3 * i];
  s.ny = normal[3 * i + 1];
  s.nz = normal[3 * i + 2];
  const float ey = alpha_extent_y(s.A, s.B, s.C, s.o);
  // (my - my) == 0 exactly when my is finite (inf - inf and NaN give NaN); no math.h needed.
  if (ey < 0.0f || !(s.my - s.my == 0.0f)) {
    s.y0 = 1e30f;  // no row can be reached
    s.y1 = -1e30f;
  } else {
    s.y0 = s.my - ey;
    s.y1 = s.my + ey;
  }
  return s;
}

// Threshold k of the ellipse A dx^2 + 2B dx dy + C dy^2 <= k outside which alpha < 1/255,
// recovered from the (margin-inflated) row extent of the Splat so that it is conservative too.
TRIAGS_HD float alpha_ellipse_k(const Splat& s) {
  const float ey = 0.5f * (s.y1 - s.y0);
  return ey * ey * (s.A * s.C - s.B * s.B) / s.A;
}

// Whether the row at offset dy can hold a pixel centre in [xlo, xhi] (absolute u) with
// alpha >= 1/255: the row cuts the ellipse in u = mx - B dy / A +- sqrt(A k - det dy^2) / A.
// row_span gives that interval [xa, xb] itself (false when the row misses the ellipse).
TRIAGS_HD bool row_span(const Splat& s, float k, float dy, float& xa, float& xb) {
  const float det = s.A * s.C - s.B * s.B;
  const float disc = s.A * k - det * dy * dy;
  if (!(disc >= 0.0f)) return false;
  const float xc = s.mx - s.B * dy / s.A, half = __builtin_sqrtf(disc) / s.A + 1e-3f;
  xa = xc - half;
  xb = xc + half;
  return true;
}

TRIAGS_HD bool row_reaches(const Splat& s, float k, float dy, float xlo, float xhi) {
  float xa, xb;
  return row_span(s, k, dy, xa, xb) && xb >= xlo && xa <= xhi;
}

// Exact inverse depth of the max-density plane along the ray through (u, v), and whether the
// clamp is inactive (gradient passes only then; bounds inclusive, as torch.clamp).
template <class F, class M>
TRIAGS_HD F plane_inverse_depth(F u, F v, const Splat& s, M& unclamped) {
  F iz = s.pa * u + s.pb * v + s.pc;
  unclamped = (iz >= s.lo) & (iz <= s.hi);
  return iz;
}

// exp for x <= 0 accurate to ~2 ulp, branch-free so that it vectorises (F float or vector of
// float; I the matching int type). Range reduction x = n ln2 + r, |r| <= ln2/2, then a degree-7
// Taylor polynomial (error < 1e-8 relative) and 2^n built in the exponent bits.
template <class F, class I>
TRIAGS_HD F exp_neg(F x) {
  x = x < -87.0f ? F{} - 87.0f : x;  // exp(-87) ~ 1.6e-38: far below any alpha threshold
  F t = x * 1.4426950408889634f + 0.5f;
  // floor for t in (-126, 1]: truncate toward zero, then fix negative non-integers.
  I ti = cvt<I>(t);
  F tf = cvt<F>(ti);
  F n = tf > t ? tf - 1.0f : tf;
  F r = x - n * 0.693145751953125f;
  r = r - n * 1.428606765330187e-06f;
  F p = F{} + 1.0f / 5040.0f;
  p = p * r + 1.0f / 720.0f;
  p = p * r + 1.0f / 120.0f;
  p = p * r + 1.0f / 24.0f;
  p = p * r + 1.0f / 6.0f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  I e = (cvt<I>(n) + 127) << 23;
  F scale;
  __builtin_memcpy(&scale, &e, sizeof(F));
  return p * scale;
}


// ---------------------------------------------------------------------------------------------
// Per-Gaussian preprocessing: projection, EWA, 2D-filter opacity, conic, depth plane, normal, and
// the exact reverse-mode derivatives of all of it. Mirrors triags/render/projection.py.

struct Camera {
  float R[9];                // world-to-camera rotation, row-major
  float t[3];                // world-to-camera translation
  float fx, fy, cx, cy, sk;  // intrinsics, sk = K[0][1]
  float Ki[9];               // K^-1, row-major
  float lxp, lxn, lyp, lyn;  // screen clamp of the EWA Jacobian (x/z in [-lxn, lxp], ...)
  float near_plane, far_plane, kernel;
  int width, height;
};

// One Gaussian's projection, or (F a 16-lane vector, I its int vector) sixteen at once.
template <class F, class I>
struct ProjectedT {
  F u, v;          // projected centre
  F A, B, C;       // conic
  F o;             // opacity * 2D-filter factor
  F pa, pb, pc;    // inverse depth plane
  F lo, hi;        // inverse depth clamp
  F nx, ny, nz;    // normal
  F z;             // camera z of the centre
  I radius;        // 0: culled
  I rect[4];       // tiles [x0, y0, x1, y1)
};

// Lane-wise sqrt, floor and ceil of the number type; the CPU SIMD header specialises them for
// its vectors (the same correctly rounded operations, so every lane equals the float result).
template <class F>
TRIAGS_HD F sqrt_(F x) {
  return __builtin_sqrtf(x);
}
template <class F>
TRIAGS_HD F floor_(F x) {
  return __builtin_floorf(x);
}
template <class F>
TRIAGS_HD F ceil_(F x) {
  return __builtin_ceilf(x);
}

template <class F>
TRIAGS_HD void quat_rotmat(const F* q, F* R, F* qn) {
  const F inv = 1.0f / sqrt_(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  const F w = q[0] * inv, x = q[1] * inv, y = q[2] * inv, z = q[3] * inv;
  qn[0] = w; qn[1] = x; qn[2] = y; qn[3] = z;
  R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z); R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z); R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y); R[7] = 2 * (y * z + w * x); R[8] = 1 - 2 * (x * x + y * y);
}

// Intermediates shared by the forward and the backward pass (M: bool, or the vector's mask).
template <class F, class M>
struct ProjStateT {
  F tc[3];          // camera-space centre
  F zs;             // z, or 1 where culled (keeps the arithmetic finite)
  F txz, tyz;       // clamped x/z, y/z
  M cx_free, cy_free;  // the clamp is inactive
  F J[6];           // EWA Jacobian, 2x3 row-major
  F M_[9];          // Rw R(q)
  F qn[4];          // normalised quaternion
  F s2[3];          // squared scales
  F Sc[9];          // camera-space covariance
  F a0, b0, c0, det0, det1, coef;
  M coef_ok;
  F D[3];           // min(s^2) / s^2
  F m[3];           // ∝ Sigma_c^-1 t
  F mm, mnorm;
};

// Branch-free (selects only), so that the CPU runs it on sixteen Gaussians at once.
template <class F, class M>
TRIAGS_HD void project_state(const F* mean, const F* quat, const F* scale, const Camera& cam,
                             ProjStateT<F, M>& st) {
  const float* Rw = cam.R;
  for (int i = 0; i < 3; ++i)
    st.tc[i] = Rw[3 * i] * mean[0] + Rw[3 * i + 1] * mean[1] + Rw[3 * i + 2] * mean[2] + cam.t[i];
  const F z = st.tc[2];
  st.zs = z > cam.near_plane ? z : F{} + 1.0f;
  const F zs = st.zs;
  const F rx = st.tc[0] / zs, ry = st.tc[1] / zs;
  st.txz = rx < -cam.lxn ? F{} - cam.lxn : (rx > cam.lxp ? F{} + cam.lxp : rx);
  st.tyz = ry < -cam.lyn ? F{} - cam.lyn : (ry > cam.lyp ? F{} + cam.lyp : ry);
  st.cx_free = (rx >= -cam.lxn) & (rx <= cam.lxp);
  st.cy_free = (ry >= -cam.lyn) & (ry <= cam.lyp);
  st.J[0] = cam.fx / zs; st.J[1] = cam.sk / zs; st.J[2] = -(cam.fx * st.txz + cam.sk * st.tyz) / zs;
  st.J[3] = F{}; st.J[4] = cam.fy / zs; st.J[5] = -cam.fy * st.tyz / zs;
  F R[9];
  quat_rotmat(quat, R, st.qn);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      st.M_[3 * i + j] = Rw[3 * i] * R[j] + Rw[3 * i + 1] * R[3 + j] + Rw[3 * i + 2] * R[6 + j];
  F smin = F{} + 3.4e38f;
  for (int k = 0; k < 3; ++k) {
    st.s2[k] = scale[k] * scale[k];
    smin = st.s2[k] < smin ? st.s2[k] : smin;
  }
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      F a = F{};
      for (int k = 0; k < 3; ++k) a += st.M_[3 * i + k] * st.s2[k] * st.M_[3 * j + k];
      st.Sc[3 * i + j] = a;
    }
  F T[6];  // J Sc
  for (int r = 0; r < 2; ++r)
    for (int j = 0; j < 3; ++j)
      T[3 * r + j] = st.J[3 * r] * st.Sc[j] + st.J[3 * r + 1] * st.Sc[3 + j] +
                     st.J[3 * r + 2] * st.Sc[6 + j];
  st.a0 = T[0] * st.J[0] + T[1] * st.J[1] + T[2] * st.J[2];
  st.b0 = T[0] * st.J[3] + T[1] * st.J[4] + T[2] * st.J[5];
  st.c0 = T[3] * st.J[3] + T[4] * st.J[4] + T[5] * st.J[5];
  st.det0 = st.a0 * st.c0 - st.b0 * st.b0;
  const F a1 = st.a0 + cam.kernel, c1 = st.c0 + cam.kernel;
  st.det1 = a1 * c1 - st.b0 * st.b0;
  st.coef_ok = (st.det0 > 1e-6f) & (st.det1 > 1e-6f);
  const F d0c = st.det0 > 1e-6f ? st.det0 : F{} + 1e-6f;
  const F d1c = st.det1 > 1e-6f ? st.det1 : F{} + 1e-6f;
  st.coef = st.coef_ok ? sqrt_(d0c / (d1c + 1e-6f) + 1e-6f) : F{};
  // m = M D M^T t, D = min(s^2)/s^2 (the common factor cancels in the plane and the normal).
  F Mt[3];
  for (int k = 0; k < 3; ++k) {
    st.D[k] = smin / st.s2[k];
    Mt[k] = (st.M_[k] * st.tc[0] + st.M_[3 + k] * st.tc[1] + st.M_[6 + k] * st.tc[2]) * st.D[k];
  }
  for (int i = 0; i < 3; ++i)
    st.m[i] = st.M_[3 * i] * Mt[0] + st.M_[3 * i + 1] * Mt[1] + st.M_[3 * i + 2] * Mt[2];
  st.mm = st.m[0] * st.tc[0] + st.m[1] * st.tc[1] + st.m[2] * st.tc[2];
  st.mnorm = sqrt_(st.m[0] * st.m[0] + st.m[1] * st.m[1] + st.m[2] * st.m[2]);
}

// The tiles (x0, y0, x1, y1), half-open and clamped to the grid, that a footprint of the given
// pixel radius around pixel centre (u, v) touches. Monotone in radius: a larger radius gives a
// rectangle holding the smaller one's (what a conservative cull relies on).
template <class F, class I>
TRIAGS_HD void tile_rect(F u, F v, F radius, const Camera& cam, I rect[4]) {
  const int gx = (cam.width + kTile - 1) / kTile, gy = (cam.height + kTile - 1) / kTile;
  const F px = u - 0.5f, py = v - 0.5f;
  const F rf[4] = {floor_((px - radius) / kTile), floor_((py - radius) / kTile),
                   floor_((px + radius + kTile - 1) / kTile),
                   floor_((py + radius + kTile - 1) / kTile)};
  const float lim[4] = {(float)gx, (float)gy, (float)gx, (float)gy};
  for (int k = 0; k < 4; ++k) {
    const F r = rf[k] < 0.0f ? F{} : (rf[k] > lim[k] ? F{} + lim[k] : rf[k]);
    rect[k] = r == r ? cvt<I>(r) : I{};  // NaN -> 0
  }
}

template <class F, class I, class M>
TRIAGS_HD void project_forward(const F* mean, const F* quat, const F* scale, F opacity,
                               const Camera& cam, ProjectedT<F, I>& out) {
  ProjStateT<F, M> st;
  project_state(mean, quat, scale, cam, st);
  const F x = st.tc[0], y = st.tc[1], z = st.tc[2], zs = st.zs;
  out.u = (cam.fx * x + cam.sk * y) / zs + cam.cx;
  out.v = cam.fy * y / zs + cam.cy;
  out.z = z;
  const F a1 = st.a0 + cam.kernel, c1 = st.c0 + cam.kernel;
  const F det1s = st.det1 > 0.0f ? st.det1 : F{} + 1.0f;
  out.A = c1 / det1s;
  out.B = -st.b0 / det1s;
  out.C = a1 / det1s;
  out.o = opacity * st.coef;
  for (int j = 0; j < 3; ++j) {
    const F p = st.m[0] * cam.Ki[j] + st.m[1] * cam.Ki[3 + j] + st.m[2] * cam.Ki[6 + j];
    (&out.pa)[j] = p / st.mm;
  }
  out.nx = -st.m[0] / st.mnorm;
  out.ny = -st.m[1] / st.mnorm;
  out.nz = -st.m[2] / st.mnorm;
  const F smax = scale[0] > scale[1] ? (scale[0] > scale[2] ? scale[0] : scale[2])
                                     : (scale[1] > scale[2] ? scale[1] : scale[2]);
  const F zhi = z - 3.0f * smax, zlo = z + 3.0f * smax;
  out.hi = 1.0f / (zhi > cam.near_plane ? zhi : F{} + cam.near_plane);
  out.lo = 1.0f / (zlo > cam.near_plane ? zlo : F{} + cam.near_plane);
  const F mid = 0.5f * (a1 + c1);
  const F disc = mid * mid - st.det1;
  const F lam = mid + sqrt_(disc > 0.1f ? disc : F{} + 0.1f);
  const F radius = ceil_(3.0f * sqrt_(lam > 0.0f ? lam : F{}));
  tile_rect(out.u, out.v, radius, cam, out.rect);
  const I area = (out.rect[2] - out.rect[0]) * (out.rect[3] - out.rect[1]);
  const M visible = (z > cam.near_plane) & (z <= cam.far_plane) & (st.det1 > 0.0f) &
                    st.coef_ok & (area > 0);
  out.radius = visible ? cvt<I>(radius) : I{};
  for (int k = 0; k < 4; ++k) out.rect[k] = visible ? out.rect[k] : I{};
}


// Gradient of one Gaussian's projected quantities back to its inputs and the camera pose.
// g holds dL/d(u, v, A, B, C, o, pa, pb, pc, nx, ny, nz). Writes dL/dmean (3), dL/dquat (4,
// w.r.t. the unnormalised input), dL/dscale (3), dL/dopacity and adds to dL/dRw (9, row-major)
// and dL/dt (3).
template <class F, class M>
TRIAGS_HD void project_backward(const F* mean, const F* quat, const F* scale, F opacity,
                                const Camera& cam, const F* g, F* g_mean, F* g_quat, F* g_scale,
                                F* g_opac, F* g_Rw, F* g_tw) {
  ProjStateT<F, M> st;
  project_state(mean, quat, scale, cam, st);
  const F x = st.tc[0], y = st.tc[1], zs = st.zs;
  const F gu = g[0], gv = g[1], gA = g[2], gB = g[3], gC = g[4], go = g[5];
  F gt[3] = {F{}, F{}, F{}};

  // Opacity and the 2D-filter factor.
  *g_opac = go * st.coef;
  const F g_coef = go * opacity;
  // (each branch computed and selected: a discarded lane may hold inf or NaN)
  const F den = st.det1 + 1e-6f;
  const F h = g_coef * 0.5f / st.coef;
  const F g_det0 = st.coef_ok ? h / den : F{};
  F g_det1 = st.coef_ok ? -h * st.det0 / (den * den) : F{};
  // Conic = adj(cov2 + kI) / det1.
  const F a1 = st.a0 + cam.kernel, c1 = st.c0 + cam.kernel, b0 = st.b0;
  const M pos = st.det1 > 0.0f;
  const F id = 1.0f / st.det1;
  g_det1 = pos ? g_det1 + -(gA * c1 - gB * b0 + gC * a1) * id * id : g_det1;
  F g_a0 = pos ? gC * id + g_det1 * c1 : F{};
  F g_c0 = pos ? gA * id + g_det1 * a1 : F{};
  F g_b0 = pos ? -gB * id - 2.0f * g_det1 * b0 : F{};
  g_a0 += g_det0 * st.c0;
  g_c0 += g_det0 * st.a0;
  g_b0 += -2.0f * g_det0 * b0;
  // cov2 = J Sc J^T with G2 = [[g_a0, g_b0/2], [g_b0/2, g_c0]].
  const F G2[4] = {g_a0, 0.5f * g_b0, 0.5f * g_b0, g_c0};
  F GJ[6];  // G2 J (2x3)
  for (int r = 0; r < 2; ++r)
    for (int j = 0; j < 3; ++j) GJ[3 * r + j] = G2[2 * r] * st.J[j] + G2[2 * r + 1] * st.J[3 + j];
  F gSc[9];  // J^T G2 J
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) gSc[3 * i + j] = st.J[i] * GJ[j] + st.J[3 + i] * GJ[3 + j];
  F gJ[6];  // 2 G2 J Sc
  for (int r = 0; r < 2; ++r)
    for (int j = 0; j < 3; ++j)
      gJ[3 * r + j] = 2.0f * (GJ[3 * r] * st.Sc[j] + GJ[3 * r + 1] * st.Sc[3 + j] +
                              GJ[3 * r + 2] * st.Sc[6 + j]);
  // Sc = M diag(s2) M^T: dM = 2 gSc M diag(s2); ds2_k = (M^T gSc M)_kk.
  F gM[9];
  F gMS[9];  // gSc M
  for (int i = 0; i < 3; ++i)
    for (int k = 0; k < 3; ++k)
      gMS[3 * i + k] = gSc[3 * i] * st.M_[k] + gSc[3 * i + 1] * st.M_[3 + k] +
                       gSc[3 * i + 2] * st.M_[6 + k];
  F gs2[3];
  for (int k = 0; k < 3; ++k) {
    gs2[k] = st.M_[k] * gMS[k] + st.M_[3 + k] * gMS[3 + k] + st.M_[6 + k] * gMS[6 + k];
    for (int i = 0; i < 3; ++i) gM[3 * i + k] = 2.0f * gMS[3 * i + k] * st.s2[k];
  }
  // Plane p = Ki^T m / mm and normal n = -m/|m|.
  F pl[3];
  for (int j = 0; j < 3; ++j)
    pl[j] = (st.m[0] * cam.Ki[j] + st.m[1] * cam.Ki[3 + j] + st.m[2] * cam.Ki[6 + j]) / st.mm;
  const F* gp = g + 6;
  const F* gn = g + 9;
  const F gpp = gp[0] * pl[0] + gp[1] * pl[1] + gp[2] * pl[2];
  F nrm[3] = {-st.m[0] / st.mnorm, -st.m[1] / st.mnorm, -st.m[2] / st.mnorm};
  const F gnn = gn[0] * nrm[0] + gn[1] * nrm[1] + gn[2] * nrm[2];
  F gm[3];
  for (int i = 0; i < 3; ++i) {
    const F kg = cam.Ki[3 * i] * gp[0] + cam.Ki[3 * i + 1] * gp[1] + cam.Ki[3 * i + 2] * gp[2];
    gm[i] = (kg - gpp * st.tc[i]) / st.mm - (gn[i] - gnn * nrm[i]) / st.mnorm;
    gt[i] += -gpp * st.m[i] / st.mm;
  }
  // m = M D M^T t.
  F Mtt[3], Mtg[3];
  for (int k = 0; k < 3; ++k) {
    Mtt[k] = st.M_[k] * st.tc[0] + st.M_[3 + k] * st.tc[1] + st.M_[6 + k] * st.tc[2];
    Mtg[k] = st.M_[k] * gm[0] + st.M_[3 + k] * gm[1] + st.M_[6 + k] * gm[2];
  }
  for (int i = 0; i < 3; ++i) {
    gt[i] += st.M_[3 * i] * st.D[0] * Mtg[0] + st.M_[3 * i + 1] * st.D[1] * Mtg[1] +
             st.M_[3 * i + 2] * st.D[2] * Mtg[2];
    for (int k = 0; k < 3; ++k)
      gM[3 * i + k] += (gm[i] * Mtt[k] + st.tc[i] * Mtg[k]) * st.D[k];
  }
  for (int k = 0; k < 3; ++k) {
    const F gD = Mtg[k] * Mtt[k];
    // D_k = min(s2) / s2_k with min(s2) held constant (it cancels exactly).
    gs2[k] += -gD * st.D[k] / st.s2[k];
    g_scale[k] = 2.0f * scale[k] * gs2[k];
  }
  // J(t): entries fx/z, sk/z, -(fx txz + sk tyz)/z, fy/z, -fy tyz/z.
  const F iz = 1.0f / zs, iz2 = iz * iz;
  F gz = -(cam.fx * gJ[0] + cam.sk * gJ[1] + cam.fy * gJ[4]) * iz2 +
             ((cam.fx * st.txz + cam.sk * st.tyz) * gJ[2] + cam.fy * st.tyz * gJ[5]) * iz2;
  const F g_txz = -cam.fx * gJ[2] * iz;
  const F g_tyz = -(cam.sk * gJ[2] + cam.fy * gJ[5]) * iz;
  gt[0] = st.cx_free ? gt[0] + g_txz * iz : gt[0];
  gz = st.cx_free ? gz - g_txz * st.txz * iz : gz;
  gt[1] = st.cy_free ? gt[1] + g_tyz * iz : gt[1];
  gz = st.cy_free ? gz - g_tyz * st.tyz * iz : gz;
  // Projected centre.
  gt[0] += gu * cam.fx * iz;
  gt[1] += (gu * cam.sk + gv * cam.fy) * iz;
  gz -= (gu * (cam.fx * x + cam.sk * y) + gv * cam.fy * y) * iz2;
  gt[2] += gz;
  const M front = st.tc[2] > cam.near_plane;  // zs is a constant behind it
  for (int k = 0; k < 3; ++k) gt[k] = front ? gt[k] : F{};
  // t = Rw mean + tw; M = Rw R.
  F R[9], qn[4];
  quat_rotmat(quat, R, qn);
  F gR[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      gR[3 * i + j] = cam.R[i] * gM[j] + cam.R[3 + i] * gM[3 + j] + cam.R[6 + i] * gM[6 + j];
      g_Rw[3 * i + j] += gM[3 * i] * R[3 * j] + gM[3 * i + 1] * R[3 * j + 1] +
                         gM[3 * i + 2] * R[3 * j + 2] + gt[i] * mean[j];
    }
  for (int j = 0; j < 3; ++j) {
    g_mean[j] = cam.R[j] * gt[0] + cam.R[3 + j] * gt[1] + cam.R[6 + j] * gt[2];
    g_tw[j] += gt[j];
  }
  // R(qn) -> qn -> q.
  const F w = qn[0], qx = qn[1], qy = qn[2], qz = qn[3];
  F gq[4];
  gq[0] = 2.0f * (-qz * gR[1] + qy * gR[2] + qz * gR[3] - qx * gR[5] - qy * gR[6] + qx * gR[7]);
  gq[1] = 2.0f * (qy * gR[1] + qz * gR[2] + qy * gR[3] - 2.0f * qx * gR[4] - w * gR[5] +
                  qz * gR[6] + w * gR[7] - 2.0f * qx * gR[8]);
  gq[2] = 2.0f * (-2.0f * qy * gR[0] + qx * gR[1] + w * gR[2] + qx * gR[3] + qz * gR[5] -
                  w * gR[6] + qz * gR[7] - 2.0f * qy * gR[8]);
  gq[3] = 2.0f * (-2.0f * qz * gR[0] - w * gR[1] + qx * gR[2] + w * gR[3] - 2.0f * qz * gR[4] +
                  qy * gR[5] + qx * gR[6] + qy * gR[7]);
  const F qnorm = sqrt_(quat[0] * quat[0] + quat[1] * quat[1] + quat[2] * quat[2] +
                        quat[3] * quat[3]);
  const F dq = gq[0] * qn[0] + gq[1] * qn[1] + gq[2] * qn[2] + gq[3] * qn[3];
  for (int k = 0; k < 4; ++k) g_quat[k] = (gq[k] - dq * qn[k]) / qnorm;
}

}  // namespace triags
