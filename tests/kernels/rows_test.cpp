// The row-wise entries of every ISA's table (layer_norm plain / affine / modulate, rms_norm, rope, gelu_tanh,
// silu, add) against the reference executor on odd widths, with row ranges that must reproduce one whole call bit
// for bit, in-place use (y = x) and NaN propagation.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <limits>
#include <vector>

#include "kernels/kernels.h"
#include "tests/kernels/kernel_test_util.h"

namespace wam {
namespace {

using kernels::Isa;
using kernels::KernelTable;
using kernels::RopeArgs;
using kernels::RowArgs;
using testing::all_close;
using testing::random_floats;

const int64_t kWidths[] = {1, 7, 64, 1000, 3072};
constexpr int64_t kRows = 5;
constexpr float kEps = 1e-6f;

// A row split of [0, kRows) into the ranges a pool of threads might be given, and the whole range.
const std::vector<std::vector<std::pair<int64_t, int64_t>>> kRowSplits = {
    {{0, kRows}}, {{2, kRows}, {0, 2}}, {{0, 1}, {1, 2}, {2, 3}, {3, 4}, {4, 5}}, {{4, kRows}, {0, 4}}};

bool same_bytes(const std::vector<float>& a, const std::vector<float>& b) {
  return a.size() == b.size() && std::memcmp(a.data(), b.data(), a.size() * sizeof(float)) == 0;
}

enum class NormKind { plain, affine, modulate, affine_modulate, rms, rms_no_weight };

const char* norm_name(NormKind k) {
  switch (k) {
    case NormKind::plain: return "layer_norm";
    case NormKind::affine: return "layer_norm affine";
    case NormKind::modulate: return "layer_norm modulate";
    case NormKind::affine_modulate: return "layer_norm affine + modulate";
    case NormKind::rms: return "rms_norm";
    case NormKind::rms_no_weight: return "rms_norm without weight";
  }
  return "?";
}

struct NormProblem {
  NormKind kind;
  int64_t c;
  std::vector<float> x, weight, bias, scale, shift;

  NormProblem(NormKind k, int64_t width, uint32_t seed) : kind(k), c(width) {
    x = random_floats(size_t(kRows * c), seed, -2.0f, 3.0f);  // a nonzero mean, as activations have
    weight = random_floats(size_t(c), seed + 1, 0.5f, 1.5f);
    bias = random_floats(size_t(c), seed + 2);
    scale = random_floats(size_t(c), seed + 3);
    shift = random_floats(size_t(c), seed + 4);
  }
  bool rms() const { return kind == NormKind::rms || kind == NormKind::rms_no_weight; }
  bool affine() const { return kind == NormKind::affine || kind == NormKind::affine_modulate || kind == NormKind::rms; }
  bool modulate() const { return kind == NormKind::modulate || kind == NormKind::affine_modulate; }

  std::vector<float> expected() const {
    const Tensor tx = Tensor::from_f32({kRows, c}, x), tb = Tensor::from_f32({c}, bias);
    const Tensor tw = Tensor::from_f32({c}, kind == NormKind::rms_no_weight ? std::vector<float>(size_t(c), 1.0f) : weight);
    std::vector<Tensor> inputs;
    if (!rms() && !affine()) inputs = {tx};
    if (rms()) inputs = {tx, tw};
    if (!rms() && affine()) inputs = {tx, tw, tb};
    std::vector<float> y = testing::reference_op(rms() ? Op::RMSNorm : Op::LayerNorm, inputs, Attrs().set("eps", double(kEps))).to_f32();
    if (modulate())
      for (int64_t r = 0; r < kRows; ++r)
        for (int64_t i = 0; i < c; ++i) {
          float& v = y[size_t(r * c + i)];
          v = static_cast<float>(double(v) * (1.0 + double(scale[size_t(i)])) + double(shift[size_t(i)]));
        }
    return y;
  }

