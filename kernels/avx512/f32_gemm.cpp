// f32_gemm_8x32__avx512: C[:, n_begin:n_end] = epilogue(A . W^T) on the packed F32 weight ([panel][k][16]).
//
// Tile: 8 rows x 32 columns (two 16-column panels) = 16 zmm accumulators, plus 2 weight vectors and the
// broadcast A value: 19 of the 32 zmm registers. Per k step that is 16 FMAs (8 cycles at Zen 5's two 512-bit
// FMA pipes, with 16 independent chains over the 4-cycle latency) against 2 vector loads and 8 broadcasts.
// Tried on Zen 5 and not taken (no faster, or slower): 12x32, 14x32, 8x48 and 6x64 tiles, a tile-interleaved
// copy of A, and FMAs with an embedded-broadcast A operand (a third slower).
//
// Loop nest (outer to inner): row blocks of at most rows_per_block() rows (all of M for the action tokens, so each
// weight panel is streamed from memory exactly once per call) -> k chunks -> panel pairs of [n_begin, n_end) ->
// tiles of at most 8 rows (rows split evenly), each over its chunk with its accumulators in registers.
// - Up to 64 rows (the action tokens), or k <= 1024: one chunk, the whole k. The pair's weights (k x 128 B,
//   128-512 KiB at the DiT's k) come from L2 for every tile but the first, which brings them from L3 or DRAM
//   and prefetches kPrefetchLines k steps ahead in each panel; the later tiles prefetch the next pair into L2
//   (kernels/prefetch.h). This replaced k chunks of 256 kept in L1 on Zen 5: 5-21% faster at M <= 64.
// - Past 64 rows and k = 1024 (the prefix's 3072- and 4096-wide inputs): chunks of kKc = 512, so the block's
//   A chunk (128 x 2 KiB) stays in L2 across all the pairs, where a whole-k block of A (64 x 12-16 KiB) was
//   brought from L3 again for every pair. The accumulators are parked in the per-thread scratch between chunks
//   ([pair][row][32] floats). On Zen 5, against the whole-k build in 5 interleaved rounds: 0-6% faster at
//   M = 256 and 1024 for those shapes (most at 3072 -> 3072), one thread and two. Switched on at M <= 64 it
//   was 0-12% slower, and at k = 1024 2-4% slower.
//
// Every output element is one chain of FMAs over k = 0, 1, ..., k-1 in that order whatever M, the row split, the
// chunks or the column range (a parked accumulator is reloaded exactly): the bytes do not depend on
// n_begin/n_end, on M, or on how callers split the columns across threads. Columns at or past n_end are never
// stored (masked stores on a partial panel); the bias, gate and residual are read with the same masks.
#include <immintrin.h>

#include <algorithm>
#include <cstdint>

#include "kernels/a_block.h"
#include "kernels/avx512/epilogue.h"
#include "kernels/avx512/f32_gemm.h"
#include "kernels/prefetch.h"

