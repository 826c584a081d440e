// Internal to the bf16-weight kernels that take bf16 dot products (kernels/avx512bf16/, kernels/amx/, both
// compiled with at least the avx512bf16 flags): A rounded to bf16 pairs once per row block, into a_block.h's
// per-thread buffer of [rows][stride] 32-bit pairs, (A[r][2j], A[r][2j+1]) with the even k in the low half as
// in the packed weight, zero from k on: an odd k's last pair is (a, 0) against the packing's (w, 0), and a
// row's tail up to the stride multiplies only zeros.
//
// In an unnamed namespace, as kernels/avx512/epilogue.h: each including translation unit keeps its own copy,
// compiled with its own ISA flags.
#pragma once

#include <immintrin.h>

#include <cstdint>

#include "kernels/avx512/vector_math.h"

namespace wam::kernels::avx512bf16 {
namespace {

// rows rows of A (row stride lda, k columns) into out (row stride `stride` pairs, a multiple of 16), rounded
// to nearest even by vcvtne2ps2bf16 (NaN stays NaN).
inline void round_rows(const float* a, int64_t lda, int64_t rows, int64_t k, int64_t stride, uint32_t* out) {
  using avx512::first_lanes;
  for (int64_t r = 0; r < rows; ++r) {
    const float* src = a + r * lda;
    uint32_t* dst = out + r * stride;
    for (int64_t j = 0; j < stride; j += 16) {
      const int64_t k0 = 2 * j;
      const __m512 lo = _mm512_maskz_loadu_ps(first_lanes(k - k0), src + k0);
      const __m512 hi = _mm512_maskz_loadu_ps(first_lanes(k - k0 - 16), src + k0 + 16);
      _mm512_storeu_si512(dst + j, (__m512i)_mm512_cvtne2ps_pbh(hi, lo));  // bf16 0..15 from lo, 16..31 from hi
    }
  }
}

}  // namespace
}  // namespace wam::kernels::avx512bf16
