// Per-Gaussian preprocessing on the CPU: the shared math of gaussian_math.h over all Gaussians
// (forward), and its reverse mode with per-thread camera-pose gradient sums (backward).
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <vector>

#include "raster_cpu.h"
#include "simd.h"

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

// The parameters of Gaussians at(0) .. at(m - 1) (m <= 16), one a lane; the lanes past m
// repeat the first.
struct Lanes {
  v16f mean[3], quat[4], scale[3], op;
  template <class At>
  Lanes(At at, int m, const float* means, const float* quats, const float* scales,
        const float* opac) {
    for (int l = 0; l < 16; ++l) {
      const int64_t i = at(l < m ? l : 0);
      for (int c = 0; c < 3; ++c) {
        mean[c][l] = means[3 * i + c];
        scale[c][l] = scales[3 * i + c];
      }
      for (int c = 0; c < 4; ++c) quat[c][l] = quats[4 * i + c];
      op[l] = opac[i];
    }
  }
};

// Gaussians b .. b + m (m <= 16) projected at once, one per lane (the lanes past m repeat
// Gaussian b and are not written). With a tile table (sat), a Gaussian whose tile rectangle
// holds no kept tile gets radius 0 and an empty rectangle: binning leaves it out, so nothing
// reads the rest, and the backward skips it.
void project16(int64_t b, int m, const float* means, const float* quats, const float* scales,
               const float* opac, const Camera& cam, const std::vector<int32_t>* sat, int gx,
               const PreprocessOut& out) {
  const Lanes in([b](int l) { return b + l; }, m, means, quats, scales, opac);
  ProjectedT<v16f, v16i> p;
  project_forward<v16f, v16i, v16i>(in.mean, in.quat, in.scale, in.op, cam, p);
  if (sat) {
    // in vectors: a sparse render culls a scattered ~40%, which a per-lane branch would
    // mispredict as often
    const v16i on = p.radius > 0;
    const v16i drop = on & ~any_kept(*sat, gx, p.rect, on);
    p.radius = select(drop, splati(0), p.radius);
    for (int k = 0; k < 4; ++k) p.rect[k] = select(drop, splati(0), p.rect[k]);
  }
  for (int l = 0; l < m; ++l) {
    const int64_t i = b + l;
    out.means2d[2 * i] = p.u[l];
    out.means2d[2 * i + 1] = p.v[l];
    out.conic[3 * i] = p.A[l];
    out.conic[3 * i + 1] = p.B[l];
    out.conic[3 * i + 2] = p.C[l];
    out.opac[i] = p.o[l];
    out.plane[3 * i] = p.pa[l];
    out.plane[3 * i + 1] = p.pb[l];
    out.plane[3 * i + 2] = p.pc[l];
    out.bounds[2 * i] = p.lo[l];
    out.bounds[2 * i + 1] = p.hi[l];
    out.normal[3 * i] = p.nx[l];
    out.normal[3 * i + 1] = p.ny[l];
    out.normal[3 * i + 2] = p.nz[l];
    out.depths[i] = p.z[l];
    out.radii[i] = p.radius[l];
    for (int k = 0; k < 4; ++k) out.rect[4 * i + k] = p.rect[k][l];
  }
}

}  // namespace

void preprocess_forward(int64_t n, const float* means, const float* quats, const float* scales,
                        const float* opac, const Camera& cam, const PreprocessOut& out,
                        const uint8_t* tile_mask) {
  const int gx = (cam.width + kTile - 1) / kTile, gy = (cam.height + kTile - 1) / kTile;
  const std::vector<int32_t> sat =
      tile_mask ? tile_table(tile_mask, gx, gy) : std::vector<int32_t>();
  const int64_t nblocks = (n + 15) / 16;
#pragma omp parallel for schedule(dynamic, 128)
  for (int64_t blk = 0; blk < nblocks; ++blk) {
    const int64_t b = 16 * blk;
    project16(b, (int)std::min<int64_t>(16, n - b), means, quats, scales, opac, cam,
              tile_mask ? &sat : nullptr, gx, out);
  }
}

namespace {

// Reverse mode of Gaussians idx[0 .. m) (m <= 16) at once from their gathered incoming
// gradients gin[l] (lanes past m repeat the first and are not written); their pose gradients
// are added, lane by lane in order, to gp (9 rotation, 3 translation).
void backward16(const int64_t* idx, int m, const float (*gin)[12], const float* means,
                const float* quats, const float* scales, const float* opac, const Camera& cam,
                float* g_means, float* g_quats, float* g_scales, float* g_opac, float* gp) {
  const Lanes in([idx](int l) { return idx[l]; }, m, means, quats, scales, opac);
  v16f g[12];
  for (int l = 0; l < 16; ++l)
    for (int c = 0; c < 12; ++c) g[c][l] = gin[l < m ? l : 0][c];
  v16f gm[3], gq[4], gs[3], go, gR[9] = {}, gt[3] = {};
  project_backward<v16f, v16i>(in.mean, in.quat, in.scale, in.op, cam, g, gm, gq, gs, &go, gR,
                               gt);
  for (int l = 0; l < m; ++l) {
    const int64_t i = idx[l];
    for (int c = 0; c < 3; ++c) {
      g_means[3 * i + c] = gm[c][l];
      g_scales[3 * i + c] = gs[c][l];
    }
    for (int c = 0; c < 4; ++c) g_quats[4 * i + c] = gq[c][l];
    g_opac[i] = go[l];
    for (int c = 0; c < 9; ++c) gp[c] += gR[c][l];
    for (int c = 0; c < 3; ++c) gp[9 + c] += gt[c][l];
  }
}

}  // namespace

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
    int64_t idx[16];
    float gin[16][12];  // dL/d(u, v, A, B, C, o, pa, pb, pc, nx, ny, nz) of the batch
    int m = 0;
    for (int64_t i = b; i < e; ++i) {
      bool reached = false;  // no pixel sent it a gradient (hidden, or in no rendered tile)
      if (radii[i] > 0) {
        float* gi = gin[m];
        for (int p = 0, k = 0; p < 5; k += kWidth[p], ++p)
          for (int c = 0; c < kWidth[p]; ++c)
            gi[k + c] = grads.ptr[p] ? grads.ptr[p][i * grads.row[p] + c * grads.col[p]] : 0.0f;
        for (int k = 0; k < 12; ++k) reached |= gi[k] != 0.0f;
      }
      if (!reached) {  // culled, or nothing reached it
        for (int k = 0; k < 3; ++k) g_means[3 * i + k] = g_scales[3 * i + k] = 0.0f;
        for (int k = 0; k < 4; ++k) g_quats[4 * i + k] = 0.0f;
        g_opac[i] = 0.0f;
        continue;
      }
      idx[m++] = i;
      if (m == 16) {
        backward16(idx, m, gin, means, quats, scales, opac, cam, g_means, g_quats, g_scales,
                   g_opac, gp);
        m = 0;
      }
    }
    if (m > 0)
      backward16(idx, m, gin, means, quats, scales, opac, cam, g_means, g_quats, g_scales, g_opac,
                 gp);
  }
  for (int k = 0; k < 16; ++k) g_viewmat[k] = 0.0f;
  for (int64_t t = 0; t < nblocks; ++t)
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) g_viewmat[4 * i + j] += pose[12 * t + 3 * i + j];
      g_viewmat[4 * i + 3] += pose[12 * t + 9 + i];
    }
}

}  // namespace triags
