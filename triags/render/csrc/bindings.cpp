// Thin torch layer over the CPU stages: checks, tensor allocation, pointer passing.
#include <torch/extension.h>

#include <vector>

#include "cpu/raster_cpu.h"

namespace {

using torch::Tensor;

void check(const Tensor& t, const char* name, at::ScalarType dt) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
  TORCH_CHECK(t.scalar_type() == dt, name, " has dtype ", t.scalar_type(), ", expected ", dt);
}

std::vector<Tensor> forward(Tensor means2d, Tensor conic, Tensor opac, Tensor plane,
                            Tensor bounds, Tensor normal, Tensor colors, Tensor bg,
                            Tensor depths, Tensor radii, Tensor rect, int64_t width,
                            int64_t height, int64_t nthreads) {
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
  const int64_t n = means2d.size(0), C = colors.size(1), HW = width * height;
  Tensor splats = torch::empty({n * (int64_t)sizeof(triags::Splat)}, at::kByte);
  auto* sp = reinterpret_cast<triags::Splat*>(splats.data_ptr());
  triags::pack_splats(n, means2d.data_ptr<float>(), conic.data_ptr<float>(),
                      opac.data_ptr<float>(), plane.data_ptr<float>(), bounds.data_ptr<float>(),
                      normal.data_ptr<float>(), sp);
  std::vector<int32_t> offsets, list;
  triags::bin_tiles(n, depths.data_ptr<float>(), radii.data_ptr<int32_t>(),
                    rect.data_ptr<int32_t>(), (int)width, (int)height, offsets, list);
  Tensor t_off = torch::from_blob(offsets.data(), {(int64_t)offsets.size()}, at::kInt).clone();
  Tensor t_list = torch::from_blob(list.data(), {(int64_t)list.size()}, at::kInt).clone();

  auto fopt = torch::TensorOptions().dtype(f32);
  Tensor color = torch::empty({height, width, C}, fopt);
  Tensor alpha = torch::empty({height, width, 1}, fopt);
  Tensor depth = torch::empty({height, width, 1}, fopt);
  Tensor median = torch::empty({height, width, 1}, fopt);
  Tensor nimg = torch::empty({height, width, 3}, fopt);
  Tensor t_final = torch::empty({HW}, fopt);
  Tensor nnorm = torch::empty({HW}, fopt);
  Tensor last = torch::empty({HW}, at::kInt);
  Tensor medpos = torch::empty({HW}, at::kInt);
  triags::ForwardOut out{color.data_ptr<float>(),  alpha.data_ptr<float>(),
                         depth.data_ptr<float>(),  median.data_ptr<float>(),
                         nimg.data_ptr<float>(),   t_final.data_ptr<float>(),
                         nnorm.data_ptr<float>(),  last.data_ptr<int32_t>(),
                         medpos.data_ptr<int32_t>()};
  triags::forward_cpu(sp, colors.data_ptr<float>(), (int)C, bg.data_ptr<float>(),
                      t_off.data_ptr<int32_t>(), t_list.data_ptr<int32_t>(), (int)width,
                      (int)height, (int)nthreads, out);
  return {color, alpha, depth, median, nimg, t_final, nnorm, last, medpos, splats, t_off, t_list};
}

Tensor backward(Tensor splats, Tensor colors, Tensor bg, Tensor offsets, Tensor list,
                int64_t width, int64_t height, int64_t nthreads, Tensor alpha, Tensor depth,
                Tensor nimg, Tensor t_final, Tensor nnorm, Tensor last, Tensor medpos,
                Tensor g_color, Tensor g_alpha, Tensor g_depth, Tensor g_median,
                Tensor g_normal) {
  const auto f32 = at::kFloat;
  for (auto* p : {&g_color, &g_alpha, &g_depth, &g_median, &g_normal}) check(*p, "grad", f32);
  const int64_t n = colors.size(0), C = colors.size(1);
  Tensor grads = torch::empty({n, triags::kGradFixed + C}, torch::TensorOptions().dtype(f32));
  triags::ForwardOut fwd{nullptr,
                         alpha.data_ptr<float>(),
                         depth.data_ptr<float>(),
                         nullptr,
                         nimg.data_ptr<float>(),
                         t_final.data_ptr<float>(),
                         nnorm.data_ptr<float>(),
                         last.data_ptr<int32_t>(),
                         medpos.data_ptr<int32_t>()};
  triags::BackwardIn gin{g_color.data_ptr<float>(), g_alpha.data_ptr<float>(),
                         g_depth.data_ptr<float>(), g_median.data_ptr<float>(),
                         g_normal.data_ptr<float>()};
  triags::backward_cpu(n, reinterpret_cast<const triags::Splat*>(splats.data_ptr()),
                       colors.data_ptr<float>(), (int)C, bg.data_ptr<float>(),
                       offsets.data_ptr<int32_t>(), list.data_ptr<int32_t>(), (int)width,
                       (int)height, (int)nthreads, fwd, gin, grads.data_ptr<float>());
  return grads;
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "RaDe-GS compositing forward (CPU)");
  m.def("backward", &backward, "RaDe-GS compositing backward (CPU)");
}
