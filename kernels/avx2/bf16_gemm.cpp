// bf16_gemm_6x16__avx2: C[:, n_begin:n_end] = epilogue(bf16(A) . W^T) on the packed BF16 weight
// ([panel][k/2][16][2]): the weights are widened to fp32 chunk by chunk in L1 and multiplied with fp32 FMAs.
// Half the weight bytes of f32_gemm_6x16__avx2 for the same FMA count.
//
// A is rounded to bf16 as the portable kernel rounds it (nearest even, NaN stays NaN) and kept as fp32 in a
// per-thread buffer (a_block.h) [rows][2 ceil(k/2) rounded up to 8], zero past k (an odd k's last pair then
// adds 0 x 0), filled once per row block: after the first call of a given size no call allocates.
//
// Tile: 6 rows x one 16-column panel = 12 ymm accumulators, the 6x16 FMA3 shape of f32_gemm_6x16__avx2, whose
// register budget (12 accumulators + 2 weight vectors + the broadcast A = 15 of 16 ymm) leaves no room to
// widen the pairs in the inner loop: the two extra vectors of a pair made GCC keep the accumulators in memory.
// So each k chunk of a panel (kKp pairs, one 64-byte line each) is first widened into an L1 buffer in the
// packed F32 order ([2 kKp][16] floats: 16 KiB, the chunk size of the f32 kernel), and every tile of the row
// block then runs the f32 kernel's loop over it. Widening costs 2 loads, 4 integer ops and 4 stores per pair,
// once per chunk against 24 FMAs per pair for each of the block's tiles (6 tiles for M = 32). The DRAM stream
// is the bf16 weight: half the bytes of the f32 kernel.
//
// Loop nest and determinism as in f32_gemm_6x16__avx2: row blocks -> panels -> k chunks (widen, then tiles of
// at most 6 rows, the first prefetching the next bf16 chunk: shared over all the tiles, as the f32 kernel
// does, it measured no faster, with cold weights or on base). Each accumulator takes k, then k + 1
// (the portable kernel's order, with the same exact products: its results bit for bit), parked exactly between
// chunks: every output element is the same FMA chain over k = 0, 1, ... whatever the column range, chunking or
// row split.
#include <immintrin.h>

#include <algorithm>
#include <array>
#include <cstdint>
#include <utility>

#include "kernels/a_block.h"
#include "kernels/avx2/bf16_gemm.h"
#include "kernels/avx2/epilogue.h"

namespace wam::kernels::avx2 {
namespace {

constexpr int kMr = 6;         // rows per tile
constexpr int64_t kKp = 128;   // k pairs per chunk: 128 x 64 B = 8 KiB of bf16, 16 KiB widened
constexpr int64_t kMc = 120;   // rows per row block at most (parked: kMc x 16 floats = 7.5 KiB)

// x rounded to the nearest bf16 (ties to even), as fp32: base/dtype.h's f32_to_bf16, 8 lanes at a time. A NaN
// keeps its sign and high payload and is made quiet.
inline __m256 round_to_bf16(__m256 x) {
  const __m256i bits = _mm256_castps_si256(x);
  const __m256i lsb = _mm256_and_si256(_mm256_srli_epi32(bits, 16), _mm256_set1_epi32(1));
  const __m256i rounded = _mm256_add_epi32(bits, _mm256_add_epi32(lsb, _mm256_set1_epi32(0x7fff)));
  const __m256i quiet = _mm256_or_si256(bits, _mm256_set1_epi32(0x00400000));
  const __m256 nan = _mm256_cmp_ps(x, x, _CMP_UNORD_Q);
  const __m256 kept = _mm256_blendv_ps(_mm256_castsi256_ps(rounded), _mm256_castsi256_ps(quiet), nan);
  return _mm256_and_ps(kept, _mm256_castsi256_ps(_mm256_set1_epi32(static_cast<int>(0xffff0000u))));
}

// rows rows of A (row stride lda, k columns) rounded to bf16, into out (row stride `stride`, a multiple of 8
// and at least k), zero from k on.
void round_rows(const float* a, int64_t lda, int64_t rows, int64_t k, int64_t stride, float* out) {
  const __m256i iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  for (int64_t r = 0; r < rows; ++r) {
    const float* src = a + r * lda;
    float* dst = out + r * stride;
    int64_t j = 0;
    for (; j + 8 <= k; j += 8) _mm256_storeu_ps(dst + j, round_to_bf16(_mm256_loadu_ps(src + j)));
    for (; j < stride; j += 8) {
      const int left = static_cast<int>(std::clamp<int64_t>(k - j, 0, 8));
      const __m256i mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(left), iota);
      _mm256_storeu_ps(dst + j, round_to_bf16(_mm256_maskload_ps(src + j, mask)));
    }
  }
}

// Widens kc pairs of one panel (w: [kc][16][2] bf16) to fp32 in the packed F32 order, out[k][16] for the 2 kc
// k steps of the chunk. Each 32-bit lane holds (w[k], w[k+1]) of one column, the even bf16 in the low half:
// shifting the lane left by 16 gives the fp32 w[k], clearing its low half gives w[k+1].
void widen(const uint16_t* w, int64_t kc, float* out) {
  const __m256i high = _mm256_set1_epi32(static_cast<int>(0xffff0000u));
  for (int64_t kk = 0; kk < kc; ++kk) {
    for (int h = 0; h < 2; ++h) {
      const __m256i pairs = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(w + kk * 32) + h);
      _mm256_store_ps(out + 2 * kk * 16 + 8 * h, _mm256_castsi256_ps(_mm256_slli_epi32(pairs, 16)));
      _mm256_store_ps(out + (2 * kk + 1) * 16 + 8 * h, _mm256_castsi256_ps(_mm256_and_si256(pairs, high)));
    }
  }
}

