// The row-wise kernels in AVX2 + FMA: layer_norm (plain, affine, modulate), rms_norm, rope, gelu_tanh, silu, add.
//
// As in the avx512 kernels: norms go one row at a time and fully (statistics first, then the writes, so y may
// alias x). A row's sums run over 32 partial sums (four ymm, 32 floats per step), then one ymm for the
// remaining full 8-float steps and a masked tail, and a fixed tree at the end: the order depends only on c,
// never on the row range, and each partial sum adds at most c / 32 terms (96 at c = 3072). LayerNorm is
// two-pass (the mean, then the centred variance), then the optional affine w, b and modulate (1 + scale),
// shift, in that order. Elementwise kernels process 8 floats a step and the tail with masked loads and stores,
// the same function on every lane, so any split gives the same bytes.
#include <immintrin.h>

#include <array>
#include <cmath>
#include <cstdint>
#include <utility>

#include "kernels/avx2/rows.h"
#include "kernels/avx2/vector_math.h"

namespace wam::kernels::avx2 {
namespace {

// Lanes [0, n) all ones (n <= 8): the mask of maskload / maskstore.
inline __m256i tail_mask(int64_t n) {
  return _mm256_cmpgt_epi32(_mm256_set1_epi32(static_cast<int>(n)), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
}

// Sum over x[0, n) of f(v, lanes) for v a ymm of x; the tail's masked-off lanes load as 0 and f must map them to
// 0 (it gets the lane mask, all ones for full steps).
template <class F>
inline float row_sum(const float* x, int64_t n, F f) {
  const __m256i all = _mm256_set1_epi32(-1);
  __m256 s0 = _mm256_setzero_ps(), s1 = _mm256_setzero_ps(), s2 = _mm256_setzero_ps(), s3 = _mm256_setzero_ps();
  int64_t i = 0;
  for (; i + 32 <= n; i += 32) {
    s0 = _mm256_add_ps(s0, f(_mm256_loadu_ps(x + i), all));
    s1 = _mm256_add_ps(s1, f(_mm256_loadu_ps(x + i + 8), all));
    s2 = _mm256_add_ps(s2, f(_mm256_loadu_ps(x + i + 16), all));
    s3 = _mm256_add_ps(s3, f(_mm256_loadu_ps(x + i + 24), all));
  }
  __m256 t = _mm256_setzero_ps();
  for (; i + 8 <= n; i += 8) t = _mm256_add_ps(t, f(_mm256_loadu_ps(x + i), all));
  if (i < n) {
    const __m256i m = tail_mask(n - i);
    t = _mm256_add_ps(t, f(_mm256_maskload_ps(x + i, m), m));
  }
  return hsum_ps(_mm256_add_ps(_mm256_add_ps(s0, s1), _mm256_add_ps(_mm256_add_ps(s2, s3), t)));
}

// y = ((x - mean) inv) [* w] [+ b] [* (1 + scale)] [+ shift] for every flag set.
template <bool W, bool B, bool S, bool T>
void layer_norm_rows(const RowArgs& a) {
  const int64_t c = a.c;
  const __m256i all = _mm256_set1_epi32(-1);
  for (int64_t r = a.row_begin; r < a.row_end; ++r) {
    const float* x = a.x + r * c;
    float* y = a.y + r * c;
    const float mean = row_sum(x, c, [](__m256 v, __m256i) { return v; }) / float(c);
    const __m256 mv = _mm256_set1_ps(mean);
    const float var = row_sum(x, c, [mv](__m256 v, __m256i m) {
                        const __m256 d = _mm256_and_ps(_mm256_sub_ps(v, mv), _mm256_castsi256_ps(m));
                        return _mm256_mul_ps(d, d);
                      }) / float(c);
    const __m256 inv = _mm256_set1_ps(1.0f / std::sqrt(var + a.eps));
    const __m256 one = _mm256_set1_ps(1.0f);
    for (int64_t i = 0; i < c; i += 8) {
      const bool full = c - i >= 8;
      const __m256i m = full ? all : tail_mask(c - i);
      const auto load = [&](const float* p) { return full ? _mm256_loadu_ps(p) : _mm256_maskload_ps(p, m); };
      __m256 v = _mm256_mul_ps(_mm256_sub_ps(load(x + i), mv), inv);
      if constexpr (W && B) {
        v = _mm256_fmadd_ps(v, load(a.weight + i), load(a.bias + i));
      } else if constexpr (W) {
        v = _mm256_mul_ps(v, load(a.weight + i));
      } else if constexpr (B) {
        v = _mm256_add_ps(v, load(a.bias + i));
      }
      if constexpr (S && T) {
        v = _mm256_fmadd_ps(v, _mm256_add_ps(one, load(a.scale + i)), load(a.shift + i));
      } else if constexpr (S) {
        v = _mm256_mul_ps(v, _mm256_add_ps(one, load(a.scale + i)));
      } else if constexpr (T) {
        v = _mm256_add_ps(v, load(a.shift + i));
      }
      if (full)
        _mm256_storeu_ps(y + i, v);
      else
        _mm256_maskstore_ps(y + i, m, v);
    }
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
    const float ms = row_sum(x, c, [](__m256 v, __m256i) { return _mm256_mul_ps(v, v); }) / float(c);
    const __m256 inv = _mm256_set1_ps(1.0f / std::sqrt(ms + a.eps));
    for (int64_t i = 0; i < c; i += 8) {
      if (c - i >= 8) {
        __m256 v = _mm256_mul_ps(_mm256_loadu_ps(x + i), inv);
        if constexpr (W) v = _mm256_mul_ps(v, _mm256_loadu_ps(a.weight + i));
        _mm256_storeu_ps(y + i, v);
      } else {
        const __m256i m = tail_mask(c - i);
        __m256 v = _mm256_mul_ps(_mm256_maskload_ps(x + i, m), inv);
        if constexpr (W) v = _mm256_mul_ps(v, _mm256_maskload_ps(a.weight + i, m));
        _mm256_maskstore_ps(y + i, m, v);
      }
    }
  }
}

template <class F>
inline void elementwise(const float* x, float* y, int64_t count, F f) {
  int64_t i = 0;
  for (; i + 8 <= count; i += 8) _mm256_storeu_ps(y + i, f(_mm256_loadu_ps(x + i)));
  if (i < count) {
    const __m256i m = tail_mask(count - i);
    _mm256_maskstore_ps(y + i, m, f(_mm256_maskload_ps(x + i, m)));
  }
}

template <class F>
inline void elementwise(const float* a, const float* b, float* y, int64_t count, F f) {
  int64_t i = 0;
  for (; i + 8 <= count; i += 8) _mm256_storeu_ps(y + i, f(_mm256_loadu_ps(a + i), _mm256_loadu_ps(b + i)));
  if (i < count) {
    const __m256i m = tail_mask(count - i);
    _mm256_maskstore_ps(y + i, m, f(_mm256_maskload_ps(a + i, m), _mm256_maskload_ps(b + i, m)));
  }
}

}  // namespace

void layer_norm(const RowArgs& a) {
  kLayerNorms[(a.weight ? 8 : 0) | (a.bias ? 4 : 0) | (a.scale ? 2 : 0) | (a.shift ? 1 : 0)](a);
}

void rms_norm(const RowArgs& a) { a.weight ? rms_norm_rows<true>(a) : rms_norm_rows<false>(a); }

// Each head's pairs (2j, 2j + 1) = (re, im) -> (re cos_j - im sin_j, re sin_j + im cos_j): 4 pairs a ymm, with
// cos and sin duplicated to both lanes of their pair once per token and 4 pairs, then applied to every head:
// y = fmaddsub(x, cos, swap(x) sin), whose even lanes subtract and odd lanes add.
void rope(const RopeArgs& a) {
  const int64_t half = a.half, width = a.heads * 2 * half;
  for (int64_t t = a.row_begin; t < a.row_end; ++t) {
    const float* cs = a.cos + t * half;
    const float* sn = a.sin + t * half;
    for (int64_t j = 0; j < half; j += 4) {
      const int64_t pairs = half - j < 4 ? half - j : 4;
      const bool full = pairs == 4;
      const __m128i mc = _mm_cmpgt_epi32(_mm_set1_epi32(static_cast<int>(pairs)), _mm_setr_epi32(0, 1, 2, 3));
      const __m256i mx = tail_mask(2 * pairs);
      const __m128 c4 = full ? _mm_loadu_ps(cs + j) : _mm_maskload_ps(cs + j, mc);
      const __m128 s4 = full ? _mm_loadu_ps(sn + j) : _mm_maskload_ps(sn + j, mc);
      const __m256 c2 = _mm256_set_m128(_mm_unpackhi_ps(c4, c4), _mm_unpacklo_ps(c4, c4));
      const __m256 s2 = _mm256_set_m128(_mm_unpackhi_ps(s4, s4), _mm_unpacklo_ps(s4, s4));
      for (int64_t h = 0; h < a.heads; ++h) {
        const int64_t off = t * width + h * 2 * half + 2 * j;
        const __m256 x = full ? _mm256_loadu_ps(a.x + off) : _mm256_maskload_ps(a.x + off, mx);
        const __m256 y = _mm256_fmaddsub_ps(x, c2, _mm256_mul_ps(_mm256_permute_ps(x, 0xb1), s2));
        if (full)
          _mm256_storeu_ps(a.y + off, y);
        else
          _mm256_maskstore_ps(a.y + off, mx, y);
      }
    }
  }
}

void gelu_tanh(const float* x, float* y, int64_t count) { elementwise(x, y, count, [](__m256 v) { return gelu_tanh_ps(v); }); }

void silu(const float* x, float* y, int64_t count) { elementwise(x, y, count, [](__m256 v) { return silu_ps(v); }); }

void add(const float* a, const float* b, float* y, int64_t count) {
  elementwise(a, b, y, count, [](__m256 u, __m256 v) { return _mm256_add_ps(u, v); });
}

}  // namespace wam::kernels::avx2
