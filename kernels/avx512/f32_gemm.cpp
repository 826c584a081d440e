// f32_gemm_8x32__avx512: C[:, n_begin:n_end] = epilogue(A . W^T) on the packed F32 weight ([panel][k][16]).
//
// Tile: 8 rows x 32 columns (two 16-column panels) = 16 zmm accumulators, plus 2 weight vectors and the
// broadcast A value: 19 of the 32 zmm registers. Per k step that is 16 FMAs (8 cycles at Zen 5's two 512-bit
// FMA pipes, with 16 independent chains over the 4-cycle latency) against 2 vector loads and 8 broadcasts.
// Tried on Zen 5 and not taken (no faster, or slower): 12x32, 14x32, 8x48 and 6x64 tiles, a tile-interleaved
// copy of A, and FMAs with an embedded-broadcast A operand (a third slower).
//
// Loop nest (outer to inner): row blocks of at most rows_per_block() rows (all of M for the action tokens, so each
// weight panel is streamed from memory exactly once per call) -> panel pairs of [n_begin, n_end) -> tiles of
// at most 8 rows (rows split evenly), each over the whole k range with its accumulators in registers. The
// pair's weights (k x 128 B, 128-512 KiB at the DiT's k) come from L2 for every tile but the first, which
// brings them from L3 or DRAM and prefetches kPrefetchLines k steps ahead in each panel. This replaced k chunks
// of 256 kept in L1 (accumulators parked between chunks, the next chunk prefetched) on Zen 5: 5-21% faster at
// M <= 64 and 1-5% at M = 256 and 1024, one and two threads; L2 feeds the 2 weight lines per 8 cycles a tile needs.
//
// Every output element is one chain of FMAs over k = 0, 1, ..., k-1 in that order whatever M, the row split or
// the column range: the bytes do not depend on n_begin/n_end, on M, or on how callers split the columns across
// threads. Columns at or past n_end are never stored (masked stores on a partial panel); the bias, gate and
// residual are read with the same masks.
#include <immintrin.h>

#include <algorithm>
#include <array>
#include <cstdint>
#include <utility>

#include "kernels/a_block.h"
#include "kernels/avx512/epilogue.h"
#include "kernels/avx512/f32_gemm.h"

namespace wam::kernels::avx512 {
namespace {

constexpr int kMr = 8;                   // rows per tile
constexpr int64_t kPrefetchLines = 64;  // the first tile's weight prefetch distance, 4 KiB per panel (16-256 tried)


// One tile: MR rows of A (from a, row stride lda) times NP panels of the weight (w, panel stride wps floats)
// over all k steps, then the epilogue and the store. With PF, prefetches one line per panel per k step,
// kPrefetchLines steps ahead (past a panel's end that is the next panel's start, the next pair's for the
// second panel; prefetches past the weight's end are harmless).
template <int MR, int NP, bool PF>
void tile(const float* a, int64_t lda, const float* w, int64_t wps, int64_t k, const Out& out) {
  __m512 acc[MR][NP];
  for (int r = 0; r < MR; ++r)
    for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_setzero_ps();
  const float* ar[MR];
  for (int r = 0; r < MR; ++r) ar[r] = a + r * lda;
#pragma GCC unroll 4
  for (int64_t kk = 0; kk < k; ++kk) {
    if constexpr (PF)
      for (int p = 0; p < NP; ++p)
        _mm_prefetch(reinterpret_cast<const char*>(w + p * wps + (kk + kPrefetchLines) * kPanel), _MM_HINT_T0);
    __m512 b[NP];
    for (int p = 0; p < NP; ++p) b[p] = _mm512_loadu_ps(w + p * wps + kk * kPanel);
    for (int r = 0; r < MR; ++r) {
      const __m512 av = _mm512_set1_ps(ar[r][kk]);
      for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_fmadd_ps(av, b[p], acc[r][p]);
    }
  }
  store_tile<MR, NP>(out, acc);
}

using TileFn = void (*)(const float*, int64_t, const float*, int64_t, int64_t, const Out&);

template <int NP, bool PF, int... R>
constexpr auto row_table(std::integer_sequence<int, R...>) {
  return std::array<TileFn, sizeof...(R)>{&tile<R + 1, NP, PF>...};
}

// kTiles[np - 1][pf][mr - 1]
const std::array<std::array<std::array<TileFn, kMr>, 2>, 2> kTiles = {{
    {row_table<1, false>(std::make_integer_sequence<int, kMr>{}), row_table<1, true>(std::make_integer_sequence<int, kMr>{})},
    {row_table<2, false>(std::make_integer_sequence<int, kMr>{}), row_table<2, true>(std::make_integer_sequence<int, kMr>{})},
}};

}  // namespace

void f32_gemm_8x32(const GemmArgs& g) {
  if (g.m <= 0 || g.n_end <= g.n_begin) return;
  const float* w = static_cast<const float*>(g.w);
  const int64_t wps = g.k * kPanel;
  const int64_t mc = rows_per_block(g.k * int64_t(sizeof(float)));
  // Rows are split evenly (blocks of at most mc, tiles of at most kMr): M = 20 runs 7 + 7 + 6 rather than
  // 8 + 8 + 4, whose short tile would have too few accumulator chains to hide the FMA latency.
  const int64_t blocks = (g.m + mc - 1) / mc;
  for (int64_t bi = 0; bi < blocks; ++bi) {
    const int64_t m0 = bi * g.m / blocks, mb = (bi + 1) * g.m / blocks - m0;
    const int64_t tiles = (mb + kMr - 1) / kMr;
    for (int64_t n0 = g.n_begin; n0 < g.n_end; n0 += 32) {
      const int np = g.n_end - n0 > 16 ? 2 : 1;
      const float* wg = w + (n0 / kPanel) * wps;
      for (int64_t ti = 0; ti < tiles; ++ti) {
        const int64_t r0 = ti * mb / tiles;
        const int mr = static_cast<int>((ti + 1) * mb / tiles - r0);
        const Out out{&g, m0 + r0, n0};
        kTiles[np - 1][ti == 0][mr - 1](g.a + (m0 + r0) * g.lda, g.lda, wg, wps, g.k, out);
      }
    }
  }
}

}  // namespace wam::kernels::avx512
