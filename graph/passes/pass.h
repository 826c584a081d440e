// What every compiler pass shares. A pass is one file with one entry point `run_<pass>(Graph&, PassContext&)`
// that replaces the graph with a rewritten one; graph/pipeline.cpp is the only place that orders them.
#pragma once

#include <functional>
#include <map>
#include <string>

#include "base/tensor.h"
#include "graph/ir.h"

namespace wam {

// Evaluates a graph (the reference executor, injected by the caller so graph/ does not depend on engine/).
using Evaluator = std::function<TensorMap(const Graph& graph, const TensorMap& weights, const TensorMap& inputs)>;

struct PassContext {
  TensorMap* weights = nullptr;   // by name; passes may add tensors they create (fused weights)
  Evaluator evaluate;             // needed by passes that compute values (folding, LoRA fusion checks)
  std::map<std::string, int64_t> report;  // counts a pass wants known ("lora.applied", "folded.nodes", ...)
};

}  // namespace wam
