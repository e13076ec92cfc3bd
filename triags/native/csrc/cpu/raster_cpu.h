// CPU stages of the rasterizer: pack, bin, composite forward, composite backward.
// Raw pointers only; the torch-facing glue is bindings.cpp. Images are row-major (H, W, .).
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "../gaussian_math.h"
#include "simd.h"

namespace triags {

struct PreprocessOut {
  float* means2d;  // (N, 2)
  float* conic;    // (N, 3)
  float* opac;     // (N)
  float* plane;    // (N, 3)
  float* bounds;   // (N, 2)
  float* normal;   // (N, 3)
  float* depths;   // (N)
  int32_t* radii;  // (N)
  int32_t* rect;   // (N, 4)
};

// Summed-area table ((gy + 1) x (gx + 1)) of a (gy, gx) tile mask: any_kept answers "is a
// kept tile in this tile rectangle" in four reads.
std::vector<int32_t> tile_table(const uint8_t* mask, int gx, int gy);

// rect: (x0, y0, x1, y1), half-open, already clamped to the grid
inline bool any_kept(const std::vector<int32_t>& sat, int gx, const int32_t* r) {
  if (r[2] <= r[0] || r[3] <= r[1]) return false;
  return sat[r[3] * (gx + 1) + r[2]] - sat[r[1] * (gx + 1) + r[2]] - sat[r[3] * (gx + 1) + r[0]] +
             sat[r[1] * (gx + 1) + r[0]] >
         0;
}

// any_kept of sixteen rectangles at once (r[k] holds coordinate k of each), in the lanes set in
// on (the others come out false); masked gathers, no branch per lane.
inline v16i any_kept(const std::vector<int32_t>& sat, int gx, const v16i r[4], v16i on) {
  const v16i w = splati(gx + 1);
  on &= (r[2] > r[0]) & (r[3] > r[1]);
  const int32_t* t = sat.data();
  const v16i n = gather(t, r[3] * w + r[2], on) - gather(t, r[1] * w + r[2], on) -
                 gather(t, r[3] * w + r[0], on) + gather(t, r[1] * w + r[0], on);
  return on & (n > 0);
}

Camera make_camera(const float* viewmat, const float* K, const float* Kinv, int width, int height,
                   float near_plane, float far_plane, float kernel);

// Projection of every Gaussian (scales and opacities already through the 3D filter), sixteen at
// a time in vector registers. With a tile_mask ((H/16, W/16) row-major, or null), a Gaussian
// whose tile rectangle holds no kept tile gets radius 0 and an empty rect.
void preprocess_forward(int64_t n, const float* means, const float* quats, const float* scales,
                        const float* opac, const Camera& cam, const PreprocessOut& out,
                        const uint8_t* tile_mask = nullptr);

// The projection's incoming gradients, one strided array per output as autograd hands them
// over (element (i, c) at ptr[p] + i * row[p] + c * col[p]; ptr[p] null: no gradient reached
// it), in the order means2d (N, 2), conic (N, 3), opacity (N), plane (N, 3), normal (N, 3).
struct ProjectionGrads {
  const float* ptr[5];
  int64_t row[5], col[5];
};

// g_viewmat (4x4) is overwritten with the sum over Gaussians (last row zero).
void preprocess_backward(int64_t n, const float* means, const float* quats, const float* scales,
                         const float* opac, const int32_t* radii, const Camera& cam,
                         const ProjectionGrads& grads, float* g_means, float* g_quats,
                         float* g_scales, float* g_opac, float* g_viewmat, int nthreads);

// Per-Gaussian records from the projected quantities, for the m Gaussians ids lists (the
// binned ones: the composite reads no other record), each at out[id].
void pack_splats(int64_t n, int64_t m, const int32_t* ids, const float* means2d,
                 const float* conic, const float* opac, const float* plane, const float* bounds,
                 const float* normal, Splat* out);

// Tile binning, step 1: visible Gaussians (radii > 0; with a tile_mask, those reaching a kept
// tile) sorted by (depth, index) into sorted_ids (n slots), per-tile counts turned into offsets
// (ntiles + 1). Returns how many Gaussians were sorted; offsets[ntiles] is the number of
// tile-Gaussian pairs. tile_mask (ntiles, or null for all) leaves the lists of the tiles it
// zeroes empty: the composite passes then render those tiles as background and send no
// gradient through them.
int64_t sort_and_count(int64_t n, const float* depths, const int32_t* radii, const int32_t* rect,
                       int width, int height, const uint8_t* tile_mask, int32_t* sorted_ids,
                       int32_t* offsets);

// Step 2: fill each tile's list in depth order (list and ent hold offsets[ntiles] entries and
// a spare slot after them, which a cleared tile's entries are written to). Also the
// inverse map for the gradient reduction: the list positions of the i-th sorted Gaussian are
// ent[gstart[i] .. gstart[i + 1]) (gstart has m + 1 slots).
void fill_tiles(int64_t m, const int32_t* sorted_ids, const int32_t* rect, int width, int height,
                const uint8_t* tile_mask, const int32_t* offsets, int32_t* list, int32_t* ent,
                int32_t* gstart);


// median_only: only out.median, medpos, last and t_final are meaningful (the other images hold
// nothing composited); each pixel stops once its median is settled. Its backward is
// backward_median_cpu. pixel_mask (H * W, or null for all): the pixels it zeroes composite
// nothing (empty outputs, so no gradient either); tiles without a kept pixel are best left out
// of the bins as well (tile_mask), which is what saves their cost.
void forward_cpu(const Splat* sp, const float* colors, int C, const float* bg,
                 const int32_t* offsets, const int32_t* list, int width, int height,
                 int nthreads, const ForwardOut& out, bool median_only = false,
                 const uint8_t* pixel_mask = nullptr);

struct BackwardIn {
  const float* g_color;   // (HW, C)
  const float* g_alpha;   // (HW)
  const float* g_depth;   // (HW)
  const float* g_median;  // (HW)
  const float* g_normal;  // (HW, 3)
};

// Per-Gaussian gradient record: mx, my, abs, A, B, C, o, pa, pb, pc, nx, ny, nz, colours[C].
constexpr int kGradFixed = 13;

struct Bins {
  const int32_t* offsets;     // (ntiles + 1)
  const int32_t* list;        // (pairs)
  const int32_t* sorted_ids;  // (m)
  const int32_t* ent;         // (pairs)
  const int32_t* gstart;      // (m + 1)
  int64_t m;
};

// grads: (n, kGradFixed + C). Each (tile, Gaussian) pair writes its own gradient record and the
// records are summed per Gaussian in tile order: results do not depend on the thread count or
// on which thread ran which tile.
void backward_cpu(int64_t n, const Splat* sp, const float* colors, int C, const float* bg,
                  const Bins& bins, int width, int height, int nthreads, const ForwardOut& fwd,
                  const BackwardIn& gin, float* grads);

// The backward of a median-only forward: the median's gradient reaches only the depth plane
// (pa, pb, pc) of each pixel's median Gaussian (backward_cpu with every other image gradient
// zero gives the same there, and zeros elsewhere). g_plane (n, 3) is overwritten; pixels in
// raster order, so the sums do not depend on threads.
void backward_median_cpu(int64_t n, const Splat* sp, const int32_t* list, int width, int height,
                         const int32_t* medpos, const float* g_median, float* g_plane);

// Gaussians of a tile list prefetched ahead of the one being composited (scattered loads).
constexpr int kPrefetch = 8;

// Rows [ra, rb] of a tile (origin row y0, nrows rows) that the Gaussian may reach; shared by the
// forward and backward loops so both visit exactly the same rows.
inline bool row_range(const Splat& s, int y0, int nrows, int& ra, int& rb) {
  float fa = std::floor(s.y0 - (float)y0 - 0.5f), fb = std::ceil(s.y1 - (float)y0 - 0.5f);
  fa = std::max(fa, 0.0f);
  fb = std::min(fb, (float)(nrows - 1));
  if (!(fa <= fb)) return false;
  ra = (int)fa;
  rb = (int)fb;
  return true;
}


// View-dependent colours, SH degree <= 3 (sh.cpp). K coefficients of C channels per Gaussian:
// coefficient 0 at dc + i * sd, coefficient k >= 1 at rest + i * sr + (k - 1) * C (one (N, K, C)
// tensor, or separate DC and rest tensors); K >= (degree+1)^2. out (N, C) = max(SH(dir) + 0.5, 0)
// with dir = normalize(mean - campos). The backward reads g_out (N, C) with rows sg apart and
// writes g_dc / g_rest in the same layout
// (rest rows above the degree zero) and the direction's gradient into g_means.
void sh_forward(int64_t n, int K, int C, int degree, const float* means, const float* dc,
                int64_t sd, const float* rest, int64_t sr, const float* campos, float* out,
                int nthreads);
void sh_backward(int64_t n, int K, int C, int degree, const float* means, const float* dc,
                 int64_t sd, const float* rest, int64_t sr, const float* campos,
                 const float* g_out, int64_t sg, float* g_dc, float* g_rest, float* g_means,
                 int nthreads);

}  // namespace triags
