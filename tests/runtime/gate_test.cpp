// The gate baseline's metrics (runtime/gate.h): every formula on small hand-computed cases, the errors on bad
// inputs and bad stats.json gate sections, the gate section through `wam synth` and the bundle manifest, and
// the whole computation against the numpy reference's golden (tests/reference/gate_reference.py).
#include "runtime/gate.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <fstream>
#include <functional>
#include <nlohmann/json.hpp>
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include "base/error.h"
#include "importer/safetensors.h"
#include "importer/synth.h"
#include "runtime/bundle.h"
#include "tests/test_util.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using testing::throws_with;

const std::vector<std::vector<int>> kArms = robotwin_gate_arms();

// [H, 14] probe whose joint j moves by velocity[j] every step (exact binary fractions: no rounding).
std::vector<float> constant_motion(int64_t horizon) {
  std::vector<float> q(size_t(horizon * 14));
  for (int64_t t = 0; t < horizon; ++t)
    for (int j = 0; j < 14; ++j) q[size_t(t * 14 + j)] = float(t) * 0.125f * float(j + 1) - 2.0f;
  return q;
}

// An [h, w, 3] image with every value `v`.
std::vector<uint8_t> flat_image(int64_t h, int64_t w, uint8_t v) { return std::vector<uint8_t>(size_t(h * w * 3), v); }

std::vector<uint8_t> stack_frames(const std::vector<uint8_t>& a, const std::vector<uint8_t>& b, const std::vector<uint8_t>& c) {
  std::vector<uint8_t> out(a);
  out.insert(out.end(), b.begin(), b.end());
  out.insert(out.end(), c.begin(), c.end());
  return out;
}

GateStats small_stats() {
  GateStats s;
  s.coordination = {0.1, 0.2, 0.3, 0.4};
  s.visual = {0.1, 0.5, 1.0, 1.5};
  s.combined = {0.25, 0.5, 0.75, 1.0};
  s.arms = kArms;
  s.max_budget = 10;
  s.gamma = 1.0;
  return s;
}

// ---- quantile, ECDF, budget ----

TEST(GateQuantile, LinearInterpolationAsNumpy) {
  std::vector<double> v = {4, 1, 3, 2};  // sorted 1 2 3 4; position 0.9 * 3 = 2.7
  EXPECT_NEAR(quantile_linear(v.data(), v.size(), 0.9), 3.7, 1e-12);
  std::vector<double> one = {5.5};
  EXPECT_EQ(quantile_linear(one.data(), 1, 0.9), 5.5);
  std::vector<double> w = {3, -1, 2};
  EXPECT_EQ(quantile_linear(w.data(), w.size(), 0.0), -1);
  EXPECT_EQ(quantile_linear(w.data(), w.size(), 1.0), 3);
  EXPECT_NEAR(quantile_linear(w.data(), w.size(), 0.5), 2, 1e-15);
  EXPECT_TRUE(throws_with([&] { quantile_linear(w.data(), 0, 0.9); }, {"no values"}));
}

TEST(GateEcdf, CountsSamplesAtOrBelow) {
  const std::vector<double> s = {2, 1, 3, 2};
  EXPECT_EQ(ecdf(s, 0.5), 0.0);   // below every sample
  EXPECT_EQ(ecdf(s, 1.0), 0.25);  // a sample itself counts (<=)
  EXPECT_EQ(ecdf(s, 2.0), 0.75);  // ties count together
  EXPECT_EQ(ecdf(s, 2.5), 0.75);
  EXPECT_EQ(ecdf(s, 3.0), 1.0);
  EXPECT_EQ(ecdf(s, 1e9), 1.0);
  EXPECT_TRUE(throws_with([] { ecdf({}, 1.0); }, {"at least one sample"}));
}

