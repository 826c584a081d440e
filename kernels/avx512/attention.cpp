// f32_attention_online__avx512: out = softmax(scale q k^T [masked]) v per head, for heads [head_begin, head_end),
// fused and single-pass (flash-attention style): no [tq, tk] score matrix, no second pass over the keys.
//
// Per head, keys go in blocks of kKb (16, one zmm of scores), each packed once per chunk of up to kQc (64)
// queries into an L1-resident stack copy, K transposed (see attention_head); the chunk's queries then pass
// over it in tiles of kQt (8). QK: per head dimension, one zmm of the transposed block (that dimension of the
// 16 keys) and 8 broadcast query elements feed 8 FMAs, so the 16 scores of a query come out in one zmm with
// no horizontal reduction (qk_scores). Then the online softmax: the block's maximum (NaN and masked lanes
// left out) updates the query's running maximum m, p = exp(s - m) (masked lanes exactly 0), and the running
// sum (16 lane-wise partial sums) and the P.V accumulator are rescaled by alpha = exp(m_old - m) (exactly 1
// when the maximum did not move). P.V runs in register tiles of up to 4 queries x 4 zmm (64 output columns):
// per key, 4 value loads and 4 broadcasts feed 16 FMAs; between key blocks the accumulators wait in the
// query's output row.
//
// Masks: key blocks that no query of the chunk attends are skipped, and so are value rows that none attends
// (never read); with a per-query mask, a key attended by only some queries is added with a masked FMA, so a
// masked (query, key) pair takes no part at all, whatever its k or v rows hold. A query whose keys are all
// masked gets zeros; a NaN in an attended q, k or v row reaches the outputs it feeds (a NaN score is not the
// maximum, its exp is NaN). Every query's result is one fixed sequence of operations over its keys in
// increasing order, whatever the head range, the chunk or tile it falls in or their other queries, so any
// split of the heads gives the same bytes.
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

constexpr int kKb = 16;    // keys per block: one zmm of scores
constexpr int kQc = 64;    // queries per chunk (their softmax state on the stack)
constexpr int kQt = 8;     // queries per tile (QK and P.V go 4 at a time)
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

// The maximum of the 16 lanes (none NaN), in every lane.
inline __m512 max_all(__m512 v) {
  v = _mm512_maskz_max_ps(kAll, v, _mm512_maskz_shuffle_f32x4(kAll, v, v, 0x4e));
  v = _mm512_maskz_max_ps(kAll, v, _mm512_maskz_shuffle_f32x4(kAll, v, v, 0xb1));
  v = _mm512_maskz_max_ps(kAll, v, _mm512_maskz_permute_ps(kAll, v, 0x4e));
  return _mm512_maskz_max_ps(kAll, v, _mm512_maskz_permute_ps(kAll, v, 0xb1));
}

// The nonzero bytes of mask[0, n) as bits (n <= 16).
inline __mmask16 mask_bits(const uint8_t* mask, __mmask16 tail) {
  const __m128i b = _mm_maskz_loadu_epi8(tail, mask);
  return _mm_test_epi8_mask(b, b);
}

// The unscaled scores of NQ queries (rows q[0..NQ)) against the block's 16 keys, from the transposed packed
// block kt ([D][16]: row c holds dimension c of the 16 keys): s[t] lane j = q_t . k_j. Per dimension, one row
// of kt and NQ broadcast query elements feed NQ FMAs; no horizontal reduction. Each score accumulates the even
// and the odd dimensions in two chains (enough independent FMAs to cover the latency) added at the end: the
// same operations whatever the query's or key's position.
template <int D, int NQ>
inline void qk_scores(const float* const (&q)[NQ], const float* kt, __m512 (&s)[NQ]) {
  __m512 even[NQ], odd[NQ];
  const __m512 k0 = _mm512_load_ps(kt), k1 = _mm512_load_ps(kt + 16);
  for (int t = 0; t < NQ; ++t) {
    even[t] = _mm512_mul_ps(_mm512_set1_ps(q[t][0]), k0);
    odd[t] = _mm512_mul_ps(_mm512_set1_ps(q[t][1]), k1);
  }
#pragma GCC unroll 8
  for (int c = 2; c < D; c += 2) {
    const __m512 ke = _mm512_load_ps(kt + 16 * c), ko = _mm512_load_ps(kt + 16 * c + 16);
    for (int t = 0; t < NQ; ++t) {
      even[t] = _mm512_fmadd_ps(_mm512_set1_ps(q[t][c]), ke, even[t]);
      odd[t] = _mm512_fmadd_ps(_mm512_set1_ps(q[t][c + 1]), ko, odd[t]);
    }
  }
  for (int t = 0; t < NQ; ++t) s[t] = _mm512_add_ps(even[t], odd[t]);
}

