// f32_gemm_6x16__avx2: C[:, n_begin:n_end] = epilogue(A . W^T) on the packed F32 weight ([panel][k][16]).
//
// Tile: 6 rows x one 16-column panel (two ymm) = 12 ymm accumulators, plus the panel's 2 weight vectors and
// the broadcast A value: 15 of the 16 ymm registers (the classic 6x16 FMA3 shape). Per k step: 12 FMAs
// against 2 vector loads and 6 broadcasts.
//
// Loop nest and determinism as in the avx512 kernel: row blocks of at most kMc rows (all of M for the DiT's
// action tokens, so each panel is streamed once per call) -> panels of [n_begin, n_end) -> k chunks of kKc ->
// tiles of at most 6 rows (rows split evenly). A chunk of one panel (kKc x 64 B = 16 KiB) stays in L1 while
// every tile of the block passes over it, and the first tile prefetches the next chunk. Accumulators are
// parked in a stack buffer between chunks and reloaded exactly, so every output is the same FMA chain over
// k = 0..k-1 whatever the column range.
#include <immintrin.h>

#include <algorithm>
#include <array>
#include <cstdint>
#include <utility>

#include "kernels/avx2/f32_gemm.h"

namespace wam::kernels::avx2 {
namespace {

constexpr int kMr = 6;         // rows per tile
constexpr int64_t kKc = 256;   // k steps per chunk: 256 x 64 B = 16 KiB of weights
constexpr int64_t kMc = 120;   // rows per row block at most (parked: kMc x 16 floats = 7.5 KiB)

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

// Where a tile's accumulators go once its last k chunk is done.
struct Out {
  const GemmArgs* args;
  int64_t row, col;  // the tile's first row and column in C
};

// Adds the bias, applies the epilogue and stores MR x 16 accumulators (acc[r][h]: columns 8h..8h+7) to C,
// columns below n_end only.
template <int MR>
inline void store_tile(const Out& out, __m256 (&acc)[MR][2]) {
  const GemmArgs& g = *out.args;
  const int64_t cols = std::min<int64_t>(16, g.n_end - out.col);
  const bool full = cols == 16;
  const __m256i iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  __m256i mask[2];
  for (int h = 0; h < 2; ++h)
    mask[h] = _mm256_cmpgt_epi32(_mm256_set1_epi32(static_cast<int>(cols - 8 * h)), iota);
  const auto load = [&](const float* p, int h) { return full ? _mm256_loadu_ps(p) : _mm256_maskload_ps(p, mask[h]); };
  if (g.epilogue != Epilogue::none && g.bias) {
    for (int h = 0; h < 2; ++h) {
      const __m256 b = load(g.bias + out.col + 8 * h, h);
      for (int r = 0; r < MR; ++r) acc[r][h] = _mm256_add_ps(acc[r][h], b);
    }
  }
  switch (g.epilogue) {
    case Epilogue::none:
    case Epilogue::bias: break;
    case Epilogue::gelu_tanh:
      for (int r = 0; r < MR; ++r)
        for (int h = 0; h < 2; ++h) acc[r][h] = gelu_tanh_ps(acc[r][h]);
      break;
    case Epilogue::silu:
      for (int r = 0; r < MR; ++r)
        for (int h = 0; h < 2; ++h) acc[r][h] = silu_ps(acc[r][h]);
      break;
    case Epilogue::gated_residual:
      for (int h = 0; h < 2; ++h) {
        const __m256 gate = load(g.gate + out.col + 8 * h, h);
        for (int r = 0; r < MR; ++r) {
          const float* res = g.residual + (out.row + r) * g.ldc + out.col + 8 * h;
          acc[r][h] = _mm256_fmadd_ps(gate, acc[r][h], load(res, h));
        }
      }
      break;
  }
  for (int r = 0; r < MR; ++r) {
    float* c = g.c + (out.row + r) * g.ldc + out.col;
    for (int h = 0; h < 2; ++h) {
      if (full)
        _mm256_storeu_ps(c + 8 * h, acc[r][h]);
      else
        _mm256_maskstore_ps(c + 8 * h, mask[h], acc[r][h]);
    }
  }
}

// One k chunk of one tile: MR rows of A (from a, row stride lda, k steps [0, kc)) times one panel w. Starts
// from zero (first) or from the accumulators parked in park ([MR][16]); parks them again unless out is given,
// in which case the tile is finished and stored. With PF, prefetches one line of pf per k step.
template <int MR, bool PF>
void tile(const float* a, int64_t lda, const float* w, int64_t kc, float* park, bool first, const Out* out,
          const float* pf) {
  __m256 acc[MR][2];
  for (int r = 0; r < MR; ++r)
    for (int h = 0; h < 2; ++h) acc[r][h] = _mm256_setzero_ps();
  if (!first)
    for (int r = 0; r < MR; ++r)
      for (int h = 0; h < 2; ++h) acc[r][h] = _mm256_load_ps(park + r * 16 + 8 * h);
  const float* ar[MR];
  for (int r = 0; r < MR; ++r) ar[r] = a + r * lda;
#pragma GCC unroll 4
  for (int64_t kk = 0; kk < kc; ++kk) {
    if constexpr (PF) _mm_prefetch(reinterpret_cast<const char*>(pf + kk * 16), _MM_HINT_T0);
    const __m256 b0 = _mm256_loadu_ps(w + kk * 16);
    const __m256 b1 = _mm256_loadu_ps(w + kk * 16 + 8);
    for (int r = 0; r < MR; ++r) {
      const __m256 av = _mm256_set1_ps(ar[r][kk]);
      acc[r][0] = _mm256_fmadd_ps(av, b0, acc[r][0]);
      acc[r][1] = _mm256_fmadd_ps(av, b1, acc[r][1]);
    }
  }
  if (out) {
    store_tile<MR>(*out, acc);
  } else {
    for (int r = 0; r < MR; ++r)
      for (int h = 0; h < 2; ++h) _mm256_store_ps(park + r * 16 + 8 * h, acc[r][h]);
  }
}

using TileFn = void (*)(const float*, int64_t, const float*, int64_t, float*, bool, const Out*, const float*);

template <bool PF, int... R>
constexpr auto row_table(std::integer_sequence<int, R...>) {
  return std::array<TileFn, sizeof...(R)>{&tile<R + 1, PF>...};
}

// kTiles[pf][mr - 1]
const std::array<std::array<TileFn, kMr>, 2> kTiles = {
    row_table<false>(std::make_integer_sequence<int, kMr>{}),
    row_table<true>(std::make_integer_sequence<int, kMr>{}),
};

}  // namespace

void f32_gemm_6x16(const GemmArgs& g) {
  if (g.m <= 0 || g.n_end <= g.n_begin) return;
  const float* w = static_cast<const float*>(g.w);
  const int64_t wps = g.k * kPanel;
  const int64_t chunks = std::max<int64_t>(1, (g.k + kKc - 1) / kKc);
  alignas(32) float park[kMc * 16];
  // Rows are split evenly (blocks of at most kMc, tiles of at most kMr): M = 32 runs 6 + 6 + 5 + 5 + 5 + 5
  // rather than 5 x 6 + 2, whose 2-row tile would have too few accumulator chains to hide the FMA latency.
  const int64_t blocks = (g.m + kMc - 1) / kMc;
  for (int64_t bi = 0; bi < blocks; ++bi) {
    const int64_t m0 = bi * g.m / blocks, mb = (bi + 1) * g.m / blocks - m0;
    const int64_t tiles = (mb + kMr - 1) / kMr;
    for (int64_t n0 = g.n_begin; n0 < g.n_end; n0 += kPanel) {
      const float* wp = w + (n0 / kPanel) * wps;
      for (int64_t ci = 0; ci < chunks; ++ci) {
        const int64_t k0 = ci * kKc, kc = std::min(kKc, g.k - k0);
        const bool first = ci == 0, last = ci + 1 == chunks;
        // The chunk after this one in the loop order (the next panel's weights follow this panel's).
        const float* pf = !last || n0 + kPanel < g.n_end ? wp + (k0 + kc) * kPanel : nullptr;
        for (int64_t ti = 0; ti < tiles; ++ti) {
          const int64_t r0 = ti * mb / tiles;
          const int mr = static_cast<int>((ti + 1) * mb / tiles - r0);
          const Out out{&g, m0 + r0, n0};
          kTiles[pf && r0 == 0][mr - 1](g.a + (m0 + r0) * g.lda + k0, g.lda, wp + k0 * kPanel, kc, park + r0 * 16,
                                        first, last ? &out : nullptr, pf);
        }
      }
    }
  }
}

}  // namespace wam::kernels::avx2
