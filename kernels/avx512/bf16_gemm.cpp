// bf16_gemm_8x32__avx512: C[:, n_begin:n_end] = epilogue(bf16(A) . W^T) on the packed BF16 weight
// ([panel][k/2][16][2]) without AVX512_BF16: the weights are widened to fp32 on the fly and multiplied with
// fp32 FMAs. Half the weight bytes of f32_gemm_8x32__avx512 for the same FMA count.
//
// A is rounded to bf16 as the portable and AVX512_BF16 kernels round it (nearest even, NaN stays NaN), so all
// bf16 kernels compute the same products, each exact in fp32. The rounded values are kept as fp32 in a
// per-thread buffer (a_block.h) [rows][2 ceil(k/2) rounded up to 16], zero past k (an odd k's last pair then
// adds 0 x 0), filled once per row block: after the first call of a given size no call allocates.
//
// Tile: 8 rows x 32 columns (two panels) = 16 zmm accumulators. Per k pair: one 64-byte line per panel holds
// 16 columns x (w[k], w[k+1]); a shift left by 16 of each 32-bit lane gives the 16 fp32 w[k] (the even bf16
// is the low half) and clearing the low half gives the 16 w[k+1]: 4 weight vectors from 2 loads and 4 integer
// ops, against 16 broadcasts of A and 32 FMAs (22 of the 32 zmm registers). Each accumulator takes k, then
// k + 1, and each product is exact: the results are the portable kernel's, bit for bit.
//
// Loop nest, prefetch and determinism as in f32_gemm_8x32__avx512: each tile runs over all k pairs with its
// accumulators in registers, the first tile of a panel pair bringing the weights in (prefetching kPrefetchLines
// pairs ahead) and the others reading them from L2 and prefetching the next pair (kernels/prefetch.h). Every
// output element is the same FMA chain over k = 0, 1, ... whatever the column range or row split. (Against the
// former k chunks of 256 pairs this loop measured 0.92-1.04x on Zen 5 with --isa avx512: the kernel is bound
// by its 32 FMAs per pair, not by loads.)
#include <immintrin.h>

#include <cstdint>

#include "kernels/a_block.h"
#include "kernels/avx512/bf16_gemm.h"
#include "kernels/avx512/epilogue.h"
#include "kernels/prefetch.h"

namespace wam::kernels::avx512 {
namespace {

constexpr int kMr = 8;                  // rows per tile
constexpr int64_t kPrefetchLines = 64;  // the first tile's weight prefetch distance: 4 KiB ahead per panel

// x rounded to the nearest bf16 (ties to even), as fp32: base/dtype.h's f32_to_bf16, 16 lanes at a time. A NaN
// keeps its sign and high payload and is made quiet.
inline __m512 round_to_bf16(__m512 x) {
  const __m512i bits = _mm512_castps_si512(x);
  const __m512i high = _mm512_set1_epi32(static_cast<int>(0xffff0000u));
  const __m512i lsb = _mm512_and_si512(_mm512_maskz_srli_epi32(kAll, bits, 16), _mm512_set1_epi32(1));
  const __m512i rounded = _mm512_add_epi32(bits, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7fff)));
  const __m512i quiet = _mm512_or_si512(bits, _mm512_set1_epi32(0x00400000));
  const __mmask16 nan = _mm512_cmp_ps_mask(x, x, _CMP_UNORD_Q);
  return _mm512_castsi512_ps(_mm512_and_si512(_mm512_mask_mov_epi32(rounded, nan, quiet), high));
}

// rows rows of A (row stride lda, k columns) rounded to bf16, into out (row stride `stride`, a multiple of 16
// and at least k), zero from k on.
void round_rows(const float* a, int64_t lda, int64_t rows, int64_t k, int64_t stride, float* out) {
  for (int64_t r = 0; r < rows; ++r) {
    const float* src = a + r * lda;
    float* dst = out + r * stride;
    for (int64_t j = 0; j < stride; j += 16)
      _mm512_storeu_ps(dst + j, round_to_bf16(_mm512_maskz_loadu_ps(first_lanes(k - j), src + j)));
  }
}

// One tile: MR rows of rounded A (a, row stride lda floats) times NP panels of the weight (w, panel stride wps
// uint16) over all `pairs`, then the epilogue and the store. kAhead prefetches kPrefetchLines pairs ahead (past
// a panel's end that is the next panel's start; past the weight's end harmless), kNext the next pair.
template <int MR, int NP, Prefetch PF>
void tile(const float* a, int64_t lda, const uint16_t* w, int64_t wps, int64_t pairs, const char* next,
          int64_t next_step, const Out& out) {
  __m512 acc[MR][NP];
  for (int r = 0; r < MR; ++r)
    for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_setzero_ps();
  const float* ar[MR];
  for (int r = 0; r < MR; ++r) ar[r] = a + r * lda;
  const __m512i high = _mm512_set1_epi32(static_cast<int>(0xffff0000u));
#pragma GCC unroll 2
  for (int64_t kk = 0; kk < pairs; ++kk) {
    if constexpr (PF == kAhead)
      for (int p = 0; p < NP; ++p)
        _mm_prefetch(reinterpret_cast<const char*>(w + p * wps + (kk + kPrefetchLines) * 2 * kPanel), _MM_HINT_T0);
    prefetch_next<PF>(next, kk, next_step);
    __m512 even[NP], odd[NP];
    for (int p = 0; p < NP; ++p) {  // (kAll: the plain shift trips GCC 12's false -Wmaybe-uninitialized)
      const __m512i pairs_p = _mm512_loadu_si512(w + p * wps + kk * 2 * kPanel);
      even[p] = _mm512_castsi512_ps(_mm512_maskz_slli_epi32(kAll, pairs_p, 16));
      odd[p] = _mm512_castsi512_ps(_mm512_and_si512(pairs_p, high));
    }
    for (int r = 0; r < MR; ++r) {
      const __m512 a0 = _mm512_set1_ps(ar[r][2 * kk]);
      const __m512 a1 = _mm512_set1_ps(ar[r][2 * kk + 1]);
      for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_fmadd_ps(a0, even[p], acc[r][p]);
      for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_fmadd_ps(a1, odd[p], acc[r][p]);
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
  const int64_t wps = pairs * 2 * kPanel;              // uint16 per panel
  const int64_t stride = (2 * pairs + 15) / 16 * 16;   // floats per buffered row of A
  const int64_t mc = rows_per_block(stride * int64_t(sizeof(float)));  // 64 rows past k = 1024
  // Blocks of whole tiles (a_block.h), rows split evenly within one, as in f32_gemm_8x32__avx512.
  const RowBlocks blocks(g.m, mc, kMr);
  float* abuf = scratch_buffer<float>(g, static_cast<size_t>(blocks.rows * stride));
  for (int64_t m0 = 0; m0 < g.m; m0 += blocks.rows) {
    const int64_t mb = blocks.size(m0);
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

}  // namespace wam::kernels::avx512
