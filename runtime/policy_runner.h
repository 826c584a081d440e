// One AnyStep policy call on a Denoiser (paper Sec. 4.3; appendix D for the gate baseline):
//   prologue -> preview u(x_1, 1, 0) -> budget (scheduler / fixed / gate, then the deadline) -> the rest of the
//   schedule (preview recycling) -> outputs.
// The runner owns every buffer a call needs, sized at construction: after the first call, run() allocates
// nothing (the Denoiser must not either; the engine's does not).
#pragma once

#include <array>
#include <vector>

#include "graph/model_config.h"
#include "runtime/denoiser.h"
#include "runtime/gate.h"
#include "runtime/policy.h"

namespace wam {

class PolicyRunner {
 public:
  explicit PolicyRunner(Denoiser& model);
  void run(const Inputs& inputs, Outputs& outputs, const RunOptions& options);
  // The policy a call with `policy` runs: itself, or for Policy::Kind::model_default this model's own (adaptive
  // with a scheduler, else fixed:K with K the largest budget this model can run: its intervals all compiled).
  const Policy& resolve(const Policy& policy) const {
    return policy.kind == Policy::Kind::model_default ? default_policy_ : policy;
  }

 private:
  struct Schedule {
    int budget = 0;
    std::vector<double> sigma;  // sigma_0 = 1 > ... > sigma_K = 0
    bool recycled = false;      // (sigma_i, sigma_{i+1}) for i >= 1 are evaluable: preview recycling can run K
    bool complete = false;      // ... and (1, sigma_1) too: the gate's complete K-step run
  };
  const Schedule* schedule(int budget) const;  // null if the budget is not the config's
  void evaluate(const float* x, double t, double r, float* hidden, Outputs& out);
  double step_estimate_ms() const;  // median of the recent evaluations on this session
  int choose(const Inputs& in, Outputs& out, const RunOptions& options, double elapsed_ms);

  Denoiser& model_;
  const ModelConfig& config_;
  std::vector<Thresholds> thresholds_;
  std::vector<Schedule> schedules_;  // one per config budget
  Policy default_policy_;
  std::vector<float> state_normalized_, u_, hidden_, preview_, x_, risk_, benefit_, probe_;
  std::vector<unsigned char> allowed_;  // [B] scratch for the deadline filter
  GateMetric gate_;
  std::array<double, 16> recent_ms_{};
  size_t recent_count_ = 0;
};

}  // namespace wam
