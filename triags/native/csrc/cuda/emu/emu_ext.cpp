// The CUDA stages compiled by the host compiler against emu/cuda_emu.h: the exact kernel source
// of pack.cu, tiles.cuh (binning's count/emit/ranges kernels), forward.cu and backward.cu, run on
// the CPU. CUB's scan and radix sort have no host emulation: the caller does those two steps.
// pybind11 only, raw addresses, for tests/render/test_cuda_emulated.py.
#include <pybind11/pybind11.h>

#include "../backward.cu"
#include "../forward.cu"
#include "../pack.cu"
#include "../tiles.cuh"

namespace {

namespace tc = triags::cuda;
template <class T>
T* P(uintptr_t a) {
  return reinterpret_cast<T*>(a);
}

void pack(int64_t n, uintptr_t means2d, uintptr_t conic, uintptr_t opac, uintptr_t plane,
          uintptr_t bounds, uintptr_t normal, uintptr_t out) {
  tc::pack_splats(n, P<float>(means2d), P<float>(conic), P<float>(opac), P<float>(plane),
                  P<float>(bounds), P<float>(normal), P<triags::Splat>(out), nullptr);
}

tc::ForwardOut fwd_out(uintptr_t color, uintptr_t alpha, uintptr_t depth, uintptr_t median,
                       uintptr_t normal, uintptr_t t_final, uintptr_t nnorm, uintptr_t last,
                       uintptr_t medpos) {
  return tc::ForwardOut{P<float>(color), P<float>(alpha),  P<float>(depth),
                        P<float>(median), P<float>(normal), P<float>(t_final),
                        P<float>(nnorm), P<int32_t>(last), P<int32_t>(medpos)};
}

void forward(uintptr_t sp, uintptr_t colors, int C, uintptr_t bg, uintptr_t ranges,
             uintptr_t list, int width, int height, uintptr_t color, uintptr_t alpha,
             uintptr_t depth, uintptr_t median, uintptr_t normal, uintptr_t t_final,
             uintptr_t nnorm, uintptr_t last, uintptr_t medpos) {
  tc::forward(P<triags::Splat>(sp), P<float>(colors), C, P<float>(bg), P<int32_t>(ranges),
              P<int32_t>(list), width, height,
              fwd_out(color, alpha, depth, median, normal, t_final, nnorm, last, medpos),
              nullptr);
}

void backward(uintptr_t sp, uintptr_t colors, int C, uintptr_t bg, uintptr_t ranges,
              uintptr_t list, int width, int height, uintptr_t alpha, uintptr_t depth,
              uintptr_t normal, uintptr_t t_final, uintptr_t nnorm, uintptr_t last,
              uintptr_t medpos, uintptr_t g_color, uintptr_t g_alpha, uintptr_t g_depth,
              uintptr_t g_median, uintptr_t g_normal, uintptr_t grads) {
  const tc::BackwardIn gin{P<float>(g_color), P<float>(g_alpha), P<float>(g_depth),
                           P<float>(g_median), P<float>(g_normal)};
  tc::backward(P<triags::Splat>(sp), P<float>(colors), C, P<float>(bg), P<int32_t>(ranges),
               P<int32_t>(list), width, height,
               fwd_out(0, alpha, depth, 0, normal, t_final, nnorm, last, medpos), gin,
               P<float>(grads), nullptr);
}

void count(int64_t n, uintptr_t sp, uintptr_t radii, uintptr_t rect, uintptr_t counts) {
  namespace tl = tc::tiles;
  TRIAGS_LAUNCH(tl::count_kernel, dim3(tl::blocks_for(n)), dim3(tl::kThreads), nullptr)
  (n, P<triags::Splat>(sp), P<int32_t>(radii), P<int32_t>(rect), P<int64_t>(counts));
}

void emit(int64_t n, uintptr_t sp, uintptr_t depths, uintptr_t radii, uintptr_t rect, int gx,
          uintptr_t offsets, uintptr_t keys, uintptr_t vals) {
  namespace tl = tc::tiles;
  TRIAGS_LAUNCH(tl::emit_kernel, dim3(tl::blocks_for(n)), dim3(tl::kThreads), nullptr)
  (n, P<triags::Splat>(sp), P<float>(depths), P<int32_t>(radii), P<int32_t>(rect), gx,
   P<int64_t>(offsets), P<uint64_t>(keys), P<int32_t>(vals));
}

void ranges(int64_t npairs, uintptr_t keys, uintptr_t out) {
  namespace tl = tc::tiles;
  TRIAGS_LAUNCH(tl::ranges_kernel, dim3(tl::blocks_for(npairs)), dim3(tl::kThreads), nullptr)
  (npairs, P<uint64_t>(keys), P<int32_t>(out));
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.attr("SPLAT_BYTES") = (int)sizeof(triags::Splat);
  m.attr("GRAD_FIXED") = tc::kGradFixed;
  m.def("padded_channels", &tc::padded_channels);
  m.def("pack", &pack);
  m.def("count", &count);
  m.def("emit", &emit);
  m.def("ranges", &ranges);
  m.def("forward", &forward);
  m.def("backward", &backward);
}
