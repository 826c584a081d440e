#include "graph/dump.h"

#include <sstream>

namespace wam {
namespace {

std::string attrs_text(const Attrs& attrs) {
  std::ostringstream out;
  for (const auto& [key, value] : attrs.scalars) out << " " << key << "=" << value;
  for (const auto& [key, list] : attrs.lists) out << " " << key << "=" << shape_str(list);
  return out.str();
}

std::string dot_escape(const std::string& text) {
  std::string out;
  for (char ch : text) {
    if (ch == '"' || ch == '\\') out += '\\';
    out += ch;
  }
  return out;
}

}  // namespace

std::string graph_to_text(const Graph& g) {
  std::ostringstream out;
  const GraphStats s = graph_stats(g);
  out << "graph " << g.name() << ": " << s.nodes << " nodes, " << s.inputs << " inputs, " << s.weights << " weights ("
      << s.weight_elements << " parameters), " << s.constants << " constants, " << s.outputs << " outputs\n";
  for (ValueId id : g.inputs()) {
    const Value& v = g.value(id);
    out << "  input    %" << id << " " << v.name << " " << dtype_name(v.dtype) << shape_str(v.shape) << "\n";
  }
  for (const Node& n : g.nodes()) {
    const Value& v = g.value(n.output);
    out << "  %" << n.output << " " << v.name << " " << shape_str(v.shape) << " = " << op_name(n.op) << "(";
    for (size_t i = 0; i < n.inputs.size(); ++i) {
      const Value& in = g.value(n.inputs[i]);
      out << (i ? ", " : "") << (in.role == Role::Weight ? "@" : in.role == Role::Constant ? "$" : "%");
      if (in.role == Role::Activation) out << n.inputs[i];
      else out << in.name;
    }
    out << ")" << attrs_text(n.attrs) << "\n";
  }
  for (const auto& [name, id] : g.outputs()) out << "  output   " << name << " = %" << id << "\n";
  return out.str();
}

std::string graph_to_dot(const Graph& g) {
  std::ostringstream out;
  out << "digraph \"" << dot_escape(g.name()) << "\" {\n  rankdir=TB;\n  node [fontname=\"monospace\", fontsize=10];\n";
  for (ValueId id : g.inputs())
    out << "  v" << id << " [shape=oval, label=\"" << dot_escape(g.value(id).name) << "\\n" << shape_str(g.value(id).shape) << "\"];\n";
  for (const Node& n : g.nodes()) {
    out << "  v" << n.output << " [shape=box, label=\"" << op_name(n.op) << "\\n" << dot_escape(n.name) << "\\n"
        << shape_str(g.value(n.output).shape) << "\"];\n";
    for (ValueId in : n.inputs) {
      const Value& v = g.value(in);
      if (v.role == Role::Weight || v.role == Role::Constant) continue;  // parameters are listed in the node label
      out << "  v" << in << " -> v" << n.output << ";\n";
    }
  }
  for (const auto& [name, id] : g.outputs()) {
    out << "  out_" << id << " [shape=oval, style=bold, label=\"" << dot_escape(name) << "\"];\n";
    out << "  v" << id << " -> out_" << id << ";\n";
  }
  out << "}\n";
  return out.str();
}

GraphStats graph_stats(const Graph& g) {
  GraphStats s;
  s.nodes = g.nodes().size();
  s.inputs = g.inputs().size();
  s.outputs = g.outputs().size();
  for (const Value& v : g.values()) {
    if (v.role == Role::Weight) {
      ++s.weights;
      s.weight_elements += numel(v.shape);
    }
    if (v.role == Role::Constant) ++s.constants;
  }
  return s;
}

}  // namespace wam
