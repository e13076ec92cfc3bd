// PGSR's NCC term, fused: every reference pixel's square patch is read from the reference grey
// image and, through that pixel's plane-induced homography, from the neighbour's; the patch score
// is clamp(1 - cc^2, 0, 2). Sampling is grid_sample's (bilinear, zero padding, pixel i centred at
// i + 0.5), so the scores equal the PyTorch definition in triags/losses/multiview.py. The
// backward is analytic and reaches the homographies only: the grey images are photos.
#include <omp.h>

#include <cmath>
#include <cstdint>

#include "losses_cpu.h"

namespace triags {
namespace {

struct Gray {
  const float* p;
  int W, H;
  float at(int x, int y) const {
    return (x >= 0 && x < W && y >= 0 && y < H) ? p[(int64_t)y * W + x] : 0.0f;
  }
};

// Bilinear sample at continuous (x, y) and, if gx is given, its derivatives in x and y.
inline float sample(const Gray& im, float x, float y, float* gx, float* gy) {
  const float fx = x - 0.5f, fy = y - 0.5f;
  // far outside (or not finite): every tap is padding; also keeps the int casts defined
  if (!(fx > -2.0f && fx < (float)im.W + 1.0f && fy > -2.0f && fy < (float)im.H + 1.0f)) {
    if (gx) *gx = *gy = 0.0f;
    return 0.0f;
  }
  const float x0f = std::floor(fx), y0f = std::floor(fy);
  const float ax = fx - x0f, ay = fy - y0f;
  const int x0 = (int)x0f, y0 = (int)y0f;
  float v00, v10, v01, v11;
  if (x0 >= 0 && y0 >= 0 && x0 + 1 < im.W && y0 + 1 < im.H) {  // all four taps inside
    const float* r0 = im.p + (int64_t)y0 * im.W + x0;
    v00 = r0[0];
    v10 = r0[1];
    v01 = r0[im.W];
    v11 = r0[im.W + 1];
  } else {
    v00 = im.at(x0, y0);
    v10 = im.at(x0 + 1, y0);
    v01 = im.at(x0, y0 + 1);
    v11 = im.at(x0 + 1, y0 + 1);
  }
  if (gx) {
    *gx = (1.0f - ay) * (v10 - v00) + ay * (v11 - v01);
    *gy = (1.0f - ax) * (v01 - v00) + ax * (v11 - v10);
  }
  return (1.0f - ay) * ((1.0f - ax) * v00 + ax * v10) + ay * ((1.0f - ax) * v01 + ax * v11);
}

constexpr float kHomEps = 1e-10f;  // added to the homogeneous w, as the PyTorch definition
constexpr float kCCEps = 1e-8f;    // added to var_r * var_n
constexpr int kMaxPatch = 15 * 15;

struct Patch {
  float ref[kMaxPatch], nb[kMaxPatch];
  float ph[kMaxPatch][2];  // the reference points in render pixels
  float q[kMaxPatch][3];   // their homogeneous images in the neighbour
  float dx[kMaxPatch], dy[kMaxPatch];  // the neighbour image's derivatives there (backward)
};

// Samples of patch i; returns the raw score 1 - cc^2 and the sums the backward needs.
inline float fill(int64_t i, const float* H, const float* uv, const Gray& ref, const Gray& nb,
                  float s_r, float s_n, int r, Patch& pt, double* sums, bool grads) {
  const float* h = H + 9 * i;
  const float u = uv[2 * i], v = uv[2 * i + 1];
  // a patch on pixel centres of a same-size grey image reads the reference at whole pixels:
  // the bilinear weights are 0 and the sample is the pixel itself (bit for bit)
  const float cu = u * s_r - 0.5f, cv = v * s_r - 0.5f;
  const bool direct = s_r == 1.0f && cu == std::floor(cu) && cv == std::floor(cv) &&
                      std::fabs(cu) < 1e8f && std::fabs(cv) < 1e8f;
  const int iu = direct ? (int)cu : 0, iv = direct ? (int)cv : 0;
  int k = 0;
  for (int oy = -r; oy <= r; ++oy)
    for (int ox = -r; ox <= r; ++ox, ++k) {
      const float gxr = u * s_r + (float)ox, gyr = v * s_r + (float)oy;
      const float px = s_r == 1.0f ? gxr : gxr / s_r, py = s_r == 1.0f ? gyr : gyr / s_r;
      const float q0 = h[0] * px + h[1] * py + h[2];
      const float q1 = h[3] * px + h[4] * py + h[5];
      const float q2 = h[6] * px + h[7] * py + h[8];
      const float w = q2 + kHomEps;
      pt.ph[k][0] = px;
      pt.ph[k][1] = py;
      pt.q[k][0] = q0;
      pt.q[k][1] = q1;
      pt.q[k][2] = w;
      pt.ref[k] = direct ? ref.at(iu + ox, iv + oy) : sample(ref, gxr, gyr, nullptr, nullptr);
      pt.nb[k] = grads ? sample(nb, q0 / w * s_n, q1 / w * s_n, &pt.dx[k], &pt.dy[k])
                       : sample(nb, q0 / w * s_n, q1 / w * s_n, nullptr, nullptr);
    }
  const int S = k;
  // double sums: var = sum x^2 - (sum x)^2 / n cancels badly in float32 on flat patches
  double sr = 0, sn = 0, srn = 0, srr = 0, snn = 0;
  for (int j = 0; j < S; ++j) {
    sr += pt.ref[j];
    sn += pt.nb[j];
    srn += (double)pt.ref[j] * pt.nb[j];
    srr += (double)pt.ref[j] * pt.ref[j];
    snn += (double)pt.nb[j] * pt.nb[j];
  }
  const double n = (double)S;
  const double cross = srn - sn / n * sr;
  const double var_r = srr - sr / n * sr;
  const double var_n = snn - sn / n * sn;
  const double den = var_r * var_n + kCCEps;
  sums[0] = sr;
  sums[1] = sn;
  sums[2] = cross;
  sums[3] = var_r;
  sums[4] = den;
  return (float)(1.0 - cross * cross / den);
}

}  // namespace

void ncc_forward(int64_t P, const float* H, const float* uv, const float* ref_gray, int ref_w,
                 int ref_h, const float* nb_gray, int nb_w, int nb_h, float s_r, float s_n,
                 int radius, float* score, int nthreads) {
  const Gray ref{ref_gray, ref_w, ref_h}, nb{nb_gray, nb_w, nb_h};
#pragma omp parallel num_threads(nthreads)
  {
    Patch pt;
    double sums[5];
#pragma omp for schedule(static)
    for (int64_t i = 0; i < P; ++i) {
      const float raw = fill(i, H, uv, ref, nb, s_r, s_n, radius, pt, sums, false);
      score[i] = std::min(std::max(raw, 0.0f), 2.0f);
    }
  }
}

void ncc_backward(int64_t P, const float* H, const float* uv, const float* ref_gray, int ref_w,
                  int ref_h, const float* nb_gray, int nb_w, int nb_h, float s_r, float s_n,
                  int radius, const float* g_score, float* g_H, int nthreads) {
  const Gray ref{ref_gray, ref_w, ref_h}, nb{nb_gray, nb_w, nb_h};
#pragma omp parallel num_threads(nthreads)
  {
    Patch pt;
    double sums[5];
#pragma omp for schedule(static)
    for (int64_t i = 0; i < P; ++i) {
      float* gh = g_H + 9 * i;
      for (int j = 0; j < 9; ++j) gh[j] = 0.0f;
      const float g = g_score[i];
      if (g == 0.0f) continue;
      const float raw = fill(i, H, uv, ref, nb, s_r, s_n, radius, pt, sums, true);
      if (!(raw >= 0.0f && raw <= 2.0f)) continue;  // clamped: no gradient (torch.clamp's rule)
      const double sr = sums[0], sn = sums[1], cross = sums[2], var_r = sums[3], den = sums[4];
      const int S = (2 * radius + 1) * (2 * radius + 1);
      const float mr = (float)(sr / S), mn = (float)(sn / S);
      // d(raw)/d(nb_k) = -(2 cross (r_k - sr/n) / den - cross^2 var_r (2 nb_k - 2 sn/n) / den^2)
      const float a = (float)(-2.0 * cross / den);
      const float b = (float)(2.0 * cross * cross * var_r / (den * den));
      for (int k = 0; k < S; ++k) {
        const float gn = g * (a * (pt.ref[k] - mr) + b * (pt.nb[k] - mn));
        const float w = pt.q[k][2];
        const float gpx = gn * pt.dx[k] * s_n, gpy = gn * pt.dy[k] * s_n;  // d/d(nb point)
        const float gq0 = gpx / w, gq1 = gpy / w;
        const float gq2 = -(gpx * pt.q[k][0] + gpy * pt.q[k][1]) / (w * w);
        const float px = pt.ph[k][0], py = pt.ph[k][1];
        gh[0] += gq0 * px;
        gh[1] += gq0 * py;
        gh[2] += gq0;
        gh[3] += gq1 * px;
        gh[4] += gq1 * py;
        gh[5] += gq1;
        gh[6] += gq2 * px;
        gh[7] += gq2 * py;
        gh[8] += gq2;
      }
    }
  }
}

}  // namespace triags
