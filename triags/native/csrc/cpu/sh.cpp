// View-dependent colour from real spherical harmonics (3DGS convention, degree <= 3), forward
// and reverse mode. The PyTorch definition is triags/render/projection.py:view_colors; this
// replaces its ~60 small autograd ops (and the full-size zero gradients of every sh[:, k]
// slice) with one pass over the Gaussians.
#include <cmath>

#include "raster_cpu.h"

namespace triags {
namespace {

constexpr float C0 = 0.28209479177387814f;
constexpr float C1 = 0.4886025119029199f;
constexpr float C2[5] = {1.0925484305920792f, -1.0925484305920792f, 0.31539156525252005f,
                         -1.0925484305920792f, 0.5462742152960396f};
constexpr float C3[7] = {-0.5900435899266435f, 2.890611442640554f, -0.4570457994644658f,
                         0.3731763325901154f, -0.4570457994644658f, 1.445305721320277f,
                         -0.5900435899266435f};

// Basis values b[k] at the unit direction (x, y, z); with db != nullptr also their
// derivatives db[3k + a] with respect to component a.
inline void sh_basis(int degree, float x, float y, float z, float* b, float* db) {
  b[0] = C0;
  if (db) db[0] = db[1] = db[2] = 0.f;
  if (degree < 1) return;
  b[1] = -C1 * y;
  b[2] = C1 * z;
  b[3] = -C1 * x;
  if (db) {
    const float d[9] = {0.f, -C1, 0.f, 0.f, 0.f, C1, -C1, 0.f, 0.f};
    for (int i = 0; i < 9; ++i) db[3 + i] = d[i];
  }
  if (degree < 2) return;
  const float xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
  b[4] = C2[0] * xy;
  b[5] = C2[1] * yz;
  b[6] = C2[2] * (2.f * zz - xx - yy);
  b[7] = C2[3] * xz;
  b[8] = C2[4] * (xx - yy);
  if (db) {
    const float d[15] = {C2[0] * y,        C2[0] * x,        0.f,
                         0.f,              C2[1] * z,        C2[1] * y,
                         -2.f * C2[2] * x, -2.f * C2[2] * y, 4.f * C2[2] * z,
                         C2[3] * z,        0.f,              C2[3] * x,
                         2.f * C2[4] * x,  -2.f * C2[4] * y, 0.f};
    for (int i = 0; i < 15; ++i) db[12 + i] = d[i];
  }
  if (degree < 3) return;
  b[9] = C3[0] * y * (3.f * xx - yy);
  b[10] = C3[1] * xy * z;
  b[11] = C3[2] * y * (4.f * zz - xx - yy);
  b[12] = C3[3] * z * (2.f * zz - 3.f * xx - 3.f * yy);
  b[13] = C3[4] * x * (4.f * zz - xx - yy);
  b[14] = C3[5] * z * (xx - yy);
  b[15] = C3[6] * x * (xx - 3.f * yy);
  if (db) {
    const float d[21] = {
        C3[0] * 6.f * xy,  C3[0] * (3.f * xx - 3.f * yy), 0.f,
        C3[1] * yz,        C3[1] * xz,                    C3[1] * xy,
        C3[2] * -2.f * xy, C3[2] * (4.f * zz - xx - 3.f * yy), C3[2] * 8.f * yz,
        C3[3] * -6.f * xz, C3[3] * -6.f * yz,             C3[3] * (6.f * zz - 3.f * xx - 3.f * yy),
        C3[4] * (4.f * zz - 3.f * xx - yy), C3[4] * -2.f * xy, C3[4] * 8.f * xz,
        C3[5] * 2.f * xz,  C3[5] * -2.f * yz,             C3[5] * (xx - yy),
        C3[6] * (3.f * xx - 3.f * yy), C3[6] * -6.f * xy, 0.f};
    for (int i = 0; i < 21; ++i) db[27 + i] = d[i];
  }
}

inline float unit_dir(const float* mean, const float* campos, float* d) {
  const float v0 = mean[0] - campos[0], v1 = mean[1] - campos[1], v2 = mean[2] - campos[2];
  const float len = std::sqrt(v0 * v0 + v1 * v1 + v2 * v2);
  const float inv = 1.f / len;
  d[0] = v0 * inv;
  d[1] = v1 * inv;
  d[2] = v2 * inv;
  return len;
}

// The three channels' basis sums, kept as independent chains: b0 * c0 for the DC term, then
// the nr coefficients co with basis values br.
inline void rgb_sums(float b0, const float* c0, int nr, const float* br, const float* co,
                     float sum[3]) {
  float s0 = b0 * c0[0], s1 = b0 * c0[1], s2 = b0 * c0[2];
  for (int k = 0; k < nr; ++k) {
    s0 += br[k] * co[3 * k];
    s1 += br[k] * co[3 * k + 1];
    s2 += br[k] * co[3 * k + 2];
  }
  sum[0] = s0, sum[1] = s1, sum[2] = s2;
}

}  // namespace

// Both passes are latency-bound chains of 16-48 multiply-adds per Gaussian when written as one
// running sum; RGB (C == 3) keeps the three channels' sums independent and splits the direction
// gradient's sums in two, which lets consecutive iterations overlap. Coefficient 0 of Gaussian i
// is read at dc + i * sd, coefficient k >= 1 at rest + i * sr + (k - 1) * C: one (N, K, C) tensor
// (sd = sr = K * C, rest = dc + C) or the model's separate DC and rest tensors, never joined.
void sh_forward(int64_t n, int K, int C, int degree, const float* means, const float* dc,
                int64_t sd, const float* rest, int64_t sr, const float* campos, float* out,
                int nt) {
  (void)K;
  const int nb = (degree + 1) * (degree + 1);
#pragma omp parallel for schedule(static) num_threads(nt)
  for (int64_t i = 0; i < n; ++i) {
    float d[3], b[16];
    unit_dir(means + 3 * i, campos, d);
    sh_basis(degree, d[0], d[1], d[2], b, nullptr);
    const float* c0 = dc + i * sd;
    const float* co = rest + i * sr;
    if (C == 3) {
      float sum[3];
      rgb_sums(b[0], c0, nb - 1, b + 1, co, sum);
      for (int c = 0; c < 3; ++c) out[i * 3 + c] = std::max(sum[c] + 0.5f, 0.f);
      continue;
    }
    for (int c = 0; c < C; ++c) {
      float s = b[0] * c0[c];
      for (int k = 1; k < nb; ++k) s += b[k] * co[(k - 1) * C + c];
      out[i * C + c] = std::max(s + 0.5f, 0.f);
    }
  }
}

// g_out's rows are sg floats apart (a column block of the composite's gradient record); g_dc
// and g_rest take the layout of dc and rest (strides sd, sr); rest rows above the degree get
// zeros.
void sh_backward(int64_t n, int K, int C, int degree, const float* means, const float* dc,
                 int64_t sd, const float* rest, int64_t sr, const float* campos,
                 const float* g_out, int64_t sg, float* g_dc, float* g_rest, float* g_means,
                 int nt) {
  const int nb = (degree + 1) * (degree + 1);
#pragma omp parallel for schedule(static) num_threads(nt)
  for (int64_t i = 0; i < n; ++i) {
    float d[3], b[16], db[48];
    const float len = unit_dir(means + 3 * i, campos, d);
    sh_basis(degree, d[0], d[1], d[2], b, db);
    const float* c0 = dc + i * sd;
    const float* co = rest + i * sr;
    float* g0p = g_dc + i * sd;
    float* gc = g_rest + i * sr;
    float gd[3] = {0.f, 0.f, 0.f};
    if (C == 3) {
      float sum[3];
      rgb_sums(b[0], c0, nb - 1, b + 1, co, sum);
      // clamp_min(., 0) passes the gradient where its input is >= 0 (as torch's clamp)
      const float g0 = (sum[0] + 0.5f >= 0.f) ? g_out[i * sg] : 0.f;
      const float g1 = (sum[1] + 0.5f >= 0.f) ? g_out[i * sg + 1] : 0.f;
      const float g2 = (sum[2] + 0.5f >= 0.f) ? g_out[i * sg + 2] : 0.f;
      // k = 0 has no direction derivative (db[0..2] == 0)
      g0p[0] = g0 * b[0];
      g0p[1] = g1 * b[0];
      g0p[2] = g2 * b[0];
      float e[3] = {0.f, 0.f, 0.f}, o[3] = {0.f, 0.f, 0.f};  // even / odd k partial sums
      for (int k = 1; k < nb; ++k) {
        const float* ck = co + 3 * (k - 1);
        float* gk_out = gc + 3 * (k - 1);
        gk_out[0] = g0 * b[k];
        gk_out[1] = g1 * b[k];
        gk_out[2] = g2 * b[k];
        const float gk = g0 * ck[0] + g1 * ck[1] + g2 * ck[2];
        float* acc = (k & 1) ? o : e;
        acc[0] += gk * db[3 * k];
        acc[1] += gk * db[3 * k + 1];
        acc[2] += gk * db[3 * k + 2];
      }
      for (int k = 3 * (nb - 1); k < (K - 1) * 3; ++k) gc[k] = 0.f;
      for (int a = 0; a < 3; ++a) gd[a] = e[a] + o[a];
    } else {
      for (int c = 0; c < C; ++c) g0p[c] = 0.f;
      for (int k = 0; k < (K - 1) * C; ++k) gc[k] = 0.f;
      for (int c = 0; c < C; ++c) {
        float s = b[0] * c0[c];
        for (int k = 1; k < nb; ++k) s += b[k] * co[(k - 1) * C + c];
        const float g = (s + 0.5f >= 0.f) ? g_out[i * sg + c] : 0.f;
        if (g == 0.f) continue;
        g0p[c] = g * b[0];
        for (int k = 1; k < nb; ++k) {
          gc[(k - 1) * C + c] = g * b[k];
          const float gk = g * co[(k - 1) * C + c];
          gd[0] += gk * db[3 * k];
          gd[1] += gk * db[3 * k + 1];
          gd[2] += gk * db[3 * k + 2];
        }
      }
    }
    // through d = v / |v|: dL/dv = (gd - d (d . gd)) / |v|
    const float dot = gd[0] * d[0] + gd[1] * d[1] + gd[2] * d[2];
    const float inv = 1.f / len;
    for (int a = 0; a < 3; ++a) g_means[3 * i + a] = (gd[a] - d[a] * dot) * inv;
  }
}

}  // namespace triags