TEST(GateBudget, OneAtZeroKAtOneAndTheFloorBetween) {
  EXPECT_EQ(gate_budget(0.0, 10, 1.6965), 1);
  EXPECT_EQ(gate_budget(1.0, 10, 1.6965), 10);  // floor(K) + 1 = K + 1 is capped at K
  EXPECT_EQ(gate_budget(1.0, 4, 1.6965), 4);
  EXPECT_EQ(gate_budget(0.5, 10, 1.6965), 4);   // 10 * 0.5^1.6965 = 3.0855
  EXPECT_EQ(gate_budget(0.35, 10, 1.0), 4);     // floor(3.5) + 1
  EXPECT_EQ(gate_budget(0.95, 10, 1.0), 10);    // floor(9.5) + 1
  EXPECT_EQ(gate_budget(0.05, 10, 1.0), 1);
  EXPECT_TRUE(throws_with([] { gate_budget(1.5, 10, 1.0); }, {"u = 1.5", "[0, 1]"}));
  EXPECT_TRUE(throws_with([] { gate_budget(0.5, 0, 1.0); }, {"gate.max_budget"}));
}

TEST(GateDecide, EcdfStageByHand) {
  const GateStats s = small_stats();
  GateDecision d = gate_decide(0.25, 0.5, s);  // C = 2/4, V = 1 - 2/4, S = 0.5, u = 2/4, N = floor(5) + 1
  EXPECT_EQ(d.coordination_raw, 0.25);
  EXPECT_EQ(d.visual_raw, 0.5);
  EXPECT_EQ(d.coordination, 0.5);
  EXPECT_EQ(d.visual, 0.5);
  EXPECT_EQ(d.combined, 0.5);
  EXPECT_EQ(d.u, 0.5);
  EXPECT_EQ(d.budget, 6);
  d = gate_decide(0.0, 2.0, s);  // calm probe, irregular frames: C = 0, V = 0, S = 0 -> u = 0 -> N = 1
  EXPECT_EQ(d.combined, 0.0);
  EXPECT_EQ(d.u, 0.0);
  EXPECT_EQ(d.budget, 1);
  d = gate_decide(1.0, 0.0, s);  // C = 1, V = 1 - 0 = 1, S = 1 -> u = 1 -> N = K
  EXPECT_EQ(d.coordination, 1.0);
  EXPECT_EQ(d.visual, 1.0);
  EXPECT_EQ(d.u, 1.0);
  EXPECT_EQ(d.budget, 10);
}

// ---- action coordination ----

TEST(GateCoordination, ConstantAndZeroMotionGiveZero) {
  GateMetric m;
  for (int64_t h : {3, 8, 32}) {
    const std::vector<float> q = constant_motion(h);
    EXPECT_EQ(m.coordination_raw(q.data(), h, 14, kArms), 0.0) << h;
    const std::vector<float> still(size_t(h * 14), 0.75f);
    EXPECT_EQ(m.coordination_raw(still.data(), h, 14, kArms), 0.0) << h;
  }
}

TEST(GateCoordination, HandComputedArm) {
  GateMetric m;
  // Two joints. Motions (1,0), (0,1), (1,0): p flips between (1,0) and (0,1), so c_t = 2 / (1 + eps) twice.
  const std::vector<float> flip = {0, 0, 1, 0, 1, 1, 2, 1};
  EXPECT_NEAR(m.arm_coordination(flip.data(), 4, 2, {0, 1}), 2.0 / (1.0 + kGateEpsilon), 1e-15);
  // Motions (1,0), (1,1), (1,1), (1,3): p = (1,0), (.5,.5), (.5,.5), (.25,.75) (up to eps), c = 1, 0, 0.5;
  // sorted 0, 0.5, 1 at position 0.9 * 2 = 1.8: 0.5 + 0.8 * 0.5 = 0.9.
  const std::vector<float> q = {0, 0, 1, 0, 2, 1, 3, 2, 4, 5};
  EXPECT_NEAR(m.arm_coordination(q.data(), 5, 2, {0, 1}), 0.9, 1e-5);
  EXPECT_NEAR(m.arm_coordination(q.data(), 5, 2, {1, 0}), 0.9, 1e-5);  // joint order within an arm is irrelevant
  // A one-joint arm has p = 1 while it moves and 0 while still: joint 0 always moves (c = 0, 0, 0); joint 1
  // starts still (motions 0, 1, 1, 3: c = 1, 0, 0, sorted 0, 0, 1 -> 0.8).
  EXPECT_NEAR(m.arm_coordination(q.data(), 5, 2, {0}), 0.0, 1e-5);
  EXPECT_NEAR(m.arm_coordination(q.data(), 5, 2, {1}), 0.8, 1e-5);
}

