// Which of a neighbour's 16x16 tiles (and pixels) the multi-view terms read: each reference
// pixel with a positive depth is backprojected through that depth, projected into the neighbour
// and, when in front of it, marks its four bilinear taps and their tiles
// (triags.losses.terms.neighbor_pixels; the PyTorch definition is neighbor_footprint +
// triags.render.sample_pixels / sample_tiles). The taps are taken at u - 0.5 +- kTapSlack so
// that a float32 evaluation of the same point a rounding away cannot read a tap outside the
// mask: the masks are the PyTorch ones or supersets by a tap.
#include <cmath>
#include <cstdint>

#include "../cpu/simd.h"
#include "losses_cpu.h"

namespace triags {

namespace {
constexpr double kTapSlack = 1e-3;  // pixels
}  // namespace

void footprint_tiles(int64_t P, const int64_t* pixels, const float* depth, int W, int H,
                     const float* K, const float* V, const float* Kn, const float* Vn, int Wn,
                     int Hn, uint8_t* mask, uint8_t* pixel_mask) {
  const int gx = (Wn + kTile - 1) / kTile, gy = (Hn + kTile - 1) / kTile;
  for (int i = 0; i < gx * gy; ++i) mask[i] = 0;
  if (pixel_mask)
    for (int64_t i = 0; i < (int64_t)Wn * Hn; ++i) pixel_mask[i] = 0;
  const double fx = K[0], sk = K[1], cx = K[2], fy = K[4], cy = K[5];
  const double nfx = Kn[0], nsk = Kn[1], ncx = Kn[2], nfy = Kn[4], ncy = Kn[5];
  // M = Rn R^T, b = tn - M t: reference camera frame -> neighbour camera frame
  double M[3][3], b[3];
  relative_pose(V, Vn, M, b);
  // the projection eight pixels at a time in double vectors; the taps are marked lane by lane
  for (int64_t b0 = 0; b0 < P; b0 += 8) {
    const int n = (int)(P - b0 < 8 ? P - b0 : 8);
    v8d cc, rr, d;
    for (int l = 0; l < 8; ++l) {
      const int64_t c = l < n ? pixels[2 * (b0 + l)] : -1;
      const int64_t r = l < n ? pixels[2 * (b0 + l) + 1] : -1;
      const bool in = c >= 0 && c < W && r >= 0 && r < H;
      cc[l] = (double)c;
      rr[l] = (double)r;
      d[l] = in ? depth[r * W + c] : 0.0;
    }
    const v8d y = (rr + 0.5 - cy) / fy;
    const v8d x = (cc + 0.5 - cx - sk * y) / fx;
    const v8d X[3] = {x * d, y * d, d};
    v8d Xn[3];
    for (int i = 0; i < 3; ++i) Xn[i] = M[i][0] * X[0] + M[i][1] * X[1] + M[i][2] * X[2] + b[i];
    const v8d z = select(Xn[2] < 1e-12, v8d{} + 1e-12, Xn[2]);
    const v8d u = nfx * Xn[0] / z + nsk * Xn[1] / z + ncx;
    const v8d v = nfy * Xn[1] / z + ncy;
    // NaN fails every comparison, and +-inf the range test: no tap inside
    const v8l on = (d > 0.0) & (Xn[2] > 0.0) & (u >= -2.0) & (v >= -2.0) & (u <= Wn + 2.0) &
                   (v <= Hn + 2.0);
    for (int l = 0; l < n; ++l) {
      if (!on[l]) continue;
      const int64_t xa = (int64_t)std::floor(u[l] - 0.5 - kTapSlack);
      const int64_t xb = (int64_t)std::floor(u[l] - 0.5 + kTapSlack) + 1;
      const int64_t ya = (int64_t)std::floor(v[l] - 0.5 - kTapSlack);
      const int64_t yb = (int64_t)std::floor(v[l] - 0.5 + kTapSlack) + 1;
      for (int64_t ty = ya; ty <= yb; ++ty) {
        if (ty < 0 || ty >= Hn) continue;
        for (int64_t tx = xa; tx <= xb; ++tx) {
          if (tx < 0 || tx >= Wn) continue;
          mask[(ty / kTile) * gx + tx / kTile] = 1;
          if (pixel_mask) pixel_mask[ty * Wn + tx] = 1;
        }
      }
    }
  }
}

}  // namespace triags
