// 16x16 tile binning on the GPU: a pair count per Gaussian, an inclusive
// scan for the write offsets, one 64-bit key (tile << 32 | depth bits) per (tile, Gaussian) pair,
// a CUB radix sort of the keys (stable, so equal depths keep index order, as the CPU sort and
// the reference's stable sort), and per-tile [start, end) ranges of the sorted list.
#include <cub/cub.cuh>

#include "tiles.cuh"

namespace triags {
namespace cuda {

namespace {

using tiles::blocks_for;
using tiles::kThreads;

int bit_length(uint32_t x) {
  int b = 0;
  while (x) {
    ++b;
    x >>= 1;
  }
  return b;
}

}  // namespace

int64_t count_pairs(int64_t n, const Splat* sp, const int32_t* radii, const int32_t* rect,
                    int width, int height, int64_t* offsets, const Scratch& scratch,
                    cudaStream_t stream) {
  (void)width;
  (void)height;
  if (n == 0) return 0;
  TRIAGS_LAUNCH(tiles::count_kernel, dim3(blocks_for(n)), dim3(kThreads), stream)
  (n, sp, radii, rect, offsets);
  size_t bytes = 0;
  cub::DeviceScan::InclusiveSum(nullptr, bytes, offsets, offsets, n, stream);
  void* tmp = scratch(bytes);
  cub::DeviceScan::InclusiveSum(tmp, bytes, offsets, offsets, n, stream);
  int64_t total = 0;
  cudaMemcpyAsync(&total, offsets + (n - 1), sizeof(int64_t), cudaMemcpyDeviceToHost, stream);
  cudaStreamSynchronize(stream);
  return total;
}

void bin_pairs(int64_t n, const Splat* sp, const float* depths, const int32_t* radii,
               const int32_t* rect, int width, int height, const int64_t* offsets,
               int64_t npairs, int32_t* list, int32_t* ranges, const Scratch& scratch,
               cudaStream_t stream) {
  const int gx = (width + kTile - 1) / kTile, gy = (height + kTile - 1) / kTile;
  const int ntiles = gx * gy;
  cudaMemsetAsync(ranges, 0, sizeof(int32_t) * 2 * (size_t)ntiles, stream);
  if (npairs == 0) return;
  auto* keys_in = static_cast<uint64_t*>(scratch(sizeof(uint64_t) * npairs));
  auto* keys_out = static_cast<uint64_t*>(scratch(sizeof(uint64_t) * npairs));
  auto* vals_in = static_cast<int32_t*>(scratch(sizeof(int32_t) * npairs));
  TRIAGS_LAUNCH(tiles::emit_kernel, dim3(blocks_for(n)), dim3(kThreads), stream)
  (n, sp, depths, radii, rect, gx, offsets, keys_in, vals_in);
  // Only the bits that can be set: 32 depth bits and the tile id's bit length.
  const int end_bit = 32 + bit_length((uint32_t)ntiles);
  size_t bytes = 0;
  const int m = (int)npairs;  // the bindings refuse more than 2^31 - 1 pairs
  cub::DeviceRadixSort::SortPairs(nullptr, bytes, keys_in, keys_out, vals_in, list, m, 0,
                                  end_bit, stream);
  void* tmp = scratch(bytes);
  cub::DeviceRadixSort::SortPairs(tmp, bytes, keys_in, keys_out, vals_in, list, m, 0, end_bit,
                                  stream);
  TRIAGS_LAUNCH(tiles::ranges_kernel, dim3(blocks_for(npairs)), dim3(kThreads), stream)
  (npairs, keys_out, ranges);
}

}  // namespace cuda
}  // namespace triags