  RowArgs args(const float* in, float* out, int64_t begin, int64_t end) const {
    RowArgs a;
    a.rows = kRows, a.c = c, a.row_begin = begin, a.row_end = end;
    a.x = in, a.y = out, a.eps = kEps;
    if (affine()) a.weight = weight.data();
    if (affine() && !rms()) a.bias = bias.data();
    if (modulate()) a.scale = scale.data(), a.shift = shift.data();
    return a;
  }

  // Out of place into a NaN-filled y (so an unwritten element shows), one call per range.
  std::vector<float> run(const KernelTable& t, const std::vector<std::pair<int64_t, int64_t>>& ranges) const {
    std::vector<float> y(x.size(), std::numeric_limits<float>::quiet_NaN());
    for (const auto& [b, e] : ranges) (rms() ? t.rms_norm : t.layer_norm)(args(x.data(), y.data(), b, e));
    return y;
  }
};

class RowsTest : public ::testing::TestWithParam<Isa> {
 protected:
  const KernelTable& table() const { return kernels::kernel_table(GetParam()); }
};

TEST_P(RowsTest, NormsMatchReference) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  uint32_t seed = 1;
  for (NormKind kind : {NormKind::plain, NormKind::affine, NormKind::modulate, NormKind::affine_modulate, NormKind::rms, NormKind::rms_no_weight})
    for (int64_t c : kWidths) {
      SCOPED_TRACE(::testing::Message() << norm_name(kind) << ", c " << c);
      const NormProblem p(kind, c, 10 * seed++);
      const std::vector<float> whole = p.run(table(), kRowSplits[0]);
      EXPECT_TRUE(all_close(whole, p.expected(), testing::kAtol, testing::kRtol));
      for (const auto& split : kRowSplits) EXPECT_TRUE(same_bytes(p.run(table(), split), whole)) << split.size() << " ranges";
      std::vector<float> in_place = p.x;
      (p.rms() ? table().rms_norm : table().layer_norm)(p.args(in_place.data(), in_place.data(), 0, kRows));
      EXPECT_TRUE(same_bytes(in_place, whole)) << "in place";
    }
}

// A row range writes only its rows.
TEST_P(RowsTest, NormsWriteOnlyTheirRows) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  for (NormKind kind : {NormKind::affine_modulate, NormKind::rms}) {
    const NormProblem p(kind, 64, 3);
    const std::vector<float> y = p.run(table(), {{1, 3}});
    for (int64_t r : {0, 3, 4})
      for (int64_t i = 0; i < 64; ++i) ASSERT_TRUE(std::isnan(y[size_t(r * 64 + i)])) << norm_name(kind) << " wrote row " << r;
  }
}

TEST_P(RowsTest, NormNaNStaysInItsRow) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  for (NormKind kind : {NormKind::plain, NormKind::rms})
    for (int64_t c : {7, 1000}) {
      SCOPED_TRACE(::testing::Message() << norm_name(kind) << ", c " << c);
      NormProblem p(kind, c, 5);
      const std::vector<float> clean = p.run(table(), kRowSplits[0]);
      p.x[size_t(2 * c + c - 1)] = std::numeric_limits<float>::quiet_NaN();
      const std::vector<float> got = p.run(table(), kRowSplits[0]);
      for (int64_t r = 0; r < kRows; ++r)
        for (int64_t i = 0; i < c; ++i) {
          const float v = got[size_t(r * c + i)];
          if (r == 2)
            ASSERT_TRUE(std::isnan(v)) << "y[" << r << ", " << i << "] = " << v;
          else
            ASSERT_EQ(v, clean[size_t(r * c + i)]) << "y[" << r << ", " << i << "]";
        }
    }
}

