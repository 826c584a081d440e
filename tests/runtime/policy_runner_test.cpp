// The AnyStep policy call (runtime/policy_runner.h) on a fake denoiser whose velocity is a known function:
// the schedules, preview recycling, exactly K evaluations, budget selection (eq:risk_threshold), the gate's
// complete rerun, the deadline, and the checks of a call's inputs and outputs.
#include <gtest/gtest.h>

#include <cmath>
#include <functional>
#include <limits>
#include <string>
#include <vector>

#include "base/error.h"
#include "graph/schedule.h"
#include "runtime/policy_runner.h"
#include "tests/test_util.h"

namespace wam {
namespace {

using testing::all_close;
using testing::throws_with;

// ---- schedule_sigmas ----

TEST(ScheduleSigmas, MatchTheFormula) {
  for (double shift : {1.0, 2.0, 5.0, 0.5}) {
    for (int K : {1, 2, 3, 4, 7, 10}) {
      const std::vector<double> s = schedule_sigmas(K, shift);
      ASSERT_EQ(s.size(), size_t(K + 1));
      for (int i = 0; i <= K; ++i) {
        const double u = 1.0 - double(i) / double(K);
        EXPECT_NEAR(s[i], shift * u / (1.0 + (shift - 1.0) * u), 1e-15) << "K " << K << " shift " << shift << " i " << i;
      }
    }
  }
}

TEST(ScheduleSigmas, DecreaseFromOneToZero) {
  for (double shift : {1.0, 3.0, 5.0}) {
    for (int K = 1; K <= 10; ++K) {
      const std::vector<double> s = schedule_sigmas(K, shift);
      EXPECT_EQ(s.front(), 1.0) << K;
      EXPECT_EQ(s.back(), 0.0) << K;
      for (int i = 0; i < K; ++i) EXPECT_GT(s[i], s[i + 1]) << "K " << K << " shift " << shift << " i " << i;
    }
  }
}

TEST(ScheduleSigmas, ShiftOneIsUniform) {
  const std::vector<double> s = schedule_sigmas(4, 1.0);
  EXPECT_EQ(s, (std::vector<double>{1.0, 0.75, 0.5, 0.25, 0.0}));
}

TEST(ScheduleSigmas, ShiftSpendsStepsAtHighNoise) {
  // shift 5, K = 2: u = 0.5 -> 2.5 / 3.
  const std::vector<double> s = schedule_sigmas(2, 5.0);
  EXPECT_NEAR(s[1], 2.5 / 3.0, 1e-15);
  EXPECT_GT(s[1], schedule_sigmas(2, 1.0)[1]);
}

TEST(ScheduleSigmas, RejectsBudgetBelowOne) {
  EXPECT_TRUE(throws_with([] { schedule_sigmas(0, 5.0); }, {"budget", "0"}));
  EXPECT_TRUE(throws_with([] { schedule_sigmas(-3, 5.0); }, {"budget", "-3"}));
}

// ---- the policy call on a fake denoiser ----

struct Call {
  std::vector<float> x;
  double t, r;
};

using VelocityFn = std::function<std::vector<float>(const std::vector<float>& x, double t, double r)>;

const std::vector<float> kX1 = {0.5f, -1.25f, 2.0f, 0.0f, -0.75f, 1.5f};  // the noise x_1
const std::vector<float> kX0 = {1.0f, 0.25f, -0.5f, 3.0f, -2.0f, 0.125f};  // the data x_0

// A model with a 2 x 3 action chunk, identity statistics, one modality and budgets 1..10, whose velocity
// is `u`, whose scheduler returns `risk` and `benefit`, and which records every evaluation.
class FakeDenoiser final : public Denoiser {
 public:
  explicit FakeDenoiser(VelocityFn velocity) : u(std::move(velocity)) {
    config_.action.horizon = 2;
    config_.action.action_dim = 3;
    config_.action.hidden_dim = 4;
    config_.action.text_dim = 2;
    config_.text_len = 2;
    config_.proprio_dim = 1;
    config_.video.in_dim = 1;
    config_.latent_h = config_.latent_w = 1;
    config_.shift = 5.0;
    for (int k = 1; k <= 10; ++k) config_.budgets.push_back(k);
    config_.scheduler.modalities = {"action"};
    config_.thresholds["action"] = {0.5, 0.9};
    stats_.state_mean = {0.0};
    stats_.state_std = {1.0};
    stats_.action_mean = std::vector<double>(3, 0.0);
    stats_.action_std = std::vector<double>(3, 1.0);
    benefit.assign(10, 0.0f);
  }
  const ModelConfig& config() const override { return config_; }
  const NormStats& stats() const override { return stats_; }
  bool has_interval(double t, double r) const override { return !missing || !missing(t, r); }
  InstructionUse prologue(const Inputs&, const float*, bool) override {
    ++prologues;
    return {};
  }
  void velocity(const float* x, double t, double r, float* out, float* hidden) override {
    calls.push_back({std::vector<float>(x, x + 6), t, r});
    const std::vector<float> v = u(calls.back().x, t, r);
    std::copy(v.begin(), v.end(), out);
    if (hidden) std::fill(hidden, hidden + 8, 0.25f);
    if (delay_ms > 0) {
      const auto until = std::chrono::steady_clock::now() + std::chrono::duration<double, std::milli>(delay_ms);
      while (std::chrono::steady_clock::now() < until) {
      }
    }
  }
  void scheduler(const float*, const float*, const float*, const Inputs&, float* rho, float* s) override {
    ++scheduler_calls;
    rho[0] = risk;
    std::copy(benefit.begin(), benefit.end(), s);
  }