TEST(GateCoordination, MaxOverArmsIgnoringGrippers) {
  GateMetric m;
  const int64_t h = 5;
  std::vector<float> q = constant_motion(h);  // both arms steady
  const std::vector<float> pattern = {0, 0, 1, 0, 2, 1, 3, 2, 4, 5};  // the 0.9 case above
  for (int64_t t = 0; t < h; ++t) {
    q[size_t(t * 14 + 8)] = pattern[size_t(t * 2)];  // right arm, joints 8 and 9
    q[size_t(t * 14 + 9)] = pattern[size_t(t * 2 + 1)];
    for (int j = 10; j <= 12; ++j) q[size_t(t * 14 + j)] = 0;  // the rest of the right arm still
    q[size_t(t * 14 + 7)] = 0;
  }
  const double right = m.arm_coordination(q.data(), h, 14, kArms[1]);
  EXPECT_NEAR(right, 0.9, 1e-5);
  EXPECT_EQ(m.arm_coordination(q.data(), h, 14, kArms[0]), 0.0);
  EXPECT_EQ(m.coordination_raw(q.data(), h, 14, kArms), right);
  // The grippers (columns 6 and 13) are in no arm: moving them wildly changes nothing.
  for (int64_t t = 0; t < h; ++t) q[size_t(t * 14 + 6)] = float(t * t * 7), q[size_t(t * 14 + 13)] = float(-t * 3);
  EXPECT_EQ(m.coordination_raw(q.data(), h, 14, kArms), right);
}

TEST(GateCoordination, BadInputsNameTheTensorOrField) {
  GateMetric m;
  const std::vector<float> q = constant_motion(8);
  EXPECT_TRUE(throws_with([&] { m.coordination_raw(q.data(), 2, 14, kArms); }, {"probe action", "horizon 2 < 3"}));
  EXPECT_TRUE(throws_with([&] { m.arm_coordination(q.data(), 8, 14, {0, 14}); }, {"gate.arms", "joint 14", "action_dim 14"}));
  EXPECT_TRUE(throws_with([&] { m.arm_coordination(q.data(), 8, 14, {}); }, {"gate.arms", "no joints"}));
  EXPECT_TRUE(throws_with([&] { m.coordination_raw(q.data(), 8, 14, {}); }, {"gate.arms", "no arms"}));
  std::vector<float> bad = q;
  bad[size_t(3 * 14 + 2)] = NAN;
  EXPECT_TRUE(throws_with([&] { m.coordination_raw(bad.data(), 8, 14, kArms); }, {"probe action [3, 2]", "not finite"}));
  EXPECT_TRUE(throws_with([&] { m.coordination_raw(nullptr, 8, 14, kArms); }, {"probe action", "no data"}));
}

// ---- visual irregularity ----

TEST(GateVisual, IdenticalFramesGiveZero) {
  GateMetric m;
  std::vector<uint8_t> img(37 * 53 * 3);
  for (size_t i = 0; i < img.size(); ++i) img[i] = uint8_t(i * 31 % 251);
  EXPECT_EQ(m.patch_difference(img.data(), img.data(), 37, 53), 0.0);
  const std::vector<uint8_t> frames = stack_frames(img, img, img);
  EXPECT_EQ(m.visual_raw(frames.data(), 37, 53), 0.0);
}

