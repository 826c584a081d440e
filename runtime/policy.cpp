#include "runtime/policy.h"

#include <charconv>

#include "base/error.h"

namespace wam {

Policy Policy::parse(std::string_view text) {
  if (text == "default") return {Kind::model_default, 0};
  if (text == "adaptive") return {Kind::adaptive, 0};
  if (text == "gate") return {Kind::gate, 0};
  constexpr std::string_view prefix = "fixed:";
  if (text.substr(0, prefix.size()) == prefix) {
    int budget = 0;
    const char* first = text.data() + prefix.size();
    const char* last = text.data() + text.size();
    auto [end, ec] = std::from_chars(first, last, budget);
    if (ec != std::errc() || end != last || budget < 1) fail("'", text, "' is not fixed:K with an integer K >= 1");
    return {Kind::fixed, budget};
  }
  fail("unknown policy '", text, "' (expected default, adaptive, fixed:K or gate)");
}

std::string Policy::name() const {
  switch (kind) {
    case Kind::model_default: return "default";
    case Kind::adaptive: return "adaptive";
    case Kind::gate: return "gate";
    case Kind::fixed: return "fixed:" + std::to_string(budget);
  }
  return "?";
}

BudgetChoice select_budget(const float* risk, const float* benefit, const std::vector<int>& budgets,
                           const std::vector<Thresholds>& thresholds, const bool* allowed) {
  const size_t modalities = thresholds.size();
  // Eq. (eq:risk_threshold) in double, as the reference computes it; K* must equal the golden K* exactly.
  int best = -1;
  double best_sum = 0;
  for (size_t k = 0; k < budgets.size(); ++k) {
    if (allowed && !allowed[k]) continue;
    bool meets = true;
    double sum = 0;
    for (size_t m = 0; m < modalities; ++m) {
      const double tau = thresholds[m].easy + (thresholds[m].hard - thresholds[m].easy) * double(risk[m]);
      const double s = benefit[k * modalities + m];
      meets = meets && s >= tau;
      sum += s;
    }
    if (meets) return {budgets[k], false};
    if (best < 0 || sum > best_sum) best = int(k), best_sum = sum;
  }
  if (best < 0) fail("select_budget: no budget is allowed");
  return {budgets[size_t(best)], true};
}

void preview_state(const float* noise, const float* u_preview, size_t n, float* x0_hat) {
  for (size_t j = 0; j < n; ++j) x0_hat[j] = noise[j] - u_preview[j];
}

void recycle_preview(double t1, const float* noise, const float* x0_hat, size_t n, float* x) {
  for (size_t j = 0; j < n; ++j) x[j] = float(t1 * double(noise[j]) + (1.0 - t1) * double(x0_hat[j]));
}

void flow_map_update(double t, double r, const float* u, size_t n, float* x) {
  const double dt = t - r;
  for (size_t j = 0; j < n; ++j) x[j] = float(double(x[j]) - dt * double(u[j]));
}

std::vector<Thresholds> modality_thresholds(const ModelConfig& config) {
  std::vector<Thresholds> out;
  for (const std::string& m : config.scheduler.modalities) {
    auto it = config.thresholds.find(m);
    if (it == config.thresholds.end()) fail("config.json: thresholds.", m, " is missing (scheduler.modalities names it)");
    out.push_back(it->second);
  }
  return out;
}

Policy default_policy(const ModelConfig& config, const std::vector<int>& runnable) {
  if (config.has_scheduler) return {Policy::Kind::adaptive, 0};
  return {Policy::Kind::fixed, runnable.empty() ? config.budgets.back() : runnable.back()};
}

std::string no_scheduler_reason(const ModelConfig& config) {
  return config.teacher_only() ? "a teacher-only model: the base model alone, as the released FastWAM checkpoints"
                               : "its export has no scheduler section and no scheduler.safetensors";
}

}  // namespace wam
