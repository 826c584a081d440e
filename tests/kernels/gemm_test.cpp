// The GEMM entries of every ISA's table (f32_gemm, bf16_gemm) against the reference executor's Linear, with
// every epilogue computed on the reference output: shapes across the 16-column panel edges and odd k, strided
// A and C, column ranges that must reproduce one whole call bit for bit, and NaN propagation.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <limits>
#include <vector>

#include "base/dtype.h"
#include "kernels/kernels.h"
#include "tests/kernels/kernel_test_util.h"

namespace wam {
namespace {

using kernels::Epilogue;
using kernels::GemmArgs;
using kernels::Isa;
using kernels::KernelTable;
using testing::all_close;
using testing::random_floats;

// m, n, k: every m in {1, 15, 17, 31, 32, 33, 64, 127}, n in {1, 15, 16, 17, 33, 100} and k in
// {1, 15, 17, 31, 64, 127, 300} appears, with the panel edges (n = 15, 16, 17, 33) paired with odd k.
struct Mnk {
  int64_t m, n, k;
};
const Mnk kShapes[] = {
    {1, 1, 1},      {1, 16, 64},    {1, 100, 300},  {1, 33, 17},   {15, 15, 15},  {15, 17, 31},   {15, 1, 127},
    {15, 100, 64},  {17, 16, 17},   {17, 33, 1},    {17, 15, 300}, {17, 100, 127}, {31, 1, 31},   {31, 17, 64},
    {31, 33, 300},  {31, 16, 15},   {32, 16, 127},  {32, 100, 17}, {32, 15, 1},   {32, 33, 64},   {33, 17, 127},
    {33, 100, 31},  {33, 1, 300},   {33, 16, 1},    {64, 33, 15},  {64, 100, 300}, {64, 17, 17},  {64, 1, 64},
    {127, 16, 31},  {127, 100, 1},  {127, 33, 127}, {127, 15, 17}, {127, 17, 300}, {127, 1, 15},  {64, 15, 64},
    {33, 33, 33},   {17, 17, 17},   {32, 16, 300},  {1, 17, 1},    {15, 100, 127},
};

struct EpilogueCase {
  Epilogue epilogue;
  bool bias;
};
const EpilogueCase kEpilogues[] = {
    {Epilogue::none, false},      {Epilogue::none, true},  // none ignores a bias it is given: C = A . W^T
    {Epilogue::bias, true},       {Epilogue::bias, false},
    {Epilogue::gelu_tanh, true},  {Epilogue::gelu_tanh, false}, {Epilogue::silu, true},
    {Epilogue::silu, false},      {Epilogue::gated_residual, true}, {Epilogue::gated_residual, false},
    {Epilogue::residual, true},   {Epilogue::residual, false},
};

const char* epilogue_name(Epilogue e) {
  switch (e) {
    case Epilogue::none: return "none";
    case Epilogue::bias: return "bias";
    case Epilogue::gelu_tanh: return "gelu_tanh";
    case Epilogue::silu: return "silu";
    case Epilogue::gated_residual: return "gated_residual";
    case Epilogue::residual: return "residual";
  }
  return "?";
}

constexpr float kSentinel = -12345.5f;  // what C holds where a call must not write

float round_bf16(float x) { return bf16_to_f32(f32_to_bf16(x)); }

// One GEMM problem: A [m, k] stored with row stride lda, W [n, k] (weights scaled by 1/sqrt(k), as trained
// layers are, so outputs are O(1) whatever k), bias, gate [n], residual [m, n] stored with row stride ldc.
struct Problem {
  int64_t m, n, k, lda, ldc;
  std::vector<float> a, w, bias, gate, residual;
  std::vector<float> packed_f32;
  std::vector<uint16_t> packed_bf16;

  Problem(Mnk s, bool padded, uint32_t seed) : m(s.m), n(s.n), k(s.k), lda(padded ? s.k + 3 : s.k), ldc(padded ? s.n + 5 : s.n) {
    a = random_floats(size_t(m * lda), seed);
    w = random_floats(size_t(n * k), seed + 1, -1.0f / std::sqrt(float(k)), 1.0f / std::sqrt(float(k)));
    bias = random_floats(size_t(n), seed + 2);
    gate = random_floats(size_t(n), seed + 3);
    residual = random_floats(size_t(m * ldc), seed + 4);
    packed_f32.resize(kernels::packed_f32_elements(n, k));
    kernels::pack_f32(w.data(), n, k, packed_f32.data());
    packed_bf16.resize(kernels::packed_bf16_elements(n, k));
    kernels::pack_bf16(w.data(), n, k, packed_bf16.data());
  }

