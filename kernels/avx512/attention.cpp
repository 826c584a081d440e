// f32_attention_online__avx512: out = softmax(scale q k^T [masked]) v per head, for heads [head_begin, head_end),
// fused and single-pass (flash-attention style): no [tq, tk] score matrix, no second pass over the keys.
//
// Per head, queries go in chunks of up to kQc (32), transposed once into an L1-resident stack copy, so that
// QK^T runs as the GEMM does: per head dimension, 2 zmm of the transposed queries (32 queries, or 1 zmm for
// a chunk of at most 16) and 8 (16) broadcast key elements feed 16 FMAs, and a key's scores come out with the
// queries in lanes (qk_tile). The keys are read in place, in blocks of kKb (32). The online softmax is then
// lane-wise, with no horizontal reduction: each query's running maximum m takes the block's scores (NaN and
// masked ones left out), p = exp(s - m) (masked lanes exactly 0), and the running sum and the P.V accumulator
// are rescaled by alpha = exp(m_old - m) (exactly 1 when the maximum did not move). P.V runs in register tiles
// of up to 4 queries x 4 zmm (64 output columns): per key, 4 value loads and 4 broadcast probabilities feed 16
// FMAs; between key blocks the accumulators wait in a stack copy of the chunk's rows.
// Against the previous layout (queries broadcast against a transposed 16-key block, keys packed per block,
// 4 KiB-strided accumulators in the output rows) on Zen 5: attention 1.3-1.5x faster in attention_bench, and
// 20-28% less attention time in a base step and prologue (docs/performance.md).
//
// Masks: key blocks and QK tiles that no query of the chunk attends are skipped, and so are value rows that
// none attends (never read); with a per-query mask, a key attended by only some queries is added with a masked
// FMA, so a masked (query, key) pair takes no part at all, whatever its k or v rows hold. A query whose keys are
// all masked gets zeros; a NaN in an attended q, k or v row reaches the outputs it feeds (a NaN score is not the
// maximum, its exp is NaN). Every query's result is one fixed sequence of operations over its keys in
// increasing order, whatever the head range, its lane or the chunk's other queries, so any split of the heads
// gives the same bytes.
//
// head_dim must be a multiple of 16 up to 128 (the DiT's 64 and 128); other shapes run the portable kernel.
#include <immintrin.h>

#include <algorithm>
#include <cstdint>
#include <limits>

#include "kernels/avx512/attention.h"
#include "kernels/avx512/vector_math.h"
#include "kernels/portable/portable.h"

