// Per-pixel depth-normal consistency errors of RaDe-GS, forward and reverse mode. The PyTorch
// definition is triags/losses/depth_normal.py (depth_normal_loss): normals of the back-projected
// depth by central differences, cross(d/drow, d/dcol), normalised with F.normalize's eps, and
// err = 1 - <rendered normal, depth normal>; the one-pixel border has no depth normal (err 1).
// Here both depth maps run in one pass, with no autograd graph.
#include <cmath>
#include <vector>

#include "losses_cpu.h"

namespace triags {
namespace {

constexpr float kEps = 1e-12f;  // F.normalize's default

struct Vec3 {
  float x, y, z;
};
inline Vec3 sub(Vec3 a, Vec3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
inline Vec3 cross(Vec3 a, Vec3 b) {
  return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}
inline float dot(Vec3 a, Vec3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline Vec3 scale(Vec3 a, float s) { return {a.x * s, a.y * s, a.z * s}; }
inline Vec3 load(const float* p) { return {p[0], p[1], p[2]}; }

// the back-projected point of pixel q of depth map D
inline Vec3 point(const float* D, const float* rays, size_t q) {
  return scale(load(rays + 3 * q), D[q]);
}

}  // namespace

void depth_normal_forward(int H, int W, int nmaps, const float* normal, const float* depths,
                          const float* rays, float* err, int nt) {
  const size_t hw = (size_t)H * W;
#pragma omp parallel for schedule(static) num_threads(nt)
  for (int64_t mr = 0; mr < (int64_t)nmaps * H; ++mr) {
    const int m = (int)(mr / H), r = (int)(mr % H);
    const float* D = depths + m * hw;
    float* e = err + m * hw;
    for (int c = 0; c < W; ++c) {
      const size_t q = (size_t)r * W + c;
      if (r == 0 || r == H - 1 || c == 0 || c == W - 1) {
        e[q] = 1.f;
        continue;
      }
      const Vec3 a = sub(point(D, rays, q + W), point(D, rays, q - W));
      const Vec3 b = sub(point(D, rays, q + 1), point(D, rays, q - 1));
      const Vec3 n = cross(a, b);
      const float len = std::max(std::sqrt(dot(n, n)), kEps);
      e[q] = 1.f - dot(load(normal + 3 * q), n) / len;
    }
  }
}

void depth_normal_backward(int H, int W, int nmaps, const float* normal, const float* depths,
                           const float* rays, const float* g_err, float* g_normal,
                           float* g_depths, int nt) {
  const size_t hw = (size_t)H * W;
  // per map: dL/da and dL/db at each interior pixel, then gathered into dL/dP (deterministic)
  std::vector<float> ga(3 * hw * nmaps, 0.f), gb(3 * hw * nmaps, 0.f);
  for (size_t k = 0; k < 3 * hw; ++k) g_normal[k] = 0.f;
#pragma omp parallel for schedule(static) num_threads(nt)
  for (int64_t r = 1; r < H - 1; ++r) {
    for (int c = 1; c < W - 1; ++c) {
      const size_t q = (size_t)r * W + c;
      const Vec3 nr = load(normal + 3 * q);
      Vec3 gn_sum{0.f, 0.f, 0.f};
      for (int m = 0; m < nmaps; ++m) {
        const float* D = depths + m * hw;
        const float g = g_err[m * hw + q];
        const Vec3 a = sub(point(D, rays, q + W), point(D, rays, q - W));
        const Vec3 b = sub(point(D, rays, q + 1), point(D, rays, q - 1));
        const Vec3 n = cross(a, b);
        const float raw = std::sqrt(dot(n, n));
        const float len = std::max(raw, kEps);
        const Vec3 nh = scale(n, 1.f / len);
        gn_sum = {gn_sum.x - g * nh.x, gn_sum.y - g * nh.y, gn_sum.z - g * nh.z};
        // dL/dnh = -g nr; through n / max(|n|, eps)
        const Vec3 gh = scale(nr, -g);
        Vec3 gnn;
        if (raw > kEps) {
          gnn = scale(sub(gh, scale(nh, dot(nh, gh))), 1.f / len);
        } else {
          gnn = scale(gh, 1.f / kEps);
        }
        const Vec3 da = cross(b, gnn), db = cross(gnn, a);
        float* pa = ga.data() + 3 * (m * hw + q);
        float* pb = gb.data() + 3 * (m * hw + q);
        pa[0] = da.x, pa[1] = da.y, pa[2] = da.z;
        pb[0] = db.x, pb[1] = db.y, pb[2] = db.z;
      }
      g_normal[3 * q] = gn_sum.x;
      g_normal[3 * q + 1] = gn_sum.y;
      g_normal[3 * q + 2] = gn_sum.z;
    }
  }
#pragma omp parallel for schedule(static) num_threads(nt)
  for (int64_t mr = 0; mr < (int64_t)nmaps * H; ++mr) {
    const int m = (int)(mr / H), r = (int)(mr % H);
    const float* A = ga.data() + 3 * m * hw;
    const float* B = gb.data() + 3 * m * hw;
    for (int c = 0; c < W; ++c) {
      const size_t q = (size_t)r * W + c;
      // a(q') = P(q' + W) - P(q' - W), b(q') = P(q' + 1) - P(q' - 1) (zero outside the interior)
      float g[3] = {0.f, 0.f, 0.f};
      for (int k = 0; k < 3; ++k) {
        if (r >= 1) g[k] += A[3 * (q - W) + k];
        if (r + 1 < H) g[k] -= A[3 * (q + W) + k];
        if (c >= 1) g[k] += B[3 * (q - 1) + k];
        if (c + 1 < W) g[k] -= B[3 * (q + 1) + k];
      }
      const float* ray = rays + 3 * q;
      g_depths[m * hw + q] = g[0] * ray[0] + g[1] * ray[1] + g[2] * ray[2];
    }
  }
}

}  // namespace triags
