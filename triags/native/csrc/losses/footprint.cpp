// Which of a neighbour's 16x16 tiles (and pixels) the multi-view terms read: each reference
// pixel with a positive depth is backprojected through that depth, projected into the neighbour
// and, when in front of it, marks its four bilinear taps and their tiles
// (triags.losses.terms.neighbor_pixels; the PyTorch definition is neighbor_footprint +
// triags.render.sample_pixels / sample_tiles). The taps are taken at u - 0.5 +- kTapSlack so
// that a float32 evaluation of the same point a rounding away cannot read a tap outside the
// mask: the masks are the PyTorch ones or supersets by a tap.
#include <cmath>
#include <cstdint>

#include "losses_cpu.h"

namespace triags {

namespace {
constexpr double kTapSlack = 1e-3;  // pixels
constexpr int kTile = 16;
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
  for (int64_t p = 0; p < P; ++p) {
    const int64_t c = pixels[2 * p], r = pixels[2 * p + 1];
    if (c < 0 || c >= W || r < 0 || r >= H) continue;
    const double d = depth[r * W + c];
    if (!(d > 0.0)) continue;
    const double y = ((double)r + 0.5 - cy) / fy;
    const double x = ((double)c + 0.5 - cx - sk * y) / fx;
    const double X[3] = {x * d, y * d, d};
    double Xn[3];
    for (int i = 0; i < 3; ++i) Xn[i] = M[i][0] * X[0] + M[i][1] * X[1] + M[i][2] * X[2] + b[i];
    if (!(Xn[2] > 0.0)) continue;
    const double z = Xn[2] < 1e-12 ? 1e-12 : Xn[2];
    const double u = nfx * Xn[0] / z + nsk * Xn[1] / z + ncx;
    const double v = nfy * Xn[1] / z + ncy;
    if (!std::isfinite(u) || !std::isfinite(v)) continue;
    if (u < -2.0 || v < -2.0 || u > Wn + 2.0 || v > Hn + 2.0) continue;  // no tap inside
    const int64_t xa = (int64_t)std::floor(u - 0.5 - kTapSlack);
    const int64_t xb = (int64_t)std::floor(u - 0.5 + kTapSlack) + 1;
    const int64_t ya = (int64_t)std::floor(v - 0.5 - kTapSlack);
    const int64_t yb = (int64_t)std::floor(v - 0.5 + kTapSlack) + 1;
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

}  // namespace triags
