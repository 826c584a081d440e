// f32_attention_online__avx2: out = softmax(scale q k^T [masked]) v per head, for heads [head_begin, head_end),
// fused and single-pass (flash-attention style): no [tq, tk] score matrix, no second pass over the keys.
//
// The avx512 kernel's layout in ymm. Per head, queries go in chunks of up to kQc (16), transposed once into an
// L1-resident stack copy, so that QK^T runs as the GEMM does: per head dimension, 2 ymm of the transposed
// queries (16 queries, or 1 ymm for a chunk of at most 8) and 6 (12) broadcast key elements feed 12 FMAs, and
// a key's scores come out with the queries in lanes (qk_tile). The keys are read in place, in blocks of kKb
// (24). The online softmax is then lane-wise, with no horizontal reduction: each query's running maximum m
// takes the block's scores (NaN and masked ones left out), p = exp(s - m) (masked lanes exactly 0), and the
// running sum and the P.V accumulator are rescaled by alpha = exp(m_old - m) (exactly 1 when the maximum did
// not move). P.V runs in register tiles of up to 2 queries x 4 ymm (32 output columns): per key, 4 value loads
// and 2 broadcast probabilities feed 8 FMAs; between key blocks the accumulators wait in a stack copy of the
// chunk's rows.
//
// Masks: key blocks and QK tiles that no query of the chunk attends are skipped, and so are value rows that
// none attends (never read); with a per-query mask, a key attended by only some queries is added only to those
// queries' rows, so a masked (query, key) pair takes no part at all, whatever its k or v rows hold. A query
// whose keys are all masked gets zeros; a NaN in an attended q, k or v row reaches the outputs it feeds (a NaN
// score is not the maximum, its exp is NaN). Every query's result is one fixed sequence of operations over its
// keys in increasing order, whatever the head range, its lane or the chunk's other queries, so any split of
// the heads gives the same bytes.
//
// head_dim must be a multiple of 16 up to 128 (the DiT's 64 and 128); other shapes run the portable kernel.
#include <immintrin.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <limits>

#include "kernels/avx2/attention.h"
#include "kernels/avx2/vector_math.h"
#include "kernels/portable/portable.h"

