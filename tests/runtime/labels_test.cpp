// The offline labels (runtime/labels.h): the formulas on worked cases; the whole label of a sample on a fake
// model whose teacher and student are known flows (so that kappa and S_K have closed forms), the intervals
// each part evaluates (K = 1: the preview alone) and the evaluation counts; then on a real tiny export: the
// features equal those inside the scheduler graph bit for bit, and the engine's labels equal the reference
// executor's.
#include "runtime/labels.h"

#include <gtest/gtest.h>

#include <cmath>
#include <functional>
#include <set>

#include "engine/reference_executor.h"
#include "graph/schedule.h"
#include "importer/synth.h"
#include "runtime/bundle.h"
#include "runtime/reference_runner.h"
#include "tests/test_util.h"

namespace wam {
namespace {

using testing::throws_with;

// ---- the formulas ----

TEST(LabelFormulas, CosineRmsPsi) {
  const std::vector<double> p = {3, 4}, q = {6, 8}, r = {-3, -4}, o = {4, -3}, z = {0, 0};
  EXPECT_DOUBLE_EQ(label_cosine(p, q, 1e-8), 1.0);
  EXPECT_DOUBLE_EQ(label_cosine(p, r, 1e-8), -1.0);
  EXPECT_NEAR(label_cosine(p, o, 1e-8), 0.0, 1e-15);
  EXPECT_EQ(label_cosine(p, z, 1e-8), 0.0);  // the guard: no 0 / 0
  EXPECT_DOUBLE_EQ(label_rms(p), std::sqrt(12.5));
  // psi(p, p) = 1; psi(p, c p) = 1/2 + exp(-2 |c - 1| / (c + 1)) / 2 for c > 0; psi(p, -p) = exp(-2) / 2.
  EXPECT_DOUBLE_EQ(label_psi(p, p, 1e-8), 1.0);
  EXPECT_NEAR(label_psi(q, p, 1e-8), 0.5 + 0.5 * std::exp(-2.0 / 3.0), 1e-15);
  EXPECT_NEAR(label_psi(r, p, 1e-8), 0.5 * std::exp(-2.0), 1e-15);
  EXPECT_NEAR(label_psi(z, z, 1e-8), 0.25 + 0.5, 1e-15);  // cos 0 by the guard, exp(0)
}

TEST(LabelFormulas, RiskStatistics) {
  // Constant direction, magnitudes 1, 2, 4: kappa_dir 0, kappa_rel = (1/1 + 2/2) / 2.
  const auto [dir, rel] = risk_statistics({{1, 0}, {2, 0}, {4, 0}}, 1e-8);
  EXPECT_NEAR(dir, 0.0, 1e-15);
  EXPECT_DOUBLE_EQ(rel, 1.0);
  // A quarter turn then back: 1 - cos = 1 each; RMS of the difference sqrt(2)/sqrt(2) / (1/sqrt(2)).
  const auto [dir2, rel2] = risk_statistics({{1, 0}, {0, 1}, {1, 0}}, 1e-8);
  EXPECT_NEAR(dir2, 1.0, 1e-15);
  EXPECT_NEAR(rel2, std::sqrt(2.0), 1e-15);
  EXPECT_TRUE(throws_with([] { risk_statistics({{1, 0}}, 1e-8); }, {"at least 2"}));
}

TEST(LabelFormulas, BenefitWeightsHalveAndSumToOne) {
  EXPECT_EQ(benefit_weights(1), (std::vector<double>{1.0}));
  const std::vector<double> w = benefit_weights(3);
  EXPECT_NEAR(w[0], 4.0 / 7.0, 1e-15);
  EXPECT_NEAR(w[1], 2.0 / 7.0, 1e-15);
  EXPECT_NEAR(w[2], 1.0 / 7.0, 1e-15);
  for (int k = 1; k <= 10; ++k) {
    double sum = 0;
    for (double x : benefit_weights(k)) sum += x;
    EXPECT_NEAR(sum, 1.0, 1e-15) << k;
  }
}

// ---- a whole sample on a fake model ----

using Field = std::function<std::vector<double>(const std::vector<double>& x, double t, double r)>;

struct Evaluation {
  double t, r;
};

// The tiny preset's config (8 x 14 chunk) with identity statistics; student and teacher are the given fields.
class FakeModel final : public Denoiser, public Teacher {
 public:
  FakeModel(std::vector<int> budgets, Field student, Field teacher) : student_field_(std::move(student)), teacher_field_(std::move(teacher)) {
    config_ = preset_config("tiny");
    config_.budgets = std::move(budgets);
    stats_.state_mean.assign(size_t(config_.proprio_dim), 0.0);
    stats_.state_std.assign(size_t(config_.proprio_dim), 1.0);
    stats_.action_mean.assign(size_t(config_.action.action_dim), 0.0);
    stats_.action_std.assign(size_t(config_.action.action_dim), 1.0);
  }
  const ModelConfig& config() const override { return config_; }
  const NormStats& stats() const override { return stats_; }
  bool has_interval(double t, double r) const override { return !(t == missing_t && r == missing_r); }
  InstructionUse prologue(const Inputs&, const float*, bool) override {
    ++prologues;
    return {};
  }
  void prologue(const CallInputs&) override { ++teacher_prologues; }
  void velocity(const float* x, double t, double r, float* u, float* hidden) override {
    student_calls.push_back({t, r});
    put(student_field_(chunk(x), t, r), u);
    if (hidden)
      for (int64_t i = 0; i < config_.action.horizon * config_.action.hidden_dim; ++i) hidden[i] = float(std::sin(0.1 * double(i)) + t);
  }
  void velocity(const float* x, double t, float* v) override {
    teacher_calls.push_back({t, t});
    put(teacher_field_(chunk(x), t, t), v);
  }
  size_t n() const { return size_t(config_.action.horizon * config_.action.action_dim); }

