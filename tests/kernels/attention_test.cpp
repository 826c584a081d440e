// The attention entry of every ISA's table against the reference executor's Attention: the real action step
// (32 queries over 120 video + 32 action keys, 24 heads of 128; LIBERO's 98 + 32), masks per key and per query, strided q/k/v/out,
// head ranges that must reproduce one whole call bit for bit, fully masked queries and NaN propagation.
#include <gtest/gtest.h>
#include <pthread.h>

#include <cmath>
#include <cstring>
#include <limits>
#include <random>
#include <vector>

#include "kernels/kernels.h"
#include "tests/kernels/kernel_test_util.h"

namespace wam {
namespace {

using kernels::AttentionArgs;
using kernels::Isa;
using kernels::KernelTable;
using testing::all_close;
using testing::random_floats;

enum class MaskKind { none, per_key, per_query };

struct AttnCase {
  int64_t tq, tk, heads, head_dim;
  MaskKind mask;
  bool strided;  // q and out rows padded, k and v interleaved in one [tk, 2 W] buffer (a fused KV projection)
};

const AttnCase kCases[] = {
    {32, 152, 24, 128, MaskKind::none, true},  // the action step: 32 queries over 120 video + 32 action keys
    {120, 120, 4, 128, MaskKind::none, false},
    {32, 129, 4, 128, MaskKind::per_key, true},
    {17, 33, 3, 64, MaskKind::per_query, false},
    {1, 1, 1, 16, MaskKind::none, false},
    {5, 300, 2, 64, MaskKind::none, true},
    {9, 25, 2, 48, MaskKind::per_query, false},  // head_dims whose P.V tiles end in a part tile
    {17, 49, 2, 80, MaskKind::per_key, true},
    {16, 24, 1, 112, MaskKind::none, false},
    // LIBERO's 14 x 28 latent: 98 video tokens, a multiple of no key block (AVX-512 32, AVX2 24) nor of 16.
    {32, 130, 24, 128, MaskKind::none, true},  // the action step: 32 queries over 98 video + 32 action keys
    {98, 98, 4, 128, MaskKind::none, false},   // the video prefix's self-attention
    {32, 130, 4, 32, MaskKind::none, true},    // the small preset's action step
    {98, 98, 4, 32, MaskKind::none, true},
};

constexpr float kSentinel = -12345.5f;

std::string describe(const AttnCase& c) {
  const char* mask = c.mask == MaskKind::none ? "none" : c.mask == MaskKind::per_key ? "[tk]" : "[tq, tk]";
  return ::testing::PrintToString(c.tq) + " queries, " + ::testing::PrintToString(c.tk) + " keys, " + ::testing::PrintToString(c.heads) +
         " x " + ::testing::PrintToString(c.head_dim) + ", mask " + mask + (c.strided ? ", strided" : "");
}

struct AttnProblem {
  AttnCase c;
  int64_t width, ldq, ldk, ldv, ldo;
  std::vector<float> q, kv;       // q [tq, ldq]; k at kv[j * ldk], v at kv[v_offset + j * ldv]
  size_t v_offset;
  std::vector<uint8_t> mask;      // [tk] or [tq, tk], or empty

  AttnProblem(const AttnCase& cs, uint32_t seed) : c(cs), width(cs.heads * cs.head_dim) {
    ldq = c.strided ? width + 8 : width;
    ldo = c.strided ? width + 4 : width;
    ldk = ldv = c.strided ? 2 * width : width;
    v_offset = c.strided ? size_t(width) : size_t(c.tk * width);
    // q spans [-3, 3] so that the scaled scores have a spread of about 1: a softmax that is neither flat nor one-hot.
    q = random_floats(size_t(c.tq * ldq), seed, -3.0f, 3.0f);
    kv = random_floats(size_t(2 * c.tk * width), seed + 1);
    std::mt19937 rng(seed + 2);
    if (c.mask == MaskKind::per_key) {
      mask.resize(size_t(c.tk));
      for (auto& m : mask) m = rng() % 10 < 7 ? 1 : 0;
      mask[0] = 1;
    } else if (c.mask == MaskKind::per_query) {
      mask.resize(size_t(c.tq * c.tk));
      for (auto& m : mask) m = rng() % 10 < 6 ? uint8_t(1 + rng() % 255) : 0;  // any nonzero byte attends
      for (int64_t i = 0; i < c.tq; ++i) mask[size_t(i * c.tk + i % c.tk)] = 1;
    }
  }

