#include "graph/rewrite.h"

#include <algorithm>

#include "base/error.h"

namespace wam {

GraphCopier::GraphCopier(const Graph& source, std::string name, const std::vector<std::string>& dropped)
    : source_(source), target_(std::move(name)), map_(source.values().size(), -1) {
  for (ValueId id : source.inputs()) {
    const Value& v = source.value(id);
    if (std::find(dropped.begin(), dropped.end(), v.name) == dropped.end()) map_[id] = target_.add_input(v.name, v.dtype, v.shape);
  }
}

ValueId GraphCopier::map(ValueId old) {
  if (map_.at(old) >= 0) return map_[old];
  const Value& v = source_.value(old);
  switch (v.role) {
    case Role::Weight: return map_[old] = target_.add_weight(v.name, v.shape, v.dtype);
    case Role::Constant: return map_[old] = target_.add_constant(v.name, v.data);
    default: fail(source_.name(), ": value '", v.name, "' is used before it is computed");
  }
}

ValueId GraphCopier::copy(const Node& node) {
  std::vector<ValueId> inputs;
  for (ValueId in : node.inputs) inputs.push_back(map(in));
  const ValueId out = target_.add_node(node.op, node.name, std::move(inputs), node.attrs);
  map_[node.output] = out;
  return out;
}

void GraphCopier::replace(ValueId old, ValueId replacement) { map_.at(old) = replacement; }

Graph GraphCopier::finish() {
  for (const auto& [name, id] : source_.outputs()) target_.add_output(name, map(id));
  return std::move(target_);
}

std::vector<int> use_counts(const Graph& g) {
  std::vector<int> uses(g.values().size(), 0);
  for (const Node& n : g.nodes())
    for (ValueId in : n.inputs) ++uses[in];
  for (const auto& [name, id] : g.outputs()) ++uses[id];
  return uses;
}

}  // namespace wam
