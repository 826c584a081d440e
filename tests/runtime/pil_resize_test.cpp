// runtime/pil_resize.h on cases worked by hand from Pillow's algorithm. The comparison with Pillow itself, on
// many sizes and images, is tests/reference/canvas_test.py.
#include "runtime/pil_resize.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <vector>

#include "base/error.h"
#include "tests/test_util.h"

namespace wam {
namespace {

using testing::throws_with;

RgbImage filled(int64_t h, int64_t w, uint8_t r, uint8_t g, uint8_t b) {
  RgbImage im(h, w);
  for (int64_t i = 0; i < h * w; ++i) im.pixels[size_t(3 * i)] = r, im.pixels[size_t(3 * i + 1)] = g, im.pixels[size_t(3 * i + 2)] = b;
  return im;
}

std::vector<int> reds(const RgbImage& im) {
  std::vector<int> out;
  for (int64_t i = 0; i < im.height * im.width; ++i) out.push_back(im.pixels[size_t(3 * i)]);
  return out;
}

TEST(PilResize, SameSizeIsACopyOfAStridedView) {
  // Rows 5 pixels apart in memory, 3 used: the padding must not leak in.
  std::vector<uint8_t> memory(2 * 5 * 3, 7);
  for (int i = 0; i < 9; ++i) memory[size_t(i)] = uint8_t(i), memory[size_t(15 + i)] = uint8_t(100 + i);
  const RgbImage out = pil_resize_bilinear(RgbView{memory.data(), 2, 3, 15}, 2, 3);
  EXPECT_EQ(out.pixels, (std::vector<uint8_t>{0, 1, 2, 3, 4, 5, 6, 7, 8, 100, 101, 102, 103, 104, 105, 106, 107, 108}));
}

// 320 -> 160: four taps per output, 1/8, 3/8, 3/8, 1/8 (the spec's example): an impulse at x = 10 reaches
// outputs 4 (as tap 4 of inputs 7..10) and 5 (tap 2 of 9..12). 255 * 3/8 = 95.6 and 255 / 8 = 31.9 in fixed
// point: (2^21 + 255 k) >> 22 = 96 and 32.
TEST(PilResize, HalvingTakesFourTaps) {
  RgbImage row = filled(1, 320, 0, 0, 0);
  row.pixels[3 * 10] = 255;
  const RgbImage out = pil_resize_bilinear(row.view(), 1, 160);
  std::vector<int> want(160, 0);
  want[4] = 32, want[5] = 96;
  EXPECT_EQ(reds(out), want);
}

// 2 -> 3: outputs centered at 1/3, 1, 5/3; the first and last read one input, the middle two with 1/2 each:
// (2^21 + 255 * 2^21) >> 22 = 128.
TEST(PilResize, UpscalingInterpolatesBetweenNeighbours) {
  RgbImage two = filled(1, 2, 0, 0, 0);
  two.pixels[3] = 255;
  EXPECT_EQ(reds(pil_resize_bilinear(two.view(), 1, 3)), (std::vector<int>{0, 128, 255}));
  // The same along the other axis: the vertical pass alone.
  RgbImage column = filled(2, 1, 0, 0, 0);
  column.pixels[3] = 255;
  EXPECT_EQ(reds(pil_resize_bilinear(column.view(), 3, 1)), (std::vector<int>{0, 128, 255}));
}

TEST(PilResize, ConstantImagesStayConstant) {
  const RgbImage in = filled(37, 53, 0, 200, 255);
  for (const auto& [h, w] : std::vector<std::pair<int64_t, int64_t>>{{1, 1}, {37, 20}, {10, 53}, {224, 224}, {5, 999}, {3, 7}}) {
    SCOPED_TRACE(::testing::Message() << h << " x " << w);
    const RgbImage out = pil_resize_bilinear(in.view(), h, w);
    ASSERT_EQ(out.height, h);
    ASSERT_EQ(out.width, w);
    EXPECT_EQ(out.pixels, filled(h, w, 0, 200, 255).pixels);
  }
}

TEST(PilResize, RejectsEmptyAndOverLargeSizes) {
  const RgbImage in = filled(2, 2, 1, 2, 3);
  EXPECT_TRUE(throws_with([&] { pil_resize_bilinear(in.view(), 0, 4); }, {"output size 0 x 4"}));
  EXPECT_TRUE(throws_with([&] { pil_resize_bilinear(in.view(), 4, kMaxImageSide + 1); }, {"outside 1 .. 16384"}));
  EXPECT_TRUE(throws_with([&] { pil_resize_bilinear(RgbView{in.pixels.data(), 2, 2, 5}, 4, 4); }, {"rows are shorter"}));
  EXPECT_TRUE(throws_with([&] { pil_resize_bilinear(RgbView{}, 4, 4); }, {"input size 0 x 0"}));
}

}  // namespace
}  // namespace wam
