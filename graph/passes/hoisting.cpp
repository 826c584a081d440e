#include "graph/passes/hoisting.h"

#include <set>

#include "base/error.h"
#include "graph/passes/dead_code.h"
#include "graph/rewrite.h"

namespace wam {

void run_hoisting(Graph& prologue, Graph& step, PassContext& ctx) {
  // Which step inputs the prologue provides.
  std::map<std::string, ValueId> provided;  // output name -> prologue value
  for (const auto& [name, id] : prologue.outputs()) provided[name] = id;

  // Call-invariant step values: provided inputs, and nodes reading only those, weights and constants.
  std::vector<bool> invariant(step.values().size(), false), dynamic(step.values().size(), false);
  for (ValueId id : step.inputs()) (provided.count(step.value(id).name) ? invariant : dynamic)[id] = true;
  std::vector<const Node*> hoisted;
  for (const Node& node : step.nodes()) {
    bool reads_dynamic = false, reads_invariant = false;
    for (ValueId in : node.inputs) {
      reads_dynamic = reads_dynamic || dynamic[in];
      reads_invariant = reads_invariant || invariant[in];
    }
    if (reads_dynamic) {
      dynamic[node.output] = true;
    } else if (reads_invariant) {
      invariant[node.output] = true;
      hoisted.push_back(&node);
    }  // else it reads weights and constants only: neither
  }
  if (hoisted.empty()) return;

  // Append the hoisted nodes to the prologue, reading its outputs where the step read its inputs.
  GraphCopier pro(prologue, prologue.name());
  for (const Node& node : prologue.nodes()) pro.copy(node);
  Graph& target = pro.target();
  std::map<ValueId, ValueId> in_prologue;  // step value -> prologue value
  for (ValueId id : step.inputs())
    if (auto it = provided.find(step.value(id).name); it != provided.end()) in_prologue[id] = pro.map(it->second);
  auto prologue_value = [&](ValueId id) {
    if (auto it = in_prologue.find(id); it != in_prologue.end()) return it->second;
    const Value& v = step.value(id);
    if (v.role == Role::Weight) return target.add_weight(v.name, v.shape, v.dtype);
    if (v.role == Role::Constant) return target.find(v.name) >= 0 ? target.find(v.name) : target.add_constant(v.name, v.data);
    fail(step.name(), ": hoisting '", v.name, "' reads a value computed in the step");
  };
  for (const Node* node : hoisted) {
    std::vector<ValueId> inputs;
    for (ValueId in : node->inputs) inputs.push_back(prologue_value(in));
    in_prologue[node->output] = target.add_node(node->op, node->name, std::move(inputs), node->attrs);
  }

  // The step reads hoisted values that non-hoisted nodes (or outputs) use as new inputs.
  std::set<ValueId> hoisted_ids;
  for (const Node* node : hoisted) hoisted_ids.insert(node->output);
  std::set<ValueId> crossing;
  for (const Node& node : step.nodes())
    if (!hoisted_ids.count(node.output))
      for (ValueId in : node.inputs)
        if (hoisted_ids.count(in)) crossing.insert(in);
  for (const auto& [name, id] : step.outputs())
    if (hoisted_ids.count(id)) crossing.insert(id);

  GraphCopier st(step, step.name());
  for (ValueId id : crossing) {
    const Value& v = step.value(id);
    st.replace(id, st.target().add_input(v.name, v.dtype, v.shape));
  }
  for (const Node& node : step.nodes())
    if (!hoisted_ids.count(node.output)) st.copy(node);
  Graph new_step = st.finish();
  // Drop step inputs nothing reads any more (the embedded context, once every reader moved).
  const std::vector<int> uses = use_counts(new_step);
  std::vector<std::string> unused_inputs;
  for (ValueId id : new_step.inputs())
    if (uses[id] == 0) unused_inputs.push_back(new_step.value(id).name);
  if (!unused_inputs.empty()) {
    GraphCopier trim(new_step, new_step.name(), unused_inputs);
    for (const Node& node : new_step.nodes()) trim.copy(node);
    new_step = trim.finish();
  }

  // The prologue outputs what the step reads, in the step's input order.
  for (ValueId id : crossing) target.add_output(step.value(id).name, in_prologue.at(id));
  for (const auto& [name, id] : prologue.outputs()) target.add_output(name, pro.map(id));
  prologue = std::move(target);
  std::vector<std::string> needed;
  for (ValueId id : new_step.inputs())
    if (provided.count(new_step.value(id).name) || crossing.count(step.find(new_step.value(id).name)))
      needed.push_back(new_step.value(id).name);
  keep_outputs(prologue, needed, ctx);
  step = std::move(new_step);
  ctx.report["hoisted.nodes"] += static_cast<int64_t>(hoisted.size());
}

}  // namespace wam