// One k chunk of one tile: MR rows of rounded A (a, row stride lda floats, k steps [0, kc)) times one widened
// panel chunk w ([kc][16] floats): the loop of f32_gemm_6x16__avx2. Starts from zero (first) or from the
// accumulators parked in park ([MR][16]); parks them again unless out is given, in which case the tile is
// finished and stored. With PF, prefetches pf + 32 kk bytes per k step: one line of the next bf16 chunk per
// pair.
template <int MR, bool PF>
void tile(const float* a, int64_t lda, const float* w, int64_t kc, float* park, bool first, const Out* out,
          const char* pf) {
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
    if constexpr (PF) _mm_prefetch(pf + kk * 32, _MM_HINT_T0);
    const __m256 b0 = _mm256_load_ps(w + kk * 16);
    const __m256 b1 = _mm256_load_ps(w + kk * 16 + 8);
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

using TileFn = void (*)(const float*, int64_t, const float*, int64_t, float*, bool, const Out*, const char*);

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

void bf16_gemm_6x16(const GemmArgs& g) {
  if (g.m <= 0 || g.n_end <= g.n_begin) return;
  const uint16_t* w = static_cast<const uint16_t*>(g.w);
  const int64_t pairs = (g.k + 1) / 2;
  const int64_t wps = pairs * 2 * kPanel;            // uint16 per panel
  const int64_t stride = (2 * pairs + 7) / 8 * 8;    // floats per buffered row of A
  const int64_t chunks = std::max<int64_t>(1, (pairs + kKp - 1) / kKp);
  alignas(32) float park[kMc * 16];
  alignas(32) float wide[2 * kKp * kPanel];
  // Blocks of whole tiles (a_block.h), rows split evenly within one, as in f32_gemm_6x16__avx2.
  const RowBlocks blocks(g.m, kMc, kMr);
  float* abuf = scratch_buffer<float>(g, static_cast<size_t>(blocks.rows * stride));
  for (int64_t m0 = 0; m0 < g.m; m0 += blocks.rows) {
    const int64_t mb = blocks.size(m0);
    const int64_t tiles = (mb + kMr - 1) / kMr;
    round_rows(g.a + m0 * g.lda, g.lda, mb, g.k, stride, abuf);
    for (int64_t n0 = g.n_begin; n0 < g.n_end; n0 += kPanel) {
      const uint16_t* wp = w + (n0 / kPanel) * wps;
      for (int64_t ci = 0; ci < chunks; ++ci) {
        const int64_t p0 = ci * kKp, kc = std::min(kKp, pairs - p0);
        const bool first = ci == 0, last = ci + 1 == chunks;
        // The chunk after this one in the loop order (the next panel's weights follow this panel's).
        const uint16_t* pf = !last || n0 + kPanel < g.n_end ? wp + (p0 + kc) * 2 * kPanel : nullptr;
        widen(wp + p0 * 2 * kPanel, kc, wide);
        for (int64_t ti = 0; ti < tiles; ++ti) {
          const int64_t r0 = ti * mb / tiles;
          const int mr = static_cast<int>((ti + 1) * mb / tiles - r0);
          const Out out{&g, m0 + r0, n0};
          kTiles[pf && r0 == 0][mr - 1](abuf + r0 * stride + 2 * p0, stride, wide, 2 * kc, park + r0 * 16, first,
                                        last ? &out : nullptr, reinterpret_cast<const char*>(pf));
        }
      }
    }
  }
}

}  // namespace wam::kernels::avx2
