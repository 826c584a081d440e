// The graph IR: a flat list of values (tensors with shape, dtype and role) and nodes in topological order.
// Builders append nodes in execution order; add_node() validates inputs and infers the output's shape and
// dtype from the op's rule, so every graph that exists is well-formed. Each node has one output.
#pragma once

#include <map>
#include <optional>
#include <string>
#include <vector>

#include "base/tensor.h"

namespace wam {

enum class Op : uint8_t {
#define WAM_OP(name, min_inputs, max_inputs, summary) name,
#include "graph/ops.def"
#undef WAM_OP
};

constexpr int kOpCount = 0
#define WAM_OP(name, min_inputs, max_inputs, summary) +1
#include "graph/ops.def"
#undef WAM_OP
    ;

std::string_view op_name(Op op);
std::optional<Op> op_from_name(std::string_view name);

// What a value is: supplied per call (Input), a parameter from the export (Weight), data baked into the
// graph (Constant: RoPE tables, folded values), or computed by a node (Activation).
enum class Role : uint8_t { Input, Weight, Constant, Activation };
std::string_view role_name(Role role);

using ValueId = int;

struct Value {
  std::string name;
  DType dtype = DType::F32;
  Shape shape;
  Role role = Role::Activation;
  int producer = -1;  // node index for activations
  Tensor data;        // constants only
};

// Node attributes: a few named numbers and integer lists, readable in dumps.
struct Attrs {
  std::map<std::string, double> scalars;
  std::map<std::string, std::vector<int64_t>> lists;

  Attrs& set(const std::string& key, double value) { scalars[key] = value; return *this; }
  Attrs& set(const std::string& key, std::vector<int64_t> value) { lists[key] = std::move(value); return *this; }
  double scalar(const std::string& key) const;              // throws if missing
  double scalar_or(const std::string& key, double fallback) const;
  const std::vector<int64_t>& list(const std::string& key) const;
};

struct Node {
  Op op;
  std::string name;
  std::vector<ValueId> inputs;
  ValueId output = -1;
  Attrs attrs;
};

class Graph {
 public:
  explicit Graph(std::string name = "graph") : name_(std::move(name)) {}

  const std::string& name() const { return name_; }

  ValueId add_input(const std::string& name, DType dtype, Shape shape);
  // A parameter; adding the same name twice returns the same value (shared weights), shapes must agree.
  ValueId add_weight(const std::string& name, Shape shape, DType dtype = DType::F32);
  ValueId add_constant(const std::string& name, Tensor data);
  // Appends a node; `name` names its output value. Throws wam::Error if inputs do not fit the op.
  ValueId add_node(Op op, const std::string& name, std::vector<ValueId> inputs, Attrs attrs = {});
  void add_output(const std::string& name, ValueId value);

  const std::vector<Value>& values() const { return values_; }
  const Value& value(ValueId id) const { return values_.at(static_cast<size_t>(id)); }
  Value& value(ValueId id) { return values_.at(static_cast<size_t>(id)); }
  const std::vector<Node>& nodes() const { return nodes_; }
  const std::vector<ValueId>& inputs() const { return inputs_; }
  const std::vector<std::pair<std::string, ValueId>>& outputs() const { return outputs_; }
  ValueId find(const std::string& name) const;  // -1 if absent
  std::vector<ValueId> weights() const;          // in the order they were added

 private:
  ValueId add_value(Value value);

  std::string name_;
  std::vector<Value> values_;
  std::vector<Node> nodes_;
  std::vector<ValueId> inputs_;
  std::vector<std::pair<std::string, ValueId>> outputs_;
  std::map<std::string, ValueId> by_name_;
};

// Ops whose input 1 is a weight the GEMM kernels read packed, as a Linear's [N, K...] flattened to [N, K]: the
// Linears and Conv2d (whose [Co, kh, kw, Ci] is [Co, K] in the order its patches are gathered).
inline bool gemm_op(Op op) {
  return op == Op::Linear || op == Op::LinearGeluTanh || op == Op::LinearGatedResidual || op == Op::Conv2d ||
         op == Op::Conv2dResidual;
}

// Output shape and dtype of `op` applied to `inputs` with `attrs`; the single home of each op's rules.
Value infer_node(Op op, const std::string& name, const std::vector<const Value*>& inputs, const Attrs& attrs);

}  // namespace wam
