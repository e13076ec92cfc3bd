// Front-to-back compositing, one tile at a time. The loop runs Gaussian-major: each Gaussian of
// the tile's depth-sorted list updates the 16-pixel rows it can reach, one SIMD vector per row
// (half a row, 8 lanes, where its footprint on that row lies within one half), so the per-pair
// work is branch-free vector code and every pixel keeps its own early stop.
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "raster_cpu.h"
#include "simd.h"

namespace triags {
namespace {

// The per-row state of a tile, as float/int planes of kTile rows x 16 lanes.
struct TileState {
  float *T, *A, *D, *N0, *N1, *N2, *MD, *CC;  // CC: C planes
  int32_t *done, *last, *medpos;
};

// Gaussian k (record s, colours cg) over lanes [off, off + L) of row r (centre v, offset dy
// from the Gaussian); dx16 and iz16 hold the tile row's 16 lanes. Returns how many lanes it
// blended (-1: none was in reach; -2: every lane had stopped, nothing evaluated); ndone counts
// the pixels that stopped.
template <class F, class I>
inline int blend(const Splat& s, const float* cg, int C, int k, int r, int off, float v,
                 float dy, const float* dx16, const float* iz16, const TileState& t,
                 int& ndone) {
  const int o = r * kTile + off;
  I done = load<I>(t.done + o);
  if (!any(~done)) return -2;  // every lane stopped: nothing to evaluate
  const F dx = load<F>(dx16 + off);
  const F power = falloff_power(dx, F{} + dy, s.A, s.B, s.C);
  const F alpha = vmin(F{} + kAlphaMax, s.o * exp_neg<F, I>(power));
  I ok = (power <= 0.0f) & (alpha >= kAlphaMin) & ~done;
  if (!any(ok)) return -1;
  const F Tr = load<F>(t.T + o);
  const F test_T = Tr * (1.0f - alpha);
  const I stop = ok & (test_T < kTStop);
  if (any(stop)) {
    store(t.done + o, done | stop);
    ndone += count(stop);
    ok &= ~stop;
  }
  const F w = select(ok, alpha * Tr, F{});
  F iz = load<F>(iz16 + off) + s.pb * v;
  iz = vmin(vmax(iz, F{} + s.lo), F{} + s.hi);
  const F z = vrcp(iz);
  store(t.A + o, load<F>(t.A + o) + w);
  store(t.D + o, load<F>(t.D + o) + w * z);
  store(t.N0 + o, load<F>(t.N0 + o) + w * s.nx);
  store(t.N1 + o, load<F>(t.N1 + o) + w * s.ny);
  store(t.N2 + o, load<F>(t.N2 + o) + w * s.nz);
  for (int c = 0; c < C; ++c) {
    float* cc = t.CC + c * kTile * kTile + o;
    store(cc, load<F>(cc) + w * cg[c]);
  }
  const I before_med = ok & (Tr > kMedianT);
  store(t.MD + o, select(before_med, z, load<F>(t.MD + o)));
  store(t.medpos + o, select(before_med, I{} + k, load<I>(t.medpos + o)));
  store(t.last + o, select(ok, I{} + (k + 1), load<I>(t.last + o)));
  store(t.T + o, select(ok, test_T, Tr));
  return count(ok);
}

// blend() for a median-only render: only T, the median and its list position are kept, and a
// pixel stops as soon as its median is settled (T at or below kMedianT after this Gaussian: no
// later one can be composited with T_before > kMedianT). While T_before > kMedianT the full
// pass cannot stop either (alpha <= kAlphaMax keeps T (1 - alpha) above kTStop), so the median
// and its position are the full pass's, bit for bit.
template <class F, class I>
inline int blend_median(const Splat& s, int k, int r, int off, float v, float dy,
                        const float* dx16, const float* iz16, const TileState& t, int& ndone) {
  const int o = r * kTile + off;
  const I done = load<I>(t.done + o);
  if (!any(~done)) return -2;
  const F dx = load<F>(dx16 + off);
  const F power = falloff_power(dx, F{} + dy, s.A, s.B, s.C);
  const F alpha = vmin(F{} + kAlphaMax, s.o * exp_neg<F, I>(power));
  const I ok = (power <= 0.0f) & (alpha >= kAlphaMin) & ~done;
  if (!any(ok)) return -1;
  const F Tr = load<F>(t.T + o);
  const F test_T = Tr * (1.0f - alpha);
  F iz = load<F>(iz16 + off) + s.pb * v;
  iz = vmin(vmax(iz, F{} + s.lo), F{} + s.hi);
  const F z = vrcp(iz);
  store(t.MD + o, select(ok, z, load<F>(t.MD + o)));
  store(t.medpos + o, select(ok, I{} + k, load<I>(t.medpos + o)));
  store(t.last + o, select(ok, I{} + (k + 1), load<I>(t.last + o)));
  store(t.T + o, select(ok, test_T, Tr));
  const I settled = ok & (test_T <= kMedianT);
  if (any(settled)) {
    store(t.done + o, done | settled);
    ndone += count(settled);
  }
  return count(ok);
}

// The outputs of a tile with no Gaussian: what the composite loop leaves there (T = 1).
inline void write_empty(const ForwardOut& out, const float* bg, int C, int x0, int y0, int nrows,
                        int width, bool median_only) {
  for (int r = 0; r < nrows; ++r) {
    for (int l = 0; l < kTile && x0 + l < width; ++l) {
      const int64_t p = (int64_t)(y0 + r) * width + x0 + l;
      out.median[p] = 0.0f;
      out.t_final[p] = 1.0f;
      out.last[p] = 0;
      out.medpos[p] = -1;
      if (median_only) continue;
      for (int c = 0; c < C; ++c) out.color[p * C + c] = bg[c];
      out.alpha[p] = out.depth[p] = 0.0f;
      out.normal[p * 3] = out.normal[p * 3 + 1] = out.normal[p * 3 + 2] = 0.0f;
      out.nnorm[p] = 0.0f;
    }
  }
}

}  // namespace

void forward_cpu(const Splat* sp, const float* colors, int C, const float* bg,
                 const int32_t* offsets, const int32_t* list, int width, int height,
                 int nthreads, const ForwardOut& out, bool median_only,
                 const uint8_t* pixel_mask) {
  const int gx = (width + kTile - 1) / kTile, gy = (height + kTile - 1) / kTile;
  const int ntiles = gx * gy;
  nthreads = std::max(1, std::min(nthreads, ntiles));
  // Tiles handed out dynamically: each writes only its own pixels.
#pragma omp parallel num_threads(nthreads)
  {
    // statistics (summed only when asked for): lanes of the rows that blended something, lanes
    // composited, all lanes evaluated
    int64_t n_lanes = 0, n_comp = 0, n_eval = 0;
    const bool want_stats = out.stats != nullptr;
    constexpr int P = kTile * kTile;
    std::vector<float> fbuf((size_t)(C + 7) * P);
    std::vector<int32_t> ibuf(3 * P);
    const TileState t{fbuf.data(),         fbuf.data() + P,     fbuf.data() + 2 * P,
                      fbuf.data() + 3 * P, fbuf.data() + 4 * P, fbuf.data() + 5 * P,
                      fbuf.data() + 6 * P, fbuf.data() + 7 * P, ibuf.data(),
                      ibuf.data() + P,     ibuf.data() + 2 * P};
    alignas(64) float dx16[kTile], iz16[kTile];
    {
#pragma omp for schedule(dynamic, 1)
      for (int tile = 0; tile < ntiles; ++tile) {
        const int x0 = (tile % gx) * kTile, y0 = (tile / gx) * kTile;
        const int nrows = std::min(kTile, height - y0);
        if (offsets[tile] == offsets[tile + 1]) {  // nothing binned here: an empty tile
          write_empty(out, bg, C, x0, y0, nrows, width, median_only);
          continue;
        }
        const v16f xs = lanes() + ((float)x0 + 0.5f);
        const v16i col_out = (lanes() + (float)x0) >= (float)width;
        std::fill(fbuf.begin(), fbuf.end(), 0.0f);
        int ndone = 0;
        // the rows and columns that still have a pixel to composite: Gaussians and rows outside
        // them are skipped before any lane is evaluated (a sparse pixel mask leaves most of a
        // tile empty; a row whose pixels all stopped stays stopped)
        bool live[kTile][2];  // per row, per half row
        int rlo = kTile, rhi = -1, clo = kTile, chi = -1;
        for (int r = 0; r < kTile; ++r) {
          store(t.T + r * kTile, splat(1.0f));
          v16i d = r < nrows ? col_out : splati(-1);
          if (pixel_mask && r < nrows) {  // pixels left out start (and stay) empty
            const uint8_t* pm = pixel_mask + (int64_t)(y0 + r) * width + x0;
            for (int l = 0; l < kTile && x0 + l < width; ++l)
              if (!pm[l]) d[l] = -1;
          }
          store(t.done + r * kTile, d);
          const int nd = count(d);
          ndone += nd;
          live[r][0] = live[r][1] = false;
          for (int l = 0; l < kTile; ++l)
            if (!d[l]) {
              live[r][l >= 8] = true;
              clo = std::min(clo, l), chi = std::max(chi, l);
            }
          if (nd < kTile) rlo = std::min(rlo, r), rhi = r;
          store(t.last + r * kTile, splati(0));
          store(t.medpos + r * kTile, splati(-1));
        }
        const int kb = offsets[tile], ke = rhi < 0 ? kb : offsets[tile + 1];
        const float xlo = (float)x0 + 0.5f;
        const float xlive_lo = xlo + (float)clo, xlive_hi = xlo + (float)chi;
        for (int k = kb; k < ke && ndone < kTile * kTile; ++k) {
          const int32_t g = list[k];
          if (k + kPrefetch < ke) {  // Gaussians of a tile are scattered in memory
            __builtin_prefetch(sp + list[k + kPrefetch]);
            __builtin_prefetch(colors + (int64_t)list[k + kPrefetch] * C);
          }
          const Splat& s = sp[g];
          int ra, rb;
          if (!row_range(s, y0, nrows, ra, rb)) continue;
          ra = std::max(ra, rlo), rb = std::min(rb, rhi);
          if (ra > rb) continue;
          const float* cg = colors + (int64_t)g * C;
          store(dx16, xs - s.mx);
          store(iz16, s.pa * xs + s.pc);
          const float kell = alpha_ellipse_k(s);
          for (int r = ra; r <= rb; ++r) {
            if (!live[r][0] && !live[r][1]) continue;
            const float v = (float)(y0 + r) + 0.5f;
            const float dy = v - s.my;
            float xa, xb;
            if (!row_span(s, kell, dy, xa, xb) || xb < xlive_lo || xa > xlive_hi) continue;
            const bool left = live[r][0] && xa <= xlo + 7.0f;
            const bool right = live[r][1] && xb >= xlo + 8.0f;
            if (!left && !right) continue;  // the span falls between two pixel centres
            int lanes_done;
            if (median_only) {
              lanes_done = left && right
                               ? blend_median<v16f, v16i>(s, k, r, 0, v, dy, dx16, iz16, t, ndone)
                               : blend_median<v8f, v8i>(s, k, r, left ? 0 : 8, v, dy, dx16,
                                                        iz16, t, ndone);
            } else if (left && right) {
              lanes_done = blend<v16f, v16i>(s, cg, C, k, r, 0, v, dy, dx16, iz16, t, ndone);
            } else {
              lanes_done = blend<v8f, v8i>(s, cg, C, k, r, left ? 0 : 8, v, dy, dx16, iz16, t,
                                           ndone);
            }
            if (lanes_done == -2) {  // the lanes just tried have all stopped, for good
              if (left) live[r][0] = false;
              if (right) live[r][1] = false;
              continue;
            }
            if (want_stats) {
              const int L = left && right ? 16 : 8;
              n_eval += L;
              if (lanes_done >= 0) {
                n_lanes += L;
                n_comp += lanes_done;
              }
            }
          }
        }
        for (int r = 0; r < nrows; ++r) {
          const int y = y0 + r;
          for (int l = 0; l < kTile && x0 + l < width; ++l) {
            const int64_t p = (int64_t)y * width + x0 + l;
            const int q = r * kTile + l;
            const float tr = t.T[q], a = t.A[q];
            out.median[p] = t.medpos[q] >= 0 ? t.MD[q] : 0.0f;
            out.t_final[p] = tr;
            out.last[p] = t.last[q];
            out.medpos[p] = t.medpos[q];
            if (median_only) continue;  // nothing else was composited, nothing reads it
            for (int c = 0; c < C; ++c) out.color[p * C + c] = t.CC[c * P + q] + tr * bg[c];
            out.alpha[p] = a;
            out.depth[p] = a > 0.0f ? t.D[q] / a : 0.0f;
            const float n0 = t.N0[q], n1 = t.N1[q], n2 = t.N2[q];
            const float nn2 = n0 * n0 + n1 * n1 + n2 * n2;
            const float nn = std::sqrt(std::max(nn2, kNormalEps * kNormalEps));
            out.normal[p * 3] = n0 / nn;
            out.normal[p * 3 + 1] = n1 / nn;
            out.normal[p * 3 + 2] = n2 / nn;
            out.nnorm[p] = std::sqrt(nn2);
          }
        }
      }
    }
    if (want_stats) {
#pragma omp atomic
      out.stats[0] += n_lanes;
#pragma omp atomic
      out.stats[1] += n_comp;
#pragma omp atomic
      out.stats[2] += n_eval;
    }
  }
}

}  // namespace triags
