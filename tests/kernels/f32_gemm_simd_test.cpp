// What the blocked SIMD F32 GEMMs (kernels/avx2/f32_gemm.cpp, kernels/avx512/f32_gemm.cpp) add over a plain
// tile loop: k chunks with parked accumulators (AVX2 always; AVX-512 past 64 rows and k = 1024), row blocks
// (120 rows on AVX2, 128 on AVX-512), the weight prefetch and the vectorized activations.
// Checked on every ISA against a double-precision loop: shapes that cross the chunk and row-block boundaries,
// bitwise-equal results for any split of the columns and for any M, a residual aliasing C, NaN and inf through
// every epilogue, and the activations over a wide input range.
#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <vector>

#include "tests/kernels/kernel_test_util.h"

namespace wam::testing {
namespace {

using kernels::Epilogue;
using kernels::GemmArgs;
using kernels::Isa;

double gelu_ref(double x) { return 0.5 * x * (1.0 + std::tanh(std::sqrt(2.0 / M_PI) * (x + 0.044715 * x * x * x))); }
double silu_ref(double x) { return x / (1.0 + std::exp(-x)); }

// One GEMM problem: A [m, lda], W [n, k] (packed), bias, gate, residual [m, ldc].
struct Problem {
  int64_t m, n, k, lda, ldc;
  std::vector<float> a, w, packed, bias, gate, residual;
  std::vector<double> dot;  // [m, n]: A . W^T in double

  Problem(int64_t m_, int64_t n_, int64_t k_, int64_t lda_pad, int64_t ldc_pad, uint32_t seed)
      : m(m_), n(n_), k(k_), lda(k_ + lda_pad), ldc(n_ + ldc_pad) {
    a = random_floats(static_cast<size_t>(m * lda), seed);
    // Weights scaled by 1/sqrt(k), as trained layers are, so the outputs (and the fp32 rounding against the
    // double loop) stay O(1) whatever k: the fp32 tolerance holds at k = 1100 as at 17.
    const float scale = 1.0f / std::sqrt(static_cast<float>(std::max<int64_t>(k, 1)));
    w = random_floats(static_cast<size_t>(n * k), seed + 1, -scale, scale);
    packed.resize(kernels::packed_f32_elements(n, k));
    kernels::pack_f32(w.data(), n, k, packed.data());
    bias = random_floats(static_cast<size_t>(n), seed + 2);
    gate = random_floats(static_cast<size_t>(n), seed + 3);
    residual = random_floats(static_cast<size_t>(m * ldc), seed + 4);
    dot.assign(static_cast<size_t>(m * n), 0.0);
    for (int64_t i = 0; i < m; ++i)
      for (int64_t j = 0; j < n; ++j)
        for (int64_t kk = 0; kk < k; ++kk) dot[i * n + j] += double(a[i * lda + kk]) * double(w[j * k + kk]);
  }

  GemmArgs args(Epilogue epilogue, float* c, const float* res) const {
    GemmArgs g;
    g.m = m, g.n = n, g.k = k, g.a = a.data(), g.lda = lda, g.w = packed.data(), g.bias = bias.data();
    g.c = c, g.ldc = ldc, g.epilogue = epilogue, g.residual = res, g.gate = gate.data();
    g.n_begin = 0, g.n_end = n;
    return g;
  }

  // The expected C (padding columns keep `fill`).
  std::vector<float> expected(Epilogue epilogue, float fill) const {
    std::vector<float> c(static_cast<size_t>(m * ldc), fill);
    for (int64_t i = 0; i < m; ++i)
      for (int64_t j = 0; j < n; ++j) {
        const double acc = dot[i * n + j];
        const double v = epilogue == Epilogue::none ? acc : acc + bias[j];
        double out = v;
        if (epilogue == Epilogue::gelu_tanh) out = gelu_ref(v);
        if (epilogue == Epilogue::silu) out = silu_ref(v);
        if (epilogue == Epilogue::gated_residual) out = residual[i * ldc + j] + double(gate[j]) * v;
        if (epilogue == Epilogue::residual) out = residual[i * ldc + j] + v;
        c[i * ldc + j] = static_cast<float>(out);
      }
    return c;
  }
};

constexpr Epilogue kEpilogues[] = {Epilogue::none, Epilogue::bias, Epilogue::gelu_tanh, Epilogue::silu,
                                   Epilogue::gated_residual, Epilogue::residual};

class F32GemmSimd : public ::testing::TestWithParam<Isa> {};

TEST_P(F32GemmSimd, ChunkAndRowBlockBoundaries) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  const auto& t = kernels::kernel_table(GetParam());
  constexpr float kFill = -777.0f;
  // k around the 256- and 512-step chunks and the 1024 past which AVX-512 blocks 64 rows or chunks, m around
  // the 8/6-row tiles, the 64/120/128-row blocks and the 64 rows past which AVX-512 chunks, n with partial
  // panels.
  for (int64_t m : {1, 5, 6, 8, 13, 32, 63, 65, 121, 129, 250})
    for (int64_t k : {0, 1, 17, 255, 256, 257, 700, 1024, 1025, 1100})
      for (int64_t n : {3, 16, 33, 80}) {
        const Problem p(m, n, k, 3, 5, static_cast<uint32_t>(m * 1000 + k * 10 + n));
        for (Epilogue e : kEpilogues) {
          std::vector<float> c(static_cast<size_t>(m * p.ldc), kFill);
          t.f32_gemm(p.args(e, c.data(), p.residual.data()));
          EXPECT_TRUE(all_close(c, p.expected(e, kFill), kAtol, kRtol))
              << t.f32_gemm_name << " m=" << m << " k=" << k << " n=" << n << " epilogue=" << int(e);
        }
      }
}

TEST_P(F32GemmSimd, ColumnSplitsAreBitwiseEqual) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  const auto& t = kernels::kernel_table(GetParam());
  const Problem p(37, 150, 600, 0, 0, 7);
  for (Epilogue e : kEpilogues) {
    std::vector<float> whole(static_cast<size_t>(p.m * p.ldc)), split(whole.size());
    t.f32_gemm(p.args(e, whole.data(), p.residual.data()));
    for (int64_t b = 0; b < p.n;) {
      const int64_t end = std::min<int64_t>(p.n, b + (b / 16 % 3 + 1) * 16);  // ranges of 16, 32, 48 columns
      GemmArgs g = p.args(e, split.data(), p.residual.data());
      g.n_begin = b, g.n_end = end;
      t.f32_gemm(g);
      b = end;
    }
    EXPECT_EQ(0, std::memcmp(whole.data(), split.data(), whole.size() * sizeof(float))) << t.f32_gemm_name;
  }
}

