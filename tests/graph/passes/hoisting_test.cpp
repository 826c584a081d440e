#include "graph/passes/hoisting.h"

#include "tests/graph/passes/pass_test_util.h"

namespace wam {
namespace {

using testing::all_close;
using testing::count_ops;

TEST(Hoisting, MovesEveryLayersCrossAttentionKvIntoThePrologue) {
  testing::PassFixture f;
  ModelGraphs graphs = f.model->student_graphs();
  const Graph original_step = graphs.step;
  const TensorMap expected = run_reference(original_step, f.weights, f.step_inputs(original_step, 0.75, 0.25));
  const int step_linears = count_ops(graphs.step, Op::Linear);
  run_hoisting(graphs.prologue, graphs.step, f.ctx);

  const int64_t layers = f.model->config.action.num_layers;
  // Per layer: k, v projections with their LoRA side paths (2 x 5 nodes) and norm_k.
  EXPECT_EQ(f.ctx.report["hoisted.nodes"], layers * 11);
  EXPECT_EQ(count_ops(graphs.step, Op::Linear), step_linears - int(layers) * 2 * 3);
  EXPECT_EQ(graphs.step.find("action_context"), -1) << "the embedded context is no longer a step input";
  for (int64_t n = 0; n < layers; ++n) {
    const std::string p = "mixtures.action.blocks." + std::to_string(n) + ".cross_attn.";
    EXPECT_GE(graphs.prologue.find(p + "k:lora_add"), 0);
    EXPECT_EQ(graphs.step.value(graphs.step.find(p + "norm_k:out")).role, Role::Input);
  }
  // The prologue outputs exactly what the step reads from it; the video head is gone.
  for (const auto& [name, id] : graphs.prologue.outputs()) EXPECT_GE(graphs.step.find(name), 0) << name;
  EXPECT_EQ(graphs.prologue.find("video_head"), -1);

  // Numerically the same velocity.
  TensorMap pro_in = {{"text", f.inputs.text}, {"context_mask", f.prologue.at("context_mask")},
                      {"state", Tensor::zeros(DType::F32, {f.model->config.proprio_dim})}, {"obs_latent", f.inputs.obs_latent}};
  // The fixture's prologue used the normalized state: use the same.
  pro_in["state"] = Tensor::from_f32({f.model->config.proprio_dim},
                                     normalize_state(f.inputs.state.to_f32(), f.model->stats.state_mean, f.model->stats.state_std));
  TensorMap step_in = run_reference(graphs.prologue, f.weights, pro_in);
  step_in["x"] = f.inputs.noise;
  step_in["t"] = Tensor::from_f32({1}, {0.75f});
  step_in["r"] = Tensor::from_f32({1}, {0.25f});
  step_in["context_mask"] = f.prologue.at("context_mask");
  const TensorMap got = run_reference(graphs.step, f.weights, step_in);
  EXPECT_TRUE(all_close(got.at("velocity"), expected.at("velocity"), testing::kAtol, testing::kRtol));
}

// Nothing reads a prologue output only: a step without call-invariant work stays as it is.
TEST(Hoisting, LeavesAStepWithNothingInvariantAlone) {
  Graph prologue("prologue"), step("step");
  const ValueId c = prologue.add_input("c", DType::F32, {2});
  prologue.add_output("c_out", prologue.add_node(Op::Affine, "c2", {c}, Attrs().set("alpha", 2.0).set("beta", 0.0)));
  const ValueId x = step.add_input("x", DType::F32, {2});
  const ValueId cin = step.add_input("c_out", DType::F32, {2});
  step.add_output("y", step.add_node(Op::Add, "y", {x, cin}));  // reads x: dynamic
  PassContext ctx;
  run_hoisting(prologue, step, ctx);
  EXPECT_EQ(ctx.report["hoisted.nodes"], 0);
  EXPECT_EQ(step.nodes().size(), 1u);
  EXPECT_EQ(prologue.outputs().size(), 1u);
}

}  // namespace
}  // namespace wam
