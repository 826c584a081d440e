// runtime/canvas.h: where each camera lands, rotation, the cover crop, Python's rounding, the pixel formula and
// the errors. Bit-exactness against upstream's Pillow code is tests/reference/canvas_test.py.
#include "runtime/canvas.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <cstring>
#include <vector>

#include "base/error.h"
#include "importer/synth.h"
#include "tests/test_util.h"

namespace wam {
namespace {

using testing::throws_with;

RgbImage filled(int64_t h, int64_t w, uint8_t value) {
  RgbImage im(h, w);
  std::memset(im.pixels.data(), value, im.pixels.size());
  return im;
}

const uint8_t* at(const RgbImage& im, int64_t y, int64_t x) { return im.pixels.data() + 3 * (y * im.width + x); }

std::vector<RgbView> views(const std::vector<RgbImage>& images) {
  std::vector<RgbView> out;
  for (const RgbImage& im : images) out.push_back(im.view());
  return out;
}

// RoboTwin at the release's latent: constant frames of any size land as constants on their tiles.
TEST(Canvas, RobotwinTilesLandWhereTheConfigSays) {
  const CanvasConfig canvas = *preset_config("base", "robotwin").canvas;
  const std::vector<RgbImage> frames = {filled(240, 320, 10), filled(480, 640, 20), filled(7, 3, 30)};
  const RgbImage out = build_canvas(canvas, views(frames));
  ASSERT_EQ(out.height, 384);
  ASSERT_EQ(out.width, 320);
  for (int64_t y = 0; y < 384; ++y)
    for (int64_t x = 0; x < 320; ++x) {
      const uint8_t want = y < 256 ? 10 : x < 160 ? 20 : 30;
      ASSERT_EQ(at(out, y, x)[0], want) << "at [" << y << ", " << x << "]";
    }
}

// LIBERO rotates each frame by 180 degrees first: a frame's first pixel ends at its tile's last.
TEST(Canvas, Rotate180PutsTheFirstPixelLast) {
  const CanvasConfig canvas = *preset_config("tiny", "libero").canvas;
  ASSERT_EQ(canvas.cameras.size(), 2u);
  std::vector<RgbImage> frames = {filled(224, 224, 0), filled(224, 224, 0)};
  frames[0].pixels[0] = 255;                                // agentview [0, 0] red
  frames[1].pixels[3 * (224 * 224) - 1] = 200;              // wrist [223, 223] blue
  const RgbImage out = build_canvas(canvas, views(frames));  // same size: the cover fit is a copy
  ASSERT_EQ(out.height, 224);
  ASSERT_EQ(out.width, 448);
  EXPECT_EQ(at(out, 223, 223)[0], 255);
  EXPECT_EQ(at(out, 0, 224)[2], 200);
  EXPECT_EQ(at(out, 0, 0)[0], 0);
}

// Cover: a 224 x 448 frame into a 224 x 224 tile keeps its scale (max(224/448, 224/224) = 1) and gives its
// middle columns, from left = (448 - 224) // 2 = 112.
TEST(Canvas, CoverCropsTheMiddle) {
  const CanvasCamera camera{"wide", CanvasFit::kCover, 224, 224, 0, 0, false};
  RgbImage frame(224, 448);
  for (int64_t y = 0; y < 224; ++y)
    for (int64_t x = 0; x < 448; ++x) frame.row(y)[3 * x] = uint8_t(x / 2), frame.row(y)[3 * x + 1] = uint8_t(y);
  const RgbImage tile = fit_camera(camera, frame.view());
  ASSERT_EQ(tile.height, 224);
  ASSERT_EQ(tile.width, 224);
  for (int64_t x = 0; x < 224; ++x) EXPECT_EQ(at(tile, 5, x)[0], (x + 112) / 2);
  EXPECT_EQ(at(tile, 100, 7)[1], 100);
  // Stretch instead: the whole frame squeezed, so the first column is the frame's first.
  const RgbImage stretched = fit_camera({"wide", CanvasFit::kStretch, 224, 224, 0, 0, false}, frame.view());
  EXPECT_EQ(at(stretched, 5, 0)[0], 0);
  EXPECT_EQ(at(stretched, 5, 223)[0], 223);
}

// Python's round is half to even: 449 * 0.5 = 224.5 -> 224, 451 * 0.5 = 225.5 -> 226 (std::round: 225, 226).
TEST(Canvas, CoverSizeRoundsHalfToEven) {
  const CanvasCamera camera{"c", CanvasFit::kCover, 224, 224, 0, 0, false};
  EXPECT_EQ(cover_size(camera, 448, 449), (std::array<int64_t, 2>{224, 224}));
  EXPECT_EQ(cover_size(camera, 448, 451), (std::array<int64_t, 2>{224, 226}));
  EXPECT_EQ(cover_size(camera, 256, 256), (std::array<int64_t, 2>{224, 224}));
  EXPECT_EQ(cover_size(camera, 240, 320), (std::array<int64_t, 2>{224, 299}));  // 298.67
  EXPECT_EQ(cover_size(camera, 1, 3), (std::array<int64_t, 2>{224, 672}));
}

TEST(Canvas, PixelsAreChannelsFirstInMinusOneToOne) {
  RgbImage im(2, 3);
  for (size_t i = 0; i < im.pixels.size(); ++i) im.pixels[i] = uint8_t(i * 15);
  im.pixels[0] = 0, im.pixels[1] = 255;
  const std::vector<float> p = canvas_pixels(im.view());
  ASSERT_EQ(p.size(), 18u);
  EXPECT_EQ(p[0], -1.0f);                                           // R of [0, 0]
  EXPECT_EQ(p[6], 255.0f * static_cast<float>(2.0 / 255.0) - 1.0f);  // G of [0, 0]: channel plane 1
  for (int64_t c = 0; c < 3; ++c)
    for (int64_t i = 0; i < 6; ++i) {
      const uint8_t v = im.pixels[size_t(3 * i + c)];
      volatile float product = float(v) * static_cast<float>(2.0 / 255.0);
      EXPECT_EQ(p[size_t(c * 6 + i)], product - 1.0f) << "channel " << c << ", pixel " << i;
    }
}

TEST(Canvas, WrongImageCountsNameTheCamera) {
  const CanvasConfig canvas = *preset_config("base", "robotwin").canvas;
  const std::vector<RgbImage> two = {filled(4, 4, 0), filled(4, 4, 0)};
  EXPECT_TRUE(throws_with([&] { build_canvas(canvas, views(two)); },
                          {"expected 3 images, one per camera in this order: head, left, right; got 2",
                           "no image for camera \"right\""}));
  EXPECT_TRUE(throws_with([&] { build_canvas(canvas, {}); }, {"got 0", "no image for camera \"head\""}));
  const std::vector<RgbImage> four(4, filled(4, 4, 0));
  EXPECT_TRUE(throws_with([&] { build_canvas(canvas, views(four)); }, {"got 4 (1 more than the cameras)"}));
}

TEST(Canvas, BadFramesNameTheCamera) {
  const CanvasConfig canvas = *preset_config("base", "robotwin").canvas;
  const RgbImage ok = filled(4, 4, 0);
  std::vector<RgbView> frames = {ok.view(), RgbView{ok.pixels.data(), 0, 4, 12}, ok.view()};
  EXPECT_TRUE(throws_with([&] { build_canvas(canvas, frames); }, {"camera \"left\": the image is 0 x 4"}));
  frames[1] = RgbView{ok.pixels.data(), 4, 4, 11};
  EXPECT_TRUE(throws_with([&] { build_canvas(canvas, frames); }, {"camera \"left\": a row stride of 11 bytes"}));
  frames[1] = ok.view();
  frames[2].data = nullptr;
  EXPECT_TRUE(throws_with([&] { build_canvas(canvas, frames); }, {"camera \"right\""}));
}

}  // namespace
}  // namespace wam
