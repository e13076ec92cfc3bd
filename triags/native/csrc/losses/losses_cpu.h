// CPU kernels of the training losses: SSIM, depth-normal consistency, and TGGC's neighbour
// observations and consensus solve. Raw pointers only, like the rasterizer's stages; the
// tensor-checking wrappers are triags/native/cpu.py.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <cstdint>

namespace triags {

// The reference camera frame to the neighbour's for world-to-camera 4x4 poses V, Vn (row-major):
// X_n = M X + b with M = Rn R^T, b = tn - M t, in double (geo, footprint and homography share it).
inline void relative_pose(const float* V, const float* Vn, double M[3][3], double b[3]) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      M[i][j] = 0.0;
      for (int k = 0; k < 3; ++k) M[i][j] += (double)Vn[4 * i + k] * V[4 * j + k];
    }
  for (int i = 0; i < 3; ++i)
    b[i] = Vn[4 * i + 3] - (M[i][0] * V[3] + M[i][1] * V[7] + M[i][2] * V[11]);
}

// SSIM, Gaussian window g (length win), zero padding (ssim.cpp). Images (H, W, C); statistics
// planar: ystats (2C, H, W) = [mu_y; E[y^2]], xstats (3C, H, W) = [mu_x; E[x^2]; E[xy]].
// ssim_forward returns the SUM of the SSIM map; ssim_backward writes gx = grad * d(sum)/dx.
void ssim_target_stats(int H, int W, int C, const float* y, const float* g, int win,
                       float* ystats, int nthreads);
double ssim_forward(int H, int W, int C, const float* x, const float* y, const float* ystats,
                    const float* g, int win, float* xstats, int nthreads);
void ssim_backward(int H, int W, int C, const float* x, const float* y, const float* ystats,
                   const float* xstats, const float* g, int win, float grad, float* gx,
                   int nthreads);


// Depth-normal consistency errors (depth_normal.cpp): err (nmaps, H, W) = 1 - <normal, n_d> with
// n_d the normalised cross product of central differences of depths[m] * rays (border: 1).
// normal and rays (H, W, 3), depths (nmaps, H, W). The backward takes g_err (nmaps, H, W).
void depth_normal_forward(int H, int W, int nmaps, const float* normal, const float* depths,
                          const float* rays, float* err, int nthreads);
void depth_normal_backward(int H, int W, int nmaps, const float* normal, const float* depths,
                           const float* rays, const float* g_err, float* g_normal,
                           float* g_depths, int nthreads);


// TGGC consensus solve in the conditioned frame (consensus.cpp): P (V, 3, 4), O (Pn, V, 2),
// w (Pn, V), X0 (Pn, 3), s (Pn) -> x (Pn, 3), ok (Pn); X* = X0 - s x. The backward maps
// g_x (Pn, 3) to g_O (Pn, V, 2). consensus_irls re-weights the views by their points Y
// (Pn, V - 1, 3) on the reference ray and solves again, iters times.
void consensus_solve(int64_t Pn, int V, const float* P, const float* O, const float* w,
                     const float* X0, const float* s, float* x, uint8_t* ok, int nthreads);
void consensus_irls(int64_t Pn, int V, const float* P, const float* O, const float* w,
                    const float* X0, const float* s, const float* Y, float scale, int iters,
                    float* x, uint8_t* ok, float* w_out, int nthreads);
void consensus_solve_backward(int64_t Pn, int V, const float* P, const float* O, const float* w,
                              const float* X0, const float* s, const float* g_x, float* g_O,
                              int nthreads);

// TGGC neighbour observations (tggc_obs.cpp): for reference points Xr (Pn, 3) on rays ray
// (Pn, 3) through pixels uv (Pn, 2) of the reference (Kref 3x3, Vref 4x4) and k neighbours
// (Ks (k, 3, 3), Vs (k, 4, 4), depth maps maps[j] (H_j, W_j) float32 given by address, sizes
// (k, 2) = (W_j, H_j)): o (Pn, k, 2) observations, Y (Pn, k, 3) points on the reference ray,
// ok (Pn, k) gate. The backward maps g_o to g_Xr (Pn, 3) and per pair g_taps (Pn, k, 4) at the
// flat tap index base (Pn, k) (taps base + {0, 1, W, W + 1}).
void tggc_observations(int64_t Pn, int k, const float* Xr, const float* ray, const float* uv,
                       const float* Kref, const float* Vref, const float* Ks, const float* Vs,
                       const int64_t* maps, const int* sizes, float rel, float occ_px, float* o,
                       float* Y, uint8_t* ok, int nthreads);
void tggc_observations_backward(int64_t Pn, int k, const float* Xr, const float* ray,
                                const float* uv, const float* Kref, const float* Vref,
                                const float* Ks, const float* Vs, const int64_t* maps,
                                const int* sizes, float rel, float occ_px, const float* g_o,
                                float* g_Xr, float* g_taps, int64_t* base, int nthreads);