TEST(GateVisual, PatchGridBoundariesAreFloorOfIHOverFour) {
  GateMetric m;
  // 6 x 5: rows [0,1) [1,3) [3,4) [4,6), columns [0,1) [1,2) [2,3) [3,5). One channel of pixel (2, 4) differs
  // by 90: patch (1, 3) has 2 x 2 pixels x 3 channels, so its mean is 90 / 12 = 7.5; every other patch is 0.
  const std::vector<uint8_t> a = flat_image(6, 5, 100);
  std::vector<uint8_t> b = a;
  b[(2 * 5 + 4) * 3 + 1] = 190;
  const auto means = m.patch_mean_differences(a.data(), b.data(), 6, 5);
  for (int k = 0; k < 16; ++k) EXPECT_EQ(means[size_t(k)], k == 1 * 4 + 3 ? 7.5 : 0.0) << k;
  // Pixel (0, 0) alone is patch (0, 0) here: 1 pixel x 3 channels.
  b = a;
  b[0] = 70;  // |100 - 70| = 30 over 3 values
  EXPECT_EQ(m.patch_mean_differences(a.data(), b.data(), 6, 5)[0], 10.0);
  EXPECT_EQ(m.patch_mean_differences(b.data(), a.data(), 6, 5)[0], 10.0);  // absolute difference
}

TEST(GateVisual, DIsTheNinetiethPercentileOfPatchMeans) {
  GateMetric m;
  // Patch k = (i, j) of a 8 x 12 image differs by k everywhere: D = Q_0.9(0 .. 15) = 13.5.
  const int64_t h = 8, w = 12;
  const std::vector<uint8_t> a = flat_image(h, w, 50);
  std::vector<uint8_t> b = a;
  for (int64_t y = 0; y < h; ++y)
    for (int64_t x = 0; x < w; ++x)
      for (int ch = 0; ch < 3; ++ch) b[size_t((y * w + x) * 3 + ch)] = uint8_t(50 + (y / 2) * 4 + x / 3);
  const auto means = m.patch_mean_differences(a.data(), b.data(), h, w);
  for (int k = 0; k < 16; ++k) EXPECT_EQ(means[size_t(k)], double(k));
  EXPECT_NEAR(m.patch_difference(a.data(), b.data(), h, w), 13.5, 1e-12);
  // A uniform difference gives every patch the same mean: D = 20.
  const std::vector<uint8_t> c = flat_image(h, w, 70);
  EXPECT_EQ(m.patch_difference(a.data(), c.data(), h, w), 20.0);
}

TEST(GateVisual, IrregularityByHand) {
  GateMetric m;
  const int64_t h = 9, w = 7;
  const auto f0 = flat_image(h, w, 10), f1 = flat_image(h, w, 30), f2 = flat_image(h, w, 40);
  // D(I_{t-2}, I_{t-1}) = 20, D(I_{t-1}, I_t) = 10: |10 - 20| / (15 + eps).
  std::vector<uint8_t> frames = stack_frames(f0, f1, f2);
  EXPECT_NEAR(m.visual_raw(frames.data(), h, w), 10.0 / (15.0 + kGateEpsilon), 1e-15);
  // Steady change (20 then 20): 0. The last frame repeated (20 then 0): 20 / (10 + eps), almost 2.
  const auto f3 = flat_image(h, w, 50);
  frames = stack_frames(f0, f1, f3);
  EXPECT_EQ(m.visual_raw(frames.data(), h, w), 0.0);
  frames = stack_frames(f0, f1, f1);
  EXPECT_NEAR(m.visual_raw(frames.data(), h, w), 20.0 / (10.0 + kGateEpsilon), 1e-15);
}

