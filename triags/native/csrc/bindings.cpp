// The raw-address binding of every CPU kernel (rasterizer and losses). Nothing calls it but
// triags/native/cpu.py, which checks each tensor's shape, dtype and device, allocates the
// outputs and passes data addresses; this keeps the extension free of the torch C++ headers, so
// it builds in seconds, not minutes.
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <array>
#include <cstdint>
#include <stdexcept>
#include <vector>

#include "cpu/raster_cpu.h"
#include "losses/losses_cpu.h"

namespace py = pybind11;
using addr = std::uintptr_t;

template <class T>
static T* P(addr a) {
  return reinterpret_cast<T*>(a);
}

static void pack(int64_t n, int64_t m, addr ids, addr means2d, addr conic, addr opac,
                 addr plane, addr bounds, addr normal, addr out) {
  triags::pack_splats(n, m, P<int32_t>(ids), P<float>(means2d), P<float>(conic), P<float>(opac),
                      P<float>(plane), P<float>(bounds), P<float>(normal),
                      P<triags::Splat>(out));
}

static int64_t sort_and_count(int64_t n, addr depths, addr radii, addr rect, int w, int h,
                              addr tile_mask, addr sorted_ids, addr offsets) {
  return triags::sort_and_count(n, P<float>(depths), P<int32_t>(radii), P<int32_t>(rect), w, h,
                                P<uint8_t>(tile_mask), P<int32_t>(sorted_ids),
                                P<int32_t>(offsets));
}

static void fill_tiles(int64_t m, addr sorted_ids, addr rect, int w, int h, addr tile_mask,
                       addr offsets, addr list, addr ent, addr gstart) {
  triags::fill_tiles(m, P<int32_t>(sorted_ids), P<int32_t>(rect), w, h, P<uint8_t>(tile_mask),
                     P<int32_t>(offsets), P<int32_t>(list), P<int32_t>(ent), P<int32_t>(gstart));
}

static void forward(addr splats, addr colors, int C, addr bg, addr offsets, addr list, int w,
                    int h, int nthreads, addr color, addr alpha, addr depth, addr median,
                    addr normal, addr t_final, addr nnorm, addr last, addr medpos,
                    addr stats, bool median_only, addr pixel_mask) {
  triags::ForwardOut out{P<float>(color),   P<float>(alpha),   P<float>(depth),
                         P<float>(median),  P<float>(normal),  P<float>(t_final),
                         P<float>(nnorm),   P<int32_t>(last),  P<int32_t>(medpos),
                         P<int64_t>(stats)};
  triags::forward_cpu(P<triags::Splat>(splats), P<float>(colors), C, P<float>(bg),
                      P<int32_t>(offsets), P<int32_t>(list), w, h, nthreads, out, median_only,
                      P<uint8_t>(pixel_mask));
}

static void backward_median(int64_t n, addr splats, addr list, int w, int h, addr medpos,
                            addr g_median, addr g_plane) {
  triags::backward_median_cpu(n, P<triags::Splat>(splats), P<int32_t>(list), w, h,
                              P<int32_t>(medpos), P<float>(g_median), P<float>(g_plane));
}

static void backward(int64_t n, addr splats, addr colors, int C, addr bg, addr offsets,
                     addr list, addr sorted_ids, addr ent, addr gstart, int64_t m, int w, int h, int nthreads, addr alpha, addr depth, addr normal,
                     addr t_final, addr nnorm, addr last, addr medpos, addr g_color,
                     addr g_alpha, addr g_depth, addr g_median, addr g_normal, addr grads) {
  triags::ForwardOut fwd{nullptr,          P<float>(alpha),  P<float>(depth),
                         nullptr,          P<float>(normal), P<float>(t_final),
                         P<float>(nnorm),  P<int32_t>(last), P<int32_t>(medpos)};
  triags::BackwardIn gin{P<float>(g_color), P<float>(g_alpha), P<float>(g_depth),
                         P<float>(g_median), P<float>(g_normal)};
  const triags::Bins bins{P<int32_t>(offsets), P<int32_t>(list), P<int32_t>(sorted_ids),
                          P<int32_t>(ent), P<int32_t>(gstart), m};
  triags::backward_cpu(n, P<triags::Splat>(splats), P<float>(colors), C, P<float>(bg), bins, w, h,
                       nthreads, fwd, gin, P<float>(grads));
}