  std::vector<float> dense_a() const {
    std::vector<float> out(size_t(m * k));
    for (int64_t i = 0; i < m; ++i)
      for (int64_t j = 0; j < k; ++j) out[size_t(i * k + j)] = a[size_t(i * lda + j)];
    return out;
  }

  // Reference executor's Linear (double accumulation) on the given A and W, then the epilogue in double.
  std::vector<float> expected(const std::vector<float>& dense_x, const std::vector<float>& weight, EpilogueCase e) const {
    const bool with_bias = e.bias && e.epilogue != Epilogue::none;
    std::vector<Tensor> inputs = {Tensor::from_f32({m, k}, dense_x), Tensor::from_f32({n, k}, weight)};
    if (with_bias) inputs.push_back(Tensor::from_f32({n}, bias));
    const std::vector<float> y = testing::reference_op(Op::Linear, inputs).to_f32();
    std::vector<float> out(y.size());
    for (int64_t i = 0; i < m; ++i)
      for (int64_t j = 0; j < n; ++j) {
        const double v = y[size_t(i * n + j)];
        double r = v;
        switch (e.epilogue) {
          case Epilogue::none:
          case Epilogue::bias: break;
          case Epilogue::gelu_tanh: r = 0.5 * v * (1.0 + std::tanh(std::sqrt(2.0 / M_PI) * (v + 0.044715 * v * v * v))); break;
          case Epilogue::silu: r = v / (1.0 + std::exp(-v)); break;
          case Epilogue::gated_residual: r = double(residual[size_t(i * ldc + j)]) + double(gate[size_t(j)]) * v; break;
          case Epilogue::residual: r = double(residual[size_t(i * ldc + j)]) + v; break;
        }
        out[size_t(i * n + j)] = static_cast<float>(r);
      }
    return out;
  }

  GemmArgs args(bool bf16, EpilogueCase e, float* c, int64_t n_begin, int64_t n_end) const {
    GemmArgs g;
    g.m = m, g.n = n, g.k = k;
    g.a = a.data(), g.lda = lda;
    g.w = bf16 ? static_cast<const void*>(packed_bf16.data()) : static_cast<const void*>(packed_f32.data());
    g.bias = e.bias ? bias.data() : nullptr;
    g.c = c, g.ldc = ldc;
    g.epilogue = e.epilogue;
    if (e.epilogue == Epilogue::gated_residual) g.residual = residual.data(), g.gate = gate.data();
    if (e.epilogue == Epilogue::residual) g.residual = residual.data();
    g.n_begin = n_begin, g.n_end = n_end;
    return g;
  }

  // C as an [m, ldc] buffer of sentinels, then one call per range.
  std::vector<float> run(const KernelTable& t, bool bf16, EpilogueCase e, const std::vector<std::pair<int64_t, int64_t>>& ranges) const {
    std::vector<float> c(size_t(m * ldc), kSentinel);
    for (const auto& [begin, end] : ranges) (bf16 ? t.bf16_gemm : t.f32_gemm)(args(bf16, e, c.data(), begin, end));
    return c;
  }

  std::vector<float> dense_c(const std::vector<float>& c) const {
    std::vector<float> out(size_t(m * n));
    for (int64_t i = 0; i < m; ++i)
      for (int64_t j = 0; j < n; ++j) out[size_t(i * n + j)] = c[size_t(i * ldc + j)];
    return out;
  }

