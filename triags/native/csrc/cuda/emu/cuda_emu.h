// A CPU emulation of the few CUDA features the compositing kernels use, so that pack.cu,
// forward.cu and backward.cu can be compiled by the host compiler (-DTRIAGS_CUDA_EMU) and run
// against the CPU kernels without a GPU (tests/render/test_cuda_emulated.py). Each block runs
// with one OS thread per CUDA thread: __syncthreads is a block barrier, the warp primitives a
// barrier of the warp's 32 threads, atomics are std::atomic_ref, __shared__ is a static local
// (blocks run one after another). Slow (thread rendezvous per barrier); small scenes only.
// Threads that return leave the barriers (arrive_and_drop), as exited CUDA threads do.
#pragma once

#include <math.h>

#include <atomic>
#include <barrier>
#include <cmath>
#include <cstdint>
#include <memory>
#include <thread>
#include <vector>

#define __global__
#define __device__
#define __host__
#define __forceinline__ inline
#define __shared__ static
#define __launch_bounds__(n)

struct dim3 {
  unsigned x, y, z;
  dim3(unsigned x_ = 1, unsigned y_ = 1, unsigned z_ = 1) : x(x_), y(y_), z(z_) {}
};
struct int2 {
  int x, y;
};
using cudaStream_t = void*;
enum cudaError_t { cudaSuccess = 0 };
// CUDA's integer min/max in the global namespace.
inline int min(int a, int b) { return a < b ? a : b; }
inline int max(int a, int b) { return a > b ? a : b; }
inline const char* cudaGetErrorString(cudaError_t) { return "no error"; }
inline cudaError_t cudaGetLastError() { return cudaSuccess; }

namespace triags {
namespace emu {

struct Block {
  std::barrier<> bar;
  std::atomic<int> count{0};
  explicit Block(int n) : bar(n) {}
};
struct Warp {
  std::barrier<> bar;
  float f[32];
  int i[32];
  explicit Warp(int n) : bar(n) {}
};

inline thread_local dim3 t_thread, t_block, t_bdim, t_gdim;
inline thread_local Block* t_blk = nullptr;
inline thread_local Warp* t_warp = nullptr;
inline thread_local int t_tid = 0, t_lane = 0;

template <class K>
struct Launch {
  dim3 g, b;
  K* k;
  template <class... A>
  void operator()(A... a) const {
    const int nt = (int)(b.x * b.y * b.z);
    for (unsigned bz = 0; bz < g.z; ++bz)
      for (unsigned by = 0; by < g.y; ++by)
        for (unsigned bx = 0; bx < g.x; ++bx) {
          Block blk(nt);
          std::vector<std::unique_ptr<Warp>> warps;
          for (int w = 0; w * 32 < nt; ++w) warps.emplace_back(new Warp(std::min(32, nt - 32 * w)));
          std::vector<std::thread> th;
          th.reserve(nt);
          for (int tid = 0; tid < nt; ++tid)
            th.emplace_back([&, tid] {
              t_thread = dim3(tid % b.x, (tid / b.x) % b.y, tid / (b.x * b.y));
              t_block = dim3(bx, by, bz);
              t_bdim = b;
              t_gdim = g;
              t_tid = tid;
              t_lane = tid & 31;
              t_blk = &blk;
              t_warp = warps[tid / 32].get();
              k(a...);
              t_blk->bar.arrive_and_drop();
              t_warp->bar.arrive_and_drop();
            });
          for (auto& t : th) t.join();
        }
  }
};

template <class K>
Launch<K> launch(dim3 g, dim3 b, K* k) {
  return Launch<K>{g, b, k};
}

// Sum over the warp's lanes in lane order (the GPU's butterfly order differs: rounding only).
inline float warp_sum(float x) {
  Warp* w = t_warp;
  w->f[t_lane] = x;
  w->bar.arrive_and_wait();
  float s = 0.0f;
  for (int l = 0; l < 32; ++l) s += w->f[l];
  w->bar.arrive_and_wait();
  return s;
}

}  // namespace emu
}  // namespace triags

#define threadIdx (::triags::emu::t_thread)
#define blockIdx (::triags::emu::t_block)
#define blockDim (::triags::emu::t_bdim)
#define gridDim (::triags::emu::t_gdim)

inline void __syncthreads() { ::triags::emu::t_blk->bar.arrive_and_wait(); }

inline int __syncthreads_count(int p) {
  auto* b = ::triags::emu::t_blk;
  b->count.fetch_add(p ? 1 : 0);
  b->bar.arrive_and_wait();
  const int r = b->count.load();
  b->bar.arrive_and_wait();
  if (::triags::emu::t_tid == 0) b->count.store(0);
  b->bar.arrive_and_wait();
  return r;
}

inline bool __any_sync(unsigned, bool p) {
  auto* w = ::triags::emu::t_warp;
  w->i[::triags::emu::t_lane] = p ? 1 : 0;
  w->bar.arrive_and_wait();
  bool r = false;
  for (int l = 0; l < 32; ++l) r = r || w->i[l];
  w->bar.arrive_and_wait();
  return r;
}

inline float __shfl_xor_sync(unsigned, float x, int off) {
  auto* w = ::triags::emu::t_warp;
  w->f[::triags::emu::t_lane] = x;
  w->bar.arrive_and_wait();
  const float r = w->f[::triags::emu::t_lane ^ off];
  w->bar.arrive_and_wait();
  return r;
}

inline unsigned __float_as_uint(float x) {
  unsigned u;
  __builtin_memcpy(&u, &x, sizeof(u));
  return u;
}

inline float atomicAdd(float* p, float v) { return std::atomic_ref<float>(*p).fetch_add(v); }

inline int atomicMax(int* p, int v) {
  std::atomic_ref<int> a(*p);
  int cur = a.load();
  while (cur < v && !a.compare_exchange_weak(cur, v)) {
  }
  return cur;
}