TEST(GateVisual, TinyFramesAreAnError) {
  GateMetric m;
  const auto f = flat_image(4, 4, 0);
  const std::vector<uint8_t> frames = stack_frames(f, f, f);
  EXPECT_TRUE(throws_with([&] { m.visual_raw(frames.data(), 3, 4); }, {"frames", "3 x 4", "4 x 4 patch grid"}));
  EXPECT_TRUE(throws_with([&] { m.visual_raw(frames.data(), 4, 2); }, {"frames", "4 x 2"}));
  EXPECT_TRUE(throws_with([&] { m.patch_difference(f.data(), f.data(), 0, 4); }, {"frames"}));
  EXPECT_TRUE(throws_with([&] { m.visual_raw(nullptr, 4, 4); }, {"frames", "no data"}));
  EXPECT_NO_THROW(m.visual_raw(frames.data(), 4, 4));
}

// ---- evaluate ----

TEST(GateEvaluate, ComposesTheMetricsAndTheEcdfStage) {
  GateMetric m;
  GateStats s = small_stats();
  s.gamma = 1.6965;
  const int64_t h = 9, w = 7;
  const std::vector<uint8_t> frames = stack_frames(flat_image(h, w, 10), flat_image(h, w, 30), flat_image(h, w, 40));
  std::vector<float> q = constant_motion(5);
  const std::vector<float> pattern = {0, 0, 1, 0, 2, 1, 3, 2, 4, 5};
  for (int64_t t = 0; t < 5; ++t) q[size_t(t * 14 + 1)] = pattern[size_t(t * 2)], q[size_t(t * 14 + 2)] = pattern[size_t(t * 2 + 1)];
  const GateDecision d = m.evaluate(q.data(), 5, 14, frames.data(), h, w, s);
  EXPECT_EQ(d.coordination_raw, m.coordination_raw(q.data(), 5, 14, s.arms));
  EXPECT_EQ(d.visual_raw, m.visual_raw(frames.data(), h, w));
  const GateDecision want = gate_decide(d.coordination_raw, d.visual_raw, s);
  EXPECT_EQ(d.coordination, want.coordination);
  EXPECT_EQ(d.visual, want.visual);
  EXPECT_EQ(d.combined, want.combined);
  EXPECT_EQ(d.u, want.u);
  EXPECT_EQ(d.budget, want.budget);
  // By hand: the left arm's motions have sums 3, 4, 4, 6 and its c = 0.5, 0, 0.5 (Q_0.9 = 0.5), the right arm
  // is steady: C_raw = 0.5 -> C = 1; V_raw = 10 / 15 -> F_V = 2/4 -> V = 0.5; S = 0.75 -> u = 3/4.
  EXPECT_NEAR(d.coordination_raw, 0.5, 1e-5);
  EXPECT_NEAR(d.visual_raw, 10.0 / 15.0, 1e-6);
  EXPECT_EQ(d.coordination, 1.0);
  EXPECT_EQ(d.visual, 0.5);
  EXPECT_EQ(d.u, 0.75);
  EXPECT_EQ(d.budget, gate_budget(0.75, 10, 1.6965));
  EXPECT_EQ(d.budget, 7);  // floor(10 * 0.75^1.6965 = 6.139) + 1
}

TEST(GateEvaluate, ChecksTheStats) {
  GateMetric m;
  const std::vector<float> q = constant_motion(8);
  const auto f = flat_image(4, 4, 0);
  const std::vector<uint8_t> frames = stack_frames(f, f, f);
  GateStats s = small_stats();
  s.arms[1][5] = 14;
  EXPECT_TRUE(throws_with([&] { m.evaluate(q.data(), 8, 14, frames.data(), 4, 4, s); }, {"gate.arms[1][5]", "joint 14"}));
  s = small_stats();
  s.coordination.clear();
  EXPECT_TRUE(throws_with([&] { m.evaluate(q.data(), 8, 14, frames.data(), 4, 4, s); }, {"gate.coordination", "non-empty"}));
  s = small_stats();
  s.visual[2] = NAN;
  EXPECT_TRUE(throws_with([&] { m.evaluate(q.data(), 8, 14, frames.data(), 4, 4, s); }, {"gate.visual[2]"}));
  s = small_stats();
  EXPECT_TRUE(throws_with([&] { m.evaluate(q.data(), 8, 12, frames.data(), 4, 4, s); }, {"gate.arms[1][5]", "joint 12", "action_dim 12"}));
}

