// The per-Gaussian and per-pair kernels of the tile binning (everything but CUB's scan and sort),
// in a header so that the CPU emulation (emu/emu_ext.cpp) runs them too.
#pragma once

#include <cmath>

#include "common.cuh"

namespace triags {
namespace cuda {
namespace tiles {
namespace {  // one copy per translation unit (binning.cu, or the emulation)

constexpr int kThreads = 256;

inline int blocks_for(int64_t n) { return (int)((n + kThreads - 1) / kThreads); }

// Tiles [tx0, tx1) x [ty0, ty1) of Gaussian i: its rect cut to the tiles whose pixel centres
// (tile t covers centres t*16 + 0.5 .. t*16 + 15.5) the alpha >= 1/255 box can reach. The x
// half-width is alpha_extent_y with the conic's axes swapped (Sigma_xx = C / det instead of
// Sigma_yy = A / det).
__device__ __forceinline__ bool tile_box(const Splat& s, int32_t radius, const int32_t* r,
                                         int& tx0, int& ty0, int& tx1, int& ty1) {
  if (radius <= 0 || !(s.y0 <= s.y1)) return false;
  const float ex = alpha_extent_y(s.C, s.B, s.A, s.o);
  if (!(ex >= 0.0f) || !isfinite(s.mx)) return false;
  const float t = (float)kTile;
  // Clamp in float before converting: centres far off-screen must not overflow an int.
  const float fx0 = fminf(fmaxf(ceilf((s.mx - ex - (t - 0.5f)) / t), -1.0f), 1e7f);
  const float fx1 = fminf(fmaxf(floorf((s.mx + ex - 0.5f) / t) + 1.0f, -1.0f), 1e7f);
  const float fy0 = fminf(fmaxf(ceilf((s.y0 - (t - 0.5f)) / t), -1.0f), 1e7f);
  const float fy1 = fminf(fmaxf(floorf((s.y1 - 0.5f) / t) + 1.0f, -1.0f), 1e7f);
  tx0 = max(r[0], (int)fx0);
  ty0 = max(r[1], (int)fy0);
  tx1 = min(r[2], (int)fx1);
  ty1 = min(r[3], (int)fy1);
  return tx0 < tx1 && ty0 < ty1;
}

__global__ void count_kernel(int64_t n, const Splat* __restrict__ sp,
                             const int32_t* __restrict__ radii, const int32_t* __restrict__ rect,
                             int64_t* __restrict__ counts) {
  const int64_t i = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (i >= n) return;
  int tx0, ty0, tx1, ty1;
  const Splat s = sp[i];
  counts[i] = tile_box(s, radii[i], rect + 4 * i, tx0, ty0, tx1, ty1)
                  ? (int64_t)(tx1 - tx0) * (ty1 - ty0)
                  : 0;
}

__global__ void emit_kernel(int64_t n, const Splat* __restrict__ sp,
                            const float* __restrict__ depths, const int32_t* __restrict__ radii,
                            const int32_t* __restrict__ rect, int gx,
                            const int64_t* __restrict__ offsets, uint64_t* __restrict__ keys,
                            int32_t* __restrict__ vals) {
  const int64_t i = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (i >= n) return;
  int tx0, ty0, tx1, ty1;
  const Splat s = sp[i];
  if (!tile_box(s, radii[i], rect + 4 * i, tx0, ty0, tx1, ty1)) return;
  int64_t k = i == 0 ? 0 : offsets[i - 1];
  // Depths of visible Gaussians are > near_plane > 0: their float bits sort as unsigned ints.
  const uint64_t dbits = (uint64_t)__float_as_uint(depths[i]);
  for (int ty = ty0; ty < ty1; ++ty)
    for (int tx = tx0; tx < tx1; ++tx) {
      keys[k] = ((uint64_t)(ty * gx + tx) << 32) | dbits;
      vals[k] = (int32_t)i;
      ++k;
    }
}

__global__ void ranges_kernel(int64_t npairs, const uint64_t* __restrict__ keys,
                              int32_t* __restrict__ ranges) {
  const int64_t i = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (i >= npairs) return;
  const int tile = (int)(keys[i] >> 32);
  if (i == 0) {
    ranges[2 * tile] = 0;
  } else {
    const int prev = (int)(keys[i - 1] >> 32);
    if (prev != tile) {
      ranges[2 * prev + 1] = (int32_t)i;
      ranges[2 * tile] = (int32_t)i;
    }
  }
  if (i == npairs - 1) ranges[2 * tile + 1] = (int32_t)npairs;
}

}  // namespace
}  // namespace tiles
}  // namespace cuda
}  // namespace triags