  std::vector<Evaluation> student_calls, teacher_calls;
  void scheduler(const float*, const float*, const float*, const Inputs&, float*, float*) override { FAIL() << "no scheduler"; }
  int prologues = 0, teacher_prologues = 0;
  double missing_t = -1, missing_r = -1;

 private:
  std::vector<double> chunk(const float* x) const { return std::vector<double>(x, x + n()); }
  static void put(const std::vector<double>& v, float* out) {
    for (size_t i = 0; i < v.size(); ++i) out[i] = float(v[i]);
  }
  ModelConfig config_;
  NormStats stats_;
  Field student_field_, teacher_field_;
};

std::vector<double> data_point(size_t n) {  // x_0 of the straight flows
  std::vector<double> x0(n);
  for (size_t i = 0; i < n; ++i) x0[i] = 0.5 * std::cos(0.7 * double(i));
  return x0;
}

// The straight flow to x0: x_t = t x_1 + (1 - t) x0 has v(x, t) = (x - x0) / t, which Euler follows exactly.
Field straight(std::vector<double> x0, double scale = 1.0) {
  return [x0, scale](const std::vector<double>& x, double t, double) {
    std::vector<double> v(x.size());
    for (size_t i = 0; i < x.size(); ++i) v[i] = scale * (x[i] - x0[i]) / t;
    return v;
  };
}

CallInputs fake_inputs(const ModelConfig& c) {
  TensorMap generated;
  return complete_inputs(c, {}, 7, generated);
}

TEST(Labeller, ExactStudentOnAStraightTeacherScoresOne) {
  FakeModel m({1, 2, 3, 4, 7, 10}, straight(data_point(112)), straight(data_point(112)));
  LabelOptions o;
  o.reference_steps = 20;
  Labeller labeller(m, m, o);
  const SampleLabels l = labeller.label(fake_inputs(m.config()));
  ASSERT_EQ(l.benefit.size(), 6u);
  for (double s : l.benefit) EXPECT_NEAR(s, 1.0, 1e-5);
  EXPECT_NEAR(l.kappa_dir[0], 0.0, 1e-6);  // one direction all along
  EXPECT_NEAR(l.kappa_rel[0], 0.0, 1e-5);
  EXPECT_EQ(m.prologues, 1);
  EXPECT_EQ(m.teacher_prologues, 1);
}

TEST(Labeller, ScaledStudentHasTheClosedFormOnBudgetsOneAndTwo) {
  // u = c (x - x0) / t. K = 1: the preview is c times the teacher's average over (1, 0). K = 2: so is it over
  // (1, t1), and the update from the recycled state is c times the restarted teacher's average (the straight
  // flow from that state), so psi is the same on both: S_K = 1/2 + exp(-2|c-1|/(c+1))/2.
  const double c = 1.5;
  FakeModel m({1, 2}, straight(data_point(112), c), straight(data_point(112)));
  Labeller labeller(m, m, {});
  const SampleLabels l = labeller.label(fake_inputs(m.config()));
  const double expected = 0.5 + 0.5 * std::exp(-2.0 * (c - 1.0) / (c + 1.0));
  for (double s : l.benefit) EXPECT_NEAR(s, expected, 2e-6);
}

TEST(Labeller, APreviewOnlyErrorWeighsTwoToTheMinusI) {
  // Wrong only at (1, 0): S_K = w_0 psi(c) + (1 - w_0), w_0 = 1 / (2 - 2^(1-K)).
  const std::vector<double> x0 = data_point(112);
  const Field exact = straight(x0), scaled = straight(x0, 2.0);
  Field student = [&](const std::vector<double>& x, double t, double r) { return t == 1.0 && r == 0.0 ? scaled(x, t, r) : exact(x, t, r); };
  FakeModel m({1, 2, 3, 6}, student, exact);
  Labeller labeller(m, m, {});
  const SampleLabels l = labeller.label(fake_inputs(m.config()));
  const double psi = 0.5 + 0.5 * std::exp(-2.0 / 3.0);
  for (size_t k = 0; k < 4; ++k) {
    const int K = m.config().budgets[k];
    const double w0 = 1.0 / (2.0 - std::ldexp(1.0, 1 - K));
    EXPECT_NEAR(l.benefit[k], w0 * psi + (1 - w0), 2e-6) << "K " << K;
  }
  EXPECT_GE(l.benefit[0], 0.0);
  EXPECT_LT(l.benefit[0], l.benefit[3]);
}

TEST(Labeller, RiskStatisticsOfACurvedTeacher) {
  // v(x, t) = (1 + t) d: one direction (kappa_dir 0), magnitudes 1 + s_j along the reference grid.
  FakeModel m({1}, straight(data_point(112)), [](const std::vector<double>& x, double t, double) {
    std::vector<double> v(x.size());
    for (size_t i = 0; i < v.size(); ++i) v[i] = (1.0 + t) * (i % 2 ? 1.0 : -0.5);
    return v;
  });
  LabelOptions o;
  o.reference_steps = 12;
  Labeller labeller(m, m, o);
  const SampleLabels l = labeller.label(fake_inputs(m.config()));
  const std::vector<double> s = schedule_sigmas(12, m.config().shift);
  double rel = 0;
  for (int j = 0; j + 1 < 12; ++j) rel += (s[size_t(j)] - s[size_t(j) + 1]) / (1.0 + s[size_t(j)]);
  EXPECT_NEAR(l.kappa_dir[0], 0.0, 1e-7);
  EXPECT_NEAR(l.kappa_rel[0], rel / 11.0, 1e-6);
  EXPECT_EQ(labeller.reference_grid(), s);
}

TEST(Labeller, BudgetOneUsesOnlyThePreviewInterval) {
  FakeModel m({1}, straight(data_point(112), 1.2), straight(data_point(112)));
  LabelOptions o;
  o.reference_steps = 16;
  Labeller labeller(m, m, o);
  const SampleLabels l = labeller.label(fake_inputs(m.config()));
  ASSERT_EQ(m.student_calls.size(), 1u);
  EXPECT_EQ(m.student_calls[0].t, 1.0);
  EXPECT_EQ(m.student_calls[0].r, 0.0);
  EXPECT_EQ(l.student_evaluations, 1);
  EXPECT_EQ(m.teacher_calls.size(), 16u);  // the reference solver alone: no restart for K = 1
  EXPECT_NEAR(l.benefit[0], 0.5 + 0.5 * std::exp(-2.0 * 0.2 / 2.2), 2e-6);
}

TEST(Labeller, EvaluatesEachBudgetsDeploymentPathAndRestartsOncePerBudget) {
  const std::vector<int> budgets = {1, 2, 3, 4, 5, 6, 7, 8, 9, 10};
  FakeModel m(budgets, straight(data_point(112), 0.9), straight(data_point(112)));
  const int N = 50;
  Labeller labeller(m, m, {});
  const SampleLabels l = labeller.label(fake_inputs(m.config()));
  const double shift = m.config().shift;
  // The student: the preview, then for each K its intervals (t_i, t_{i+1}) for i >= 1, in order.
  // The teacher: the reference grid s_0..s_{N-1} from x_1, then for each K > 1 its t_1 and the grid points
  // below it (but 0, the end).
  std::vector<std::pair<double, double>> expected = {{1.0, 0.0}};
  const std::vector<double> grid = schedule_sigmas(N, shift);
  std::vector<double> teacher_times(grid.begin(), grid.end() - 1);
  for (int K : budgets) {
    const std::vector<double> t = schedule_sigmas(K, shift);
    for (int i = 1; i < K; ++i) expected.emplace_back(t[size_t(i)], t[size_t(i) + 1]);
    if (K == 1) continue;
    teacher_times.push_back(t[1]);
    for (double g : grid)
      if (g < t[1] - 1e-12 && g > 0) teacher_times.push_back(g);
  }
  ASSERT_EQ(m.student_calls.size(), expected.size());
  for (size_t i = 0; i < expected.size(); ++i) {
    EXPECT_EQ(m.student_calls[i].t, expected[i].first) << i;
    EXPECT_EQ(m.student_calls[i].r, expected[i].second) << i;
  }
  EXPECT_EQ(l.student_evaluations, 46);  // 1 + sum (K - 1)
  ASSERT_EQ(m.teacher_calls.size(), teacher_times.size());
  for (size_t i = 0; i < teacher_times.size(); ++i) EXPECT_EQ(m.teacher_calls[i].t, teacher_times[i]) << i;
  EXPECT_EQ(int64_t(m.teacher_calls.size()), l.teacher_evaluations);
  for (double s : l.benefit) {
    EXPECT_GE(s, 0.0);
    EXPECT_LE(s, 1.0);
  }
}

TEST(Labeller, RefusesAModelWithoutABudgetsIntervalAndTooFewSteps) {
  FakeModel m({1, 4}, straight(data_point(112)), straight(data_point(112)));
  const std::vector<double> t = schedule_sigmas(4, m.config().shift);
  m.missing_t = t[2], m.missing_r = t[3];
  EXPECT_TRUE(throws_with([&] { Labeller(m, m, {}); }, {"budget 4", "not compiled", "--budgets"}));
  m.missing_t = -1;
  LabelOptions o;
  o.reference_steps = 1;
  EXPECT_TRUE(throws_with([&] { Labeller(m, m, o); }, {"--reference-steps", "at least 2", "1"}));
}

// ---- on a real tiny export ----

class LabelsOnTiny : public ::testing::Test {
 protected:
  void SetUp() override {  // once, for every test (in SetUp, so that a failure fails a test)
    if (dir_) return;
    dir_ = new testing::TempDir();
    synthesize_export(*dir_ / "export", SynthOptions{.preset = "tiny"});
    ConvertOptions keep;
    keep.keep_lora = true;
    convert_export(*dir_ / "export", *dir_ / "keep.wamb", keep);
    convert_export(*dir_ / "export", *dir_ / "fused.wamb", {});
  }
  static testing::TempDir* dir_;
};
testing::TempDir* LabelsOnTiny::dir_ = nullptr;

TEST_F(LabelsOnTiny, FeaturesAreTheSchedulerGraphsOwnBitForBit) {
  const Export ex = load_export(*dir_ / "export");
  LabelModel model = reference_label_model(ex);
  LabelOptions o;
  o.reference_steps = 4;
  Labeller labeller(*model.student, *model.teacher, o);
  TensorMap generated;
  const CallInputs in = complete_inputs(ex.config, {}, 3, generated);
  Tensor mask = in.text_mask.clone();
  mask.mutable_data_as<uint8_t>()[0] = 0;  // a masked token, so the instruction's mean is over the valid ones
  CallInputs masked = in;
  masked.text_mask = mask;
  const SampleLabels l = labeller.label(masked);

  // The scheduler graph itself, its feature values made outputs, on the preview's hidden and velocity.
  ReferenceRunner student(ex);
  std::vector<float> hidden;
  const std::vector<float> u = student.velocity(student.prologue(masked), masked.noise.to_f32(), 1.0, 0.0, &hidden);
  Graph g = ex.student_graphs().scheduler;
  const auto groups = fastwam_feature_groups(ex.config);
  for (const auto& [group, dim] : groups) g.add_output("probe." + group, g.find(group == "state" ? "state" : "features." + group));
  const ModelConfig& c = ex.config;
  const TensorMap out = run_reference(g, ex.scheduler_weights,
                                      {{"action_hidden", Tensor::from_f32({c.action.horizon, c.action.hidden_dim}, hidden)},
                                       {"action_velocity", Tensor::from_f32({c.action.horizon, c.action.action_dim}, u)},
                                       {"state", Tensor::from_f32({c.proprio_dim}, normalize_state(masked.state.to_f32(), ex.stats.state_mean, ex.stats.state_std))},
                                       {"text", masked.text},
                                       {"text_mask", mask}});
  ASSERT_EQ(l.features.size(), groups.size());
  for (size_t i = 0; i < groups.size(); ++i) EXPECT_EQ(l.features[i], out.at("probe." + groups[i].first).to_f32()) << groups[i].first;
}

TEST_F(LabelsOnTiny, EngineEqualsTheReferenceExecutor) {
  const Export ex = load_export(*dir_ / "export");
  LabelModel reference = reference_label_model(ex);
  LabelModel engine = engine_label_model(EngineModel::load(*dir_ / "keep.wamb", {}));
  LabelOptions o;
  o.reference_steps = 10;
  Labeller on_reference(*reference.student, *reference.teacher, o), on_engine(*engine.student, *engine.teacher, o);
  TensorMap generated;
  const CallInputs in = complete_inputs(ex.config, {}, 5, generated);
  const SampleLabels a = on_engine.label(in), b = on_reference.label(in);
  auto floats = [](const std::vector<double>& v) { return std::vector<float>(v.begin(), v.end()); };
  EXPECT_TRUE(testing::all_close(floats(a.benefit), floats(b.benefit), testing::kAtol, testing::kRtol));
  EXPECT_TRUE(testing::all_close(floats(a.kappa_dir), floats(b.kappa_dir), testing::kAtol, testing::kRtol));
  EXPECT_TRUE(testing::all_close(floats(a.kappa_rel), floats(b.kappa_rel), testing::kAtol, testing::kRtol));
  for (size_t i = 0; i < a.features.size(); ++i) EXPECT_TRUE(testing::all_close(a.features[i], b.features[i], testing::kAtol, testing::kRtol)) << i;
  EXPECT_EQ(a.student_evaluations, b.student_evaluations);
  EXPECT_EQ(a.teacher_evaluations, b.teacher_evaluations);
}

TEST_F(LabelsOnTiny, ABundleWithoutTeacherPlansNamesKeepLora) {
  EXPECT_TRUE(throws_with([&] { engine_label_model(EngineModel::load(*dir_ / "fused.wamb", {})); }, {"has no teacher", "--keep-lora"}));
}

}  // namespace
}  // namespace wam