  float* k_at(int64_t j) { return kv.data() + j * ldk; }
  float* v_at(int64_t j) { return kv.data() + v_offset + j * ldv; }
  const float* k_at(int64_t j) const { return kv.data() + j * ldk; }
  const float* v_at(int64_t j) const { return kv.data() + v_offset + j * ldv; }
  bool attends(int64_t i, int64_t j) const {
    if (mask.empty()) return true;
    return mask[size_t(c.mask == MaskKind::per_query ? i * c.tk + j : j)] != 0;
  }

  std::vector<float> expected() const {
    std::vector<float> dq(size_t(c.tq * width)), dk(size_t(c.tk * width)), dv(size_t(c.tk * width));
    for (int64_t i = 0; i < c.tq; ++i) std::memcpy(&dq[size_t(i * width)], &q[size_t(i * ldq)], size_t(width) * 4);
    for (int64_t j = 0; j < c.tk; ++j) {
      std::memcpy(&dk[size_t(j * width)], k_at(j), size_t(width) * 4);
      std::memcpy(&dv[size_t(j * width)], v_at(j), size_t(width) * 4);
    }
    std::vector<Tensor> inputs = {Tensor::from_f32({c.tq, width}, dq), Tensor::from_f32({c.tk, width}, dk), Tensor::from_f32({c.tk, width}, dv)};
    if (!mask.empty()) {
      const Shape shape = c.mask == MaskKind::per_query ? Shape{c.tq, c.tk} : Shape{c.tk};
      Tensor m = Tensor::zeros(DType::U8, shape);
      std::memcpy(m.mutable_data_as<uint8_t>(), mask.data(), mask.size());
      inputs.push_back(m);
    }
    return testing::reference_op(Op::Attention, inputs, Attrs().set("heads", double(c.heads)).set("head_dim", double(c.head_dim))).to_f32();
  }

  // out as a [tq, ldo] buffer of sentinels, then one call per head range. With tk_head > 0, keys and values
  // from tk_head on come from a second buffer of the same layout (AttentionArgs::k_tail), and the first
  // buffer's rows from tk_head on are NaN: a kernel that read them would show.
  std::vector<float> run(const KernelTable& t, const std::vector<std::pair<int64_t, int64_t>>& head_ranges, int64_t tk_head = 0) const {
    std::vector<float> head = kv, tail;
    size_t tail_v_offset = 0;
    if (tk_head > 0) {
      const int64_t rest = c.tk - tk_head;
      tail.assign(size_t(2 * rest * width), 0.0f);
      tail_v_offset = c.strided ? size_t(width) : size_t(rest * width);
      for (int64_t j = tk_head; j < c.tk; ++j) {
        std::memcpy(&tail[size_t((j - tk_head) * ldk)], k_at(j), size_t(width) * 4);
        std::memcpy(&tail[tail_v_offset + size_t((j - tk_head) * ldv)], v_at(j), size_t(width) * 4);
        for (int64_t e = 0; e < width; ++e)
          head[size_t(j * ldk + e)] = head[v_offset + size_t(j * ldv + e)] = std::numeric_limits<float>::quiet_NaN();
      }
    }
    std::vector<float> out(size_t(c.tq * ldo), kSentinel);
    // NaN-filled scratch of exactly the contract's size: a kernel that reads scratch it did not write shows.
    std::vector<float> scratch(kernels::attention_scratch_floats(c.tk), std::numeric_limits<float>::quiet_NaN());
    for (const auto& [begin, end] : head_ranges) {
      AttentionArgs a;
      a.tq = c.tq, a.tk = c.tk, a.heads = c.heads, a.head_dim = c.head_dim;
      a.q = q.data(), a.k = head.data(), a.v = head.data() + v_offset;
      a.ldq = ldq, a.ldk = ldk, a.ldv = ldv;
      if (tk_head > 0) a.k_tail = tail.data(), a.v_tail = tail.data() + tail_v_offset, a.tk_head = tk_head;
      a.mask = mask.empty() ? nullptr : mask.data();
      a.mask_per_query = c.mask == MaskKind::per_query;
      a.scale = 1.0f / std::sqrt(float(c.head_dim));
      a.out = out.data(), a.ldo = ldo;
      a.head_begin = begin, a.head_end = end;
      a.scratch = scratch.data();
      t.attention(a);
    }
    return out;
  }

