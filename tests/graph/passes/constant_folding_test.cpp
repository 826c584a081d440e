#include "graph/passes/constant_folding.h"

#include "base/error.h"
#include "graph/passes/dead_code.h"
#include "tests/graph/passes/pass_test_util.h"

namespace wam {
namespace {

using testing::all_close;
using testing::count_ops;

// Binding (t, r) folds the time and interval embeddings and every block's modulation into constants; the
// folded step computes the same velocity as the unfolded one at that interval.
TEST(ConstantFolding, FoldsEverythingThatDependsOnlyOnTheInterval) {
  testing::PassFixture f;
  for (auto [t, r] : {std::pair{1.0, 0.0}, {0.75, 0.25}, {0.5, 0.5}}) {
    Graph step = f.model->student_graphs().step;
    const TensorMap expected = run_reference(step, f.weights, f.step_inputs(step, t, r));
    run_constant_folding(step, f.ctx, {{"t", Tensor::from_f32({1}, {float(t)})}, {"r", Tensor::from_f32({1}, {float(r)})}});
    run_dead_code_elimination(step, f.ctx);
    EXPECT_EQ(step.find("t"), -1);
    EXPECT_EQ(step.find("r"), -1);
    EXPECT_EQ(count_ops(step, Op::Sinusoid), 0);
    EXPECT_EQ(count_ops(step, Op::SiLU), 0);  // only the time MLPs had SiLU
    for (ValueId id : step.weights()) {
      const std::string& name = step.value(id).name;
      EXPECT_EQ(name.find("time_embedding"), std::string::npos) << name;
      EXPECT_EQ(name.find("interval_embedding"), std::string::npos) << name;
      EXPECT_EQ(name.find("modulation"), std::string::npos) << name;
    }
    TensorMap in = f.step_inputs(step, t, r);
    in.erase("t"), in.erase("r");
    const TensorMap got = run_reference(step, f.weights, in);
    EXPECT_TRUE(all_close(got.at("velocity"), expected.at("velocity"), testing::kAtol, testing::kRtol)) << t << " " << r;
    EXPECT_TRUE(all_close(got.at("hidden"), expected.at("hidden"), testing::kAtol, testing::kRtol));
  }
}

TEST(ConstantFolding, LeavesWeightOnlyAndDynamicNodesAlone) {
  Graph g("near-miss");
  TensorMap weights = {{"w", Tensor::from_f32({2}, {1, 2})}};
  const ValueId x = g.add_input("x", DType::F32, {2});
  const ValueId w = g.add_weight("w", {2});
  const ValueId c = g.add_constant("c", Tensor::from_f32({2}, {3, 4}));
  const ValueId weight_only = g.add_node(Op::Affine, "weight_only", {w}, Attrs().set("alpha", 2.0).set("beta", 0.0));
  const ValueId folded = g.add_node(Op::Add, "folded", {w, c});
  const ValueId dynamic = g.add_node(Op::Mul, "dynamic", {x, folded});
  g.add_output("a", weight_only);
  g.add_output("b", dynamic);
  PassContext ctx;
  ctx.weights = &weights;
  ctx.evaluate = [](const Graph& gr, const TensorMap& wt, const TensorMap& in) { return run_reference(gr, wt, in); };
  run_constant_folding(g, ctx);
  EXPECT_EQ(ctx.report["folding.nodes"], 1);
  EXPECT_EQ(g.value(g.find("folded")).role, Role::Constant);
  EXPECT_EQ(g.value(g.find("folded")).data.to_f32(), (std::vector<float>{4, 6}));
  EXPECT_EQ(g.value(g.find("weight_only")).role, Role::Activation);
  EXPECT_EQ(g.value(g.find("dynamic")).role, Role::Activation);
}

TEST(ConstantFolding, RejectsBindingANonInput) {
  testing::PassFixture f;
  Graph step = f.model->student_graphs().step;
  EXPECT_THROW(run_constant_folding(step, f.ctx, {{"velocity", Tensor::from_f32({1}, {0})}}), Error);
  EXPECT_THROW(run_constant_folding(step, f.ctx, {{"t", Tensor::from_f32({2}, {0, 0})}}), Error);
}

TEST(DeadCode, KeepOutputsDropsTheVideoHead) {
  testing::PassFixture f;
  Graph prologue = f.model->student_graphs().prologue;
  std::vector<std::string> kept;
  for (const auto& [name, id] : prologue.outputs())
    if (name != "video_head") kept.push_back(name);
  const TensorMap before = run_reference(prologue, f.weights, {{"text", f.inputs.text}, {"context_mask", f.prologue.at("context_mask")},
                                                               {"state", Tensor::zeros(DType::F32, {f.model->config.proprio_dim})},
                                                               {"obs_latent", f.inputs.obs_latent}});
  keep_outputs(prologue, kept, f.ctx);
  EXPECT_GT(f.ctx.report["dce.nodes"], 0);
  for (ValueId id : prologue.weights()) EXPECT_EQ(prologue.value(id).name.find("mixtures.video.head"), std::string::npos);
  const TensorMap after = run_reference(prologue, f.weights, {{"text", f.inputs.text}, {"context_mask", f.prologue.at("context_mask")},
                                                              {"state", Tensor::zeros(DType::F32, {f.model->config.proprio_dim})},
                                                              {"obs_latent", f.inputs.obs_latent}});
  EXPECT_EQ(after.count("video_head"), 0u);
  for (const std::string& name : kept) EXPECT_TRUE(all_close(after.at(name), before.at(name), 0, 0)) << name;
}

TEST(DeadCode, CseMergesIdenticalNodesAndConstants) {
  Graph g("cse");
  const ValueId x = g.add_input("x", DType::F32, {2});
  const ValueId c1 = g.add_constant("c1", Tensor::from_f32({2}, {1, 2}));
  const ValueId c2 = g.add_constant("c2", Tensor::from_f32({2}, {1, 2}));
  const ValueId a = g.add_node(Op::Add, "a", {x, c1});
  const ValueId b = g.add_node(Op::Add, "b", {x, c2});
  const ValueId near = g.add_node(Op::Sub, "near", {x, c1});  // another op: kept
  g.add_output("y", g.add_node(Op::Mul, "y", {a, b}));
  g.add_output("z", near);
  PassContext ctx;
  run_cse(g, ctx);
  EXPECT_EQ(ctx.report["cse.merged"], 2);
  EXPECT_EQ(count_ops(g, Op::Add), 1);
  EXPECT_EQ(count_ops(g, Op::Sub), 1);
  const TensorMap out = run_reference(g, {}, {{"x", Tensor::from_f32({2}, {3, 4})}});
  EXPECT_EQ(out.at("y").to_f32(), (std::vector<float>{16, 36}));
}

}  // namespace
}  // namespace wam
