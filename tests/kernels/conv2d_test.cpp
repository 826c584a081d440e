// kernels::conv2d (strips of gathered patches times a table's GEMM) against the reference executor's Conv2d, on
// every ISA's f32 and bf16 GEMM: the Wan2.2 encoder's kinds (3x3 stride 1 pad 1, 3x3 stride 2 padded only
// bottom and right, 1x1), odd sizes, channel counts across the 16-column panels, and pixel ranges that split
// strips, which must reproduce one whole call bit for bit.
#include <gtest/gtest.h>

#include <vector>

#include "base/dtype.h"
#include "kernels/kernels.h"
#include "tests/kernels/kernel_test_util.h"

namespace wam {
namespace {

using testing::all_close;
using testing::random_floats;

struct ConvCase {
  int64_t h, w, ci, co, k, stride;
  std::vector<int64_t> pad;  // top, left, bottom, right
};
const ConvCase kCases[] = {
    {9, 7, 12, 16, 3, 1, {1, 1, 1, 1}},   {16, 20, 8, 17, 3, 1, {1, 1, 1, 1}},  {13, 11, 33, 40, 3, 1, {1, 1, 1, 1}},
    {16, 10, 16, 16, 3, 2, {0, 0, 1, 1}}, {15, 9, 24, 33, 3, 2, {0, 0, 1, 1}},  {12, 12, 20, 48, 1, 1, {0, 0, 0, 0}},
    {5, 40, 7, 1, 3, 1, {1, 1, 1, 1}},    {3, 3, 64, 96, 3, 1, {1, 1, 1, 1}},   {1, 1, 5, 3, 3, 1, {1, 1, 1, 1}},
    {20, 14, 6, 16, 3, 2, {1, 1, 1, 1}},
};

class Conv2dKernel : public ::testing::TestWithParam<testing::GemmCase> {
 protected:
  const kernels::KernelTable& table() const { return testing::gemm_case_table(GetParam()); }

  struct Problem {
    ConvCase c;
    int64_t ho, wo;
    std::vector<float> x, w, b;  // x [h, w, ci], w [co, k, k, ci]
    std::vector<float> packed_f32;
    std::vector<uint16_t> packed_bf16;
  };

  static Problem make(const ConvCase& c, uint32_t seed) {
    Problem p{c, (c.h + c.pad[0] + c.pad[2] - c.k) / c.stride + 1, (c.w + c.pad[1] + c.pad[3] - c.k) / c.stride + 1, {}, {}, {}, {}, {}};
    p.x = random_floats(size_t(c.h * c.w * c.ci), seed);
    p.w = random_floats(size_t(c.co * c.k * c.k * c.ci), seed + 1, -0.3f, 0.3f);
    p.b = random_floats(size_t(c.co), seed + 2);
    const int64_t k = c.k * c.k * c.ci;
    p.packed_f32.resize(kernels::packed_f32_elements(c.co, k));
    kernels::pack_f32(p.w.data(), c.co, k, p.packed_f32.data());
    p.packed_bf16.resize(kernels::packed_bf16_elements(c.co, k));
    kernels::pack_bf16(p.w.data(), c.co, k, p.packed_bf16.data());
    return p;
  }

  std::vector<float> run(const Problem& p, bool bf16, const std::vector<std::pair<int64_t, int64_t>>& ranges) const {
    std::vector<float> y(size_t(p.ho * p.wo * p.c.co), -7.0f);
    std::vector<float> scratch(kernels::conv2d_scratch_bytes(p.c.k, p.c.k, p.c.ci, p.c.co) / sizeof(float) + 1);
    for (const auto& [begin, end] : ranges) {
      kernels::Conv2dArgs a;
      a.h = p.c.h, a.w = p.c.w, a.ci = p.c.ci, a.ho = p.ho, a.wo = p.wo, a.co = p.c.co;
      a.kh = a.kw = p.c.k, a.stride = p.c.stride, a.pad_top = p.c.pad[0], a.pad_left = p.c.pad[1];
      a.x = p.x.data();
      a.weight = bf16 ? static_cast<const void*>(p.packed_bf16.data()) : static_cast<const void*>(p.packed_f32.data());
      a.bias = p.b.data();
      a.y = y.data();
      a.m_begin = begin, a.m_end = end;
      a.scratch = scratch.data(), a.scratch_bytes = scratch.size() * sizeof(float);
      kernels::conv2d(a, bf16 ? table().bf16_gemm : table().f32_gemm);
    }
    return y;
  }

