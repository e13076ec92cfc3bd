// 16-lane float/int vectors (one tile row) through GCC vector extensions: the compiler maps
// them to AVX-512, 2x AVX2 or 4x SSE, whatever the build targets.
#pragma once

#include <cstdint>

#include "../gaussian_math.h"

#if defined(__AVX512F__)
#include <immintrin.h>
#endif

namespace triags {

typedef float v16f __attribute__((vector_size(64)));
typedef int32_t v16i __attribute__((vector_size(64)));
// Half a row: the loops take it where a Gaussian's row reaches only 8 of the 16 pixels.
typedef float v8f __attribute__((vector_size(32)));
typedef int32_t v8i __attribute__((vector_size(32)));
// Eight doubles (TGGC's per-neighbour arithmetic) and their 64-bit masks.
typedef double v8d __attribute__((vector_size(64)));
typedef int64_t v8l __attribute__((vector_size(64)));

template <>
inline v16i cvt<v16i, v16f>(v16f x) {
  return __builtin_convertvector(x, v16i);
}
template <>
inline v16f cvt<v16f, v16i>(v16i x) {
  return __builtin_convertvector(x, v16f);
}
template <>
inline v8i cvt<v8i, v8f>(v8f x) {
  return __builtin_convertvector(x, v8i);
}
template <>
inline v8f cvt<v8f, v8i>(v8i x) {
  return __builtin_convertvector(x, v8f);
}

// Unaligned lane loads and stores of L consecutive floats / ints (a row or half a row of the
// per-row state arrays).
template <class V, class T>
inline V load(const T* p) {
  V x;
  __builtin_memcpy(&x, p, sizeof(V));
  return x;
}
template <class V, class T>
inline void store(T* p, V x) {
  __builtin_memcpy(p, &x, sizeof(V));
}

inline v16f splat(float x) { return v16f{} + x; }
inline v16i splati(int32_t x) { return v16i{} + x; }
inline v16f lanes() { return v16f{0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15}; }

inline v16f select(v16i m, v16f a, v16f b) { return m ? a : b; }
inline v16i select(v16i m, v16i a, v16i b) { return m ? a : b; }
inline v16f vmin(v16f a, v16f b) { return a < b ? a : b; }
inline v16f vmax(v16f a, v16f b) { return a > b ? a : b; }
inline v16f vabs(v16f a) { return a < 0.0f ? -a : a; }
inline v8f select(v8i m, v8f a, v8f b) { return m ? a : b; }
inline v8i select(v8i m, v8i a, v8i b) { return m ? a : b; }
inline v8f vmin(v8f a, v8f b) { return a < b ? a : b; }
inline v8f vmax(v8f a, v8f b) { return a > b ? a : b; }
inline v8f vabs(v8f a) { return a < 0.0f ? -a : a; }
inline v8d select(v8l m, v8d a, v8d b) { return m ? a : b; }
inline v8l select(v8l m, v8l a, v8l b) { return m ? a : b; }
inline v8d vabs(v8d a) { return a < 0.0 ? -a : a; }
inline v8f vrcp(v8f x) {  // as the 16-lane one, lane for lane
#if defined(__AVX512F__) && defined(__AVX512VL__)
  __m256 xv, r;
  __builtin_memcpy(&xv, &x, sizeof(xv));
  r = _mm256_rcp14_ps(xv);
  v8f e;
  __builtin_memcpy(&e, &r, sizeof(e));
  return e * (2.0f - x * e);
#else
  return 1.0f / x;
#endif
}

// 1/x to ~1 ulp: the hardware estimate refined by one Newton step (vdivps is slow).
inline v16f vrcp(v16f x) {
#if defined(__AVX512F__)
  __m512 xv, r;
  __builtin_memcpy(&xv, &x, sizeof(xv));
  r = _mm512_rcp14_ps(xv);
  v16f e;
  __builtin_memcpy(&e, &r, sizeof(e));
  return e * (2.0f - x * e);
#else
  return 1.0f / x;
#endif
}

// Lane-wise floor, ceil and sqrt (the AVX-512 instructions where there are; each is correctly
// rounded, so a lane equals the scalar result).
template <>
inline v16f floor_<v16f>(v16f x) {
#if defined(__AVX512F__)
  __m512 xv;
  __builtin_memcpy(&xv, &x, sizeof(xv));
  xv = _mm512_roundscale_ps(xv, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
  __builtin_memcpy(&x, &xv, sizeof(xv));
#else
  for (int i = 0; i < 16; ++i) x[i] = __builtin_floorf(x[i]);
#endif
  return x;
}
template <>
inline v16f ceil_<v16f>(v16f x) {
#if defined(__AVX512F__)
  __m512 xv;
  __builtin_memcpy(&xv, &x, sizeof(xv));
  xv = _mm512_roundscale_ps(xv, _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC);
  __builtin_memcpy(&x, &xv, sizeof(xv));
#else
  for (int i = 0; i < 16; ++i) x[i] = __builtin_ceilf(x[i]);
#endif
  return x;
}
template <>
inline v8d floor_<v8d>(v8d x) {
#if defined(__AVX512F__)
  __m512d xv;
  __builtin_memcpy(&xv, &x, sizeof(xv));
  xv = _mm512_roundscale_pd(xv, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
  __builtin_memcpy(&x, &xv, sizeof(xv));
#else
  for (int i = 0; i < 8; ++i) x[i] = __builtin_floor(x[i]);
#endif
  return x;
}
template <>
inline v8d sqrt_<v8d>(v8d x) {
#if defined(__AVX512F__)
  __m512d xv;
  __builtin_memcpy(&xv, &x, sizeof(xv));
  xv = _mm512_sqrt_pd(xv);
  __builtin_memcpy(&x, &xv, sizeof(xv));
#else
  for (int i = 0; i < 8; ++i) x[i] = __builtin_sqrt(x[i]);
#endif
  return x;
}
template <>
inline v16f sqrt_<v16f>(v16f x) {
#if defined(__AVX512F__)
  __m512 xv;
  __builtin_memcpy(&xv, &x, sizeof(xv));
  xv = _mm512_sqrt_ps(xv);
  __builtin_memcpy(&x, &xv, sizeof(xv));
#else
  for (int i = 0; i < 16; ++i) x[i] = __builtin_sqrtf(x[i]);
#endif
  return x;
}

// base[idx[i]] where mask[i] is set, 0 elsewhere (an unset lane's index is never read).
inline v16f gather(const float* base, v16i idx, v16i mask) {
#if defined(__AVX512F__)
  __m512i iv, mv;
  __builtin_memcpy(&iv, &idx, sizeof(iv));
  __builtin_memcpy(&mv, &mask, sizeof(mv));
  const __m512 r = _mm512_mask_i32gather_ps(_mm512_setzero_ps(),
                                            _mm512_test_epi32_mask(mv, mv), iv, base, 4);
  v16f e;
  __builtin_memcpy(&e, &r, sizeof(e));
  return e;
#else
  v16f r;
  for (int i = 0; i < 16; ++i) r[i] = mask[i] ? base[idx[i]] : 0.0f;
  return r;
#endif
}

// The int32 form of gather.
inline v16i gather(const int32_t* base, v16i idx, v16i mask) {
#if defined(__AVX512F__)
  __m512i iv, mv;
  __builtin_memcpy(&iv, &idx, sizeof(iv));
  __builtin_memcpy(&mv, &mask, sizeof(mv));
  const __m512i r = _mm512_mask_i32gather_epi32(_mm512_setzero_si512(),
                                                _mm512_test_epi32_mask(mv, mv), iv, base, 4);
  v16i e;
  __builtin_memcpy(&e, &r, sizeof(e));
  return e;
#else
  v16i r;
  for (int i = 0; i < 16; ++i) r[i] = mask[i] ? base[idx[i]] : 0;
  return r;
#endif
}

inline bool any(v16i m) {
#if defined(__AVX512F__)
  __m512i x;
  __builtin_memcpy(&x, &m, sizeof(x));
  return _mm512_test_epi32_mask(x, x) != 0;
#else
  int32_t r = 0;
  for (int i = 0; i < 16; ++i) r |= m[i];
  return r != 0;
#endif
}

inline int count(v16i m) {
  int n = 0;
  for (int i = 0; i < 16; ++i) n += m[i] != 0;
  return n;
}

inline bool any(v8i m) {
  int32_t r = 0;
  for (int i = 0; i < 8; ++i) r |= m[i];
  return r != 0;
}

inline int count(v8i m) {
  int n = 0;
  for (int i = 0; i < 8; ++i) n += m[i] != 0;
  return n;
}

// r[i] = sum of the lanes of a[i], for 16 vectors at once (a transpose-and-add tree: 15
// shuffle pairs instead of 16 horizontal sums).
inline v16f hsum16(const v16f* a) {
  typedef int32_t m16 __attribute__((vector_size(64)));
  const m16 lo8 = {0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23};
  const m16 hi8 = {8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31};
  const m16 lo4 = {0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27};
  const m16 hi4 = {4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31};
  const m16 lo2 = {0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29};
  const m16 hi2 = {2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31};
  const m16 lo1 = {0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30};
  const m16 hi1 = {1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31};
  v16f b[8], c[4], d[2];
  for (int j = 0; j < 8; ++j)
    b[j] = __builtin_shuffle(a[j], a[j + 8], lo8) + __builtin_shuffle(a[j], a[j + 8], hi8);
  for (int j = 0; j < 4; ++j)
    c[j] = __builtin_shuffle(b[j], b[j + 4], lo4) + __builtin_shuffle(b[j], b[j + 4], hi4);
  for (int j = 0; j < 2; ++j)
    d[j] = __builtin_shuffle(c[j], c[j + 2], lo2) + __builtin_shuffle(c[j], c[j + 2], hi2);
  return __builtin_shuffle(d[0], d[1], lo1) + __builtin_shuffle(d[0], d[1], hi1);
}

inline float hsum(v16f a) {
  // Fixed pairwise order: the result does not depend on the vector width of the build.
  float s8[8], s4[4];
  for (int i = 0; i < 8; ++i) s8[i] = a[i] + a[i + 8];
  for (int i = 0; i < 4; ++i) s4[i] = s8[i] + s8[i + 4];
  return (s4[0] + s4[2]) + (s4[1] + s4[3]);
}

}  // namespace triags