static void footprint_tiles(int64_t n, addr pixels, addr depth, int W, int H, addr K, addr V,
                            addr Kn, addr Vn, int Wn, int Hn, addr mask, addr pixel_mask) {
  triags::footprint_tiles(n, P<int64_t>(pixels), P<float>(depth), W, H, P<float>(K), P<float>(V),
                          P<float>(Kn), P<float>(Vn), Wn, Hn, P<uint8_t>(mask),
                          P<uint8_t>(pixel_mask));
}

static int64_t depth_blocks(addr depth, int W, int H, int b, addr out) {
  return triags::depth_blocks(P<float>(depth), W, H, b, P<int64_t>(out));
}

static int64_t block_pixels(addr depth, int W, int H, int b, addr chosen, addr out) {
  return triags::block_pixels(P<float>(depth), W, H, b, P<uint8_t>(chosen), P<int64_t>(out));
}

static int64_t kept_pixels(int64_t n, addr err, addr valid, float threshold, addr weight,
                           addr idx, addr finite) {
  return triags::kept_pixels(n, P<float>(err), P<uint8_t>(valid), threshold, P<float>(weight),
                             P<int64_t>(idx), P<uint8_t>(finite));
}

static int64_t below_weights(int64_t n, addr x, float threshold, addr w, addr out, addr finite) {
  return triags::below_weights(n, P<float>(x), threshold, P<float>(w), P<float>(out),
                               P<uint8_t>(finite));
}

static void geo_forward(int64_t n, addr uv, addr d, addr K, addr V, addr Kn, addr Vn, addr Dn,
                        int Wn, int Hn, float min_depth, addr err, addr valid, int nt) {
  triags::geo_forward(n, P<float>(uv), P<float>(d), P<float>(K), P<float>(V), P<float>(Kn),
                      P<float>(Vn), P<float>(Dn), Wn, Hn, min_depth, P<float>(err),
                      P<uint8_t>(valid), nt);
}

static void geo_backward(int64_t n, addr uv, addr d, addr K, addr V, addr Kn, addr Vn, addr Dn,
                         int Wn, int Hn, float min_depth, addr g_err, addr g_d, addr g_Dn,
                         addr g_rel, int nt) {
  triags::geo_backward(n, P<float>(uv), P<float>(d), P<float>(K), P<float>(V), P<float>(Kn),
                       P<float>(Vn), P<float>(Dn), Wn, Hn, min_depth, P<float>(g_err),
                       P<float>(g_d), P<float>(g_Dn), P<double>(g_rel), nt);
}

static void plane_homographies(int64_t n, addr uv, addr d, addr nrm, addr K, addr V, addr Kn,
                               addr Vn, addr H) {
  triags::plane_homographies(n, P<float>(uv), P<float>(d), P<float>(nrm), P<float>(K),
                             P<float>(V), P<float>(Kn), P<float>(Vn), P<float>(H));
}

static void plane_homographies_backward(int64_t n, addr uv, addr d, addr nrm, addr K, addr V,
                                        addr Kn, addr Vn, addr g_H, addr g_d, addr g_n,
                                        addr g_rel) {
  triags::plane_homographies_backward(n, P<float>(uv), P<float>(d), P<float>(nrm), P<float>(K),
                                      P<float>(V), P<float>(Kn), P<float>(Vn), P<float>(g_H),
                                      P<float>(g_d), P<float>(g_n), P<double>(g_rel));
}

static triags::Camera camera(addr viewmat, addr K, addr Kinv, int w, int h, float near_plane,
                             float far_plane, float kernel) {
  return triags::make_camera(P<float>(viewmat), P<float>(K), P<float>(Kinv), w, h, near_plane,
                             far_plane, kernel);
}

