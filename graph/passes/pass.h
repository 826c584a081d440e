// What every compiler pass shares. A pass is one file with one entry point `run_<pass>(Graph&, PassContext&)`
// that replaces the graph with a rewritten one; graph/pipeline.cpp is the only place that orders them.
#pragma once

#include <functional>
#include <map>
#include <memory>
#include <set>
#include <string>

#include "base/tensor.h"
#include "graph/derived_weights.h"
#include "graph/ir.h"

namespace wam {

// Evaluates a graph (the reference executor, injected by the caller so graph/ does not depend on engine/).
using Evaluator = std::function<TensorMap(const Graph& graph, const TensorMap& weights, const TensorMap& inputs)>;

struct PassContext {
  const TensorMap* weights = nullptr;  // the given weights, by name (views of the export's files)
  // The weights passes derive (LoRA-fused, merged), as recipes computed when read; shared by copies.
  std::shared_ptr<DerivedWeights> derived = std::make_shared<DerivedWeights>();
  Evaluator evaluate;             // needed by passes that compute values (folding, LoRA fusion checks)
  std::map<std::string, int64_t> report;  // counts a pass wants known ("lora.applied", "folded.nodes", ...)

  // The one way a pass reads a weight's values: a given one, or a derived one computed now (not kept).
  Tensor weight(const std::string& name) const { return derived->resolve(name, *weights); }
  // Every weight `graph` reads, resolved now: for tests on small models (derived ones are fp32 copies).
  TensorMap resolve_weights(const Graph& graph) const {
    std::set<std::string> names;
    for (ValueId id : graph.weights()) names.insert(graph.value(id).name);
    return derived->resolve_all(names, *weights);
  }
};

}  // namespace wam
