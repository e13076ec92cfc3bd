// The TGGC consensus solve (triags/losses/triangulation.py, mode "consensus", solver "normal"),
// forward and reverse mode, one pixel per iteration. Per pixel p and view v the camera is taken
// to the conditioned frame P_v T_p with T_p = [[s_p I, X0_p], [0, 1]]; each view contributes the
// DLT rows r1 = u P3 - P1, r2 = v P3 - P2, its 2x4 block divided by its Frobenius norm n_v and
// weighted by w_pv: M = sum_v w_pv (r1 r1^T + r2 r2^T) / n_v^2. The inhomogeneous solution
// (h4 = 1) is x = M33^-1 m with m = M[:3, 3]; the consensus point is X* = X0 - s x.
// PyTorch definition: dlt_rows + solve_dlt(solver="normal") on _conditioned_P.
#include <cmath>

#include "losses_cpu.h"

namespace triags {
namespace {

struct Rows {
  double r[2][4];
  double n2;  // squared Frobenius norm of the 2x4 block
};

// Conditioned DLT rows of observation (u, v) in view P (3x4 row-major, float).
inline Rows conditioned_rows(const float* P, const double X0[3], double s, double u, double v) {
  double Pc[3][4];
  for (int i = 0; i < 3; ++i) {
    const float* row = P + 4 * i;
    Pc[i][0] = s * row[0];
    Pc[i][1] = s * row[1];
    Pc[i][2] = s * row[2];
    Pc[i][3] = row[0] * X0[0] + row[1] * X0[1] + row[2] * X0[2] + row[3];
  }
  Rows R;
  R.n2 = 0.0;
  for (int k = 0; k < 4; ++k) {
    R.r[0][k] = u * Pc[2][k] - Pc[0][k];
    R.r[1][k] = v * Pc[2][k] - Pc[1][k];
    R.n2 += R.r[0][k] * R.r[0][k] + R.r[1][k] * R.r[1][k];
  }
  R.n2 = std::max(R.n2, 1e-60);  // dlt_rows clamps the norm at 1e-30
  return R;
}

// the third row of P_v T_p (what du and dv multiply)
inline void third_row(const float* P, const double X0[3], double s, double out[4]) {
  const float* row = P + 8;
  out[0] = s * row[0];
  out[1] = s * row[1];
  out[2] = s * row[2];
  out[3] = row[0] * X0[0] + row[1] * X0[1] + row[2] * X0[2] + row[3];
}

// M (4x4) of pixel p; returns false for a singular 3x3 block (as _solve3's test).
inline bool solve_pixel(int V, const float* P, const float* O, const float* w, const double X0[3],
                        double s, double x[3], double Minv[3][3]) {
  double M[4][4] = {};
  for (int v = 0; v < V; ++v) {
    const double wv = std::max((double)w[v], 0.0);
    if (wv == 0.0) continue;
    const Rows R = conditioned_rows(P + 12 * v, X0, s, O[2 * v], O[2 * v + 1]);
    const double c = wv / R.n2;
    for (int j = 0; j < 2; ++j)
      for (int a = 0; a < 4; ++a)
        for (int b = 0; b < 4; ++b) M[a][b] += c * R.r[j][a] * R.r[j][b];
  }
  const double c0[3] = {M[1][1] * M[2][2] - M[1][2] * M[2][1], M[1][2] * M[2][0] - M[1][0] * M[2][2],
                        M[1][0] * M[2][1] - M[1][1] * M[2][0]};
  const double det = M[0][0] * c0[0] + M[0][1] * c0[1] + M[0][2] * c0[2];
  const double tr = (std::fabs(M[0][0]) + std::fabs(M[1][1]) + std::fabs(M[2][2])) / 3.0;
  if (!(std::fabs(det) > 1e-10 * tr * tr * tr)) {
    x[0] = x[1] = x[2] = 0.0;
    return false;
  }
  // inverse of the symmetric 3x3 block by cofactors
  Minv[0][0] = c0[0] / det;
  Minv[0][1] = (M[0][2] * M[2][1] - M[0][1] * M[2][2]) / det;
  Minv[0][2] = (M[0][1] * M[1][2] - M[0][2] * M[1][1]) / det;
  Minv[1][0] = c0[1] / det;
  Minv[1][1] = (M[0][0] * M[2][2] - M[0][2] * M[2][0]) / det;
  Minv[1][2] = (M[0][2] * M[1][0] - M[0][0] * M[1][2]) / det;
  Minv[2][0] = c0[2] / det;
  Minv[2][1] = (M[0][1] * M[2][0] - M[0][0] * M[2][1]) / det;
  Minv[2][2] = (M[0][0] * M[1][1] - M[0][1] * M[1][0]) / det;
  for (int a = 0; a < 3; ++a)
    x[a] = Minv[a][0] * M[0][3] + Minv[a][1] * M[1][3] + Minv[a][2] * M[2][3];
  return true;
}

}  // namespace

// P (V, 3, 4) cameras (float), O (Pn, V, 2) observations, w (Pn, V) view weights, X0 (Pn, 3),
// s (Pn). Writes x (Pn, 3) and ok (Pn, uint8).
void consensus_solve(int64_t Pn, int V, const float* P, const float* O, const float* w,
                     const float* X0, const float* s, float* x_out, uint8_t* ok, int nt) {
#pragma omp parallel for schedule(static) num_threads(nt)
  for (int64_t p = 0; p < Pn; ++p) {
    const double X[3] = {X0[3 * p], X0[3 * p + 1], X0[3 * p + 2]};
    double x[3], Minv[3][3];
    ok[p] = solve_pixel(V, P, O + 2 * V * p, w + V * p, X, s[p], x, Minv) ? 1 : 0;
    for (int a = 0; a < 3; ++a) x_out[3 * p + a] = (float)x[a];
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
#pragma omp parallel for schedule(static) num_threads(nt)
  for (int64_t p = 0; p < Pn; ++p) {
    const double X[3] = {X0[3 * p], X0[3 * p + 1], X0[3 * p + 2]};
    const float* Op = O + 2 * V * p;
    float* wp = w_out + V * p;
    for (int v = 0; v < V; ++v) wp[v] = w[V * p + v];
    double x[3], Minv[3][3];
    bool good = solve_pixel(V, P, Op, wp, X, s[p], x, Minv);
    for (int it = 0; it < iters; ++it) {
      float xf[3] = {(float)x[0], (float)x[1], (float)x[2]};
      const float xx = xf[0] * xf[0] + xf[1] * xf[1] + xf[2] * xf[2];
      const bool use = good && xx < 1e12f;
      float Xs[3];
      for (int a = 0; a < 3; ++a) Xs[a] = X0[3 * p + a] - s[p] * (use ? xf[a] : 0.0f);
      for (int v = 1; v < V; ++v) {
        const float* y = Y + 3 * ((V - 1) * p + (v - 1));
        const float e0 = Xs[0] - y[0], e1 = Xs[1] - y[1], e2 = Xs[2] - y[2];
        const float r = std::sqrt(e0 * e0 + e1 * e1 + e2 * e2) / scale;
        wp[v] = w[V * p + v] / (1.0f + r * r);
      }
      good = solve_pixel(V, P, Op, wp, X, s[p], x, Minv);
    }
    ok[p] = good ? 1 : 0;
    for (int a = 0; a < 3; ++a) x_out[3 * p + a] = (float)x[a];
  }
}

// g_x (Pn, 3) -> g_O (Pn, V, 2) (rows of zero-weight views and singular pixels get 0).
void consensus_solve_backward(int64_t Pn, int V, const float* P, const float* O, const float* w,
                              const float* X0, const float* s, const float* g_x, float* g_O,
                              int nt) {
#pragma omp parallel for schedule(static) num_threads(nt)
  for (int64_t p = 0; p < Pn; ++p) {
    const double X[3] = {X0[3 * p], X0[3 * p + 1], X0[3 * p + 2]};
    const float* Op = O + 2 * V * p;
    const float* wp = w + V * p;
    float* gOp = g_O + 2 * V * p;
    for (int k = 0; k < 2 * V; ++k) gOp[k] = 0.f;
    double x[3], Minv[3][3];
    if (!solve_pixel(V, P, Op, wp, X, s[p], x, Minv)) continue;
    // x = M33^-1 m: with lam = M33^-1 g_x, dL/dM33 = -lam x^T and dL/dm = lam; G holds dL/dM
    // for the entries the solve reads (M[:3, :3] and M[:3, 3]), zero elsewhere.
    double lam[3];
    for (int a = 0; a < 3; ++a)
      lam[a] = Minv[a][0] * g_x[3 * p] + Minv[a][1] * g_x[3 * p + 1] + Minv[a][2] * g_x[3 * p + 2];
    double G[4][4] = {};
    for (int a = 0; a < 3; ++a) {
      for (int b = 0; b < 3; ++b) G[a][b] = -lam[a] * x[b];
      G[a][3] = lam[a];
    }
    double S[4][4];
    for (int a = 0; a < 4; ++a)
      for (int b = 0; b < 4; ++b) S[a][b] = G[a][b] + G[b][a];
    for (int v = 0; v < V; ++v) {
      const double wv = std::max((double)wp[v], 0.0);
      if (wv == 0.0) continue;
      const Rows R = conditioned_rows(P + 12 * v, X, s[p], Op[2 * v], Op[2 * v + 1]);
      // T = wv / n2 * sum_j r_j^T G r_j; dT/dr_i = wv/n2 S r_i - 2 wv T' r_i / n2^2
      double quad = 0.0;
      for (int j = 0; j < 2; ++j)
        for (int a = 0; a < 4; ++a)
          for (int b = 0; b < 4; ++b) quad += R.r[j][a] * G[a][b] * R.r[j][b];
      double p3[4];
      third_row(P + 12 * v, X, s[p], p3);
      for (int j = 0; j < 2; ++j) {
        double g = 0.0;
        for (int a = 0; a < 4; ++a) {
          double Sr = 0.0;
          for (int b = 0; b < 4; ++b) Sr += S[a][b] * R.r[j][b];
          const double gr = wv / R.n2 * Sr - 2.0 * wv * quad * R.r[j][a] / (R.n2 * R.n2);
          g += gr * p3[a];  // r_j = o_j P3 - P_j: d r_j / d o_j = P3
        }
        gOp[2 * v + j] = (float)g;
      }
    }
  }
}

}  // namespace triags
