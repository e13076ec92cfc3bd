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

template <>
inline v16i cvt<v16i, v16f>(v16f x) {
  return __builtin_convertvector(x, v16i);
}
template <>
inline v16f cvt<v16f, v16i>(v16i x) {
  return __builtin_convertvector(x, v16f);
}

inline v16f splat(float x) { return v16f{} + x; }
inline v16i splati(int32_t x) { return v16i{} + x; }
inline v16f lanes() { return v16f{0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15}; }

inline v16f select(v16i m, v16f a, v16f b) { return m ? a : b; }
inline v16i select(v16i m, v16i a, v16i b) { return m ? a : b; }
inline v16f vmin(v16f a, v16f b) { return a < b ? a : b; }
inline v16f vmax(v16f a, v16f b) { return a > b ? a : b; }
inline v16f vabs(v16f a) { return a < 0.0f ? -a : a; }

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

inline float hsum(v16f a) {
  // Fixed pairwise order: the result does not depend on the vector width of the build.
  float s8[8], s4[4];
  for (int i = 0; i < 8; ++i) s8[i] = a[i] + a[i + 8];
  for (int i = 0; i < 4; ++i) s4[i] = s8[i] + s8[i + 4];
  return (s4[0] + s4[2]) + (s4[1] + s4[3]);
}

}  // namespace triags
