// Math of the RaDe-GS rasterizer shared by the CPU kernels and the (later) CUDA kernels.
//
// Plain inline functions, no std:: containers and no torch types, so nvcc can compile them for
// the device. Most per-pixel functions are templates on the number type F: the CPU kernels
// instantiate them with a 16-lane GCC vector (one tile row) and CUDA with float. Conventions are
// those of triags/render/__init__.py: pixel centres at +0.5, d = pixel - mean2d,
// power = -0.5 (A dx^2 + C dy^2) - B dx dy, alpha = min(0.99, o exp(power)), inverse plane depth
// affine in (u, v): 1/z = a u + b v + c, clamped to [lo, hi].
#pragma once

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

}  // namespace triags
