// bf16_gemm_8x32__avx512bf16: C[:, n_begin:n_end] = epilogue(bf16(A) . W^T) on the packed BF16 weight
// ([panel][k/2][16][2], the VNNI layout vdpbf16ps reads as it is).
//
// A is rounded to bf16 pairs once per row block into the per-thread buffer of bf16_rows.h
// ([rows][ceil(k/2) rounded up to 16] pairs, zero past k): after the first call of a given size no call allocates.
//
// Tile: 8 rows x 32 columns (two 16-column panels) = 16 zmm accumulators. Per k pair: 2 weight loads (one
// 64-byte line per panel: 16 columns x (k, k+1)), 8 broadcasts of an A pair and 16 vdpbf16ps, each 16 lanes x
// 2 products: twice the k of an fp32 FMA at the same issue rate. vdpbf16ps adds both products of a lane to the
// fp32 accumulator; it treats bf16 denormals as zero and does not add the two products in the portable
// kernel's order, so results differ from the portable kernel's in the last bits (deterministic all the same).
//
// Loop nest as in f32_gemm_8x32__avx512: row blocks of at most rows_per_block() rows (all of M for the DiT's
// action tokens, so each weight panel is streamed from memory exactly once per call) -> k chunks -> panel pairs
// of [n_begin, n_end) -> tiles of at most 8 rows (rows split evenly), each over its chunk with its accumulators in
// registers.
// - Up to k = 4096 (a pair's weights at most kMaxPairBytes, 256 KiB): one chunk, the whole k. Every tile but the
//   first reads the pair's weights from L2; the first prefetches kPrefetchLines pairs ahead in each panel, the
//   later ones the next pair (kernels/prefetch.h). (Chunks of 256 pairs kept in L1, accumulators parked between
//   them, ran 6-25% slower on Zen 5 at M = 32; chunks of 768 pairs in one 120-row block at k = 3072, in the
//   real-size prologue, no faster than two whole-k blocks of 64 + 56 rows.)
// - Past it (the video FFN's down projection, k = 14336: a pair is 896 KiB): chunks of at most kChunkPairs, so
//   that a chunk of the pair (128 KiB) stays in L2 for all of a block's tiles and the block's A chunk (up to 128
//   rows x 4 KiB) across all the pairs, where whole-k tiles read both from L3 again and again. The accumulators
//   are parked in the per-thread scratch between chunks ([pair][row][32] floats, after the buffered A). On Zen 5
//   at M = 120, two threads, 600-640 -> 800-816 GFLOP/s with warm weights (docs/performance.md, "The real-size
//   prologue").
// Every output element is one chain of vdpbf16ps over pairs 0, 1, ... in order, whatever the column range, the
// row split or the chunks (a parked accumulator is reloaded exactly).
#include <immintrin.h>

#include <algorithm>
#include <cstdint>

#include "kernels/a_block.h"
#include "kernels/avx512/epilogue.h"
#include "kernels/avx512bf16/bf16_gemm.h"
#include "kernels/avx512bf16/bf16_rows.h"
#include "kernels/prefetch.h"

