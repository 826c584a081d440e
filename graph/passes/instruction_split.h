// The instruction's stage, split out of the prologue. Within an episode the instruction (its embeddings, the
// builder's `instruction_inputs`) does not change from call to call, while the state and the observation do.
// Every prologue node that reads the instruction inputs and nothing that depends on the rest (weights and
// constants aside) moves into a graph of its own, `instruction`, whose outputs the prologue then reads as
// inputs; a session runs it only when those inputs change (runtime/engine_runner.cpp).
//
// A row concatenation first: where the prologue concatenates instruction rows with other rows (fastwam's
// context = [text ; proprio token]) and then applies row-local ops (Linear, an elementwise op, a norm over the
// last axis, a broadcast add or multiply), each op is distributed over the pieces,
//   op(concat(a, b)) = concat(op(a), op(b)),
// so that the instruction rows' text MLP and cross-attention K/V depend on the instruction alone. Row i of a
// row-local op reads row i alone, so every row is computed exactly as before (same op, same kernel, one row
// among fewer). An Attention reading the resulting two-part K/V reads them in place (engine/plan.cpp).
//
// Reports "instruction.distributed" (ops split over a concat), "instruction.nodes" (moved) and
// "instruction.outputs". Without instruction inputs, or when nothing depends on them alone, the returned graph
// has no nodes and the prologue is unchanged.
#pragma once

#include <string>
#include <vector>

#include "graph/passes/pass.h"

namespace wam {

Graph run_instruction_split(Graph& prologue, const std::vector<std::string>& instruction_inputs, PassContext& ctx);

}  // namespace wam