// ---- stats.json's gate section ----

class GateStatsJson : public ::testing::Test {
 protected:
  json good_ = {{"state", {{"mean", {0.0, 0.0}}, {"std", {1.0, 1.0}}}},
                {"action", {{"mean", std::vector<double>(14, 0.0)}, {"std", std::vector<double>(14, 1.0)}}},
                {"gate", {{"coordination", {0.5, 0.1, 1.2}}, {"visual", {0.3, 0.0}}, {"combined", {0.5}},
                          {"arms", {{0, 1, 2, 3, 4, 5}, {7, 8, 9, 10, 11, 12}}}, {"max_budget", 8}, {"gamma", 2.0}}}};

  NormStats parse(const json& j, int64_t action_dim = 14) { return parse_stats(j.dump(), "stats.json", 2, action_dim); }
  json with(const std::function<void(json&)>& mutate) {
    json j = good_;
    mutate(j);
    return j;
  }
  ::testing::AssertionResult rejects(const std::function<void(json&)>& mutate, std::vector<std::string> parts) {
    const json j = with(mutate);
    parts.insert(parts.begin(), "stats.json: ");
    return throws_with([&] { parse(j); }, parts);
  }
};

TEST_F(GateStatsJson, ParsesEveryField) {
  const NormStats s = parse(good_);
  ASSERT_TRUE(s.has_gate());
  EXPECT_EQ(s.gate->coordination, (std::vector<double>{0.5, 0.1, 1.2}));  // order kept: the ECDF needs none
  EXPECT_EQ(s.gate->visual, (std::vector<double>{0.3, 0.0}));
  EXPECT_EQ(s.gate->combined, (std::vector<double>{0.5}));
  EXPECT_EQ(s.gate->arms, kArms);
  EXPECT_EQ(s.gate->max_budget, 8);
  EXPECT_EQ(s.gate->gamma, 2.0);
}

TEST_F(GateStatsJson, OptionalSectionAndDefaults) {
  EXPECT_FALSE(parse(with([](json& j) { j.erase("gate"); })).has_gate());
  const NormStats s = parse(with([](json& j) {
    j["gate"].erase("arms");
    j["gate"].erase("max_budget");
    j["gate"].erase("gamma");
  }));
  ASSERT_TRUE(s.has_gate());
  EXPECT_EQ(s.gate->arms, kArms);  // A = 14: the RoboTwin layout
  EXPECT_EQ(s.gate->max_budget, 10);
  EXPECT_EQ(s.gate->gamma, 1.6965);
  // Any other A needs the arms spelled out.
  json j = with([](json& g) { g["gate"].erase("arms"); });
  j["action"] = {{"mean", {0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0}}, {"std", {1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0}}};
  EXPECT_TRUE(throws_with([&] { parse(j, 7); }, {"stats.json: gate.arms: missing", "action_dim 14", "not 7"}));
  j["gate"]["arms"] = {{0, 1, 2}, {3, 4, 5}};
  EXPECT_EQ(parse(j, 7).gate->arms, (std::vector<std::vector<int>>{{0, 1, 2}, {3, 4, 5}}));
}

