#include "graph/passes/instruction_split.h"

#include <algorithm>
#include <set>

#include "base/error.h"
#include "graph/passes/dead_code.h"
#include "graph/passes/hoisting.h"
#include "graph/rewrite.h"

namespace wam {
namespace {

// What a value depends on: weights and constants only, the instruction only, or something else.
enum class Source : char { fixed, instruction, other };

Source combine(Source a, Source b) {
  if (a == Source::other || b == Source::other) return Source::other;
  return a == Source::instruction || b == Source::instruction ? Source::instruction : Source::fixed;
}

// The source of every value of `g` (which grows: values are looked at as they are added).
class Sources {
 public:
  Sources(const Graph& g, const std::set<std::string>& instruction) : g_(g), instruction_(instruction) {}
  Source of(ValueId id) {
    if (size_t(id) >= known_.size()) known_.resize(g_.values().size(), char(-1));
    if (known_[id] >= 0) return Source(known_[id]);
    const Value& v = g_.value(id);
    Source s = Source::fixed;
    if (v.role == Role::Input) s = instruction_.count(v.name) ? Source::instruction : Source::other;
    else if (v.producer >= 0)
      for (ValueId in : g_.nodes()[size_t(v.producer)].inputs) s = combine(s, of(in));
    known_[id] = char(s);
    return s;
  }

