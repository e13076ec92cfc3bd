// Per-Gaussian preprocessing on the CPU: the shared math of gaussian_math.h over all Gaussians
// (forward), and its reverse mode with per-thread camera-pose gradient sums (backward).
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <vector>

#include "raster_cpu.h"

namespace triags {

Camera make_camera(const float* viewmat, const float* K, const float* Kinv, int width, int height,
                   float near_plane, float far_plane, float kernel) {
  Camera c;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) c.R[3 * i + j] = viewmat[4 * i + j];
    c.t[i] = viewmat[4 * i + 3];
  }
  for (int k = 0; k < 9; ++k) c.Ki[k] = Kinv[k];
  c.fx = K[0];
  c.sk = K[1];
  c.cx = K[2];
  c.fy = K[4];
  c.cy = K[5];
  // Per-side screen limits with the principal point honoured (as projection.py).
  c.lxp = ((float)width - c.cx) / c.fx + 0.3f * (float)width / (2.0f * c.fx);
  c.lxn = c.cx / c.fx + 0.3f * (float)width / (2.0f * c.fx);
  c.lyp = ((float)height - c.cy) / c.fy + 0.3f * (float)height / (2.0f * c.fy);
  c.lyn = c.cy / c.fy + 0.3f * (float)height / (2.0f * c.fy);
  c.near_plane = near_plane;
  c.far_plane = far_plane;
  c.kernel = kernel;
  c.width = width;
  c.height = height;
  return c;
}

std::vector<int32_t> tile_table(const uint8_t* mask, int gx, int gy) {
  std::vector<int32_t> sat((std::size_t)(gx + 1) * (gy + 1), 0);
  for (int ty = 0; ty < gy; ++ty)
    for (int tx = 0; tx < gx; ++tx)
      sat[(ty + 1) * (gx + 1) + tx + 1] = (mask[ty * gx + tx] != 0) + sat[ty * (gx + 1) + tx + 1] +
                                          sat[(ty + 1) * (gx + 1) + tx] - sat[ty * (gx + 1) + tx];
  return sat;
}

namespace {

// True when Gaussian i's tile rectangle surely misses every kept tile, decided from its centre
// and largest scale before the covariance is built. The bound holds the projection's own
// extent: the 2D covariance J Sc J^T + kI has largest eigenvalue at most smax^2 l(J J^T) + k
// (Sc <= smax^2 I), project_forward's eigenvalue adds at most sqrt(0.1) to the true one, and
// the margins absorb float rounding. Its centre pixel is computed as project_forward's.
bool misses_tiles(const float* mean, const float* scale, const Camera& cam,
                  const std::vector<int32_t>& sat, int gx, float& u, float& v, float& z) {
  const float* R = cam.R;
  float tc[3];
  for (int k = 0; k < 3; ++k)
    tc[k] = R[3 * k] * mean[0] + R[3 * k + 1] * mean[1] + R[3 * k + 2] * mean[2] + cam.t[k];
  z = tc[2];
  const float zs = z > cam.near_plane ? z : 1.0f;
  u = (cam.fx * tc[0] + cam.sk * tc[1]) / zs + cam.cx;
  v = cam.fy * tc[1] / zs + cam.cy;
  const float rx = tc[0] / zs, ry = tc[1] / zs;
  const float txz = rx < -cam.lxn ? -cam.lxn : (rx > cam.lxp ? cam.lxp : rx);
  const float tyz = ry < -cam.lyn ? -cam.lyn : (ry > cam.lyp ? cam.lyp : ry);
  // z^2 J J^T, J the EWA Jacobian (2x3, J[1][0] = 0), and its largest eigenvalue
  const float j2 = cam.fx * txz + cam.sk * tyz, j5 = cam.fy * tyz;
  const float a = cam.fx * cam.fx + cam.sk * cam.sk + j2 * j2, b = cam.sk * cam.fy + j2 * j5,
              c = cam.fy * cam.fy + j5 * j5;
  const float mid = 0.5f * (a + c), half = 0.5f * (a - c);
  const float jj = (mid + std::sqrt(half * half + b * b)) / (zs * zs);
  const float smax = std::max(scale[0], std::max(scale[1], scale[2]));
  const float lam = (smax * smax * jj + cam.kernel) * 1.01f + 0.33f;
  const float radius = std::ceil(3.0f * std::sqrt(lam)) + 1.0f;
  if (!(radius < 1e7f) || !(std::fabs(u) < 1e7f) || !(std::fabs(v) < 1e7f))
    return false;  // too large, or not finite: leave it to the full projection
  int r[4];
  tile_rect(u, v, radius, cam, r);  // project_forward's rectangle, for the larger radius
  return !any_kept(sat, gx, r);
}

}  // namespace