TEST_F(GateStatsJson, BadFieldsNameTheirPath) {
  EXPECT_TRUE(rejects([](json& j) { j["gate"] = 3; }, {"gate: expected an object"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["extra"] = 1; }, {"gate.extra: unknown field"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"].erase("visual"); }, {"gate.visual: missing"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["coordination"] = json::array(); }, {"gate.coordination: expected a non-empty array"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["combined"] = 0.5; }, {"gate.combined: expected a non-empty array"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["visual"][1] = "x"; }, {"gate.visual[1]: expected a number", "\"x\""}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["visual"][0] = -0.5; }, {"gate.visual[0]: expected a finite number in [0, 2]"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["coordination"][2] = 2.5; }, {"gate.coordination[2]", "[0, 2]", "2.5"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["combined"][0] = 1.5; }, {"gate.combined[0]: expected a finite number in [0, 1]"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["arms"] = json::array(); }, {"gate.arms: expected a non-empty array"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["arms"][1] = 7; }, {"gate.arms[1]: expected an array of joint indices"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["arms"][0][2] = 2.5; }, {"gate.arms[0][2]: expected an integer joint index"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["arms"][1][0] = 14; }, {"gate.arms[1][0]: joint 14 is out of range for action_dim 14"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["arms"][1][0] = -1; }, {"gate.arms[1][0]: joint -1 is out of range"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["arms"][0][3] = 1; }, {"gate.arms[0][3]: joint 1 is listed twice"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["arms"][1] = json::array(); }, {"gate.arms[1]: expected at least one joint"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["max_budget"] = 0; }, {"gate.max_budget: expected an integer in 1..64, got 0"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["max_budget"] = 10.5; }, {"gate.max_budget: expected an integer"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["gamma"] = -1.0; }, {"gate.gamma: expected a finite positive number"}));
  EXPECT_TRUE(rejects([](json& j) { j["gate"]["gamma"] = "1"; }, {"gate.gamma: expected a number"}));
}

// ---- synth and the bundle ----

std::string read_text(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream text;
  text << in.rdbuf();
  return text.str();
}

TEST(GateSynth, WritesADeterministicGateSection) {
  testing::TempDir dir;
  SynthOptions o;
  synthesize_export(dir / "a", o);
  synthesize_export(dir / "b", o);
  o.seed = 1;
  synthesize_export(dir / "c", o);
  const Export a = load_export(dir / "a");
  ASSERT_TRUE(a.stats.has_gate());
  const GateStats& g = *a.stats.gate;
  EXPECT_EQ(g.coordination.size(), 256u);
  EXPECT_EQ(g.visual.size(), 256u);
  EXPECT_EQ(g.combined.size(), 256u);
  EXPECT_EQ(g.arms, kArms);
  EXPECT_EQ(g.max_budget, 10);
  EXPECT_EQ(g.gamma, 1.6965);
  // The documented ranges: coordination in [0, 1.5), visual and combined in [0, 1), spread over them.
  auto range = [](const std::vector<double>& v, double high) {
    const auto [lo, hi] = std::minmax_element(v.begin(), v.end());
    EXPECT_GE(*lo, 0.0);
    EXPECT_LT(*hi, high);
    EXPECT_GT(*hi - *lo, 0.8 * high);
  };
  range(g.coordination, 1.5);
  range(g.visual, 1.0);
  range(g.combined, 1.0);
  EXPECT_EQ(read_text(dir / "a" / "stats.json"), read_text(dir / "b" / "stats.json"));
  const Export c = load_export(dir / "c");
  EXPECT_NE(c.stats.gate->coordination, g.coordination);
}

TEST(GateBundle, ManifestCarriesTheGateSection) {
  testing::TempDir dir;
  synthesize_export(dir / "export", SynthOptions{});
  const Export ex = load_export(dir / "export");
  convert_export(dir / "export", dir / "with.wamb", ConvertOptions{});
  const Bundle with = Bundle::open(dir / "with.wamb");
  ASSERT_TRUE(with.stats().has_gate());
  EXPECT_EQ(*with.stats().gate, *ex.stats.gate);  // doubles round-trip exactly through the manifest's JSON
  EXPECT_EQ(with.stats().action_std, ex.stats.action_std);
  // An export without the section converts to a bundle without it.
  json stats = json::parse(read_text(dir / "export" / "stats.json"));
  stats.erase("gate");
  std::ofstream(dir / "export" / "stats.json", std::ios::binary) << stats.dump();
  convert_export(dir / "export", dir / "without.wamb", ConvertOptions{});
  EXPECT_FALSE(Bundle::open(dir / "without.wamb").stats().has_gate());
}

