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
// action tokens, so each weight panel is streamed from memory exactly once per call) -> panel pairs of
// [n_begin, n_end) -> tiles of at most 8 rows (rows split evenly), each over all k pairs with its accumulators
// in registers. Every tile but the first reads the pair's weights (k/2 x 128 B) from L2; the first prefetches
// kPrefetchLines pairs ahead in each panel, the later ones the next pair (kernels/prefetch.h). (Chunks of 256
// pairs kept in L1, accumulators parked between them, ran 6-25% slower on Zen 5.) Every output element is one
// chain of vdpbf16ps over pairs 0, 1, ... in order, whatever the column range or row split.
#include <immintrin.h>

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

// GCC 12's __m512bh is a vector of 32 shorts: a same-size vector cast reinterprets the bits.
inline __m512bh as_bh(__m512i v) { return (__m512bh)v; }

// One tile: MR rows of bf16 A pairs (a, row stride lda pairs) times NP panels of the weight (w, panel stride
// wps uint16) over all `pairs`, then the epilogue and the store. kAhead prefetches kPrefetchLines pairs ahead
// (past a panel's end that is the next panel's start; past the weight's end harmless).
template <int MR, int NP, Prefetch PF>
void tile(const uint32_t* a, int64_t lda, const uint16_t* w, int64_t wps, int64_t pairs, const char* next,
          int64_t next_step, const Out& out) {
  __m512 acc[MR][NP];
  for (int r = 0; r < MR; ++r)
    for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_setzero_ps();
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
  store_tile<MR, NP>(out, acc);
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
  const int64_t mc = rows_per_block(stride * int64_t(sizeof(uint32_t)));  // 64 rows past k = 2048
  // Rows split evenly, as in f32_gemm_8x32__avx512 (M = 20 runs 7 + 7 + 6, not 8 + 8 + 4).
  const int64_t blocks = (g.m + mc - 1) / mc;
  uint32_t* abuf = scratch_buffer<uint32_t>(g, static_cast<size_t>((g.m + blocks - 1) / blocks * stride));
  for (int64_t bi = 0; bi < blocks; ++bi) {
    const int64_t m0 = bi * g.m / blocks, mb = (bi + 1) * g.m / blocks - m0;
    const int64_t tiles = (mb + kMr - 1) / kMr;
    round_rows(g.a + m0 * g.lda, g.lda, mb, g.k, stride, abuf);
    for (int64_t n0 = g.n_begin; n0 < g.n_end; n0 += 32) {
      const int np = g.n_end - n0 > 16 ? 2 : 1;
      const uint16_t* wg = w + (n0 / kPanel) * wps;
      const NextPair next(wg, wps * int64_t(sizeof(uint16_t)), next_pair_panels(n0, g.n_end), tiles, pairs);
      for (int64_t ti = 0; ti < tiles; ++ti) {
        const int64_t r0 = ti * mb / tiles;
        const int mr = static_cast<int>((ti + 1) * mb / tiles - r0);
        const Out out{&g, m0 + r0, n0};
        kTiles[np - 1][next.mode(ti)][mr - 1](abuf + r0 * stride, stride, wg, wps, pairs, next.start(ti), next.step,
                                              out);
      }
    }
  }
}

}  // namespace wam::kernels::avx512bf16
