// Weight packing against the layout comment of kernels/kernels.h, element by element: panels of 16 columns,
// F32 [panel][k][16], BF16 [panel][k/2][16][2] with k pairs interleaved, zeros (+0) past n and k, bf16 by
// round-to-nearest-even.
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

using kernels::kPanel;
using testing::random_floats;

uint32_t bits(float v) {
  uint32_t b;
  std::memcpy(&b, &v, 4);
  return b;
}

float from_bits(uint32_t b) {
  float v;
  std::memcpy(&v, &b, 4);
  return v;
}

TEST(PackTest, Sizes) {
  EXPECT_EQ(kernels::panel_count(0), 0);
  EXPECT_EQ(kernels::panel_count(1), 1);
  EXPECT_EQ(kernels::panel_count(16), 1);
  EXPECT_EQ(kernels::panel_count(17), 2);
  EXPECT_EQ(kernels::panel_count(3072), 192);
  EXPECT_EQ(kernels::packed_f32_elements(1, 1), 16u);
  EXPECT_EQ(kernels::packed_f32_elements(17, 3), 2u * 3 * 16);
  EXPECT_EQ(kernels::packed_f32_elements(3072, 3072), 3072u * 3072);
  EXPECT_EQ(kernels::packed_bf16_elements(1, 1), 32u);
  EXPECT_EQ(kernels::packed_bf16_elements(17, 3), 2u * 2 * 16 * 2);
  EXPECT_EQ(kernels::packed_bf16_elements(33, 4), 3u * 2 * 16 * 2);
  EXPECT_EQ(kernels::packed_bf16_elements(3072, 3072), 3072u * 3072);
}

struct NK {
  int64_t n, k;
};
const NK kShapes[] = {{1, 1}, {1, 7}, {15, 2}, {16, 16}, {17, 3}, {33, 5}, {100, 31}, {48, 64}};

TEST(PackTest, F32LayoutByIndex) {
  for (const NK s : kShapes) {
    SCOPED_TRACE(::testing::Message() << "n " << s.n << " k " << s.k);
    const std::vector<float> w = random_floats(size_t(s.n * s.k), uint32_t(s.n * 131 + s.k));
    // NaN-filled output: every element must be written.
    std::vector<float> out(kernels::packed_f32_elements(s.n, s.k), std::numeric_limits<float>::quiet_NaN());
    kernels::pack_f32(w.data(), s.n, s.k, out.data());
    for (int64_t p = 0; p < kernels::panel_count(s.n); ++p)
      for (int64_t kk = 0; kk < s.k; ++kk)
        for (int64_t j = 0; j < kPanel; ++j) {
          const int64_t col = p * kPanel + j;
          const float got = out[size_t((p * s.k + kk) * kPanel + j)];
          const float want = col < s.n ? w[size_t(col * s.k + kk)] : 0.0f;
          ASSERT_EQ(bits(got), bits(want)) << "panel " << p << " k " << kk << " lane " << j;
        }
  }
}

TEST(PackTest, Bf16LayoutByIndex) {
  for (const NK s : kShapes) {
    SCOPED_TRACE(::testing::Message() << "n " << s.n << " k " << s.k);
    const std::vector<float> w = random_floats(size_t(s.n * s.k), uint32_t(s.n * 137 + s.k));
    const int64_t pairs = (s.k + 1) / 2;
    std::vector<uint16_t> out(kernels::packed_bf16_elements(s.n, s.k), uint16_t{0x7fc1});
    kernels::pack_bf16(w.data(), s.n, s.k, out.data());
    for (int64_t p = 0; p < kernels::panel_count(s.n); ++p)
      for (int64_t pair = 0; pair < pairs; ++pair)
        for (int64_t j = 0; j < kPanel; ++j)
          for (int64_t half = 0; half < 2; ++half) {
            const int64_t col = p * kPanel + j, kk = 2 * pair + half;
            const uint16_t got = out[size_t(((p * pairs + pair) * kPanel + j) * 2 + half)];
            const uint16_t want = col < s.n && kk < s.k ? f32_to_bf16(w[size_t(col * s.k + kk)]) : uint16_t{0};
            ASSERT_EQ(got, want) << "panel " << p << " pair " << pair << " lane " << j << " half " << half;
          }
  }
}

// One row of weights (n = 1) whose packed values are, at k index i, out[2 * 16 * (i / 2) + i % 2].
TEST(PackTest, Bf16RoundsToNearestEven) {
  struct Case {
    float value;
    uint16_t want;
  };
  const Case cases[] = {
      {1.0f, 0x3f80},
      {from_bits(0x3f808000), 0x3f80},  // exactly halfway, even below: stays
      {from_bits(0x3f818000), 0x3f82},  // exactly halfway, odd below: rounds up to even
      {from_bits(0x3f808001), 0x3f81},  // just above halfway: up
      {from_bits(0x3f807fff), 0x3f80},  // just below halfway: down
      {-1.5f, 0xbfc0},
      {from_bits(0xbf818000), 0xbf82},  // negative halfway, odd below: away from zero to even
      {0.0f, 0x0000},
      {-0.0f, 0x8000},
      {std::numeric_limits<float>::infinity(), 0x7f80},
      {-std::numeric_limits<float>::infinity(), 0xff80},
      {from_bits(0x7f7fffff), 0x7f80},  // FLT_MAX rounds up to infinity, as PyTorch's .to(bfloat16) does
      {from_bits(0x00000001), 0x0000},  // the smallest denormal rounds to zero
      {from_bits(0x00018000), 0x0002},  // denormals round like normals
  };
  const int64_t k = std::size(cases);
  std::vector<float> w;
  for (const Case& c : cases) w.push_back(c.value);
  std::vector<uint16_t> out(kernels::packed_bf16_elements(1, k));
  kernels::pack_bf16(w.data(), 1, k, out.data());
  for (int64_t i = 0; i < k; ++i)
    EXPECT_EQ(out[size_t(2 * kPanel * (i / 2) + i % 2)], cases[i].want) << "value bits 0x" << std::hex << bits(cases[i].value);
}

TEST(PackTest, Bf16KeepsNaN) {
  const std::vector<float> w = {std::numeric_limits<float>::quiet_NaN(), from_bits(0x7f800001), from_bits(0xffffffff)};
  std::vector<uint16_t> out(kernels::packed_bf16_elements(1, 3));
  kernels::pack_bf16(w.data(), 1, 3, out.data());
  for (int64_t i = 0; i < 3; ++i) {
    const uint16_t b = out[size_t(2 * kPanel * (i / 2) + i % 2)];
    EXPECT_TRUE(std::isnan(bf16_to_f32(b))) << "element " << i << " packed as 0x" << std::hex << b;
  }
}

}  // namespace
}  // namespace wam
