#include "tools/bench_plot.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iomanip>
#include <string_view>
#include <vector>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "base/atomic_file.h"
#include "base/error.h"

namespace wam {
namespace {

// The nearest-rank percentile, the rule of the bench table's p50 / p90 / p99.
double percentile(std::vector<double> v, double p) {
  std::sort(v.begin(), v.end());
  const size_t rank = size_t(std::ceil(p * double(v.size())));
  return v[std::min(v.size() - 1, rank > 0 ? rank - 1 : 0)];
}

// One row reduced to what the figure draws.
struct Summary {
  std::string label;
  bool fixed = false;
  double k = 0, k10 = 0, k90 = 0;  // mean budget; p10 and p90 of the budgets run
  double call50 = 0, call10 = 0, call90 = 0;
  double prologue50 = 0, steps50 = 0, scheduler50 = 0;
  double canvas50 = 0, encoder50 = 0;
  double parts() const { return canvas50 + encoder50 + prologue50 + scheduler50 + steps50; }
};

Summary summarize(const PlotRow& row) {
  if (row.calls.empty()) fail("plot: row ", row.label, " has no calls");
  Summary s;
  s.label = row.label;
  s.fixed = row.fixed;
  std::vector<double> k, call, prologue, steps, scheduler, canvas, encoder;
  for (const PlotCall& c : row.calls) {
    k.push_back(c.budget), call.push_back(c.call_ms), prologue.push_back(c.prologue_ms);
    steps.push_back(c.steps_ms), scheduler.push_back(c.scheduler_ms);
    canvas.push_back(c.canvas_ms), encoder.push_back(c.encoder_ms);
    s.k += double(c.budget) / double(row.calls.size());
  }
  s.k10 = percentile(k, 0.10), s.k90 = percentile(k, 0.90);
  s.call50 = percentile(call, 0.50), s.call10 = percentile(call, 0.10), s.call90 = percentile(call, 0.90);
  s.prologue50 = percentile(prologue, 0.50), s.steps50 = percentile(steps, 0.50), s.scheduler50 = percentile(scheduler, 0.50);
  s.canvas50 = percentile(canvas, 0.50), s.encoder50 = percentile(encoder, 0.50);
  return s;
}

// A tick step of 1, 2, 2.5 or 5 times a power of ten giving about `target` ticks over [0, range].
double nice_step(double range, int target) {
  const double raw = std::max(range, 1e-9) / target;
  const double magnitude = std::pow(10.0, std::floor(std::log10(raw)));
  for (double m : {1.0, 2.0, 2.5, 5.0})
    if (m * magnitude >= raw * (1 - 1e-9)) return m * magnitude;
  return 10 * magnitude;
}

std::string number(double v, int significant = 3) {
  char text[32];
  std::snprintf(text, sizeof text, "%.*g", significant, v);
  return text;
}

// Milliseconds to about three significant digits, without switching to an exponent: 3.14, 31.4, 314, 3142.
std::string ms_text(double ms) {
  char text[32];
  std::snprintf(text, sizeof text, "%.*f", ms < 10 ? 2 : ms < 100 ? 1 : 0, ms);
  return text;
}

const auto font = cv::FONT_HERSHEY_SIMPLEX;
const cv::Scalar black(0, 0, 0), grey(120, 120, 120), light_grey(225, 225, 225), white(255, 255, 255);
// BGR: matplotlib's tab10 blue, orange, purple, olive, cyan for the parts; red, green, brown, pink for the policies.
const cv::Scalar prologue_colour(180, 119, 31), steps_colour(14, 127, 255), scheduler_colour(189, 103, 148);
const cv::Scalar canvas_colour(34, 189, 188), encoder_colour(207, 190, 23);
const cv::Scalar band_colour(225, 185, 150);
const cv::Scalar policy_colours[] = {cv::Scalar(40, 39, 214), cv::Scalar(44, 160, 44), cv::Scalar(75, 86, 140), cv::Scalar(194, 119, 227)};

void text(cv::Mat& image, const std::string& s, cv::Point at, double scale, const cv::Scalar& colour, int thickness = 1) {
  cv::putText(image, s, at, font, scale, colour, thickness, cv::LINE_AA);
}
int text_width(const std::string& s, double scale, int thickness = 1) {
  int baseline = 0;
  return cv::getTextSize(s, font, scale, thickness, &baseline).width;
}
// Text with a white halo, readable over bars and grid lines.
void halo_text(cv::Mat& image, const std::string& s, cv::Point at, double scale, const cv::Scalar& colour) {
  cv::putText(image, s, at, font, scale, white, 4, cv::LINE_AA);
  text(image, s, at, scale, colour);
}

// Splits `s` at spaces into lines no wider than `width` pixels.
std::vector<std::string> wrap(const std::string& s, double scale, int width) {
  std::vector<std::string> lines;
  std::string line;
  size_t pos = 0;
  while (pos < s.size()) {
    const size_t space = std::min(s.find(' ', pos), s.size());
    const std::string word = s.substr(pos, space - pos);
    const std::string longer = line.empty() ? word : line + " " + word;
    if (!line.empty() && text_width(longer, scale) > width) {
      lines.push_back(line);
      line = word;
    } else {
      line = longer;
    }
    pos = space + 1;
  }
  if (!line.empty()) lines.push_back(line);
  return lines;
}

// A vertical (or horizontal) error bar with caps.
void whisker(cv::Mat& image, cv::Point from, cv::Point to, const cv::Scalar& colour, int cap, int thickness) {
  cv::line(image, from, to, colour, thickness, cv::LINE_AA);
  const cv::Point across = from.x == to.x ? cv::Point(cap, 0) : cv::Point(0, cap);
  for (const cv::Point& end : {from, to}) cv::line(image, end - across, end + across, colour, thickness, cv::LINE_AA);
}

}  // namespace

std::string host_cpu_model() {
  std::ifstream in("/proc/cpuinfo");
  for (std::string line; std::getline(in, line);) {
    if (line.rfind("model name", 0) != 0) continue;
    const size_t colon = line.find(':');
    if (colon == std::string::npos) continue;
    const size_t begin = line.find_first_not_of(" \t", colon + 1);
    if (begin != std::string::npos) return line.substr(begin);
  }
  return "unknown CPU";
}

void write_latency_plot(const std::string& path, const std::vector<PlotRow>& rows, const PlotContext& context) {
  std::vector<Summary> fixed, policies;
  for (const PlotRow& row : rows) (row.fixed ? fixed : policies).push_back(summarize(row));
  std::sort(fixed.begin(), fixed.end(), [](const Summary& a, const Summary& b) { return a.k < b.k; });

  const int width = kLatencyPlotWidth, height = kLatencyPlotHeight;
  const int left = 80, right = 870, top = 62, bottom = 600;  // the axes' box; the legend is right of it
  cv::Mat image(height, width, CV_8UC3, white);

  // Scales: K from 0 (where the steps' line meets the prologue) to past the largest budget; ms from 0.
  double max_k = 1, max_ms = 1e-3;
  for (const Summary& s : fixed) max_k = std::max(max_k, s.k), max_ms = std::max({max_ms, s.call90, s.parts()});
  for (const Summary& s : policies) max_k = std::max(max_k, s.k90), max_ms = std::max(max_ms, s.call90);
  const double k_hi = max_k + 0.7;
  const double ms_step = nice_step(max_ms * 1.04, 7);
  const double ms_hi = std::ceil(max_ms * 1.04 / ms_step) * ms_step;
  auto x_of = [&](double k) { return left + int(std::lround(k / k_hi * (right - left))); };
  auto y_of = [&](double ms) { return bottom - int(std::lround(ms / ms_hi * (bottom - top))); };
  auto at = [&](double k, double ms) { return cv::Point(x_of(k), y_of(ms)); };
  const int bar_half = std::clamp(int(0.3 * (right - left) / k_hi), 4, 34);

  // Grid and ticks.
  for (double ms = 0; ms <= ms_hi * (1 + 1e-9); ms += ms_step) {
    cv::line(image, at(0, ms), at(k_hi, ms), light_grey, 1);
    const std::string label = number(ms, 6);
    text(image, label, cv::Point(left - 8 - text_width(label, 0.45), y_of(ms) + 5), 0.45, black);
  }
  const int k_every = max_k <= 16 ? 1 : max_k <= 40 ? 5 : 10;
  for (int k = k_every; k <= int(max_k); k += k_every) {
    cv::line(image, cv::Point(x_of(k), bottom), cv::Point(x_of(k), bottom + 5), black, 1);
    const std::string label = std::to_string(k);
    text(image, label, cv::Point(x_of(k) - text_width(label, 0.45) / 2, bottom + 22), 0.45, black);
  }

  // The fixed budgets: the p10-p90 band under the bars, then the bars, the p50 line, the call ticks and whiskers.
  if (fixed.size() >= 2) {
    std::vector<cv::Point> band;
    for (const Summary& s : fixed) band.push_back(at(s.k, s.call90));
    for (auto s = fixed.rbegin(); s != fixed.rend(); ++s) band.push_back(at(s->k, s->call10));
    cv::Mat overlay = image.clone();
    cv::fillPoly(overlay, std::vector<std::vector<cv::Point>>{band}, band_colour, cv::LINE_AA);
    cv::addWeighted(overlay, 0.35, image, 0.65, 0, image);
  }
  for (const Summary& s : fixed) {
    const int x = x_of(s.k);
    double base = 0;
    for (const auto& [ms, colour] : {std::pair{s.canvas50, canvas_colour}, std::pair{s.encoder50, encoder_colour},
                                     std::pair{s.prologue50, prologue_colour}, std::pair{s.scheduler50, scheduler_colour},
                                     std::pair{s.steps50, steps_colour}}) {
      if (ms <= 0) continue;
      cv::rectangle(image, cv::Point(x - bar_half, y_of(base + ms)), cv::Point(x + bar_half, y_of(base)), colour, cv::FILLED);
      base += ms;
    }
    cv::rectangle(image, cv::Point(x - bar_half, y_of(base)), cv::Point(x + bar_half, bottom), grey, 1);
  }
  for (size_t i = 0; i + 1 < fixed.size(); ++i)
    cv::line(image, at(fixed[i].k, fixed[i].call50), at(fixed[i + 1].k, fixed[i + 1].call50), black, 1, cv::LINE_AA);
  for (const Summary& s : fixed) {
    const int x = x_of(s.k);
    cv::line(image, cv::Point(x - bar_half - 3, y_of(s.call50)), cv::Point(x + bar_half + 3, y_of(s.call50)), black, 2, cv::LINE_AA);
    whisker(image, at(s.k, s.call90), at(s.k, s.call10), black, 5, 1);
  }
  // Each budget's p50 call latency as a number under its K, where the numbers fit (not over the policies' points).
  const double slot = double(right - left) / k_hi;
  const bool numbers_fit = std::all_of(fixed.begin(), fixed.end(), [&](const Summary& s) { return text_width(ms_text(s.call50), 0.4) < 0.95 * slot; });
  if (numbers_fit && !fixed.empty()) {
    text(image, "p50 ms", cv::Point(left - 8 - text_width("p50 ms", 0.4), bottom + 42), 0.4, grey);
    for (const Summary& s : fixed) {
      const std::string label = ms_text(s.call50);
      text(image, label, cv::Point(x_of(s.k) - text_width(label, 0.4) / 2, bottom + 42), 0.4, grey);
    }
  }

  // The policies: a diamond at (mean K, p50) with the p10-p90 of K across and of the latency up and down; each
  // label at the first corner of its point where it overlaps no marker and no label placed before.
  std::vector<cv::Rect> placed;
  for (const Summary& s : policies) placed.emplace_back(at(s.k, s.call50) - cv::Point(9, 9), cv::Size(19, 19));
  for (size_t i = 0; i < policies.size(); ++i) {
    const Summary& s = policies[i];
    const cv::Scalar& colour = policy_colours[i % std::size(policy_colours)];
    const cv::Point c = at(s.k, s.call50);
    if (s.k90 > s.k10) whisker(image, at(s.k10, s.call50), at(s.k90, s.call50), colour, 5, 2);
    whisker(image, at(s.k, s.call90), at(s.k, s.call10), colour, 5, 2);
    cv::drawMarker(image, c, white, cv::MARKER_DIAMOND, 20, 6, cv::LINE_AA);
    cv::drawMarker(image, c, colour, cv::MARKER_DIAMOND, 16, 3, cv::LINE_AA);
    const int w = text_width(s.label, 0.5);
    cv::Point origin = c + cv::Point(10, -12);
    for (const cv::Point& offset : {cv::Point(10, -12), cv::Point(10, 26), cv::Point(-10 - w, -12), cv::Point(-10 - w, 26)}) {
      origin = c + offset;
      const cv::Rect box(origin.x - 2, origin.y - 14, w + 4, 18);
      if (std::none_of(placed.begin(), placed.end(), [&](const cv::Rect& r) { return (r & box).area() > 0; })) break;
    }
    placed.emplace_back(origin.x - 2, origin.y - 14, w + 4, 18);
    halo_text(image, s.label, origin, 0.5, colour);
  }

  // Axes and their titles.
  cv::line(image, cv::Point(left, bottom), cv::Point(right, bottom), black, 1);
  cv::line(image, cv::Point(left, bottom), cv::Point(left, top), black, 1);
  const std::string x_title = "budget K (denoiser steps; policies at their mean K)";
  text(image, x_title, cv::Point((left + right - text_width(x_title, 0.55)) / 2, bottom + 70), 0.55, black);
  text(image, "latency, ms", cv::Point(left - 40, top - 12), 0.5, black);
  text(image, "wam bench: call latency against budget K", cv::Point(left, 34), 0.7, black, 2);

  // The legend, right of the axes.
  int y = top + 6;
  const int lx = right + 30;
  auto legend_line = [&](const std::string& s, const cv::Scalar& colour, double scale = 0.45) {
    for (const std::string& line : wrap(s, scale, width - lx - 10)) {
      text(image, line, cv::Point(lx, y), scale, colour);
      y += 20;
    }
  };
  auto swatch = [&](const cv::Scalar& colour, const std::string& s) {
    cv::rectangle(image, cv::Point(lx, y - 11), cv::Point(lx + 22, y + 3), colour, cv::FILLED);
    text(image, s, cv::Point(lx + 32, y), 0.45, black);
    y += 22;
  };
  legend_line("fixed budgets, p50 of each part:", black, 0.5);
  y += 4;
  const bool any_images = std::any_of(fixed.begin(), fixed.end(), [](const Summary& s) { return s.canvas50 + s.encoder50 > 0; });
  if (any_images) swatch(canvas_colour, "canvas (camera images)"), swatch(encoder_colour, "image encoder (VAE)");
  swatch(prologue_colour, "prologue");
  swatch(steps_colour, "steps (all K evaluations)");
  const bool any_scheduler = std::any_of(fixed.begin(), fixed.end(), [](const Summary& s) { return s.scheduler50 > 0; });
  if (any_scheduler) swatch(scheduler_colour, "scheduler");
  cv::line(image, cv::Point(lx - 3, y - 4), cv::Point(lx + 25, y - 4), black, 2, cv::LINE_AA);
  whisker(image, cv::Point(lx + 11, y - 13), cv::Point(lx + 11, y + 5), black, 4, 1);
  text(image, "call p50, whisker p10-p90", cv::Point(lx + 32, y), 0.45, black);
  y += 24;
  {
    cv::Mat overlay = image.clone();
    cv::rectangle(overlay, cv::Point(lx, y - 11), cv::Point(lx + 22, y + 3), band_colour, cv::FILLED);
    cv::addWeighted(overlay, 0.35, image, 0.65, 0, image);
  }
  text(image, "p10-p90 band, p50 line", cv::Point(lx + 32, y), 0.45, black);
  y += 34;
  if (!policies.empty()) {
    legend_line("policies, p50 at the mean K, whiskers p10-p90 of K and of the call:", black, 0.5);
    y += 4;
  }
  for (size_t i = 0; i < policies.size(); ++i) {
    const Summary& s = policies[i];
    const cv::Scalar& colour = policy_colours[i % std::size(policy_colours)];
    cv::drawMarker(image, cv::Point(lx + 11, y - 5), colour, cv::MARKER_DIAMOND, 14, 3, cv::LINE_AA);
    text(image, s.label, cv::Point(lx + 32, y), 0.5, colour);
    y += 21;
    legend_line(cat("mean K ", number(s.k), " (K ", number(s.k10), "-", number(s.k90), ")"), black);
    legend_line(cat("call ", ms_text(s.call50), " ms (", ms_text(s.call10), "-", ms_text(s.call90), ")"), black);
    if (s.canvas50 + s.encoder50 > 0)
      legend_line(cat("canvas ", ms_text(s.canvas50), ", encoder ", ms_text(s.encoder50), " ms"), grey);
    legend_line(cat("prologue ", ms_text(s.prologue50), ", ", s.scheduler50 > 0 ? cat("scheduler ", ms_text(s.scheduler50), ", ") : std::string(),
                    "steps ", ms_text(s.steps50), " ms"),
                grey);
    y += 8;
  }

  // The caption: host, bundle, and how the figures were taken.
  const std::string host = cat("host: ", context.cpu.empty() ? std::string("unknown CPU") : context.cpu, "; kernels ", context.isa,
                               ", ", context.threads, context.threads == 1 ? " thread" : " threads");
  const std::string bundle = cat("bundle: ", context.bundle, ", GEMM weights ", context.gemm_dtype, ", ",
                                 number(double(context.bundle_bytes) / 1e9), " GB", context.mlock ? ", locked in memory (--mlock)" : ", not locked in memory",
                                 context.images > 0 ? cat("; every call encodes ", context.images, " camera images (canvas + VAE encoder)")
                                                    : std::string());
  const std::string method =
      cat(context.interleaved ? "rows interleaved call by call (round-robin over rows, each round's inputs shared): "
                              : "rows run one after another: ",
          context.calls, context.calls == 1 ? " timed call" : " timed calls", " per row after ", context.warmup, " warm-up",
          context.pause_s > 0 ? cat(", each after a pause of ", number(context.pause_s), " s") : std::string(),
          "; p10 / p50 / p90 by nearest rank over a row's calls");
  y = bottom + 104;
  for (const std::string& s : {host, bundle, method})
    for (const std::string& line : wrap(s, 0.5, width - 2 * 20)) {
      text(image, line, cv::Point(20, y), 0.5, black);
      y += 22;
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
