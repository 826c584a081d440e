// Denoising schedules and the fixed-budget policy with preview recycling (paper Sec. 4.3; docs/fastwam.md).
#pragma once

#include <functional>
#include <string>
#include <vector>

#include "graph/schedule.h"

namespace wam {


// u(x_t, t, r; c) of the flow map (paper Eq. 2): average velocity over [r, t] for the state x.
using VelocityFn = std::function<std::vector<float>(const std::vector<float>& x, double t, double r)>;

struct Rollout {
  std::vector<float> preview;            // x0_hat = x_1 - u(x_1, 1, 0)
  std::vector<float> action_normalized;  // the denoised x_0
  int evaluations = 0;                   // denoiser evaluations made: exactly the budget
};

// The preview u(x_1, 1, 0), then (budget > 1) the recycled state x_{t1} = t1 x_1 + (1 - t1) x0_hat and the
// remaining budget - 1 flow-map updates x_r = x_t - (t - r) u(x_t, t, r).
Rollout run_fixed_budget(const VelocityFn& velocity, const std::vector<float>& noise, int budget, double shift);

// Continues from a preview already computed (the adaptive policy reuses its preview): same result as above.
Rollout recycle_preview(const VelocityFn& velocity, const std::vector<float>& noise, std::vector<float> preview,
                        int budget, double shift);

// "fixed:K" -> K; throws wam::Error for anything else or a K not in `budgets`.
int parse_fixed_policy(const std::string& policy, const std::vector<int>& budgets);

}  // namespace wam
