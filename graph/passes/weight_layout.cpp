#include "graph/passes/weight_layout.h"

#include <algorithm>
#include <limits>
#include <optional>

#include "base/error.h"
#include "graph/rewrite.h"

namespace wam {
namespace {

bool layout_op(Op op) { return op == Op::Slice || op == Op::Reshape || op == Op::Transpose; }

// One layout node: how an element of its output is found in its input.
struct Step {
  Op op;
  Shape in, out;
  std::vector<int64_t> perm;  // Transpose
  int64_t axis = 0, start = 0;  // Slice
};

// A value computed from one weight by layout nodes alone: the weight and the steps from it, in order.
struct Layout {
  std::string source;
  Shape source_shape;
  std::vector<Step> steps;
};

void unravel(int64_t flat, const Shape& shape, std::vector<int64_t>& index) {
  index.resize(shape.size());
  for (size_t d = shape.size(); d-- > 0;) index[d] = flat % shape[d], flat /= shape[d];
}

int64_t ravel(const std::vector<int64_t>& index, const Shape& shape) {
  int64_t flat = 0;
  for (size_t d = 0; d < shape.size(); ++d) flat = flat * shape[d] + index[d];
  return flat;
}

// The flat index in the source weight of element `flat` of the layout's value.
int64_t source_index(const Layout& layout, int64_t flat, std::vector<int64_t>& index, std::vector<int64_t>& moved) {
  for (auto s = layout.steps.rbegin(); s != layout.steps.rend(); ++s) {
    if (s->op == Op::Reshape) continue;  // the same elements in the same order
    unravel(flat, s->out, index);
    if (s->op == Op::Slice) {
      index[size_t(s->axis)] += s->start;
      flat = ravel(index, s->in);
    } else {  // Transpose: out[i] = in[i permuted], out.shape[d] = in.shape[perm[d]]
      moved.assign(s->in.size(), 0);
      for (size_t d = 0; d < index.size(); ++d) moved[size_t(s->perm[d])] = index[d];
      flat = ravel(moved, s->in);
    }
  }
  return flat;
}

// Rows [begin, end) of the layout's value: each element read from the rows of the source weight it comes from.
Tensor compute_rows(const Layout& layout, const Shape& shape, const DerivedWeights::Resolver& get, int64_t begin, int64_t end) {
  const int64_t width = numel(shape) / shape[0], source_width = numel(layout.source_shape) / layout.source_shape[0];
  std::vector<int64_t> index, moved;
  int64_t lo = std::numeric_limits<int64_t>::max(), hi = -1;  // the source rows the block reads
  for (int64_t i = begin * width; i < end * width; ++i) {
    const int64_t row = source_index(layout, i, index, moved) / source_width;
    lo = std::min(lo, row), hi = std::max(hi, row);
  }
  Shape out_shape = shape;
  out_shape[0] = end - begin;
  Tensor out = Tensor::zeros(DType::F32, out_shape);
  if (hi < 0) return out;  // no rows
  const std::vector<float> source = get(layout.source, lo, hi + 1).to_f32();
  float* dst = out.mutable_data_as<float>();
  for (int64_t i = begin * width; i < end * width; ++i) dst[i - begin * width] = source[size_t(source_index(layout, i, index, moved) - lo * source_width)];
  return out;
}

}  // namespace

void run_weight_layout(Graph& graph, PassContext& ctx) {
  std::vector<int> layout_readers(graph.values().size(), 0), uses = use_counts(graph);
  std::vector<std::optional<Layout>> layout(graph.values().size());
  for (const Node& n : graph.nodes()) {
    if (!layout_op(n.op)) continue;
    const ValueId in = n.inputs[0];
    const Value& v = graph.value(in);
    if (!layout[in] && v.role != Role::Weight) continue;
    Layout l = layout[in] ? *layout[in] : Layout{v.name, v.shape, {}};
    Step s{n.op, v.shape, graph.value(n.output).shape, {}, 0, 0};
    if (n.op == Op::Transpose) s.perm = n.attrs.list("perm");
    if (n.op == Op::Slice) {
      s.axis = int64_t(n.attrs.scalar("axis"));
      if (s.axis < 0) s.axis += int64_t(v.shape.size());
      s.start = int64_t(n.attrs.scalar("start"));
    }
    l.steps.push_back(std::move(s));
    layout[n.output] = std::move(l);
    ++layout_readers[in];
  }
  if (std::none_of(layout.begin(), layout.end(), [](const auto& l) { return l.has_value(); })) return;

  DerivedWeights& derived = *ctx.derived;
  GraphCopier copier(graph, graph.name());
  int64_t made = 0;
  for (const Node& n : graph.nodes()) {
    if (!layout[n.output]) {
      copier.copy(n);
      continue;
    }
    // Read by something other than the chain (a Linear, an output): it becomes a weight of its own.
    if (uses[n.output] == layout_readers[n.output]) continue;
    const Value& v = graph.value(n.output);
    if (!derived.contains(v.name)) {
      const Layout l = *layout[n.output];
      const Shape shape = v.shape;
      derived.add(v.name, {shape, {l.source}, [l, shape](const DerivedWeights::Resolver& get, int64_t begin, int64_t end) {
                             return compute_rows(l, shape, get, begin, end);
                           }});
      ++made;
    }
    copier.replace(n.output, copier.target().add_weight(v.name, v.shape));
  }
  graph = copier.finish();
  ctx.report["layout.weights"] += made;
}

}  // namespace wam
