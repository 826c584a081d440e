// f32_gemm_8x32__avx512: C[:, n_begin:n_end] = epilogue(A . W^T) on the packed F32 weight ([panel][k][16]).
//
// Tile: 8 rows x 32 columns (two 16-column panels) = 16 zmm accumulators, plus 2 weight vectors and the
// broadcast A value: 19 of the 32 zmm registers. Per k step that is 16 FMAs (8 cycles at Zen 5's two 512-bit
// FMA pipes, with 16 independent chains over the 4-cycle latency) against 2 vector loads and 8 broadcasts,
// well under the load ports' rate. 12x32 (24 accumulators) would load slightly less per FMA, but 8 rows divide
// the DiT's M = 16..64 exactly (M = 32: four full tiles per panel pair, no ragged tail), and 4x64 would need
// 4 weight loads per 16 FMAs.
//
// Loop nest (outer to inner): row blocks of at most kMc rows (all of M when M <= kMc, so for the action tokens
// each weight panel is streamed from memory exactly once per call; for the prefix the weights pass once per
// block) -> panel pairs of [n_begin, n_end) -> k chunks of kKc -> tiles of at most 8 rows (rows split evenly).
// One k chunk of a panel pair (kKc x 32 floats = 32 KiB) stays in L1 while all the tiles of the block pass
// over it, each reading its rows' kKc-float slice of A; the first tile of a chunk also prefetches the next
// chunk (the next k chunk of the same pair, else the next pair's first), one line per panel per k step.
// Between chunks a tile's accumulators are parked in a stack buffer and reloaded: parking an fp32 accumulator
// is exact, so every output element is the same chain of FMAs over k = 0, 1, ..., k-1 whatever the chunking,
// row split or column range: the bytes do not depend on n_begin/n_end, on M, or on how callers split the
// columns across threads.
//
// Columns at or past n_end are never stored (masked stores on a partial panel); the bias, gate and residual
// are read with the same masks.
#include <immintrin.h>

#include <algorithm>
#include <array>
#include <cstdint>
#include <utility>

#include "kernels/avx512/epilogue.h"
#include "kernels/avx512/f32_gemm.h"

namespace wam::kernels::avx512 {
namespace {

constexpr int kMr = 8;         // rows per tile
constexpr int64_t kKc = 256;   // k steps per chunk: 256 x 2 panels x 64 B = 32 KiB of weights
constexpr int64_t kMc = 128;   // rows per row block (the parked accumulators: kMc x 32 floats = 16 KiB)

// One k chunk of one tile: MR rows of A (from a, row stride lda, k steps [0, kc)) times NP panels of the
// weight (w, panel stride wps floats). Starts from zero (first) or from the parked accumulators in park
// ([MR][32]); parks them again unless out is given, in which case the tile is finished and stored. With PF,
// prefetches one line of each of pf0 and pf1 per k step: the next chunk's weights.
template <int MR, int NP, bool PF>
void tile(const float* a, int64_t lda, const float* w, int64_t wps, int64_t kc, float* park, bool first,
          const Out* out, const float* pf0, const float* pf1) {
  __m512 acc[MR][NP];
  for (int r = 0; r < MR; ++r)
    for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_setzero_ps();
  if (!first)
    for (int r = 0; r < MR; ++r)
      for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_load_ps(park + r * 32 + 16 * p);
  const float* ar[MR];
  for (int r = 0; r < MR; ++r) ar[r] = a + r * lda;
  const float* w1 = w + (NP > 1 ? wps : 0);
#pragma GCC unroll 4
  for (int64_t kk = 0; kk < kc; ++kk) {
    if constexpr (PF) {
      _mm_prefetch(reinterpret_cast<const char*>(pf0 + kk * 16), _MM_HINT_T0);
      _mm_prefetch(reinterpret_cast<const char*>(pf1 + kk * 16), _MM_HINT_T0);
    }
    __m512 b[NP];
    b[0] = _mm512_loadu_ps(w + kk * 16);
    if constexpr (NP > 1) b[1] = _mm512_loadu_ps(w1 + kk * 16);
    for (int r = 0; r < MR; ++r) {
      const __m512 av = _mm512_set1_ps(ar[r][kk]);
      for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_fmadd_ps(av, b[p], acc[r][p]);
    }
  }
  if (out) {
    store_tile<MR, NP>(*out, acc);
  } else {
    for (int r = 0; r < MR; ++r)
      for (int p = 0; p < NP; ++p) _mm512_store_ps(park + r * 32 + 16 * p, acc[r][p]);
  }
}

using TileFn = void (*)(const float*, int64_t, const float*, int64_t, int64_t, float*, bool, const Out*,
                        const float*, const float*);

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
  const int64_t chunks = std::max<int64_t>(1, (g.k + kKc - 1) / kKc);
  alignas(64) float park[kMc * 32];
  // Rows are split evenly (blocks of at most kMc, tiles of at most kMr): M = 20 runs 7 + 7 + 6 rather than
  // 8 + 8 + 4, whose short tile would have too few accumulator chains to hide the FMA latency.
  const int64_t blocks = (g.m + kMc - 1) / kMc;
  for (int64_t bi = 0; bi < blocks; ++bi) {
    const int64_t m0 = bi * g.m / blocks, mb = (bi + 1) * g.m / blocks - m0;
    const int64_t tiles = (mb + kMr - 1) / kMr;
    for (int64_t n0 = g.n_begin; n0 < g.n_end; n0 += 32) {
      const int np = g.n_end - n0 > 16 ? 2 : 1;
      const float* wg = w + (n0 / kPanel) * wps;
      for (int64_t ci = 0; ci < chunks; ++ci) {
        const int64_t k0 = ci * kKc, kc = std::min(kKc, g.k - k0);
        const bool first = ci == 0, last = ci + 1 == chunks;
        // The chunk after this one in the loop order, for the first tile to prefetch.
        const float* pf0 = nullptr;
        const float* pf1 = nullptr;
        if (!last) {
          pf0 = wg + (k0 + kc) * kPanel;
          pf1 = np > 1 ? pf0 + wps : pf0;
        } else if (n0 + 32 < g.n_end) {
          pf0 = w + ((n0 + 32) / kPanel) * wps;
          pf1 = g.n_end - (n0 + 32) > 16 ? pf0 + wps : pf0;
        }
        for (int64_t ti = 0; ti < tiles; ++ti) {
          const int64_t r0 = ti * mb / tiles;
          const int mr = static_cast<int>((ti + 1) * mb / tiles - r0);
          const Out out{&g, m0 + r0, n0};
          const bool pf = pf0 && r0 == 0;
          kTiles[np - 1][pf][mr - 1](g.a + (m0 + r0) * g.lda + k0, g.lda, wg + k0 * kPanel, wps, kc,
                                     park + r0 * 32, first, last ? &out : nullptr, pf0, pf1);
        }
      }
    }
  }
}

}  // namespace wam::kernels::avx512