static void preprocess(int64_t n, addr means, addr quats, addr scales, addr opac, addr viewmat,
                       addr K, addr Kinv, int w, int h, float near_plane, float far_plane,
                       float kernel, addr means2d, addr conic, addr opac_out, addr plane,
                       addr bounds, addr normal, addr depths, addr radii, addr rect,
                       addr tile_mask) {
  const triags::Camera cam = camera(viewmat, K, Kinv, w, h, near_plane, far_plane, kernel);
  triags::PreprocessOut out{P<float>(means2d), P<float>(conic),  P<float>(opac_out),
                            P<float>(plane),   P<float>(bounds), P<float>(normal),
                            P<float>(depths),  P<int32_t>(radii), P<int32_t>(rect)};
  triags::preprocess_forward(n, P<float>(means), P<float>(quats), P<float>(scales), P<float>(opac),
                             cam, out, P<uint8_t>(tile_mask));
}

static void preprocess_backward(int64_t n, addr means, addr quats, addr scales, addr opac,
                                addr radii, addr viewmat, addr K, addr Kinv, int w, int h,
                                float near_plane, float far_plane, float kernel,
                                std::array<addr, 5> g_ptr, std::array<int64_t, 5> g_row,
                                std::array<int64_t, 5> g_col, addr g_means, addr g_quats,
                                addr g_scales, addr g_opac, addr g_viewmat, int nthreads) {
  const triags::Camera cam = camera(viewmat, K, Kinv, w, h, near_plane, far_plane, kernel);
  triags::ProjectionGrads grads;
  for (int p = 0; p < 5; ++p) {
    grads.ptr[p] = P<float>(g_ptr[p]);
    grads.row[p] = g_row[p];
    grads.col[p] = g_col[p];
  }
  triags::preprocess_backward(n, P<float>(means), P<float>(quats), P<float>(scales),
                              P<float>(opac), P<int32_t>(radii), cam, grads, P<float>(g_means),
                              P<float>(g_quats), P<float>(g_scales), P<float>(g_opac),
                              P<float>(g_viewmat), nthreads);
}

static void sh_forward(int64_t n, int K, int C, int degree, addr means, addr dc, int64_t sd,
                       addr rest, int64_t sr, addr campos, addr out, int nt) {
  triags::sh_forward(n, K, C, degree, P<float>(means), P<float>(dc), sd, P<float>(rest), sr,
                     P<float>(campos), P<float>(out), nt);
}

static void sh_backward(int64_t n, int K, int C, int degree, addr means, addr dc, int64_t sd,
                        addr rest, int64_t sr, addr campos, addr g_out, int64_t sg,
                        addr g_dc, addr g_rest, addr g_means, int nt) {
  triags::sh_backward(n, K, C, degree, P<float>(means), P<float>(dc), sd, P<float>(rest), sr,
                      P<float>(campos), P<float>(g_out), sg, P<float>(g_dc), P<float>(g_rest),
                      P<float>(g_means), nt);
}

static void ssim_target_stats(int H, int W, int C, addr y, addr g, int win, addr ystats,
                              int nt) {
  triags::ssim_target_stats(H, W, C, P<float>(y), P<float>(g), win, P<float>(ystats), nt);
}

static double ssim_forward(int H, int W, int C, addr x, addr y, addr ystats, addr g, int win,
                           addr xstats, int nt) {
  return triags::ssim_forward(H, W, C, P<float>(x), P<float>(y), P<float>(ystats), P<float>(g),
                              win, P<float>(xstats), nt);
}

static void ssim_backward(int H, int W, int C, addr x, addr y, addr ystats, addr xstats, addr g,
                          int win, float grad, addr gx, int nt) {
  triags::ssim_backward(H, W, C, P<float>(x), P<float>(y), P<float>(ystats), P<float>(xstats),
                        P<float>(g), win, grad, P<float>(gx), nt);
}