  std::vector<float> dense(const std::vector<float>& out) const {
    std::vector<float> d(size_t(c.tq * width));
    for (int64_t i = 0; i < c.tq; ++i) std::memcpy(&d[size_t(i * width)], &out[size_t(i * ldo)], size_t(width) * 4);
    return d;
  }

  ::testing::AssertionResult padding_untouched(const std::vector<float>& out) const {
    for (int64_t i = 0; i < c.tq; ++i)
      for (int64_t j = width; j < ldo; ++j)
        if (out[size_t(i * ldo + j)] != kSentinel) return ::testing::AssertionFailure() << "wrote out[" << i << ", " << j << "] past the heads";
    return ::testing::AssertionSuccess();
  }
};

class AttentionTest : public ::testing::TestWithParam<Isa> {
 protected:
  const KernelTable& table() const { return kernels::kernel_table(GetParam()); }
};

TEST_P(AttentionTest, MatchesReference) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  uint32_t seed = 1;
  for (const AttnCase& c : kCases) {
    SCOPED_TRACE(describe(c));
    const AttnProblem p(c, 100 * seed++);
    const std::vector<float> out = p.run(table(), {{0, c.heads}});
    EXPECT_TRUE(p.padding_untouched(out));
    EXPECT_TRUE(all_close(p.dense(out), p.expected(), testing::kAtol, testing::kRtol));
  }
}

// Splitting the heads at any point (and one call per head) gives the bytes of one whole call; a range writes
// only its own heads.
TEST_P(AttentionTest, HeadRangesGiveSameBytes) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  for (const AttnCase& c : kCases) {
    if (c.heads == 1) continue;
    SCOPED_TRACE(describe(c));
    const AttnProblem p(c, 7);
    const std::vector<float> whole = p.run(table(), {{0, c.heads}});
    for (int64_t split = 1; split < c.heads; ++split) {
      const std::vector<float> right = p.run(table(), {{split, c.heads}});
      for (int64_t i = 0; i < c.tq; ++i)
        for (int64_t j = 0; j < split * c.head_dim; ++j)
          ASSERT_EQ(right[size_t(i * p.ldo + j)], kSentinel) << "heads [" << split << ", " << c.heads << ") wrote column " << j;
      const std::vector<float> both = p.run(table(), {{split, c.heads}, {0, split}});
      ASSERT_EQ(std::memcmp(both.data(), whole.data(), whole.size() * sizeof(float)), 0) << "split at head " << split;
    }
    std::vector<std::pair<int64_t, int64_t>> each;
    for (int64_t h = c.heads; h-- > 0;) each.push_back({h, h + 1});
    const std::vector<float> per_head = p.run(table(), each);
    ASSERT_EQ(std::memcmp(per_head.data(), whole.data(), whole.size() * sizeof(float)), 0) << "one call per head";
  }
}

// Keys and values given in two parts (the action step's 120 cached video keys and its 32 action keys) give the
// bytes of the concatenated call, wherever the parts meet.
TEST_P(AttentionTest, TwoPartKeysGiveSameBytes) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  for (const AttnCase& c : kCases) {
    if (c.tk < 2) continue;
    SCOPED_TRACE(describe(c));
    const AttnProblem p(c, 9);
    const std::vector<float> whole = p.run(table(), {{0, c.heads}});
    // ... and where the video keys end: 120 (RoboTwin) or 98 (LIBERO) before the 32 action keys.
    for (int64_t tk_head : {int64_t(1), c.tk / 2, c.tk - 1, c.tk == 152 ? int64_t(120) : c.tk == 130 ? int64_t(98) : c.tk - 1}) {
      const std::vector<float> parts = p.run(table(), {{0, c.heads}}, tk_head);
      ASSERT_EQ(std::memcmp(parts.data(), whole.data(), whole.size() * sizeof(float)), 0) << "keys split at " << tk_head;
    }
  }
}

