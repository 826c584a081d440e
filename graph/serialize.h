// Graphs as JSON, for the bundle's manifest. A graph is written as its values and nodes in order; reading
// replays them through the Graph API, so a loaded graph is validated by the same shape rules as a built one.
// Weights and constants are written by name: `tensor_of(value)` says which file tensor holds a constant.
#pragma once

#include <functional>
#include <nlohmann/json.hpp>
#include <string>

#include "graph/ir.h"

namespace wam {

// `constant_tensor(id)` names the file tensor that holds constant value `id`.
nlohmann::json graph_to_json(const Graph& graph, const std::function<std::string(ValueId)>& constant_tensor);
// `load_constant(tensor_name)` returns the constant's data. Throws wam::Error naming the graph and the field.
Graph graph_from_json(const nlohmann::json& json, const std::function<Tensor(const std::string&)>& load_constant);

}  // namespace wam
