// The TGGC neighbour observations (triags/losses/triangulation.py, tggc_loss, mode "consensus"),
// forward and reverse mode; a pixel's pairs are evaluated eight neighbours at a time
// (tggc_pixel.h's eval_pairs). For the reference point X_r of pixel p and neighbour j:
//   uv_j = pi_j(X_r), z_j its depth in j;
//   d_j = the neighbour's depth at uv_j, bilinear in inverse depth from the four taps around it;
//   X_j = C_j + (d_j / z_j) (X_r - C_j): the neighbour's own surface point on its ray through
//         X_r (the same point as backprojecting d_j at uv_j);
//   t = (X_j - C_r) . ray, Y_j = C_r + t ray: the point of the reference ray nearest to X_j;
//   o_j = pi_j(Y_j): the neighbour's observation of the reference pixel's surface point.
// The view is gated out (ok = 0) when uv_j leaves the image or z_j <= 0, when a tap is outside,
// non-positive or the taps differ by more than 1 + rel (a depth edge), when t <= 0 or Y_j is
// behind camera j, or when X_j projects back into the reference more than occ_px pixels away
// from the pixel (an occlusion). PyTorch definition: _project_many, _sample_depth_many,
// _backproject_many and the gating in tggc_loss; tests hold the two together. Arithmetic in
// double; inputs and outputs float32.
#include "losses_cpu.h"
#include "tggc_pixel.h"

namespace triags {

using namespace tggc;

namespace {

// f(p, X, r, pairs) for every pixel p, with its reference point X, unit ray r and its pairs
// with every neighbour evaluated; the pixels split statically over nt threads.
template <class Fn>
void each_pixel(int64_t Pn, const float* Xr, const float* ray, const float* uv,
                const float* Kref, const float* Vref, const std::vector<View>& nbs,
                const int64_t* maps, float rel, float occ_px, int nt, Fn&& f) {
  const View ref = load_view(Kref, Vref, 0, 0);
  const std::vector<ViewGroup> groups = group_views(nbs, maps);
#pragma omp parallel num_threads(nt)
  {
    std::vector<Pair> pairs(8 * groups.size());
#pragma omp for schedule(static)
    for (int64_t p = 0; p < Pn; ++p) {
      double X[3], r[3], uvr[2];
      load_pixel(p, Xr, ray, uv, X, r, uvr);
      eval_all_pairs(groups, ref, X, r, uvr, rel, occ_px, pairs.data());
      f(p, X, r, pairs.data());
    }
  }
}

}  // namespace

void tggc_observations(int64_t Pn, int k, const float* Xr, const float* ray, const float* uv,
                       const float* Kref, const float* Vref, const float* Ks, const float* Vs,
                       const int64_t* maps, const int* sizes, float rel, float occ_px, float* o,
                       float* Y, uint8_t* ok, int nt) {
  const std::vector<View> nbs = load_neighbours(k, Ks, Vs, sizes);
  each_pixel(Pn, Xr, ray, uv, Kref, Vref, nbs, maps, rel, occ_px, nt,
             [&](int64_t p, const double*, const double*, const Pair* pairs) {
               for (int j = 0; j < k; ++j) {
                 const Pair& q = pairs[j];
                 const int64_t e = p * k + j;
                 ok[e] = q.ok ? 1 : 0;
                 if (q.ok) {
                   double u, v;
                   pix(nbs[j], q.Yc, u, v);
                   o[2 * e] = (float)u;
                   o[2 * e + 1] = (float)v;
                   for (int i = 0; i < 3; ++i) Y[3 * e + i] = (float)q.Y[i];
                 } else {  // gated out: the reference pixel and point (finite, weighted 0)
                   o[2 * e] = uv[2 * p];
                   o[2 * e + 1] = uv[2 * p + 1];
                   for (int i = 0; i < 3; ++i) Y[3 * e + i] = Xr[3 * p + i];
                 }
               }
             });
}

// g_o (Pn, k, 2) -> g_Xr (Pn, 3), and per pair the gradient of the four taps g_taps (Pn, k, 4)
// with the flat index of the first tap, base (Pn, k) (taps at base + {0, 1, W, W + 1}).
void tggc_observations_backward(int64_t Pn, int k, const float* Xr, const float* ray,
                                const float* uv, const float* Kref, const float* Vref,
                                const float* Ks, const float* Vs, const int64_t* maps,
                                const int* sizes, float rel, float occ_px, const float* g_o,
                                float* g_Xr, float* g_taps, int64_t* base, int nt) {
  const std::vector<View> nbs = load_neighbours(k, Ks, Vs, sizes);
  each_pixel(Pn, Xr, ray, uv, Kref, Vref, nbs, maps, rel, occ_px, nt,
             [&](int64_t p, const double* X, const double* r, const Pair* pairs) {
               double gX[3] = {0, 0, 0};
               for (int j = 0; j < k; ++j) {
                 const Pair& q = pairs[j];
                 const int64_t e = p * k + j;
                 base[e] = q.base;
                 for (int i = 0; i < 4; ++i) g_taps[4 * e + i] = 0.f;
                 if (!q.ok) continue;
                 pair_backward(nbs[j], q, X, r, g_o[2 * e], g_o[2 * e + 1], gX, g_taps + 4 * e);
               }
               for (int i = 0; i < 3; ++i) g_Xr[3 * p + i] = (float)gX[i];
             });
}

}  // namespace triags
