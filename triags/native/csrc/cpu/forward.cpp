// Front-to-back compositing, one tile at a time. The loop runs Gaussian-major: each Gaussian of
// the tile's depth-sorted list updates the 16-pixel rows it can reach, one SIMD vector per row,
// so the per-pair work is branch-free vector code and every pixel keeps its own early stop.
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "raster_cpu.h"
#include "simd.h"

namespace triags {

void forward_cpu(const Splat* sp, const float* colors, int C, const float* bg,
                 const int32_t* offsets, const int32_t* list, int width, int height,
                 int nthreads, const ForwardOut& out) {
  const int gx = (width + kTile - 1) / kTile, gy = (height + kTile - 1) / kTile;
  const int ntiles = gx * gy;
  nthreads = std::max(1, std::min(nthreads, ntiles));
  // Tiles handed out dynamically: each writes only its own pixels.
#pragma omp parallel num_threads(nthreads)
  {
    int64_t n_rows = 0, n_comp = 0;  // statistics (only summed when asked for)
    const bool want_stats = out.stats != nullptr;
    // Per-row state of the tile: T, done, colour, alpha, depth sum, normal sum, median.
    std::vector<v16f> acc((size_t)(C + 7) * kTile);
    std::vector<v16i> done(kTile), last(kTile), medpos(kTile);
    v16f* T = acc.data();
    v16f* A = T + kTile;
    v16f* D = A + kTile;
    v16f* N0 = D + kTile;
    v16f* N1 = N0 + kTile;
    v16f* N2 = N1 + kTile;
    v16f* MD = N2 + kTile;
    v16f* CC = MD + kTile;  // C rows of kTile vectors
    {
#pragma omp for schedule(dynamic, 1)
      for (int tile = 0; tile < ntiles; ++tile) {
        const int x0 = (tile % gx) * kTile, y0 = (tile / gx) * kTile;
        const int nrows = std::min(kTile, height - y0);
        const v16f xs = lanes() + ((float)x0 + 0.5f);
        const v16i col_out = (lanes() + (float)x0) >= (float)width;
        std::fill(acc.begin(), acc.end(), v16f{});
        int ndone = 0;
        for (int r = 0; r < kTile; ++r) {
          T[r] = splat(1.0f);
          done[r] = r < nrows ? col_out : splati(-1);
          ndone += count(done[r]);
          last[r] = splati(0);
          medpos[r] = splati(-1);
        }
        const int kb = offsets[tile], ke = offsets[tile + 1];
        for (int k = kb; k < ke && ndone < kTile * kTile; ++k) {
          const int32_t g = list[k];
          if (k + kPrefetch < ke) {  // Gaussians of a tile are scattered in memory
            __builtin_prefetch(sp + list[k + kPrefetch]);
            __builtin_prefetch(colors + (int64_t)list[k + kPrefetch] * C);
          }
          const Splat& s = sp[g];
          int ra, rb;
          if (!row_range(s, y0, nrows, ra, rb)) continue;
          const float* cg = colors + (int64_t)g * C;
          const v16f dx = xs - s.mx;
          const v16f iz_row = s.pa * xs + s.pc;
          const float kell = alpha_ellipse_k(s);
          const float xlo = (float)x0 + 0.5f, xhi = (float)x0 + (float)kTile - 0.5f;
          for (int r = ra; r <= rb; ++r) {
            const float v = (float)(y0 + r) + 0.5f;
            const float dy = v - s.my;
            if (!row_reaches(s, kell, dy, xlo, xhi)) continue;
            const v16f power = falloff_power(dx, v16f{} + dy, s.A, s.B, s.C);
            const v16f alpha = vmin(splat(kAlphaMax), s.o * exp_neg<v16f, v16i>(power));
            v16i ok = (power <= 0.0f) & (alpha >= kAlphaMin) & ~done[r];
            if (!any(ok)) continue;
            const v16f Tr = T[r];
            const v16f test_T = Tr * (1.0f - alpha);
            const v16i stop = ok & (test_T < kTStop);
            if (any(stop)) {
              done[r] |= stop;
              ndone += count(stop);
              ok &= ~stop;
            }
            if (want_stats) {
              ++n_rows;
              n_comp += count(ok);
            }
            const v16f w = select(ok, alpha * Tr, v16f{});
            v16f iz = iz_row + s.pb * v;
            iz = vmin(vmax(iz, splat(s.lo)), splat(s.hi));
            const v16f z = vrcp(iz);
            A[r] += w;
            D[r] += w * z;
            N0[r] += w * s.nx;
            N1[r] += w * s.ny;
            N2[r] += w * s.nz;
            for (int c = 0; c < C; ++c) CC[c * kTile + r] += w * cg[c];
            const v16i before_med = ok & (Tr > kMedianT);
            MD[r] = select(before_med, z, MD[r]);
            medpos[r] = select(before_med, splati(k), medpos[r]);
            last[r] = select(ok, splati(k + 1), last[r]);
            T[r] = select(ok, test_T, Tr);
          }
        }
        for (int r = 0; r < nrows; ++r) {
          const int y = y0 + r;
          for (int l = 0; l < kTile && x0 + l < width; ++l) {
            const int64_t p = (int64_t)y * width + x0 + l;
            const float t = T[r][l], a = A[r][l];
            for (int c = 0; c < C; ++c) out.color[p * C + c] = CC[c * kTile + r][l] + t * bg[c];
            out.alpha[p] = a;
            out.depth[p] = a > 0.0f ? D[r][l] / a : 0.0f;
            out.median[p] = medpos[r][l] >= 0 ? MD[r][l] : 0.0f;
            const float n0 = N0[r][l], n1 = N1[r][l], n2 = N2[r][l];
            const float nn2 = n0 * n0 + n1 * n1 + n2 * n2;
            const float nn = std::sqrt(std::max(nn2, kNormalEps * kNormalEps));
            out.normal[p * 3] = n0 / nn;
            out.normal[p * 3 + 1] = n1 / nn;
            out.normal[p * 3 + 2] = n2 / nn;
            out.nnorm[p] = std::sqrt(nn2);
            out.t_final[p] = t;
            out.last[p] = last[r][l];
            out.medpos[p] = medpos[r][l];
          }
        }
      }
    }
    if (want_stats) {
#pragma omp atomic
      out.stats[0] += n_rows;
#pragma omp atomic
      out.stats[1] += n_comp;
    }
  }
}

}  // namespace triags