  // Columns [n, ldc) of every row still hold the sentinel.
  ::testing::AssertionResult padding_untouched(const std::vector<float>& c) const {
    for (int64_t i = 0; i < m; ++i)
      for (int64_t j = n; j < ldc; ++j)
        if (c[size_t(i * ldc + j)] != kSentinel) return ::testing::AssertionFailure() << "wrote C[" << i << ", " << j << "] past n";
    return ::testing::AssertionSuccess();
  }
};

// fp32 accumulation of a k-term dot product differs from the reference's double accumulation by a rounding
// error that grows like sqrt(k) eps |terms| (eps = 6e-8). With weights scaled by 1/sqrt(k) the outputs stay
// O(1) and that error stays far inside the project's fp32 tolerance (measured: under 6% of it up to k = 3072,
// for the portable, AVX2 and AVX-512 kernels alike), so the tolerance is not widened with k.
constexpr double kGemmAtol = testing::kAtol, kGemmRtol = testing::kRtol;

class GemmTest : public ::testing::TestWithParam<testing::GemmCase> {
 protected:
  const KernelTable& table() const { return testing::gemm_case_table(GetParam()); }

  void check_all_shapes(bool bf16) {
    uint32_t seed = 1;
    for (const Mnk s : kShapes) {
      const bool padded = seed % 2 == 0;  // every other shape runs with lda > k and ldc > n
      const Problem p(s, padded, 1000 * seed++);
      std::vector<float> rounded_a = p.dense_a(), rounded_w = p.w;
      for (float& v : rounded_a) v = round_bf16(v);
      for (float& v : rounded_w) v = round_bf16(v);
      for (const EpilogueCase e : kEpilogues) {
        SCOPED_TRACE(::testing::Message() << "m " << s.m << " n " << s.n << " k " << s.k << " lda " << p.lda << " ldc " << p.ldc
                                          << " epilogue " << epilogue_name(e.epilogue) << (e.bias ? " with bias" : " without bias"));
        const std::vector<float> c = p.run(table(), bf16, e, {{0, p.n}});
        EXPECT_TRUE(p.padding_untouched(c));
        const std::vector<float> got = p.dense_c(c);
        if (!bf16) {
          EXPECT_TRUE(all_close(got, p.expected(p.dense_a(), p.w, e), kGemmAtol, kGemmRtol));
        } else {
          // The bf16 tolerance against the fp32 result...
          EXPECT_TRUE(all_close(got, p.expected(p.dense_a(), p.w, e), testing::kBf16Atol, testing::kBf16Rtol));
          // ...and, stricter, the fp32 tolerance against exact math on bf16-rounded A and W: A must be rounded to
          // nearest even (truncation is off by up to 2^-8 relative) and products accumulated in fp32.
          EXPECT_TRUE(all_close(got, p.expected(rounded_a, rounded_w, e), kGemmAtol, kGemmRtol)) << "against bf16-rounded inputs";
        }
      }
    }
  }

  // Splitting the columns at multiples of 16 (two ranges at each split point, and one range per panel) gives
  // the bytes of one whole call, and a range writes only its own columns.
  void check_column_ranges(bool bf16) {
    uint32_t seed = 7;
    for (const Mnk s : kShapes) {
      if (s.n <= kernels::kPanel) continue;
      const bool padded = seed % 2 == 0;
      const Problem p(s, padded, 1000 * seed++);
      for (const EpilogueCase e : kEpilogues) {
        SCOPED_TRACE(::testing::Message() << "m " << s.m << " n " << s.n << " k " << s.k << " epilogue " << epilogue_name(e.epilogue)
                                          << (e.bias ? " with bias" : " without bias"));
        const std::vector<float> whole = p.run(table(), bf16, e, {{0, p.n}});
        for (int64_t split = kernels::kPanel; split < p.n; split += kernels::kPanel) {
          const std::vector<float> right = p.run(table(), bf16, e, {{split, p.n}});
          for (int64_t i = 0; i < p.m; ++i)
            for (int64_t j = 0; j < split; ++j)
              ASSERT_EQ(right[size_t(i * p.ldc + j)], kSentinel) << "range [" << split << ", " << p.n << ") wrote column " << j;
          const std::vector<float> both = p.run(table(), bf16, e, {{split, p.n}, {0, split}});
          ASSERT_EQ(std::memcmp(both.data(), whole.data(), whole.size() * sizeof(float)), 0) << "split at " << split;
        }
        std::vector<std::pair<int64_t, int64_t>> panels;
        for (int64_t begin = 0; begin < p.n; begin += kernels::kPanel) panels.push_back({begin, std::min(p.n, begin + kernels::kPanel)});
        const std::vector<float> each = p.run(table(), bf16, e, panels);
        ASSERT_EQ(std::memcmp(each.data(), whole.data(), whole.size() * sizeof(float)), 0) << "one range per panel";
      }
    }
  }

