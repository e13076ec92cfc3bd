// Thin torch layer over the CUDA stages: checks, tensor allocation on the current stream, colour
// padding to a compiled channel count. forward/backward take and return exactly what the CPU
// extension's do (../bindings.cpp), so one autograd Function serves both backends; the only
// difference is that the tile "offsets" slot holds (ntiles, 2) [start, end) ranges.
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/extension.h>

#include <limits>
#include <vector>

#include "raster_cuda.h"

namespace {

using torch::Tensor;
namespace tc = triags::cuda;

void check(const Tensor& t, const char* name, at::ScalarType dt) {
  TORCH_CHECK(t.is_cuda(), name, " must be a CUDA tensor");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
  TORCH_CHECK(t.scalar_type() == dt, name, " has dtype ", t.scalar_type(), ", expected ", dt);
}

void check_launch(const char* stage) {
  const cudaError_t err = tc::last_error();
  TORCH_CHECK(err == cudaSuccess, "triags CUDA ", stage, ": ", cudaGetErrorString(err));
}

int padded(int64_t C) {
  const int cp = tc::padded_channels((int)C);
  TORCH_CHECK(C >= 1 && cp > 0, "the CUDA rasterizer supports 1..", tc::kMaxChannels,
              " colour channels, got ", C);
  return cp;
}

// (rows, C) -> (rows, Cp) with zero channels appended (no copy when Cp == C).
Tensor pad_channels(const Tensor& t, int64_t cp) {
  const int64_t C = t.size(-1);
  if (C == cp) return t.contiguous();
  std::vector<int64_t> shape(t.sizes().begin(), t.sizes().end());
  shape.back() = cp;
  Tensor out = torch::zeros(shape, t.options());
  out.narrow(-1, 0, C).copy_(t);
  return out;
}

std::vector<Tensor> forward(Tensor means2d, Tensor conic, Tensor opac, Tensor plane,
                            Tensor bounds, Tensor normal, Tensor colors, Tensor bg,
                            Tensor depths, Tensor radii, Tensor rect, int64_t width,
                            int64_t height, int64_t nthreads) {
  (void)nthreads;  // the CPU extension's thread count; unused on the GPU
  const auto f32 = at::kFloat, i32 = at::kInt;
  check(means2d, "means2d", f32);
  check(conic, "conic", f32);
  check(opac, "opacity", f32);
  check(plane, "plane", f32);
  check(bounds, "bounds", f32);
  check(normal, "normal", f32);
  check(colors, "colors", f32);
  check(bg, "background", f32);
  check(depths, "depths", f32);
  check(radii, "radii", i32);
  check(rect, "rect", i32);
  const c10::cuda::CUDAGuard guard(means2d.device());
  const cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const int64_t n = means2d.size(0), C = colors.size(1), HW = width * height;
  const int64_t cp = padded(C);
  const Tensor colors_p = pad_channels(colors, cp), bg_p = pad_channels(bg, cp);
  const auto dev = means2d.options();
  const int64_t gx = (width + triags::kTile - 1) / triags::kTile;
  const int64_t gy = (height + triags::kTile - 1) / triags::kTile;

  std::vector<Tensor> keep;  // scratch buffers, freed (stream-ordered) when we return
  tc::Scratch scratch = [&](size_t bytes) -> void* {
    keep.push_back(torch::empty({(int64_t)std::max<size_t>(bytes, 1)}, dev.dtype(at::kByte)));
    return keep.back().data_ptr();
  };
  Tensor splats = torch::empty({n * (int64_t)sizeof(triags::Splat)}, dev.dtype(at::kByte));
  auto* sp = reinterpret_cast<triags::Splat*>(splats.data_ptr());
  tc::pack_splats(n, means2d.data_ptr<float>(), conic.data_ptr<float>(), opac.data_ptr<float>(),
                  plane.data_ptr<float>(), bounds.data_ptr<float>(), normal.data_ptr<float>(), sp,
                  stream);
  check_launch("pack");
  Tensor offsets = torch::empty({std::max<int64_t>(n, 1)}, dev.dtype(at::kLong));
  const int64_t npairs =
      tc::count_pairs(n, sp, radii.data_ptr<int32_t>(), rect.data_ptr<int32_t>(), (int)width,
                      (int)height, offsets.data_ptr<int64_t>(), scratch, stream);
  check_launch("count");
  TORCH_CHECK(npairs <= std::numeric_limits<int32_t>::max(), "the CUDA rasterizer got ", npairs,
              " (tile, Gaussian) pairs; at most 2^31 - 1 are supported (render smaller images "
              "or fewer Gaussians)");
  Tensor list = torch::empty({std::max<int64_t>(npairs, 1)}, dev.dtype(i32));
  Tensor ranges = torch::empty({gx * gy, 2}, dev.dtype(i32));
  tc::bin_pairs(n, sp, depths.data_ptr<float>(), radii.data_ptr<int32_t>(),
                rect.data_ptr<int32_t>(), (int)width, (int)height, offsets.data_ptr<int64_t>(),
                npairs, list.data_ptr<int32_t>(), ranges.data_ptr<int32_t>(), scratch, stream);
  check_launch("binning");

  Tensor color = torch::empty({height, width, cp}, dev.dtype(f32));
  Tensor alpha = torch::empty({height, width, 1}, dev.dtype(f32));
  Tensor depth = torch::empty({height, width, 1}, dev.dtype(f32));
  Tensor median = torch::empty({height, width, 1}, dev.dtype(f32));
  Tensor nimg = torch::empty({height, width, 3}, dev.dtype(f32));
  Tensor t_final = torch::empty({HW}, dev.dtype(f32));
  Tensor nnorm = torch::empty({HW}, dev.dtype(f32));
  Tensor last = torch::empty({HW}, dev.dtype(i32));
  Tensor medpos = torch::empty({HW}, dev.dtype(i32));
  tc::ForwardOut out{color.data_ptr<float>(),  alpha.data_ptr<float>(),
                     depth.data_ptr<float>(),  median.data_ptr<float>(),
                     nimg.data_ptr<float>(),   t_final.data_ptr<float>(),
                     nnorm.data_ptr<float>(),  last.data_ptr<int32_t>(),
                     medpos.data_ptr<int32_t>()};
  tc::forward(sp, colors_p.data_ptr<float>(), (int)cp, bg_p.data_ptr<float>(),
              ranges.data_ptr<int32_t>(), list.data_ptr<int32_t>(), (int)width, (int)height, out,
              stream);
  check_launch("forward");
  if (cp != C) color = color.narrow(2, 0, C).contiguous();
  return {color, alpha, depth, median, nimg, t_final, nnorm, last, medpos, splats, ranges, list};
}

Tensor backward(Tensor splats, Tensor colors, Tensor bg, Tensor ranges, Tensor list,
                int64_t width, int64_t height, int64_t nthreads, Tensor alpha, Tensor depth,
                Tensor nimg, Tensor t_final, Tensor nnorm, Tensor last, Tensor medpos,
                Tensor g_color, Tensor g_alpha, Tensor g_depth, Tensor g_median,
                Tensor g_normal) {
  (void)nthreads;
  const auto f32 = at::kFloat;
  check(colors, "colors", f32);
  check(bg, "background", f32);
  const c10::cuda::CUDAGuard guard(colors.device());
  const cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const int64_t n = colors.size(0), C = colors.size(1);
  const int64_t cp = padded(C);
  const Tensor colors_p = pad_channels(colors, cp), bg_p = pad_channels(bg, cp);
  // Autograd may hand over expanded or strided gradients.
  Tensor gc = pad_channels(g_color.to(f32).contiguous(), cp);
  Tensor ga = g_alpha.to(f32).contiguous(), gd = g_depth.to(f32).contiguous();
  Tensor gm = g_median.to(f32).contiguous(), gn = g_normal.to(f32).contiguous();
  for (auto* p : {&gc, &ga, &gd, &gm, &gn}) check(*p, "grad", f32);
  Tensor grads = torch::zeros({n, tc::kGradFixed + cp}, colors.options().dtype(f32));
  tc::ForwardOut fwd{nullptr,
                     alpha.data_ptr<float>(),
                     depth.data_ptr<float>(),
                     nullptr,
                     nimg.data_ptr<float>(),
                     t_final.data_ptr<float>(),
                     nnorm.data_ptr<float>(),
                     last.data_ptr<int32_t>(),
                     medpos.data_ptr<int32_t>()};
  tc::BackwardIn gin{gc.data_ptr<float>(), ga.data_ptr<float>(), gd.data_ptr<float>(),
                     gm.data_ptr<float>(), gn.data_ptr<float>()};
  if (n > 0)
    tc::backward(reinterpret_cast<const triags::Splat*>(splats.data_ptr()),
                 colors_p.data_ptr<float>(), (int)cp, bg_p.data_ptr<float>(),
                 ranges.data_ptr<int32_t>(), list.data_ptr<int32_t>(), (int)width, (int)height,
                 fwd, gin, grads.data_ptr<float>(), stream);
  check_launch("backward");
  if (cp != C) grads = grads.narrow(1, 0, tc::kGradFixed + C).contiguous();
  return grads;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "RaDe-GS compositing forward (CUDA)");
  m.def("backward", &backward, "RaDe-GS compositing backward (CUDA)");
}