namespace wam::kernels::avx2 {
namespace {

constexpr int kKb = 24;     // keys per block (their scores on the stack; P.V rescales once per block)
constexpr int kQc = 16;     // queries per chunk: two ymm of query lanes
constexpr int kMaxNd = 16;  // head_dim / 8 at most

// In place, the 8 x 8 transpose of r (r[i] lane j becomes r[j] lane i): 24 shuffles.
inline void transpose8(__m256 (&r)[8]) {
  __m256 t[8], u[8];
  for (int i = 0; i < 4; ++i) {
    t[2 * i] = _mm256_unpacklo_ps(r[2 * i], r[2 * i + 1]);
    t[2 * i + 1] = _mm256_unpackhi_ps(r[2 * i], r[2 * i + 1]);
  }
  for (int i = 0; i < 2; ++i) {
    u[4 * i] = _mm256_shuffle_ps(t[4 * i], t[4 * i + 2], 0x44);
    u[4 * i + 1] = _mm256_shuffle_ps(t[4 * i], t[4 * i + 2], 0xee);
    u[4 * i + 2] = _mm256_shuffle_ps(t[4 * i + 1], t[4 * i + 3], 0x44);
    u[4 * i + 3] = _mm256_shuffle_ps(t[4 * i + 1], t[4 * i + 3], 0xee);
  }
  for (int e = 0; e < 4; ++e) {
    r[e] = _mm256_permute2f128_ps(u[e], u[4 + e], 0x20);
    r[4 + e] = _mm256_permute2f128_ps(u[e], u[4 + e], 0x31);
  }
}

// The nonzero bytes of mask[0, n) as bits (n <= 32); reads exactly n bytes.
inline uint32_t mask_bits(const uint8_t* mask, int n) {
  alignas(32) uint8_t bytes[32] = {};
  std::memcpy(bytes, mask, static_cast<size_t>(n));
  const __m256i b = _mm256_load_si256(reinterpret_cast<const __m256i*>(bytes));
  return ~static_cast<uint32_t>(_mm256_movemask_epi8(_mm256_cmpeq_epi8(b, _mm256_setzero_si256())));
}

// Lane i all ones where bit i of bits is set (bits 0..7).
inline __m256 lane_mask(uint32_t bits) {
  const __m256i lane = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
  return _mm256_castsi256_ps(_mm256_cmpeq_epi32(_mm256_and_si256(_mm256_set1_epi32(static_cast<int>(bits)), lane), lane));
}

// The unscaled scores of NK keys (rows k[0..NK)) against the chunk's queries, from their transposed copy qt
// ([D][8 QG]: row c holds dimension c of the chunk's queries): s[t][g] lane i = k_t . q_(8 g + i). Per
// dimension, QG rows of qt and NK broadcast key elements feed NK QG FMAs (12 independent chains), as in the
// GEMM's tile: one chain per score over c = 0, 1, ..., D-1.
template <int D, int QG, int NK>
inline void qk_tile(const float* qt, const float* const (&k)[NK], __m256 (&s)[NK][QG]) {
  for (int t = 0; t < NK; ++t)
    for (int q = 0; q < QG; ++q) s[t][q] = _mm256_setzero_ps();
#pragma GCC unroll 4
  for (int c = 0; c < D; ++c) {
    __m256 qv[QG];
    for (int q = 0; q < QG; ++q) qv[q] = _mm256_load_ps(qt + (8 * QG) * c + 8 * q);
    for (int t = 0; t < NK; ++t) {
      const __m256 kb = _mm256_broadcast_ss(k[t] + c);
      for (int q = 0; q < QG; ++q) s[t][q] = _mm256_fmadd_ps(kb, qv[q], s[t][q]);
    }
  }
}

// P.V for one tile: NT queries (from r0) x CG ymm of output columns. The accumulator rows (acc, row stride
// lda) are rescaled by alpha and get p[j][r0 + r] v[j] for every key j in keys (bits of the block); v points at
// the tile's first column of the packed block's first value row. With PerQuery, key j is added to query r0 + r
// only where bit r0 + r of lanes[j] is set.
template <int NT, int CG, int D, int QW, bool PerQuery>
inline void pv_tile(float* acc, int64_t lda, const float (*p)[QW], const float* alpha, const uint32_t* lanes,
                    const float* v, uint32_t keys, int r0) {
  __m256 o[NT][CG];
  for (int r = 0; r < NT; ++r) {
    const __m256 al = _mm256_set1_ps(alpha[r0 + r]);
    for (int c = 0; c < CG; ++c) o[r][c] = _mm256_mul_ps(_mm256_loadu_ps(acc + r * lda + 8 * c), al);
  }
  for (; keys; keys &= keys - 1) {
    const int j = __builtin_ctz(keys);
    const float* vr = v + j * D;
    __m256 vv[CG];
    for (int c = 0; c < CG; ++c) vv[c] = _mm256_load_ps(vr + 8 * c);
    for (int r = 0; r < NT; ++r) {
      if constexpr (PerQuery) {
        if (!((lanes[j] >> (r0 + r)) & 1u)) continue;
      }
      const __m256 pr = _mm256_broadcast_ss(&p[j][r0 + r]);
      for (int c = 0; c < CG; ++c) o[r][c] = _mm256_fmadd_ps(vv[c], pr, o[r][c]);
    }
  }
  for (int r = 0; r < NT; ++r)
    for (int c = 0; c < CG; ++c) _mm256_storeu_ps(acc + r * lda + 8 * c, o[r][c]);
}

// P.V for NT queries over all ND ymm of the head, 4 ymm (32 columns) at a time.
template <int NT, int ND, int D, int QW, bool PerQuery>
inline void pv_rows(float* acc, int64_t lda, const float (*p)[QW], const float* alpha, const uint32_t* lanes,
                    const float* v, uint32_t keys, int r0) {
  pv_tile<NT, (ND >= 4 ? 4 : ND), D, QW, PerQuery>(acc, lda, p, alpha, lanes, v, keys, r0);
  if constexpr (ND > 4) pv_rows<NT, ND - 4, D, QW, PerQuery>(acc + 32, lda, p, alpha, lanes, v + 32, keys, r0);
}

// One chunk of nq <= 8 QG queries (from i0) of one head, head_dim = 8 ND. Mask: 0 none, 1 per key, 2 per query.
//
// A block's scores, then probabilities, wait in pt, [key][query]; its attended value rows are copied into vb
// (at the usual strides, multiples of 4 KiB, the rows of a block map to the same L1 sets and would evict each
// other between query tiles). The accumulators are in acc rather than in the output rows, whose stride is a
// multiple of 4 KiB too.
template <int ND, int Mask, int QG>
void attention_chunk(const AttentionArgs& g, int64_t h, int64_t i0, int nq) {
  constexpr int D = 8 * ND, QW = 8 * QG, NK = 12 / QG;  // NK keys x QG ymm: 12 score chains per tile
  static_assert(kKb % NK == 0);
  constexpr bool kPerQuery = Mask == 2;
  const float inf = std::numeric_limits<float>::infinity();
  const __m256 scale = _mm256_set1_ps(g.scale);
  const __m256 one = _mm256_set1_ps(1.0f);
  alignas(32) float qt[D][QW];    // the chunk's queries, transposed (zeros past nq)
  alignas(32) float pt[kKb][QW];  // the block's scores, then probabilities
  alignas(32) float vb[kKb][D];   // its attended value rows
  alignas(32) float alpha[QW];    // this block's rescaling of each query's accumulator
  uint32_t lanes[kKb];            // per key: the chunk's queries that attend it
  const uint32_t queries = (1u << nq) - 1u;
  alignas(32) float acc[kQc][D];  // the unnormalized P.V rows of the chunk's queries

  for (int q = 0; q < QG; ++q)
    for (int c = 0; c < ND; ++c) {
      __m256 r[8];
      for (int i = 0; i < 8; ++i)
        r[i] = 8 * q + i < nq ? _mm256_loadu_ps(g.q + (i0 + 8 * q + i) * g.ldq + h * D + 8 * c) : _mm256_setzero_ps();
      transpose8(r);
      for (int i = 0; i < 8; ++i) _mm256_store_ps(&qt[8 * c + i][8 * q], r[i]);
    }
  for (int r = 0; r < nq; ++r)
    for (int c = 0; c < ND; ++c) _mm256_store_ps(acc[r] + 8 * c, _mm256_setzero_ps());
  __m256 m[QG], sum[QG], chunk_lanes[QG];  // running maxima and sums, a query per lane; the chunk's queries
  for (int q = 0; q < QG; ++q)
    m[q] = _mm256_set1_ps(-inf), sum[q] = _mm256_setzero_ps(), chunk_lanes[q] = lane_mask((queries >> (8 * q)) & 0xffu);
  uint32_t any = 0;  // queries that attended some key

  for (int64_t j0 = 0; j0 < g.tk; j0 += kKb) {
    const int nk = static_cast<int>(std::min<int64_t>(kKb, g.tk - j0));
    const uint32_t tail = (1u << nk) - 1u;
    uint32_t attended;  // keys some query of the chunk attends
    if constexpr (Mask == 0) {
      attended = tail;
    } else if constexpr (Mask == 1) {
      attended = mask_bits(g.mask + j0, nk);
    } else {
      attended = 0;
      for (int j = 0; j < nk; ++j) lanes[j] = 0;
      for (int r = 0; r < nq; ++r) {
        const uint32_t bits = mask_bits(g.mask + (i0 + r) * g.tk + j0, nk);
        for (uint32_t b = bits; b; b &= b - 1) lanes[__builtin_ctz(b)] |= 1u << r;
        attended |= bits;
      }
    }
    if (!attended) continue;
    auto key_lanes = [&](int j, int q) {
      return kPerQuery ? lane_mask((lanes[j] >> (8 * q)) & 0xffu) : chunk_lanes[q];
    };

    // Scaled scores of the attended keys, NK at a time (past nk the last key stands in; its results are unused).
    __m256 top[QG];
    for (int q = 0; q < QG; ++q) top[q] = m[q];
    for (int t0 = 0; t0 < nk; t0 += NK) {
      const uint32_t here = (attended >> t0) & ((1u << NK) - 1u);
      if (!here) continue;
      const float* krow[NK];
      for (int t = 0; t < NK; ++t) krow[t] = key_row(g, j0 + std::min(t0 + t, nk - 1)) + h * D;
      __m256 s[NK][QG];
      qk_tile<D, QG, NK>(&qt[0][0], krow, s);
      for (int t = 0; t < NK; ++t) {
        if (!((here >> t) & 1u)) continue;
        for (int q = 0; q < QG; ++q) {
          const __m256 st = _mm256_mul_ps(s[t][q], scale);
          _mm256_store_ps(&pt[t0 + t][8 * q], st);
          // max takes its second operand when one is NaN: a NaN score is never the maximum.
          top[q] = _mm256_blendv_ps(top[q], _mm256_max_ps(st, top[q]), key_lanes(t0 + t, q));
        }
      }
    }
    // alpha = exp(m_old - m_new), exactly 1 where the maximum did not move (also -inf to -inf); then
    // p = exp(s - m_new), exactly 0 in the lanes of queries that do not attend the key.
    __m256 block_sum[QG];
    for (int q = 0; q < QG; ++q) {
      const __m256 same = _mm256_cmp_ps(m[q], top[q], _CMP_EQ_OQ);
      _mm256_store_ps(alpha + 8 * q, _mm256_blendv_ps(exp_ps(_mm256_sub_ps(m[q], top[q])), one, same));
      m[q] = top[q];
      block_sum[q] = _mm256_setzero_ps();
    }
    for (uint32_t keys = attended; keys; keys &= keys - 1) {
      const int j = __builtin_ctz(keys);
      for (int q = 0; q < QG; ++q) {
        const __m256 p = _mm256_and_ps(key_lanes(j, q), exp_ps(_mm256_sub_ps(_mm256_load_ps(&pt[j][8 * q]), m[q])));
        _mm256_store_ps(&pt[j][8 * q], p);
        block_sum[q] = _mm256_add_ps(block_sum[q], p);
      }
      any |= kPerQuery ? lanes[j] : queries;
      const float* src = value_row(g, j0 + j) + h * D;
      for (int c = 0; c < ND; ++c) _mm256_store_ps(vb[j] + 8 * c, _mm256_loadu_ps(src + 8 * c));
    }
    for (int q = 0; q < QG; ++q) sum[q] = _mm256_fmadd_ps(sum[q], _mm256_load_ps(alpha + 8 * q), block_sum[q]);

    for (int r0 = 0; r0 < nq; r0 += 2) {
      if (nq - r0 >= 2)
        pv_rows<2, ND, D, QW, kPerQuery>(acc[r0], D, pt, alpha, lanes, &vb[0][0], attended, r0);
      else
        pv_rows<1, ND, D, QW, kPerQuery>(acc[r0], D, pt, alpha, lanes, &vb[0][0], attended, r0);
    }
  }

  // out = acc / sum, or zeros for a query that attended no key (its accumulator is still zero).
  alignas(32) float total[QW];
  for (int q = 0; q < QG; ++q) _mm256_store_ps(total + 8 * q, sum[q]);
  for (int r = 0; r < nq; ++r) {
    const __m256 t = _mm256_set1_ps((any >> r) & 1u ? total[r] : 1.0f);
    float* o = g.out + (i0 + r) * g.ldo + h * D;
    for (int c = 0; c < ND; ++c) _mm256_storeu_ps(o + 8 * c, _mm256_div_ps(_mm256_load_ps(acc[r] + 8 * c), t));
  }
}

// One head: chunks of up to kQc queries, a chunk of at most 8 with one ymm of query lanes.
template <int ND, int Mask>
void attention_head(const AttentionArgs& g, int64_t h) {
  for (int64_t i0 = 0; i0 < g.tq; i0 += kQc) {
    const int nq = static_cast<int>(std::min<int64_t>(kQc, g.tq - i0));
    if (nq > 8)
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
  if (g.head_dim % 16 != 0 || g.head_dim > 8 * kMaxNd || g.head_dim <= 0) return portable::attention(g);
  switch (g.head_dim / 16) {
    case 1: return attention_heads<2>(g);
    case 2: return attention_heads<4>(g);
    case 3: return attention_heads<6>(g);
    case 4: return attention_heads<8>(g);
    case 5: return attention_heads<10>(g);
    case 6: return attention_heads<12>(g);
    case 7: return attention_heads<14>(g);
    default: return attention_heads<16>(g);
  }
}

}  // namespace wam::kernels::avx2