namespace wam::kernels::avx512 {
namespace {

constexpr int kMr = 8;                   // rows per tile
constexpr int64_t kPrefetchLines = 64;  // the first tile's weight prefetch distance, 4 KiB per panel (16-256 tried)
constexpr int64_t kKc = 512;            // k steps per chunk past 64 rows and k = 1024 (256, 384, 768, 1024 tried)

// One tile: MR rows of A (from a, row stride lda) times NP panels of the weight (w, panel stride wps floats)
// over k steps. Starts from zero, or from the accumulators parked at park_in ([MR][32]); ends parked at
// park_out, or, when that is null (the last chunk), with the epilogue and the store. kAhead prefetches one line
// per panel per k step, kPrefetchLines steps ahead (past a panel's end that is the next panel's start, the next
// pair's for the second panel; prefetches past the weight's end are harmless); kNext the next pair.
template <int MR, int NP, Prefetch PF>
void tile(const float* a, int64_t lda, const float* w, int64_t wps, int64_t k, const char* next, int64_t next_step,
          const float* park_in, float* park_out, const Out& out) {
  __m512 acc[MR][NP];
  for (int r = 0; r < MR; ++r)
    for (int p = 0; p < NP; ++p)
      acc[r][p] = park_in ? _mm512_loadu_ps(park_in + r * 32 + 16 * p) : _mm512_setzero_ps();
  const float* ar[MR];
  for (int r = 0; r < MR; ++r) ar[r] = a + r * lda;
#pragma GCC unroll 4
  for (int64_t kk = 0; kk < k; ++kk) {
    if constexpr (PF == kAhead)
      for (int p = 0; p < NP; ++p)
        _mm_prefetch(reinterpret_cast<const char*>(w + p * wps + (kk + kPrefetchLines) * kPanel), _MM_HINT_T0);
    prefetch_next<PF>(next, kk, next_step);
    __m512 b[NP];
    for (int p = 0; p < NP; ++p) b[p] = _mm512_loadu_ps(w + p * wps + kk * kPanel);
    for (int r = 0; r < MR; ++r) {
      const __m512 av = _mm512_set1_ps(ar[r][kk]);
      for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_fmadd_ps(av, b[p], acc[r][p]);
    }
  }
  if (!park_out) return store_tile<MR, NP>(out, acc);
  for (int r = 0; r < MR; ++r)
    for (int p = 0; p < NP; ++p) _mm512_storeu_ps(park_out + r * 32 + 16 * p, acc[r][p]);
}

template <int MR, int NP, Prefetch PF>
struct Tile {
  static constexpr auto fn = &tile<MR, NP, PF>;
};
constexpr auto kTiles = tile_table<Tile, kMr>();  // [np - 1][prefetch][mr - 1]

}  // namespace

void f32_gemm_8x32(const GemmArgs& g) {
  if (g.m <= 0 || g.n_end <= g.n_begin) return;
  const float* w = static_cast<const float*>(g.w);
  const int64_t wps = g.k * kPanel;
  const int64_t kc = g.m > 64 && g.k > 1024 ? kKc : g.k;
  const int64_t chunks = kc > 0 ? (g.k + kc - 1) / kc : 1;
  const int64_t mc = rows_per_block(kc * int64_t(sizeof(float)));
  const int64_t pairs = (g.n_end - g.n_begin + 31) / 32;
  float* park = chunks > 1 ? scratch_buffer<float>(g, size_t(std::min(mc, g.m) * 32 * pairs)) : nullptr;
  // Blocks of at most mc rows in whole tiles (a_block.h); within a block rows are split evenly over tiles of at
  // most kMr: M = 20 runs 7 + 7 + 6 rather than 8 + 8 + 4, whose short tile would have too few accumulator chains to hide the FMA latency.
  const RowBlocks blocks(g.m, mc, kMr);
  for (int64_t m0 = 0; m0 < g.m; m0 += blocks.rows) {
    const int64_t mb = blocks.size(m0);
    const int64_t tiles = (mb + kMr - 1) / kMr;
    for (int64_t ci = 0; ci < chunks; ++ci) {
      const int64_t k0 = ci * kc, kn = std::min(kc, g.k - k0);
      for (int64_t pi = 0; pi < pairs; ++pi) {
        const int64_t n0 = g.n_begin + 32 * pi;
        const int np = g.n_end - n0 > 16 ? 2 : 1;
        const float* wg = w + (n0 / kPanel) * wps + k0 * kPanel;
        // The next pair is prefetched in whole-k runs only (in chunks its panels are not contiguous).
        const NextPair next(wg, wps * int64_t(sizeof(float)), chunks == 1 ? next_pair_panels(n0, g.n_end) : 0, tiles,
                            kn);
        for (int64_t ti = 0; ti < tiles; ++ti) {
          const int64_t r0 = ti * mb / tiles;
          const int mr = static_cast<int>((ti + 1) * mb / tiles - r0);
          float* pk = park ? park + (pi * mb + r0) * 32 : nullptr;
          kTiles[np - 1][next.mode(ti)][mr - 1](g.a + (m0 + r0) * g.lda + k0, g.lda, wg, wps, kn, next.start(ti),
                                                next.step, ci > 0 ? pk : nullptr, ci + 1 < chunks ? pk : nullptr,
                                                Out{&g, m0 + r0, n0});
        }
      }
    }
  }
}

}  // namespace wam::kernels::avx512