namespace wam::kernels::avx512bf16 {
namespace {

using avx512::Out;
using avx512::store_tile;

constexpr int kMr = 8;                  // rows per tile
constexpr int64_t kPrefetchLines = 64;  // the first tile's weight prefetch distance: 4 KiB ahead per panel
constexpr int64_t kChunkPairs = 1024;   // k pairs per chunk at most, past kMaxPairBytes per pair

// GCC 12's __m512bh is a vector of 32 shorts: a same-size vector cast reinterprets the bits.
inline __m512bh as_bh(__m512i v) { return (__m512bh)v; }

// One tile: MR rows of bf16 A pairs (a, row stride lda pairs) times NP panels of the weight (w, panel stride
// wps uint16) over `pairs`. Starts from zero, or from the accumulators parked at park_in ([MR][32]); ends parked
// at park_out, or, when that is null (the last chunk), with the epilogue and the store. kAhead prefetches
// kPrefetchLines pairs ahead (past a panel's end that is the next panel's start; past the weight's end harmless).
template <int MR, int NP, Prefetch PF>
void tile(const uint32_t* a, int64_t lda, const uint16_t* w, int64_t wps, int64_t pairs, const char* next,
          int64_t next_step, const float* park_in, float* park_out, const Out& out) {
  __m512 acc[MR][NP];
  for (int r = 0; r < MR; ++r)
    for (int p = 0; p < NP; ++p)
      acc[r][p] = park_in ? _mm512_loadu_ps(park_in + r * 32 + 16 * p) : _mm512_setzero_ps();
  const uint32_t* ar[MR];
  for (int r = 0; r < MR; ++r) ar[r] = a + r * lda;
#pragma GCC unroll 4
  for (int64_t kk = 0; kk < pairs; ++kk) {
    if constexpr (PF == kAhead)
      for (int p = 0; p < NP; ++p)
        _mm_prefetch(reinterpret_cast<const char*>(w + p * wps + (kk + kPrefetchLines) * 2 * kPanel), _MM_HINT_T0);
    prefetch_next<PF>(next, kk, next_step);
    __m512bh b[NP];
    for (int p = 0; p < NP; ++p) b[p] = as_bh(_mm512_loadu_si512(w + p * wps + kk * 2 * kPanel));
    for (int r = 0; r < MR; ++r) {
      const __m512bh av = as_bh(_mm512_set1_epi32(static_cast<int>(ar[r][kk])));
      for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_dpbf16_ps(acc[r][p], b[p], av);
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

void bf16_gemm_8x32(const GemmArgs& g) {
  if (g.m <= 0 || g.n_end <= g.n_begin) return;
  const uint16_t* w = static_cast<const uint16_t*>(g.w);
  const int64_t pairs = (g.k + 1) / 2;
  const int64_t wps = pairs * 2 * kPanel;          // uint16 per panel
  const int64_t stride = (pairs + 15) / 16 * 16;   // pairs per buffered row of A
  const int64_t pair_bytes = 2 * pairs * 2 * kPanel * int64_t(sizeof(uint16_t));  // two panels of [pairs][16][2]
  const bool chunked = pair_bytes > kMaxPairBytes;
  const int64_t chunks = chunked ? (pairs + kChunkPairs - 1) / kChunkPairs : 1;
  const int64_t kc = (pairs + chunks - 1) / chunks;  // pairs per chunk (the last may have fewer)
  // A block's rows are as many as half of L2 holds of its chunk (or whole k): 128 up to 1024 pairs, 64 past them.
  const int64_t mc = rows_per_block(kc * int64_t(sizeof(uint32_t)));
  const int64_t npairs = (g.n_end - g.n_begin + 31) / 32;
  // Blocks of whole tiles (a_block.h), rows split evenly within one, as in f32_gemm_8x32__avx512.
  const RowBlocks blocks(g.m, mc, kMr);
  const size_t a_count = size_t(blocks.rows * stride), park_count = chunks > 1 ? size_t(blocks.rows * 32 * npairs) : 0;
  uint32_t* abuf = scratch_buffer<uint32_t>(g, a_count + park_count);
  float* park = chunks > 1 ? reinterpret_cast<float*>(abuf + a_count) : nullptr;
  for (int64_t m0 = 0; m0 < g.m; m0 += blocks.rows) {
    const int64_t mb = blocks.size(m0);
    const int64_t tiles = (mb + kMr - 1) / kMr;
    round_rows(g.a + m0 * g.lda, g.lda, mb, g.k, stride, abuf);
    for (int64_t ci = 0; ci < chunks; ++ci) {
      const int64_t p0 = ci * kc, pn = std::min(kc, pairs - p0);
      for (int64_t pi = 0; pi < npairs; ++pi) {
        const int64_t n0 = g.n_begin + 32 * pi;
        const int np = g.n_end - n0 > 16 ? 2 : 1;
        const uint16_t* wg = w + (n0 / kPanel) * wps + p0 * 2 * kPanel;
        // The next pair is prefetched in whole-k runs only (in chunks its panels are not contiguous).
        const NextPair next(wg, wps * int64_t(sizeof(uint16_t)), chunks == 1 ? next_pair_panels(n0, g.n_end) : 0,
                            tiles, pn);
        for (int64_t ti = 0; ti < tiles; ++ti) {
          const int64_t r0 = ti * mb / tiles;
          const int mr = static_cast<int>((ti + 1) * mb / tiles - r0);
          float* pk = park ? park + (pi * mb + r0) * 32 : nullptr;
          kTiles[np - 1][next.mode(ti)][mr - 1](abuf + r0 * stride + p0, stride, wg, wps, pn, next.start(ti),
                                                next.step, ci > 0 ? pk : nullptr, ci + 1 < chunks ? pk : nullptr,
                                                Out{&g, m0 + r0, n0});
        }
      }
    }
  }
}

}  // namespace wam::kernels::avx512bf16
