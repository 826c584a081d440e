#include "graph/serialize.h"

#include "base/error.h"

namespace wam {

using nlohmann::json;

json graph_to_json(const Graph& g, const std::function<std::string(ValueId)>& constant_tensor) {
  json values = json::array();
  for (ValueId id = 0; id < ValueId(g.values().size()); ++id) {
    const Value& v = g.value(id);
    if (v.role == Role::Activation) {
      values.push_back(nullptr);  // defined by its node
      continue;
    }
    json j = {{"name", v.name}, {"role", std::string(role_name(v.role))}, {"dtype", std::string(dtype_name(v.dtype))}, {"shape", v.shape}};
    if (v.role == Role::Constant) j["tensor"] = constant_tensor(id);
    values.push_back(std::move(j));
  }
  json nodes = json::array();
  for (const Node& n : g.nodes())
    nodes.push_back({{"op", std::string(op_name(n.op))}, {"name", n.name}, {"inputs", n.inputs}, {"output", n.output},
                     {"scalars", n.attrs.scalars}, {"lists", n.attrs.lists}});
  json outputs = json::array();
  for (const auto& [name, id] : g.outputs()) outputs.push_back({name, id});
  return {{"name", g.name()}, {"values", values}, {"nodes", nodes}, {"outputs", outputs}};
}

Graph graph_from_json(const json& j, const std::function<Tensor(const std::string&)>& load_constant) {
  const std::string name = j.value("name", std::string("graph"));
  return with_context("graph '" + name + "'", [&] {
   try {
    Graph g(name);
    const json& values = j.at("values");
    const json& nodes = j.at("nodes");
    if (!values.is_array() || !nodes.is_array()) fail("values and nodes must be arrays");
    // Values and nodes are replayed in id order: a node's output id must be the next value id.
    size_t next_node = 0;
    for (size_t id = 0; id < values.size(); ++id) {
      const json& v = values[id];
      if (v.is_null()) {
        if (next_node >= nodes.size()) fail("value ", id, " has no node");
        const json& n = nodes[next_node++];
        if (n.at("output").get<size_t>() != id) fail("node '", n.at("name").get<std::string>(), "' out of order");
        const std::optional<Op> op = op_from_name(n.at("op").get<std::string>());
        if (!op) fail("unknown op '", n.at("op").get<std::string>(), "'");
        Attrs attrs;
        attrs.scalars = n.at("scalars").get<std::map<std::string, double>>();
        attrs.lists = n.at("lists").get<std::map<std::string, std::vector<int64_t>>>();
        g.add_node(*op, n.at("name").get<std::string>(), n.at("inputs").get<std::vector<ValueId>>(), attrs);
        continue;
      }
      const std::string role = v.at("role").get<std::string>();
      const auto dtype = dtype_from_name(v.at("dtype").get<std::string>());
      if (!dtype) fail("value '", v.at("name").get<std::string>(), "': unknown dtype");
      const Shape shape = v.at("shape").get<Shape>();
      const std::string value_name = v.at("name").get<std::string>();
      if (role == "input") g.add_input(value_name, *dtype, shape);
      else if (role == "weight") g.add_weight(value_name, shape, *dtype);
      else if (role == "constant") {
        Tensor data = load_constant(v.at("tensor").get<std::string>());
        if (data.shape() != shape) fail("constant '", value_name, "': tensor has shape ", shape_str(data.shape()), ", expected ", shape_str(shape));
        g.add_constant(value_name, data);
      } else {
        fail("value '", value_name, "': unknown role '", role, "'");
      }
    }
    if (next_node != nodes.size()) fail(nodes.size() - next_node, " nodes without a value");
    for (const json& o : j.at("outputs")) g.add_output(o.at(0).get<std::string>(), o.at(1).get<ValueId>());
    return g;
   } catch (const json::exception& e) {
    fail("malformed: ", e.what());
   }
  });
}

}  // namespace wam
