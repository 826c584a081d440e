// The reference executor: runs any graph with plain loops chosen for obvious correctness, not speed
// (reductions accumulate in double). It is the oracle every optimized kernel, pass and plan is tested against.
#pragma once

#include <map>
#include <string>

#include "base/tensor.h"
#include "graph/ir.h"

namespace wam {

// `weights` holds every Role::Weight value of `graph` by name (any float dtype; shapes must match),
// `inputs` every Role::Input (dtype and shape must match). Returns the graph's outputs by name, as F32.
// Throws wam::Error naming the graph and the tensor on a missing or misshapen binding.
TensorMap run_reference(const Graph& graph, const TensorMap& weights, const TensorMap& inputs);

}  // namespace wam
