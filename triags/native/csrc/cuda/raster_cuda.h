// CUDA stages of the rasterizer: pack, bin (radix sort of (tile, depth) keys), composite
// forward, composite backward. The same contract and data layout as the CPU stages
// (../cpu/raster_cpu.h): raw device pointers, images row-major (H, W, .), per-Gaussian gradient
// records [mx, my, abs, A, B, C, o, pa, pb, pc, nx, ny, nz, colours[C]]. No torch types here, so
// the .cu files compile without torch's headers; bindings.cpp is the torch-facing layer.
#pragma once

#if defined(TRIAGS_CUDA_EMU)
#include "emu/cuda_emu.h"  // host-compiler emulation for tests without a GPU
#else
#include <cuda_runtime.h>
#endif

#include <cstddef>
#include <cstdint>
#include <functional>

#include "../gaussian_math.h"

namespace triags {
namespace cuda {

constexpr int kGradFixed = 13;   // fixed part of the per-Gaussian gradient record
constexpr int kMaxChannels = 32; // colour channels the kernels are instantiated for (padded)

// Device scratch memory of the given size in bytes, alive until the calling stage returns.
using Scratch = std::function<void*(size_t)>;

// Per-Gaussian records (Splat, 64 bytes) from the projected quantities, as pack_splats on CPU.
void pack_splats(int64_t n, const float* means2d, const float* conic, const float* opac,
                 const float* plane, const float* bounds, const float* normal, Splat* out,
                 cudaStream_t stream);

// Number of (tile, Gaussian) pairs (synchronises the stream to read it back); offsets (n, device,
// int64) receives the inclusive scan of the per-Gaussian pair counts. A Gaussian is binned to the tiles of its rect whose pixel centres its alpha >= 1/255
// ellipse's bounding box can reach (conservative: only tiles that cannot get a contribution
// are dropped, so the result equals binning the whole rect).
int64_t count_pairs(int64_t n, const Splat* sp, const int32_t* radii, const int32_t* rect,
                    int width, int height, int64_t* offsets, const Scratch& scratch,
                    cudaStream_t stream);

// Fill list (npairs) with Gaussian ids, each tile's run sorted by (depth, index) through a radix
// sort of 64-bit (tile << 32 | depth bits) keys, and ranges (ntiles x 2: [start, end)).
void bin_pairs(int64_t n, const Splat* sp, const float* depths, const int32_t* radii,
               const int32_t* rect, int width, int height, const int64_t* offsets,
               int64_t npairs, int32_t* list, int32_t* ranges, const Scratch& scratch,
               cudaStream_t stream);

// The forward outputs the backward reads: one layout for both backends (gaussian_math.h).
using triags::ForwardOut;

struct BackwardIn {
  const float* g_color;   // (HW, C)
  const float* g_alpha;   // (HW)
  const float* g_depth;   // (HW)
  const float* g_median;  // (HW)
  const float* g_normal;  // (HW, 3)
};

// C must be a compiled channel count (channels_supported); the bindings pad colours up to
// padded_channels(C).
bool channels_supported(int C);
int padded_channels(int C);  // smallest supported >= C, or -1 above kMaxChannels

void forward(const Splat* sp, const float* colors, int C, const float* bg, const int32_t* ranges,
             const int32_t* list, int width, int height, const ForwardOut& out,
             cudaStream_t stream);

// grads (n, kGradFixed + C) must be zeroed by the caller (atomics accumulate into it).
void backward(const Splat* sp, const float* colors, int C, const float* bg,
              const int32_t* ranges, const int32_t* list, int width, int height,
              const ForwardOut& fwd, const BackwardIn& gin, float* grads, cudaStream_t stream);

// The last kernel launch error, or cudaSuccess.
cudaError_t last_error();

}  // namespace cuda
}  // namespace triags
