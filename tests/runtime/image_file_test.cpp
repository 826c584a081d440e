// runtime/image_file.h: what each kind of PNG becomes, and the refusals. Against Pillow's convert("RGB"):
// tests/reference/canvas_test.py.
#include "runtime/image_file.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <fstream>
#include <iterator>
#include <string>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <vector>

#include "base/error.h"
#include "tests/test_util.h"

namespace wam {
namespace {

using testing::TempDir;
using testing::throws_with;

TEST(ImageFile, RgbRoundTripsThroughPng) {
  TempDir dir;
  RgbImage im(3, 5);
  for (size_t i = 0; i < im.pixels.size(); ++i) im.pixels[i] = uint8_t(i * 5);
  write_rgb_png(dir / "a.png", im.view());
  const RgbImage back = read_rgb_image(dir / "a.png");
  EXPECT_EQ(back.height, 3);
  EXPECT_EQ(back.width, 5);
  EXPECT_EQ(back.pixels, im.pixels);
  // And the file is RGB as any other reader sees it: OpenCV's BGR has the channels swapped.
  const cv::Mat bgr = cv::imread((dir / "a.png").string(), cv::IMREAD_UNCHANGED);
  ASSERT_EQ(bgr.type(), CV_8UC3);
  EXPECT_EQ(bgr.at<cv::Vec3b>(0, 0)[0], im.pixels[2]);
}

TEST(ImageFile, GrayAndAlphaBecomeRgb) {
  TempDir dir;
  cv::Mat gray(2, 2, CV_8UC1);
  gray.at<uint8_t>(0, 0) = 9, gray.at<uint8_t>(0, 1) = 99, gray.at<uint8_t>(1, 0) = 199, gray.at<uint8_t>(1, 1) = 255;
  ASSERT_TRUE(cv::imwrite((dir / "gray.png").string(), gray));
  EXPECT_EQ(read_rgb_image(dir / "gray.png").pixels,
            (std::vector<uint8_t>{9, 9, 9, 99, 99, 99, 199, 199, 199, 255, 255, 255}));
  cv::Mat bgra(1, 2, CV_8UC4, cv::Scalar(1, 2, 3, 0));  // fully transparent: the color stays, not composited
  bgra.at<cv::Vec4b>(0, 1) = cv::Vec4b(40, 50, 60, 128);
  ASSERT_TRUE(cv::imwrite((dir / "rgba.png").string(), bgra));
  EXPECT_EQ(read_rgb_image(dir / "rgba.png").pixels, (std::vector<uint8_t>{3, 2, 1, 60, 50, 40}));
}

TEST(ImageFile, RefusesWhatIsNotAnEightBitPngOrJpeg) {
  TempDir dir;
  ASSERT_TRUE(cv::imwrite((dir / "deep.png").string(), cv::Mat(2, 2, CV_16UC3, cv::Scalar(1000, 2000, 3000))));
  EXPECT_TRUE(throws_with([&] { read_rgb_image(dir / "deep.png"); }, {(dir / "deep.png").string() + ": a 16-bit image"}));
  ASSERT_TRUE(cv::imwrite((dir / "frame.bmp").string(), cv::Mat(2, 2, CV_8UC3, cv::Scalar(1, 2, 3))));
  EXPECT_TRUE(throws_with([&] { read_rgb_image(dir / "frame.bmp"); }, {"frame.bmp: not a PNG or JPEG file"}));
  std::ofstream(dir / "cut.png", std::ios::binary) << "\x89PNG\r\n\x1a\n and then nothing";
  EXPECT_TRUE(throws_with([&] { read_rgb_image(dir / "cut.png"); }, {"cut.png: a damaged or truncated PNG"}));
  // A flipped bit in the pixels' chunk: its CRC no longer matches (found before libpng, which would print).
  write_rgb_png(dir / "flip.png", RgbImage(4, 4).view());
  std::string bytes;
  {
    std::ifstream in(dir / "flip.png", std::ios::binary);
    bytes.assign(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
  }
  const size_t idat = bytes.find("IDAT");
  ASSERT_NE(idat, std::string::npos);
  bytes[idat + 6] ^= 1;
  std::ofstream(dir / "flip.png", std::ios::binary) << bytes;
  EXPECT_TRUE(throws_with([&] { read_rgb_image(dir / "flip.png"); }, {"flip.png: a damaged PNG (chunk ", "'IDAT', fails its CRC)"}));
  std::ofstream(dir / "cut.jpg", std::ios::binary) << "\xff\xd8\xff";
  EXPECT_TRUE(throws_with([&] { read_rgb_image(dir / "cut.jpg"); }, {"cut.jpg: a truncated JPEG"}));
  // A real JPEG cut short: libjpeg would decode it (gray fill); Pillow refuses it, and so does this.
  std::vector<uchar> jpeg;
  ASSERT_TRUE(cv::imencode(".jpg", cv::Mat(32, 32, CV_8UC3, cv::Scalar(9, 99, 199)), jpeg));
  std::ofstream(dir / "short.jpg", std::ios::binary).write(reinterpret_cast<const char*>(jpeg.data()), std::streamsize(jpeg.size() - 10));
  EXPECT_TRUE(throws_with([&] { read_rgb_image(dir / "short.jpg"); }, {"short.jpg: a truncated JPEG"}));
  EXPECT_TRUE(throws_with([&] { read_rgb_image(dir / "absent.png"); }, {"absent.png: no such file"}));
  EXPECT_TRUE(throws_with([&] { read_rgb_image(dir.path()); }, {": not a regular file"}));
}

TEST(ImageFile, ReadsJpeg) {
  TempDir dir;
  ASSERT_TRUE(cv::imwrite((dir / "f.jpg").string(), cv::Mat(8, 16, CV_8UC3, cv::Scalar(200, 100, 50))));
  const RgbImage im = read_rgb_image(dir / "f.jpg");
  EXPECT_EQ(im.height, 8);
  EXPECT_EQ(im.width, 16);
  EXPECT_NEAR(im.pixels[0], 50, 2);  // R (OpenCV's BGR 200, 100, 50)
  EXPECT_NEAR(im.pixels[2], 200, 2);
}

}  // namespace
}  // namespace wam
