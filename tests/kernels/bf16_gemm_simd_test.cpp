// What the blocked SIMD BF16 GEMMs (kernels/avx2/bf16_gemm.cpp, kernels/avx512/bf16_gemm.cpp,
// kernels/avx512bf16/bf16_gemm.cpp, kernels/amx/bf16_gemm.cpp, the last also on emulated tiles) add over
// gemm_test.cpp's shapes: k chunks of 128 and 256 pairs (k up to 300 there stays inside one) and of up to 1024
// pairs past k = 4096, row blocks past 64/120/128 rows, the rounding of A into the per-thread buffer
// (odd k, k = 0) and bitwise-equal results for any split of the columns. Checked on every ISA against a
// double-precision loop on bf16-rounded A and W with the fp32 tolerance: the kernels' products are exact, only
// the fp32 accumulation differs.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "base/dtype.h"
#include "tests/kernels/kernel_test_util.h"

namespace wam::testing {
namespace {

using kernels::Epilogue;
using kernels::GemmArgs;
using kernels::Isa;

float round_bf16(float x) { return bf16_to_f32(f32_to_bf16(x)); }

// One GEMM problem: A [m, lda], W [n, k] (scaled by 1/sqrt(k), packed to bf16), bias, gate, residual [m, ldc].
struct Problem {
  int64_t m, n, k, lda, ldc;
  std::vector<float> a, bias, gate, residual;
  std::vector<uint16_t> packed;
  std::vector<double> dot;  // [m, n]: bf16(A) . bf16(W)^T in double

  Problem(int64_t m_, int64_t n_, int64_t k_, int64_t lda_pad, int64_t ldc_pad, uint32_t seed)
      : m(m_), n(n_), k(k_), lda(k_ + lda_pad), ldc(n_ + ldc_pad) {
    a = random_floats(static_cast<size_t>(m * lda), seed);
    const float scale = 1.0f / std::sqrt(static_cast<float>(std::max<int64_t>(k, 1)));
    const std::vector<float> w = random_floats(static_cast<size_t>(n * k), seed + 1, -scale, scale);
    packed.resize(kernels::packed_bf16_elements(n, k));
    kernels::pack_bf16(w.data(), n, k, packed.data());
    bias = random_floats(static_cast<size_t>(n), seed + 2);
    gate = random_floats(static_cast<size_t>(n), seed + 3);
    residual = random_floats(static_cast<size_t>(m * ldc), seed + 4);
    dot.assign(static_cast<size_t>(m * n), 0.0);
    for (int64_t i = 0; i < m; ++i)
      for (int64_t j = 0; j < n; ++j)
        for (int64_t kk = 0; kk < k; ++kk)
          dot[i * n + j] += double(round_bf16(a[i * lda + kk])) * double(round_bf16(w[j * k + kk]));
  }

  GemmArgs args(Epilogue epilogue, float* c) const {
    GemmArgs g;
    g.m = m, g.n = n, g.k = k, g.a = a.data(), g.lda = lda, g.w = packed.data(), g.bias = bias.data();
    g.c = c, g.ldc = ldc, g.epilogue = epilogue, g.residual = residual.data(), g.gate = gate.data();
    g.n_begin = 0, g.n_end = n;
    return g;
  }

