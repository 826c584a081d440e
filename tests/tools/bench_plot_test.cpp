// `wam bench --plot` (tools/bench_plot.h): the PNG is written at its documented size, is not blank, draws its
// parts, and a path it cannot write (or a row without calls) is an error naming it. What the figure shows is
// checked by eye (docs/performance.md has a sample); tests/tools/cli_test.cpp runs it through `wam bench`.
#include "tools/bench_plot.h"

#include <gmock/gmock.h>

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <opencv2/imgcodecs.hpp>
#include <utility>

#include "tests/test_util.h"

namespace wam {
namespace {

using ::testing::HasSubstr;

// Rows shaped like a bench of a small bundle: a prologue of 10 ms, steps of 3 ms, some spread; an adaptive
// policy with a scheduler and varying budgets.
std::vector<PlotRow> sample_rows() {
  std::vector<PlotRow> rows;
  for (int k : {1, 2, 4, 10}) {
    PlotRow row{"fixed:" + std::to_string(k), true, {}};
    for (int i = 0; i < 7; ++i) {
      const double jitter = 0.2 * (i % 3);
      row.calls.push_back({k, 10.0 + 3.0 * k + jitter + 0.1, 10.0 + jitter, 3.0 * k, 0});
    }
    rows.push_back(row);
  }
  PlotRow adaptive{"adaptive", false, {}};
  for (int i = 0; i < 7; ++i) {
    const int k = 2 + i % 4;
    adaptive.calls.push_back({k, 10.6 + 3.0 * k, 10.0, 3.0 * k, 0.5});
  }
  rows.push_back(adaptive);
  return rows;
}

PlotContext sample_context() {
  return {"Test CPU @ 3.0GHz", "avx2", 2, "model.wamb", "bf16", 123456789, 7, 3, true, false, 0};
}

size_t pixels_of(const cv::Mat& image, const cv::Vec3b& colour) {
  size_t n = 0;
  for (int y = 0; y < image.rows; ++y)
    for (int x = 0; x < image.cols; ++x) n += image.at<cv::Vec3b>(y, x) == colour;
  return n;
}

TEST(BenchPlot, WritesAPngOfItsSizeWithBarsPointsAndText) {
  testing::TempDir dir;
  const std::string path = (dir / "plot.png").string();
  write_latency_plot(path, sample_rows(), sample_context());
  const cv::Mat image = cv::imread(path, cv::IMREAD_COLOR);
  ASSERT_FALSE(image.empty()) << path;
  EXPECT_EQ(image.cols, kLatencyPlotWidth);
  EXPECT_EQ(image.rows, kLatencyPlotHeight);
  const size_t white = pixels_of(image, cv::Vec3b(255, 255, 255));
  EXPECT_LT(white, size_t(image.total() * 0.95));  // not blank: bars, text, axes
  EXPECT_GT(pixels_of(image, cv::Vec3b(180, 119, 31)), 1000u);  // the prologue's blue
  EXPECT_GT(pixels_of(image, cv::Vec3b(14, 127, 255)), 1000u);  // the steps' orange
}

// With camera images (wam bench --images) each bar stacks, from the bottom: the canvas (olive), the image
// encoder (cyan), then the prologue (blue) and the steps; without them neither colour is drawn.
TEST(BenchPlot, StacksTheCanvasAndTheEncoderUnderThePrologue) {
  testing::TempDir dir;
  const std::string path = (dir / "plot.png").string();
  const cv::Vec3b canvas(34, 189, 188), encoder(207, 190, 23), prologue(180, 119, 31);
  // The lowest and highest row of `colour` left of the legend (x < 870, the axes' right edge).
  auto rows_of = [](const cv::Mat& image, const cv::Vec3b& colour) {
    int lo = image.rows, hi = -1;
    for (int y = 0; y < image.rows; ++y)
      for (int x = 0; x < 870; ++x)
        if (image.at<cv::Vec3b>(y, x) == colour) lo = std::min(lo, y), hi = std::max(hi, y);
    return std::pair{lo, hi};
  };
  {
    write_latency_plot(path, sample_rows(), sample_context());
    const cv::Mat image = cv::imread(path, cv::IMREAD_COLOR);
    EXPECT_EQ(pixels_of(image, canvas), 0u);
    EXPECT_EQ(pixels_of(image, encoder), 0u);
  }
  std::vector<PlotRow> rows = sample_rows();
  for (PlotRow& row : rows)
    for (PlotCall& call : row.calls) call.canvas_ms = 2.0, call.encoder_ms = 6.0, call.call_ms += 8.0;
  PlotContext context = sample_context();
  context.images = 3;
  write_latency_plot(path, rows, context);
  const cv::Mat image = cv::imread(path, cv::IMREAD_COLOR);
  ASSERT_FALSE(image.empty());
  EXPECT_GT(pixels_of(image, canvas), 1000u);
  EXPECT_GT(pixels_of(image, encoder), 1000u);
  const auto [canvas_top, canvas_bottom] = rows_of(image, canvas);
  const auto [encoder_top, encoder_bottom] = rows_of(image, encoder);
  const auto [prologue_top, prologue_bottom] = rows_of(image, prologue);
  ASSERT_GE(canvas_bottom, 0);
  ASSERT_GE(encoder_bottom, 0);
  ASSERT_GE(prologue_bottom, 0);
  EXPECT_LT(prologue_bottom, encoder_top);  // y grows downwards: the prologue above the encoder
  EXPECT_LT(encoder_bottom, canvas_top);    // the encoder above the canvas
  EXPECT_GT(encoder_bottom - encoder_top, 2 * (canvas_bottom - canvas_top));  // 6 ms against 2 ms
}

TEST(BenchPlot, DrawsOneRowOfOneCallAndReplacesAnExistingFile) {
  testing::TempDir dir;
  const std::string path = (dir / "plot.png").string();
  std::ofstream(path) << "old";
  write_latency_plot(path, {{"fixed:1", true, {{1, 12.0, 9.0, 3.0, 0}}}}, {});  // no band, an empty caption context
  const cv::Mat image = cv::imread(path, cv::IMREAD_COLOR);
  ASSERT_FALSE(image.empty());
  EXPECT_EQ(image.cols, kLatencyPlotWidth);
  EXPECT_EQ(image.rows, kLatencyPlotHeight);
  // Policies alone (a bench of --budgets none is not possible, but the plot does not need bars).
  write_latency_plot(path, {{"gate", false, {{1, 12.0, 9.0, 3.0, 0}, {10, 45.0, 9.0, 36.0, 0}}}}, sample_context());
  EXPECT_FALSE(cv::imread(path, cv::IMREAD_COLOR).empty());
}

TEST(BenchPlot, AnUnwritablePathOrARowWithoutCallsIsAnErrorNamingIt) {
  testing::TempDir dir;
  const std::string missing = (dir / "no-such-dir" / "plot.png").string();
  try {
    write_latency_plot(missing, sample_rows(), sample_context());
    ADD_FAILURE() << "no error for " << missing;
  } catch (const Error& e) {
    EXPECT_THAT(e.what(), HasSubstr(missing));
  }
  EXPECT_FALSE(std::filesystem::exists(missing));
  const std::string directory = (dir / "a-directory.png").string();
  std::filesystem::create_directory(directory);
  try {
    write_latency_plot(directory, sample_rows(), sample_context());
    ADD_FAILURE() << "no error for " << directory;
  } catch (const Error& e) {
    EXPECT_THAT(e.what(), HasSubstr(directory));
  }
  std::vector<PlotRow> rows = sample_rows();
  rows.push_back({"fixed:7", true, {}});
  try {
    write_latency_plot((dir / "plot.png").string(), rows, sample_context());
    ADD_FAILURE() << "no error for a row without calls";
  } catch (const Error& e) {
    EXPECT_THAT(e.what(), HasSubstr("fixed:7 has no calls"));
  }
  EXPECT_FALSE(std::filesystem::exists(dir / "plot.png"));
}

TEST(BenchPlot, TheHostCpuModelComesFromProcCpuinfo) {
  const std::string cpu = host_cpu_model();
  EXPECT_FALSE(cpu.empty());
  std::ifstream in("/proc/cpuinfo");
  const std::string all((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  if (all.find("model name") != std::string::npos) EXPECT_THAT(all, HasSubstr(cpu));
  else EXPECT_EQ(cpu, "unknown CPU");
}

}  // namespace
}  // namespace wam