// x [tokens, heads * 2 * half], widths 2, 42, 64, 1000, 3072 (the real 24 heads x 128).
TEST_P(RowsTest, RopeMatchesReference) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  struct RopeCase {
    int64_t heads, half;
  };
  uint32_t seed = 1;
  for (const RopeCase rc : {RopeCase{1, 1}, RopeCase{3, 7}, RopeCase{1, 32}, RopeCase{4, 125}, RopeCase{24, 64}}) {
    const int64_t width = rc.heads * 2 * rc.half;
    SCOPED_TRACE(::testing::Message() << rc.heads << " heads, half " << rc.half);
    const std::vector<float> x = random_floats(size_t(kRows * width), 10 * seed++);
    const std::vector<float> angle = random_floats(size_t(kRows * rc.half), 10 * seed, -4.0f, 4.0f);
    std::vector<float> cs(angle.size()), sn(angle.size());
    for (size_t i = 0; i < angle.size(); ++i) cs[i] = std::cos(angle[i]), sn[i] = std::sin(angle[i]);
    auto run = [&](const float* in, float* out, int64_t begin, int64_t end) {
      RopeArgs a;
      a.tokens = kRows, a.heads = rc.heads, a.half = rc.half;
      a.x = in, a.y = out, a.cos = cs.data(), a.sin = sn.data();
      a.row_begin = begin, a.row_end = end;
      table().rope(a);
    };
    auto run_split = [&](const std::vector<std::pair<int64_t, int64_t>>& ranges) {
      std::vector<float> y(x.size(), std::numeric_limits<float>::quiet_NaN());
      for (const auto& [b, e] : ranges) run(x.data(), y.data(), b, e);
      return y;
    };
    const std::vector<float> whole = run_split(kRowSplits[0]);
    const std::vector<float> want = testing::reference_op(Op::Rope,
                                                          {Tensor::from_f32({kRows, width}, x), Tensor::from_f32({kRows, rc.half}, cs),
                                                           Tensor::from_f32({kRows, rc.half}, sn)},
                                                          Attrs().set("heads", double(rc.heads)))
                                        .to_f32();
    EXPECT_TRUE(all_close(whole, want, testing::kAtol, testing::kRtol));
    for (const auto& split : kRowSplits) EXPECT_TRUE(same_bytes(run_split(split), whole)) << split.size() << " ranges";
    const std::vector<float> partial = run_split({{1, 3}});
    for (int64_t r : {0, 3, 4})
      for (int64_t i = 0; i < width; ++i) ASSERT_TRUE(std::isnan(partial[size_t(r * width + i)])) << "wrote row " << r;
    std::vector<float> in_place = x;
    run(in_place.data(), in_place.data(), 0, kRows);
    EXPECT_TRUE(same_bytes(in_place, whole)) << "in place";
  }
}

// Values across the whole useful range plus the tails where exp or x^3 overflow in float (|x| = 90, 1e4).
std::vector<float> activation_inputs(int64_t count, uint32_t seed) {
  std::vector<float> x = random_floats(size_t(count), seed, -8.0f, 8.0f);
  const float special[] = {0.0f, -0.0f, 30.0f, -30.0f, 90.0f, -90.0f, 1e4f, -1e4f, 1e-30f, -1e-30f, 0.5f, -3.0f};
  for (size_t i = 0; i < std::size(special) && i < x.size(); ++i) x[size_t(count) - 1 - i] = special[i];
  return x;
}

void check_activation(const KernelTable& t, bool gelu) {
  auto kernel = gelu ? t.gelu_tanh : t.silu;
  uint32_t seed = gelu ? 1 : 2;
  for (int64_t count : kWidths) {
    SCOPED_TRACE(::testing::Message() << (gelu ? "gelu_tanh" : "silu") << ", count " << count);
    const std::vector<float> x = activation_inputs(count, 10 * seed++);
    std::vector<float> y(x.size(), std::numeric_limits<float>::quiet_NaN());
    kernel(x.data(), y.data(), count);
    const std::vector<float> want = testing::reference_op(gelu ? Op::GeluTanh : Op::SiLU, {Tensor::from_f32({count}, x)}).to_f32();
    EXPECT_TRUE(all_close(y, want, testing::kAtol, testing::kRtol));
    // Elementwise: any split of the count (odd offsets, so SIMD tails land anywhere) gives the same bytes.
    for (int64_t cut : {int64_t{1}, int64_t{13}, count / 2}) {
      if (cut >= count) continue;
      std::vector<float> parts(x.size());
      kernel(x.data(), parts.data(), cut);
      kernel(x.data() + cut, parts.data() + cut, count - cut);
      EXPECT_TRUE(same_bytes(parts, y)) << "split at " << cut;
    }
    std::vector<float> in_place = x;
    kernel(in_place.data(), in_place.data(), count);
    EXPECT_TRUE(same_bytes(in_place, y)) << "in place";
  }
  // NaN in, NaN out, and its neighbours unchanged.
  std::vector<float> x = activation_inputs(37, 77);
  std::vector<float> clean(x.size()), got(x.size());
  kernel(x.data(), clean.data(), 37);
  for (int64_t i : {0, 17, 36}) x[size_t(i)] = std::numeric_limits<float>::quiet_NaN();
  kernel(x.data(), got.data(), 37);
  for (int64_t i = 0; i < 37; ++i) {
    if (i == 0 || i == 17 || i == 36)
      EXPECT_TRUE(std::isnan(got[size_t(i)])) << "element " << i << " = " << got[size_t(i)];
    else
      EXPECT_EQ(got[size_t(i)], clean[size_t(i)]) << "element " << i;
  }
  // count 0 writes nothing.
  float sentinel = 5.0f;
  kernel(x.data(), &sentinel, 0);
  EXPECT_EQ(sentinel, 5.0f);
}

