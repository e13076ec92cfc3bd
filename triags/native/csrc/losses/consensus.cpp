// The TGGC consensus solve (triags/losses/triangulation.py, mode "consensus", solver "normal"),
// forward and reverse mode, one pixel per iteration. Per pixel p and view v the camera is taken
// to the conditioned frame P_v T_p with T_p = [[s_p I, X0_p], [0, 1]]; each view contributes the
// DLT rows r1 = u P3 - P1, r2 = v P3 - P2, its 2x4 block divided by its Frobenius norm n_v and
// weighted by w_pv: M = sum_v w_pv (r1 r1^T + r2 r2^T) / n_v^2. The inhomogeneous solution
// (h4 = 1) is x = M33^-1 m with m = M[:3, 3]; the consensus point is X* = X0 - s x.
// PyTorch definition: dlt_rows + solve_dlt(solver="normal") on _conditioned_P.
#include "losses_cpu.h"
#include "tggc_pixel.h"

#include <vector>

namespace triags {

using namespace tggc;

// P (V, 3, 4) cameras (float), O (Pn, V, 2) observations, w (Pn, V) view weights, X0 (Pn, 3),
// s (Pn). Writes x (Pn, 3) and ok (Pn, uint8).
void consensus_solve(int64_t Pn, int V, const float* P, const float* O, const float* w,
                     const float* X0, const float* s, float* x_out, uint8_t* ok, int nt) {
#pragma omp parallel num_threads(nt)
  {
    std::vector<Rows> R(V);  // one buffer per thread, not per pixel
#pragma omp for schedule(static)
    for (int64_t p = 0; p < Pn; ++p) {
      const double X[3] = {X0[3 * p], X0[3 * p + 1], X0[3 * p + 2]};
      double x[3], Minv[3][3];
      build_rows(V, P, O + 2 * V * p, w + V * p, X, s[p], R.data());
      ok[p] = solve_rows(V, R.data(), w + V * p, x, Minv) ? 1 : 0;
      for (int a = 0; a < 3; ++a) x_out[3 * p + a] = (float)x[a];
    }
  }
}

// consensus_solve re-weighted: after each solve, view v >= 1 gets w_pv / (1 + (e_v / scale)^2)
// with e_v = |X* - Y_pv| (Y (Pn, V - 1, 3): its point on the reference ray; view 0 keeps its
// weight) and the pixel is solved again, iters times (triags/losses/triangulation.py,
// _irls_weights). As the PyTorch loop, X* is X0 where the solve failed or |x|^2 >= 1e12, and is
// taken from the float-rounded x. Writes the last solve's x and ok and its weights w_out
// (Pn, V), which are what its backward (consensus_solve_backward) needs.
void consensus_irls(int64_t Pn, int V, const float* P, const float* O, const float* w,
                    const float* X0, const float* s, const float* Y, float scale, int iters,
                    float* x_out, uint8_t* ok, float* w_out, int nt) {
#pragma omp parallel num_threads(nt)
  {
    std::vector<Rows> R(V);
#pragma omp for schedule(static)
    for (int64_t p = 0; p < Pn; ++p) {
      const float* X0f = X0 + 3 * p;
      const double X[3] = {X0f[0], X0f[1], X0f[2]};
      double x[3], Minv[3][3];
      build_rows(V, P, O + 2 * V * p, w + V * p, X, s[p], R.data());
      const bool good = irls_rows(V, R.data(), w + V * p, w_out + V * p, X0f, s[p],
                                  Y + 3 * (V - 1) * p, scale, iters, x, Minv);
      ok[p] = good ? 1 : 0;
      for (int a = 0; a < 3; ++a) x_out[3 * p + a] = (float)x[a];
    }
  }
}

// g_x (Pn, 3) -> g_O (Pn, V, 2) (rows of zero-weight views and singular pixels get 0).
void consensus_solve_backward(int64_t Pn, int V, const float* P, const float* O, const float* w,
                              const float* X0, const float* s, const float* g_x, float* g_O,
                              int nt) {
#pragma omp parallel num_threads(nt)
  {
    std::vector<Rows> R(V);
#pragma omp for schedule(static)
    for (int64_t p = 0; p < Pn; ++p) {
      const double X[3] = {X0[3 * p], X0[3 * p + 1], X0[3 * p + 2]};
      const float* Op = O + 2 * V * p;
      const float* wp = w + V * p;
      float* gOp = g_O + 2 * V * p;
      for (int k = 0; k < 2 * V; ++k) gOp[k] = 0.f;
      double x[3], Minv[3][3];
      // the rows are built once and serve the solve and its reverse
      build_rows(V, P, Op, wp, X, s[p], R.data());
      if (!solve_rows(V, R.data(), wp, x, Minv)) continue;
      const double g[3] = {g_x[3 * p], g_x[3 * p + 1], g_x[3 * p + 2]};
      solve_backward_rows(V, R.data(), Op, wp, X, s[p], x, Minv, g, gOp);
    }
  }
}

}  // namespace triags
