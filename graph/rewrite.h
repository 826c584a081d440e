// Rebuilding a graph, the way every pass changes one: nodes are copied in order into a new graph, and a
// pass may emit other nodes in place of one. Weights and constants are copied when first used, so whatever a
// rewrite stops using disappears with it.
#pragma once

#include <string>
#include <vector>

#include "graph/ir.h"

namespace wam {

class GraphCopier {
 public:
  // Starts a copy of `source` named `name`; the source's inputs are added in order, except those named in
  // `dropped`, whose uses the pass must replace() before copying a node that reads them.
  GraphCopier(const Graph& source, std::string name, const std::vector<std::string>& dropped = {});

  const Graph& source() const { return source_; }
  Graph& target() { return target_; }

  // The new id of a source value (weights and constants are added on first use).
  ValueId map(ValueId old);
  // Copies `node` with its inputs mapped; returns the new output.
  ValueId copy(const Node& node);
  // From now on, uses of source value `old` read `replacement` (a value of the target graph).
  void replace(ValueId old, ValueId replacement);
  // Copies the source's outputs (mapped) and returns the finished graph.
  Graph finish();

 private:
  const Graph& source_;
  Graph target_;
  std::vector<ValueId> map_;
};

// How many nodes (and graph outputs) read each value of `g`.
std::vector<int> use_counts(const Graph& g);

}  // namespace wam