// A row's bytes do not depend on the rows computed with it: M = 150 at k = 1300 (two row blocks and, on
// AVX-512, k chunks with parked accumulators) gives each row exactly what M = 1 gives it.
TEST_P(F32GemmSimd, RowsAreBitwiseEqualWhateverM) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  const auto& t = kernels::kernel_table(GetParam());
  const Problem p(150, 70, 1300, 2, 1, 13);
  for (Epilogue e : kEpilogues) {
    std::vector<float> whole(static_cast<size_t>(p.m * p.ldc)), single(whole.size());
    t.f32_gemm(p.args(e, whole.data(), p.residual.data()));
    for (int64_t i = 0; i < p.m; ++i) {
      GemmArgs g = p.args(e, single.data() + i * p.ldc, p.residual.data() + i * p.ldc);
      g.m = 1, g.a = p.a.data() + i * p.lda;
      t.f32_gemm(g);
    }
    EXPECT_EQ(0, std::memcmp(whole.data(), single.data(), whole.size() * sizeof(float)))
        << t.f32_gemm_name << " epilogue=" << int(e);
  }
}

TEST_P(F32GemmSimd, ResidualMayAliasC) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  const auto& t = kernels::kernel_table(GetParam());
  for (const Problem& p : {Problem(19, 45, 300, 1, 3, 11), Problem(70, 45, 1100, 1, 3, 12)}) {
    std::vector<float> c = p.residual;
    t.f32_gemm(p.args(Epilogue::gated_residual, c.data(), c.data()));
    std::vector<float> expected = p.expected(Epilogue::gated_residual, 0.0f);
    for (int64_t i = 0; i < p.m; ++i)
      for (int64_t j = p.n; j < p.ldc; ++j) expected[i * p.ldc + j] = p.residual[i * p.ldc + j];
    EXPECT_TRUE(all_close(c, expected, kAtol, kRtol)) << t.f32_gemm_name << " m=" << p.m << " k=" << p.k;
  }
}

// k = 1 and W = 1, so C = epilogue(x + bias) elementwise: the activations over a wide range, and NaN/inf.
TEST_P(F32GemmSimd, ActivationsAndSpecialValues) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  const auto& t = kernels::kernel_table(GetParam());
  const float inf = std::numeric_limits<float>::infinity(), nan = std::numeric_limits<float>::quiet_NaN();
  std::vector<float> x = {nan, inf, -inf, 0.0f, -0.0f, 1e-30f, -1e-30f, 1e30f, -1e30f, 88.0f, -88.0f, 100.0f, -100.0f};
  for (float v = -30.0f; v <= 30.0f; v += 0.0137f) x.push_back(v);
  const int64_t n = 1, m = static_cast<int64_t>(x.size());
  std::vector<float> packed(kernels::packed_f32_elements(n, 1), 0.0f);
  packed[0] = 1.0f;
  const float zero = 0.0f, one = 1.0f;
  for (Epilogue e : kEpilogues) {
    std::vector<float> c(static_cast<size_t>(m), -1.0f), res(static_cast<size_t>(m), 0.5f);
    GemmArgs g;
    g.m = m, g.n = n, g.k = 1, g.a = x.data(), g.lda = 1, g.w = packed.data(), g.bias = &zero, g.c = c.data(), g.ldc = 1;
    g.epilogue = e, g.residual = res.data(), g.gate = &one, g.n_begin = 0, g.n_end = n;
    t.f32_gemm(g);
    for (int64_t i = 0; i < m; ++i) {
      const double v = x[i];
      double want = v;
      if (e == Epilogue::gelu_tanh) want = gelu_ref(v);
      if (e == Epilogue::silu) want = silu_ref(v);
      if (e == Epilogue::gated_residual || e == Epilogue::residual) want = 0.5 + v;
      const double got = c[i];
      if (std::isnan(want) || std::isinf(want)) {
        EXPECT_TRUE(std::isnan(want) ? std::isnan(got) : got == want)
            << t.f32_gemm_name << " epilogue=" << int(e) << " x=" << v << ": " << got << " vs " << want;
      } else {
        EXPECT_LE(std::fabs(got - want), kAtol + kRtol * std::fabs(want))
            << t.f32_gemm_name << " epilogue=" << int(e) << " x=" << v << ": " << got << " vs " << want;
      }
    }
  }
}

INSTANTIATE_TEST_SUITE_P(AllIsas, F32GemmSimd, ::testing::ValuesIn(all_isas()), isa_test_name);

}  // namespace
}  // namespace wam::testing
