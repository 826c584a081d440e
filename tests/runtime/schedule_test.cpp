// Denoising schedules and the fixed-budget policy with preview recycling (docs/fastwam.md, "The policy").
#include <gtest/gtest.h>

#include <cmath>
#include <functional>
#include <string>
#include <vector>

#include "base/error.h"
#include "runtime/schedule.h"
#include "tests/test_util.h"

namespace wam {
namespace {

using testing::throws_with;

using testing::all_close;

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

// ---- run_fixed_budget ----

struct Call {
  std::vector<float> x;
  double t, r;
};

// A velocity that records its calls and returns `u(x, t, r)`.
struct Recorder {
  std::function<std::vector<float>(const std::vector<float>&, double, double)> u;
  std::vector<Call> calls;
  VelocityFn fn() {
    return [this](const std::vector<float>& x, double t, double r) {
      calls.push_back({x, t, r});
      return u(x, t, r);
    };
  }
};

const std::vector<float> kX1 = {0.5f, -1.25f, 2.0f, 0.0f, -0.75f, 1.5f};  // the noise x_1
const std::vector<float> kX0 = {1.0f, 0.25f, -0.5f, 3.0f, -2.0f, 0.125f};  // the data x_0

TEST(FixedBudget, EvaluatesExactlyKTimesAtTheScheduleIntervals) {
  const double shift = 5.0;
  for (int K = 1; K <= 10; ++K) {
    Recorder rec;
    rec.u = [](const std::vector<float>& x, double t, double r) {
      std::vector<float> u(x.size());
      for (size_t i = 0; i < x.size(); ++i) u[i] = float(0.1 * x[i] + t - 2 * r);
      return u;
    };
    const Rollout out = run_fixed_budget(rec.fn(), kX1, K, shift);
    ASSERT_EQ(rec.calls.size(), size_t(K)) << K;
    EXPECT_EQ(out.evaluations, K);
    // First the preview at (1, 0) on the noise.
    EXPECT_EQ(rec.calls[0].t, 1.0);
    EXPECT_EQ(rec.calls[0].r, 0.0);
    EXPECT_EQ(rec.calls[0].x, kX1);
    // Then (sigma_i, sigma_{i+1}) for i = 1..K-1.
    const std::vector<double> sigma = schedule_sigmas(K, shift);
    for (int i = 1; i < K; ++i) {
      EXPECT_EQ(rec.calls[i].t, sigma[i]) << "K " << K << " call " << i;
      EXPECT_EQ(rec.calls[i].r, sigma[i + 1]) << "K " << K << " call " << i;
    }
    EXPECT_EQ(out.action_normalized.size(), kX1.size());
    EXPECT_EQ(out.preview.size(), kX1.size());
  }
}

TEST(FixedBudget, BudgetOneReturnsThePreview) {
  Recorder rec;
  rec.u = [](const std::vector<float>& x, double, double) {
    std::vector<float> u(x.size());
    for (size_t i = 0; i < x.size(); ++i) u[i] = 0.5f * x[i] + 1.0f;
    return u;
  };
  const Rollout out = run_fixed_budget(rec.fn(), kX1, 1, 5.0);
  EXPECT_EQ(out.evaluations, 1);
  ASSERT_EQ(rec.calls.size(), 1u);
  std::vector<float> preview(kX1.size());
  for (size_t i = 0; i < kX1.size(); ++i) preview[i] = kX1[i] - (0.5f * kX1[i] + 1.0f);
  EXPECT_EQ(out.preview, preview);
  EXPECT_EQ(out.action_normalized, preview);
}

// The straight path x_t = t x_1 + (1 - t) x_0 has the constant velocity u = x_1 - x_0 for every interval: the
// flow map is exact and every budget lands on x_0.
TEST(FixedBudget, ExactOnAStraightPathWithConstantVelocity) {
  Recorder rec;
  rec.u = [](const std::vector<float>&, double, double) {
    std::vector<float> u(kX1.size());
    for (size_t i = 0; i < u.size(); ++i) u[i] = kX1[i] - kX0[i];
    return u;
  };
  for (int K = 1; K <= 10; ++K)
    for (double shift : {1.0, 5.0}) {
      const Rollout out = run_fixed_budget(rec.fn(), kX1, K, shift);
      EXPECT_TRUE(all_close(out.preview, kX0, 1e-6, 1e-6)) << K;
      EXPECT_TRUE(all_close(out.action_normalized, kX0, 2e-6, 1e-6)) << "K " << K << " shift " << shift;
    }
}

// The same path with the velocity read off the state, u(x_t, t, r) = (x_t - x_0) / t: also exact, and every
// intermediate state the policy visits lies on the path.
TEST(FixedBudget, ExactOnAStraightPathWithStateDependentVelocity) {
  for (int K = 1; K <= 10; ++K) {
    Recorder rec;
    rec.u = [](const std::vector<float>& x, double t, double) {
      std::vector<float> u(x.size());
      for (size_t i = 0; i < x.size(); ++i) u[i] = float((double(x[i]) - kX0[i]) / t);
      return u;
    };
    const Rollout out = run_fixed_budget(rec.fn(), kX1, K, 5.0);
    EXPECT_TRUE(all_close(out.action_normalized, kX0, 1e-5, 1e-5)) << K;
    for (const Call& call : rec.calls) {
      std::vector<float> on_path(kX1.size());
      for (size_t i = 0; i < on_path.size(); ++i) on_path[i] = float(call.t * kX1[i] + (1 - call.t) * kX0[i]);
      EXPECT_TRUE(all_close(call.x, on_path, 1e-5, 1e-5)) << "K " << K << " t " << call.t;
    }
  }
}

TEST(FixedBudget, RecyclesThePreviewIntoTheFirstUpdate) {
  const double shift = 5.0;
  for (int K = 2; K <= 10; ++K) {
    Recorder rec;
    // Not the exact velocity: the preview x0_hat = x_1 - u differs from x_0.
    rec.u = [](const std::vector<float>& x, double t, double r) {
      std::vector<float> u(x.size());
      for (size_t i = 0; i < x.size(); ++i) u[i] = float(std::sin(double(x[i])) + 0.3 * t + r + 0.1 * double(i));
      return u;
    };
    const Rollout out = run_fixed_budget(rec.fn(), kX1, K, shift);
    ASSERT_EQ(rec.calls.size(), size_t(K));
    const double s1 = schedule_sigmas(K, shift)[1];
    std::vector<float> recycled(kX1.size());
    for (size_t i = 0; i < kX1.size(); ++i) recycled[i] = float(s1 * kX1[i] + (1.0 - s1) * out.preview[i]);
    EXPECT_TRUE(all_close(rec.calls[1].x, recycled, 1e-7, 1e-6)) << K;
    // The final state is the last update: x - (sigma_{K-1} - 0) u(x, sigma_{K-1}, 0).
    const Call& last = rec.calls.back();
    const std::vector<float> u = rec.u(last.x, last.t, last.r);
    std::vector<float> final_state(kX1.size());
    for (size_t i = 0; i < kX1.size(); ++i) final_state[i] = float(double(last.x[i]) - last.t * double(u[i]));
    EXPECT_EQ(last.r, 0.0);
    EXPECT_TRUE(all_close(out.action_normalized, final_state, 1e-7, 1e-6)) << K;
  }
}

TEST(FixedBudget, RecyclePreviewContinuesFromAGivenPreview) {
  auto u = [](const std::vector<float>& x, double t, double r) {
    std::vector<float> v(x.size());
    for (size_t i = 0; i < x.size(); ++i) v[i] = float(0.2 * x[i] - t + 0.5 * r);
    return v;
  };
  for (int K = 1; K <= 10; ++K) {
    const Rollout full = run_fixed_budget(u, kX1, K, 5.0);
    int calls = 0;
    const Rollout resumed = recycle_preview([&](const std::vector<float>& x, double t, double r) { ++calls; return u(x, t, r); },
                                            kX1, full.preview, K, 5.0);
    EXPECT_EQ(calls, K - 1);
    EXPECT_EQ(resumed.evaluations, K);  // the preview counts
    EXPECT_EQ(resumed.preview, full.preview);
    EXPECT_EQ(resumed.action_normalized, full.action_normalized) << K;
  }
}

TEST(FixedBudget, RejectsBudgetBelowOne) {
  int calls = 0;
  auto u = [&](const std::vector<float>& x, double, double) { ++calls; return x; };
  EXPECT_TRUE(throws_with([&] { run_fixed_budget(u, kX1, 0, 5.0); }, {"budget", "0"}));
  EXPECT_EQ(calls, 0);
}

// ---- parse_fixed_policy ----

TEST(FixedPolicy, AcceptsEveryBudget) {
  std::vector<int> budgets;
  for (int k = 1; k <= 10; ++k) budgets.push_back(k);
  for (int k : budgets) EXPECT_EQ(parse_fixed_policy("fixed:" + std::to_string(k), budgets), k);
  EXPECT_EQ(parse_fixed_policy("fixed:4", {2, 4, 8}), 4);
}

TEST(FixedPolicy, RejectsBudgetsNotInTheModel) {
  std::vector<int> budgets;
  for (int k = 1; k <= 10; ++k) budgets.push_back(k);
  EXPECT_TRUE(throws_with([&] { parse_fixed_policy("fixed:0", budgets); }, {"--policy", "budget 0", "not one of", "1, 2, 3, 4, 5, 6, 7, 8, 9, 10"}));
  EXPECT_TRUE(throws_with([&] { parse_fixed_policy("fixed:11", budgets); }, {"--policy", "budget 11", "not one of"}));
  EXPECT_TRUE(throws_with([&] { parse_fixed_policy("fixed:-1", budgets); }, {"--policy", "budget -1"}));
  EXPECT_TRUE(throws_with([&] { parse_fixed_policy("fixed:3", {2, 4, 8}); }, {"budget 3", "(2, 4, 8)"}));
}

TEST(FixedPolicy, RejectsMalformedPolicies) {
  const std::vector<int> budgets = {1, 2, 3, 4};
  for (const std::string bad : {"fixed:", "fixed:2x", "fixed: 2", "fixed:2.0", "fixed:+2", "fixed:0x2", "fixed:99999999999999999999"})
    EXPECT_TRUE(throws_with([&] { parse_fixed_policy(bad, budgets); }, {"--policy", "'" + bad + "'", "integer K"})) << bad;
  for (const std::string bad : {"adaptive", "gate", "", "Fixed:2", " fixed:2", "fixed2"})
    EXPECT_TRUE(throws_with([&] { parse_fixed_policy(bad, budgets); }, {"--policy", "expected fixed:K", "'" + bad + "'"})) << bad;
}

}  // namespace
}  // namespace wam