static void depth_normal_forward(int H, int W, int nmaps, addr normal, addr depths, addr rays,
                                 addr err, int nt) {
  triags::depth_normal_forward(H, W, nmaps, P<float>(normal), P<float>(depths), P<float>(rays),
                               P<float>(err), nt);
}

static void depth_normal_backward(int H, int W, int nmaps, addr normal, addr depths, addr rays,
                                  addr g_err, addr g_normal, addr g_depths, int nt) {
  triags::depth_normal_backward(H, W, nmaps, P<float>(normal), P<float>(depths), P<float>(rays),
                                P<float>(g_err), P<float>(g_normal), P<float>(g_depths), nt);
}

static void consensus_solve(int64_t Pn, int V, addr cams, addr O, addr w, addr X0, addr s,
                            addr x, addr ok, int nt) {
  triags::consensus_solve(Pn, V, P<float>(cams), P<float>(O), P<float>(w), P<float>(X0),
                          P<float>(s), P<float>(x), P<uint8_t>(ok), nt);
}

static void consensus_irls(int64_t Pn, int V, addr cams, addr O, addr w, addr X0, addr s, addr Y,
                           float scale, int iters, addr x, addr ok, addr w_out, int nt) {
  triags::consensus_irls(Pn, V, P<float>(cams), P<float>(O), P<float>(w), P<float>(X0),
                         P<float>(s), P<float>(Y), scale, iters, P<float>(x), P<uint8_t>(ok),
                         P<float>(w_out), nt);
}

static void consensus_solve_backward(int64_t Pn, int V, addr cams, addr O, addr w, addr X0,
                                     addr s, addr g_x, addr g_O, int nt) {
  triags::consensus_solve_backward(Pn, V, P<float>(cams), P<float>(O), P<float>(w), P<float>(X0),
                                   P<float>(s), P<float>(g_x), P<float>(g_O), nt);
}

static void tggc_observations(int64_t Pn, int k, addr Xr, addr ray, addr uv, addr Kref, addr Vref,
                              addr Ks, addr Vs, addr maps, addr sizes, float rel, float occ,
                              addr o, addr Y, addr ok, int nt) {
  triags::tggc_observations(Pn, k, P<float>(Xr), P<float>(ray), P<float>(uv), P<float>(Kref),
                            P<float>(Vref), P<float>(Ks), P<float>(Vs), P<int64_t>(maps),
                            P<int>(sizes), rel, occ, P<float>(o), P<float>(Y), P<uint8_t>(ok), nt);
}

static void tggc_observations_backward(int64_t Pn, int k, addr Xr, addr ray, addr uv, addr Kref,
                                       addr Vref, addr Ks, addr Vs, addr maps, addr sizes,
                                       float rel, float occ, addr g_o, addr g_Xr, addr g_taps,
                                       addr base, int nt) {
  triags::tggc_observations_backward(Pn, k, P<float>(Xr), P<float>(ray), P<float>(uv),
                                     P<float>(Kref), P<float>(Vref), P<float>(Ks), P<float>(Vs),
                                     P<int64_t>(maps), P<int>(sizes), rel, occ, P<float>(g_o),
                                     P<float>(g_Xr), P<float>(g_taps), P<int64_t>(base), nt);
}