// P.V for one tile: NT queries x CG zmm of output columns. The accumulator rows (acc, row stride lda) are
// rescaled by alpha and get p[r][j] v[j] for every key j in keys (bits of the block); v points at the tile's
// first column of the packed block's first value row. With PerQuery, only the keys in valid[r] are added to row r.
template <int NT, int CG, int D, bool PerQuery>
inline void pv_tile(float* acc, int64_t lda, const float (*p)[kKb], const float* alpha, const __mmask16* valid,
                    const float* v, uint32_t keys) {
  __m512 o[NT][CG];
  for (int r = 0; r < NT; ++r) {
    const __m512 al = _mm512_set1_ps(alpha[r]);
    for (int c = 0; c < CG; ++c) o[r][c] = _mm512_mul_ps(_mm512_loadu_ps(acc + r * lda + 16 * c), al);
  }
  for (; keys; keys &= keys - 1) {
    const int j = __builtin_ctz(keys);
    const float* vr = v + j * D;
    __m512 vv[CG];
    for (int c = 0; c < CG; ++c) vv[c] = _mm512_load_ps(vr + 16 * c);
    for (int r = 0; r < NT; ++r) {
      const __m512 pr = _mm512_set1_ps(p[r][j]);
      if constexpr (PerQuery) {
        const __mmask16 take = static_cast<__mmask16>(-static_cast<int>((valid[r] >> j) & 1u));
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
template <int NT, int ND, int D, bool PerQuery>
inline void pv_rows(float* acc, int64_t lda, const float (*p)[kKb], const float* alpha, const __mmask16* valid,
                    const float* v, uint32_t keys) {
  pv_tile<NT, (ND >= 4 ? 4 : ND), D, PerQuery>(acc, lda, p, alpha, valid, v, keys);
  if constexpr (ND > 4) pv_rows<NT, ND - 4, D, PerQuery>(acc + 64, lda, p, alpha, valid, v + 64, keys);
}

// One head, head_dim = 16 ND. Mask: 0 none, 1 per key, 2 per query.
//
// Loop order: chunks of up to kQc queries -> key blocks -> tiles of kQt queries. A key block's K rows are first
// transposed into kt and its V rows copied into vb, on the stack: at the usual strides (multiples of 4 KiB)
// the 16 rows of a block map to the same L1 sets and would evict each other between queries; packed, they
// are 16 KiB of distinct lines that every query of the chunk reuses from L1, and each row is packed once per
// chunk (64 x 16 shuffles of transpose per key block: less than a horizontal reduction per query would
// cost). The chunk's unnormalized P.V accumulators live in its output rows (finished in place at the end);
// its running maxima and sums on the stack.
template <int ND, int Mask>
void attention_head(const AttentionArgs& g, int64_t h) {
  constexpr int D = 16 * ND;
  constexpr bool kPerQuery = Mask == 2;
  const float inf = std::numeric_limits<float>::infinity();
  const __m512 scale = _mm512_set1_ps(g.scale);
  alignas(64) float kt[D][kKb];  // the block's key rows, packed and transposed
  alignas(64) float vb[kKb][D];  // its value rows (only the attended ones are copied)
  for (int64_t i0 = 0; i0 < g.tq; i0 += kQc) {
    const int nq = static_cast<int>(std::min<int64_t>(kQc, g.tq - i0));
    float* out = g.out + i0 * g.ldo + h * D;
    alignas(64) float sum[kQc][16];  // running sums of p, lane-wise
    float m[kQc];                    // running maxima
    __mmask16 valid[kQc];
    bool any[kQc];
    for (int r = 0; r < nq; ++r) {
      for (int c = 0; c < ND; ++c) _mm512_storeu_ps(out + r * g.ldo + 16 * c, _mm512_setzero_ps());
      _mm512_store_ps(sum[r], _mm512_setzero_ps());
      m[r] = -inf;
      any[r] = false;
    }

    for (int64_t j0 = 0; j0 < g.tk; j0 += kKb) {
      const int nk = static_cast<int>(std::min<int64_t>(kKb, g.tk - j0));
      const __mmask16 tail = static_cast<__mmask16>((1u << nk) - 1u);
      uint32_t attended = 0;  // keys some query of the chunk attends
      if constexpr (Mask == 0) {
        for (int r = 0; r < nq; ++r) valid[r] = tail;
      } else if constexpr (Mask == 1) {
        const __mmask16 bits = mask_bits(g.mask + j0, tail);
        for (int r = 0; r < nq; ++r) valid[r] = bits;
      } else {
        for (int r = 0; r < nq; ++r) valid[r] = mask_bits(g.mask + (i0 + r) * g.tk + j0, tail);
      }
      for (int r = 0; r < nq; ++r) attended |= valid[r];
      if (!attended) continue;

      // Pack the block, K transposed; past tk the last key stands in for K (its lanes are masked).
      {
        const float* krow[kKb];
        for (int j = 0; j < kKb; ++j) krow[j] = key_row(g, j0 + std::min(j, nk - 1)) + h * D;
        for (int c = 0; c < ND; ++c) {
          __m512 r[16];
          for (int j = 0; j < kKb; ++j) r[j] = _mm512_loadu_ps(krow[j] + 16 * c);
          transpose16(r);
          for (int i = 0; i < 16; ++i) _mm512_store_ps(kt[16 * c + i], r[i]);
        }
      }
      for (uint32_t keys = attended; keys; keys &= keys - 1) {
        const int j = __builtin_ctz(keys);
        const float* src = value_row(g, j0 + j) + h * D;
        for (int c = 0; c < ND; ++c) _mm512_store_ps(vb[j] + 16 * c, _mm512_loadu_ps(src + 16 * c));
      }

      for (int r0 = 0; r0 < nq; r0 += kQt) {
        const int nt = std::min(kQt, nq - r0);
        // Scores of the tile (a short tile repeats its last query; the extra results are not used).
        __m512 st[kQt];
        {
          const float* qrow[kQt];
          for (int t = 0; t < kQt; ++t) qrow[t] = g.q + (i0 + r0 + std::min(t, nt - 1)) * g.ldq + h * D;
          qk_scores<D, kQt>(qrow, &kt[0][0], st);
        }
        // The online softmax step of each query; m_old / m_new gather the tile's maxima in lanes 0..nt-1.
        alignas(64) float p[kQt][kKb];  // the tile's probabilities for this block
        __m512 m_old = _mm512_setzero_ps(), m_new = _mm512_setzero_ps();
        for (int t = 0; t < nt; ++t) {
          const int r = r0 + t;
          const __mmask16 lane = static_cast<__mmask16>(1u << t);
          const __m512 old = _mm512_set1_ps(m[r]);
          m_old = _mm512_mask_mov_ps(m_old, lane, old);
          m_new = _mm512_mask_mov_ps(m_new, lane, old);
          if (!valid[r]) continue;  // (per-query masks only) nothing of this block for query r
          const __m512 s = _mm512_mul_ps(st[t], scale);
          const __mmask16 ordered = _mm512_mask_cmp_ps_mask(valid[r], s, s, _CMP_ORD_Q);
          const __m512 top = _mm512_maskz_max_ps(kAll, old, max_all(_mm512_mask_mov_ps(_mm512_set1_ps(-inf), ordered, s)));
          m[r] = _mm512_cvtss_f32(top);
          m_new = _mm512_mask_mov_ps(m_new, lane, top);
          _mm512_store_ps(p[t], _mm512_maskz_mov_ps(valid[r], exp_ps(_mm512_sub_ps(s, top))));
          any[r] = true;
        }
        // alpha = exp(m_old - m_new), exactly 1 where the maximum did not move (also -inf to -inf).
        alignas(64) float alpha[16];
        const __mmask16 same = _mm512_cmp_ps_mask(m_old, m_new, _CMP_EQ_OQ);
        _mm512_store_ps(alpha, _mm512_mask_blend_ps(same, exp_ps(_mm512_sub_ps(m_old, m_new)), _mm512_set1_ps(1.0f)));
        for (int t = 0; t < nt; ++t)
          if (valid[r0 + t])
            _mm512_store_ps(sum[r0 + t], _mm512_fmadd_ps(_mm512_load_ps(sum[r0 + t]), _mm512_set1_ps(alpha[t]), _mm512_load_ps(p[t])));

        for (int t0 = 0; t0 < nt; t0 += 4) {
          float* acc = out + (r0 + t0) * g.ldo;
          const float(*pt)[kKb] = p + t0;
          const __mmask16* vt = valid + r0 + t0;
          switch (std::min(4, nt - t0)) {
            case 4: pv_rows<4, ND, D, kPerQuery>(acc, g.ldo, pt, alpha + t0, vt, &vb[0][0], attended); break;
            case 3: pv_rows<3, ND, D, kPerQuery>(acc, g.ldo, pt, alpha + t0, vt, &vb[0][0], attended); break;
            case 2: pv_rows<2, ND, D, kPerQuery>(acc, g.ldo, pt, alpha + t0, vt, &vb[0][0], attended); break;
            default: pv_rows<1, ND, D, kPerQuery>(acc, g.ldo, pt, alpha + t0, vt, &vb[0][0], attended); break;
          }
        }
      }
    }

    // out = acc / sum, or zeros for a query that attended no key (its accumulator is still zero).
    for (int r = 0; r < nq; ++r) {
      if (!any[r]) continue;
      float* o = out + r * g.ldo;
      const __m512 total = _mm512_set1_ps(hsum_ps(_mm512_load_ps(sum[r])));
      for (int c = 0; c < ND; ++c) _mm512_storeu_ps(o + 16 * c, _mm512_div_ps(_mm512_loadu_ps(o + 16 * c), total));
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