// A query with every key masked gets zeros (the reference executor's defined result), whatever its neighbours.
TEST_P(AttentionTest, FullyMaskedQueryGetsZeros) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  AttnProblem p({6, 20, 2, 32, MaskKind::per_query, true}, 11);
  for (int64_t j = 0; j < 20; ++j) p.mask[size_t(0 * 20 + j)] = p.mask[size_t(3 * 20 + j)] = 0;
  const std::vector<float> out = p.dense(p.run(table(), {{0, 2}}));
  EXPECT_TRUE(all_close(out, p.expected(), testing::kAtol, testing::kRtol));
  for (int64_t row : {0, 3})
    for (int64_t j = 0; j < p.width; ++j) ASSERT_EQ(out[size_t(row * p.width + j)], 0.0f) << "row " << row << " column " << j;

  AttnProblem none({5, 19, 3, 16, MaskKind::per_key, false}, 12);
  for (auto& m : none.mask) m = 0;
  for (float v : none.dense(none.run(table(), {{0, 3}}))) ASSERT_EQ(v, 0.0f);
}

// Masked keys take no part: huge k and v rows behind the mask change no bit of the result.
TEST_P(AttentionTest, MaskedKeysTakeNoPart) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  for (const AttnCase& c : {AttnCase{32, 129, 4, 128, MaskKind::per_key, true}, AttnCase{17, 33, 3, 64, MaskKind::per_query, false}}) {
    SCOPED_TRACE(describe(c));
    AttnProblem p(c, 13);
    if (c.mask == MaskKind::per_query)  // a random per-query mask rarely masks a key for every query: make some
      for (int64_t i = 0; i < c.tq; ++i)
        for (int64_t j = 1; j < c.tk; j += 4) p.mask[size_t(i * c.tk + j)] = 0;
    else  // runs of masked keys that cover whole key blocks (AVX-512 32, AVX2 24) and QK tiles, which it skips
      for (int64_t j = 24; j < 80; ++j)
        if (j < 64 || j >= 72) p.mask[size_t(j)] = 0;  // keys [24, 64) and [72, 80)
    const std::vector<float> clean = p.dense(p.run(table(), {{0, c.heads}}));
    int64_t poisoned = 0;
    for (int64_t j = 0; j < c.tk; ++j) {
      bool attended = false;
      for (int64_t i = 0; i < c.tq; ++i) attended = attended || p.attends(i, j);
      if (attended) continue;
      ++poisoned;
      for (int64_t d = 0; d < p.width; ++d) p.k_at(j)[d] = 1e4f, p.v_at(j)[d] = -1e4f;
    }
    ASSERT_GT(poisoned, 0);
    EXPECT_TRUE(all_close(p.dense(p.run(table(), {{0, c.heads}})), clean, 0, 0));
    EXPECT_TRUE(all_close(clean, p.expected(), testing::kAtol, testing::kRtol));
  }
}

// With a per-query mask, a key that some queries attend and others do not: NaN k and v rows reach every output of
// the queries that attend it and no bit of the others' (a kernel that adds 0 x v for a masked pair, or lets the
// NaN score into a masked query's maximum, fails).
TEST_P(AttentionTest, PartlyMaskedKeysReachOnlyTheirQueries) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  for (const AttnCase& c : {AttnCase{32, 152, 2, 128, MaskKind::per_query, true}, AttnCase{17, 33, 3, 64, MaskKind::per_query, false}}) {
    SCOPED_TRACE(describe(c));
    const AttnProblem clean(c, 23);
    const std::vector<float> want = clean.dense(clean.run(table(), {{0, c.heads}}));
    for (const int64_t j : {int64_t{3}, c.tk / 2, c.tk - 1}) {
      SCOPED_TRACE("key " + ::testing::PrintToString(j));
      AttnProblem p = clean;
      int64_t attending = 0;
      for (int64_t i = 0; i < c.tq; ++i) attending += p.attends(i, j) ? 1 : 0;
      ASSERT_GT(attending, 0);
      ASSERT_LT(attending, c.tq);
      for (int64_t d = 0; d < p.width; ++d) p.k_at(j)[d] = p.v_at(j)[d] = std::numeric_limits<float>::quiet_NaN();
      const std::vector<float> got = p.dense(p.run(table(), {{0, c.heads}}));
      for (int64_t i = 0; i < c.tq; ++i)
        for (int64_t col = 0; col < p.width; ++col) {
          const float v = got[size_t(i * p.width + col)];
          if (p.attends(i, j))
            ASSERT_TRUE(std::isnan(v)) << "out[" << i << ", " << col << "] = " << v;
          else
            ASSERT_EQ(v, want[size_t(i * p.width + col)]) << "out[" << i << ", " << col << "]";
        }
    }
  }
}

