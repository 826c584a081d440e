// `wam bench --plot` (tools/bench_plot.h): the PNG is written at its documented size, is not blank, draws its
// parts, and a path it cannot write (or a row without calls) is an error naming it. What the figure shows is
// checked by eye (docs/performance.md has a sample); tests/tools/cli_test.cpp runs it through `wam bench`.
#include "tools/bench_plot.h"

#include <gmock/gmock.h>

#include <filesystem>
#include <fstream>
#include <opencv2/imgcodecs.hpp>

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
