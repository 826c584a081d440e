#include "graph/pipeline.h"

#include "tests/graph/passes/pass_test_util.h"

namespace wam {
namespace {

using testing::all_close;

class PipelineTest : public ::testing::TestWithParam<std::string> {};

// The compiled prologue and the compiled step at every interval of every budget equal the uncompiled
// graphs on the reference executor.
TEST_P(PipelineTest, CompiledStepMatchesTheReferenceAtEveryInterval) {
  testing::PassFixture f(GetParam());
  const ModelConfig& c = f.model->config;
  const CompiledModel m = compile_model(c, f.model->student_graphs(), f.model->all_weights(), {}, f.ctx.evaluate);
  ASSERT_EQ(m.intervals.size(), m.steps.size());
  // Budgets 1..10 with shift 5: the preview plus every K's K intervals (K = 2..10); none repeats.
  EXPECT_EQ(m.intervals.size(), 1u + 54u);
  EXPECT_EQ(m.report.at("lora.applied"), f.model->lora_expected);
  const TensorMap weights = m.resolve_weights();

  TensorMap pro_in = {{"text", f.inputs.text}, {"context_mask", f.prologue.at("context_mask")}, {"obs_latent", f.inputs.obs_latent},
                      {"state", Tensor::from_f32({c.proprio_dim}, normalize_state(f.inputs.state.to_f32(), f.model->stats.state_mean, f.model->stats.state_std))}};
  // The instruction's graph first, its outputs the prologue's inputs (as a session runs them).
  ASSERT_FALSE(m.instruction.nodes().empty());
  for (const auto& [name, t] : run_reference(m.instruction, weights, pro_in)) pro_in[name] = t;
  const TensorMap context = run_reference(m.prologue, weights, pro_in);
  const ReferenceRunner reference(*f.model);
  for (size_t i = 0; i < m.intervals.size(); ++i) {
    const Interval& iv = m.intervals[i];
    TensorMap in = context;
    in["x"] = f.inputs.noise;
    in["context_mask"] = f.prologue.at("context_mask");
    const TensorMap got = run_reference(m.steps[i], weights, in);
    std::vector<float> hidden;
    const std::vector<float> expected = reference.velocity(f.prologue, f.inputs.noise.to_f32(), iv.t, iv.r, &hidden);
    EXPECT_TRUE(all_close(got.at("velocity").to_f32(), expected, testing::kAtol, testing::kRtol)) << iv.label;
    EXPECT_TRUE(all_close(got.at("hidden").to_f32(), hidden, testing::kAtol, testing::kRtol)) << iv.label;
  }
  for (const Graph& s : m.steps) {
    EXPECT_TRUE(same_structure(s, m.steps.front()));
    EXPECT_EQ(s.find("t"), -1);
  }
}

TEST_P(PipelineTest, KeepLoraLeavesTheSidePaths) {
  testing::PassFixture f(GetParam());
  const CompiledModel m = compile_model(f.model->config, f.model->student_graphs(), f.model->all_weights(), {true, {1, 2}}, f.ctx.evaluate);
  EXPECT_EQ(m.report.count("lora.applied"), 0u);
  EXPECT_EQ(m.intervals.size(), 3u);  // preview, K2.i0, K2.i1
  bool side_path = false;
  for (ValueId id : m.steps.front().weights()) side_path = side_path || m.steps.front().value(id).name.find(".lora_A") != std::string::npos;
  EXPECT_TRUE(side_path);
}

TEST(StepIntervals, AreThePreviewAndEachBudgetsIntervals) {
  ModelConfig c;
  c.shift = 1.0;
  const std::vector<Interval> v = step_intervals(c, {1, 2, 4});
  // K = 1 is the preview; K = 2 adds (1, 0.5), (0.5, 0); K = 4 adds (1, 0.75), (0.75, 0.5), (0.5, 0.25) and
  // (0.25, 0): (1, sigma_1) is the gate baseline's first step, the rest follow a recycled preview.
  ASSERT_EQ(v.size(), 1u + 2u + 4u);
  EXPECT_EQ(v[0].label, "preview");
  EXPECT_DOUBLE_EQ(v[1].t, 1.0);
  EXPECT_DOUBLE_EQ(v[1].r, 0.5);
  EXPECT_DOUBLE_EQ(v[2].t, 0.5);
  EXPECT_DOUBLE_EQ(v[2].r, 0.0);
  EXPECT_EQ(v[3].label, "K4.i0");
}

INSTANTIATE_TEST_SUITE_P(Presets, PipelineTest, ::testing::Values("tiny", "small"));

}  // namespace
}  // namespace wam