// A NaN in an attended q row poisons that query's head; in a k row, every query of that head; in one v
// element, that output column of the head for every query. Everything else stays as computed without it.
TEST_P(AttentionTest, NaNPropagates) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const AttnCase c{9, 40, 3, 32, MaskKind::none, true};
  const AttnProblem clean(c, 17);
  const std::vector<float> want = clean.dense(clean.run(table(), {{0, c.heads}}));
  const int64_t D = c.head_dim, W = clean.width;
  auto check = [&](const AttnProblem& p, auto poisoned) {
    const std::vector<float> got = p.dense(p.run(table(), {{0, c.heads}}));
    for (int64_t i = 0; i < c.tq; ++i)
      for (int64_t col = 0; col < W; ++col) {
        const float v = got[size_t(i * W + col)];
        if (poisoned(i, col / D, col % D))
          ASSERT_TRUE(std::isnan(v)) << "out[" << i << ", " << col << "] = " << v;
        else
          ASSERT_EQ(v, want[size_t(i * W + col)]) << "out[" << i << ", " << col << "]";
      }
  };
  {
    SCOPED_TRACE("NaN in q[2], head 1");
    AttnProblem p = clean;
    p.q[size_t(2 * p.ldq + 1 * D + 5)] = nan;
    check(p, [](int64_t i, int64_t h, int64_t) { return i == 2 && h == 1; });
  }
  {
    SCOPED_TRACE("NaN in k[7], head 2");
    AttnProblem p = clean;
    p.k_at(7)[2 * D + 31] = nan;
    check(p, [](int64_t, int64_t h, int64_t) { return h == 2; });
  }
  {
    SCOPED_TRACE("NaN in v[39], head 0, column 3");
    AttnProblem p = clean;
    p.v_at(39)[0 * D + 3] = nan;
    check(p, [](int64_t, int64_t h, int64_t d) { return h == 0 && d == 3; });
  }
}

// docs/embedding.md promises that a calling thread with 256 KiB of stack is enough: a kernel may keep its
// per-chunk buffers there (the AVX-512 one about 54 KiB at head_dim 128).
TEST_P(AttentionTest, RunsOnA256KiBStack) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  struct Job {
    AttnProblem problem;
    const KernelTable* table;
    std::vector<float> out;
  } job{AttnProblem({32, 152, 4, 128, MaskKind::none, true}, 21), &table(), {}};
  pthread_attr_t attr;
  ASSERT_EQ(pthread_attr_init(&attr), 0);
  ASSERT_EQ(pthread_attr_setstacksize(&attr, 256 << 10), 0);
  pthread_t thread;
  const int created = pthread_create(&thread, &attr, [](void* arg) -> void* {
    auto* j = static_cast<Job*>(arg);
    j->out = j->problem.run(*j->table, {{0, 4}});
    return nullptr;
  }, &job);
  pthread_attr_destroy(&attr);
  ASSERT_EQ(created, 0);
  ASSERT_EQ(pthread_join(thread, nullptr), 0);
  EXPECT_EQ(job.out, job.problem.run(table(), {{0, 4}}));
}

TEST_P(AttentionTest, ScratchSizeCoversKeys) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  for (int64_t tk : {1, 15, 16, 17, 152, 300, 4096}) EXPECT_GE(kernels::attention_scratch_floats(tk), size_t(tk));
  ASSERT_NE(table().attention_name, nullptr);
  EXPECT_NE(std::string(table().attention_name).find("attention"), std::string::npos);
}

INSTANTIATE_TEST_SUITE_P(AllIsas, AttentionTest, ::testing::ValuesIn(testing::all_isas()), testing::isa_test_name);

}  // namespace
}  // namespace wam
