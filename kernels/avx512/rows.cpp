// The row-wise kernels in AVX-512: layer_norm (plain, affine, modulate), rms_norm, rope, gelu_tanh, silu, add.
//
// Norms go one row at a time and fully (statistics first, then the writes, so y may alias x). A row's sums run
// over 64 partial sums (four zmm, 64 floats per step), then one zmm for the remaining full 16-float steps and
// a masked tail, and a fixed tree at the end: the order depends only on c, never on the row range, and each
// partial sum adds at most c / 64 terms (48 at c = 3072), well inside the fp32 tolerance. LayerNorm is
// two-pass (the mean, then the centred variance), then the optional affine w, b and the optional modulate
// (1 + scale), shift, in that order, as in the portable kernel. Elementwise kernels process 16 floats a step
// and the tail with masked loads and stores, the same function on every lane, so any split gives the same bytes.
#include <immintrin.h>

#include <array>
#include <cmath>
#include <cstdint>
#include <type_traits>
#include <utility>

#include "kernels/avx512/rows.h"
#include "kernels/avx512/vector_math.h"

namespace wam::kernels::avx512 {
namespace {

// Sum over x[0, n) of f(v) for v a zmm of x (masked-off tail lanes must map to 0: f gets the lane mask).
template <class F>
inline float row_sum(const float* x, int64_t n, F f) {
  __m512 s0 = _mm512_setzero_ps(), s1 = _mm512_setzero_ps(), s2 = _mm512_setzero_ps(), s3 = _mm512_setzero_ps();
  int64_t i = 0;
  for (; i + 64 <= n; i += 64) {
    s0 = _mm512_add_ps(s0, f(_mm512_loadu_ps(x + i), kAll));
    s1 = _mm512_add_ps(s1, f(_mm512_loadu_ps(x + i + 16), kAll));
    s2 = _mm512_add_ps(s2, f(_mm512_loadu_ps(x + i + 32), kAll));
    s3 = _mm512_add_ps(s3, f(_mm512_loadu_ps(x + i + 48), kAll));
  }
  __m512 t = _mm512_setzero_ps();
  for (; i + 16 <= n; i += 16) t = _mm512_add_ps(t, f(_mm512_loadu_ps(x + i), kAll));
  if (i < n) {
    const __mmask16 m = first_lanes(n - i);
    t = _mm512_add_ps(t, f(_mm512_maskz_loadu_ps(m, x + i), m));
  }
  return hsum_ps(_mm512_add_ps(_mm512_add_ps(s0, s1), _mm512_add_ps(_mm512_add_ps(s2, s3), t)));
}

// y = ((x - mean) inv) [* w] [+ b] [* (1 + scale)] [+ shift] for every flag set.
template <bool W, bool B, bool S, bool T>
void layer_norm_rows(const RowArgs& a) {
  const int64_t c = a.c;
  for (int64_t r = a.row_begin; r < a.row_end; ++r) {
    const float* x = a.x + r * c;
    float* y = a.y + r * c;
    const float mean = row_sum(x, c, [](__m512 v, __mmask16) { return v; }) / float(c);
    const __m512 mv = _mm512_set1_ps(mean);
    const float var = row_sum(x, c, [mv](__m512 v, __mmask16 m) {
                        const __m512 d = _mm512_maskz_sub_ps(m, v, mv);
                        return _mm512_mul_ps(d, d);
                      }) / float(c);
    const __m512 inv = _mm512_set1_ps(1.0f / std::sqrt(var + a.eps));
    const __m512 one = _mm512_set1_ps(1.0f);
    // One step of 16 (Tail: the last c % 16, masked); W, B, S, T as the flags say.
    const auto step = [&](int64_t i, auto tail) {
      constexpr bool kTail = decltype(tail)::value;
      const __mmask16 m = kTail ? first_lanes(c - i) : kAll;
      const auto load = [&](const float* p) { return kTail ? _mm512_maskz_loadu_ps(m, p) : _mm512_loadu_ps(p); };
      __m512 v = _mm512_mul_ps(_mm512_sub_ps(load(x + i), mv), inv);
      if constexpr (W && B) {
        v = _mm512_fmadd_ps(v, load(a.weight + i), load(a.bias + i));
      } else if constexpr (W) {
        v = _mm512_mul_ps(v, load(a.weight + i));
      } else if constexpr (B) {
        v = _mm512_add_ps(v, load(a.bias + i));
      }
      if constexpr (S && T) {
        v = _mm512_fmadd_ps(v, _mm512_add_ps(one, load(a.scale + i)), load(a.shift + i));
      } else if constexpr (S) {
        v = _mm512_mul_ps(v, _mm512_add_ps(one, load(a.scale + i)));
      } else if constexpr (T) {
        v = _mm512_add_ps(v, load(a.shift + i));
      }
      if constexpr (kTail)
        _mm512_mask_storeu_ps(y + i, m, v);
      else
        _mm512_storeu_ps(y + i, v);
    };
    int64_t i = 0;
    for (; i + 16 <= c; i += 16) step(i, std::false_type{});
    if (i < c) step(i, std::true_type{});
  }
}

using RowFn = void (*)(const RowArgs&);

template <size_t... I>
constexpr std::array<RowFn, 16> layer_norm_table(std::index_sequence<I...>) {
  return {&layer_norm_rows<(I & 8) != 0, (I & 4) != 0, (I & 2) != 0, (I & 1) != 0>...};
}
constexpr std::array<RowFn, 16> kLayerNorms = layer_norm_table(std::make_index_sequence<16>{});

template <bool W>
void rms_norm_rows(const RowArgs& a) {
  const int64_t c = a.c;
  for (int64_t r = a.row_begin; r < a.row_end; ++r) {
    const float* x = a.x + r * c;
    float* y = a.y + r * c;
    const float ms = row_sum(x, c, [](__m512 v, __mmask16) { return _mm512_mul_ps(v, v); }) / float(c);
    const __m512 inv = _mm512_set1_ps(1.0f / std::sqrt(ms + a.eps));
    int64_t i = 0;
    for (; i + 16 <= c; i += 16) {
      __m512 v = _mm512_mul_ps(_mm512_loadu_ps(x + i), inv);
      if constexpr (W) v = _mm512_mul_ps(v, _mm512_loadu_ps(a.weight + i));
      _mm512_storeu_ps(y + i, v);
    }
    if (i < c) {
      const __mmask16 m = first_lanes(c - i);
      __m512 v = _mm512_mul_ps(_mm512_maskz_loadu_ps(m, x + i), inv);
      if constexpr (W) v = _mm512_mul_ps(v, _mm512_maskz_loadu_ps(m, a.weight + i));
      _mm512_mask_storeu_ps(y + i, m, v);
    }
  }
}

template <class F>
inline void elementwise(const float* x, float* y, int64_t count, F f) {
  int64_t i = 0;
  for (; i + 16 <= count; i += 16) _mm512_storeu_ps(y + i, f(_mm512_loadu_ps(x + i)));
  if (i < count) {
    const __mmask16 m = first_lanes(count - i);
    _mm512_mask_storeu_ps(y + i, m, f(_mm512_maskz_loadu_ps(m, x + i)));
  }
}

template <class F>
inline void elementwise(const float* a, const float* b, float* y, int64_t count, F f) {
  int64_t i = 0;
  for (; i + 16 <= count; i += 16) _mm512_storeu_ps(y + i, f(_mm512_loadu_ps(a + i), _mm512_loadu_ps(b + i)));
  if (i < count) {
    const __mmask16 m = first_lanes(count - i);
    _mm512_mask_storeu_ps(y + i, m, f(_mm512_maskz_loadu_ps(m, a + i), _mm512_maskz_loadu_ps(m, b + i)));
  }
}

}  // namespace

void layer_norm(const RowArgs& a) {
  kLayerNorms[(a.weight ? 8 : 0) | (a.bias ? 4 : 0) | (a.scale ? 2 : 0) | (a.shift ? 1 : 0)](a);
}

void rms_norm(const RowArgs& a) { a.weight ? rms_norm_rows<true>(a) : rms_norm_rows<false>(a); }

// Each head's pairs (2j, 2j + 1) = (re, im) -> (re cos_j - im sin_j, re sin_j + im cos_j): 8 pairs a zmm, with
// cos and sin duplicated to both lanes of their pair once per token and 8 pairs, then applied to every head:
// y = fmaddsub(x, cos, swap(x) sin), whose even lanes subtract and odd lanes add.
void rope(const RopeArgs& a) {
  const int64_t half = a.half, width = a.heads * 2 * half;
  const __m512i dup = _mm512_setr_epi32(0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7);
  for (int64_t t = a.row_begin; t < a.row_end; ++t) {
    const float* cs = a.cos + t * half;
    const float* sn = a.sin + t * half;
    for (int64_t j = 0; j < half; j += 8) {
      const int64_t pairs = half - j < 8 ? half - j : 8;
      const bool full = pairs == 8;
      const __mmask16 mc = first_lanes(pairs), mx = first_lanes(2 * pairs);
      const __m512 c2 = _mm512_maskz_permutexvar_ps(kAll, dup, _mm512_maskz_loadu_ps(mc, cs + j));
      const __m512 s2 = _mm512_maskz_permutexvar_ps(kAll, dup, _mm512_maskz_loadu_ps(mc, sn + j));
      for (int64_t h = 0; h < a.heads; ++h) {
        const int64_t off = t * width + h * 2 * half + 2 * j;
        const __m512 x = full ? _mm512_loadu_ps(a.x + off) : _mm512_maskz_loadu_ps(mx, a.x + off);
        const __m512 y = _mm512_fmaddsub_ps(x, c2, _mm512_mul_ps(_mm512_maskz_permute_ps(kAll, x, 0xb1), s2));
        if (full)
          _mm512_storeu_ps(a.y + off, y);
        else
          _mm512_mask_storeu_ps(a.y + off, mx, y);
      }
    }
  }
}

void gelu_tanh(const float* x, float* y, int64_t count) { elementwise(x, y, count, [](__m512 v) { return gelu_tanh_ps(v); }); }

void silu(const float* x, float* y, int64_t count) { elementwise(x, y, count, [](__m512 v) { return silu_ps(v); }); }

void add(const float* a, const float* b, float* y, int64_t count) {
  elementwise(a, b, y, count, [](__m512 u, __m512 v) { return _mm512_add_ps(u, v); });
}

}  // namespace wam::kernels::avx512
