#include "tools/bench_plot.h"

#include <algorithm>
#include <iomanip>
#include <string_view>
#include <vector>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "base/atomic_file.h"
#include "base/error.h"

namespace wam {

void write_latency_plot(const std::string& path, const std::vector<PlotPoint>& fixed, const std::vector<PlotPoint>& policies,
                        const std::string& title) {
  const int width = 900, height = 600, left = 90, right = 30, top = 60, bottom = 70;
  cv::Mat image(height, width, CV_8UC3, cv::Scalar(255, 255, 255));
  double max_budget = 1, max_ms = 1e-3;
  for (const auto* points : {&fixed, &policies})
    for (const PlotPoint& p : *points) max_budget = std::max(max_budget, p.budget), max_ms = std::max(max_ms, p.call_ms);
  max_ms *= 1.1;
  auto at = [&](double budget, double ms) {
    return cv::Point(left + int((budget / max_budget) * (width - left - right)), height - bottom - int((ms / max_ms) * (height - top - bottom)));
  };
  const cv::Scalar black(0, 0, 0), grey(200, 200, 200), blue(180, 90, 20);
  const auto font = cv::FONT_HERSHEY_SIMPLEX;
  for (int i = 0; i <= 5; ++i) {  // horizontal grid with the latency ticks
    const double ms = max_ms * i / 5;
    cv::line(image, at(0, ms), at(max_budget, ms), grey, 1);
    cv::putText(image, cat(std::setprecision(3), ms, " ms"), at(0, ms) + cv::Point(-80, 5), font, 0.45, black, 1, cv::LINE_AA);
  }
  for (int k = 1; k <= int(max_budget); ++k) cv::putText(image, std::to_string(k), at(k, 0) + cv::Point(-5, 22), font, 0.45, black, 1, cv::LINE_AA);
  cv::line(image, at(0, 0), at(max_budget, 0), black, 1);
  cv::line(image, at(0, 0), at(0, max_ms), black, 1);
  cv::putText(image, "budget K (policies: mean K)", cv::Point(width / 2 - 110, height - 20), font, 0.55, black, 1, cv::LINE_AA);
  cv::putText(image, "call latency p50: " + title, cv::Point(left, 35), font, 0.55, black, 1, cv::LINE_AA);
  for (size_t i = 0; i + 1 < fixed.size(); ++i) cv::line(image, at(fixed[i].budget, fixed[i].call_ms), at(fixed[i + 1].budget, fixed[i + 1].call_ms), blue, 2, cv::LINE_AA);
  for (const PlotPoint& p : fixed) cv::circle(image, at(p.budget, p.call_ms), 4, blue, cv::FILLED, cv::LINE_AA);
  const cv::Scalar colours[] = {cv::Scalar(40, 40, 220), cv::Scalar(40, 160, 40), cv::Scalar(160, 40, 160)};
  for (size_t i = 0; i < policies.size(); ++i) {
    const cv::Point c = at(policies[i].budget, policies[i].call_ms);
    cv::drawMarker(image, c, colours[i % 3], cv::MARKER_DIAMOND, 16, 3, cv::LINE_AA);
    cv::putText(image, policies[i].label, c + cv::Point(10, -10), font, 0.55, colours[i % 3], 1, cv::LINE_AA);
  }
  // Encoded in memory, then written whole (base/atomic_file.h), so an existing plot is replaced or kept.
  std::vector<unsigned char> png;
  bool encoded = false;
  try {
    encoded = cv::imencode(".png", image, png);
  } catch (const cv::Exception& e) {
    fail(path, ": cannot encode the plot (", e.what(), ")");
  }
  if (!encoded) fail(path, ": cannot encode the plot as PNG");
  write_file_atomically(path, std::string_view(reinterpret_cast<const char*>(png.data()), png.size()));
}

}  // namespace wam
