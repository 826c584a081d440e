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
// Loop nest as in f32_gemm_8x32__avx512: row blocks of at most kMc rows (all of M for the DiT's action
// tokens, so each weight panel is streamed from memory exactly once per call) -> panel pairs of
// [n_begin, n_end) -> k chunks of kKp pairs -> tiles of at most 8 rows (rows split evenly). A chunk of a panel
// pair (kKp x 2 x 64 B = 32 KiB, the same bytes as an f32 chunk but twice the k) stays in L1 while every tile
// of the block passes over it; the first tile prefetches the next chunk, one line per panel per pair.
// Accumulators are parked exactly between chunks, so every output element is the same chain of vdpbf16ps
// over pairs 0, 1, ... whatever the column range, chunking or row split.
#include <immintrin.h>

#include <algorithm>
#include <array>
#include <cstdint>
#include <utility>

#include "kernels/avx512/epilogue.h"
#include "kernels/avx512bf16/bf16_gemm.h"
#include "kernels/avx512bf16/bf16_rows.h"

namespace wam::kernels::avx512bf16 {
namespace {

using avx512::Out;
using avx512::store_tile;

constexpr int kMr = 8;         // rows per tile
constexpr int64_t kKp = 256;   // k pairs per chunk: 256 x 2 panels x 64 B = 32 KiB of weights
constexpr int64_t kMc = 128;   // rows per row block (the parked accumulators: kMc x 32 floats = 16 KiB)

// GCC 12's __m512bh is a vector of 32 shorts: a same-size vector cast reinterprets the bits.
inline __m512bh as_bh(__m512i v) { return (__m512bh)v; }

// One k chunk of one tile: MR rows of bf16 A pairs (a, row stride lda pairs, pairs [0, kc)) times NP panels of
// the weight (w, panel stride wps uint16). Starts from zero (first) or from the parked accumulators in park
// ([MR][32]); parks them again unless out is given, in which case the tile is finished and stored. With PF,
// prefetches one line of each of pf0 and pf1 per pair: the next chunk's weights.
template <int MR, int NP, bool PF>
void tile(const uint32_t* a, int64_t lda, const uint16_t* w, int64_t wps, int64_t kc, float* park, bool first,
          const Out* out, const uint16_t* pf0, const uint16_t* pf1) {
  __m512 acc[MR][NP];
  for (int r = 0; r < MR; ++r)
    for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_setzero_ps();
  if (!first)
    for (int r = 0; r < MR; ++r)
      for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_load_ps(park + r * 32 + 16 * p);
  const uint32_t* ar[MR];
  for (int r = 0; r < MR; ++r) ar[r] = a + r * lda;
  const uint16_t* w1 = w + (NP > 1 ? wps : 0);
#pragma GCC unroll 4
  for (int64_t kk = 0; kk < kc; ++kk) {
    if constexpr (PF) {
      _mm_prefetch(reinterpret_cast<const char*>(pf0 + kk * 32), _MM_HINT_T0);
      _mm_prefetch(reinterpret_cast<const char*>(pf1 + kk * 32), _MM_HINT_T0);
    }
    __m512bh b[NP];
    b[0] = as_bh(_mm512_loadu_si512(w + kk * 32));
    if constexpr (NP > 1) b[1] = as_bh(_mm512_loadu_si512(w1 + kk * 32));
    for (int r = 0; r < MR; ++r) {
      const __m512bh av = as_bh(_mm512_set1_epi32(static_cast<int>(ar[r][kk])));
      for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_dpbf16_ps(acc[r][p], b[p], av);
    }
  }
  if (out) {
    store_tile<MR, NP>(*out, acc);
  } else {
    for (int r = 0; r < MR; ++r)
      for (int p = 0; p < NP; ++p) _mm512_store_ps(park + r * 32 + 16 * p, acc[r][p]);
  }
}

using TileFn = void (*)(const uint32_t*, int64_t, const uint16_t*, int64_t, int64_t, float*, bool, const Out*,
                        const uint16_t*, const uint16_t*);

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

void bf16_gemm_8x32(const GemmArgs& g) {
  if (g.m <= 0 || g.n_end <= g.n_begin) return;
  const uint16_t* w = static_cast<const uint16_t*>(g.w);
  const int64_t pairs = (g.k + 1) / 2;
  const int64_t wps = pairs * 2 * kPanel;          // uint16 per panel
  const int64_t stride = (pairs + 15) / 16 * 16;   // pairs per buffered row of A
  const int64_t chunks = std::max<int64_t>(1, (pairs + kKp - 1) / kKp);
  alignas(64) float park[kMc * 32];
  // Rows split evenly, as in f32_gemm_8x32__avx512 (M = 20 runs 7 + 7 + 6, not 8 + 8 + 4).
  const int64_t blocks = (g.m + kMc - 1) / kMc;
  uint32_t* abuf = a_buffer(g, static_cast<size_t>((g.m + blocks - 1) / blocks * stride));
  for (int64_t bi = 0; bi < blocks; ++bi) {
    const int64_t m0 = bi * g.m / blocks, mb = (bi + 1) * g.m / blocks - m0;
    const int64_t tiles = (mb + kMr - 1) / kMr;
    round_rows(g.a + m0 * g.lda, g.lda, mb, g.k, stride, abuf);
    for (int64_t n0 = g.n_begin; n0 < g.n_end; n0 += 32) {
      const int np = g.n_end - n0 > 16 ? 2 : 1;
      const uint16_t* wg = w + (n0 / kPanel) * wps;
      for (int64_t ci = 0; ci < chunks; ++ci) {
        const int64_t p0 = ci * kKp, kc = std::min(kKp, pairs - p0);
        const bool first = ci == 0, last = ci + 1 == chunks;
        // The chunk after this one in the loop order, for the first tile to prefetch.
        const uint16_t* pf0 = nullptr;
        const uint16_t* pf1 = nullptr;
        if (!last) {
          pf0 = wg + (p0 + kc) * 2 * kPanel;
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
          kTiles[np - 1][pf][mr - 1](abuf + r0 * stride + p0, stride, wg + p0 * 2 * kPanel, wps, kc,
                                     park + r0 * 32, first, last ? &out : nullptr, pf0, pf1);
        }
      }
    }
  }
}

}  // namespace wam::kernels::avx512bf16
