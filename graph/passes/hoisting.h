// Call-invariant hoisting: a node of the step that reads only what the prologue provides (the embedded
// context, the video K/V, the context mask), weights and constants — never x, t or r — computes the same value
// at every denoising step of a call. Such nodes (every layer's cross-attention K/V, with their LoRA side
// paths) move into the prologue, which outputs them under their value names; the step reads them as inputs.
// Prologue outputs the step no longer reads are dropped, with the prologue nodes only they needed.
// Nodes that read weights and constants alone stay (constant folding owns those). Reports "hoisted.nodes".
#pragma once

#include "graph/passes/pass.h"

namespace wam {

void run_hoisting(Graph& prologue, Graph& step, PassContext& ctx);

}  // namespace wam