 private:
  const Graph& g_;
  const std::set<std::string>& instruction_;
  std::vector<char> known_;
};

bool fixed_role(const Value& v) { return v.role == Role::Weight || v.role == Role::Constant; }

bool row_concat(const Graph& g, ValueId id) {
  const Value& v = g.value(id);
  if (v.producer < 0 || v.shape.size() < 2) return false;
  const Node& p = g.nodes()[size_t(v.producer)];
  return p.op == Op::Concat && int64_t(p.attrs.scalar("axis")) == 0;
}

const std::vector<ValueId>& pieces_of(const Graph& g, ValueId concat) { return g.nodes()[size_t(g.value(concat).producer)].inputs; }

// Two row concatenations whose pieces have the same rows, one for one (a LoRA side path beside its base
// projection, under --keep-lora): an elementwise op of the two is one per pair of pieces.
bool same_row_split(const Graph& g, ValueId a, ValueId b) {
  if (!row_concat(g, a) || !row_concat(g, b) || g.value(a).shape != g.value(b).shape) return false;
  const std::vector<ValueId>& pa = pieces_of(g, a);
  const std::vector<ValueId>& pb = pieces_of(g, b);
  if (pa.size() != pb.size()) return false;
  for (size_t i = 0; i < pa.size(); ++i)
    if (g.value(pa[i]).shape != g.value(pb[i]).shape) return false;
  return true;
}

constexpr int kBoth = 2;  // distributable_input(): both inputs, piece by piece

// The row concatenation (axis 0) that `node`, with its inputs `in` in `g` (the graph being built), may be
// distributed over, as input `position` (or kBoth), or -1: `node` is row-local in that input, and its other
// inputs do not span the rows.
int distributable_input(const Graph& g, const Node& node, const std::vector<ValueId>& in) {
  auto row_concat = [&](ValueId id) { return wam::row_concat(g, id); };
  auto rest_fixed = [&](size_t from) {
    for (size_t i = from; i < in.size(); ++i)
      if (!fixed_role(g.value(in[i]))) return false;
    return true;
  };
  switch (node.op) {
    case Op::Linear:  // y[r] = x[r] W^T + b; W and b weights
    case Op::RMSNorm:
    case Op::LayerNorm:  // over the last axis, the concat's is the first
      return row_concat(in[0]) && rest_fixed(1) ? 0 : -1;
    case Op::SiLU:
    case Op::GeluTanh:
    case Op::GeluErf:
    case Op::Sigmoid:
    case Op::Affine:
      return row_concat(in[0]) ? 0 : -1;
    case Op::Add:
    case Op::Sub:
    case Op::Mul:
      if (same_row_split(g, in[0], in[1])) return kBoth;
      for (int i = 0; i < 2; ++i) {
        const Shape& mine = g.value(in[size_t(i)]).shape;
        const Shape& other = g.value(in[size_t(1 - i)]).shape;
        // The other operand broadcasts along the rows (fewer dimensions, or one row), and the result has the
        // concat's shape.
        const bool broadcast = other.size() < mine.size() || (other.size() == mine.size() && other[0] == 1);
        if (row_concat(in[size_t(i)]) && broadcast) {
          bool same = true;
          for (size_t d = 0; d < other.size(); ++d) same = same && (other[other.size() - 1 - d] == 1 || other[other.size() - 1 - d] == mine[mine.size() - 1 - d]);
          if (same) return i;
        }
      }
      return -1;
    default:
      return -1;
  }
}

// Distributes row-local ops over row concatenations that mix instruction rows with others, in one pass in
// node order (a chain of such ops moves the concat to its end).
Graph distribute_concats(const Graph& g, const std::set<std::string>& instruction, int64_t& distributed) {
  GraphCopier copier(g, g.name());
  Graph& t = copier.target();
  Sources sources(t, instruction);
  for (const Node& node : g.nodes()) {
    std::vector<ValueId> mapped;
    for (ValueId in : node.inputs) mapped.push_back(copier.map(in));
    const int position = distributable_input(t, node, mapped);
    if (position < 0) {
      copier.copy(node);
      continue;
    }
    // The concatenated inputs (one, or both piece by piece), their pieces copied: adding nodes may move
    // t's node list.
    std::vector<size_t> split = position == kBoth ? std::vector<size_t>{0, 1} : std::vector<size_t>{size_t(position)};
    std::vector<std::vector<ValueId>> pieces;
    for (size_t in : split) pieces.push_back(pieces_of(t, mapped[in]));
    bool instruction_piece = false, other_piece = false;
    for (size_t i = 0; i < pieces[0].size(); ++i) {
      Source s = Source::fixed;
      for (const auto& p : pieces) s = combine(s, sources.of(p[i]));
      instruction_piece = instruction_piece || s == Source::instruction;
      other_piece = other_piece || s == Source::other;
    }
    if (!instruction_piece || !other_piece) {
      copier.copy(node);
      continue;
    }
    std::vector<ValueId> outputs;
    for (size_t i = 0; i < pieces[0].size(); ++i) {
      std::vector<ValueId> inputs = mapped;
      for (size_t j = 0; j < split.size(); ++j) inputs[split[j]] = pieces[j][i];
      outputs.push_back(t.add_node(node.op, cat(node.name, ":rows", i), std::move(inputs), node.attrs));
    }
    copier.replace(node.output, t.add_node(Op::Concat, node.name, std::move(outputs), Attrs().set("axis", 0.0)));
    ++distributed;
  }
  return copier.finish();
}

}  // namespace

Graph run_instruction_split(Graph& prologue, const std::vector<std::string>& instruction_inputs, PassContext& ctx) {
  Graph instruction("instruction");
  std::set<std::string> names;
  for (const std::string& name : instruction_inputs) {
    const ValueId id = prologue.find(name);
    if (id < 0) continue;  // a prologue that does not read it (the passes before dropped it)
    if (prologue.value(id).role != Role::Input) fail(prologue.name(), ": instruction input '", name, "' is not an input");
    names.insert(name);
    const Value& v = prologue.value(id);
    // Passed through, so that the hoisting rule below sees the instruction inputs as "provided".
    instruction.add_output(name, instruction.add_input(name, v.dtype, v.shape));
  }
  if (names.empty()) return Graph("instruction");

  int64_t distributed = 0;
  prologue = distribute_concats(prologue, names, distributed);
  run_dead_code_elimination(prologue, ctx);  // the concats the ops moved out of, which nothing reads now

  // The prologue's nodes that read the instruction alone move into `instruction`: hoisting's rule, with the
  // instruction graph in the role of the prologue and the prologue in the step's.
  PassContext local = ctx;
  local.report.clear();
  run_hoisting(instruction, prologue, local);
  ctx.report["instruction.distributed"] += distributed;
  ctx.report["instruction.nodes"] += local.report["hoisted.nodes"];
  ctx.report["dce.nodes"] += local.report["dce.nodes"];
  if (instruction.nodes().empty()) return Graph("instruction");

  // The passed-through inputs are no outputs: a prologue that still reads an instruction input reads it
  // from the call, as before.
  std::vector<std::string> computed;
  for (const auto& [name, id] : instruction.outputs())
    if (instruction.value(id).role != Role::Input) computed.push_back(name);
  keep_outputs(instruction, computed, ctx);
  ctx.report["instruction.outputs"] += int64_t(computed.size());
  return instruction;
}

}  // namespace wam
