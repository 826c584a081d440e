#include "graph/passes/constant_folding.h"

#include "base/error.h"
#include "graph/rewrite.h"

namespace wam {
namespace {

// Evaluates one node of `g` whose inputs are constants or weights.
Tensor evaluate_node(const Graph& g, const Node& node, PassContext& ctx) {
  Graph one("fold");
  TensorMap inputs;
  std::vector<ValueId> ids;
  for (ValueId in : node.inputs) {
    const Value& v = g.value(in);
    const Tensor data = v.role == Role::Constant ? v.data : ctx.weight(v.name);  // a derived one: computed now, dropped after
    const std::string name = "in" + std::to_string(ids.size());
    ids.push_back(one.add_input(name, data.dtype() == DType::U8 ? DType::U8 : DType::F32, v.shape));
    inputs[name] = data.dtype() == DType::U8 || data.dtype() == DType::F32 ? data : Tensor::from_f32(v.shape, data.to_f32());
  }
  one.add_output("out", one.add_node(node.op, node.name, ids, node.attrs));
  return ctx.evaluate(one, {}, inputs).at("out");
}

}  // namespace

void run_constant_folding(Graph& graph, PassContext& ctx, const TensorMap& bind) {
  if (!ctx.evaluate || !ctx.weights) fail("constant folding needs an evaluator and the weights");
  std::vector<std::string> dropped;
  for (const auto& [name, t] : bind) {
    const ValueId id = graph.find(name);
    if (id < 0 || graph.value(id).role != Role::Input) fail(graph.name(), ": cannot bind '", name, "': not an input");
    if (t.shape() != graph.value(id).shape) fail(graph.name(), ": binding '", name, "' with shape ", shape_str(t.shape()));
    dropped.push_back(name);
  }
  GraphCopier copier(graph, graph.name(), dropped);
  for (const auto& [name, t] : bind) copier.replace(graph.find(name), copier.target().add_constant(name, t));

  int64_t folded = 0;
  for (const Node& node : graph.nodes()) {
    bool known = true, any_constant = false;
    for (ValueId in : node.inputs) {
      const Value& v = copier.target().value(copier.map(in));
      known = known && (v.role == Role::Constant || v.role == Role::Weight);
      any_constant = any_constant || v.role == Role::Constant;
    }
    if (!known || !any_constant) {
      copier.copy(node);
      continue;
    }
    // Evaluate on the target graph's (already folded) inputs.
    Node mapped = node;
    for (ValueId& in : mapped.inputs) in = copier.map(in);
    const Tensor value = evaluate_node(copier.target(), mapped, ctx);
    copier.replace(node.output, copier.target().add_constant(graph.value(node.output).name, value));
    ++folded;
  }
  graph = copier.finish();
  ctx.report["folding.nodes"] += folded;
}

}  // namespace wam
