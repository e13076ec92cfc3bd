// CPU stages of the rasterizer: pack, bin, composite forward, composite backward.
// Raw pointers only; the torch-facing glue is bindings.cpp. Images are row-major (H, W, .).
#pragma once

#include <cstdint>

#include "../gaussian_math.h"

namespace triags {

// Per-Gaussian records from the projected quantities (radii == 0 marks culled Gaussians).
void pack_splats(int64_t n, const float* means2d, const float* conic, const float* opac,
                 const float* plane, const float* bounds, const float* normal, Splat* out);

// Tile binning, step 1: visible Gaussians (radii > 0) sorted by (depth, index) into
// sorted_ids (n slots), per-tile counts turned into offsets (ntiles + 1). Returns how many
// Gaussians are visible; offsets[ntiles] is the number of tile-Gaussian pairs.
int64_t sort_and_count(int64_t n, const float* depths, const int32_t* radii, const int32_t* rect,
                       int width, int height, int32_t* sorted_ids, int32_t* offsets);

// Step 2: fill each tile's list in depth order (list holds offsets[ntiles] entries).
void fill_tiles(int64_t m, const int32_t* sorted_ids, const int32_t* rect, int width, int height,
                const int32_t* offsets, int32_t* list);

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
};

void forward_cpu(const Splat* sp, const float* colors, int C, const float* bg,
                 const int32_t* offsets, const int32_t* list, int width, int height,
                 int nthreads, const ForwardOut& out);

struct BackwardIn {
  const float* g_color;   // (HW, C)
  const float* g_alpha;   // (HW)
  const float* g_depth;   // (HW)
  const float* g_median;  // (HW)
  const float* g_normal;  // (HW, 3)
};

// Per-Gaussian gradient record: mx, my, abs, A, B, C, o, pa, pb, pc, nx, ny, nz, colours[C].
constexpr int kGradFixed = 13;

void backward_cpu(int64_t n, const Splat* sp, const float* colors, int C, const float* bg,
                  const int32_t* offsets, const int32_t* list, int width, int height,
                  int nthreads, const ForwardOut& fwd, const BackwardIn& gin, float* grads);

}  // namespace triags
