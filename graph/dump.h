// Human-readable views of a graph: a text listing (one line per value and node) and Graphviz DOT.
#pragma once

#include <string>

#include "graph/ir.h"

namespace wam {

std::string graph_to_text(const Graph& graph);
std::string graph_to_dot(const Graph& graph);

struct GraphStats {
  size_t nodes = 0, inputs = 0, weights = 0, constants = 0, outputs = 0;
  int64_t weight_elements = 0;
};
GraphStats graph_stats(const Graph& graph);

}  // namespace wam
