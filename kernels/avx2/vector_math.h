// Internal to kernels/avx2/: the vectorized exp, the two activations built on it and a horizontal sum, shared by
// the GEMM epilogues (epilogue.h), the row kernels (rows.cpp) and attention's online softmax (attention.cpp).
//
// In an unnamed namespace, like epilogue.h: each including translation unit keeps its own copy, built with its
// own flags.
#pragma once

#include <immintrin.h>

namespace wam::kernels::avx2 {
namespace {

// exp(x) to ~1 ulp: x = n ln2 + r, |r| <= ln2/2 (Cody-Waite), Cephes' degree-6 polynomial, and 2^n built in
// the exponent field. x is first clamped to [-87.3, 88.3], where 2^n stays a normal float, and above 88.3 the
// result is inf (so silu(-inf) = -inf / inf is NaN, as in the reference); max/min return their second operand
// when one input is NaN, so x goes second and a NaN comes through.
inline __m256 exp_ps(__m256 x) {
  const __m256 overflow = _mm256_cmp_ps(x, _mm256_set1_ps(88.3f), _CMP_GT_OQ);
  x = _mm256_max_ps(_mm256_set1_ps(-87.3f), x);
  x = _mm256_min_ps(_mm256_set1_ps(88.3f), x);
  const __m256 n = _mm256_round_ps(_mm256_mul_ps(x, _mm256_set1_ps(1.44269504088896341f)),
                                   _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693359375f), x);
  r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.12194440e-4f), r);
  __m256 p = _mm256_set1_ps(1.9875691500e-4f);
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.3981999507e-3f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(8.3334519073e-3f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(4.1665795894e-2f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.6666665459e-1f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(5.0000001201e-1f));
  p = _mm256_fmadd_ps(p, _mm256_mul_ps(r, r), _mm256_add_ps(r, _mm256_set1_ps(1.0f)));
  const __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
  return _mm256_blendv_ps(_mm256_mul_ps(p, _mm256_castsi256_ps(e)), _mm256_set1_ps(__builtin_inff()), overflow);
}

// x * sigmoid(t) = x / (1 + exp(-t)): silu has t = x; gelu_tanh, as 1 + tanh(u) = 2 / (1 + exp(-2u)), has
// t = 2 sqrt(2/pi) (x + 0.044715 x^3). No cancellation near 0 (unlike 1 - 2 / (exp(2u) + 1)), and the
// division of x carries a NaN through.
inline __m256 silu_ps(__m256 x) {
  const __m256 e = exp_ps(_mm256_sub_ps(_mm256_setzero_ps(), x));
  return _mm256_div_ps(x, _mm256_add_ps(_mm256_set1_ps(1.0f), e));
}

inline __m256 gelu_tanh_ps(__m256 x) {
  constexpr float kC1 = -2.0f * 0.7978845608028654f;
  constexpr float kC3 = kC1 * 0.044715f;
  const __m256 t = _mm256_mul_ps(x, _mm256_fmadd_ps(_mm256_mul_ps(x, x), _mm256_set1_ps(kC3), _mm256_set1_ps(kC1)));
  return _mm256_div_ps(x, _mm256_add_ps(_mm256_set1_ps(1.0f), exp_ps(t)));
}

// Horizontal sum of the 8 lanes, in a fixed order (halves, then pairs).
inline float hsum_ps(__m256 v) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  return _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)));
}

}  // namespace
}  // namespace wam::kernels::avx2
