#include "graph/passes/instruction_split.h"

#include <cstring>

#include "graph/passes/constant_folding.h"
#include "graph/passes/dead_code.h"
#include "graph/passes/hoisting.h"
#include "graph/passes/lora_fusion.h"
#include "tests/graph/passes/pass_test_util.h"
#include "tests/kernels/kernel_test_util.h"

namespace wam {
namespace {

using testing::count_ops;

bool bitwise_equal(const Tensor& a, const Tensor& b) {
  return a.dtype() == b.dtype() && a.shape() == b.shape() && std::memcmp(a.data(), b.data(), a.nbytes()) == 0;
}

// The instruction graph, then the prologue on its outputs, compute `whole` (the unsplit prologue's outputs) bit
// for bit.
void expect_split_computes(const Graph& instruction, const Graph& prologue, const TensorMap& weights, const TensorMap& in,
                           const TensorMap& whole) {
  TensorMap rest_in = in;
  for (const auto& [name, t] : run_reference(instruction, weights, in)) rest_in[name] = t;
  const TensorMap split = run_reference(prologue, weights, rest_in);
  ASSERT_EQ(split.size(), whole.size());
  for (const auto& [name, t] : whole) EXPECT_TRUE(bitwise_equal(split.at(name), t)) << name;
}

// Inputs text [3, 4] (the instruction) and other [1, 4], and their row concatenation.
ValueId mixed_concat(Graph& g) {
  const ValueId text = g.add_input("text", DType::F32, {3, 4});
  const ValueId other = g.add_input("other", DType::F32, {1, 4});
  return g.add_node(Op::Concat, "both", {text, other}, Attrs().set("axis", 0.0));
}

// The prologue as the compiler has it when the split runs: LoRA fused, the step's call-invariant work hoisted,
// folded.
struct SplitFixture : testing::PassFixture {
  explicit SplitFixture(const std::string& task = "robotwin", bool fuse_lora = true) : PassFixture("tiny", task) {
    ModelGraphs graphs = model->student_graphs();
    instruction_inputs = graphs.instruction_inputs;
    if (fuse_lora) run_lora_fusion(graphs.prologue, ctx), run_lora_fusion(graphs.step, ctx);
    run_hoisting(graphs.prologue, graphs.step, ctx);
    run_constant_folding(graphs.prologue, ctx);
    run_dead_code_elimination(graphs.prologue, ctx);
    prologue_graph = graphs.prologue;
    pro_in = {{"text", inputs.text}, {"context_mask", prologue.at("context_mask")}, {"obs_latent", inputs.obs_latent},
              {"state", Tensor::from_f32({model->config.proprio_dim},
                                         normalize_state(inputs.state.to_f32(), model->stats.state_mean, model->stats.state_std))}};
  }
  std::vector<std::string> instruction_inputs;
  Graph prologue_graph;
  TensorMap pro_in;
};

TEST(InstructionSplit, MovesTheTextPathOutOfThePrologueExactly) {
  for (const char* task : {"robotwin", "libero"}) {
    SCOPED_TRACE(task);
    SplitFixture f(task);
    const TensorMap weights = f.ctx.resolve_weights(f.prologue_graph);
    const TensorMap whole = run_reference(f.prologue_graph, weights, f.pro_in);
    Graph prologue = f.prologue_graph;
    const Graph instruction = run_instruction_split(prologue, f.instruction_inputs, f.ctx);

    // The instruction graph reads the text alone; the prologue no longer reads it.
    ASSERT_EQ(instruction.inputs().size(), 1u);
    EXPECT_EQ(instruction.value(instruction.inputs()[0]).name, "text");
    EXPECT_EQ(prologue.find("text"), -1);
    // Both experts' text MLPs and, per layer, the cross-attention K and V of the text rows (video: in the
    // prologue's own attention, but for the last layer, whose output nothing reads; action: hoisted from the
    // step) are in it.
    const ModelConfig& c = f.model->config;
    const int64_t layers = c.video.num_layers - 1 + c.action.num_layers;
    EXPECT_EQ(count_ops(instruction, Op::RMSNorm), layers);  // norm_k of the text rows
    EXPECT_EQ(count_ops(instruction, Op::Linear), 2 * 2 + 2 * layers) << "text MLPs (2 x 2) and K, V per layer";
    EXPECT_EQ(f.ctx.report["instruction.outputs"], int64_t(instruction.outputs().size()));
    EXPECT_GT(f.ctx.report["instruction.distributed"], 0);
    for (const auto& [name, id] : instruction.outputs()) EXPECT_EQ(prologue.value(prologue.find(name)).role, Role::Input) << name;

    // The two graphs compute what the whole prologue did, bit for bit: every row of a row-local op is
    // computed as before, and concatenation copies.
    expect_split_computes(instruction, prologue, weights, f.pro_in, whole);
  }
}

// Under --keep-lora each adapted projection is W x + s B (A x): the Add of two concatenations splits piece by
// piece, and the text path still leaves the prologue, exactly.
TEST(InstructionSplit, SplitsLoraSidePathsKeptBesideTheirProjections) {
  SplitFixture f("robotwin", /*fuse_lora=*/false);
  const TensorMap weights = f.ctx.resolve_weights(f.prologue_graph);
  const TensorMap whole = run_reference(f.prologue_graph, weights, f.pro_in);
  Graph prologue = f.prologue_graph;
  const Graph instruction = run_instruction_split(prologue, f.instruction_inputs, f.ctx);
  EXPECT_EQ(prologue.find("text"), -1);
  bool side_path = false;
  for (ValueId id : instruction.weights()) side_path = side_path || instruction.value(id).name.find(".lora_A") != std::string::npos;
  EXPECT_TRUE(side_path);
  expect_split_computes(instruction, prologue, weights, f.pro_in, whole);
}

// [instruction rows ; other rows] -> Linear -> GeluTanh -> + bias row -> out: the ops move inside the concat,
// and the instruction graph computes their instruction rows.
TEST(InstructionSplit, DistributesRowLocalOpsOverAMixedConcat) {
  Graph g("prologue");
  const ValueId both = mixed_concat(g);
  const ValueId other = g.find("other");
  const ValueId lin = g.add_node(Op::Linear, "lin", {both, g.add_weight("w", {5, 4}), g.add_weight("b", {5})});
  const ValueId act = g.add_node(Op::GeluTanh, "act", {lin});
  const ValueId shifted = g.add_node(Op::Add, "shifted", {act, g.add_weight("row", {5})});
  g.add_output("out", shifted);
  // A concat of two non-instruction pieces is left alone.
  const ValueId others = g.add_node(Op::Concat, "others", {other, other}, Attrs().set("axis", 0.0));
  g.add_output("others_out", g.add_node(Op::SiLU, "others_act", {others}));

  TensorMap weights = {{"w", Tensor::from_f32({5, 4}, testing::random_floats(20, 1))},
                       {"b", Tensor::from_f32({5}, testing::random_floats(5, 2))},
                       {"row", Tensor::from_f32({5}, testing::random_floats(5, 3))}};
  const TensorMap in = {{"text", Tensor::from_f32({3, 4}, testing::random_floats(12, 4))},
                        {"other", Tensor::from_f32({1, 4}, testing::random_floats(4, 5))}};
  PassContext ctx;
  ctx.weights = &weights;
  const TensorMap whole = run_reference(g, weights, in);
  Graph prologue = g;
  const Graph instruction = run_instruction_split(prologue, {"text"}, ctx);
  EXPECT_EQ(ctx.report["instruction.distributed"], 3);  // lin, act, shifted; not others_act
  EXPECT_EQ(count_ops(instruction, Op::Linear), 1);
  EXPECT_EQ(count_ops(instruction, Op::GeluTanh), 1);
  EXPECT_EQ(count_ops(instruction, Op::Add), 1);
  EXPECT_EQ(count_ops(prologue, Op::Concat), 2) << "the output's concat, and the untouched one";
  ASSERT_EQ(instruction.outputs().size(), 1u);

  expect_split_computes(instruction, prologue, weights, in, whole);
}

// An op that mixes rows (here a reduction over them) keeps the concat: nothing of it depends on the
// instruction alone, and nothing moves.
TEST(InstructionSplit, LeavesWhatMixesRowsInThePrologue) {
  Graph g("prologue");
  const ValueId both = mixed_concat(g);
  g.add_output("mean", g.add_node(Op::ReduceMean, "mean", {both}, Attrs().set("axis", 0.0)));
  PassContext ctx;
  TensorMap weights;
  ctx.weights = &weights;
  Graph prologue = g;
  const Graph instruction = run_instruction_split(prologue, {"text"}, ctx);
  EXPECT_TRUE(instruction.nodes().empty());
  EXPECT_EQ(prologue.nodes().size(), g.nodes().size());
  EXPECT_GE(prologue.find("text"), 0);
}

// No instruction inputs (or none the prologue reads): nothing to split.
TEST(InstructionSplit, WithoutInstructionInputsReturnsAnEmptyGraph) {
  SplitFixture f;
  Graph prologue = f.prologue_graph;
  EXPECT_TRUE(run_instruction_split(prologue, {}, f.ctx).nodes().empty());
  EXPECT_TRUE(run_instruction_split(prologue, {"not_an_input"}, f.ctx).nodes().empty());
  EXPECT_EQ(prologue.nodes().size(), f.prologue_graph.nodes().size());
}

}  // namespace
}  // namespace wam
