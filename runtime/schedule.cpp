#include "runtime/schedule.h"

#include <algorithm>
#include <charconv>

#include "base/error.h"

namespace wam {

Rollout recycle_preview(const VelocityFn& velocity, const std::vector<float>& noise, std::vector<float> preview,
                        int budget, double shift) {
  Rollout out;
  out.evaluations = 1;
  out.preview = std::move(preview);
  if (budget == 1) {
    out.action_normalized = out.preview;
    return out;
  }
  const std::vector<double> sigma = schedule_sigmas(budget, shift);
  std::vector<float> x(noise.size());
  for (size_t j = 0; j < x.size(); ++j)
    x[j] = static_cast<float>(sigma[1] * double(noise[j]) + (1.0 - sigma[1]) * double(out.preview[j]));
  for (int i = 1; i < budget; ++i) {
    const std::vector<float> u = velocity(x, sigma[i], sigma[i + 1]);
    ++out.evaluations;
    const double dt = sigma[i] - sigma[i + 1];
    for (size_t j = 0; j < x.size(); ++j) x[j] = static_cast<float>(double(x[j]) - dt * double(u[j]));
  }
  out.action_normalized = std::move(x);
  return out;
}

Rollout run_fixed_budget(const VelocityFn& velocity, const std::vector<float>& noise, int budget, double shift) {
  if (budget < 1) fail("budget must be at least 1, got ", budget);
  const std::vector<float> u = velocity(noise, 1.0, 0.0);
  std::vector<float> preview(noise.size());
  for (size_t j = 0; j < noise.size(); ++j) preview[j] = noise[j] - u[j];
  return recycle_preview(velocity, noise, std::move(preview), budget, shift);
}

int parse_fixed_policy(const std::string& policy, const std::vector<int>& budgets) {
  const std::string prefix = "fixed:";
  if (policy.rfind(prefix, 0) != 0)
    fail("--policy: expected fixed:K (adaptive and gate come with the runtime issue), got '", policy, "'");
  int budget = 0;
  const char* first = policy.data() + prefix.size();
  const char* last = policy.data() + policy.size();
  auto [end, ec] = std::from_chars(first, last, budget);
  if (ec != std::errc() || end != last) fail("--policy: '", policy, "' is not fixed:K with an integer K");
  if (std::find(budgets.begin(), budgets.end(), budget) == budgets.end()) {
    std::string list;
    for (int k : budgets) list += (list.empty() ? "" : ", ") + std::to_string(k);
    fail("--policy: budget ", budget, " is not one of the model's budgets (", list, ")");
  }
  return budget;
}

}  // namespace wam