// ---- against the numpy reference ----

TEST(GateGolden, MatchesTheNumpyReference) {
  const SafetensorsFile golden = SafetensorsFile::open(std::string(WAM_GOLDEN_DIR) + "/gate.safetensors");
  const auto& meta = golden.metadata();
  ASSERT_EQ(meta.at("format"), "anystep-gate-golden");
  const NormStats stats = parse_stats(meta.at("stats_json"), "gate golden stats_json", 14, 14);
  ASSERT_TRUE(stats.has_gate());
  const GateStats& gate = *stats.gate;
  const int cases = std::stoi(meta.at("cases"));
  ASSERT_GE(cases, 5);
  GateMetric m;
  std::set<int> budgets;
  auto near = [](double got, double want, const std::string& what) {
    EXPECT_LE(std::fabs(got - want), 1e-12 + 1e-6 * std::fabs(want)) << what << ": " << got << " vs " << want;
  };
  for (int i = 0; i < cases; ++i) {
    const std::string name = cat("case.", i, ".");
    const Tensor probe_t = golden.tensor(name + "probe"), frames_t = golden.tensor(name + "frames");
    ASSERT_EQ(probe_t.dtype(), DType::F32);
    ASSERT_EQ(frames_t.dtype(), DType::U8);
    const std::vector<float> probe = probe_t.to_f32();
    const int64_t horizon = probe_t.dim(0), action_dim = probe_t.dim(1), h = frames_t.dim(1), w = frames_t.dim(2);
    const uint8_t* frames = frames_t.data_as<uint8_t>();
    const std::vector<double> arm_c = golden.tensor(name + "arm_coordination").to_f64();
    for (size_t a = 0; a < gate.arms.size(); ++a)
      near(m.arm_coordination(probe.data(), horizon, action_dim, gate.arms[a]), arm_c[a], cat(name, "arm_coordination[", a, "]"));
    const std::vector<double> means = golden.tensor(name + "patch_means").to_f64();
    const std::vector<double> d = golden.tensor(name + "patch_difference").to_f64();
    const int64_t frame = h * w * 3;
    for (int pair = 0; pair < 2; ++pair) {
      const auto got = m.patch_mean_differences(frames + pair * frame, frames + (pair + 1) * frame, h, w);
      for (size_t k = 0; k < 16; ++k) near(got[k], means[size_t(pair) * 16 + k], cat(name, "patch_means[", pair, "][", k, "]"));
      near(m.patch_difference(frames + pair * frame, frames + (pair + 1) * frame, h, w), d[size_t(pair)],
           cat(name, "patch_difference[", pair, "]"));
    }
    const GateDecision got = m.evaluate(probe.data(), horizon, action_dim, frames, h, w, gate);
    near(got.coordination_raw, golden.tensor(name + "coordination_raw").to_f64()[0], name + "coordination_raw");
    near(got.visual_raw, golden.tensor(name + "visual_raw").to_f64()[0], name + "visual_raw");
    near(got.coordination, golden.tensor(name + "coordination").to_f64()[0], name + "coordination");
    near(got.visual, golden.tensor(name + "visual").to_f64()[0], name + "visual");
    near(got.combined, golden.tensor(name + "combined").to_f64()[0], name + "combined");
    near(got.u, golden.tensor(name + "u").to_f64()[0], name + "u");
    const Tensor budget = golden.tensor(name + "budget");
    ASSERT_EQ(budget.dtype(), DType::I32);
    int32_t want_budget = 0;
    std::memcpy(&want_budget, budget.data(), sizeof want_budget);
    EXPECT_EQ(got.budget, want_budget) << name;
    budgets.insert(got.budget);
  }
  // The golden's cases reach both ends and the middle of the budget range.
  EXPECT_TRUE(budgets.count(1) && budgets.count(gate.max_budget) && budgets.size() >= 4) << budgets.size();
}

}  // namespace
}  // namespace wam