  static std::vector<float> reference(const Problem& p) {
    const ConvCase& c = p.c;
    return testing::reference_op(Op::Conv2d,
                                 {Tensor::from_f32({c.h, c.w, c.ci}, p.x), Tensor::from_f32({c.co, c.k, c.k, c.ci}, p.w),
                                  Tensor::from_f32({c.co}, p.b)},
                                 Attrs().set("stride", double(c.stride)).set("pad", c.pad))
        .to_f32();
  }
};

TEST_P(Conv2dKernel, MatchesTheReferenceF32AndBf16) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  uint32_t seed = 100;
  for (const ConvCase& c : kCases) {
    const Problem p = make(c, seed += 3);
    const std::vector<float> want = reference(p);
    const int64_t m = p.ho * p.wo;
    EXPECT_TRUE(all_close(run(p, false, {{0, m}}), want, 1e-5, 1e-4)) << "f32 " << c.h << "x" << c.w << "x" << c.ci << " -> " << c.co;
    EXPECT_TRUE(all_close(run(p, true, {{0, m}}), want, testing::kBf16Atol, testing::kBf16Rtol))
        << "bf16 " << c.h << "x" << c.w << "x" << c.ci << " -> " << c.co;
  }
}

TEST_P(Conv2dKernel, PixelRangesReproduceTheWholeCall) {
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  const Problem p = make({24, 23, 10, 20, 3, 1, {1, 1, 1, 1}}, 7);  // 552 pixels: 4 strips and a part
  const int64_t m = p.ho * p.wo;
  for (const bool bf16 : {false, true}) {
    const std::vector<float> whole = run(p, bf16, {{0, m}});
    // Ranges at strip multiples (as the engine splits) and not.
    EXPECT_EQ(run(p, bf16, {{0, 128}, {128, 384}, {384, m}}), whole) << (bf16 ? "bf16" : "f32");
    EXPECT_EQ(run(p, bf16, {{0, 1}, {1, 300}, {300, m}}), whole) << (bf16 ? "bf16" : "f32");
  }
}

TEST_P(Conv2dKernel, AddsTheSkipConnectionInPlace) {  // y = residual + conv, the residual read from y itself
  WAM_SKIP_UNSUPPORTED_GEMM_CASE(GetParam());
  const Problem p = make({12, 10, 16, 20, 3, 1, {1, 1, 1, 1}}, 31);
  const std::vector<float> conv = reference(p), skip = random_floats(conv.size(), 32);
  for (const bool bf16 : {false, true}) {
    std::vector<float> y = skip;
    std::vector<float> scratch(kernels::conv2d_scratch_bytes(3, 3, 16, 20) / sizeof(float) + 1);
    kernels::Conv2dArgs a;
    a.h = 12, a.w = 10, a.ci = 16, a.ho = p.ho, a.wo = p.wo, a.co = 20, a.kh = a.kw = 3, a.pad_top = a.pad_left = 1;
    a.x = p.x.data();
    a.weight = bf16 ? static_cast<const void*>(p.packed_bf16.data()) : static_cast<const void*>(p.packed_f32.data());
    a.bias = p.b.data(), a.residual = y.data(), a.y = y.data();
    a.m_begin = 0, a.m_end = p.ho * p.wo;
    a.scratch = scratch.data(), a.scratch_bytes = scratch.size() * sizeof(float);
    kernels::conv2d(a, bf16 ? table().bf16_gemm : table().f32_gemm);
    std::vector<float> want(conv.size());
    for (size_t i = 0; i < want.size(); ++i) want[i] = skip[i] + conv[i];
    EXPECT_TRUE(all_close(y, want, bf16 ? testing::kBf16Atol : 1e-5, bf16 ? testing::kBf16Rtol : 1e-4)) << (bf16 ? "bf16" : "f32");
  }
}

TEST(Conv2dKernel, WorksWithoutScratch) {  // the kernel's own buffers: the same result
  const ConvCase c{10, 9, 12, 20, 3, 2, {0, 0, 1, 1}};
  std::vector<float> x = random_floats(size_t(c.h * c.w * c.ci), 1), w = random_floats(size_t(c.co * 9 * c.ci), 2);
  std::vector<float> packed(kernels::packed_f32_elements(c.co, 9 * c.ci));
  kernels::pack_f32(w.data(), c.co, 9 * c.ci, packed.data());
  const int64_t ho = 5, wo = 5;
  std::vector<float> a(size_t(ho * wo * c.co)), b(a.size());
  std::vector<float> scratch(kernels::conv2d_scratch_bytes(3, 3, c.ci, c.co) / sizeof(float));
  for (float* y : {a.data(), b.data()}) {
    kernels::Conv2dArgs args;
    args.h = c.h, args.w = c.w, args.ci = c.ci, args.ho = ho, args.wo = wo, args.co = c.co, args.kh = args.kw = 3, args.stride = 2;
    args.x = x.data(), args.weight = packed.data(), args.y = y, args.m_begin = 0, args.m_end = ho * wo;
    if (y == a.data()) args.scratch = scratch.data(), args.scratch_bytes = scratch.size() * sizeof(float);
    kernels::conv2d(args, kernels::kernel_table(kernels::Isa::portable).f32_gemm);
  }
  EXPECT_EQ(a, b);
}

INSTANTIATE_TEST_SUITE_P(AllIsas, Conv2dKernel, ::testing::ValuesIn(testing::gemm_cases()), testing::gemm_case_test_name);

}  // namespace
}  // namespace wam