static int tggc_loss_fused(int64_t Pn, int k, addr D, int W, int H, addr pix,
                           const std::vector<int64_t>& views, const std::vector<int64_t>& maps,
                           float rel, float occ, int min_views, float irls_scale, int iters,
                           double sigma, int gm, double max_r2, int through, addr rho,
                           addr valid, addr residual, addr Xstar, addr n_views, addr view_valid,
                           addr g_d, addr g_taps, addr base, addr g_V, addr stats, addr g_D,
                           const std::vector<int64_t>& gmaps, int nt) {
  if ((int64_t)views.size() != 2 * (k + 1) || (int64_t)maps.size() != 3 * k || gmaps.size() % 2)
    throw std::invalid_argument("tggc_loss_fused: views, maps or gmaps of the wrong length");
  return triags::tggc_loss_fused(
      Pn, k, P<float>(D), W, H, P<int64_t>(pix), views.data(), maps.data(), rel, occ, min_views,
      irls_scale, iters, sigma, gm, max_r2, through, P<float>(rho), P<uint8_t>(valid),
      P<float>(residual), P<float>(Xstar), P<int64_t>(n_views), P<uint8_t>(view_valid),
      P<float>(g_d), P<float>(g_taps), P<int64_t>(base), P<double>(g_V), P<double>(stats),
      P<float>(g_D), gmaps.data(), (int)(gmaps.size() / 2), nt);
}

static void ncc_forward(int64_t Pn, addr H, addr uv, addr ref, int rw, int rh, addr nb, int nw,
                        int nh, float s_r, float s_n, int radius, addr score, addr taps,
                        int nt) {
  triags::ncc_forward(Pn, P<float>(H), P<float>(uv), P<float>(ref), rw, rh, P<float>(nb), nw, nh,
                      s_r, s_n, radius, P<float>(score), P<float>(taps), nt);
}

static void ncc_backward(int64_t Pn, addr H, addr uv, addr ref, int rw, int rh, addr nb, int nw,
                         int nh, float s_r, float s_n, int radius, addr g_score, addr taps,
                         addr g_H, int nt) {
  triags::ncc_backward(Pn, P<float>(H), P<float>(uv), P<float>(ref), rw, rh, P<float>(nb), nw,
                       nh, s_r, s_n, radius, P<float>(g_score), P<float>(taps), P<float>(g_H),
                       nt);
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  const auto nogil = py::call_guard<py::gil_scoped_release>();
  m.attr("SPLAT_BYTES") = (int)sizeof(triags::Splat);
  m.attr("TILE") = triags::kTile;
  m.attr("GRAD_FIXED") = triags::kGradFixed;
  m.def("preprocess", &preprocess, nogil);
  m.def("preprocess_backward", &preprocess_backward, nogil);
  m.def("pack", &pack, nogil);
  m.def("sort_and_count", &sort_and_count, nogil);
  m.def("fill_tiles", &fill_tiles, nogil);
  m.def("forward", &forward, nogil);
  m.def("backward", &backward, nogil);
  m.def("backward_median", &backward_median, nogil);
  m.def("footprint_tiles", &footprint_tiles, nogil);
  m.def("depth_blocks", &depth_blocks, nogil);
  m.def("block_pixels", &block_pixels, nogil);
  m.def("kept_pixels", &kept_pixels, nogil);
  m.def("below_weights", &below_weights, nogil);
  m.def("geo_forward", &geo_forward, nogil);
  m.def("geo_backward", &geo_backward, nogil);
  m.def("plane_homographies", &plane_homographies, nogil);
  m.def("plane_homographies_backward", &plane_homographies_backward, nogil);
  m.def("sh_forward", &sh_forward, nogil);
  m.def("sh_backward", &sh_backward, nogil);
  m.def("ssim_target_stats", &ssim_target_stats, nogil);
  m.def("ssim_forward", &ssim_forward, nogil);
  m.def("ssim_backward", &ssim_backward, nogil);
  m.def("depth_normal_forward", &depth_normal_forward, nogil);
  m.def("depth_normal_backward", &depth_normal_backward, nogil);
  m.def("consensus_solve", &consensus_solve, nogil);
  m.def("consensus_solve_backward", &consensus_solve_backward, nogil);
  m.def("consensus_irls", &consensus_irls, nogil);
  m.def("tggc_observations", &tggc_observations, nogil);
  m.def("tggc_observations_backward", &tggc_observations_backward, nogil);
  m.def("tggc_loss_fused", &tggc_loss_fused, nogil);
  m.def("ncc_forward", &ncc_forward, nogil);
  m.def("ncc_backward", &ncc_backward, nogil);
}
