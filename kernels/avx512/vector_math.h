// Internal to the AVX-512 kernels (kernels/avx512/ and kernels/avx512bf16/, both compiled with at least the
// avx512 flags): lane masks, the vectorized exp, the two activations built on it and a horizontal sum, shared
// by the GEMM kernels and their epilogues (epilogue.h), the row kernels (rows.cpp) and attention's online
// softmax (attention.cpp).
//
// In an unnamed namespace, like epilogue.h: each including translation unit gets its own copy, compiled with
// its own ISA flags, so the linker never merges an avx512bf16 build of these functions into the avx512 one.
#pragma once

#include <immintrin.h>

#include <algorithm>
#include <cstdint>

namespace wam::kernels::avx512 {
namespace {

// The maskz forms with every lane set stand for the plain max/min/roundscale/scalef: GCC 12 raises a false
// -Wmaybe-uninitialized on the plain forms' _mm512_undefined_ps pass-through once they are inlined.
constexpr __mmask16 kAll = 0xffff;

// The first `count` lanes (count clamped to 0..16): the mask of a row's tail.
inline __mmask16 first_lanes(int64_t count) {
  return static_cast<__mmask16>((1u << std::clamp<int64_t>(count, 0, 16)) - 1u);
}

// exp(x) to ~1 ulp: x = n ln2 + r with |r| <= ln2/2 (Cody-Waite split of ln2), a degree-6 polynomial for
// exp(r) (Cephes expf) and a scalef by 2^n, which overflows to inf and underflows to 0 by itself. The clamps
// only keep +-inf out of the range reduction (inf - inf); max/min take their second operand when one input is
// NaN, so x is passed second and a NaN comes through.
inline __m512 exp_ps(__m512 x) {
  x = _mm512_maskz_max_ps(kAll, _mm512_set1_ps(-104.0f), x);
  x = _mm512_maskz_min_ps(kAll, _mm512_set1_ps(100.0f), x);
  const __m512 n = _mm512_maskz_roundscale_ps(kAll, _mm512_mul_ps(x, _mm512_set1_ps(1.44269504088896341f)),
                                              _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m512 r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693359375f), x);
  r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.12194440e-4f), r);
  __m512 p = _mm512_set1_ps(1.9875691500e-4f);
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.3981999507e-3f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(8.3334519073e-3f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(4.1665795894e-2f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(1.6666665459e-1f));
  p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(5.0000001201e-1f));
  p = _mm512_fmadd_ps(p, _mm512_mul_ps(r, r), _mm512_add_ps(r, _mm512_set1_ps(1.0f)));
  return _mm512_maskz_scalef_ps(kAll, p, n);
}

// Both activations are x * sigmoid(t(x)) = x / (1 + exp(-t)): silu has t = x, and gelu_tanh, since
// 1 + tanh(u) = 2 / (1 + exp(-2u)), has t = 2u = 2 sqrt(2/pi) (x + 0.044715 x^3). This form has no
// cancellation near 0 (unlike 1 - 2 / (exp(2u) + 1)), and the final multiply by x carries a NaN through.
inline __m512 silu_ps(__m512 x) {
  const __m512 e = exp_ps(_mm512_sub_ps(_mm512_setzero_ps(), x));
  return _mm512_div_ps(x, _mm512_add_ps(_mm512_set1_ps(1.0f), e));
}

inline __m512 gelu_tanh_ps(__m512 x) {
  constexpr float kC1 = -2.0f * 0.7978845608028654f;
  constexpr float kC3 = kC1 * 0.044715f;
  const __m512 t = _mm512_mul_ps(x, _mm512_fmadd_ps(_mm512_mul_ps(x, x), _mm512_set1_ps(kC3), _mm512_set1_ps(kC1)));
  return _mm512_div_ps(x, _mm512_add_ps(_mm512_set1_ps(1.0f), exp_ps(t)));
}

// Horizontal sum of the 16 lanes, in a fixed order (halves, then quarters, then pairs). The 256-bit halves come
// from the maskz extract for the same -Wmaybe-uninitialized reason (GCC 12's _mm512_castps512_ps256 and
// _mm512_reduce_add_ps raise it too).
inline float hsum_ps(__m512 v) {
  const __m256 h = _mm256_add_ps(_mm512_maskz_extractf32x8_ps(0xff, v, 0), _mm512_maskz_extractf32x8_ps(0xff, v, 1));
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(h), _mm256_extractf128_ps(h, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  return _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)));
}

}  // namespace
}  // namespace wam::kernels::avx512
