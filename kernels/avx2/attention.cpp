// f32_attention_online__avx2: out = softmax(scale q k^T [masked]) v per head, for heads [head_begin, head_end),
// fused and single-pass (flash-attention style): no [tq, tk] score matrix, no second pass over the keys.
//
// The avx512 kernel's scheme in ymm: per head, keys go in blocks of kKb (8, one ymm of scores), each packed
// once per chunk of up to kQc (64) queries into an L1-resident stack copy, K transposed (see attention_head);
// the chunk's queries then pass over it in tiles of kQt (8). QK, 4 queries at a time: per head dimension, one
// ymm of the transposed block and 4 broadcast query elements feed 4 FMAs (two chains each, even and odd
// dimensions), so a query's 8 scores come out in one ymm with no horizontal reduction (qk_scores). The online
// softmax keeps, per query, the running maximum m (NaN and masked lanes left out of it), p = exp(s - m)
// (masked lanes exactly 0), 8 lane-wise running sums, and rescales them and the P.V accumulator by
// alpha = exp(m_old - m) (exactly 1 when the maximum did not move). P.V runs in register tiles of up to 2
// queries x 4 ymm (32 columns): per key, 4 value loads and 2 broadcasts feed 8 FMAs; between key blocks the
// accumulators wait in the query's output row.
//
// Masks: key blocks that no query of the chunk attends are skipped, and so are value rows that none attends;
// with a per-query mask, a key attended by only some queries is blended in only where attended, so a masked
// (query, key) pair takes no part whatever its k or v rows hold. A query whose keys are all masked gets zeros;
// a NaN in an attended q, k or v row reaches the outputs it feeds. Every query's result is one fixed sequence
// of operations over its keys in increasing order, whatever the head range, its chunk or tile or their other
// queries, so any split of the heads gives the same bytes.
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

constexpr int kKb = 8;      // keys per block: one ymm of scores
constexpr int kQc = 64;     // queries per chunk (their softmax state on the stack)
constexpr int kQt = 8;      // queries per tile (QK goes 4 at a time, P.V 2)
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

// The unscaled scores of NQ queries (rows q[0..NQ)) against the block's 8 keys, from the transposed packed
// block kt ([D][8]: row c holds dimension c of the 8 keys): s[t] lane j = q_t . k_j. Per dimension, one row of
// kt and NQ broadcast query elements feed NQ FMAs; no horizontal reduction. Each score accumulates the even and
// the odd dimensions in two chains added at the end: the same operations whatever the query's or key's position.
template <int D, int NQ>
inline void qk_scores(const float* const* q, const float* kt, __m256* s) {
  __m256 even[NQ], odd[NQ];
  const __m256 k0 = _mm256_load_ps(kt), k1 = _mm256_load_ps(kt + 8);
  for (int t = 0; t < NQ; ++t) {
    even[t] = _mm256_mul_ps(_mm256_broadcast_ss(q[t]), k0);
    odd[t] = _mm256_mul_ps(_mm256_broadcast_ss(q[t] + 1), k1);
  }
#pragma GCC unroll 4
  for (int c = 2; c < D; c += 2) {
    const __m256 ke = _mm256_load_ps(kt + 8 * c), ko = _mm256_load_ps(kt + 8 * c + 8);
    for (int t = 0; t < NQ; ++t) {
      even[t] = _mm256_fmadd_ps(_mm256_broadcast_ss(q[t] + c), ke, even[t]);
      odd[t] = _mm256_fmadd_ps(_mm256_broadcast_ss(q[t] + c + 1), ko, odd[t]);
    }
  }
  for (int t = 0; t < NQ; ++t) s[t] = _mm256_add_ps(even[t], odd[t]);
}

// The maximum of the 8 lanes (none NaN), in every lane.
inline __m256 max_all(__m256 v) {
  v = _mm256_max_ps(v, _mm256_permute2f128_ps(v, v, 1));
  v = _mm256_max_ps(v, _mm256_permute_ps(v, 0x4e));
  return _mm256_max_ps(v, _mm256_permute_ps(v, 0xb1));
}

// The nonzero bytes of mask[0, n) as bits (n <= 8).
inline uint32_t mask_bits(const uint8_t* mask, int n) {
  uint64_t word = 0;
  if (n == 8)
    std::memcpy(&word, mask, 8);
  else
    std::memcpy(&word, mask, static_cast<size_t>(n));
  const __m128i b = _mm_cvtsi64_si128(static_cast<long long>(word));
  const uint32_t zero = static_cast<uint32_t>(_mm_movemask_epi8(_mm_cmpeq_epi8(b, _mm_setzero_si128())));
  return ~zero & ((1u << n) - 1u);
}

// Lane j all ones where bit j of bits is set.
inline __m256 lane_mask(uint32_t bits) {
  const __m256i lane = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
  return _mm256_castsi256_ps(_mm256_cmpeq_epi32(_mm256_and_si256(_mm256_set1_epi32(static_cast<int>(bits)), lane), lane));
}

