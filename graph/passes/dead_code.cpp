#include "graph/passes/dead_code.h"

#include <algorithm>
#include <cstring>
#include <map>
#include <tuple>

#include "base/error.h"
#include "graph/rewrite.h"

namespace wam {
namespace {

// Copies the nodes `outputs` need, and those outputs.
Graph prune(const Graph& graph, const std::vector<std::pair<std::string, ValueId>>& outputs, int64_t& removed) {
  std::vector<bool> live(graph.values().size(), false);
  for (const auto& [name, id] : outputs) live[id] = true;
  const auto& nodes = graph.nodes();
  for (size_t i = nodes.size(); i-- > 0;)
    if (live[nodes[i].output])
      for (ValueId in : nodes[i].inputs) live[in] = true;
  GraphCopier copier(graph, graph.name());
  for (const Node& node : nodes) {
    if (live[node.output]) copier.copy(node);
    else ++removed;
  }
  for (const auto& [name, id] : outputs) copier.target().add_output(name, copier.map(id));
  return std::move(copier.target());
}

}  // namespace

void run_dead_code_elimination(Graph& graph, PassContext& ctx) {
  int64_t removed = 0;
  graph = prune(graph, graph.outputs(), removed);
  ctx.report["dce.nodes"] += removed;
}

void keep_outputs(Graph& graph, const std::vector<std::string>& names, PassContext& ctx) {
  std::vector<std::pair<std::string, ValueId>> kept;
  for (const std::string& name : names) {
    auto it = std::find_if(graph.outputs().begin(), graph.outputs().end(), [&](const auto& o) { return o.first == name; });
    if (it == graph.outputs().end()) fail(graph.name(), ": no output named '", name, "'");
    kept.push_back(*it);
  }
  int64_t removed = 0;
  graph = prune(graph, kept, removed);
  ctx.report["dce.nodes"] += removed;
}

void run_cse(Graph& graph, PassContext& ctx) {
  GraphCopier copier(graph, graph.name());
  int64_t merged = 0;
  // Constants with the same dtype, shape and bytes become one (RoPE tables built twice, repeated scalars).
  std::vector<ValueId> distinct;
  for (ValueId id = 0; id < static_cast<ValueId>(graph.values().size()); ++id) {
    const Value& v = graph.value(id);
    if (v.role != Role::Constant) continue;
    auto same = [&](ValueId other) {
      const Value& o = graph.value(other);
      return o.data.dtype() == v.data.dtype() && o.shape == v.shape && std::memcmp(o.data.data(), v.data.data(), v.data.nbytes()) == 0;
    };
    auto it = std::find_if(distinct.begin(), distinct.end(), same);
    if (it == distinct.end()) {
      distinct.push_back(id);
    } else {
      copier.replace(id, copier.map(*it));
      ++merged;
    }
  }
  using Key = std::tuple<Op, std::vector<ValueId>, std::map<std::string, double>, std::map<std::string, std::vector<int64_t>>>;
  std::map<Key, ValueId> seen;
  for (const Node& node : graph.nodes()) {
    std::vector<ValueId> inputs;
    for (ValueId in : node.inputs) inputs.push_back(copier.map(in));
    Key key{node.op, inputs, node.attrs.scalars, node.attrs.lists};
    if (auto it = seen.find(key); it != seen.end()) {
      copier.replace(node.output, it->second);
      ++merged;
      continue;
    }
    seen.emplace(std::move(key), copier.copy(node));
  }
  graph = copier.finish();
  ctx.report["cse.merged"] += merged;
}

}  // namespace wam
