// Front-to-back compositing: one 16x16 thread block per tile, one thread per pixel. The tile's
// depth-sorted list is walked in batches of 256 records staged in shared memory; every pixel
// keeps its own early stop, and the block leaves as soon as all of its pixels are done.
#include "common.cuh"

namespace triags {
namespace cuda {

namespace {

template <int C>
__global__ void __launch_bounds__(kBlock)
    forward_kernel(const Splat* __restrict__ sp, const float* __restrict__ colors,
                   const float* __restrict__ bg, const int2* __restrict__ ranges,
                   const int32_t* __restrict__ list, int width, int height, ForwardOut out) {
  // Colours of up to 16 channels are staged with the records; wider ones come through L1.
  constexpr bool kSharedColors = C <= 16;
  __shared__ Splat s_sp[kBlock];
  __shared__ float s_col[kSharedColors ? kBlock * C : 1];
  __shared__ int32_t s_id[kBlock];

  const int gx = (width + kTile - 1) / kTile;
  const int tile = blockIdx.y * gx + blockIdx.x;
  const int x0 = blockIdx.x * kTile, y0 = blockIdx.y * kTile;
  const int lx = threadIdx.x, ly = threadIdx.y, tid = ly * kTile + lx;
  const int x = x0 + lx, y = y0 + ly;
  const bool inside = x < width && y < height;
  const float u = (float)lx + ((float)x0 + 0.5f);  // as the CPU: lane + (x0 + 0.5)
  const float v = (float)y + 0.5f;
  const int2 rg = ranges[tile];

  bool done = !inside;
  float T = 1.0f, A = 0.0f, D = 0.0f, N0 = 0.0f, N1 = 0.0f, N2 = 0.0f, MD = 0.0f;
  float CC[C];
#pragma unroll
  for (int c = 0; c < C; ++c) CC[c] = 0.0f;
  int last = 0, medpos = -1;

  for (int base = rg.x; base < rg.y; base += kBlock) {
    // Also the barrier that protects the previous batch's shared records.
    if (__syncthreads_count(done) == kBlock) break;
    const int k = base + tid;
    if (k < rg.y) {
      const int32_t g = list[k];
      s_id[tid] = g;
      s_sp[tid] = sp[g];
      if constexpr (kSharedColors) {
#pragma unroll
        for (int c = 0; c < C; ++c) s_col[tid * C + c] = colors[(int64_t)g * C + c];
      }
    }
    __syncthreads();
    const int cnt = min(kBlock, rg.y - base);
    for (int j = 0; !done && j < cnt; ++j) {
      const Splat& s = s_sp[j];
      if (!row_reachable(s, y0, ly)) continue;
      const PairAlpha p = pair_alpha(s, u, v);
      if (!p.ok) continue;
      const float test_T = T * (1.0f - p.alpha);
      if (test_T < kTStop) {  // stop *before* compositing this Gaussian
        done = true;
        break;
      }
      const float w = p.alpha * T;
      const float iz = fminf(fmaxf(pair_inverse_depth(s, u, v), s.lo), s.hi);
      const float z = 1.0f / iz;
      A += w;
      D += w * z;
      N0 += w * s.nx;
      N1 += w * s.ny;
      N2 += w * s.nz;
      const float* cg = kSharedColors ? s_col + j * C : colors + (int64_t)s_id[j] * C;
#pragma unroll
      for (int c = 0; c < C; ++c) CC[c] += w * cg[c];
      if (T > kMedianT) {
        MD = z;
        medpos = base + j;
      }
      last = base + j + 1;
      T = test_T;
    }
  }
  if (!inside) return;
  const int64_t p = (int64_t)y * width + x;
#pragma unroll
  for (int c = 0; c < C; ++c) out.color[p * C + c] = CC[c] + T * bg[c];
  out.alpha[p] = A;
  out.depth[p] = A > 0.0f ? D / A : 0.0f;
  out.median[p] = medpos >= 0 ? MD : 0.0f;
  const float nn2 = N0 * N0 + N1 * N1 + N2 * N2;
  const float nn = sqrtf(fmaxf(nn2, kNormalEps * kNormalEps));
  out.normal[p * 3] = N0 / nn;
  out.normal[p * 3 + 1] = N1 / nn;
  out.normal[p * 3 + 2] = N2 / nn;
  out.nnorm[p] = sqrtf(nn2);
  out.t_final[p] = T;
  out.last[p] = last;
  out.medpos[p] = medpos;
}

}  // namespace

bool channels_supported(int C) {
#define TRIAGS_CASE(N)                                                         \
  if (C == N) return true;
  TRIAGS_CUDA_CHANNELS(TRIAGS_CASE)
#undef TRIAGS_CASE
  return false;
}

int padded_channels(int C) {
#define TRIAGS_CASE(N)                                                         \
  if (C <= N) return N;
  TRIAGS_CUDA_CHANNELS(TRIAGS_CASE)
#undef TRIAGS_CASE
  return -1;
}

void forward(const Splat* sp, const float* colors, int C, const float* bg, const int32_t* ranges,
             const int32_t* list, int width, int height, const ForwardOut& out,
             cudaStream_t stream) {
  const dim3 grid((width + kTile - 1) / kTile, (height + kTile - 1) / kTile);
  const dim3 block(kTile, kTile);
  const auto* rg = reinterpret_cast<const int2*>(ranges);
  switch (C) {
#define TRIAGS_CASE(N)                                                         \
  case N:                                                                      \
    TRIAGS_LAUNCH(forward_kernel<N>, grid, block, stream)                      \
    (sp, colors, bg, rg, list, width, height, out);                            \
    break;
    TRIAGS_CUDA_CHANNELS(TRIAGS_CASE)
#undef TRIAGS_CASE
    default:
      break;  // the bindings pad C to a supported count
  }
}

}  // namespace cuda
}  // namespace triags
