#include "runtime/gate.h"

#include <algorithm>
#include <climits>
#include <cmath>
#include <opencv2/core.hpp>

#include "base/error.h"

namespace wam {

struct GateMetric::Scratch {
  std::vector<double> p_prev, p_next;  // one arm's p_t and p_{t+1}
  std::vector<double> c;               // its c_t, t = 0 .. H-3
  cv::Mat diff;                        // |a - b| of two frames, CV_8UC3
};

namespace {

void check_frame_size(int64_t height, int64_t width) {
  if (height < kGateGrid || width < kGateGrid)
    fail("frames: ", height, " x ", width, " pixels is smaller than the gate's ", kGateGrid, " x ", kGateGrid, " patch grid");
  if (height > INT_MAX || width > INT_MAX / 3) fail("frames: ", height, " x ", width, " pixels is too large");
}

}  // namespace

double quantile_linear(double* values, size_t count, double q) {
  if (count == 0) fail("quantile of no values");
  if (!(q >= 0 && q <= 1)) fail("quantile ", q, " is outside [0, 1]");
  std::sort(values, values + count);
  const double position = q * double(count - 1);
  const size_t low = size_t(position);
  if (low + 1 >= count) return values[count - 1];
  return values[low] + (position - double(low)) * (values[low + 1] - values[low]);
}

double ecdf(const std::vector<double>& samples, double x) {
  if (samples.empty()) fail("an ECDF needs at least one sample");
  size_t at_most = 0;
  for (double s : samples) at_most += s <= x;
  return double(at_most) / double(samples.size());
}

int gate_budget(double u, int max_budget, double gamma) {
  if (!(u >= 0 && u <= 1)) fail("gate: u = ", u, " is outside [0, 1]");
  if (max_budget < 1) fail("gate.max_budget: expected a positive integer, got ", max_budget);
  const double n = std::floor(double(max_budget) * std::pow(u, gamma)) + 1;
  return n >= double(max_budget) ? max_budget : int(n);
}

GateDecision gate_decide(double coordination_raw, double visual_raw, const GateStats& stats) {
  GateDecision d;
  d.coordination_raw = coordination_raw;
  d.visual_raw = visual_raw;
  d.coordination = ecdf(stats.coordination, coordination_raw);
  d.visual = 1.0 - ecdf(stats.visual, visual_raw);
  d.combined = 0.5 * (d.coordination + d.visual);
  d.u = ecdf(stats.combined, d.combined);
  d.budget = gate_budget(d.u, stats.max_budget, stats.gamma);
  return d;
}

GateMetric::GateMetric() : scratch_(std::make_unique<Scratch>()) {}
GateMetric::~GateMetric() = default;
GateMetric::GateMetric(GateMetric&&) noexcept = default;
GateMetric& GateMetric::operator=(GateMetric&&) noexcept = default;

double GateMetric::arm_coordination(const float* probe_action, int64_t horizon, int64_t action_dim, const std::vector<int>& arm) {
  if (!probe_action) fail("probe action: no data");
  if (horizon < 3) fail("probe action: horizon ", horizon, " < 3; the gate's coordination metric needs 3 actions");
  if (action_dim < 1) fail("probe action: action_dim ", action_dim, " < 1");
  if (arm.empty()) fail("gate.arms: an arm has no joints");
  for (int j : arm) {
    if (j < 0 || j >= action_dim) fail("gate.arms: joint ", j, " is out of range for action_dim ", action_dim);
    for (int64_t t = 0; t < horizon; ++t)
      if (!std::isfinite(probe_action[t * action_dim + j])) fail("probe action [", t, ", ", j, "]: not finite");
  }
  Scratch& s = *scratch_;
  const size_t n = arm.size();
  s.p_prev.resize(n);
  s.p_next.resize(n);
  s.c.resize(size_t(horizon - 2));
  // p_t: each joint's share of the arm's motion from q_t to q_{t+1}.
  auto shares = [&](int64_t t, std::vector<double>& p) {
    double total = 0;
    for (size_t k = 0; k < n; ++k) {
      p[k] = std::fabs(double(probe_action[(t + 1) * action_dim + arm[k]]) - double(probe_action[t * action_dim + arm[k]]));
      total += p[k];
    }
    for (size_t k = 0; k < n; ++k) p[k] /= total + kGateEpsilon;
  };
  shares(0, s.p_prev);
  for (int64_t t = 0; t + 2 < horizon; ++t) {
    shares(t + 1, s.p_next);
    double change = 0;
    for (size_t k = 0; k < n; ++k) change += std::fabs(s.p_next[k] - s.p_prev[k]);
    s.c[size_t(t)] = change;
    std::swap(s.p_prev, s.p_next);
  }
  return quantile_linear(s.c.data(), s.c.size(), kGateQuantile);
}

double GateMetric::coordination_raw(const float* probe_action, int64_t horizon, int64_t action_dim,
                                    const std::vector<std::vector<int>>& arms) {
  if (arms.empty()) fail("gate.arms: no arms");
  double worst = 0;
  for (const std::vector<int>& arm : arms) worst = std::max(worst, arm_coordination(probe_action, horizon, action_dim, arm));
  return worst;
}

std::array<double, kGateGrid * kGateGrid> GateMetric::patch_mean_differences(const uint8_t* a, const uint8_t* b, int64_t height,
                                                                              int64_t width) {
  if (!a || !b) fail("frames: no data");
  check_frame_size(height, width);
  // Headers over the caller's pixels (OpenCV does not write through them); diff is reallocated only when the
  // frame size changes.
  const cv::Mat image_a(int(height), int(width), CV_8UC3, const_cast<uint8_t*>(a));
  const cv::Mat image_b(int(height), int(width), CV_8UC3, const_cast<uint8_t*>(b));
  cv::Mat& diff = scratch_->diff;
  cv::absdiff(image_a, image_b, diff);
  std::array<double, kGateGrid * kGateGrid> means{};
  for (int i = 0; i < kGateGrid; ++i) {
    const int y0 = int(i * height / kGateGrid), y1 = int((i + 1) * height / kGateGrid);
    for (int j = 0; j < kGateGrid; ++j) {
      const int x0 = int(j * width / kGateGrid), x1 = int((j + 1) * width / kGateGrid);
      const cv::Scalar m = cv::mean(diff(cv::Rect(x0, y0, x1 - x0, y1 - y0)));
      means[size_t(i * kGateGrid + j)] = (m[0] + m[1] + m[2]) / 3.0;  // every channel has the patch's pixel count
    }
  }
  return means;
}

double GateMetric::patch_difference(const uint8_t* a, const uint8_t* b, int64_t height, int64_t width) {
  std::array<double, kGateGrid * kGateGrid> means = patch_mean_differences(a, b, height, width);
  return quantile_linear(means.data(), means.size(), kGateQuantile);
}

double GateMetric::visual_raw(const uint8_t* frames, int64_t height, int64_t width) {
  if (!frames) fail("frames: no data");
  check_frame_size(height, width);
  const int64_t frame = height * width * 3;
  const double older = patch_difference(frames, frames + frame, height, width);          // D(I_{t-2}, I_{t-1})
  const double newer = patch_difference(frames + frame, frames + 2 * frame, height, width);  // D(I_{t-1}, I_t)
  return std::fabs(newer - older) / (0.5 * (newer + older) + kGateEpsilon);
}

GateDecision GateMetric::evaluate(const float* probe_action, int64_t horizon, int64_t action_dim, const uint8_t* frames,
                                  int64_t height, int64_t width, const GateStats& stats) {
  check_gate_stats(stats, action_dim);
  const double c = coordination_raw(probe_action, horizon, action_dim, stats.arms);
  const double v = visual_raw(frames, height, width);
  return gate_decide(c, v, stats);
}

}  // namespace wam
