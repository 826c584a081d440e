#include "graph/passes/fusion.h"

#include <algorithm>
#include <map>

#include "base/error.h"
#include "graph/rewrite.h"

namespace wam {
namespace {

const Node* producer(const Graph& g, ValueId id) {
  const int p = g.value(id).producer;
  return p < 0 ? nullptr : &g.nodes()[static_cast<size_t>(p)];
}

bool plain_linear(const Graph& g, const Node& n) {
  return n.op == Op::Linear && n.inputs.size() == 3 && g.value(n.inputs[1]).role == Role::Weight &&
         g.value(n.inputs[1]).shape.size() == 2 && g.value(n.inputs[2]).role == Role::Weight;
}

// Rows [begin, end) of the F32 tensor of `shape` whose rows are those of `parts` (`rows[i]` each), in order.
// Each part's rows in the block are resolved (a LoRA-fused part's computed) only while they are copied in.
Tensor concat_rows(const std::vector<std::string>& parts, const std::vector<int64_t>& rows, Shape shape,
                   const DerivedWeights::Resolver& get, int64_t begin, int64_t end) {
  const int64_t width = numel(shape) / shape[0];  // elements per row
  shape[0] = end - begin;
  Tensor out = Tensor::zeros(DType::F32, shape);
  float* dst = out.mutable_data_as<float>();
  int64_t start = 0;  // of part i
  for (size_t i = 0; i < parts.size(); start += rows[i], ++i) {
    const int64_t b = std::max(begin, start), e = std::min(end, start + rows[i]);
    if (b >= e) continue;
    const std::vector<float> part = get(parts[i], b - start, e - start).to_f32();
    if (int64_t(part.size()) != (e - b) * width) fail("merging '", parts.front(), "': '", parts[i], "' does not have rows of ", width);
    std::copy(part.begin(), part.end(), dst + (b - begin) * width);
  }
  return out;
}

// Rule 1: merges Linear nodes with the same input into one Linear and slices.
void merge_projections(Graph& graph, PassContext& ctx) {
  std::map<ValueId, std::vector<const Node*>> by_input;
  for (const Node& n : graph.nodes())
    if (plain_linear(graph, n)) by_input[n.inputs[0]].push_back(&n);
  std::map<const Node*, std::vector<const Node*>> groups;  // first node of a group -> the group
  std::map<const Node*, const Node*> member_of;
  for (auto& [input, nodes] : by_input) {
    if (nodes.size() < 2) continue;
    groups[nodes.front()] = nodes;
    for (const Node* n : nodes) member_of[n] = nodes.front();
  }
  if (groups.empty()) return;
  DerivedWeights& derived = *ctx.derived;
  GraphCopier copier(graph, graph.name());
  for (const Node& node : graph.nodes()) {
    auto it = member_of.find(&node);
    if (it == member_of.end()) {
      copier.copy(node);
      continue;
    }
    if (it->second != &node) continue;  // emitted with its group's first node
    const std::vector<const Node*>& group = groups.at(&node);
    const Value& w0 = graph.value(node.inputs[1]);
    const std::string wname = w0.name + ":merged", bname = graph.value(node.inputs[2]).name + ":merged";
    int64_t rows = 0;
    for (const Node* n : group) rows += graph.value(n->inputs[1]).shape[0];
    const int64_t k = w0.shape[1];
    auto derive = [&](const std::string& name, const Shape& shape, size_t input) {  // the weight (1) or the bias (2)
      if (derived.contains(name)) return;
      std::vector<std::string> parts;
      std::vector<int64_t> part_rows;
      for (const Node* n : group) parts.push_back(graph.value(n->inputs[input]).name), part_rows.push_back(graph.value(n->inputs[input]).shape[0]);
      derived.add(name, {shape, parts, [parts, part_rows, shape](const DerivedWeights::Resolver& get, int64_t begin, int64_t end) {
                           return concat_rows(parts, part_rows, shape, get, begin, end);
                         }});
    };
    derive(wname, {rows, k}, 1);
    derive(bname, {rows}, 2);
    Graph& t = copier.target();
    const ValueId merged = t.add_node(Op::Linear, node.name + ":merged",
                                      {copier.map(node.inputs[0]), t.add_weight(wname, {rows, k}), t.add_weight(bname, {rows})});
    const int axis = static_cast<int>(graph.value(node.output).shape.size()) - 1;
    int64_t start = 0;
    for (const Node* n : group) {
      const int64_t n_rows = graph.value(n->inputs[1]).shape[0];
      copier.replace(n->output, t.add_node(Op::Slice, graph.value(n->output).name, {merged},
                                           Attrs().set("axis", axis).set("start", double(start)).set("length", double(n_rows))));
      start += n_rows;
    }
    ctx.report["fusion.merged_projections"] += static_cast<int64_t>(group.size());
  }
  graph = copier.finish();
}

// Rules 2-7: one node absorbs its single-reader producers.
void fuse_epilogues(Graph& graph, PassContext& ctx) {
  const std::vector<int> uses = use_counts(graph);
  auto single = [&](ValueId id) { return uses[id] == 1; };
  std::vector<bool> absorbed(graph.values().size(), false);
  struct Rewrite {
    Op op;
    std::vector<ValueId> inputs;  // source ids
    Attrs attrs;
    const char* rule;
  };
  std::map<const Node*, Rewrite> rewrites;
  for (const Node& n : graph.nodes()) {
    if (n.op == Op::SiLU) {  // SiLU(RMSNorm(x, w)): a conv block's pre-activation
      const Node* norm = producer(graph, n.inputs[0]);
      if (norm && norm->op == Op::RMSNorm && single(norm->output)) {
        rewrites[&n] = {Op::RMSNormSiLU, norm->inputs, norm->attrs, "fusion.rms_norm_silu"};
        absorbed[norm->output] = true;
      }
    } else if (n.op == Op::GeluTanh) {
      const Node* lin = producer(graph, n.inputs[0]);
      if (lin && plain_linear(graph, *lin) && single(lin->output)) {
        rewrites[&n] = {Op::LinearGeluTanh, lin->inputs, {}, "fusion.linear_gelu"};
        absorbed[lin->output] = true;
      }
    } else if (n.op == Op::Add) {
      bool done = false;
      for (int side = 0; side < 2 && !done; ++side) {  // Add(r, Mul(g, Linear)) in either order
        const Node* mul = producer(graph, n.inputs[1 - side]);
        if (!mul || mul->op != Op::Mul || !single(mul->output)) continue;
        for (int m = 0; m < 2 && !done; ++m) {
          const Node* lin = producer(graph, mul->inputs[1 - m]);
          const ValueId gate = mul->inputs[m];
          if (!lin || !plain_linear(graph, *lin) || !single(lin->output)) continue;
          const Shape& out = graph.value(lin->output).shape;
          if (graph.value(gate).shape != Shape{out.back()} || graph.value(n.inputs[side]).shape != out) continue;
          rewrites[&n] = {Op::LinearGatedResidual, {lin->inputs[0], lin->inputs[1], lin->inputs[2], n.inputs[side], gate}, {}, "fusion.gated_residual"};
          absorbed[mul->output] = absorbed[lin->output] = true;
          done = true;
        }
      }
      if (done) continue;
      for (int side = 0; side < 2 && !done; ++side) {  // Add(r, Conv2d(x, w, b)) in either order
        const Node* conv = producer(graph, n.inputs[1 - side]);
        if (!conv || conv->op != Op::Conv2d || conv->inputs.size() != 3 || !single(conv->output)) continue;
        if (graph.value(conv->inputs[1]).role != Role::Weight || graph.value(n.inputs[side]).shape != graph.value(conv->output).shape) continue;
        rewrites[&n] = {Op::Conv2dResidual, {conv->inputs[0], conv->inputs[1], conv->inputs[2], n.inputs[side]}, conv->attrs, "fusion.conv_residual"};
        absorbed[conv->output] = true;
        done = true;
      }
      if (done) continue;
      for (int side = 0; side < 2 && !done; ++side) {  // Add(Mul(LayerNorm(x), s), t)
        const Node* mul = producer(graph, n.inputs[side]);
        const ValueId shift = n.inputs[1 - side];
        if (!mul || mul->op != Op::Mul || !single(mul->output)) continue;
        for (int m = 0; m < 2 && !done; ++m) {
          const Node* ln = producer(graph, mul->inputs[m]);
          const ValueId scale = mul->inputs[1 - m];
          if (!ln || ln->op != Op::LayerNorm || ln->inputs.size() != 1 || !single(ln->output)) continue;
          const int64_t c = graph.value(ln->output).shape.back();
          if (graph.value(scale).shape != Shape{c} || graph.value(shift).shape != Shape{c}) continue;
          rewrites[&n] = {Op::LayerNormScaleShift, {ln->inputs[0], scale, shift}, ln->attrs, "fusion.layer_norm_modulate"};
          absorbed[mul->output] = absorbed[ln->output] = true;
          done = true;
        }
      }
    } else if (n.op == Op::Rope) {
      const Node* norm = producer(graph, n.inputs[0]);
      if (norm && norm->op == Op::RMSNorm && single(norm->output)) {
        Attrs attrs = n.attrs;
        attrs.set("eps", norm->attrs.scalar("eps"));
        rewrites[&n] = {Op::RMSNormRope, {norm->inputs[0], norm->inputs[1], n.inputs[1], n.inputs[2]}, attrs, "fusion.rms_norm_rope"};
        absorbed[norm->output] = true;
      }
    }
  }
  if (rewrites.empty()) return;
  GraphCopier copier(graph, graph.name());
  for (const Node& node : graph.nodes()) {
    if (absorbed[node.output]) continue;
    auto it = rewrites.find(&node);
    if (it == rewrites.end()) {
      copier.copy(node);
      continue;
    }
    std::vector<ValueId> inputs;
    for (ValueId in : it->second.inputs) inputs.push_back(copier.map(in));
    copier.replace(node.output, copier.target().add_node(it->second.op, graph.value(node.output).name, inputs, it->second.attrs));
    ++ctx.report[it->second.rule];
  }
  graph = copier.finish();
}

}  // namespace

void run_fusion(Graph& graph, PassContext& ctx) {
  merge_projections(graph, ctx);
  fuse_epilogues(graph, ctx);
}

}  // namespace wam
