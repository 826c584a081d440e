#include "graph/passes/lora_fusion.h"

#include "graph/builders/blocks.h"
#include "tests/graph/passes/pass_test_util.h"

namespace wam {
namespace {

using testing::all_close;
using testing::count_ops;

TEST(LoraFusion, FusesEverySidePathOfTheStepAndKeepsItsOutputs) {
  testing::PassFixture f;
  Graph step = f.model->student_graphs().step;
  const TensorMap before = run_reference(step, f.weights, f.step_inputs(step, 0.75, 0.25));
  const int linears = count_ops(step, Op::Linear);
  run_lora_fusion(step, f.ctx);
  // tiny: 2 layers x 10 block projections + 3 time projections adapted in the step.
  EXPECT_EQ(f.ctx.report["lora.applied"], 23);
  EXPECT_EQ(count_ops(step, Op::Linear), linears - 2 * 23);
  // What remains: the interval gate's two scalings and each block's two (1 + scale).
  EXPECT_EQ(count_ops(step, Op::Affine), 2 + 2 * 2);
  for (ValueId id : step.weights()) EXPECT_EQ(step.value(id).name.find(".lora_"), std::string::npos) << step.value(id).name;
  const TensorMap after = run_reference(step, f.ctx.resolve_weights(step), f.step_inputs(step, 0.75, 0.25));
  for (const char* out : {"velocity", "hidden"})
    EXPECT_TRUE(all_close(after.at(out), before.at(out), testing::kAtol, testing::kRtol)) << out;
}

TEST(LoraFusion, FusedWeightIsBasePlusScaledProductInDouble) {
  const Tensor w = Tensor::from_f32({2, 3}, {1, 2, 3, 4, 5, 6});
  const Tensor a = Tensor::from_f32({1, 3}, {1, 0, -1});
  const Tensor b = Tensor::from_f32({2, 1}, {2, 3});
  const std::vector<float> fused = fuse_lora_weight(w, a, b, 0.5).to_f32();
  EXPECT_EQ(fused, (std::vector<float>{2, 2, 2, 5.5f, 5, 4.5f}));
}

// A side path that reads another x than the base projection is not LoRA: left alone.
TEST(LoraFusion, LeavesANearMissAlone) {
  Graph g("near-miss");
  TensorMap weights = {{"p.weight", Tensor::from_f32({2, 2}, {1, 0, 0, 1})}, {"p.bias", Tensor::from_f32({2}, {0, 0})},
                       {"d.weight", Tensor::from_f32({1, 2}, {1, 1})}, {"u.weight", Tensor::from_f32({2, 1}, {1, 1})}};
  const ValueId x = g.add_input("x", DType::F32, {1, 2});
  const ValueId other = g.add_input("other", DType::F32, {1, 2});
  const ValueId base = g.add_node(Op::Linear, "p:out", {x, g.add_weight("p.weight", {2, 2}), g.add_weight("p.bias", {2})});
  const ValueId down = g.add_node(Op::Linear, "d:out", {other, g.add_weight("d.weight", {1, 2})});
  const ValueId up = g.add_node(Op::Linear, "u:out", {down, g.add_weight("u.weight", {2, 1})});
  const ValueId scaled = g.add_node(Op::Affine, "s", {up}, Attrs().set("alpha", 0.5).set("beta", 0.0));
  g.add_output("y", g.add_node(Op::Add, "y", {base, scaled}));
  PassContext ctx;
  ctx.weights = &weights;
  run_lora_fusion(g, ctx);
  EXPECT_EQ(ctx.report["lora.applied"], 0);
  EXPECT_EQ(count_ops(g, Op::Linear), 3);
}

TEST(LoraFusion, FoldsABiasDelta) {
  Graph g("bias-delta");
  const LoraMap lora = {{"p", LoraSpec{1, 0.5, true}}};
  Builder b(g, lora);
  const ValueId x = g.add_input("x", DType::F32, {3, 2});
  g.add_output("y", b.linear("p", x, 2));
  TensorMap weights = {{"p.weight", Tensor::from_f32({2, 2}, {1, 2, 3, 4})}, {"p.bias", Tensor::from_f32({2}, {0.5f, -1})},
                       {lora_down_name("p"), Tensor::from_f32({1, 2}, {1, -1})},
                       {lora_up_name("p"), Tensor::from_f32({2, 1}, {2, 1})},
                       {lora_bias_name("p"), Tensor::from_f32({2}, {4, 8})}};
  const TensorMap in = {{"x", Tensor::from_f32({3, 2}, {1, 2, 3, 4, -1, 0.5f})}};
  const TensorMap before = run_reference(g, weights, in);
  PassContext ctx;
  ctx.weights = &weights;
  run_lora_fusion(g, ctx);
  EXPECT_EQ(ctx.report["lora.applied"], 1);
  EXPECT_EQ(count_ops(g, Op::Linear), 1);
  EXPECT_EQ(ctx.weight("p.bias:lora_fused").to_f32(), (std::vector<float>{2.5f, 3}));
  EXPECT_TRUE(all_close(run_reference(g, ctx.resolve_weights(g), in).at("y"), before.at("y"), 1e-6, 1e-6));
}

}  // namespace
}  // namespace wam
