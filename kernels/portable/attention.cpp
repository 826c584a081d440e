// f32_attention__portable: out = softmax(scale q k^T [masked]) v per head, for heads [head_begin, head_end).
// One query at a time: its scores over all keys go to the scratch row, then the exact maximum is subtracted
// before exp (so nothing overflows), and p v is accumulated straight into the output row, keys in increasing
// order. No [tq, tk] matrix is formed. A query whose keys are all masked gets zeros, as in the reference
// executor; a NaN in an attended q, k or v row reaches the outputs it feeds.
#include <cmath>
#include <limits>

#include "kernels/portable/portable.h"

namespace wam::kernels {

// Room for a block of up to 16 queries' score rows, each padded to a multiple of 16 keys: the portable kernel
// uses one row; SIMD kernels may block queries. Callers size their per-thread scratch with this.
size_t attention_scratch_floats(int64_t tk) { return static_cast<size_t>(16 * ((tk + 15) / 16 * 16)); }

const float* key_row(const AttentionArgs& args, int64_t j) {
  return args.k_tail && j >= args.tk_head ? args.k_tail + (j - args.tk_head) * args.ldk : args.k + j * args.ldk;
}

const float* value_row(const AttentionArgs& args, int64_t j) {
  return args.v_tail && j >= args.tk_head ? args.v_tail + (j - args.tk_head) * args.ldv : args.v + j * args.ldv;
}

namespace portable {
namespace {

// Eight interleaved partial sums (vectorizable, and a fixed order), then the tail.
inline float dot(const float* a, const float* b, int64_t n) {
  float s[8] = {};
  int64_t i = 0;
  for (; i + 8 <= n; i += 8)
    for (int l = 0; l < 8; ++l) s[l] += a[i + l] * b[i + l];
  float tail = 0.0f;
  for (; i < n; ++i) tail += a[i] * b[i];
  return (((s[0] + s[1]) + (s[2] + s[3])) + ((s[4] + s[5]) + (s[6] + s[7]))) + tail;
}

}  // namespace

void attention(const AttentionArgs& args) {
  const int64_t d = args.head_dim, tk = args.tk;
  float* scores = args.scratch;
  for (int64_t h = args.head_begin; h < args.head_end; ++h)
    for (int64_t i = 0; i < args.tq; ++i) {
      const float* q = args.q + i * args.ldq + h * d;
      const uint8_t* mask = args.mask ? args.mask + (args.mask_per_query ? i * tk : 0) : nullptr;
      float top = -std::numeric_limits<float>::infinity();
      int64_t attended = 0;
      for (int64_t j = 0; j < tk; ++j) {
        if (mask && !mask[j]) continue;
        const float s = dot(q, key_row(args, j) + h * d, d) * args.scale;
        scores[j] = s;
        top = s > top ? s : top;  // a NaN score is not the maximum; it reaches the output through its exp
        ++attended;
      }
      float* o = args.out + i * args.ldo + h * d;
      for (int64_t c = 0; c < d; ++c) o[c] = 0.0f;
      if (attended == 0) continue;
      float total = 0.0f;
      for (int64_t j = 0; j < tk; ++j) {
        if (mask && !mask[j]) continue;
        const float p = std::exp(scores[j] - top);
        total += p;
        const float* v = value_row(args, j) + h * d;
        for (int64_t c = 0; c < d; ++c) o[c] += p * v[c];
      }
      for (int64_t c = 0; c < d; ++c) o[c] /= total;
    }
}

}  // namespace portable
}  // namespace wam::kernels
