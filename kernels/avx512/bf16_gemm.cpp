// bf16_gemm_8x32__avx512: C[:, n_begin:n_end] = epilogue(bf16(A) . W^T) on the packed BF16 weight
// ([panel][k/2][16][2]) without AVX512_BF16: the weights are widened to fp32 on the fly and multiplied with
// fp32 FMAs. Half the weight bytes of f32_gemm_8x32__avx512 for the same FMA count.
//
// A is rounded to bf16 as the portable and AVX512_BF16 kernels round it (nearest even, NaN stays NaN), so all
// bf16 kernels compute the same products, each exact in fp32. The rounded values are kept as fp32 in a
// per-thread buffer [rows][2 ceil(k/2) rounded up to 16], zero past k (an odd k's last pair then adds
// 0 x 0), filled once per row block. The buffer is the caller's scratch (GemmArgs) or else thread_local, growing only: after the first call of
// a given size no call allocates.
//
// Tile: 8 rows x 32 columns (two panels) = 16 zmm accumulators. Per k pair: one 64-byte line per panel holds
// 16 columns x (w[k], w[k+1]); a shift left by 16 of each 32-bit lane gives the 16 fp32 w[k] (the even bf16
// is the low half) and clearing the low half gives the 16 w[k+1]: 4 weight vectors from 2 loads and 4 integer
// ops, against 16 broadcasts of A and 32 FMAs (22 of the 32 zmm registers). Each accumulator takes k, then
// k + 1, and each product is exact: the results are the portable kernel's, bit for bit.
//
// Loop nest, prefetch and determinism as in f32_gemm_8x32__avx512, with k chunks of kKp pairs (a chunk of a
// panel pair is 32 KiB of bf16, the bytes of an f32 chunk, twice the k): every output element is the same FMA
// chain over k = 0, 1, ... whatever the column range, chunking or row split.
#include <immintrin.h>

#include <algorithm>
#include <array>
#include <cstdint>
#include <utility>
#include <vector>

#include "kernels/avx512/bf16_gemm.h"
#include "kernels/avx512/epilogue.h"

namespace wam::kernels::avx512 {
namespace {

constexpr int kMr = 8;         // rows per tile
constexpr int64_t kKp = 256;   // k pairs per chunk: 256 x 2 panels x 64 B = 32 KiB of weights
constexpr int64_t kMc = 128;   // rows per row block (the parked accumulators: kMc x 32 floats = 16 KiB)

inline __mmask16 first_lanes(int64_t count) {
  return static_cast<__mmask16>((1u << std::clamp<int64_t>(count, 0, 16)) - 1u);
}

// The calling thread's A buffer of at least `count` floats.
float* a_buffer(const GemmArgs& g, size_t count) {
  // The caller's per-thread scratch when it is large enough (the engine always passes it: no allocation).
  if (g.scratch && g.scratch_bytes >= count * sizeof(float)) return static_cast<float*>(g.scratch);
  thread_local std::vector<float> buffer;
  if (buffer.size() < count) buffer.resize(count);
  return buffer.data();
}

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

// One k chunk of one tile: MR rows of rounded A (a, row stride lda floats, k steps [0, 2 kc)) times NP panels
// of the weight (w: kc pairs, panel stride wps uint16). Starts from zero (first) or from the parked
// accumulators in park ([MR][32]); parks them again unless out is given, in which case the tile is finished
// and stored. With PF, prefetches one line of each of pf0 and pf1 per pair: the next chunk's weights.
template <int MR, int NP, bool PF>
void tile(const float* a, int64_t lda, const uint16_t* w, int64_t wps, int64_t kc, float* park, bool first,
          const Out* out, const uint16_t* pf0, const uint16_t* pf1) {
  __m512 acc[MR][NP];
  for (int r = 0; r < MR; ++r)
    for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_setzero_ps();
  if (!first)
    for (int r = 0; r < MR; ++r)
      for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_load_ps(park + r * 32 + 16 * p);
  const float* ar[MR];
  for (int r = 0; r < MR; ++r) ar[r] = a + r * lda;
  const uint16_t* w1 = w + (NP > 1 ? wps : 0);
  const __m512i high = _mm512_set1_epi32(static_cast<int>(0xffff0000u));
#pragma GCC unroll 2
  for (int64_t kk = 0; kk < kc; ++kk) {
    if constexpr (PF) {
      _mm_prefetch(reinterpret_cast<const char*>(pf0 + kk * 32), _MM_HINT_T0);
      _mm_prefetch(reinterpret_cast<const char*>(pf1 + kk * 32), _MM_HINT_T0);
    }
    __m512 even[NP], odd[NP];
    for (int p = 0; p < NP; ++p) {  // (kAll: the plain shift trips GCC 12's false -Wmaybe-uninitialized)
      const __m512i pairs = _mm512_loadu_si512((p == 0 ? w : w1) + kk * 32);
      even[p] = _mm512_castsi512_ps(_mm512_maskz_slli_epi32(kAll, pairs, 16));
      odd[p] = _mm512_castsi512_ps(_mm512_and_si512(pairs, high));
    }
    for (int r = 0; r < MR; ++r) {
      const __m512 a0 = _mm512_set1_ps(ar[r][2 * kk]);
      const __m512 a1 = _mm512_set1_ps(ar[r][2 * kk + 1]);
      for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_fmadd_ps(a0, even[p], acc[r][p]);
      for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_fmadd_ps(a1, odd[p], acc[r][p]);
    }
  }
  if (out) {
    store_tile<MR, NP>(*out, acc);
  } else {
    for (int r = 0; r < MR; ++r)
      for (int p = 0; p < NP; ++p) _mm512_store_ps(park + r * 32 + 16 * p, acc[r][p]);
  }
}

using TileFn = void (*)(const float*, int64_t, const uint16_t*, int64_t, int64_t, float*, bool, const Out*,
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
  const int64_t wps = pairs * 2 * kPanel;              // uint16 per panel
  const int64_t stride = (2 * pairs + 15) / 16 * 16;   // floats per buffered row of A
  const int64_t chunks = std::max<int64_t>(1, (pairs + kKp - 1) / kKp);
  alignas(64) float park[kMc * 32];
  // Rows split evenly, as in f32_gemm_8x32__avx512 (M = 20 runs 7 + 7 + 6, not 8 + 8 + 4).
  const int64_t blocks = (g.m + kMc - 1) / kMc;
  float* abuf = a_buffer(g, static_cast<size_t>((g.m + blocks - 1) / blocks * stride));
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
          kTiles[np - 1][pf][mr - 1](abuf + r0 * stride + 2 * p0, stride, wg + p0 * 2 * kPanel, wps, kc,
                                     park + r0 * 32, first, last ? &out : nullptr, pf0, pf1);
        }
      }
    }
  }
}

}  // namespace wam::kernels::avx512
