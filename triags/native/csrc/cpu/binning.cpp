// Per-Gaussian packing and 16x16 tile binning with a depth order.
#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

#include "raster_cpu.h"

namespace triags {

void pack_splats(int64_t n, int64_t m, const int32_t* ids, const float* means2d,
                 const float* conic, const float* opac, const float* plane, const float* bounds,
                 const float* normal, Splat* out) {
  // in index order, not the ids' depth order: the reads and writes then stream through memory
  std::vector<uint8_t> binned(n, 0);
  for (int64_t k = 0; k < m; ++k) binned[ids[k]] = 1;
#pragma omp parallel for schedule(static)
  for (int64_t i = 0; i < n; ++i)
    if (binned[i]) out[i] = make_splat(i, means2d, conic, opac, plane, bounds, normal);
}

// LSD radix sort of visible Gaussians by the bits of their (positive) depth; stable, so equal
// depths keep index order, as the reference's stable sort.
static void sort_by_depth(const float* depths, std::vector<int32_t>& ids) {
  const size_t m = ids.size();
  std::vector<uint32_t> key(m), key2(m);
  std::vector<int32_t> ids2(m);
  for (size_t i = 0; i < m; ++i) std::memcpy(&key[i], &depths[ids[i]], 4);
  for (int shift = 0; shift < 32; shift += 8) {
    size_t cnt[257] = {0};
    for (size_t i = 0; i < m; ++i) cnt[((key[i] >> shift) & 255) + 1]++;
    // a byte every key shares (a scene's depths share their exponent's high bits) leaves the
    // order as it is: the stable scatter would be the identity
    if (std::find(cnt + 1, cnt + 257, m) != cnt + 257) continue;
    for (int b = 0; b < 256; ++b) cnt[b + 1] += cnt[b];
    for (size_t i = 0; i < m; ++i) {
      size_t d = cnt[(key[i] >> shift) & 255]++;
      key2[d] = key[i];
      ids2[d] = ids[i];
    }
    key.swap(key2);
    ids.swap(ids2);
  }
}

int64_t sort_and_count(int64_t n, const float* depths, const int32_t* radii, const int32_t* rect,
                       int width, int height, const uint8_t* tile_mask, int32_t* sorted_ids,
                       int32_t* offsets) {
  const int gx = (width + kTile - 1) / kTile, gy = (height + kTile - 1) / kTile;
  const int ntiles = gx * gy;
  // with a tile_mask only the Gaussians of a kept tile are sorted and listed; a summed-area
  // table of the kept tiles answers "any kept tile in this rectangle" in four reads
  const std::vector<int32_t> sat =
      tile_mask ? tile_table(tile_mask, gx, gy) : std::vector<int32_t>();
  // written whether kept or not, counted only when kept: a sparse render culls a scattered
  // ~40%, and a branch on it would be mispredicted as often. A culled Gaussian's rectangle is
  // not read (it tests the empty one).
  static const int32_t kEmpty[4] = {0, 0, 0, 0};
  std::vector<int32_t> ids(n);
  int64_t m = 0;
  for (int64_t i = 0; i < n; ++i) {
    ids[m] = (int32_t)i;
    const bool on = radii[i] > 0;
    m += on & (!tile_mask || any_kept(sat, gx, on ? rect + 4 * i : kEmpty));
  }
  ids.resize(m);
  // counted in index order, before the sort: the rectangles are then read in memory order
  std::fill(offsets, offsets + ntiles + 1, 0);
  for (int32_t g : ids) {
    const int32_t* r = rect + 4 * (int64_t)g;
    for (int ty = r[1]; ty < r[3]; ++ty)
      for (int tx = r[0]; tx < r[2]; ++tx)
        offsets[ty * gx + tx + 1] += tile_mask ? tile_mask[ty * gx + tx] : 1;
  }
  for (int t = 0; t < ntiles; ++t) offsets[t + 1] += offsets[t];
  sort_by_depth(depths, ids);
  std::memcpy(sorted_ids, ids.data(), ids.size() * sizeof(int32_t));
  return m;
}

void fill_tiles(int64_t m, const int32_t* sorted_ids, const int32_t* rect, int width, int height,
                const uint8_t* tile_mask, const int32_t* offsets, int32_t* list, int32_t* ent,
                int32_t* gstart) {
  const int gx = (width + kTile - 1) / kTile, gy = (height + kTile - 1) / kTile;
  std::vector<int32_t> fill(offsets, offsets + gx * gy);
  const int32_t spare = offsets[gx * gy];
  int32_t cursor = 0;
  for (int64_t i = 0; i < m; ++i) {  // in depth order, so every tile list comes out sorted
    const int32_t g = sorted_ids[i];
    // depth order scatters the rectangles' reads
    if (i + 16 < m) __builtin_prefetch(rect + 4 * (int64_t)sorted_ids[i + 16]);
    const int32_t* r = rect + 4 * (int64_t)g;
    gstart[i] = cursor;
    for (int ty = r[1]; ty < r[3]; ++ty)
      for (int tx = r[0]; tx < r[2]; ++tx) {
        // a cleared tile's entry goes to the spare slot past the lists and is not counted
        // (no branch: see sort_and_count)
        const int t = ty * gx + tx;
        const int32_t keep = tile_mask ? tile_mask[t] : 1;
        const int32_t pos = keep ? fill[t] : spare;
        fill[t] += keep;
        list[pos] = g;
        ent[cursor] = pos;
        cursor += keep;
      }
  }
  gstart[m] = cursor;
}

}  // namespace triags
