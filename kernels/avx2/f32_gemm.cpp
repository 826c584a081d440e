// f32_gemm_6x16__avx2: C[:, n_begin:n_end] = epilogue(A . W^T) on the packed F32 weight ([panel][k][16]).
//
// Tile: 6 rows x one 16-column panel (two ymm) = 12 ymm accumulators, plus the panel's 2 weight vectors and
// the broadcast A value: 15 of the 16 ymm registers (the classic 6x16 FMA3 shape). Per k step: 12 FMAs
// against 2 vector loads and 6 broadcasts.
//
// Loop nest and determinism as in the avx512 kernel: row blocks of at most kMc rows (all of M for the DiT's
// action tokens, so each panel is streamed once per call) -> panels of [n_begin, n_end) -> k chunks of kKc ->
// tiles of at most 6 rows (rows split evenly). A chunk of one panel (kKc x 64 B = 16 KiB) stays in L1 while
// every tile of the block passes over it, and the tiles prefetch the next chunk in equal shares. Accumulators are
// parked in a stack buffer between chunks and reloaded exactly, so every output is the same FMA chain over
// k = 0..k-1 whatever the column range.
#include <immintrin.h>

#include <algorithm>
#include <array>
#include <cstdint>
#include <utility>

#include "kernels/a_block.h"
#include "kernels/avx2/epilogue.h"
#include "kernels/avx2/f32_gemm.h"

namespace wam::kernels::avx2 {
namespace {

constexpr int kMr = 6;         // rows per tile
constexpr int64_t kKc = 256;   // k steps per chunk: 256 x 64 B = 16 KiB of weights
constexpr int64_t kMc = 120;   // rows per row block at most (parked: kMc x 16 floats = 7.5 KiB)

// One k chunk of one tile: MR rows of A (from a, row stride lda, k steps [0, kc)) times one panel w. Starts
// from zero (first) or from the accumulators parked in park ([MR][16]); parks them again unless out is given,
// in which case the tile is finished and stored. With PF, prefetches pf + pf_step kk bytes per k step.
template <int MR, bool PF>
void tile(const float* a, int64_t lda, const float* w, int64_t kc, float* park, bool first, const Out* out,
          const char* pf, int64_t pf_step) {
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
    if constexpr (PF) _mm_prefetch(pf + kk * pf_step, _MM_HINT_T0);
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

using TileFn = void (*)(const float*, int64_t, const float*, int64_t, float*, bool, const Out*, const char*,
                        int64_t);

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
  // Blocks of at most kMc rows in whole tiles (a_block.h); within a block rows are split evenly over tiles of at
  // most kMr: M = 32 runs 6 + 6 + 5 + 5 + 5 + 5 rather than 5 x 6 + 2, whose 2-row tile would have too few accumulator chains to hide the FMA latency.
  const RowBlocks blocks(g.m, kMc, kMr);
  for (int64_t m0 = 0; m0 < g.m; m0 += blocks.rows) {
    const int64_t mb = blocks.size(m0);
    const int64_t tiles = (mb + kMr - 1) / kMr;
    for (int64_t n0 = g.n_begin; n0 < g.n_end; n0 += kPanel) {
      const float* wp = w + (n0 / kPanel) * wps;
      for (int64_t ci = 0; ci < chunks; ++ci) {
        const int64_t k0 = ci * kKc, kc = std::min(kKc, g.k - k0);
        const bool first = ci == 0, last = ci + 1 == chunks;
        // The chunk after this one in the loop order (the next panel's weights follow this panel's), prefetched
        // in equal shares by all the tiles so that memory streams while each of them computes (the first tile
        // alone asked for the 16 KiB within its own 256 k steps, more than memory delivers in that time).
        const char* pf = !last || n0 + kPanel < g.n_end ? reinterpret_cast<const char*>(wp + (k0 + kc) * kPanel)
                                                        : nullptr;
        const int64_t pf_share = (kKc * kPanel * int64_t(sizeof(float)) + tiles - 1) / tiles;
        const int64_t pf_step = kc > 0 ? (pf_share + kc - 1) / kc : 0;
        for (int64_t ti = 0; ti < tiles; ++ti) {
          const int64_t r0 = ti * mb / tiles;
          const int mr = static_cast<int>((ti + 1) * mb / tiles - r0);
          const Out out{&g, m0 + r0, n0};
          kTiles[pf != nullptr][mr - 1](g.a + (m0 + r0) * g.lda + k0, g.lda, wp + k0 * kPanel, kc, park + r0 * 16,
                                        first, last ? &out : nullptr, pf ? pf + ti * pf_share : nullptr, pf_step);
        }
      }
    }
  }
}

}  // namespace wam::kernels::avx2
