// The graph IR: shape inference of every op in ops.def, the rejections of misfitting inputs, arity checks and
// the naming rules of values and weights. Errors must name the graph and the node.
#include <gtest/gtest.h>

#include <functional>
#include <set>
#include <string>
#include <vector>

#include "base/error.h"
#include "tests/test_util.h"
#include "graph/ir.h"

namespace wam {
namespace {

using testing::throws_with;


// Shape inference in more detail, per op family.
class ShapeInference : public ::testing::Test {
 protected:
  Graph g{"g"};
  ValueId in(const std::string& name, Shape shape, DType dtype = DType::F32) { return g.add_input(name, dtype, std::move(shape)); }
  ValueId w(const std::string& name, Shape shape) { return g.add_weight(name, std::move(shape)); }
  const Value& node(Op op, std::vector<ValueId> inputs, Attrs attrs = {}) {
    const ValueId id = g.add_node(op, cat("n", g.nodes().size()), std::move(inputs), std::move(attrs));
    const Value& v = g.value(id);
    EXPECT_EQ(v.role, Role::Activation);
    EXPECT_EQ(v.dtype, DType::F32);
    EXPECT_EQ(v.producer, static_cast<int>(g.nodes().size()) - 1);
    return v;
  }
};

TEST_F(ShapeInference, Linear) {
  EXPECT_EQ(node(Op::Linear, {in("x", {5, 7}), w("w", {3, 7}), w("b", {3})}).shape, (Shape{5, 3}));
  EXPECT_EQ(node(Op::Linear, {in("x3", {2, 5, 7}), g.find("w")}).shape, (Shape{2, 5, 3}));
  // A Conv3d weight [N, C, kf, kh, kw] flattens its trailing dims into K.
  EXPECT_EQ(node(Op::Linear, {in("p", {6, 8 * 1 * 2 * 2}), w("conv", {4, 8, 1, 2, 2})}).shape, (Shape{6, 4}));
}

TEST_F(ShapeInference, Binary) {
  EXPECT_EQ(node(Op::Add, {in("a", {2, 3}), in("b", {3})}).shape, (Shape{2, 3}));
  EXPECT_EQ(node(Op::Sub, {in("c", {2, 1}), in("d", {1, 3})}).shape, (Shape{2, 3}));
  EXPECT_EQ(node(Op::Mul, {in("e", {1, 6, 4}), in("f", {5, 1, 1, 4})}).shape, (Shape{5, 1, 6, 4}));
}

TEST_F(ShapeInference, Elementwise) {
  const ValueId x = in("x", {3, 4});
  EXPECT_EQ(node(Op::Affine, {x}, Attrs().set("alpha", 2.0).set("beta", 1.0)).shape, (Shape{3, 4}));
  EXPECT_EQ(node(Op::SiLU, {x}).shape, (Shape{3, 4}));
  EXPECT_EQ(node(Op::GeluTanh, {x}).shape, (Shape{3, 4}));
  EXPECT_EQ(node(Op::GeluErf, {x}).shape, (Shape{3, 4}));
  EXPECT_EQ(node(Op::Sigmoid, {x}).shape, (Shape{3, 4}));
}

TEST_F(ShapeInference, Norms) {
  const ValueId x = in("x", {3, 4});
  const Attrs eps = Attrs().set("eps", 1e-6);
  EXPECT_EQ(node(Op::LayerNorm, {x}, eps).shape, (Shape{3, 4}));
  EXPECT_EQ(node(Op::LayerNorm, {x, w("lw", {4}), w("lb", {4})}, eps).shape, (Shape{3, 4}));
  EXPECT_EQ(node(Op::RMSNorm, {x, w("rw", {4})}, eps).shape, (Shape{3, 4}));
}

TEST_F(ShapeInference, Attention) {
  const Attrs a = Attrs().set("heads", 2.0).set("head_dim", 3.0);
  const ValueId q = in("q", {4, 6}), k = in("k", {5, 6}), v = in("v", {5, 6});
  EXPECT_EQ(node(Op::Attention, {q, k, v}, a).shape, (Shape{4, 6}));
  EXPECT_EQ(node(Op::Attention, {q, k, v, in("m", {5}, DType::U8)}, a).shape, (Shape{4, 6}));
  EXPECT_EQ(node(Op::Attention, {q, k, v, in("m2", {4, 5}, DType::U8)}, a).shape, (Shape{4, 6}));
}

TEST_F(ShapeInference, Rope) {
  EXPECT_EQ(node(Op::Rope, {in("x", {5, 8}), in("cos", {5, 2}), in("sin", {5, 2})}, Attrs().set("heads", 2.0)).shape, (Shape{5, 8}));
}

TEST_F(ShapeInference, ConcatSliceReshape) {
  const ValueId a = in("a", {2, 3}), b = in("b", {4, 3});
  EXPECT_EQ(node(Op::Concat, {a, b, a}, Attrs().set("axis", 0)).shape, (Shape{8, 3}));
  EXPECT_EQ(node(Op::Concat, {a, in("c", {2, 5})}, Attrs().set("axis", -1)).shape, (Shape{2, 8}));
  EXPECT_EQ(node(Op::Concat, {a}, Attrs().set("axis", 1)).shape, (Shape{2, 3}));
  EXPECT_EQ(node(Op::Slice, {b}, Attrs().set("axis", 0).set("start", 1).set("length", 3)).shape, (Shape{3, 3}));
  EXPECT_EQ(node(Op::Slice, {b}, Attrs().set("axis", 1).set("start", 3).set("length", 0)).shape, (Shape{4, 0}));
  EXPECT_EQ(node(Op::Reshape, {b}, Attrs().set("shape", Shape{1, 12})).shape, (Shape{1, 12}));
}

// Masks join as streams do (the keys of streams in one attention): a Concat of U8 values is U8.
TEST_F(ShapeInference, ConcatOfMasksIsAMask) {
  const Value m = g.value(g.add_node(Op::Concat, "mask", {in("m0", {3}, DType::U8), in("m1", {2}, DType::U8)}, Attrs().set("axis", 0)));
  EXPECT_EQ(m.shape, (Shape{5}));
  EXPECT_EQ(m.dtype, DType::U8);
  EXPECT_EQ(node(Op::Concat, {in("f0", {3}), in("f1", {2})}, Attrs().set("axis", 0)).dtype, DType::F32);
}

TEST_F(ShapeInference, Sinusoid) {
  EXPECT_EQ(node(Op::Sinusoid, {in("t", {1})}, Attrs().set("dim", 16.0).set("scale", 1000.0)).shape, (Shape{16}));
}

TEST_F(ShapeInference, Patchify) {
  EXPECT_EQ(node(Op::Patchify, {in("x", {8, 1, 4, 6})}, Attrs().set("patch", Shape{1, 2, 2})).shape, (Shape{6, 32}));
  EXPECT_EQ(node(Op::Patchify, {in("y", {3, 4, 6, 6})}, Attrs().set("patch", Shape{2, 3, 1})).shape, (Shape{2 * 2 * 6, 3 * 6}));
}

TEST_F(ShapeInference, Reductions) {
  const ValueId x = in("x", {3, 4, 5});
  EXPECT_EQ(node(Op::ReduceMean, {x}, Attrs().set("axis", 1)).shape, (Shape{3, 5}));
  EXPECT_EQ(node(Op::ReduceRms, {x}, Attrs().set("axis", -1)).shape, (Shape{3, 4}));
  EXPECT_EQ(node(Op::MaskedMean, {in("t", {6, 4}), in("m", {6}, DType::U8)}).shape, (Shape{4}));
}

// One minimal case per op of ops.def. The switch has no default, so -Wswitch (-Werror) makes a new op in
// ops.def fail to compile until it has a case here.
TEST(ShapeInferenceTable, EveryOpOfOpsDefHasACase) {
  for (int i = 0; i < kOpCount; ++i) {
    const Op op = static_cast<Op>(i);
    Graph g("table");
    auto x = [&](Shape s, DType d = DType::F32) { return g.add_input(cat("in", g.values().size()), d, std::move(s)); };
    std::vector<ValueId> inputs;
    Attrs attrs;
    Shape expected;
    switch (op) {
      case Op::Linear: inputs = {x({2, 3}), x({4, 3}), x({4})}, expected = {2, 4}; break;
      case Op::Add:
      case Op::Sub:
      case Op::Mul: inputs = {x({2, 1}), x({3})}, expected = {2, 3}; break;
      case Op::Affine: inputs = {x({2})}, attrs.set("alpha", 1.0).set("beta", 0.0), expected = {2}; break;
      case Op::LayerNorm: inputs = {x({2, 3})}, attrs.set("eps", 1e-5), expected = {2, 3}; break;
      case Op::RMSNorm: inputs = {x({2, 3}), x({3})}, attrs.set("eps", 1e-5), expected = {2, 3}; break;
      case Op::SiLU:
      case Op::GeluTanh:
      case Op::GeluErf:
      case Op::Sigmoid: inputs = {x({2, 3})}, expected = {2, 3}; break;
      case Op::Attention:
        inputs = {x({2, 4}), x({3, 4}), x({3, 4}), x({3}, DType::U8)}, attrs.set("heads", 2.0).set("head_dim", 2.0), expected = {2, 4};
        break;
      case Op::Rope: inputs = {x({3, 4}), x({3, 1}), x({3, 1})}, attrs.set("heads", 2.0), expected = {3, 4}; break;
      case Op::Concat: inputs = {x({2, 3}), x({1, 3})}, attrs.set("axis", 0), expected = {3, 3}; break;
      case Op::Slice: inputs = {x({2, 5})}, attrs.set("axis", 1).set("start", 1).set("length", 2), expected = {2, 2}; break;
      case Op::Reshape: inputs = {x({2, 3})}, attrs.set("shape", Shape{3, 2}), expected = {3, 2}; break;
      case Op::Sinusoid: inputs = {x({1})}, attrs.set("dim", 4.0).set("scale", 1.0), expected = {4}; break;
      case Op::Patchify: inputs = {x({2, 1, 2, 4})}, attrs.set("patch", Shape{1, 2, 2}), expected = {2, 8}; break;
      case Op::ReduceMean:
      case Op::ReduceRms: inputs = {x({2, 3})}, attrs.set("axis", 0), expected = {3}; break;
      case Op::MaskedMean: inputs = {x({2, 3}), x({2}, DType::U8)}, expected = {3}; break;
      case Op::Conv2d:  // 3x3 stride 2, padded only at the bottom and right (the VAE's downsampling)
        inputs = {x({6, 4, 3}), x({5, 3, 3, 3}), x({5})}, attrs.set("stride", 2.0).set("pad", Shape{0, 0, 1, 1}), expected = {3, 2, 5};
        break;
      case Op::Conv2dResidual:
        inputs = {x({6, 4, 3}), x({5, 3, 3, 3}), x({5}), x({6, 4, 5})}, attrs.set("stride", 1.0).set("pad", Shape{1, 1, 1, 1}), expected = {6, 4, 5};
        break;
      case Op::RMSNormSiLU: inputs = {x({2, 3}), x({3})}, attrs.set("eps", 1e-5), expected = {2, 3}; break;
      case Op::AvgPool2d: inputs = {x({4, 6, 3})}, attrs.set("kernel", 2.0), expected = {2, 3, 3}; break;
      case Op::Transpose: inputs = {x({2, 3, 4})}, attrs.set("perm", Shape{2, 0, 1}), expected = {4, 2, 3}; break;
      case Op::LinearGeluTanh: inputs = {x({2, 3}), x({4, 3}), x({4})}, expected = {2, 4}; break;
      case Op::LinearGatedResidual: inputs = {x({2, 3}), x({4, 3}), x({4}), x({2, 4}), x({4})}, expected = {2, 4}; break;
      case Op::LayerNormScaleShift: inputs = {x({2, 3}), x({3}), x({3})}, attrs.set("eps", 1e-5), expected = {2, 3}; break;
      case Op::RMSNormRope:
        inputs = {x({3, 4}), x({4}), x({3, 1}), x({3, 1})}, attrs.set("eps", 1e-5).set("heads", 2.0), expected = {3, 4};
        break;
    }
    const ValueId y = g.add_node(op, "y", inputs, attrs);
    EXPECT_EQ(g.value(y).shape, expected) << op_name(op);
    EXPECT_EQ(g.value(y).dtype, DType::F32) << op_name(op);
  }
}

// ---- rejections ----

class Rejections : public ::testing::Test {
 protected:
  Graph g{"mygraph"};
  ValueId in(const std::string& name, Shape shape, DType dtype = DType::F32) { return g.add_input(name, dtype, std::move(shape)); }
  // Adding node "bad" must fail with a message naming the graph, the node, the op and `what`.
  ::testing::AssertionResult rejects(Op op, std::vector<ValueId> inputs, Attrs attrs, const std::string& what) {
    const size_t nodes = g.nodes().size(), values = g.values().size();
    auto result = throws_with([&] { g.add_node(op, "bad", inputs, attrs); },
                              {"mygraph", "'bad'", std::string(op_name(op)), what});
    if (result && (g.nodes().size() != nodes || g.values().size() != values))
      return ::testing::AssertionFailure() << "a rejected node was added to the graph";
    return result;
  }
};

TEST_F(Rejections, Linear) {
  const ValueId x = in("x", {5, 7});
  EXPECT_TRUE(rejects(Op::Linear, {x, in("w", {3, 6})}, {}, "expects 6"));
  EXPECT_TRUE(rejects(Op::Linear, {x, in("w5", {3, 7, 1, 2, 1})}, {}, "expects 14"));
  EXPECT_TRUE(rejects(Op::Linear, {x, in("wv", {7})}, {}, "rank"));
  EXPECT_TRUE(rejects(Op::Linear, {x, in("w3", {3, 7}), in("b4", {4})}, {}, "bias [4]"));
  EXPECT_TRUE(rejects(Op::Linear, {x, g.find("w3"), in("b13", {1, 3})}, {}, "bias [1, 3]"));
}

TEST_F(Rejections, SpatialOpsWithBadShapesOrAttributes) {
  const ValueId x = in("x", {6, 4, 3});
  const Attrs conv = Attrs().set("stride", 1.0).set("pad", Shape{1, 1, 1, 1});
  EXPECT_TRUE(rejects(Op::Conv2d, {x, in("w2", {5, 3, 3, 2})}, conv, "[Co, kh, kw, Ci]"));
  EXPECT_TRUE(rejects(Op::Conv2d, {in("flat", {6, 3}), in("w", {5, 3, 3, 3})}, conv, "[H, W, Ci]"));
  EXPECT_TRUE(rejects(Op::Conv2d, {x, g.find("w")}, Attrs().set("stride", 0.0).set("pad", Shape{1, 1, 1, 1}), "stride"));
  EXPECT_TRUE(rejects(Op::Conv2d, {x, g.find("w")}, Attrs().set("stride", 1.0).set("pad", Shape{1, 1}), "pad"));
  EXPECT_TRUE(rejects(Op::Conv2d, {x, in("w9", {5, 9, 9, 3})}, conv, "larger than"));
  EXPECT_TRUE(rejects(Op::Conv2d, {x, g.find("w"), in("b4", {4})}, conv, "bias [4]"));
  EXPECT_TRUE(rejects(Op::AvgPool2d, {in("odd", {5, 4, 3})}, Attrs().set("kernel", 2.0), "multiples"));
  EXPECT_TRUE(rejects(Op::Transpose, {x}, Attrs().set("perm", Shape{0, 0, 1}), "permutation"));
  EXPECT_TRUE(rejects(Op::Transpose, {x}, Attrs().set("perm", Shape{1, 0}), "permutation"));
}

TEST_F(Rejections, Broadcast) {
  EXPECT_TRUE(rejects(Op::Add, {in("a", {2, 3}), in("b", {2})}, {}, "do not broadcast"));
  EXPECT_TRUE(rejects(Op::Mul, {in("c", {4, 3}), in("d", {2, 3})}, {}, "do not broadcast"));
}

TEST_F(Rejections, Attention) {
  const Attrs a = Attrs().set("heads", 2.0).set("head_dim", 3.0);
  const ValueId q = in("q", {4, 6}), k = in("k", {5, 6}), v = in("v", {5, 6});
  EXPECT_TRUE(rejects(Op::Attention, {in("q8", {4, 8}), k, v}, a, "widths q 8"));
  EXPECT_TRUE(rejects(Op::Attention, {q, in("k8", {5, 8}), v}, a, "k 8"));
  EXPECT_TRUE(rejects(Op::Attention, {q, k, in("v8", {5, 8})}, a, "v 8"));
  EXPECT_TRUE(rejects(Op::Attention, {q, k, in("v4", {4, 6})}, a, "token counts"));
  EXPECT_TRUE(rejects(Op::Attention, {in("q3", {1, 4, 6}), k, v}, a, "[tokens, heads*head_dim]"));
  EXPECT_TRUE(rejects(Op::Attention, {q, k, v, in("mf", {5})}, a, "U8"));
  EXPECT_TRUE(rejects(Op::Attention, {q, k, v, in("m4", {4}, DType::U8)}, a, "mask [4]"));
  EXPECT_TRUE(rejects(Op::Attention, {q, k, v, in("m54", {5, 4}, DType::U8)}, a, "mask [5, 4]"));
  EXPECT_TRUE(rejects(Op::Attention, {q, k, v}, Attrs().set("heads", 2.0), "head_dim"));
}

TEST_F(Rejections, Rope) {
  const Attrs heads = Attrs().set("heads", 2.0);
  const ValueId x = in("x", {5, 8});
  EXPECT_TRUE(rejects(Op::Rope, {x, in("c", {5, 4}), in("s", {5, 4})}, heads, "tables must be [5, 2]"));
  EXPECT_TRUE(rejects(Op::Rope, {x, in("c2", {5, 2}), in("s3", {4, 2})}, heads, "tables must be [5, 2]"));
  EXPECT_TRUE(rejects(Op::Rope, {in("x6", {5, 6}), in("c6", {5, 1}), in("s6", {5, 1})}, Attrs().set("heads", 4.0), "for 4 heads"));
  // heads = 0 used to reach `%` by zero (SIGFPE) instead of an error.
  EXPECT_TRUE(rejects(Op::Rope, {x, in("c0", {5, 2}), in("s0", {5, 2})}, Attrs().set("heads", 0.0), "for 0 heads"));
}

TEST_F(Rejections, Concat) {
  const ValueId a = in("a", {2, 3});
  EXPECT_TRUE(rejects(Op::Concat, {a, in("r1", {3})}, Attrs().set("axis", 0), "ranks differ"));
  EXPECT_TRUE(rejects(Op::Concat, {a, in("b", {2, 4})}, Attrs().set("axis", 0), "[2, 4] vs [2, 3]"));
  EXPECT_TRUE(rejects(Op::Concat, {a, a}, Attrs().set("axis", 2), "out of range"));
  EXPECT_TRUE(rejects(Op::Concat, {a, a}, {}, "axis"));
  EXPECT_TRUE(rejects(Op::Concat, {in("m", {3}, DType::U8), in("f", {2})}, Attrs().set("axis", 0), "input 1 is F32, input 0 U8"));
}

TEST_F(Rejections, Slice) {
  const ValueId x = in("x", {4, 3});
  EXPECT_TRUE(rejects(Op::Slice, {x}, Attrs().set("axis", 0).set("start", 2).set("length", 3), "out of 4"));
  EXPECT_TRUE(rejects(Op::Slice, {x}, Attrs().set("axis", 0).set("start", -1).set("length", 1), "out of 4"));
  EXPECT_TRUE(rejects(Op::Slice, {x}, Attrs().set("axis", 1).set("start", 0).set("length", -1), "out of 3"));
  EXPECT_TRUE(rejects(Op::Slice, {x}, Attrs().set("axis", 2).set("start", 0).set("length", 1), "out of range"));
}

TEST_F(Rejections, Reshape) {
  EXPECT_TRUE(rejects(Op::Reshape, {in("x", {4, 3})}, Attrs().set("shape", Shape{5, 2}), "[4, 3] to [5, 2]"));
  EXPECT_TRUE(rejects(Op::Reshape, {in("y", {4, 3})}, {}, "shape"));
  // Negative dims whose product happens to match used to be accepted.
  EXPECT_TRUE(rejects(Op::Reshape, {in("z", {4, 3})}, Attrs().set("shape", Shape{-4, -3}), "[4, 3] to [-4, -3]"));
}

TEST_F(Rejections, Sinusoid) {
  const ValueId t = in("t", {1});
  EXPECT_TRUE(rejects(Op::Sinusoid, {t}, Attrs().set("dim", 7.0).set("scale", 1.0), "dim even"));
  EXPECT_TRUE(rejects(Op::Sinusoid, {t}, Attrs().set("dim", 0.0).set("scale", 1.0), "dim even"));
  EXPECT_TRUE(rejects(Op::Sinusoid, {in("t2", {2})}, Attrs().set("dim", 8.0).set("scale", 1.0), "t must be [1]"));
  EXPECT_TRUE(rejects(Op::Sinusoid, {t}, Attrs().set("dim", 8.0), "scale"));
}

TEST_F(Rejections, Patchify) {
  const ValueId x = in("x", {8, 1, 4, 6});
  EXPECT_TRUE(rejects(Op::Patchify, {x}, Attrs().set("patch", Shape{1, 3, 2}), "not divisible"));
  EXPECT_TRUE(rejects(Op::Patchify, {x}, Attrs().set("patch", Shape{1, 2, 4}), "not divisible"));
  EXPECT_TRUE(rejects(Op::Patchify, {x}, Attrs().set("patch", Shape{2, 2, 2}), "not divisible"));
  EXPECT_TRUE(rejects(Op::Patchify, {x}, Attrs().set("patch", Shape{2, 2}), "patch 3 numbers"));
  EXPECT_TRUE(rejects(Op::Patchify, {in("x3", {8, 4, 6})}, Attrs().set("patch", Shape{1, 2, 2}), "[C, F, H, W]"));
  // A zero patch size used to reach `%` by zero (SIGFPE) instead of an error.
  EXPECT_TRUE(rejects(Op::Patchify, {x}, Attrs().set("patch", Shape{1, 0, 2}), "patch"));
  EXPECT_TRUE(rejects(Op::Patchify, {x}, Attrs().set("patch", Shape{-1, 2, 2}), "patch"));
}

TEST_F(Rejections, Norms) {
  const ValueId x = in("x", {3, 4});
  EXPECT_TRUE(rejects(Op::LayerNorm, {x, in("w5", {5})}, Attrs().set("eps", 1e-6), "parameter [5] for width 4"));
  EXPECT_TRUE(rejects(Op::RMSNorm, {x, in("w4", {4})}, {}, "eps"));
}

TEST_F(Rejections, MaskedMean) {
  const ValueId x = in("x", {6, 4});
  EXPECT_TRUE(rejects(Op::MaskedMean, {x, in("mf", {6})}, {}, "U8 mask"));
  EXPECT_TRUE(rejects(Op::MaskedMean, {x, in("m5", {5}, DType::U8)}, {}, "U8 mask [T]"));
  EXPECT_TRUE(rejects(Op::MaskedMean, {in("x1", {6}), in("m6", {6}, DType::U8)}, {}, "x [T, C]"));
}

TEST_F(Rejections, Reductions) {
  EXPECT_TRUE(rejects(Op::ReduceMean, {in("x", {6, 4})}, Attrs().set("axis", 2), "out of range"));
  EXPECT_TRUE(rejects(Op::ReduceRms, {in("y", {6, 4})}, Attrs().set("axis", -3), "out of range"));
}

TEST_F(Rejections, Arity) {
  const ValueId x = in("x", {2, 3});
  EXPECT_TRUE(rejects(Op::Linear, {x}, {}, "takes 2..3 inputs, got 1"));
  EXPECT_TRUE(rejects(Op::Linear, {x, x, x, x}, {}, "takes 2..3 inputs, got 4"));
  EXPECT_TRUE(rejects(Op::Add, {x}, {}, "takes 2..2 inputs, got 1"));
  EXPECT_TRUE(rejects(Op::SiLU, {x, x}, {}, "takes 1..1 inputs, got 2"));
  EXPECT_TRUE(rejects(Op::Attention, {x, x}, {}, "takes 3..4 inputs, got 2"));
  EXPECT_TRUE(rejects(Op::Concat, {}, Attrs().set("axis", 0), "takes 1..64 inputs, got 0"));
  EXPECT_TRUE(rejects(Op::Concat, std::vector<ValueId>(65, x), Attrs().set("axis", 0), "got 65"));
  EXPECT_TRUE(rejects(Op::MaskedMean, {x}, {}, "takes 2..2 inputs, got 1"));
  EXPECT_TRUE(throws_with([&] { g.add_node(Op::SiLU, "bad", {x + 100}); }, {"mygraph", "'bad'", "dangling input"}));
  EXPECT_TRUE(throws_with([&] { g.add_node(Op::SiLU, "bad", {-1}); }, {"mygraph", "'bad'", "dangling input"}));
  EXPECT_EQ(g.nodes().size(), 0u);
}

// ---- names ----

TEST(GraphNames, DuplicateValueNamesAreRejected) {
  Graph g("names");
  const ValueId x = g.add_input("x", DType::F32, {2});
  EXPECT_TRUE(throws_with([&] { g.add_input("x", DType::F32, {2}); }, {"names", "'x'", "used twice"}));
  EXPECT_TRUE(throws_with([&] { g.add_constant("x", Tensor::from_f32({1}, {0.0f})); }, {"names", "'x'", "used twice"}));
  EXPECT_TRUE(throws_with([&] { g.add_node(Op::SiLU, "x", {x}); }, {"names", "'x'", "used twice"}));
  g.add_node(Op::SiLU, "y", {x});
  EXPECT_TRUE(throws_with([&] { g.add_node(Op::Sigmoid, "y", {x}); }, {"names", "'y'", "used twice"}));
  EXPECT_EQ(g.nodes().size(), 1u);
  EXPECT_EQ(g.values().size(), 2u);
  EXPECT_EQ(g.find("y"), 1);
  EXPECT_EQ(g.find("nope"), -1);
}

TEST(GraphNames, WeightsAreSharedByNameAndMustAgree) {
  Graph g("weights");
  const ValueId w = g.add_weight("w", {3, 4});
  EXPECT_EQ(g.add_weight("w", {3, 4}), w);
  EXPECT_TRUE(throws_with([&] { g.add_weight("w", {4, 3}); }, {"weights", "'w'", "different shapes"}));
  g.add_input("x", DType::F32, {3, 4});
  EXPECT_TRUE(throws_with([&] { g.add_weight("x", {3, 4}); }, {"weights", "'x'"}));  // not a weight
  EXPECT_EQ(g.weights(), (std::vector<ValueId>{w}));
  EXPECT_EQ(g.value(w).role, Role::Weight);
}

TEST(GraphNames, OutputsAreNamedOnce) {
  Graph g("outs");
  const ValueId x = g.add_input("x", DType::F32, {2});
  g.add_output("y", x);
  EXPECT_TRUE(throws_with([&] { g.add_output("y", x); }, {"outs", "'y'", "declared twice"}));
  ASSERT_EQ(g.outputs().size(), 1u);
  EXPECT_EQ(g.inputs(), (std::vector<ValueId>{x}));
}

TEST(GraphNames, OpAndRoleNames) {
  EXPECT_EQ(op_name(Op::Linear), "Linear");
  EXPECT_EQ(op_name(Op::MaskedMean), "MaskedMean");
  std::set<std::string_view> names;
  for (int i = 0; i < kOpCount; ++i) names.insert(op_name(static_cast<Op>(i)));
  EXPECT_EQ(names.size(), size_t(kOpCount));
  EXPECT_FALSE(names.count(""));
  EXPECT_EQ(role_name(Role::Input), "input");
  EXPECT_EQ(role_name(Role::Weight), "weight");
  EXPECT_EQ(role_name(Role::Constant), "constant");
  EXPECT_EQ(role_name(Role::Activation), "activation");
}

TEST(GraphNames, ConstantsKeepTheirData) {
  Graph g("c");
  const ValueId c = g.add_constant("table", Tensor::from_f32({2}, {1.5f, -2.0f}));
  EXPECT_EQ(g.value(c).role, Role::Constant);
  EXPECT_EQ(g.value(c).shape, (Shape{2}));
  EXPECT_EQ(g.value(c).data.to_f32(), (std::vector<float>{1.5f, -2.0f}));
}

}  // namespace
}  // namespace wam
