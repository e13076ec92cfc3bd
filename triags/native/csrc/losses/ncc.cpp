// PGSR's NCC term, fused: every reference pixel's square patch is read from the reference grey
// image and, through that pixel's plane-induced homography, from the neighbour's; the patch score
// is clamp(1 - cc^2, 0, 2). Sampling is grid_sample's (bilinear, zero padding, pixel i centred at
// i + 0.5), so the scores equal the PyTorch definition in triags/losses/multiview.py. The
// backward is analytic and reaches the homographies only: the grey images are photos.
#include <omp.h>

#include <cmath>
#include <cstdint>

#include "../cpu/simd.h"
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

// Bilinear samples at 16 continuous points (x, y) and, if gx is given, their derivatives in x
// and y. A tap outside the image reads 0; a point far outside (or not finite) reads 0 with
// zero derivatives.
inline void sample16(const Gray& im, v16f x, v16f y, float* out, float* gx, float* gy) {
  v16f fx = x - 0.5f, fy = y - 0.5f;
  const v16i near = (fx > -2.0f) & (fx < (float)im.W + 1.0f) & (fy > -2.0f) &
                    (fy < (float)im.H + 1.0f);
  // far lanes read nothing; zeroing them keeps the int conversions defined
  fx = select(near, fx, v16f{});
  fy = select(near, fy, v16f{});
  const v16f x0f = floor_(fx), y0f = floor_(fy);
  const v16f ax = fx - x0f, ay = fy - y0f;
  const v16i x0 = cvt<v16i, v16f>(x0f), y0 = cvt<v16i, v16f>(y0f);
  const v16i cx0 = (x0 >= 0) & (x0 < im.W), cx1 = (x0 >= -1) & (x0 + 1 < im.W);
  const v16i cy0 = near & (y0 >= 0) & (y0 < im.H), cy1 = near & (y0 >= -1) & (y0 + 1 < im.H);
  const v16i i00 = y0 * im.W + x0;
  const v16f v00 = gather(im.p, i00, cx0 & cy0);
  const v16f v10 = gather(im.p, i00 + 1, cx1 & cy0);
  const v16f v01 = gather(im.p, i00 + im.W, cx0 & cy1);
  const v16f v11 = gather(im.p, i00 + (im.W + 1), cx1 & cy1);
  if (gx) {
    store(gx, (1.0f - ay) * (v10 - v00) + ay * (v11 - v01));
    store(gy, (1.0f - ax) * (v01 - v00) + ax * (v11 - v10));
  }
  store(out, (1.0f - ay) * ((1.0f - ax) * v00 + ax * v10) + ay * ((1.0f - ax) * v01 + ax * v11));
}

constexpr float kHomEps = 1e-10f;  // added to the homogeneous w, as the PyTorch definition
constexpr float kCCEps = 1e-8f;    // added to var_r * var_n
constexpr int kMaxPatch = 15 * 15;
constexpr int kPad = (kMaxPatch + 15) / 16 * 16;  // whole 16-lane blocks

// The patch's offsets in grey-image pixels, row-major (one flat loop over them vectorises).
// S is padded to Sp, whole 16-lane blocks, with offset 0: the padding lanes are computed and
// never summed.
struct Offsets {
  float ox[kPad] = {}, oy[kPad] = {};
  int r, S, Sp;
  explicit Offsets(int radius)
      : r(radius), S((2 * radius + 1) * (2 * radius + 1)), Sp((S + 15) / 16 * 16) {
    int k = 0;
    for (int oy_ = -r; oy_ <= r; ++oy_)
      for (int ox_ = -r; ox_ <= r; ++ox_, ++k) {
        ox[k] = (float)ox_;
        oy[k] = (float)oy_;
      }
  }
};

