#include "runtime/policy_runner.h"

#include <algorithm>
#include <chrono>

#include "base/error.h"
#include "graph/schedule.h"
#include "runtime/call_io.h"

namespace wam {
namespace {

using Clock = std::chrono::steady_clock;
double ms_since(Clock::time_point start) { return std::chrono::duration<double, std::milli>(Clock::now() - start).count(); }

void copy_out(std::span<float> to, const std::vector<float>& from) {
  if (!to.empty()) std::copy(from.begin(), from.end(), to.begin());
}

}  // namespace

PolicyRunner::PolicyRunner(Denoiser& model) : model_(model), config_(model.config()), thresholds_(modality_thresholds(config_)) {
  const ModelConfig& c = config_;
  const size_t chunk = size_t(c.action.horizon * c.action.action_dim);
  const size_t modalities = c.scheduler.modalities.size();
  state_normalized_.resize(size_t(c.proprio_dim));
  u_.resize(chunk);
  preview_.resize(chunk);
  x_.resize(chunk);
  probe_.resize(chunk);
  hidden_.resize(size_t(c.action.horizon * c.action.hidden_dim));
  risk_.resize(modalities);
  benefit_.resize(c.budgets.size() * modalities);
  allowed_.resize(c.budgets.size());
  for (int budget : c.budgets) {
    Schedule s;
    s.budget = budget;
    s.sigma = schedule_sigmas(budget, c.shift);
    s.recycled = model.has_interval(1.0, 0.0);
    for (int i = 1; i < budget; ++i) s.recycled = s.recycled && model.has_interval(s.sigma[i], s.sigma[i + 1]);
    s.complete = s.recycled && (budget == 1 || model.has_interval(1.0, s.sigma[1]));
    schedules_.push_back(std::move(s));
  }
  std::vector<int> runnable;
  for (const Schedule& s : schedules_)
    if (s.recycled) runnable.push_back(s.budget);
  default_policy_ = wam::default_policy(c, runnable);
}

const PolicyRunner::Schedule* PolicyRunner::schedule(int budget) const {
  for (const Schedule& s : schedules_)
    if (s.budget == budget) return &s;
  return nullptr;
}

void PolicyRunner::evaluate(const float* x, double t, double r, float* hidden, Outputs& out) {
  const auto start = Clock::now();
  model_.velocity(x, t, r, u_.data(), hidden);
  const double ms = ms_since(start);
  out.step_ms.push_back(ms);
  recent_ms_[recent_count_++ % recent_ms_.size()] = ms;
  ++out.evaluations;
}

double PolicyRunner::step_estimate_ms() const {
  std::array<double, 16> v = recent_ms_;
  const size_t n = std::min(recent_count_, v.size());
  std::nth_element(v.begin(), v.begin() + long(n / 2), v.begin() + long(n));
  return v[n / 2];
}

// The budget to run: the policy's choice (eq:risk_threshold for adaptive), then lowered to what fits the deadline. The
// latency of a budget is predicted from what this call has measured so far (prologue, preview, scheduler) plus
// its remaining evaluations at this session's median evaluation time.
int PolicyRunner::choose(const Inputs& in, Outputs& out, const RunOptions& o, double elapsed_ms) {
  const std::vector<int>& budgets = config_.budgets;
  const Policy& policy = o.policy;
  const bool gate = policy.kind == Policy::Kind::gate;
  auto runnable = [&](int budget) {
    const Schedule* s = schedule(budget);
    return s && (gate ? s->complete : s->recycled);
  };
  auto fits = [&](int budget) {
    if (o.deadline_ms <= 0) return true;
    const int more = gate ? (budget == 1 ? 0 : budget) : budget - 1;  // the gate reruns all N steps
    return elapsed_ms + out.scheduler_ms + double(more) * step_estimate_ms() <= o.deadline_ms;
  };
  auto largest_fitting = [&](int budget) {  // budgets ascend; at least the smallest runnable one
    int best = 0;
    for (int k : budgets)
      if (k <= budget && runnable(k) && (fits(k) || best == 0)) best = k;
    return best;
  };
  auto runnable_list = [&] {
    std::string list;
    for (int k : budgets)
      if (runnable(k)) list += cat(list.empty() ? "" : ", ", k);
    return list;
  };

  if (policy.kind == Policy::Kind::adaptive) {
    const auto start = Clock::now();
    model_.scheduler(hidden_.data(), u_.data(), state_normalized_.data(), in, risk_.data(), benefit_.data());
    for (size_t k = 0; k < budgets.size(); ++k) allowed_[k] = runnable(budgets[k]);
    if (std::none_of(allowed_.begin(), allowed_.end(), [](unsigned char a) { return a != 0; }))
      fail("adaptive policy: none of the scheduler's budgets can run on this model");
    const int wanted = select_budget(risk_.data(), benefit_.data(), budgets, thresholds_, reinterpret_cast<const bool*>(allowed_.data())).budget;
    out.scheduler_ms = ms_since(start);
    out.requested_budget = wanted;
    bool any = false;
    for (size_t k = 0; k < budgets.size(); ++k) {
      allowed_[k] = allowed_[k] && fits(budgets[k]);
      any = any || allowed_[k];
    }
    if (!any) return largest_fitting(budgets.front());  // nothing fits: the cheapest runnable budget
    return select_budget(risk_.data(), benefit_.data(), budgets, thresholds_, reinterpret_cast<const bool*>(allowed_.data())).budget;
  }
  std::fill(risk_.begin(), risk_.end(), 0.0f);
  std::fill(benefit_.begin(), benefit_.end(), 0.0f);
  if (policy.kind == Policy::Kind::fixed) {
    if (!runnable(policy.budget))
      fail("policy fixed:", policy.budget, ": budget ", policy.budget, " is not one this model can run (", runnable_list(), ")");
    out.requested_budget = policy.budget;
    return largest_fitting(policy.budget);
  }
  // The gate baseline (appendix D): the metrics of the denormalized probe and the frames, then N.
  const NormStats& stats = model_.stats();
  if (!stats.has_gate()) fail("gate policy: the model has no gate ECDFs (stats.json needs a \"gate\" section; docs/export-format.md)");
  const auto start = Clock::now();
  denormalize_action(preview_.data(), preview_.size(), stats.action_mean, stats.action_std, probe_.data());
  const GateDecision decision = gate_.evaluate(probe_.data(), config_.action.horizon, config_.action.action_dim, in.frames.data(),
                                               in.frame_height, in.frame_width, *stats.gate);
  out.scheduler_ms = ms_since(start);
  out.requested_budget = decision.budget;
  if (!runnable(decision.budget))
    fail("gate policy: budget ", decision.budget, " needs the complete schedule of K = ", decision.budget,
         ", which this model cannot run (budgets with one: ", runnable_list(), "; convert with those budgets)");
  return largest_fitting(decision.budget);
}

void PolicyRunner::run(const Inputs& in, Outputs& out, const RunOptions& options) {
  const ModelConfig& c = config_;
  RunOptions o = options;
  o.policy = resolve(options.policy);
  if (o.policy.kind == Policy::Kind::adaptive && !c.has_scheduler)
    fail("adaptive policy: this model has no scheduler (", no_scheduler_reason(c), "); run fixed:K, or leave the policy ",
         "out for the model's default, ", default_policy_.name());
  check_call(c, in, out, o);
  out.policy = o.policy;
  const auto start = Clock::now();
  out.step_ms.clear();
  out.evaluations = 0;
  out.scheduler_ms = 0;
  out.deadline_lowered = false;
  const NormStats& stats = model_.stats();
  normalize_state(in.state.data(), stats.state_mean, stats.state_std, state_normalized_.data());
  const Denoiser::InstructionUse instruction = model_.prologue(in, state_normalized_.data(), o.reuse_instruction);
  out.prologue_ms = ms_since(start);
  out.instruction_reused = instruction.reused;
  out.instruction_ms = instruction.ms;

  // The preview u(x_1, 1, 0) and x0_hat = x_1 - u_pre (Sec. 4.3); its hidden state feeds the scheduler.
  const float* noise = in.noise.data();
  evaluate(noise, 1.0, 0.0, hidden_.data(), out);
  preview_state(noise, u_.data(), preview_.size(), preview_.data());

  const int budget = choose(in, out, o, ms_since(start));
  out.budget = budget;
  out.deadline_lowered = budget < out.requested_budget;
  const std::vector<double>& sigma = schedule(budget)->sigma;
  auto update = [&](int i) {  // the flow-map update over (sigma_i, sigma_{i+1})
    evaluate(x_.data(), sigma[size_t(i)], sigma[size_t(i) + 1], nullptr, out);
    flow_map_update(sigma[size_t(i)], sigma[size_t(i) + 1], u_.data(), x_.size(), x_.data());
  };
  if (budget == 1) {
    x_ = preview_;  // K* = 1 (and the gate's N = 1) returns the preview
  } else if (o.policy.kind == Policy::Kind::gate) {
    std::copy(in.noise.begin(), in.noise.end(), x_.begin());  // the gate reruns a complete N-step schedule
    for (int i = 0; i < budget; ++i) update(i);
  } else {
    // Preview recycling (Sec. 4.3): x_{t1} = t1 x_1 + (1 - t1) x0_hat, then the remaining K - 1 updates.
    recycle_preview(sigma[1], noise, preview_.data(), x_.size(), x_.data());
    for (int i = 1; i < budget; ++i) update(i);
  }

  denormalize_action(x_.data(), x_.size(), stats.action_mean, stats.action_std, out.action.data());
  copy_out(out.action_normalized, x_);
  copy_out(out.preview, preview_);
  copy_out(out.risk, risk_);
  copy_out(out.benefit, benefit_);
  out.call_ms = ms_since(start);
  if (!o.allow_nonfinite) check_finite("action", out.action.data(), out.action.size());
}

}  // namespace wam
