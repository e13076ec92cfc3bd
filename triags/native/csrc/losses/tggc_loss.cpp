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
// and the observations), sums rho, the valid pixels and the views (stats), and scatters those
// gradients into dense maps for the reference depth and the maps asked for; the backward only
// scales them. Views come as the addresses of each one's K (3, 3) and [R | t] (4, 4), reference
// first; the solve's projection matrices K [R | t] are formed here. With g_V given (refined
// cameras) it also sums over the valid pixels the gradient with respect to every view's
// [R | t], through the observations and through the projection matrices (K held constant).
// Returns -1, having written nothing, when a pixel lies outside the depth map. Arithmetic as
// the batched kernels (their per-pixel pieces are shared, tggc_pixel.h): observations and the
// solve's inputs in float32, the rest in double.
#include "losses_cpu.h"
#include "tggc_pixel.h"

namespace triags {

using namespace tggc;

int tggc_loss_fused(int64_t Pn, int k, const float* D, int W, int H, const int64_t* pix,
                    const int64_t* views, const int64_t* maps, float rel, float occ_px,
                    int min_views, float irls_scale, int iters, double sigma, int gm,
                    double max_r2, int through_consensus, float* rho, uint8_t* valid,
                    float* residual, float* Xstar, int64_t* n_views, uint8_t* view_valid,
                    float* g_d, float* g_taps, int64_t* base, double* g_V, double* stats,
                    float* g_D, const int64_t* gmaps, int ng, int nt) {
  for (int64_t p = 0; p < Pn; ++p)
    if (pix[2 * p] < 0 || pix[2 * p] >= W || pix[2 * p + 1] < 0 || pix[2 * p + 1] >= H) return -1;
  const int V = k + 1;
  auto K_of = [&](int v) { return reinterpret_cast<const float*>(views[2 * v]); };
  auto V_of = [&](int v) { return reinterpret_cast<const float*>(views[2 * v + 1]); };
  // the solve's projection matrices P_v = K_v [R_v | t_v], as float (what the solve reads)
  std::vector<float> Pall(12 * V);
  for (int v = 0; v < V; ++v)
    for (int i = 0; i < 3; ++i)
      for (int c = 0; c < 4; ++c) {
        double acc = 0.0;
        for (int a = 0; a < 3; ++a) acc += (double)K_of(v)[3 * i + a] * V_of(v)[4 * a + c];
        Pall[12 * v + 4 * i + c] = (float)acc;
      }
  const View ref = load_view(K_of(0), V_of(0), W, H);
  std::vector<View> nbs(k);
  std::vector<int64_t> map_addr(k);
  for (int j = 0; j < k; ++j) {
    nbs[j] = load_view(K_of(j + 1), V_of(j + 1), (int)maps[3 * j + 1], (int)maps[3 * j + 2]);
    map_addr[j] = maps[3 * j];
  }
  const std::vector<ViewGroup> groups = group_views(nbs, map_addr.data());
  const double s2 = sigma * sigma;
  const bool cam_grad = g_V != nullptr;
  std::vector<double> g_P(cam_grad ? 12 * V : 0, 0.0);
  if (cam_grad)
    for (int i = 0; i < 12 * V; ++i) g_V[i] = 0.0;
  double rho_sum = 0.0;
  int64_t n_valid = 0, views_sum = 0;
#pragma omp parallel num_threads(nt) reduction(+ : rho_sum, n_valid, views_sum)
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
      views_sum += nv;
      if (nv < min_views) continue;
      const float s = std::max(d, 1e-8f);
      double x[3], Minv[3][3];
      build_rows(V, Pall.data(), Op.data(), w.data(), X, s, rows.data());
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
      rho_sum += rho[p];
      ++n_valid;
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
  stats[0] = rho_sum;
  stats[1] = (double)n_valid;
  stats[2] = (double)views_sum;
  // P_v = K_v [R_v | t_v] with K_v constant: dL/d[R_v | t_v] += K_v^T dL/dP_v
  if (cam_grad)
    for (int v = 0; v < V; ++v)
      for (int a = 0; a < 3; ++a)
        for (int c = 0; c < 4; ++c) {
          double acc = 0.0;
          for (int i = 0; i < 3; ++i) acc += (double)K_of(v)[3 * i + a] * g_P[12 * v + 4 * i + c];
          g_V[12 * v + 4 * a + c] += acc;
        }
  // the per-pixel gradients scattered into dense maps (unscaled: the backward multiplies them
  // by dL/d(loss) / n_valid); after the parallel pass, as two pixels may share a tap
  if (g_D != nullptr) {
    std::fill(g_D, g_D + (int64_t)W * H, 0.f);
    for (int64_t p = 0; p < Pn; ++p) g_D[pix[2 * p + 1] * (int64_t)W + pix[2 * p]] += g_d[p];
  }
  for (int q = 0; q < ng; ++q) {
    const int j = (int)gmaps[2 * q];
    float* out = reinterpret_cast<float*>(gmaps[2 * q + 1]);
    const int64_t Wj = maps[3 * j + 1], Hj = maps[3 * j + 2];
    std::fill(out, out + Wj * Hj, 0.f);
    for (int64_t p = 0; p < Pn; ++p) {
      const float* gt = g_taps + 4 * (k * p + j);
      const int64_t b = base[k * p + j];
      out[b] += gt[0];
      out[b + 1] += gt[1];
      out[b + Wj] += gt[2];
      out[b + Wj + 1] += gt[3];
    }
  }
  return 0;
}

}  // namespace triags
