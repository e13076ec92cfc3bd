// Device helpers shared by the CUDA forward and backward kernels. The per-pair arithmetic (the
// falloff, alpha, the row cut, the plane depth) is written once here so that the backward pass
// takes exactly the skip/stop decisions of the forward pass, and it is the CPU kernels' math
// (gaussian_math.h), evaluated in the same order.
#pragma once

#include "raster_cuda.h"

// kernel<<<grid, block, 0, stream>>>(args), or its CPU emulation.
#if defined(TRIAGS_CUDA_EMU)
#define TRIAGS_LAUNCH(kernel, grid, block, stream) ::triags::emu::launch(grid, block, kernel)
#else
#define TRIAGS_LAUNCH(kernel, grid, block, stream) kernel<<<grid, block, 0, stream>>>
#endif

namespace triags {
namespace cuda {

constexpr int kBlock = kTile * kTile;  // one thread per pixel of a tile
constexpr unsigned kFullMask = 0xffffffffu;

// Colour channel counts with compiled kernels; others are padded up to the next one.
#define TRIAGS_CUDA_CHANNELS(X) X(1) X(3) X(4) X(8) X(16) X(32)

// The CPU kernels' row cut: rows outside [floor(y0 - 0.5), ceil(y1 - 0.5)] (relative to the
// tile's first row) cannot reach alpha >= 1/255, and the CPU skips them; so do we.
__device__ __forceinline__ bool row_reachable(const Splat& s, int tile_y0, int r) {
  const float fa = floorf(s.y0 - (float)tile_y0 - 0.5f);
  const float fb = ceilf(s.y1 - (float)tile_y0 - 0.5f);
  return (float)r >= fa && (float)r <= fb;
}

struct PairAlpha {
  float dx, dy;    // pixel - centre
  float ex;        // exp(power)
  float raw;       // o exp(power), before the 0.99 cap
  float alpha;     // min(0.99, raw)
  bool ok;         // power <= 0 and alpha >= 1/255
};

__device__ __forceinline__ PairAlpha pair_alpha(const Splat& s, float u, float v) {
  PairAlpha p;
  p.dx = u - s.mx;
  p.dy = v - s.my;
  const float power = falloff_power(p.dx, p.dy, s.A, s.B, s.C);
  p.ex = exp_neg<float, int>(power);
  p.raw = s.o * p.ex;
  p.alpha = fminf(kAlphaMax, p.raw);
  p.ok = (power <= 0.0f) && (p.alpha >= kAlphaMin);
  return p;
}

// Inverse plane depth along the pixel's ray, in the CPU's evaluation order (pa u + pc first).
__device__ __forceinline__ float pair_inverse_depth(const Splat& s, float u, float v) {
  return (s.pa * u + s.pc) + s.pb * v;
}

__device__ __forceinline__ float warp_sum(float x) {
#if defined(TRIAGS_CUDA_EMU)
  return emu::warp_sum(x);  // 2 rendezvous instead of 10
#else
#pragma unroll
  for (int off = 16; off > 0; off >>= 1) x += __shfl_xor_sync(kFullMask, x, off);
  return x;
#endif
}

}  // namespace cuda
}  // namespace triags