TEST_P(RowsTest, GeluTanhMatchesReference) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  check_activation(table(), true);
}

TEST_P(RowsTest, SiluMatchesReference) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  check_activation(table(), false);
}

// add: exactly a + b in fp32 (the reference's double sum of two floats rounds to the same float), on widths
// with every tail, under any split and in place over either input; a NaN stays in its element.
TEST_P(RowsTest, AddMatchesReference) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  const KernelTable& t = table();
  for (int64_t count : {int64_t{1}, int64_t{15}, int64_t{17}, int64_t{33}, int64_t{1000}, int64_t{3072}}) {
    SCOPED_TRACE(::testing::Message() << "count " << count);
    const std::vector<float> a = random_floats(size_t(count), uint32_t(count), -4.0f, 4.0f);
    const std::vector<float> b = random_floats(size_t(count), uint32_t(count) + 1, -4.0f, 4.0f);
    std::vector<float> y(a.size(), std::numeric_limits<float>::quiet_NaN());
    t.add(a.data(), b.data(), y.data(), count);
    const std::vector<float> want =
        testing::reference_op(Op::Add, {Tensor::from_f32({count}, a), Tensor::from_f32({count}, b)}).to_f32();
    EXPECT_TRUE(same_bytes(y, want));
    for (int64_t cut : {int64_t{1}, int64_t{13}, count / 2}) {
      if (cut >= count) continue;
      std::vector<float> parts(a.size());
      t.add(a.data(), b.data(), parts.data(), cut);
      t.add(a.data() + cut, b.data() + cut, parts.data() + cut, count - cut);
      EXPECT_TRUE(same_bytes(parts, y)) << "split at " << cut;
    }
    std::vector<float> into_a = a, into_b = b;
    t.add(into_a.data(), b.data(), into_a.data(), count);
    t.add(a.data(), into_b.data(), into_b.data(), count);
    EXPECT_TRUE(same_bytes(into_a, y)) << "in place over a";
    EXPECT_TRUE(same_bytes(into_b, y)) << "in place over b";
  }
  std::vector<float> a(37, 1.0f), b(37, 2.0f), y(37);
  a[3] = b[20] = std::numeric_limits<float>::quiet_NaN();
  t.add(a.data(), b.data(), y.data(), 37);
  for (int64_t i = 0; i < 37; ++i) {
    if (i == 3 || i == 20)
      EXPECT_TRUE(std::isnan(y[size_t(i)])) << "element " << i;
    else
      EXPECT_EQ(y[size_t(i)], 3.0f) << "element " << i;
  }
  float sentinel = 5.0f;
  t.add(a.data(), b.data(), &sentinel, 0);
  EXPECT_EQ(sentinel, 5.0f);
}

INSTANTIATE_TEST_SUITE_P(AllIsas, RowsTest, ::testing::ValuesIn(testing::all_isas()), testing::isa_test_name);

}  // namespace
}  // namespace wam