// One patch's samples, as structure-of-arrays: every loop runs on vectors, the bilinear taps
// as 16-lane gathers.
struct Patch {
  float ref[kPad], nb[kPad];
  float px[kPad], py[kPad];          // the reference points in render pixels
  float q0[kPad], q1[kPad], w[kPad];  // their homogeneous images in the neighbour
  float x[kPad], y[kPad];            // where they are read in the neighbour's grey image
  float dx[kPad], dy[kPad];          // the neighbour image's derivatives there (backward)
};

// Samples of patch i; returns the raw score 1 - cc^2 and the sums the backward needs.
inline float fill(int64_t i, const float* H, const float* uv, const Gray& ref, const Gray& nb,
                  float s_r, float s_n, const Offsets& off, Patch& pt, double* sums,
                  bool grads, const float* taps_in, float* taps_out) {
  const float* h = H + 9 * i;
  const float u = uv[2 * i], v = uv[2 * i + 1];
  const int S = off.S, Sp = off.Sp, r = off.r;
  const float su = u * s_r, sv = v * s_r;
  const float h0 = h[0], h1 = h[1], h2 = h[2], h3 = h[3], h4 = h[4], h5 = h[5], h6 = h[6],
              h7 = h[7], h8 = h[8];
#pragma omp simd
  for (int k = 0; k < Sp; ++k) {
    const float px = (su + off.ox[k]) / s_r, py = (sv + off.oy[k]) / s_r;
    const float q0 = h0 * px + h1 * py + h2;
    const float q1 = h3 * px + h4 * py + h5;
    const float w = h6 * px + h7 * py + h8 + kHomEps;
    pt.px[k] = px;
    pt.py[k] = py;
    pt.q0[k] = q0;
    pt.q1[k] = q1;
    pt.w[k] = w;
    pt.x[k] = q0 / w * s_n;
    pt.y[k] = q1 / w * s_n;
  }
  // a patch on pixel centres of a same-size grey image reads the reference at whole pixels:
  // the bilinear weights are 0 and the sample is the pixel itself (bit for bit)
  const float cu = su - 0.5f, cv = sv - 0.5f;
  const bool direct = s_r == 1.0f && cu == std::floor(cu) && cv == std::floor(cv) &&
                      std::fabs(cu) < 1e8f && std::fabs(cv) < 1e8f;
  if (direct) {
    const int iu = (int)cu, iv = (int)cv;
    if (iu - r >= 0 && iv - r >= 0 && iu + r < ref.W && iv + r < ref.H) {
      int k = 0;
      for (int oy = -r; oy <= r; ++oy) {
        const float* row = ref.p + (int64_t)(iv + oy) * ref.W + iu - r;
        for (int j = 0; j <= 2 * r; ++j, ++k) pt.ref[k] = row[j];
      }
    } else {
      int k = 0;
      for (int oy = -r; oy <= r; ++oy)
        for (int ox = -r; ox <= r; ++ox, ++k) pt.ref[k] = ref.at(iu + ox, iv + oy);
    }
  } else {
    for (int k = 0; k < Sp; k += 16)
      sample16(ref, su + load<v16f>(off.ox + k), sv + load<v16f>(off.oy + k), pt.ref + k,
               nullptr, nullptr);
  }
  if (taps_in) {  // the forward's neighbour samples and derivatives: [nb | dx | dy] per patch
    const float* t = taps_in + 3 * S * i;
    for (int k = 0; k < S; ++k) {
      pt.nb[k] = t[k];
      pt.dx[k] = t[S + k];
      pt.dy[k] = t[2 * S + k];
    }
  } else if (grads || taps_out) {
    for (int k = 0; k < Sp; k += 16)
      sample16(nb, load<v16f>(pt.x + k), load<v16f>(pt.y + k), pt.nb + k, pt.dx + k,
               pt.dy + k);
    if (taps_out) {
      float* t = taps_out + 3 * S * i;
      for (int k = 0; k < S; ++k) {
        t[k] = pt.nb[k];
        t[S + k] = pt.dx[k];
        t[2 * S + k] = pt.dy[k];
      }
    }
  } else {
    for (int k = 0; k < Sp; k += 16)
      sample16(nb, load<v16f>(pt.x + k), load<v16f>(pt.y + k), pt.nb + k, nullptr, nullptr);
  }
  // double sums: var = sum x^2 - (sum x)^2 / n cancels badly in float32 on flat patches
  double sr = 0, sn = 0, srn = 0, srr = 0, snn = 0;
#pragma omp simd reduction(+ : sr, sn, srn, srr, snn)
  for (int j = 0; j < S; ++j) {
    const double a = pt.ref[j], b = pt.nb[j];
    sr += a;
    sn += b;
    srn += a * b;
    srr += a * a;
    snn += b * b;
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
                 int radius, float* score, float* taps, int nthreads) {
  const Gray ref{ref_gray, ref_w, ref_h}, nb{nb_gray, nb_w, nb_h};
  const Offsets off(radius);
#pragma omp parallel num_threads(nthreads)
  {
    Patch pt;
    double sums[5];
#pragma omp for schedule(static)
    for (int64_t i = 0; i < P; ++i) {
      const float raw = fill(i, H, uv, ref, nb, s_r, s_n, off, pt, sums, false, nullptr, taps);
      score[i] = std::min(std::max(raw, 0.0f), 2.0f);
    }
  }
}

void ncc_backward(int64_t P, const float* H, const float* uv, const float* ref_gray, int ref_w,
                  int ref_h, const float* nb_gray, int nb_w, int nb_h, float s_r, float s_n,
                  int radius, const float* g_score, const float* taps, float* g_H,
                  int nthreads) {
  const Gray ref{ref_gray, ref_w, ref_h}, nb{nb_gray, nb_w, nb_h};
  const Offsets off(radius);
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
      const float raw = fill(i, H, uv, ref, nb, s_r, s_n, off, pt, sums, true, taps, nullptr);
      if (!(raw >= 0.0f && raw <= 2.0f)) continue;  // clamped: no gradient (torch.clamp's rule)
      const double sr = sums[0], sn = sums[1], cross = sums[2], var_r = sums[3], den = sums[4];
      const int S = off.S;
      const float mr = (float)(sr / S), mn = (float)(sn / S);
      // d(raw)/d(nb_k) = -(2 cross (r_k - sr/n) / den - cross^2 var_r (2 nb_k - 2 sn/n) / den^2)
      const float a = (float)(-2.0 * cross / den);
      const float b = (float)(2.0 * cross * cross * var_r / (den * den));
      float g0 = 0, g1 = 0, g2 = 0, g3 = 0, g4 = 0, g5 = 0, g6 = 0, g7 = 0, g8 = 0;
#pragma omp simd reduction(+ : g0, g1, g2, g3, g4, g5, g6, g7, g8)
      for (int k = 0; k < S; ++k) {
        const float gn = g * (a * (pt.ref[k] - mr) + b * (pt.nb[k] - mn));
        const float w = pt.w[k];
        const float gpx = gn * pt.dx[k] * s_n, gpy = gn * pt.dy[k] * s_n;  // d/d(nb point)
        const float gq0 = gpx / w, gq1 = gpy / w;
        const float gq2 = -(gpx * pt.q0[k] + gpy * pt.q1[k]) / (w * w);
        const float px = pt.px[k], py = pt.py[k];
        g0 += gq0 * px;
        g1 += gq0 * py;
        g2 += gq0;
        g3 += gq1 * px;
        g4 += gq1 * py;
        g5 += gq1;
        g6 += gq2 * px;
        g7 += gq2 * py;
        g8 += gq2;
      }
      gh[0] = g0;
      gh[1] = g1;
      gh[2] = g2;
      gh[3] = g3;
      gh[4] = g4;
      gh[5] = g5;
      gh[6] = g6;
      gh[7] = g7;
      gh[8] = g8;
    }
  }
}

}  // namespace triags
