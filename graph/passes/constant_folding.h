// Constant folding: every node whose inputs are all known ahead of the call (constants, or weights together
// with at least one constant) is evaluated once and becomes a constant. Weight-only nodes are left alone so
// that folding never duplicates a parameter. Inputs named in `bind` are first replaced by those constants:
// binding the step's `t` and `r` folds everything that depends only on the interval (the time and interval
// embeddings, every block's `modulation + time_projection(e)`). Values keep their names; nothing else moves.
#pragma once

#include "graph/passes/pass.h"

namespace wam {

void run_constant_folding(Graph& graph, PassContext& ctx, const TensorMap& bind = {});

}  // namespace wam