  // The expected C (padding columns keep `fill`).
  std::vector<float> expected(Epilogue epilogue, float fill) const {
    std::vector<float> c(static_cast<size_t>(m * ldc), fill);
    for (int64_t i = 0; i < m; ++i)
      for (int64_t j = 0; j < n; ++j) {
        const double v = epilogue == Epilogue::none ? dot[i * n + j] : dot[i * n + j] + bias[j];
        double out = v;
        if (epilogue == Epilogue::gelu_tanh)
          out = 0.5 * v * (1.0 + std::tanh(std::sqrt(2.0 / M_PI) * (v + 0.044715 * v * v * v)));
        if (epilogue == Epilogue::silu) out = v / (1.0 + std::exp(-v));
        if (epilogue == Epilogue::gated_residual) out = residual[i * ldc + j] + double(gate[j]) * v;
        if (epilogue == Epilogue::residual) out = residual[i * ldc + j] + v;
        c[i * ldc + j] = static_cast<float>(out);
      }
    return c;
  }
};

constexpr Epilogue kEpilogues[] = {Epilogue::none, Epilogue::bias, Epilogue::gelu_tanh, Epilogue::silu,
                                   Epilogue::gated_residual, Epilogue::residual};

class Bf16GemmSimd : public ::testing::TestWithParam<GemmCase> {};

TEST_P(Bf16GemmSimd, ChunkAndRowBlockBoundaries) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  const auto& t = gemm_case_table(GetParam());
  constexpr float kFill = -777.0f;
  // k around the 128- and 256-pair chunks (odd and even), the 16-pair AMX steps and the 2048 past which
  // AVX512_BF16 blocks 64 rows; m around the 8/6-row and 16-row tiles and the 64/120/128-row blocks; n with
  // partial panels.
  for (int64_t m : {1, 6, 8, 13, 32, 63, 65, 121, 129, 250})
    for (int64_t k : {0, 1, 255, 256, 257, 511, 512, 513, 1025, 2048, 2049, 2100})
      for (int64_t n : {3, 33, 80}) {
        const Problem p(m, n, k, 3, 5, static_cast<uint32_t>(m * 1000 + k * 10 + n));
        for (Epilogue e : kEpilogues) {
          std::vector<float> c(static_cast<size_t>(m * p.ldc), kFill);
          t.bf16_gemm(p.args(e, c.data()));
          EXPECT_TRUE(all_close(c, p.expected(e, kFill), kAtol, kRtol))
              << t.bf16_gemm_name << " m=" << m << " k=" << k << " n=" << n << " epilogue=" << int(e);
        }
      }
}

// Long k: past k = 4096 the AVX512_BF16 kernel cuts k into chunks of at most 1024 pairs, in blocks of up to 128
// rows, and parks the accumulators after the buffered A in the caller's scratch (the video FFN's down
// projection, k = 14336); just under it, whole-k blocks of 64 rows in whole tiles (120 = 64 + 56). m on both
// sides of 64 rows and of the 128-row blocks, odd k with a short last chunk, every epilogue, with the scratch
// sized by gemm_scratch_bytes and a guard past it that no kernel may touch.
TEST_P(Bf16GemmSimd, LongKInChunksWithThePlannedScratch) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  const auto& t = gemm_case_table(GetParam());
  constexpr float kFill = -777.0f;
  constexpr uint8_t kGuard = 0xA5;
  for (int64_t m : {8, 120, 129, 200})
    for (int64_t k : {3073, 4097, 6145})
      for (int64_t n : {33, 80}) {
        const Problem p(m, n, k, 3, 5, static_cast<uint32_t>(m * 1000 + k * 10 + n));
        const size_t bytes = kernels::gemm_scratch_bytes(m, k, n);
        std::vector<uint8_t> scratch(bytes + 4096, kGuard);
        for (Epilogue e : kEpilogues) {
          std::vector<float> c(static_cast<size_t>(m * p.ldc), kFill);
          GemmArgs g = p.args(e, c.data());
          g.scratch = scratch.data(), g.scratch_bytes = bytes;
          t.bf16_gemm(g);
          EXPECT_TRUE(all_close(c, p.expected(e, kFill), kAtol, kRtol))
              << t.bf16_gemm_name << " m=" << m << " k=" << k << " n=" << n << " epilogue=" << int(e);
          EXPECT_TRUE(std::all_of(scratch.begin() + static_cast<std::ptrdiff_t>(bytes), scratch.end(),
                                  [](uint8_t b) { return b == kGuard; }))
              << t.bf16_gemm_name << " wrote past gemm_scratch_bytes at m=" << m << " k=" << k << " n=" << n;
        }
      }
}

TEST_P(Bf16GemmSimd, ColumnSplitsAreBitwiseEqual) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  const auto& t = gemm_case_table(GetParam());
  const Problem p(37, 150, 1101, 0, 0, 7);
  for (Epilogue e : kEpilogues) {
    std::vector<float> whole(static_cast<size_t>(p.m * p.ldc)), split(whole.size());
    t.bf16_gemm(p.args(e, whole.data()));
    for (int64_t b = 0; b < p.n;) {
      const int64_t end = std::min<int64_t>(p.n, b + (b / 16 % 3 + 1) * 16);  // ranges of 16, 32, 48 columns
      GemmArgs g = p.args(e, split.data());
      g.n_begin = b, g.n_end = end;
      t.bf16_gemm(g);
      b = end;
    }
    EXPECT_EQ(0, std::memcmp(whole.data(), split.data(), whole.size() * sizeof(float))) << t.bf16_gemm_name;
  }
}

// An Inf in one weight makes its own column non-finite and changes no other: a kernel reading past a panel's
// last k pair (into the next panel, whose first pairs are other columns) would multiply it by A's zero
// padding and spread NaN to the wrong column.
TEST_P(Bf16GemmSimd, NonFiniteWeightStaysInItsColumn) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  const auto& t = gemm_case_table(GetParam());
  for (int64_t k : {1, 33, 250, 515}) {  // k pairs 1, 17, 125, 258: none a multiple of 16
    Problem p(19, 70, k, 1, 2, static_cast<uint32_t>(k));
    std::vector<float> clean(static_cast<size_t>(p.m * p.ldc));
    t.bf16_gemm(p.args(Epilogue::bias, clean.data()));
    const int64_t pairs = (k + 1) / 2;
    for (const int64_t column : {16, 32, 69}) {  // the first column of panels 1 and 2, the last column
      Problem bad = p;
      const int64_t panel = column / 16, lane = column % 16;
      bad.packed[static_cast<size_t>(panel * pairs * 32 + lane * 2)] = f32_to_bf16(INFINITY);  // its k = 0
      std::vector<float> c(clean.size());
      t.bf16_gemm(bad.args(Epilogue::bias, c.data()));
      for (int64_t i = 0; i < p.m; ++i)
        for (int64_t j = 0; j < p.n; ++j) {
          const float v = c[i * p.ldc + j];
          if (j == column)
            ASSERT_FALSE(std::isfinite(v)) << t.bf16_gemm_name << " k=" << k << " C[" << i << ", " << j << "]";
          else
            ASSERT_EQ(v, clean[i * p.ldc + j]) << t.bf16_gemm_name << " k=" << k << " Inf in column " << column
                                               << " reached C[" << i << ", " << j << "]";
        }
    }
  }
}

INSTANTIATE_TEST_SUITE_P(AllIsas, Bf16GemmSimd, ::testing::ValuesIn(gemm_cases()), gemm_case_test_name);

}  // namespace
}  // namespace wam::testing