// P.V for one tile: NT queries x CG ymm of output columns. The accumulator rows (acc, row stride lda) are
// rescaled by alpha and get p[r][j] v[j] for every key j in keys; v points at the tile's first column of the
// packed block's first value row. With PerQuery, only the keys in valid[r] are added to row r.
template <int NT, int CG, int D, bool PerQuery>
inline void pv_tile(float* acc, int64_t lda, const float (*p)[kKb], const float* alpha, const uint32_t* valid,
                    const float* v, uint32_t keys) {
  __m256 o[NT][CG];
  for (int r = 0; r < NT; ++r) {
    const __m256 al = _mm256_set1_ps(alpha[r]);
    for (int c = 0; c < CG; ++c) o[r][c] = _mm256_mul_ps(_mm256_loadu_ps(acc + r * lda + 8 * c), al);
  }
  for (; keys; keys &= keys - 1) {
    const int j = __builtin_ctz(keys);
    const float* vr = v + j * D;
    __m256 vv[CG];
    for (int c = 0; c < CG; ++c) vv[c] = _mm256_load_ps(vr + 8 * c);
    for (int r = 0; r < NT; ++r) {
      const __m256 pr = _mm256_set1_ps(p[r][j]);
      if constexpr (PerQuery) {
        const __m256 take = _mm256_castsi256_ps(_mm256_set1_epi32(-static_cast<int>((valid[r] >> j) & 1u)));
        for (int c = 0; c < CG; ++c) o[r][c] = _mm256_blendv_ps(o[r][c], _mm256_fmadd_ps(vv[c], pr, o[r][c]), take);
      } else {
        for (int c = 0; c < CG; ++c) o[r][c] = _mm256_fmadd_ps(vv[c], pr, o[r][c]);
      }
    }
  }
  for (int r = 0; r < NT; ++r)
    for (int c = 0; c < CG; ++c) _mm256_storeu_ps(acc + r * lda + 8 * c, o[r][c]);
}

// P.V for NT queries over all ND ymm of the head, 4 ymm (32 columns) at a time.
template <int NT, int ND, int D, bool PerQuery>
inline void pv_rows(float* acc, int64_t lda, const float (*p)[kKb], const float* alpha, const uint32_t* valid,
                    const float* v, uint32_t keys) {
  pv_tile<NT, (ND >= 4 ? 4 : ND), D, PerQuery>(acc, lda, p, alpha, valid, v, keys);
  if constexpr (ND > 4) pv_rows<NT, ND - 4, D, PerQuery>(acc + 32, lda, p, alpha, valid, v + 32, keys);
}

