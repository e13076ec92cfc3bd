// The TGGC loss of mode "consensus" fused in one pass (triags/losses/triangulation.py, tggc_loss
// with solver "normal"). Per sampled reference pixel p with rendered depth d:
//   X_r = d e + C_r, e = R^T K^-1 (u, v, 1): the rendered surface point, ray = e / |e|;
//   the k neighbour observations o_j, their points Y_j on the reference ray and gates
//   (tggc_obs.cpp); pixels with fewer than min_views valid neighbours are dropped;
//   the re-weighted consensus solve (consensus.cpp) in the frame conditioned on X0 = X_r,
//   s = max(d, 1e-8), giving X* = X0 - s x; r = X_r - X* (= s x), rho = r^2 / (r^2 + sigma^2)
//   (gm) or r^2 / sigma^2, valid where the solve held, |x|^2 < 1e12 and r^2 < max_r2.
// The loss is the mean of rho over the valid pixels, so the same pass also writes each valid
// pixel's gradient of its rho with respect to d and to the four taps of each neighbour map it
// read (through the direct term and, unless the consensus is detached, through the last solve
// and the observations); the backward only scales and scatters them. With g_V / g_P given
// (refined cameras) it also sums over the valid pixels the gradient with respect to every
// view's [R | t] (reference first) and to the projection matrices the solve reads. Arithmetic as the
// batched kernels (their per-pixel pieces are shared, tggc_pixel.h): observations and the
// solve's inputs in float32, the rest in double.
#include "losses_cpu.h"
#include "tggc_pixel.h"

