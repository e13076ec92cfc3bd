// Per-Gaussian packing: the 64-byte Splat records the compositing kernels read, with the CPU
// pack's row extent (rows outside [y0, y1] cannot reach alpha >= 1/255).
#include <cmath>

#include "common.cuh"

namespace triags {
namespace cuda {

namespace {

constexpr int kThreads = 256;

inline int blocks_for(int64_t n) { return (int)((n + kThreads - 1) / kThreads); }

__global__ void pack_kernel(int64_t n, const float* __restrict__ means2d,
                            const float* __restrict__ conic, const float* __restrict__ opac,
                            const float* __restrict__ plane, const float* __restrict__ bounds,
                            const float* __restrict__ normal, Splat* __restrict__ out) {
  const int64_t i = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (i >= n) return;
  out[i] = make_splat(i, means2d, conic, opac, plane, bounds, normal);
}

}  // namespace

void pack_splats(int64_t n, const float* means2d, const float* conic, const float* opac,
                 const float* plane, const float* bounds, const float* normal, Splat* out,
                 cudaStream_t stream) {
  if (n == 0) return;
  TRIAGS_LAUNCH(pack_kernel, dim3(blocks_for(n)), dim3(kThreads), stream)
  (n, means2d, conic, opac, plane, bounds, normal, out);
}

cudaError_t last_error() { return cudaGetLastError(); }

}  // namespace cuda
}  // namespace triags