// The whole TGGC loss of mode "consensus" (tggc_loss.cpp) for Pn sampled pixels pix (Pn, 2)
// = (col, row) of the reference depth D (row stride W): per pixel rho, valid, residual |r|,
// X* (3), the valid neighbour count and gates view_valid (Pn, k), and for valid pixels the
// gradient of rho with respect to the pixel's depth (g_d) and the neighbour taps g_taps
// (Pn, k, 4) at the flat index base (Pn, k). Pall (k + 1, 3, 4) the projection matrices.
// g_V and g_P (k + 1, 3, 4) double, both null or both set: the gradients of the sum of rho
// over the valid pixels with respect to each view's [R | t] (reference first) and to Pall.
int tggc_loss_fused(int64_t Pn, int k, const float* D, int W, int H, const int64_t* pix,
                    const int64_t* views, const int64_t* maps, float rel, float occ_px,
                    int min_views, float irls_scale, int iters, double sigma, int gm,
                    double max_r2, int through_consensus, float* rho, uint8_t* valid,
                    float* residual, float* Xstar, int64_t* n_views, uint8_t* view_valid,
                    float* g_d, float* g_taps, int64_t* base, double* g_V, double* stats,
                    float* g_D, const int64_t* gmaps, int ng, int nthreads);

// PGSR's NCC of homography-warped patches (ncc.cpp): P patches of side 2 radius + 1 centred on
// uv (P, 2) render pixels; H (P, 3, 3) maps reference render pixels to neighbour render pixels;
// the grey images are s_r / s_n times the render size. score (P) = clamp(1 - cc^2, 0, 2). The
// backward maps g_score (P) to g_H (P, 3, 3). taps (P, 3, S), S = (2 radius + 1)^2, or null:
// the forward writes each patch's neighbour samples and their x and y derivatives there, and a
// backward given them reads them instead of sampling the neighbour again.
void ncc_forward(int64_t P, const float* H, const float* uv, const float* ref_gray, int ref_w,
                 int ref_h, const float* nb_gray, int nb_w, int nb_h, float s_r, float s_n,
                 int radius, float* score, float* taps, int nthreads);
void ncc_backward(int64_t P, const float* H, const float* uv, const float* ref_gray, int ref_w,
                  int ref_h, const float* nb_gray, int nb_w, int nb_h, float s_r, float s_n,
                  int radius, const float* g_score, const float* taps, float* g_H,
                  int nthreads);

// PGSR's forward-backward reprojection error (geo.cpp): P reference pixels uv (P, 2) with depths
// d (P) in the reference (K, V) against the neighbour's depth map Dn (Hn, Wn) (Kn, Vn):
// err (P) in pixels and valid (P). The backward maps g_err to g_d (P) and g_Dn (Hn, Wn) and,
// when g_rel (12 doubles) is given, to the relative pose M = Rn R^T, b = tn - M t
// (g_rel = [g_M row-major, g_b], summed over the pixels).
void geo_forward(int64_t P, const float* uv, const float* d, const float* K, const float* V,
                 const float* Kn, const float* Vn, const float* Dn, int Wn, int Hn,
                 float min_depth, float* err, uint8_t* valid, int nthreads);
void geo_backward(int64_t P, const float* uv, const float* d, const float* K, const float* V,
                  const float* Kn, const float* Vn, const float* Dn, int Wn, int Hn,
                  float min_depth, const float* g_err, float* g_d, float* g_Dn, double* g_rel,
                  int nthreads);

// PGSR's plane-induced homographies (homography.cpp): for reference pixels uv (P, 2) with depths
// d (P) and camera-space normals n (P, 3) in the reference (K, V), H (P, 3, 3) maps reference
// render pixels to the neighbour's (Kn, Vn). The backward maps g_H to g_d (P) and g_n (P, 3)
// and, when g_rel is given, to the relative pose as geo_backward's.
void plane_homographies(int64_t P, const float* uv, const float* d, const float* n,
                        const float* K, const float* V, const float* Kn, const float* Vn,
                        float* H);
void plane_homographies_backward(int64_t P, const float* uv, const float* d, const float* n,
                                 const float* K, const float* V, const float* Kn,
                                 const float* Vn, const float* g_H, float* g_d, float* g_n,
                                 double* g_rel);

// The neighbour's tiles the multi-view terms read (footprint.cpp): reference pixels (P, 2)
// int64 (col, row) of depth (H, W) in the reference (K, V) backprojected and projected into the
// neighbour (Kn, Vn, Wn x Hn); mask (ceil(Hn/16), ceil(Wn/16)) marks the tiles of their bilinear
// taps, pixel_mask (Hn, Wn; may be null) the taps. Serial: P is a few thousand pixels.
void footprint_tiles(int64_t P, const int64_t* pixels, const float* depth, int W, int H,
                     const float* K, const float* V, const float* Kn, const float* Vn, int Wn,
                     int Hn, uint8_t* mask, uint8_t* pixel_mask);

// The multi-view terms' reference pixels (region.cpp), depth (H, W): depth_blocks writes to out
// (ceil(H/b) * ceil(W/b)) the row-major ids of the b x b blocks holding a positive depth and
// returns their count; block_pixels writes to out (H * W, 2) int64 (col, row) the positive-depth
// pixels of the blocks marked in chosen (ceil(H/b), ceil(W/b)), row-major, and returns their count.
int64_t depth_blocks(const float* depth, int W, int H, int b, int64_t* out);
int64_t block_pixels(const float* depth, int W, int H, int b, const uint8_t* chosen,
                     int64_t* out);
// keep[p] = valid[p] && err[p] < threshold (P of them); idx gets the kept p in order. Returns
// how many were kept.
int64_t kept_pixels(int64_t P, const float* err, const uint8_t* valid, float threshold,
                    float* weight, int64_t* idx, uint8_t* finite);
// NCC's valid patches: out = w where x < threshold, 0 elsewhere; returns how many, and
// whether every x is finite (finite[0]).
int64_t below_weights(int64_t P, const float* x, float threshold, const float* w, float* out,
                      uint8_t* finite);

}  // namespace triags
