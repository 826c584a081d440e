#include "graph/schedule.h"

#include "base/error.h"

namespace wam {

std::vector<double> schedule_sigmas(int budget, double shift) {
  if (budget < 1) fail("budget must be at least 1, got ", budget);
  std::vector<double> sigmas(static_cast<size_t>(budget) + 1);
  for (int i = 0; i <= budget; ++i) {
    const double u = 1.0 - double(i) / double(budget);
    sigmas[i] = shift * u / (1.0 + (shift - 1.0) * u);
  }
  return sigmas;
}

}  // namespace wam