  VelocityFn u;
  std::vector<Call> calls;
  std::function<bool(double, double)> missing;  // intervals "not compiled"
  float risk = 0;
  std::vector<float> benefit;  // [10, 1]
  double delay_ms = 0;
  int prologues = 0, scheduler_calls = 0;

 private:
  ModelConfig config_;
  NormStats stats_;
};

struct Call_ {
  std::vector<float> noise = kX1, text = {0, 0, 0, 0}, state = {0}, latent = {0};
  std::vector<float> action = std::vector<float>(6), action_normalized = std::vector<float>(6), preview = std::vector<float>(6);
  std::vector<float> risk = std::vector<float>(1), benefit = std::vector<float>(10);
  Inputs in() const {
    Inputs v;
    v.noise = noise, v.text = text, v.state = state, v.obs_latent = latent;
    return v;
  }
  Outputs out() {
    Outputs o;
    o.action = action, o.action_normalized = action_normalized, o.preview = preview, o.risk = risk, o.benefit = benefit;
    return o;
  }
};

Outputs run(FakeDenoiser& model, const RunOptions& options, Call_& call) {
  PolicyRunner runner(model);
  Outputs out = call.out();
  runner.run(call.in(), out, options);
  return out;
}

RunOptions fixed(int budget) {
  RunOptions o;
  o.policy = {Policy::Kind::fixed, budget};
  return o;
}

TEST(FixedBudget, EvaluatesExactlyKTimesAtTheScheduleIntervals) {
  for (int K = 1; K <= 10; ++K) {
    FakeDenoiser model([](const std::vector<float>& x, double t, double r) {
      std::vector<float> u(x.size());
      for (size_t i = 0; i < x.size(); ++i) u[i] = float(0.1 * x[i] + t - 2 * r);
      return u;
    });
    Call_ call;
    const Outputs out = run(model, fixed(K), call);
    ASSERT_EQ(model.calls.size(), size_t(K)) << K;
    EXPECT_EQ(out.evaluations, K);
    EXPECT_EQ(out.budget, K);
    EXPECT_EQ(out.step_ms.size(), size_t(K));
    EXPECT_EQ(model.prologues, 1);
    EXPECT_EQ(model.scheduler_calls, 0);  // no scheduler without the adaptive policy
    // First the preview at (1, 0) on the noise, then (sigma_i, sigma_{i+1}) for i = 1..K-1.
    EXPECT_EQ(model.calls[0].t, 1.0);
    EXPECT_EQ(model.calls[0].r, 0.0);
    EXPECT_EQ(model.calls[0].x, kX1);
    const std::vector<double> sigma = schedule_sigmas(K, 5.0);
    for (int i = 1; i < K; ++i) {
      EXPECT_EQ(model.calls[i].t, sigma[i]) << "K " << K << " call " << i;
      EXPECT_EQ(model.calls[i].r, sigma[i + 1]) << "K " << K << " call " << i;
    }
  }
}

TEST(FixedBudget, BudgetOneReturnsThePreview) {
  FakeDenoiser model([](const std::vector<float>& x, double, double) {
    std::vector<float> u(x.size());
    for (size_t i = 0; i < x.size(); ++i) u[i] = 0.5f * x[i] + 1.0f;
    return u;
  });
  Call_ call;
  const Outputs out = run(model, fixed(1), call);
  EXPECT_EQ(out.evaluations, 1);
  std::vector<float> preview(kX1.size());
  for (size_t i = 0; i < kX1.size(); ++i) preview[i] = kX1[i] - (0.5f * kX1[i] + 1.0f);
  EXPECT_EQ(call.preview, preview);
  EXPECT_EQ(call.action_normalized, preview);
}

// The straight path x_t = t x_1 + (1 - t) x_0 has the constant velocity u = x_1 - x_0 for every interval: the
// flow map is exact and every budget lands on x_0.
TEST(FixedBudget, ExactOnAStraightPathWithConstantVelocity) {
  for (int K = 1; K <= 10; ++K) {
    FakeDenoiser model([](const std::vector<float>&, double, double) {
      std::vector<float> u(kX1.size());
      for (size_t i = 0; i < u.size(); ++i) u[i] = kX1[i] - kX0[i];
      return u;
    });
    Call_ call;
    run(model, fixed(K), call);
    EXPECT_TRUE(all_close(call.preview, kX0, 1e-6, 1e-6)) << K;
    EXPECT_TRUE(all_close(call.action_normalized, kX0, 2e-6, 1e-6)) << K;
    EXPECT_TRUE(all_close(call.action, kX0, 2e-6, 1e-6)) << K;  // identity statistics (up to the 1e-8 epsilon)
  }
}

// The same path with the velocity read off the state, u(x_t, t, r) = (x_t - x_0) / t: also exact, and every
// intermediate state the policy visits lies on the path.
TEST(FixedBudget, ExactOnAStraightPathWithStateDependentVelocity) {
  for (int K = 1; K <= 10; ++K) {
    FakeDenoiser model([](const std::vector<float>& x, double t, double) {
      std::vector<float> u(x.size());
      for (size_t i = 0; i < x.size(); ++i) u[i] = float((double(x[i]) - kX0[i]) / t);
      return u;
    });
    Call_ call;
    run(model, fixed(K), call);
    EXPECT_TRUE(all_close(call.action_normalized, kX0, 1e-5, 1e-5)) << K;
    for (const Call& c : model.calls) {
      std::vector<float> on_path(kX1.size());
      for (size_t i = 0; i < on_path.size(); ++i) on_path[i] = float(c.t * kX1[i] + (1 - c.t) * kX0[i]);
      EXPECT_TRUE(all_close(c.x, on_path, 1e-5, 1e-5)) << "K " << K << " t " << c.t;
    }
  }
}

TEST(FixedBudget, RecyclesThePreviewIntoTheFirstUpdate) {
  const VelocityFn u = [](const std::vector<float>& x, double t, double r) {
    std::vector<float> v(x.size());  // not the exact velocity: the preview x0_hat = x_1 - u differs from x_0
    for (size_t i = 0; i < x.size(); ++i) v[i] = float(std::sin(double(x[i])) + 0.3 * t + r + 0.1 * double(i));
    return v;
  };
  for (int K = 2; K <= 10; ++K) {
    FakeDenoiser model(u);
    Call_ call;
    run(model, fixed(K), call);
    ASSERT_EQ(model.calls.size(), size_t(K));
    const double s1 = schedule_sigmas(K, 5.0)[1];
    std::vector<float> recycled(kX1.size());
    for (size_t i = 0; i < kX1.size(); ++i) recycled[i] = float(s1 * kX1[i] + (1.0 - s1) * call.preview[i]);
    EXPECT_TRUE(all_close(model.calls[1].x, recycled, 1e-7, 1e-6)) << K;
    // The final state is the last update: x - (sigma_{K-1} - 0) u(x, sigma_{K-1}, 0).
    const Call& last = model.calls.back();
    const std::vector<float> v = u(last.x, last.t, last.r);
    std::vector<float> final_state(kX1.size());
    for (size_t i = 0; i < kX1.size(); ++i) final_state[i] = float(double(last.x[i]) - last.t * double(v[i]));
    EXPECT_EQ(last.r, 0.0);
    EXPECT_TRUE(all_close(call.action_normalized, final_state, 1e-7, 1e-6)) << K;
  }
}

TEST(FixedBudget, RejectsABudgetTheModelCannotRun) {
  FakeDenoiser model([](const std::vector<float>& x, double, double) { return x; });
  model.missing = [](double t, double r) { return t < 1.0 && r == 0.0; };  // every last interval is missing
  Call_ call;
  EXPECT_TRUE(throws_with([&] { run(model, fixed(4), call); }, {"fixed:4", "not one this model can run", "(1)"}));
  EXPECT_TRUE(throws_with([&] { run(model, fixed(11), call); }, {"fixed:11", "not one this model can run"}));
  EXPECT_TRUE(model.calls.size() <= 2u);  // nothing past the preview
}

// ---- adaptive: eq:risk_threshold ----

TEST(SelectBudget, TheSmallestBudgetMeetingEveryThreshold) {
  const std::vector<int> budgets = {1, 2, 4, 8};
  const std::vector<Thresholds> th = {{0.5, 0.9}, {0.2, 0.4}};
  const float risk[2] = {0.5f, 1.0f};  // tau = 0.7 and 0.4
  const float benefit[8] = {0.9f, 0.3f, 0.69f, 0.9f, 0.71f, 0.41f, 0.95f, 0.95f};
  EXPECT_EQ(select_budget(risk, benefit, budgets, th).budget, 4);  // K = 1 misses 0.4, K = 2 misses 0.7
  EXPECT_FALSE(select_budget(risk, benefit, budgets, th).fallback);
  const bool allowed[4] = {true, true, false, true};
  EXPECT_EQ(select_budget(risk, benefit, budgets, th, allowed).budget, 8);
  const float low_risk[2] = {0.0f, 0.0f};  // tau = 0.5 and 0.2: K = 1 meets both
  EXPECT_EQ(select_budget(low_risk, benefit, budgets, th).budget, 1);
}

TEST(SelectBudget, FallsBackToTheLargestSummedBenefit) {
  const std::vector<int> budgets = {1, 2, 4};
  const std::vector<Thresholds> th = {{0.99, 0.99}};
  const float risk[1] = {0.3f};
  const float benefit[3] = {0.2f, 0.8f, 0.5f};
  const BudgetChoice c = select_budget(risk, benefit, budgets, th);
  EXPECT_EQ(c.budget, 2);
  EXPECT_TRUE(c.fallback);
  const float tie[3] = {0.8f, 0.8f, 0.5f};
  EXPECT_EQ(select_budget(risk, tie, budgets, th).budget, 1);  // the smaller on a tie
  const bool none[3] = {false, false, false};
  EXPECT_TRUE(throws_with([&] { select_budget(risk, tie, budgets, th, none); }, {"no budget"}));
}

TEST(AdaptivePolicy, RunsTheSchedulerOnceAndExactlyKStarEvaluations) {
  FakeDenoiser model([](const std::vector<float>& x, double, double) { return x; });
  model.risk = 0.5f;  // tau = 0.5 + 0.4 * 0.5 = 0.7
  for (int k = 0; k < 10; ++k) model.benefit[size_t(k)] = 0.1f * float(k) + 0.05f;  // first >= 0.7 at K = 8 (0.75)
  Call_ call;
  const Outputs out = run(model, RunOptions{}, call);
  EXPECT_EQ(model.scheduler_calls, 1);
  EXPECT_EQ(out.budget, 8);
  EXPECT_EQ(out.requested_budget, 8);
  EXPECT_EQ(out.evaluations, 8);
  EXPECT_EQ(model.calls.size(), 8u);
  EXPECT_EQ(call.risk[0], 0.5f);
  EXPECT_EQ(call.benefit, model.benefit);
  // The same path as fixed:8 from the same noise.
  FakeDenoiser fixed_model([](const std::vector<float>& x, double, double) { return x; });
  Call_ fixed_call;
  run(fixed_model, fixed(8), fixed_call);
  EXPECT_EQ(fixed_call.action, call.action);
}

// ---- the deadline ----

TEST(Deadline, LowersTheBudgetToWhatFitsAndSaysSo) {
  FakeDenoiser model([](const std::vector<float>& x, double, double) { return x; });
  model.delay_ms = 2.0;  // every evaluation takes >= 2 ms
  RunOptions o = fixed(10);
  o.deadline_ms = 9.0;  // the preview (2 ms) + at most 3 more evaluations
  Call_ call;
  const Outputs out = run(model, o, call);
  EXPECT_EQ(out.requested_budget, 10);
  EXPECT_TRUE(out.deadline_lowered);
  EXPECT_GE(out.budget, 1);
  EXPECT_LE(out.budget, 4);
  EXPECT_EQ(out.evaluations, out.budget);
  // A deadline that fits leaves the budget alone.
  o.deadline_ms = 10000;
  Call_ roomy;
  const Outputs fits = run(model, o, roomy);
  EXPECT_EQ(fits.budget, 10);
  EXPECT_FALSE(fits.deadline_lowered);
}

TEST(Deadline, AdaptiveChoosesAmongTheBudgetsThatFit) {
  FakeDenoiser model([](const std::vector<float>& x, double, double) { return x; });
  model.delay_ms = 2.0;
  model.risk = 0.0f;  // tau = 0.5
  for (int k = 0; k < 10; ++k) model.benefit[size_t(k)] = k >= 7 ? 0.9f : 0.1f * float(k);  // K* = 6 (0.5)
  RunOptions o;
  o.deadline_ms = 7.0;  // K <= 3 fits
  Call_ call;
  const Outputs out = run(model, o, call);
  EXPECT_EQ(out.requested_budget, 6);
  EXPECT_TRUE(out.deadline_lowered);
  EXPECT_LE(out.budget, 3);  // the fallback among those: the largest summed benefit, K = 3
}

// ---- checks of a call ----

TEST(CallChecks, RejectWrongSizesAndNonFiniteInputsNamingTheTensorAndIndex) {
  FakeDenoiser model([](const std::vector<float>& x, double, double) { return x; });
  {
    Call_ call;
    call.noise.pop_back();
    EXPECT_TRUE(throws_with([&] { run(model, fixed(1), call); }, {"noise", "expected 6", "got 5"}));
  }
  for (float bad : {std::numeric_limits<float>::quiet_NaN(), std::numeric_limits<float>::infinity(), -std::numeric_limits<float>::infinity(),
                    std::numeric_limits<float>::max()}) {
    Call_ call;
    call.noise[3] = bad;
    EXPECT_TRUE(throws_with([&] { run(model, fixed(1), call); }, {"noise", "index 3"})) << bad;
    Call_ text;
    text.text[1] = bad;
    EXPECT_TRUE(throws_with([&] { run(model, fixed(1), text); }, {"text", "index 1"})) << bad;
  }
  EXPECT_TRUE(model.calls.empty());  // rejected before the first evaluation
  {  // a denormal is a valid (tiny) number
    Call_ call;
    call.noise[0] = std::numeric_limits<float>::denorm_min();
    EXPECT_NO_THROW(run(model, fixed(1), call));
  }
  {  // --allow-nonfinite passes NaN through to the action, as asked
    Call_ call;
    call.noise[2] = std::numeric_limits<float>::quiet_NaN();
    RunOptions o = fixed(1);
    o.allow_nonfinite = true;
    FakeDenoiser zero([](const std::vector<float>& x, double, double) { return std::vector<float>(x.size(), 0.0f); });
    run(zero, o, call);
    EXPECT_TRUE(std::isnan(call.action[2]));
  }
  {  // a model that produces a non-finite action is an error, not a silently wrong action
    FakeDenoiser broken([](const std::vector<float>& x, double, double) {
      std::vector<float> u(x.size(), 0.0f);
      u[4] = std::numeric_limits<float>::infinity();
      return u;
    });
    Call_ call;
    EXPECT_TRUE(throws_with([&] { run(broken, fixed(1), call); }, {"action", "non-finite", "index 4"}));
  }
  {
    Call_ call;
    call.action.resize(5);
    EXPECT_TRUE(throws_with([&] { run(model, fixed(1), call); }, {"action", "expected 6"}));
  }
  {
    Call_ call;
    RunOptions o;
    o.policy.kind = Policy::Kind::gate;
    EXPECT_TRUE(throws_with([&] { run(model, o, call); }, {"frames", "gate"}));
    const std::vector<uint8_t> small(3 * 3 * 8 * 3, 0);
    Inputs in = call.in();
    in.frames = small, in.frame_height = 3, in.frame_width = 8;
    Outputs out = call.out();
    EXPECT_TRUE(throws_with([&] { PolicyRunner(model).run(in, out, o); }, {"frames", "at least 4 x 4", "3 x 8"}));
  }
}

TEST(PolicyParse, AcceptsThePoliciesAndNamesWhatIsWrong) {
  EXPECT_EQ(Policy::parse("adaptive").kind, Policy::Kind::adaptive);
  EXPECT_EQ(Policy::parse("gate").kind, Policy::Kind::gate);
  EXPECT_EQ(Policy::parse("fixed:7").budget, 7);
  EXPECT_EQ(Policy::parse("fixed:7").name(), "fixed:7");
  for (const std::string bad : {"fixed:", "fixed:0", "fixed:-1", "fixed:2x", "fixed: 3"})
    EXPECT_TRUE(throws_with([&] { Policy::parse(bad); }, {"'" + bad + "'", "fixed:K"})) << bad;
  for (const std::string bad : {"", "adaptiv", "FIXED:3", "greedy"})
    EXPECT_TRUE(throws_with([&] { Policy::parse(bad); }, {"unknown policy", "adaptive, fixed:K or gate"})) << bad;
}

}  // namespace
}  // namespace wam
