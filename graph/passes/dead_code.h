// Dead-code elimination and common-subexpression elimination. DCE keeps the nodes that some graph output
// needs and drops the rest (the video expert's head when only the K/V are wanted, the last layer's unused
// outputs, the time MLPs once folded). CSE merges nodes with the same op, inputs and attributes, and
// constants with identical data, keeping the first. Outputs and their names are kept as they are.
#pragma once

#include <string>
#include <vector>

#include "graph/passes/pass.h"

namespace wam {

void run_dead_code_elimination(Graph& graph, PassContext& ctx);
void run_cse(Graph& graph, PassContext& ctx);
// Keeps only the named outputs (the rest become dead), then runs DCE.
void keep_outputs(Graph& graph, const std::vector<std::string>& names, PassContext& ctx);

}  // namespace wam
