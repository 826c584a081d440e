// Budget selection (paper Sec. 4.3, eq:risk_threshold) and the deadline filter; Policy itself is public (wam/wam.hpp).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "graph/model_config.h"
#include "wam/wam.hpp"

namespace wam {

struct BudgetChoice {
  int budget = 0;
  bool fallback = false;  // no allowed budget met every threshold: the one with the largest summed benefit
};

// eq:risk_threshold: tau_m = tau_easy_m + (tau_hard_m - tau_easy_m) * rho_m; K* = the smallest allowed budget with
// S_{K,m} >= tau_m for every modality m, else the allowed budget with the largest sum over m of S_{K,m} (the
// smaller on a tie). `risk` is [M], `benefit` [B, M] for `budgets` (B ascending), `allowed` [B] (null = all);
// at least one budget must be allowed. Thresholds come in the scheduler's modality order.
BudgetChoice select_budget(const float* risk, const float* benefit, const std::vector<int>& budgets,
                           const std::vector<Thresholds>& thresholds, const bool* allowed = nullptr);

// The arithmetic of the deployment path (paper Sec. 4.3), shared by the policy call (runtime/policy_runner.h)
// and the offline labels (runtime/labels.h), so that both walk exactly the same states. `n` values each.
// The preview x0_hat = x_1 - u(x_1, 1, 0).
void preview_state(const float* noise, const float* u_preview, size_t n, float* x0_hat);
// Preview recycling: x_{t1} = t1 x_1 + (1 - t1) x0_hat.
void recycle_preview(double t1, const float* noise, const float* x0_hat, size_t n, float* x);
// The flow-map update x_r = x_t - (t - r) u(x_t, t, r) (eq:flow_map), in place (a teacher's Euler step).
void flow_map_update(double t, double r, const float* u, size_t n, float* x);

// The thresholds of `config` in the order of config.scheduler.modalities (throws wam::Error if one is missing).
std::vector<Thresholds> modality_thresholds(const ModelConfig& config);

// What Policy::Kind::model_default runs: adaptive with a scheduler, else fixed:K with K the largest of
// `runnable` (the budgets whose schedules the model can run, ascending; the config's last if none).
Policy default_policy(const ModelConfig& config, const std::vector<int>& runnable);

// Why a model has no scheduler, for the errors of the adaptive policy ("a teacher-only model: ...").
std::string no_scheduler_reason(const ModelConfig& config);

}  // namespace wam
