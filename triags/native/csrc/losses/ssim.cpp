// SSIM with a separable Gaussian window and zero padding (the 3DGS training loss), forward and
// analytic reverse mode. The PyTorch definition is triags/losses/photometric.py:ssim_map; here
// the five filtered maps, the per-pixel formula and its derivative run in one pass each, with
// no autograd graph (the backward is three more filtered maps, not fifteen convolutions).
#include <vector>

#include "losses_cpu.h"

namespace triags {
namespace {

constexpr float kC1 = 0.01f * 0.01f;
constexpr float kC2 = 0.03f * 0.03f;

// Filter `np` planes of (H, W) with the 1D window g (odd length `win`) along x, then y; zero
// padding, output the same size. Planes are independent, so threads take whole planes.
void filter_planes(int np, int H, int W, const float* in, float* out, const float* g, int win,
                   int nt) {
  const int p = win / 2;
#pragma omp parallel num_threads(nt)
  {
    std::vector<float> row(W + 2 * p, 0.f), tmp((size_t)H * W);
#pragma omp for schedule(static)
    for (int k = 0; k < np; ++k) {
      const float* src = in + (size_t)k * H * W;
      float* dst = out + (size_t)k * H * W;
      for (int r = 0; r < H; ++r) {
        std::copy(src + (size_t)r * W, src + (size_t)(r + 1) * W, row.begin() + p);
        float* t = tmp.data() + (size_t)r * W;
        for (int c = 0; c < W; ++c) t[c] = 0.f;
        for (int j = 0; j < win; ++j) {
          const float gj = g[j];
          const float* s = row.data() + j;
          for (int c = 0; c < W; ++c) t[c] += gj * s[c];
        }
      }
      for (int r = 0; r < H; ++r) {
        float* d = dst + (size_t)r * W;
        for (int c = 0; c < W; ++c) d[c] = 0.f;
        const int j0 = std::max(0, p - r), j1 = std::min(win, H + p - r);
        for (int j = j0; j < j1; ++j) {
          const float gj = g[j];
          const float* s = tmp.data() + (size_t)(r + j - p) * W;
          for (int c = 0; c < W; ++c) d[c] += gj * s[c];
        }
      }
    }
  }
}

}  // namespace

void ssim_target_stats(int H, int W, int C, const float* y, const float* g, int win,
                       float* stats, int nt) {
  const size_t hw = (size_t)H * W;
  std::vector<float> planes(2 * C * hw);
  for (size_t q = 0; q < hw; ++q)
    for (int c = 0; c < C; ++c) {
      const float v = y[q * C + c];
      planes[c * hw + q] = v;
      planes[(C + c) * hw + q] = v * v;
    }
  filter_planes(2 * C, H, W, planes.data(), stats, g, win, nt);
}

double ssim_forward(int H, int W, int C, const float* x, const float* y, const float* ystats,
                    const float* g, int win, float* xstats, int nt) {
  const size_t hw = (size_t)H * W;
  std::vector<float> planes(3 * C * hw);
  for (size_t q = 0; q < hw; ++q)
    for (int c = 0; c < C; ++c) {
      const float a = x[q * C + c], b = y[q * C + c];
      planes[c * hw + q] = a;
      planes[(C + c) * hw + q] = a * a;
      planes[(2 * C + c) * hw + q] = a * b;
    }
  filter_planes(3 * C, H, W, planes.data(), xstats, g, win, nt);
  // per-row partial sums added in a fixed order: the same total for any thread count
  std::vector<double> rows((size_t)C * H);
#pragma omp parallel for schedule(static) num_threads(nt)
  for (int64_t cr = 0; cr < (int64_t)C * H; ++cr) {
    const size_t c = cr / H, o = c * hw + (cr % H) * (size_t)W;
    const float *mx = xstats + o, *exx = xstats + C * hw + o, *exy = xstats + 2 * C * hw + o;
    const float *my = ystats + o, *eyy = ystats + C * hw + o;
    double sum = 0.0;
    for (int q = 0; q < W; ++q) {
      const float a1 = 2.f * mx[q] * my[q] + kC1;
      const float a2 = 2.f * (exy[q] - mx[q] * my[q]) + kC2;
      const float b1 = mx[q] * mx[q] + my[q] * my[q] + kC1;
      const float b2 = (exx[q] - mx[q] * mx[q]) + (eyy[q] - my[q] * my[q]) + kC2;
      sum += (double)((a1 * a2) / (b1 * b2));
    }
    rows[cr] = sum;
  }
  double total = 0.0;
  for (double r : rows) total += r;
  return total;
}

void ssim_backward(int H, int W, int C, const float* x, const float* y, const float* ystats,
                   const float* xstats, const float* g, int win, float grad, float* gx,
                   int nt) {
  const size_t hw = (size_t)H * W;
  std::vector<float> d(3 * C * hw), f(3 * C * hw);
  for (int c = 0; c < C; ++c) {
    const float *mx = xstats + c * hw, *exx = xstats + (C + c) * hw,
                *exy = xstats + (2 * C + c) * hw;
    const float *my = ystats + c * hw, *eyy = ystats + (C + c) * hw;
    float *dm = d.data() + c * hw, *dxx = d.data() + (C + c) * hw,
          *dxy = d.data() + (2 * C + c) * hw;
#pragma omp parallel for schedule(static) num_threads(nt)
    for (int64_t q = 0; q < (int64_t)hw; ++q) {
      const float m = mx[q], u = my[q];
      const float a1 = 2.f * m * u + kC1;
      const float a2 = 2.f * (exy[q] - m * u) + kC2;
      const float b1 = m * m + u * u + kC1;
      const float b2 = (exx[q] - m * m) + (eyy[q] - u * u) + kC2;
      const float inv = 1.f / (b1 * b2);
      const float s = a1 * a2 * inv;
      // s = a1 a2 / (b1 b2) with a1(mx), a2(mx, exy), b1(mx), b2(mx, exx)
      dm[q] = grad * ((2.f * u * a2 - 2.f * u * a1) * inv - s * (2.f * m * b2 - 2.f * m * b1) * inv);
      dxx[q] = grad * (-s / b2);
      dxy[q] = grad * (2.f * a1 * inv);
    }
  }
  // the window is symmetric and zero-padded, so the adjoint of the filter is the filter
  filter_planes(3 * C, H, W, d.data(), f.data(), g, win, nt);
  for (size_t q = 0; q < hw; ++q)
    for (int c = 0; c < C; ++c) {
      const float fm = f[c * hw + q], fxx = f[(C + c) * hw + q], fxy = f[(2 * C + c) * hw + q];
      gx[q * C + c] = fm + 2.f * x[q * C + c] * fxx + y[q * C + c] * fxy;
    }
}

}  // namespace triags
