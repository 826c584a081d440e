#include "graph/passes/lora_fusion.h"

#include <algorithm>
#include <optional>

#include "base/error.h"
#include "graph/rewrite.h"

namespace wam {

Tensor fuse_lora_weight(const Tensor& w, const Tensor& down, const Tensor& up, double scale) {
  const int64_t out = w.dim(0), in = w.dim(1), rank = down.dim(0);
  const std::vector<float> W = w.to_f32(), A = down.to_f32(), B = up.to_f32();
  Tensor fused = Tensor::zeros(DType::F32, {out, in});
  float* f = fused.mutable_data_as<float>();
  std::vector<double> row(static_cast<size_t>(in));
  for (int64_t o = 0; o < out; ++o) {
    std::fill(row.begin(), row.end(), 0.0);
    for (int64_t r = 0; r < rank; ++r) {
      const double b = double(B[o * rank + r]);
      const float* a = &A[r * in];
      for (int64_t i = 0; i < in; ++i) row[i] += b * double(a[i]);
    }
    for (int64_t i = 0; i < in; ++i) f[o * in + i] = static_cast<float>(double(W[o * in + i]) + scale * row[i]);
  }
  return fused;
}

namespace {

struct Match {
  const Node* base;   // Linear(x, W, b)
  const Node* down;   // Linear(x, A)
  const Node* up;     // Linear(down, B [, bd])
  double scale;
};

const Node* producer(const Graph& g, ValueId id) {
  const int p = g.value(id).producer;
  return p < 0 ? nullptr : &g.nodes()[static_cast<size_t>(p)];
}

bool is_weight(const Graph& g, ValueId id) { return g.value(id).role == Role::Weight; }

// Does `add` close a LoRA side path? Returns the parts, or nothing for a near miss.
std::optional<Match> match(const Graph& g, const Node& add, const std::vector<int>& uses) {
  if (add.op != Op::Add) return std::nullopt;
  for (int order = 0; order < 2; ++order) {
    const Node* base = producer(g, add.inputs[order]);
    const Node* scale = producer(g, add.inputs[1 - order]);
    if (!base || !scale || base->op != Op::Linear || scale->op != Op::Affine) continue;
    if (scale->attrs.scalar("beta") != 0.0 || uses[scale->output] != 1 || uses[base->output] != 1) continue;
    const Node* up = producer(g, scale->inputs[0]);
    if (!up || up->op != Op::Linear || uses[up->output] != 1) continue;
    const Node* down = producer(g, up->inputs[0]);
    if (!down || down->op != Op::Linear || down->inputs.size() != 2 || uses[down->output] != 1) continue;
    if (down->inputs[0] != base->inputs[0]) continue;  // the side path must read the same x
    if (!is_weight(g, base->inputs[1]) || !is_weight(g, down->inputs[1]) || !is_weight(g, up->inputs[1])) continue;
    const Shape& w = g.value(base->inputs[1]).shape;
    const Shape& a = g.value(down->inputs[1]).shape;
    const Shape& b = g.value(up->inputs[1]).shape;
    if (w.size() != 2 || a.size() != 2 || b.size() != 2 || a[1] != w[1] || b[0] != w[0] || b[1] != a[0]) continue;
    if (base->inputs.size() != 3 && up->inputs.size() == 3) continue;  // a bias delta needs a base bias to fold into
    return Match{base, down, up, scale->attrs.scalar("alpha")};
  }
  return std::nullopt;
}

}  // namespace

void run_lora_fusion(Graph& graph, PassContext& ctx) {
  if (!ctx.weights) fail("LoRA fusion needs the weights");
  DerivedWeights& derived = *ctx.derived;
  const std::vector<int> uses = use_counts(graph);
  std::vector<std::optional<Match>> matches(graph.nodes().size());
  std::vector<bool> absorbed(graph.values().size(), false);  // outputs of nodes folded into a fused Linear
  for (size_t i = 0; i < graph.nodes().size(); ++i) {
    matches[i] = match(graph, graph.nodes()[i], uses);
    if (!matches[i]) continue;
    for (const Node* n : {matches[i]->base, matches[i]->down, matches[i]->up}) absorbed[n->output] = true;
    absorbed[graph.nodes()[i].inputs[0]] = absorbed[graph.nodes()[i].inputs[1]] = true;
  }

  GraphCopier copier(graph, graph.name());
  int64_t applied = 0;
  for (size_t i = 0; i < graph.nodes().size(); ++i) {
    const Node& node = graph.nodes()[i];
    if (absorbed[node.output] && !matches[i]) continue;  // emitted as part of its fused Linear
    if (!matches[i]) {
      copier.copy(node);
      continue;
    }
    const Match& m = *matches[i];
    const Value& w = graph.value(m.base->inputs[1]);
    const std::string fused_w = w.name + ":lora_fused";
    if (!derived.contains(fused_w)) {
      // Row o of W + s B A reads row o of W and B, and all of A.
      const Value& down = graph.value(m.down->inputs[1]);
      const std::string up = graph.value(m.up->inputs[1]).name;
      derived.add(fused_w, {w.shape, {w.name, down.name, up},
                            [base = w.name, down = down.name, rank = down.shape[0], up, scale = m.scale](const DerivedWeights::Resolver& get, int64_t begin, int64_t end) {
                              return fuse_lora_weight(get(base, begin, end), get(down, 0, rank), get(up, begin, end), scale);
                            }});
    }
    std::vector<ValueId> inputs = {copier.map(m.base->inputs[0]), copier.target().add_weight(fused_w, w.shape)};
    if (m.base->inputs.size() == 3) {
      const Value& b = graph.value(m.base->inputs[2]);
      if (m.up->inputs.size() == 3) {
        const std::string fused_b = b.name + ":lora_fused";
        if (!derived.contains(fused_b)) {
          const std::string delta = graph.value(m.up->inputs[2]).name;
          derived.add(fused_b, {b.shape, {b.name, delta}, [base = b.name, delta, scale = m.scale](const DerivedWeights::Resolver& get, int64_t begin, int64_t end) {
                                  std::vector<float> bias = get(base, begin, end).to_f32();
                                  const std::vector<float> d = get(delta, begin, end).to_f32();
                                  for (size_t j = 0; j < bias.size(); ++j) bias[j] = static_cast<float>(double(bias[j]) + scale * double(d[j]));
                                  return Tensor::from_f32({end - begin}, bias);
                                }});
        }
        inputs.push_back(copier.target().add_weight(fused_b, b.shape));
      } else {
        inputs.push_back(copier.map(m.base->inputs[2]));
      }
    }
    copier.replace(node.output, copier.target().add_node(Op::Linear, m.base->name, inputs));
    ++applied;
  }
  graph = copier.finish();
  ctx.report["lora.applied"] += applied;
}

}  // namespace wam
