// The reference pixels the multi-view terms use in a step (triags.losses.terms.region_pixels):
// the image is cut into square blocks of b pixels; depth_blocks lists the blocks holding any
// positive depth, block_pixels the positive-depth pixels of the chosen blocks. Both in row-major
// order, as torch.nonzero gives them, so the C++ and PyTorch selections are the same list.
// kept_pixels is the geometric term's selection among them and its weights, below_weights
// the NCC term's valid patches and theirs (multiview_losses).
#include <algorithm>
#include <cmath>
#include <cstdint>

#include "losses_cpu.h"

namespace triags {

int64_t depth_blocks(const float* depth, int W, int H, int b, int64_t* out) {
  const int bx = (W + b - 1) / b, by = (H + b - 1) / b;
  int64_t n = 0;
  for (int j = 0; j < by; ++j) {
    for (int i = 0; i < bx; ++i) {
      bool any = false;
      for (int r = j * b; r < H && r < (j + 1) * b && !any; ++r) {
        const float* row = depth + (int64_t)r * W;
        for (int c = i * b; c < W && c < (i + 1) * b; ++c)
          if (row[c] > 0.0f) {
            any = true;
            break;
          }
      }
      if (any) out[n++] = (int64_t)j * bx + i;
    }
  }
  return n;
}

int64_t block_pixels(const float* depth, int W, int H, int b, const uint8_t* chosen,
                     int64_t* out) {
  const int bx = (W + b - 1) / b;
  int64_t n = 0;
  for (int r = 0; r < H; ++r) {
    const float* row = depth + (int64_t)r * W;
    const uint8_t* brow = chosen + (int64_t)(r / b) * bx;
    for (int i = 0; i < bx; ++i) {  // the chosen blocks' stretches of the row, left to right
      if (!brow[i]) continue;
      for (int c = i * b, e = std::min(W, (i + 1) * b); c < e; ++c) {
        // written whether kept or not, counted only when kept (no branch on the depth)
        out[2 * n] = c;
        out[2 * n + 1] = r;
        n += row[c] > 0.0f;
      }
    }
  }
  return n;
}

int64_t kept_pixels(int64_t P, const float* err, const uint8_t* valid, float threshold,
                    float* weight, int64_t* idx, uint8_t* finite) {
  int64_t n = 0;
  bool all_finite = true;
  for (int64_t p = 0; p < P; ++p) {
    const bool k = valid[p] != 0 && err[p] < threshold;  // NaN: not kept
    weight[p] = k ? std::exp(-err[p]) : 0.0f;
    all_finite &= std::isfinite(err[p]);
    idx[n] = p;  // written whether kept or not, counted only when kept
    n += k;
  }
  *finite = all_finite ? 1 : 0;
  return n;
}

int64_t below_weights(int64_t P, const float* x, float threshold, const float* w, float* out,
                      uint8_t* finite) {
  int64_t n = 0;
  bool all_finite = true;
  for (int64_t p = 0; p < P; ++p) {
    const bool k = x[p] < threshold;  // NaN: not counted
    out[p] = k ? w[p] : 0.0f;
    all_finite &= std::isfinite(x[p]);
    n += k;
  }
  *finite = all_finite ? 1 : 0;
  return n;
}

}  // namespace triags