// One head, head_dim = 8 ND. Mask: 0 none, 1 per key, 2 per query.
//
// Loop order: chunks of up to kQc queries -> key blocks -> tiles of kQt queries. A key block's K rows are first
// transposed into kt and its V rows copied into vb, on the stack: at the usual strides (multiples of 4 KiB)
// the rows of a block map to the same L1 sets and would evict each other (and the query rows) between
// queries; packed, they are distinct lines that every query of the chunk reuses from L1, each row packed once
// per chunk. The chunk's unnormalized P.V accumulators live in its output rows (finished in place at the end);
// its running maxima and sums on the stack.
template <int ND, int Mask>
void attention_head(const AttentionArgs& g, int64_t h) {
  constexpr int D = 8 * ND;
  constexpr bool kPerQuery = Mask == 2;
  const float inf = std::numeric_limits<float>::infinity();
  const __m256 scale = _mm256_set1_ps(g.scale);
  const __m256 minus_inf = _mm256_set1_ps(-inf);
  alignas(32) float kt[D][kKb];  // the block's key rows, packed and transposed
  alignas(32) float vb[kKb][D];  // its value rows (only the attended ones are copied)
  for (int64_t i0 = 0; i0 < g.tq; i0 += kQc) {
    const int nq = static_cast<int>(std::min<int64_t>(kQc, g.tq - i0));
    float* out = g.out + i0 * g.ldo + h * D;
    alignas(32) float sum[kQc][8];  // running sums of p, lane-wise
    float m[kQc];                   // running maxima
    uint32_t valid[kQc];
    bool any[kQc];
    for (int r = 0; r < nq; ++r) {
      for (int c = 0; c < ND; ++c) _mm256_storeu_ps(out + r * g.ldo + 8 * c, _mm256_setzero_ps());
      _mm256_store_ps(sum[r], _mm256_setzero_ps());
      m[r] = -inf;
      any[r] = false;
    }

    for (int64_t j0 = 0; j0 < g.tk; j0 += kKb) {
      const int nk = static_cast<int>(std::min<int64_t>(kKb, g.tk - j0));
      const uint32_t tail = (1u << nk) - 1u;
      uint32_t attended = 0;  // keys some query of the chunk attends
      if constexpr (Mask == 0) {
        for (int r = 0; r < nq; ++r) valid[r] = tail;
      } else if constexpr (Mask == 1) {
        const uint32_t bits = mask_bits(g.mask + j0, nk);
        for (int r = 0; r < nq; ++r) valid[r] = bits;
      } else {
        for (int r = 0; r < nq; ++r) valid[r] = mask_bits(g.mask + (i0 + r) * g.tk + j0, nk);
      }
      for (int r = 0; r < nq; ++r) attended |= valid[r];
      if (!attended) continue;

      // Pack the block, K transposed; past tk the last key stands in for K (its lanes are masked).
      {
        const float* krow[kKb];
        for (int j = 0; j < kKb; ++j) krow[j] = key_row(g, j0 + std::min(j, nk - 1)) + h * D;
        for (int c = 0; c < ND; ++c) {
          __m256 r[8];
          for (int j = 0; j < kKb; ++j) r[j] = _mm256_loadu_ps(krow[j] + 8 * c);
          transpose8(r);
          for (int i = 0; i < 8; ++i) _mm256_store_ps(kt[8 * c + i], r[i]);
        }
      }
      for (uint32_t keys = attended; keys; keys &= keys - 1) {
        const int j = __builtin_ctz(keys);
        const float* src = value_row(g, j0 + j) + h * D;
        for (int c = 0; c < ND; ++c) _mm256_store_ps(vb[j] + 8 * c, _mm256_loadu_ps(src + 8 * c));
      }

      for (int r0 = 0; r0 < nq; r0 += kQt) {
        const int nt = std::min(kQt, nq - r0);
        // Scores of the tile, 4 queries at a time (a short group repeats its last query; the extra results are
        // not used).
        __m256 st[kQt];
        for (int t0 = 0; t0 < nt; t0 += 4) {
          const float* qrow[4];
          for (int t = 0; t < 4; ++t) qrow[t] = g.q + (i0 + r0 + std::min(t0 + t, nt - 1)) * g.ldq + h * D;
          qk_scores<D, 4>(qrow, &kt[0][0], st + t0);
        }
        // The online softmax step of each query; m_old / m_new gather the tile's maxima in lanes 0..nt-1.
        alignas(32) float p[kQt][kKb];  // the tile's probabilities for this block
        __m256 m_old = _mm256_setzero_ps(), m_new = _mm256_setzero_ps();
        for (int t = 0; t < nt; ++t) {
          const int r = r0 + t;
          const __m256 lane = lane_mask(1u << t);
          const __m256 old = _mm256_set1_ps(m[r]);
          m_old = _mm256_blendv_ps(m_old, old, lane);
          m_new = _mm256_blendv_ps(m_new, old, lane);
          if (!valid[r]) continue;  // (per-query masks only) nothing of this block for query r
          const __m256 s = _mm256_mul_ps(st[t], scale);
          const __m256 ok = lane_mask(valid[r]);
          const __m256 ordered = _mm256_and_ps(ok, _mm256_cmp_ps(s, s, _CMP_ORD_Q));
          const __m256 top = _mm256_max_ps(old, max_all(_mm256_blendv_ps(minus_inf, s, ordered)));
          m[r] = _mm256_cvtss_f32(top);
          m_new = _mm256_blendv_ps(m_new, top, lane);
          _mm256_store_ps(p[t], _mm256_and_ps(ok, exp_ps(_mm256_sub_ps(s, top))));
          any[r] = true;
        }
        // alpha = exp(m_old - m_new), exactly 1 where the maximum did not move (also -inf to -inf).
        alignas(32) float alpha[8];
        const __m256 same = _mm256_cmp_ps(m_old, m_new, _CMP_EQ_OQ);
        _mm256_store_ps(alpha, _mm256_blendv_ps(exp_ps(_mm256_sub_ps(m_old, m_new)), _mm256_set1_ps(1.0f), same));
        for (int t = 0; t < nt; ++t)
          if (valid[r0 + t])
            _mm256_store_ps(sum[r0 + t], _mm256_fmadd_ps(_mm256_load_ps(sum[r0 + t]), _mm256_set1_ps(alpha[t]), _mm256_load_ps(p[t])));

        for (int t0 = 0; t0 < nt; t0 += 2) {
          float* acc = out + (r0 + t0) * g.ldo;
          if (nt - t0 >= 2)
            pv_rows<2, ND, D, kPerQuery>(acc, g.ldo, p + t0, alpha + t0, valid + r0 + t0, &vb[0][0], attended);
          else
            pv_rows<1, ND, D, kPerQuery>(acc, g.ldo, p + t0, alpha + t0, valid + r0 + t0, &vb[0][0], attended);
        }
      }
    }

    // out = acc / sum, or zeros for a query that attended no key (its accumulator is still zero).
    for (int r = 0; r < nq; ++r) {
      if (!any[r]) continue;
      float* o = out + r * g.ldo;
      const __m256 total = _mm256_set1_ps(hsum_ps(_mm256_load_ps(sum[r])));
      for (int c = 0; c < ND; ++c) _mm256_storeu_ps(o + 8 * c, _mm256_div_ps(_mm256_loadu_ps(o + 8 * c), total));
    }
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
