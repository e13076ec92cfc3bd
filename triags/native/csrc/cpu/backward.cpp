// Back-to-front gradient of the compositing, recovering T by division (T_before = T / (1 - a)).
// Same Gaussian-major tile loop as the forward pass; each Gaussian's gradient over the tile is
// summed in vector registers and stored once, in the record of that (tile, Gaussian) pair; the
// records are then summed per Gaussian in a fixed order (no lost updates, and the result is the
// same for any thread count or schedule).
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <memory>
#include <vector>

#include "raster_cpu.h"
#include "simd.h"

namespace triags {

void backward_cpu(int64_t n, const Splat* sp, const float* colors, int C, const float* bg,
                  const Bins& bins, int width, int height, int nthreads, const ForwardOut& fwd,
                  const BackwardIn& gin, float* grads) {
  const int32_t* offsets = bins.offsets;
  const int32_t* list = bins.list;
  const int gx = (width + kTile - 1) / kTile, gy = (height + kTile - 1) / kTile;
  const int ntiles = gx * gy;
  const int S = kGradFixed + (C > 3 ? C : 3);  // >= 16: one vector per record
  nthreads = std::max(1, std::min(nthreads, ntiles));
  // Every record is written below (zeros where nothing reached it): no initialisation.
  std::unique_ptr<float[]> rec_buf(new float[(size_t)offsets[ntiles] * S + 1]);
  float* const rec_data = rec_buf.get();

#pragma omp parallel num_threads(nthreads)
  {

    // Per-row pixel state: T, rest R, d/d(depth sum), d/d(alpha) total, d/d(normal sum),
    // d/d(median), d/d(colour) rows, last and median positions.
    std::vector<v16f> st((size_t)(C + 8) * kTile);
    std::vector<v16i> last(kTile), medpos(kTile);
    v16f* T = st.data();
    v16f* R = T + kTile;
    v16f* GD = R + kTile;
    v16f* GA = GD + kTile;
    v16f* GN0 = GA + kTile;
    v16f* GN1 = GN0 + kTile;
    v16f* GN2 = GN1 + kTile;
    v16f* GM = GN2 + kTile;
    v16f* GC = GM + kTile;
    std::vector<v16f> acc_c(C);
    {
#pragma omp for schedule(dynamic, 1)
      for (int tile = 0; tile < ntiles; ++tile) {
        const int x0 = (tile % gx) * kTile, y0 = (tile / gx) * kTile;
        const int nrows = std::min(kTile, height - y0);
        const v16f xs = lanes() + ((float)x0 + 0.5f);
        std::fill(st.begin(), st.end(), v16f{});
        int maxlast = 0;
        // Pixel-level gradient preparation (normalised depth, normalised normal, background).
        for (int r = 0; r < kTile; ++r) {
          last[r] = splati(0);
          medpos[r] = splati(-1);
          if (r >= nrows) continue;
          for (int l = 0; l < kTile && x0 + l < width; ++l) {
            const int64_t p = (int64_t)(y0 + r) * width + x0 + l;
            const float a = fwd.alpha[p];
            float gds = 0.0f, gat = gin.g_alpha[p];
            if (a > 0.0f) {
              gds = gin.g_depth[p] / a;
              gat -= gin.g_depth[p] * fwd.depth[p] / a;
            }
            const float* nh = fwd.normal + 3 * p;
            const float* gn = gin.g_normal + 3 * p;
            const float nn = fwd.nnorm[p];
            float g0, g1, g2;
            if (nn * nn >= kNormalEps * kNormalEps) {
              const float dp = gn[0] * nh[0] + gn[1] * nh[1] + gn[2] * nh[2];
              g0 = (gn[0] - dp * nh[0]) / nn;
              g1 = (gn[1] - dp * nh[1]) / nn;
              g2 = (gn[2] - dp * nh[2]) / nn;
            } else {
              g0 = gn[0] / kNormalEps;
              g1 = gn[1] / kNormalEps;
              g2 = gn[2] / kNormalEps;
            }
            float bterm = 0.0f;
            for (int c = 0; c < C; ++c) {
              GC[c * kTile + r][l] = gin.g_color[p * C + c];
              bterm += gin.g_color[p * C + c] * bg[c];
            }
            T[r][l] = fwd.t_final[p];
            R[r][l] = bterm;
            GD[r][l] = gds;
            GA[r][l] = gat;
            GN0[r][l] = g0;
            GN1[r][l] = g1;
            GN2[r][l] = g2;
            GM[r][l] = gin.g_median[p];
            last[r][l] = fwd.last[p];
            medpos[r][l] = fwd.medpos[p];
            maxlast = std::max(maxlast, fwd.last[p]);
          }
        }
        const int kb = offsets[tile], ke = offsets[tile + 1];
        if (ke > maxlast)  // never reached by a composited pixel
          std::memset(rec_data + (size_t)std::max(kb, maxlast) * S, 0,
                      sizeof(float) * S * (ke - std::max(kb, maxlast)));
        for (int k = maxlast - 1; k >= kb; --k) {
          float* o = rec_data + (size_t)k * S;
          const int32_t g = list[k];
          if (k - kPrefetch >= kb) {
            __builtin_prefetch(sp + list[k - kPrefetch]);
            __builtin_prefetch(colors + (int64_t)list[k - kPrefetch] * C);
          }
          const Splat& s = sp[g];
          int ra, rb;
          if (!row_range(s, y0, nrows, ra, rb)) {
            std::memset(o, 0, sizeof(float) * S);
            continue;
          }
          const float* cg = colors + (int64_t)g * C;
          const v16f dx = xs - s.mx;
          const v16f iz_row = s.pa * xs + s.pc;
          // Gradient sums over the tile, in the order of the record (raster_cpu.h).
          v16f acc[16];
          for (int q = 0; q < 16; ++q) acc[q] = v16f{};
          v16f &a_mx = acc[0], &a_my = acc[1], &a_abs = acc[2], &a_A = acc[3], &a_B = acc[4],
               &a_C = acc[5], &a_o = acc[6], &a_pa = acc[7], &a_pb = acc[8], &a_pc = acc[9],
               &a_n0 = acc[10], &a_n1 = acc[11], &a_n2 = acc[12];
          for (int c = 0; c < C; ++c) acc_c[c] = v16f{};
          bool touched = false;
          const float kell = alpha_ellipse_k(s);
          const float xlo = (float)x0 + 0.5f, xhi = (float)x0 + (float)kTile - 0.5f;
          for (int r = ra; r <= rb; ++r) {
            const float v = (float)(y0 + r) + 0.5f;
            const float dy = v - s.my;
            if (!row_reaches(s, kell, dy, xlo, xhi)) continue;
            const v16f vdy = v16f{} + dy;
            const v16f power = falloff_power(dx, vdy, s.A, s.B, s.C);
            const v16f ex = exp_neg<v16f, v16i>(power);
            const v16f raw = s.o * ex;
            const v16f alpha = vmin(splat(kAlphaMax), raw);
            const v16i ok = (power <= 0.0f) & (alpha >= kAlphaMin) & (splati(k) < last[r]);
            if (!any(ok)) continue;
            touched = true;
            const v16f Tj = select(ok, T[r] * vrcp(1.0f - alpha), T[r]);
            const v16f w = select(ok, alpha * Tj, v16f{});
            v16f iz = iz_row + s.pb * v;
            const v16i unclamped = (iz >= s.lo) & (iz <= s.hi);
            iz = vmin(vmax(iz, splat(s.lo)), splat(s.hi));
            const v16f z = vrcp(iz);
            v16f f = GD[r] * z + GN0[r] * s.nx + GN1[r] * s.ny + GN2[r] * s.nz + GA[r];
            for (int c = 0; c < C; ++c) {
              f += GC[c * kTile + r] * cg[c];
              acc_c[c] += w * GC[c * kTile + r];
            }
            const v16f gz = w * GD[r] + select(ok & (medpos[r] == splati(k)), GM[r], v16f{});
            const v16f gi = select(unclamped, -gz * z * z, v16f{});
            a_pa += gi * xs;
            a_pb += gi * v;
            a_pc += gi;
            a_n0 += w * GN0[r];
            a_n1 += w * GN1[r];
            a_n2 += w * GN2[r];
            const v16f galpha = select(ok, Tj * (f - R[r]), v16f{});
            R[r] = select(ok, alpha * f + (1.0f - alpha) * R[r], R[r]);
            T[r] = Tj;
            const v16i uncapped = raw <= kAlphaMax;
            a_o += select(uncapped, galpha * ex, v16f{});
            const v16f gpow = select(uncapped, galpha * alpha, v16f{});
            v16f pdx, pdy;
            falloff_power_grad(dx, vdy, s.A, s.B, s.C, pdx, pdy);
            const v16f gdx = gpow * pdx, gdy = gpow * pdy;
            a_mx -= gdx;
            a_my -= gdy;
            a_abs += vabs(gdx) + vabs(gdy);
            a_A += gpow * (-0.5f) * dx * dx;
            a_B -= gpow * dx * vdy;
            a_C += gpow * (-0.5f) * vdy * vdy;
          }
          if (!touched) {
            std::memset(o, 0, sizeof(float) * S);
            continue;
          }
          for (int c = 0; c < C && c < 3; ++c) acc[kGradFixed + c] = acc_c[c];
          const v16f sums = hsum16(acc);
          __builtin_memcpy(o, &sums, sizeof(sums));
          for (int c = 3; c < C; ++c) o[kGradFixed + c] = hsum(acc_c[c]);

        }
      }
    }
  }

  // Per Gaussian, sum its pair records in tile order.
  const int So = kGradFixed + C;
  std::memset(grads, 0, sizeof(float) * n * So);
#pragma omp parallel for num_threads(nthreads) schedule(dynamic, 256)
  for (int64_t i = 0; i < bins.m; ++i) {
    float* out = grads + (int64_t)bins.sorted_ids[i] * So;
    for (int32_t e = bins.gstart[i]; e < bins.gstart[i + 1]; ++e) {
      const float* r = rec_data + (size_t)bins.ent[e] * S;
      for (int j = 0; j < So; ++j) out[j] += r[j];
    }
  }
}

}  // namespace triags
