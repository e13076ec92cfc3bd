// Back-to-front gradient of the compositing, recovering T by division (T_before = T / (1 - a)).
// Same Gaussian-major tile loop as the forward pass, visiting the same rows and half rows; each
// Gaussian's gradient over the tile is summed in per-lane accumulators and stored once, in the
// record of that (tile, Gaussian) pair; the records are then summed per Gaussian in a fixed
// order (no lost updates, and the result is the same for any thread count or schedule).
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <memory>
#include <vector>

#include "raster_cpu.h"
#include "simd.h"

namespace triags {
namespace {

// Per-row pixel state of a tile as planes of kTile rows x 16 lanes: T, rest R, d/d(depth sum),
// d/d(alpha) total, d/d(normal sum), d/d(median), d/d(colour) (C planes), last and median
// positions.
struct GradState {
  float *T, *R, *GD, *GA, *GN0, *GN1, *GN2, *GM, *GC;
  const int32_t *last, *medpos;
};

// Gaussian k over lanes [off, off + L) of row r; acc holds 16 lanes per gradient slot (the
// record's order, colours from slot kGradFixed on; C slots). Returns whether any lane
// took part.
template <class F, class I>
inline bool grad_row(const Splat& s, const float* cg, int C, int k, int r, int off, float v,
                     float dy, const float* xs16, const float* dx16, const float* iz16,
                     const GradState& t, float* acc) {
  const int o = r * kTile + off;
  const F dx = load<F>(dx16 + off), xs = load<F>(xs16 + off);
  const F vdy = F{} + dy;
  const F power = falloff_power(dx, vdy, s.A, s.B, s.C);
  const F ex = exp_neg<F, I>(power);
  const F raw = s.o * ex;
  const F alpha = vmin(F{} + kAlphaMax, raw);
  const I ok = (power <= 0.0f) & (alpha >= kAlphaMin) & ((I{} + k) < load<I>(t.last + o));
  if (!any(ok)) return false;
  const F T = load<F>(t.T + o), R = load<F>(t.R + o), GD = load<F>(t.GD + o);
  const F GN0 = load<F>(t.GN0 + o), GN1 = load<F>(t.GN1 + o), GN2 = load<F>(t.GN2 + o);
  const F Tj = select(ok, T * vrcp(1.0f - alpha), T);
  const F w = select(ok, alpha * Tj, F{});
  F iz = load<F>(iz16 + off) + s.pb * v;
  const I unclamped = (iz >= s.lo) & (iz <= s.hi);
  iz = vmin(vmax(iz, F{} + s.lo), F{} + s.hi);
  const F z = vrcp(iz);
  F f = GD * z + GN0 * s.nx + GN1 * s.ny + GN2 * s.nz + load<F>(t.GA + o);
  for (int c = 0; c < C; ++c) {
    const F gc = load<F>(t.GC + c * kTile * kTile + o);
    f += gc * cg[c];
    float* a = acc + (kGradFixed + c) * kTile + off;
    store(a, load<F>(a) + w * gc);
  }
  const I at_med = ok & (load<I>(t.medpos + o) == (I{} + k));
  const F gz = w * GD + select(at_med, load<F>(t.GM + o), F{});
  const F gi = select(unclamped, -gz * z * z, F{});
  const F galpha = select(ok, Tj * (f - R), F{});
  store(t.R + o, select(ok, alpha * f + (1.0f - alpha) * R, R));
  store(t.T + o, Tj);
  const I uncapped = raw <= kAlphaMax;
  const F gpow = select(uncapped, galpha * alpha, F{});
  F pdx, pdy;
  falloff_power_grad(dx, vdy, s.A, s.B, s.C, pdx, pdy);
  const F gdx = gpow * pdx, gdy = gpow * pdy;
  const F terms[13] = {-gdx,
                       -gdy,
                       vabs(gdx) + vabs(gdy),
                       gpow * (-0.5f) * dx * dx,
                       -(gpow * dx * vdy),
                       gpow * (-0.5f) * vdy * vdy,
                       select(uncapped, galpha * ex, F{}),
                       gi * xs,
                       gi * v,
                       gi,
                       w * GN0,
                       w * GN1,
                       w * GN2};
  for (int q = 0; q < kGradFixed; ++q) {
    float* a = acc + q * kTile + off;
    store(a, load<F>(a) + terms[q]);
  }
  return true;
}

}  // namespace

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
    constexpr int P = kTile * kTile;
    std::vector<float> fbuf((size_t)(C + 8) * P);
    std::vector<int32_t> ibuf(2 * P);
    float* F0 = fbuf.data();
    const GradState t{F0,         F0 + P,     F0 + 2 * P, F0 + 3 * P,  F0 + 4 * P,
                      F0 + 5 * P, F0 + 6 * P, F0 + 7 * P, F0 + 8 * P,  ibuf.data(),
                      ibuf.data() + P};
    int32_t* last = ibuf.data();
    int32_t* medpos = ibuf.data() + P;
    const int nslots = std::max(kGradFixed + C, 16);
    std::vector<v16f> accv(nslots);  // 16 lanes per slot, v16f-aligned for hsum16
    float* acc = reinterpret_cast<float*>(accv.data());
    alignas(64) float xs16[kTile], dx16[kTile], iz16[kTile];
    {
#pragma omp for schedule(dynamic, 1)
      for (int tile = 0; tile < ntiles; ++tile) {
        if (offsets[tile] == offsets[tile + 1]) continue;  // no pairs: no record to write
        const int x0 = (tile % gx) * kTile, y0 = (tile / gx) * kTile;
        const int nrows = std::min(kTile, height - y0);
        const v16f xs = lanes() + ((float)x0 + 0.5f);
        store(xs16, xs);
        std::fill(fbuf.begin(), fbuf.end(), 0.0f);
        std::fill(ibuf.begin(), ibuf.begin() + P, 0);
        std::fill(ibuf.begin() + P, ibuf.end(), -1);
        int maxlast = 0;
        // per half row, the end of the longest list prefix a pixel composited: Gaussians at or
        // past it cannot touch that half (its pixels had stopped), so it is not evaluated
        int hlast[kTile][2] = {};
        // Pixel-level gradient preparation (normalised depth, normalised normal, background).
        for (int r = 0; r < nrows; ++r) {
          for (int l = 0; l < kTile && x0 + l < width; ++l) {
            const int64_t p = (int64_t)(y0 + r) * width + x0 + l;
            const int q = r * kTile + l;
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
              t.GC[c * P + q] = gin.g_color[p * C + c];
              bterm += gin.g_color[p * C + c] * bg[c];
            }
            t.T[q] = fwd.t_final[p];
            t.R[q] = bterm;
            t.GD[q] = gds;
            t.GA[q] = gat;
            t.GN0[q] = g0;
            t.GN1[q] = g1;
            t.GN2[q] = g2;
            t.GM[q] = gin.g_median[p];
            last[q] = fwd.last[p];
            medpos[q] = fwd.medpos[p];
            maxlast = std::max(maxlast, fwd.last[p]);
            hlast[r][l >= 8] = std::max(hlast[r][l >= 8], fwd.last[p]);
          }
        }
        const int kb = offsets[tile], ke = offsets[tile + 1];
        if (ke > maxlast)  // never reached by a composited pixel
          std::memset(rec_data + (size_t)std::max(kb, maxlast) * S, 0,
                      sizeof(float) * S * (ke - std::max(kb, maxlast)));
        const float xlo = (float)x0 + 0.5f, xhi = (float)x0 + (float)kTile - 0.5f;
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
          store(dx16, xs - s.mx);
          store(iz16, s.pa * xs + s.pc);
          std::fill(accv.begin(), accv.end(), v16f{});
          bool touched = false;
          const float kell = alpha_ellipse_k(s);
          for (int r = ra; r <= rb; ++r) {
            const bool live_l = k < hlast[r][0], live_r = k < hlast[r][1];
            if (!live_l && !live_r) continue;
            const float v = (float)(y0 + r) + 0.5f;
            const float dy = v - s.my;
            float xa, xb;  // the same rows and halves as the forward pass
            if (!row_span(s, kell, dy, xa, xb) || xb < xlo || xa > xhi) continue;
            const bool left = live_l && xa <= xlo + 7.0f, right = live_r && xb >= xlo + 8.0f;
            if (!left && !right) continue;
            if (left && right)
              touched |= grad_row<v16f, v16i>(s, cg, C, k, r, 0, v, dy, xs16, dx16, iz16, t, acc);
            else
              touched |= grad_row<v8f, v8i>(s, cg, C, k, r, left ? 0 : 8, v, dy, xs16, dx16,
                                            iz16, t, acc);
          }
          if (!touched) {
            std::memset(o, 0, sizeof(float) * S);
            continue;
          }
          // slots 0..15 (13 fixed + 3 colours, zero where C < 3) summed at once; then the rest
          const v16f sums = hsum16(accv.data());
          __builtin_memcpy(o, &sums, sizeof(sums));
          for (int c = 3; c < C; ++c) o[kGradFixed + c] = hsum(accv[kGradFixed + c]);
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

void backward_median_cpu(int64_t n, const Splat* sp, const int32_t* list, int width, int height,
                         const int32_t* medpos, const float* g_median, float* g_plane) {
  std::memset(g_plane, 0, sizeof(float) * n * 3);
  for (int y = 0; y < height; ++y) {
    const float v = (float)y + 0.5f;
    for (int x = 0; x < width; ++x) {
      const int64_t p = (int64_t)y * width + x;
      const int32_t k = medpos[p];
      const float gm = g_median[p];
      if (k < 0 || gm == 0.0f) continue;
      const int32_t g = list[k];
      const Splat& s = sp[g];
      const float xs = (float)x + 0.5f;
      const float iz = (s.pa * xs + s.pc) + s.pb * v;  // the forward's order of operations
      if (!(iz >= s.lo && iz <= s.hi)) continue;       // clamped: the bounds are constants
      const float z = 1.0f / iz;
      const float gi = -gm * z * z;
      float* o = g_plane + (int64_t)g * 3;
      o[0] += gi * xs;
      o[1] += gi * v;
      o[2] += gi;
    }
  }
}

}  // namespace triags