  // gated_residual with R = C (the in-place residual add of a transformer block).
  void check_residual_in_place(bool bf16) {
    for (const Mnk s : {Mnk{17, 33, 31}, Mnk{64, 100, 300}, Mnk{1, 1, 1}}) {
      SCOPED_TRACE(::testing::Message() << "m " << s.m << " n " << s.n << " k " << s.k);
      const Problem p(s, true, 99);
      const EpilogueCase e{Epilogue::gated_residual, true};
      const std::vector<float> separate = p.run(table(), bf16, e, {{0, p.n}});
      std::vector<float> c = p.residual;
      GemmArgs g = p.args(bf16, e, c.data(), 0, p.n);
      g.residual = c.data();
      (bf16 ? table().bf16_gemm : table().f32_gemm)(g);
      EXPECT_TRUE(all_close(p.dense_c(c), p.dense_c(separate), 0, 0));
    }
  }

  // A NaN anywhere in a row of A makes that whole row of C NaN and leaves the other rows alone.
  void check_nan(bool bf16) {
    for (const Mnk s : {Mnk{17, 33, 31}, Mnk{33, 100, 300}, Mnk{5, 17, 1}}) {
      for (const EpilogueCase e : kEpilogues) {
        SCOPED_TRACE(::testing::Message() << "m " << s.m << " n " << s.n << " k " << s.k << " epilogue " << epilogue_name(e.epilogue));
        Problem p(s, false, 5);
        const std::vector<float> clean = p.dense_c(p.run(table(), bf16, e, {{0, p.n}}));
        const int64_t first = 1, last = s.m - 1;
        p.a[size_t(first * p.lda + 0)] = std::numeric_limits<float>::quiet_NaN();
        p.a[size_t(last * p.lda + s.k - 1)] = std::numeric_limits<float>::quiet_NaN();
        const std::vector<float> got = p.dense_c(p.run(table(), bf16, e, {{0, p.n}}));
        for (int64_t i = 0; i < s.m; ++i)
          for (int64_t j = 0; j < s.n; ++j) {
            const float v = got[size_t(i * s.n + j)];
            if (i == first || i == last)
              ASSERT_TRUE(std::isnan(v)) << "C[" << i << ", " << j << "] = " << v;
            else
              ASSERT_EQ(v, clean[size_t(i * s.n + j)]) << "C[" << i << ", " << j << "]";
          }
      }
    }
  }
};

TEST_P(GemmTest, F32MatchesReference) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  check_all_shapes(false);
}

TEST_P(GemmTest, Bf16MatchesReference) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  check_all_shapes(true);
}

TEST_P(GemmTest, F32ColumnRangesGiveSameBytes) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  check_column_ranges(false);
}

TEST_P(GemmTest, Bf16ColumnRangesGiveSameBytes) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  check_column_ranges(true);
}

TEST_P(GemmTest, F32ResidualMayAliasC) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  check_residual_in_place(false);
}

TEST_P(GemmTest, Bf16ResidualMayAliasC) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  check_residual_in_place(true);
}

TEST_P(GemmTest, F32NaNInARowPropagates) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  check_nan(false);
}

TEST_P(GemmTest, Bf16NaNInARowPropagates) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  check_nan(true);
}

TEST_P(GemmTest, KernelNamesCarryIsa) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  const KernelTable& t = table();
  EXPECT_EQ(t.isa, GetParam().isa);
  for (const char* name : {t.f32_gemm_name, t.bf16_gemm_name}) {
    ASSERT_NE(name, nullptr);
    const std::string s(name);
    EXPECT_NE(s.find("_gemm_"), std::string::npos) << s;
    EXPECT_NE(s.find("__"), std::string::npos) << s;
  }
  EXPECT_EQ(std::string(t.f32_gemm_name).rfind("f32_", 0), 0u) << t.f32_gemm_name;
  EXPECT_EQ(std::string(t.bf16_gemm_name).rfind("bf16_", 0), 0u) << t.bf16_gemm_name;
}

INSTANTIATE_TEST_SUITE_P(AllIsas, GemmTest, ::testing::ValuesIn(testing::gemm_cases()), testing::gemm_case_test_name);

}  // namespace
}  // namespace wam
