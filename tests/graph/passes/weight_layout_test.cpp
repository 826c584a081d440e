#include "graph/passes/weight_layout.h"

#include "tests/graph/passes/pass_test_util.h"
#include "tests/kernels/kernel_test_util.h"

namespace wam {
namespace {

using testing::all_close;
using testing::count_ops;

PassContext context(const TensorMap& weights) {
  PassContext ctx;
  ctx.weights = &weights;
  ctx.evaluate = [](const Graph& g, const TensorMap& w, const TensorMap& in) { return run_reference(g, w, in); };
  return ctx;
}

// Motus's einsum q/k/v weight [3, N, C, d] read as the Linear weight [N d, C] of projection `index`.
ValueId einsum_linear(Graph& g, ValueId x, ValueId qkv, int index, const std::string& name) {
  const Shape s = g.value(qkv).shape;
  ValueId w = g.add_node(Op::Slice, name + ":slice", {qkv}, Attrs().set("axis", 0).set("start", double(index)).set("length", 1));
  w = g.add_node(Op::Reshape, name + ":heads", {w}, Attrs().set("shape", Shape{s[1], s[2], s[3]}));
  w = g.add_node(Op::Transpose, name + ":transposed", {w}, Attrs().set("perm", Shape{0, 2, 1}));
  w = g.add_node(Op::Reshape, name, {w}, Attrs().set("shape", Shape{s[1] * s[3], s[2]}));
  return g.add_node(Op::Linear, name + ":out", {x, w});
}

// The chain of layout nodes on a weight becomes one derived weight per projection: the graph keeps only the Linears,
// which now read weights, and computes what it computed.
TEST(WeightLayout, AChainOnAWeightBecomesADerivedWeight) {
  Graph g("einsum");
  const ValueId x = g.add_input("x", DType::F32, {5, 6});
  const ValueId qkv = g.add_weight("qkv", {3, 2, 6, 4});
  for (int i = 0; i < 3; ++i) g.add_output(std::string(1, "qkv"[i]), einsum_linear(g, x, qkv, i, std::string("w") + "qkv"[i]));
  const TensorMap weights = {{"qkv", Tensor::from_f32({3, 2, 6, 4}, testing::random_floats(3 * 2 * 6 * 4, 7))}};
  const TensorMap in = {{"x", Tensor::from_f32({5, 6}, testing::random_floats(30, 8))}};
  const TensorMap before = run_reference(g, weights, in);
  PassContext ctx = context(weights);
  run_weight_layout(g, ctx);
  EXPECT_EQ(ctx.report["layout.weights"], 3);
  EXPECT_EQ(count_ops(g, Op::Slice) + count_ops(g, Op::Reshape) + count_ops(g, Op::Transpose), 0);
  EXPECT_EQ(count_ops(g, Op::Linear), 3);
  for (const char* w : {"wq", "wk", "wv"}) {
    ASSERT_GE(g.find(w), 0) << w;
    EXPECT_EQ(g.value(g.find(w)).role, Role::Weight);
    EXPECT_EQ(g.value(g.find(w)).shape, (Shape{8, 6}));
  }
  const TensorMap after = run_reference(g, ctx.resolve_weights(g), in);
  for (const auto& [name, t] : before) EXPECT_EQ(after.at(name).to_f32(), t.to_f32()) << name;
  // W[n d + e, c] = qkv[1, n, c, e], element by element.
  const std::vector<float> wk = ctx.weight("wk").to_f32(), src = weights.at("qkv").to_f32();
  for (int n = 0; n < 2; ++n)
    for (int e = 0; e < 4; ++e)
      for (int c = 0; c < 6; ++c) EXPECT_EQ(wk[size_t((n * 4 + e) * 6 + c)], src[size_t(((1 * 2 + n) * 6 + c) * 4 + e)]);
  // Any block of rows is those rows of the whole (the bundle writer computes derived weights a block at a time).
  const Tensor rows = ctx.derived->resolve_rows("wv", weights, 3, 7);
  const std::vector<float> whole = ctx.weight("wv").to_f32(), part = rows.to_f32();
  EXPECT_EQ(part, std::vector<float>(whole.begin() + 3 * 6, whole.begin() + 7 * 6));
}

// A value of the chain that something else reads too becomes a weight as well; the chain continues from the weight.
TEST(WeightLayout, AnIntermediateReadElsewhereIsAWeightToo) {
  Graph g("shared");
  const ValueId x = g.add_input("x", DType::F32, {2, 3});
  const ValueId w = g.add_weight("w", {3, 4});
  const ValueId t = g.add_node(Op::Transpose, "wt", {w}, Attrs().set("perm", Shape{1, 0}));  // [4, 3]
  const ValueId half = g.add_node(Op::Slice, "wt_half", {t}, Attrs().set("axis", 0).set("start", 2).set("length", 2));
  g.add_output("full", g.add_node(Op::Linear, "full", {x, t}));
  g.add_output("half", g.add_node(Op::Linear, "half", {x, half}));
  const TensorMap weights = {{"w", Tensor::from_f32({3, 4}, testing::random_floats(12, 3))}};
  const TensorMap in = {{"x", Tensor::from_f32({2, 3}, testing::random_floats(6, 4))}};
  const TensorMap before = run_reference(g, weights, in);
  PassContext ctx = context(weights);
  run_weight_layout(g, ctx);
  EXPECT_EQ(ctx.report["layout.weights"], 2);
  EXPECT_EQ(g.value(g.find("wt")).role, Role::Weight);
  EXPECT_EQ(g.value(g.find("wt_half")).role, Role::Weight);
  const TensorMap after = run_reference(g, ctx.resolve_weights(g), in);
  for (const auto& [name, v] : before) EXPECT_EQ(after.at(name).to_f32(), v.to_f32()) << name;
}

// Near misses: layout nodes on an input, an activation or a constant stay; a graph without any is left as it was.
TEST(WeightLayout, LayoutOfAnythingButAWeightStays) {
  Graph g("near-miss");
  const ValueId x = g.add_input("x", DType::F32, {4, 3});
  const ValueId c = g.add_constant("c", Tensor::from_f32({3, 2}, {1, 2, 3, 4, 5, 6}));
  const ValueId a = g.add_node(Op::Affine, "a", {x}, Attrs().set("alpha", 2.0).set("beta", 0.0));
  g.add_output("x_t", g.add_node(Op::Transpose, "x_t", {x}, Attrs().set("perm", Shape{1, 0})));
  g.add_output("a_r", g.add_node(Op::Reshape, "a_r", {a}, Attrs().set("shape", Shape{12})));
  g.add_output("c_s", g.add_node(Op::Slice, "c_s", {c}, Attrs().set("axis", 0).set("start", 1).set("length", 1)));
  const size_t nodes = g.nodes().size();
  const TensorMap weights;
  PassContext ctx = context(weights);
  run_weight_layout(g, ctx);
  EXPECT_EQ(g.nodes().size(), nodes);
  EXPECT_EQ(ctx.report.count("layout.weights"), 0u);
}

}  // namespace
}  // namespace wam
