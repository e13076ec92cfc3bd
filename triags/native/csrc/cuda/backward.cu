// Back-to-front gradient of the compositing, recovering T by division (T_before = T / (1 - a)),
// the CPU backward's recursion per pixel. One block per tile walks the tile's list from the last
// contributor of any of its pixels down to the first, in shared-memory batches. Each warp sums
// its 32 pixels' gradient of a Gaussian with shuffles and lane 0 adds the sum to the global
// record with atomics (32x fewer atomics than one per pixel; order-dependent rounding only).
#include "common.cuh"

namespace triags {
namespace cuda {

namespace {

template <int C>
__global__ void __launch_bounds__(kBlock)
    backward_kernel(const Splat* __restrict__ sp, const float* __restrict__ colors,
                    const float* __restrict__ bg, const int2* __restrict__ ranges,
                    const int32_t* __restrict__ list, int width, int height, ForwardOut fwd,
                    BackwardIn gin, float* __restrict__ grads) {
  constexpr bool kSharedColors = C <= 16;
  constexpr int S = kGradFixed + C;
  __shared__ Splat s_sp[kBlock];
  __shared__ float s_col[kSharedColors ? kBlock * C : 1];
  __shared__ int32_t s_id[kBlock];
  __shared__ int s_maxlast;

  const int gx = (width + kTile - 1) / kTile;
  const int tile = blockIdx.y * gx + blockIdx.x;
  const int x0 = blockIdx.x * kTile, y0 = blockIdx.y * kTile;
  const int lx = threadIdx.x, ly = threadIdx.y, tid = ly * kTile + lx;
  const int x = x0 + lx, y = y0 + ly;
  const bool inside = x < width && y < height;
  const float u = (float)lx + ((float)x0 + 0.5f);
  const float v = (float)y + 0.5f;
  const int2 rg = ranges[tile];

  // Pixel-level preparation: normalised depth and normal, the background term.
  float T = 0.0f, R = 0.0f, GD = 0.0f, GA = 0.0f, GN0 = 0.0f, GN1 = 0.0f, GN2 = 0.0f;
  float GM = 0.0f;
  float GC[C];
#pragma unroll
  for (int c = 0; c < C; ++c) GC[c] = 0.0f;
  int last = 0, medpos = -1;
  if (inside) {
    const int64_t p = (int64_t)y * width + x;
    const float a = fwd.alpha[p];
    GA = gin.g_alpha[p];
    if (a > 0.0f) {
      GD = gin.g_depth[p] / a;
      GA -= gin.g_depth[p] * fwd.depth[p] / a;
    }
    const float* nh = fwd.normal + 3 * p;
    const float* gn = gin.g_normal + 3 * p;
    const float nn = fwd.nnorm[p];
    if (nn * nn >= kNormalEps * kNormalEps) {
      const float dp = gn[0] * nh[0] + gn[1] * nh[1] + gn[2] * nh[2];
      GN0 = (gn[0] - dp * nh[0]) / nn;
      GN1 = (gn[1] - dp * nh[1]) / nn;
      GN2 = (gn[2] - dp * nh[2]) / nn;
    } else {
      GN0 = gn[0] / kNormalEps;
      GN1 = gn[1] / kNormalEps;
      GN2 = gn[2] / kNormalEps;
    }
#pragma unroll
    for (int c = 0; c < C; ++c) {
      GC[c] = gin.g_color[p * C + c];
      R += GC[c] * bg[c];
    }
    T = fwd.t_final[p];
    GM = gin.g_median[p];
    last = fwd.last[p];
    medpos = fwd.medpos[p];
  }
  if (tid == 0) s_maxlast = 0;
  __syncthreads();
  atomicMax(&s_maxlast, last);
  __syncthreads();
  const int top_end = max(s_maxlast, rg.x);

  for (int top = top_end; top > rg.x; top -= kBlock) {
    const int cnt = min(kBlock, top - rg.x);
    __syncthreads();  // the previous batch is consumed
    if (tid < cnt) {
      const int32_t g = list[top - 1 - tid];
      s_id[tid] = g;
      s_sp[tid] = sp[g];
      if constexpr (kSharedColors) {
#pragma unroll
        for (int c = 0; c < C; ++c) s_col[tid * C + c] = colors[(int64_t)g * C + c];
      }
    }
    __syncthreads();
    for (int j = 0; j < cnt; ++j) {
      const int k = top - 1 - j;
      const Splat& s = s_sp[j];
      PairAlpha pa = pair_alpha(s, u, v);
      const bool ok = inside && k < last && row_reachable(s, y0, ly) && pa.ok;
      if (!__any_sync(kFullMask, ok)) continue;  // warp-uniform
      const float* cg = kSharedColors ? s_col + j * C : colors + (int64_t)s_id[j] * C;
      float g[S];
#pragma unroll
      for (int i = 0; i < S; ++i) g[i] = 0.0f;
      if (ok) {
        const float alpha = pa.alpha;
        const float Tj = T / (1.0f - alpha);
        const float w = alpha * Tj;
        float iz = pair_inverse_depth(s, u, v);
        const bool unclamped = (iz >= s.lo) && (iz <= s.hi);
        iz = fminf(fmaxf(iz, s.lo), s.hi);
        const float z = 1.0f / iz;
        float f = GD * z + GN0 * s.nx + GN1 * s.ny + GN2 * s.nz + GA;
#pragma unroll
        for (int c = 0; c < C; ++c) {
          f += GC[c] * cg[c];
          g[kGradFixed + c] = w * GC[c];
        }
        const float gz = w * GD + (k == medpos ? GM : 0.0f);
        const float gi = unclamped ? -gz * z * z : 0.0f;
        g[7] = gi * u;  // pa
        g[8] = gi * v;  // pb
        g[9] = gi;      // pc
        g[10] = w * GN0;
        g[11] = w * GN1;
        g[12] = w * GN2;
        const float galpha = Tj * (f - R);
        R = alpha * f + (1.0f - alpha) * R;
        T = Tj;
        const bool uncapped = pa.raw <= kAlphaMax;
        const float gpow = uncapped ? galpha * alpha : 0.0f;
        g[6] = uncapped ? galpha * pa.ex : 0.0f;  // opacity
        float pdx, pdy;
        falloff_power_grad(pa.dx, pa.dy, s.A, s.B, s.C, pdx, pdy);
        const float gdx = gpow * pdx, gdy = gpow * pdy;
        g[0] = -gdx;                        // mx (d = pixel - centre)
        g[1] = -gdy;                        // my
        g[2] = fabsf(gdx) + fabsf(gdy);     // GOF/AbsGS absolute tap
        g[3] = gpow * (-0.5f) * pa.dx * pa.dx;
        g[4] = -gpow * pa.dx * pa.dy;
        g[5] = gpow * (-0.5f) * pa.dy * pa.dy;
      }
      float* o = grads + (int64_t)s_id[j] * S;
      const int lane = tid & 31;
#pragma unroll
      for (int i = 0; i < S; ++i) {
        const float sum = warp_sum(g[i]);
        if (lane == 0 && sum != 0.0f) atomicAdd(o + i, sum);
      }
    }
  }
}

}  // namespace

void backward(const Splat* sp, const float* colors, int C, const float* bg,
              const int32_t* ranges, const int32_t* list, int width, int height,
              const ForwardOut& fwd, const BackwardIn& gin, float* grads, cudaStream_t stream) {
  const dim3 grid((width + kTile - 1) / kTile, (height + kTile - 1) / kTile);
  const dim3 block(kTile, kTile);
  const auto* rg = reinterpret_cast<const int2*>(ranges);
  switch (C) {
#define TRIAGS_CASE(N)                                                         \
  case N:                                                                      \
    TRIAGS_LAUNCH(backward_kernel<N>, grid, block, stream)                     \
    (sp, colors, bg, rg, list, width, height, fwd, gin, grads);                \
    break;
    TRIAGS_CUDA_CHANNELS(TRIAGS_CASE)
#undef TRIAGS_CASE
    default:
      break;
  }
}

}  // namespace cuda
}  // namespace triags
