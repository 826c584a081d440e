// `wam bench --plot`: call latency against budget, the fixed budgets as a line and the policies as points at
// their mean budget (drawn with OpenCV).
#pragma once

#include <string>
#include <vector>

namespace wam {

struct PlotPoint {
  double budget = 0;   // x: the budget (a policy's mean budget)
  double call_ms = 0;  // y: p50 call latency
  std::string label;
};

// Writes a PNG; throws wam::Error naming the path if it cannot.
void write_latency_plot(const std::string& path, const std::vector<PlotPoint>& fixed, const std::vector<PlotPoint>& policies,
                        const std::string& title);

}  // namespace wam
