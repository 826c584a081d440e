// Weight layout folding: a chain of Slice, Reshape and Transpose nodes that reads one weight and nothing else (a
// checkpoint tensor stored in another layout than its reader needs: Motus's einsum q/k/v [3, N, C, d], read as three
// Linear weights [N d, C], docs/motus.md) becomes a derived weight (graph/derived_weights.h): a recipe that computes
// rows of the re-laid-out tensor from the original's, so that the GEMM kernels pack it as they pack any weight and no
// step moves weights at run time. The chain's value that other nodes (or the outputs) read becomes a Weight of the
// same name and shape; the chain's nodes go. A layout node reading an activation, an input or a constant is left
// alone. Values keep their names. Reports "layout.weights", the derived weights made.
#pragma once

#include "graph/passes/pass.h"

namespace wam {

void run_weight_layout(Graph& graph, PassContext& ctx);

}  // namespace wam
