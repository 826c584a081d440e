// The text and DOT dumps of a graph: every node and output is listed; the DOT is well-formed.
#include <gtest/gtest.h>

#include <sstream>
#include <string>

#include "base/error.h"
#include "graph/dump.h"
#include "graph/ir.h"

namespace wam {
namespace {

size_t count(const std::string& text, const std::string& what) {
  size_t n = 0;
  for (size_t at = text.find(what); at != std::string::npos; at = text.find(what, at + what.size())) ++n;
  return n;
}

// A small graph with every kind of value: inputs (F32 and U8), weights, a constant, activations, outputs, and a
// name that needs DOT escaping.
Graph sample() {
  Graph g("sample \"quoted\"");
  const ValueId x = g.add_input("x", DType::F32, {4, 6});
  const ValueId mask = g.add_input("mask", DType::U8, {4});
  const ValueId w = g.add_weight("proj.weight", {6, 6});
  const ValueId b = g.add_weight("proj.bias", {6});
  const ValueId c = g.add_constant("half", Tensor::from_f32({1}, {0.5f}));
  ValueId y = g.add_node(Op::Linear, "proj:out", {x, w, b});
  y = g.add_node(Op::Mul, "scaled", {y, c});
  const ValueId a = g.add_node(Op::Attention, "attn \"self\"", {y, y, y, mask}, Attrs().set("heads", 2.0).set("head_dim", 3.0));
  const ValueId m = g.add_node(Op::MaskedMean, "pooled", {a, mask});
  const ValueId s = g.add_node(Op::Reshape, "rows", {a}, Attrs().set("shape", Shape{2, 12}));
  g.add_output("pooled", m);
  g.add_output("rows", s);
  g.add_output("hidden", y);
  return g;
}

TEST(GraphText, ListsEveryNodeInputAndOutput) {
  const Graph g = sample();
  const std::string text = graph_to_text(g);
  EXPECT_EQ(text.rfind("graph sample \"quoted\": 5 nodes, 2 inputs, 2 weights (42 parameters), 1 constants, 3 outputs\n", 0), 0u) << text;
  EXPECT_NE(text.find("input    %0 x F32[4, 6]"), std::string::npos) << text;
  EXPECT_NE(text.find("input    %1 mask U8[4]"), std::string::npos) << text;
  for (const Node& n : g.nodes()) {
    const std::string line = cat("%", n.output) + " " + n.name + " " + shape_str(g.value(n.output).shape) + " = " +
                             std::string(op_name(n.op)) + "(";
    EXPECT_EQ(count(text, line), 1u) << line << "\n" << text;
  }
  EXPECT_NE(text.find("= Linear(%x, @proj.weight, @proj.bias)"), std::string::npos) << text;
  EXPECT_NE(text.find("= Mul(%5, $half)"), std::string::npos) << text;  // inputs by name, activations by id
  EXPECT_NE(text.find("= MaskedMean(%7, %mask)"), std::string::npos) << text;
  EXPECT_NE(text.find("head_dim=3 heads=2"), std::string::npos) << text;
  EXPECT_NE(text.find("shape=[2, 12]"), std::string::npos) << text;
  for (const auto& [name, id] : g.outputs())
    EXPECT_EQ(count(text, "output   " + name + " = %" + std::to_string(id) + "\n"), 1u) << name << "\n" << text;
  // One header, one line per input, node and output.
  EXPECT_EQ(count(text, "\n"), 1 + g.inputs().size() + g.nodes().size() + g.outputs().size());
}

TEST(GraphDot, IsWellFormed) {
  const Graph g = sample();
  const std::string dot = graph_to_dot(g);
  EXPECT_EQ(dot.rfind("digraph ", 0), 0u) << dot;
  // Braces balance outside quoted strings, never go negative, and the text ends with the closing one.
  int depth = 0, max_depth = 0;
  bool quoted = false;
  for (size_t i = 0; i < dot.size(); ++i) {
    const char ch = dot[i];
    if (quoted) {
      if (ch == '\\') ++i;
      else if (ch == '"') quoted = false;
      continue;
    }
    if (ch == '"') quoted = true;
    if (ch == '{') max_depth = std::max(max_depth, ++depth);
    if (ch == '}') {
      ASSERT_GE(--depth, 0) << dot;
    }
  }
  EXPECT_FALSE(quoted) << "unterminated string\n" << dot;
  EXPECT_EQ(depth, 0) << dot;
  EXPECT_EQ(max_depth, 1) << dot;
  EXPECT_EQ(dot.substr(dot.size() - 2), "}\n");
  EXPECT_EQ(count(dot, "shape=box"), g.nodes().size()) << dot;
  for (const Node& n : g.nodes()) EXPECT_EQ(count(dot, cat("  v", n.output, " [shape=box")), 1u) << n.name;
  EXPECT_EQ(count(dot, "style=bold"), g.outputs().size());
  EXPECT_NE(dot.find("attn \\\"self\\\""), std::string::npos) << "quotes in names must be escaped\n" << dot;
  // Edges: only from activations and inputs (parameters are in the labels), every edge's ends are declared.
  EXPECT_EQ(count(dot, "v0 -> v5;"), 1u) << dot;
  EXPECT_EQ(count(dot, "-> v6;"), 1u) << "Mul: only the activation edge, not the constant\n" << dot;
  std::istringstream lines(dot);
  std::string line;
  while (std::getline(lines, line)) {
    const size_t arrow = line.find(" -> ");
    if (arrow == std::string::npos) continue;
    const std::string from = line.substr(2, arrow - 2);
    const std::string to = line.substr(arrow + 4, line.size() - arrow - 5);
    EXPECT_NE(dot.find("  " + from + " [shape="), std::string::npos) << from;
    EXPECT_NE(dot.find("  " + to + " [shape="), std::string::npos) << to;
  }
}

TEST(GraphStats, CountsEachRole) {
  const GraphStats s = graph_stats(sample());
  EXPECT_EQ(s.nodes, 5u);
  EXPECT_EQ(s.inputs, 2u);
  EXPECT_EQ(s.weights, 2u);
  EXPECT_EQ(s.constants, 1u);
  EXPECT_EQ(s.outputs, 3u);
  EXPECT_EQ(s.weight_elements, 42);
}

TEST(GraphDump, EmptyGraph) {
  const Graph g("empty");
  EXPECT_EQ(graph_to_text(g), "graph empty: 0 nodes, 0 inputs, 0 weights (0 parameters), 0 constants, 0 outputs\n");
  const std::string dot = graph_to_dot(g);
  EXPECT_EQ(dot.rfind("digraph \"empty\" {", 0), 0u);
  EXPECT_EQ(count(dot, "{"), 1u);
  EXPECT_EQ(count(dot, "}"), 1u);
}

}  // namespace
}  // namespace wam