namespace wam::kernels::avx512 {
namespace {

constexpr int kKb = 32;    // keys per block (their scores on the stack; P.V rescales once per block)
constexpr int kQc = 32;    // queries per chunk: two zmm of query lanes
constexpr int kMaxNd = 8;  // head_dim / 16 at most

// In place, the 16 x 16 transpose of r (r[i] lane j becomes r[j] lane i): 32-bit, 64-bit, then two 128-bit
// interleaves, 64 shuffles (maskz forms with every lane: see kAll).
inline void transpose16(__m512 (&r)[16]) {
  __m512 a[16], b[16], c[16];
  for (int i = 0; i < 8; ++i) {
    a[2 * i] = _mm512_maskz_unpacklo_ps(kAll, r[2 * i], r[2 * i + 1]);
    a[2 * i + 1] = _mm512_maskz_unpackhi_ps(kAll, r[2 * i], r[2 * i + 1]);
  }
  for (int i = 0; i < 4; ++i)
    for (int e = 0; e < 2; ++e) {
      const __m512d lo = _mm512_castps_pd(a[4 * i + e]), hi = _mm512_castps_pd(a[4 * i + e + 2]);
      b[4 * i + 2 * e] = _mm512_castpd_ps(_mm512_maskz_unpacklo_pd(0xff, lo, hi));
      b[4 * i + 2 * e + 1] = _mm512_castpd_ps(_mm512_maskz_unpackhi_pd(0xff, lo, hi));
    }
  // b[4i + e], 128-bit unit u: rows 4i..4i+3 of column 4u + e.
  for (int i = 0; i < 2; ++i)
    for (int e = 0; e < 4; ++e) {
      c[8 * i + e] = _mm512_maskz_shuffle_f32x4(kAll, b[8 * i + e], b[8 * i + 4 + e], 0x88);
      c[8 * i + 4 + e] = _mm512_maskz_shuffle_f32x4(kAll, b[8 * i + e], b[8 * i + 4 + e], 0xdd);
    }
  // c[8i + e]: rows 8i..8i+7 of columns e (units 0, 2) and 8 + e (units 1, 3); c[8i + 4 + e] likewise of 4 + e, 12 + e.
  for (int k = 0; k < 8; ++k) {
    const int col = (k & 3) + (k & 4);
    r[col] = _mm512_maskz_shuffle_f32x4(kAll, c[k], c[8 + k], 0x88);
    r[col + 8] = _mm512_maskz_shuffle_f32x4(kAll, c[k], c[8 + k], 0xdd);
  }
}

// The nonzero bytes of mask[0, n) as bits (n <= 32).
inline uint32_t mask_bits(const uint8_t* mask, __mmask32 tail) {
  const __m256i b = _mm256_maskz_loadu_epi8(tail, mask);
  return _mm256_test_epi8_mask(b, b);
}

// The unscaled scores of NK keys (rows k[0..NK)) against the chunk's queries, from their transposed copy qt
// ([D][16 QG]: row c holds dimension c of the chunk's queries): s[t][g] lane i = k_t . q_(16 g + i). Per
// dimension, QG rows of qt and NK broadcast key elements feed NK QG FMAs (16 independent chains), as in the
// GEMM's tile: one chain per score over c = 0, 1, ..., D-1.
template <int D, int QG, int NK>
inline void qk_tile(const float* qt, const float* const (&k)[NK], __m512 (&s)[NK][QG]) {
  for (int t = 0; t < NK; ++t)
    for (int q = 0; q < QG; ++q) s[t][q] = _mm512_setzero_ps();
#pragma GCC unroll 4
  for (int c = 0; c < D; ++c) {
    __m512 qv[QG];
    for (int q = 0; q < QG; ++q) qv[q] = _mm512_load_ps(qt + (16 * QG) * c + 16 * q);
    for (int t = 0; t < NK; ++t) {
      const __m512 kb = _mm512_set1_ps(k[t][c]);
      for (int q = 0; q < QG; ++q) s[t][q] = _mm512_fmadd_ps(kb, qv[q], s[t][q]);
    }
  }
}

// P.V for one tile: NT queries (from r0) x CG zmm of output columns. The accumulator rows (acc, row stride
// lda) are rescaled by alpha and get p[j][r0 + r] v[j] for every key j in keys (bits of the block); v points at
// the tile's first column of the packed block's first value row. With PerQuery, key j is added to query r0 + r
// only where bit r0 + r of lanes[j] is set.
template <int NT, int CG, int D, int QW, bool PerQuery>
inline void pv_tile(float* acc, int64_t lda, const float (*p)[QW], const float* alpha, const uint32_t* lanes,
                    const float* v, uint32_t keys, int r0) {
  __m512 o[NT][CG];
  for (int r = 0; r < NT; ++r) {
    const __m512 al = _mm512_set1_ps(alpha[r0 + r]);
    for (int c = 0; c < CG; ++c) o[r][c] = _mm512_mul_ps(_mm512_loadu_ps(acc + r * lda + 16 * c), al);
  }
  for (; keys; keys &= keys - 1) {
    const int j = __builtin_ctz(keys);
    const float* vr = v + j * D;
    __m512 vv[CG];
    for (int c = 0; c < CG; ++c) vv[c] = _mm512_load_ps(vr + 16 * c);
    for (int r = 0; r < NT; ++r) {
      const __m512 pr = _mm512_set1_ps(p[j][r0 + r]);
      if constexpr (PerQuery) {
        const __mmask16 take = static_cast<__mmask16>(-static_cast<int>((lanes[j] >> (r0 + r)) & 1u));
        for (int c = 0; c < CG; ++c) o[r][c] = _mm512_mask3_fmadd_ps(vv[c], pr, o[r][c], take);
      } else {
        for (int c = 0; c < CG; ++c) o[r][c] = _mm512_fmadd_ps(vv[c], pr, o[r][c]);
      }
    }
  }
  for (int r = 0; r < NT; ++r)
    for (int c = 0; c < CG; ++c) _mm512_storeu_ps(acc + r * lda + 16 * c, o[r][c]);
}

// P.V for NT queries over all ND zmm of the head, 4 zmm (64 columns) at a time.
template <int NT, int ND, int D, int QW, bool PerQuery>
inline void pv_rows(float* acc, int64_t lda, const float (*p)[QW], const float* alpha, const uint32_t* lanes,
                    const float* v, uint32_t keys, int r0) {
  pv_tile<NT, (ND >= 4 ? 4 : ND), D, QW, PerQuery>(acc, lda, p, alpha, lanes, v, keys, r0);
  if constexpr (ND > 4) pv_rows<NT, ND - 4, D, QW, PerQuery>(acc + 64, lda, p, alpha, lanes, v + 64, keys, r0);
}

// One chunk of nq <= 16 QG queries (from i0) of one head, head_dim = 16 ND. Mask: 0 none, 1 per key, 2 per query.
//
// A block's scores, then probabilities, wait in pt, [key][query]; its attended value rows are copied into vb
// (at the usual strides, multiples of 4 KiB, the rows of a block map to the same L1 sets and would evict each
// other between query tiles). The accumulators are in acc rather than in the output rows (whose stride is a
// multiple of 4 KiB too): 8-12% faster on two threads in attention_bench, on one within the noise.
template <int ND, int Mask, int QG>
void attention_chunk(const AttentionArgs& g, int64_t h, int64_t i0, int nq) {
  constexpr int D = 16 * ND, QW = 16 * QG, NK = 16 / QG;  // NK keys x QG zmm: 16 score chains per tile
  constexpr bool kPerQuery = Mask == 2;
  const float inf = std::numeric_limits<float>::infinity();
  const __m512 scale = _mm512_set1_ps(g.scale);
  alignas(64) float qt[D][QW];   // the chunk's queries, transposed (zeros past nq)
  alignas(64) float pt[kKb][QW];  // the block's scores, then probabilities
  alignas(64) float vb[kKb][D];   // its attended value rows
  alignas(64) float alpha[QW];    // this block's rescaling of each query's accumulator
  uint32_t lanes[kKb];            // per key: the chunk's queries that attend it
  const uint32_t queries = nq >= 32 ? ~0u : (1u << nq) - 1u;
  alignas(64) float acc[kQc][D];  // the unnormalized P.V rows of the chunk's queries

  for (int q = 0; q < QG; ++q)
    for (int c = 0; c < ND; ++c) {
      __m512 r[16];
      for (int i = 0; i < 16; ++i)
        r[i] = 16 * q + i < nq ? _mm512_loadu_ps(g.q + (i0 + 16 * q + i) * g.ldq + h * D + 16 * c) : _mm512_setzero_ps();
      transpose16(r);
      for (int i = 0; i < 16; ++i) _mm512_store_ps(&qt[16 * c + i][16 * q], r[i]);
    }
  for (int r = 0; r < nq; ++r)
    for (int c = 0; c < ND; ++c) _mm512_store_ps(acc[r] + 16 * c, _mm512_setzero_ps());
  __m512 m[QG], sum[QG];  // running maxima and sums, a query per lane
  for (int q = 0; q < QG; ++q) m[q] = _mm512_set1_ps(-inf), sum[q] = _mm512_setzero_ps();
  uint32_t any = 0;       // queries that attended some key

  for (int64_t j0 = 0; j0 < g.tk; j0 += kKb) {
    const int nk = static_cast<int>(std::min<int64_t>(kKb, g.tk - j0));
    const __mmask32 tail = nk >= 32 ? ~0u : (1u << nk) - 1u;
    uint32_t attended;  // keys some query of the chunk attends
    if constexpr (Mask == 0) {
      attended = tail;
    } else if constexpr (Mask == 1) {
      attended = mask_bits(g.mask + j0, tail);
    } else {
      attended = 0;
      for (int j = 0; j < nk; ++j) lanes[j] = 0;
      for (int r = 0; r < nq; ++r) {
        const uint32_t bits = mask_bits(g.mask + (i0 + r) * g.tk + j0, tail);
        for (uint32_t b = bits; b; b &= b - 1) lanes[__builtin_ctz(b)] |= 1u << r;
        attended |= bits;
      }
    }
    if (!attended) continue;
    auto key_lanes = [&](int j, int q) {
      return static_cast<__mmask16>((kPerQuery ? lanes[j] : queries) >> (16 * q));
    };

    // Scaled scores of the attended keys, NK at a time (past nk the last key stands in; its results are unused).
    __m512 top[QG];
    for (int q = 0; q < QG; ++q) top[q] = m[q];
    for (int t0 = 0; t0 < nk; t0 += NK) {
      const uint32_t here = (attended >> t0) & ((1u << NK) - 1u);
      if (!here) continue;
      const float* krow[NK];
      for (int t = 0; t < NK; ++t) krow[t] = key_row(g, j0 + std::min(t0 + t, nk - 1)) + h * D;
      __m512 s[NK][QG];
      qk_tile<D, QG, NK>(&qt[0][0], krow, s);
      for (int t = 0; t < NK; ++t) {
        if (!((here >> t) & 1u)) continue;
        for (int q = 0; q < QG; ++q) {
          const __m512 st = _mm512_mul_ps(s[t][q], scale);
          _mm512_store_ps(&pt[t0 + t][16 * q], st);
          // max takes its second operand when one is NaN: a NaN score is never the maximum.
          top[q] = _mm512_mask_max_ps(top[q], key_lanes(t0 + t, q), st, top[q]);
        }
      }
    }
    // alpha = exp(m_old - m_new), exactly 1 where the maximum did not move (also -inf to -inf); then
    // p = exp(s - m_new), exactly 0 in the lanes of queries that do not attend the key.
    __m512 block_sum[QG];
    for (int q = 0; q < QG; ++q) {
      const __mmask16 same = _mm512_cmp_ps_mask(m[q], top[q], _CMP_EQ_OQ);
      _mm512_store_ps(alpha + 16 * q, _mm512_mask_blend_ps(same, exp_ps(_mm512_sub_ps(m[q], top[q])), _mm512_set1_ps(1.0f)));
      m[q] = top[q];
      block_sum[q] = _mm512_setzero_ps();
    }
    for (uint32_t keys = attended; keys; keys &= keys - 1) {
      const int j = __builtin_ctz(keys);
      for (int q = 0; q < QG; ++q) {
        const __mmask16 take = key_lanes(j, q);
        const __m512 p = _mm512_maskz_mov_ps(take, exp_ps(_mm512_sub_ps(_mm512_load_ps(&pt[j][16 * q]), m[q])));
        _mm512_store_ps(&pt[j][16 * q], p);
        block_sum[q] = _mm512_add_ps(block_sum[q], p);
      }
      any |= kPerQuery ? lanes[j] : queries;
      const float* src = value_row(g, j0 + j) + h * D;
      for (int c = 0; c < ND; ++c) _mm512_store_ps(vb[j] + 16 * c, _mm512_loadu_ps(src + 16 * c));
    }
    for (int q = 0; q < QG; ++q) sum[q] = _mm512_fmadd_ps(sum[q], _mm512_load_ps(alpha + 16 * q), block_sum[q]);

    for (int r0 = 0; r0 < nq; r0 += 4) {
      switch (std::min(4, nq - r0)) {
        case 4: pv_rows<4, ND, D, QW, kPerQuery>(acc[r0], D, pt, alpha, lanes, &vb[0][0], attended, r0); break;
        case 3: pv_rows<3, ND, D, QW, kPerQuery>(acc[r0], D, pt, alpha, lanes, &vb[0][0], attended, r0); break;
        case 2: pv_rows<2, ND, D, QW, kPerQuery>(acc[r0], D, pt, alpha, lanes, &vb[0][0], attended, r0); break;
        default: pv_rows<1, ND, D, QW, kPerQuery>(acc[r0], D, pt, alpha, lanes, &vb[0][0], attended, r0); break;
      }
    }
  }

  // out = acc / sum, or zeros for a query that attended no key (its accumulator is still zero).
  alignas(64) float total[QW];
  for (int q = 0; q < QG; ++q) _mm512_store_ps(total + 16 * q, sum[q]);
  for (int r = 0; r < nq; ++r) {
    const __m512 t = _mm512_set1_ps((any >> r) & 1u ? total[r] : 1.0f);
    float* o = g.out + (i0 + r) * g.ldo + h * D;
    for (int c = 0; c < ND; ++c) _mm512_storeu_ps(o + 16 * c, _mm512_div_ps(_mm512_load_ps(acc[r] + 16 * c), t));
  }
}

// One head: chunks of up to kQc queries, a chunk of at most 16 with one zmm of query lanes.
template <int ND, int Mask>
void attention_head(const AttentionArgs& g, int64_t h) {
  for (int64_t i0 = 0; i0 < g.tq; i0 += kQc) {
    const int nq = static_cast<int>(std::min<int64_t>(kQc, g.tq - i0));
    if (nq > 16)
      attention_chunk<ND, Mask, 2>(g, h, i0, nq);
    else
      attention_chunk<ND, Mask, 1>(g, h, i0, nq);
  }
}

template <int ND>
void attention_heads(const AttentionArgs& g) {
  const int mask = !g.mask ? 0 : g.mask_per_query ? 2 : 1;
  for (int64_t h = g.head_begin; h < g.head_end; ++h) {
    switch (mask) {
      case 0: attention_head<ND, 0>(g, h); break;
      case 1: attention_head<ND, 1>(g, h); break;
      default: attention_head<ND, 2>(g, h); break;
    }
  }
}

}  // namespace

void attention_online(const AttentionArgs& g) {
  if (g.head_dim % 16 != 0 || g.head_dim > 16 * kMaxNd || g.head_dim <= 0) return portable::attention(g);
  switch (g.head_dim / 16) {
    case 1: return attention_heads<1>(g);
    case 2: return attention_heads<2>(g);
    case 3: return attention_heads<3>(g);
    case 4: return attention_heads<4>(g);
    case 5: return attention_heads<5>(g);
    case 6: return attention_heads<6>(g);
    case 7: return attention_heads<7>(g);
    default: return attention_heads<8>(g);
  }
}

}  // namespace wam::kernels::avx512