void preprocess_forward(int64_t n, const float* means, const float* quats, const float* scales,
                        const float* opac, const Camera& cam, const PreprocessOut& out,
                        const uint8_t* tile_mask) {
  const int gx = (cam.width + kTile - 1) / kTile, gy = (cam.height + kTile - 1) / kTile;
  const std::vector<int32_t> sat =
      tile_mask ? tile_table(tile_mask, gx, gy) : std::vector<int32_t>();
#pragma omp parallel for schedule(dynamic, 2048)
  for (int64_t i = 0; i < n; ++i) {
    float u, v, z;
    if (tile_mask && misses_tiles(means + 3 * i, scales + 3 * i, cam, sat, gx, u, v, z)) {
      // not binned, so nothing reads the rest; the backward skips it (radius 0)
      out.means2d[2 * i] = u;
      out.means2d[2 * i + 1] = v;
      for (int k = 0; k < 3; ++k)
        out.conic[3 * i + k] = out.plane[3 * i + k] = out.normal[3 * i + k] = 0.0f;
      out.opac[i] = 0.0f;
      out.bounds[2 * i] = out.bounds[2 * i + 1] = 0.0f;
      out.depths[i] = z;
      out.radii[i] = 0;
      for (int k = 0; k < 4; ++k) out.rect[4 * i + k] = 0;
      continue;
    }
    Projected p;
    project_forward(means + 3 * i, quats + 4 * i, scales + 3 * i, opac[i], cam, p);
    out.means2d[2 * i] = p.u;
    out.means2d[2 * i + 1] = p.v;
    out.conic[3 * i] = p.A;
    out.conic[3 * i + 1] = p.B;
    out.conic[3 * i + 2] = p.C;
    out.opac[i] = p.o;
    out.plane[3 * i] = p.pa;
    out.plane[3 * i + 1] = p.pb;
    out.plane[3 * i + 2] = p.pc;
    out.bounds[2 * i] = p.lo;
    out.bounds[2 * i + 1] = p.hi;
    out.normal[3 * i] = p.nx;
    out.normal[3 * i + 1] = p.ny;
    out.normal[3 * i + 2] = p.nz;
    out.depths[i] = p.z;
    out.radii[i] = p.radius;
    for (int k = 0; k < 4; ++k) out.rect[4 * i + k] = p.rect[k];
  }
}

void preprocess_backward(int64_t n, const float* means, const float* quats, const float* scales,
                         const float* opac, const int32_t* radii, const Camera& cam,
                         const ProjectionGrads& grads, float* g_means, float* g_quats,
                         float* g_scales, float* g_opac, float* g_viewmat, int nthreads) {
  // the five outputs' gradients are read where autograd left them (usually strided columns of
  // the composite's per-Gaussian record): joining them into one (N, 12) array would copy each
  constexpr int kWidth[5] = {2, 3, 1, 3, 3};
  // Pose gradient: partial sums over fixed blocks of Gaussians, added in block order, so that
  // the result does not depend on the number of threads.
  constexpr int64_t kBlock = 1024;  // small enough that 2-16 threads share 20k Gaussians evenly
  const int64_t nblocks = (n + kBlock - 1) / kBlock;
  std::vector<float> pose((std::size_t)nblocks * 12, 0.0f);
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 1)
  for (int64_t blk = 0; blk < nblocks; ++blk) {
    float* gp = pose.data() + 12 * blk;
    const int64_t b = blk * kBlock, e = b + kBlock < n ? b + kBlock : n;
    for (int64_t i = b; i < e; ++i) {
      float* gm = g_means + 3 * i;
      float* gq = g_quats + 4 * i;
      float* gs = g_scales + 3 * i;
      float gin[12];  // dL/d(u, v, A, B, C, o, pa, pb, pc, nx, ny, nz)
      bool reached = false;  // no pixel sent it a gradient (hidden, or in no rendered tile)
      if (radii[i] > 0) {
        for (int p = 0, k = 0; p < 5; k += kWidth[p], ++p)
          for (int c = 0; c < kWidth[p]; ++c)
            gin[k + c] = grads.ptr[p] ? grads.ptr[p][i * grads.row[p] + c * grads.col[p]] : 0.0f;
        for (int k = 0; k < 12; ++k) reached |= gin[k] != 0.0f;
      }
      if (!reached) {  // culled, or nothing reached it
        for (int k = 0; k < 3; ++k) gm[k] = gs[k] = 0.0f;
        for (int k = 0; k < 4; ++k) gq[k] = 0.0f;
        g_opac[i] = 0.0f;
        continue;
      }
      project_backward(means + 3 * i, quats + 4 * i, scales + 3 * i, opac[i], cam,
                       gin, gm, gq, gs, g_opac + i, gp, gp + 9);
    }
  }
  for (int k = 0; k < 16; ++k) g_viewmat[k] = 0.0f;
  for (int64_t t = 0; t < nblocks; ++t)
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) g_viewmat[4 * i + j] += pose[12 * t + 3 * i + j];
      g_viewmat[4 * i + 3] += pose[12 * t + 9 + i];
    }
}

}  // namespace triags