namespace triags {

using namespace tggc;

void tggc_loss_fused(int64_t Pn, int k, const float* D, int W, const int64_t* pix,
                     const float* Kref, const float* Vref, const float* Pall, const float* Ks,
                     const float* Vs, const int64_t* maps, const int* sizes, float rel,
                     float occ_px, int min_views, float irls_scale, int iters, double sigma,
                     int gm, double max_r2, int through_consensus, float* rho, uint8_t* valid,
                     float* residual, float* Xstar, int64_t* n_views, uint8_t* view_valid,
                     float* g_d, float* g_taps, int64_t* base, double* g_V, double* g_P,
                     int nt) {
  const View ref = load_view(Kref, Vref, 0, 0);
  const std::vector<View> nbs = load_neighbours(k, Ks, Vs, sizes);
  const std::vector<ViewGroup> groups = group_views(nbs, maps);
  const int V = k + 1;
  const double s2 = sigma * sigma;
  const bool cam_grad = g_V != nullptr;
  if (cam_grad)
    for (int i = 0; i < 12 * V; ++i) g_V[i] = g_P[i] = 0.0;
#pragma omp parallel num_threads(nt)
  {
    std::vector<Pair> pairs(8 * groups.size());
    std::vector<float> Op(2 * V), w(V), wp(V), Y(3 * k), gO(2 * V);
    std::vector<Rows> rows(V);
    // this thread's camera gradients: [R | t] of the reference (0) and the neighbours, and the
    // projection matrices of the solve
    std::vector<CamGrad> gcam(cam_grad ? V : 0);
    std::vector<double> gPt(cam_grad ? 12 * V : 0, 0.0);
#pragma omp for schedule(static)
    for (int64_t p = 0; p < Pn; ++p) {
      rho[p] = 0.f;
      valid[p] = 0;
      residual[p] = 0.f;
      g_d[p] = 0.f;
      for (int i = 0; i < 3; ++i) Xstar[3 * p + i] = 0.f;
      for (int i = 0; i < 4 * k; ++i) g_taps[4 * k * p + i] = 0.f;
      const int64_t col = pix[2 * p], row = pix[2 * p + 1];
      const float d = D[row * (int64_t)W + col];
      const float uvf[2] = {(float)(col + 0.5), (float)(row + 0.5)};
      const double y = (uvf[1] - ref.cy) / ref.fy;
      const double xc = (uvf[0] - ref.cx - ref.sk * y) / ref.fx;
      double e[3];
      for (int i = 0; i < 3; ++i) e[i] = ref.R[0][i] * xc + ref.R[1][i] * y + ref.R[2][i];
      const double en = std::sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
      float Xrf[3];
      double X[3], r[3];
      for (int i = 0; i < 3; ++i) {
        Xrf[i] = (float)(d * e[i] + ref.C[i]);
        X[i] = Xrf[i];
        r[i] = (float)(e[i] / en);
      }
      const double uvr[2] = {uvf[0], uvf[1]};
      int nv = 0;
      Op[0] = uvf[0];
      Op[1] = uvf[1];
      w[0] = 1.f;
      eval_all_pairs(groups, ref, X, r, uvr, rel, occ_px, pairs.data());
      for (int j = 0; j < k; ++j) {
        const Pair& q = pairs[j];
        base[k * p + j] = q.base;
        view_valid[k * p + j] = q.ok ? 1 : 0;
        w[j + 1] = q.ok ? 1.f : 0.f;
        if (q.ok) {
          ++nv;
          double u, v;
          tggc::pix(nbs[j], q.Yc, u, v);
          Op[2 * (j + 1)] = (float)u;
          Op[2 * (j + 1) + 1] = (float)v;
          for (int i = 0; i < 3; ++i) Y[3 * j + i] = (float)q.Y[i];
        } else {
          Op[2 * (j + 1)] = uvf[0];
          Op[2 * (j + 1) + 1] = uvf[1];
          for (int i = 0; i < 3; ++i) Y[3 * j + i] = Xrf[i];
        }
      }
      n_views[p] = nv;
      if (nv < min_views) continue;
      const float s = std::max(d, 1e-8f);
      double x[3], Minv[3][3];
      build_rows(V, Pall, Op.data(), w.data(), X, s, rows.data());
      const bool good = irls_rows(V, rows.data(), w.data(), wp.data(), Xrf, s, Y.data(),
                                  irls_scale, iters, x, Minv);
      const float xf[3] = {(float)x[0], (float)x[1], (float)x[2]};
      const bool use = good && xf[0] * xf[0] + xf[1] * xf[1] + xf[2] * xf[2] < 1e12f;
      double res[3], r2 = 0.0;
      for (int i = 0; i < 3; ++i) {
        const double xs = use ? xf[i] : 0.0;
        Xstar[3 * p + i] = (float)(X[i] - (double)s * xs);
        res[i] = (double)s * xs;  // X_r - X*
        r2 += res[i] * res[i];
      }
      residual[p] = (float)std::sqrt(r2);
      if (!(use && std::isfinite(r2) && r2 < max_r2)) continue;
      valid[p] = 1;
      rho[p] = (float)(gm ? r2 / (r2 + s2) : r2 / s2);
      const double drho = gm ? s2 / ((r2 + s2) * (r2 + s2)) : 1.0 / s2;
      double gX[3], gx[3];
      for (int i = 0; i < 3; ++i) {
        gX[i] = 2.0 * res[i] * drho;  // direct: through X_r
        gx[i] = (double)s * gX[i];    // through X* = X0 - s x
      }
      // the solve depends on the cameras even where the consensus is detached from O
      if (through_consensus || cam_grad)
        solve_backward_rows(V, rows.data(), Op.data(), wp.data(), X, s, x, Minv, gx, gO.data(),
                            cam_grad ? gPt.data() : nullptr);
      double gCr[3] = {0, 0, 0}, gray[3] = {0, 0, 0};
      if (through_consensus) {
        for (int j = 0; j < k; ++j) {
          if (!pairs[j].ok) continue;
          const PairCamGrad pc{&gcam[cam_grad ? j + 1 : 0], gCr, gray, ref.C};
          pair_backward(nbs[j], pairs[j], X, r, gO[2 * (j + 1)], gO[2 * (j + 1) + 1], gX,
                        g_taps + 4 * (k * p + j), cam_grad ? &pc : nullptr);
        }
      }
      g_d[p] = (float)(gX[0] * e[0] + gX[1] * e[1] + gX[2] * e[2]);
      if (!cam_grad) continue;
      // the reference: X_r = d e + C_r, ray = e / |e|, e = R^T (xc, y, 1), C_r = -R^T t
      const double gr_dot = gray[0] * r[0] + gray[1] * r[1] + gray[2] * r[2];
      double ge[3];
      for (int i = 0; i < 3; ++i) {
        ge[i] = (double)d * gX[i] + (gray[i] - gr_dot * r[i]) / en;
        gCr[i] += gX[i];
      }
      const double kk[3] = {xc, y, 1.0};
      for (int a = 0; a < 3; ++a)
        for (int i = 0; i < 3; ++i) gcam[0].R[a][i] += kk[a] * ge[i];
      gcam[0].add_centre(ref, gCr);
    }
    if (cam_grad) {
#pragma omp critical
      {
        for (int v = 0; v < V; ++v) gcam[v].add_to(g_V + 12 * v);
        for (int i = 0; i < 12 * V; ++i) g_P[i] += gPt[i];
      }
    }
  }
}

}  // namespace triags
