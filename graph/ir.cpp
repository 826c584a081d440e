#include "graph/ir.h"

#include <algorithm>

#include "base/error.h"

namespace wam {

std::string_view op_name(Op op) {
  static constexpr std::string_view kNames[] = {
#define WAM_OP(name, min_inputs, max_inputs, summary) #name,
#include "graph/ops.def"
#undef WAM_OP
  };
  return kNames[static_cast<size_t>(op)];
}

std::optional<Op> op_from_name(std::string_view name) {
  for (int i = 0; i < kOpCount; ++i)
    if (op_name(static_cast<Op>(i)) == name) return static_cast<Op>(i);
  return std::nullopt;
}

std::string_view role_name(Role role) {
  switch (role) {
    case Role::Input: return "input";
    case Role::Weight: return "weight";
    case Role::Constant: return "constant";
    case Role::Activation: return "activation";
  }
  return "?";
}

double Attrs::scalar(const std::string& key) const {
  auto it = scalars.find(key);
  if (it == scalars.end()) fail("missing attribute '", key, "'");
  return it->second;
}

double Attrs::scalar_or(const std::string& key, double fallback) const {
  auto it = scalars.find(key);
  return it == scalars.end() ? fallback : it->second;
}

const std::vector<int64_t>& Attrs::list(const std::string& key) const {
  auto it = lists.find(key);
  if (it == lists.end()) fail("missing attribute '", key, "'");
  return it->second;
}

namespace {

struct OpArity {
  int min_inputs, max_inputs;
};

OpArity arity(Op op) {
  static constexpr OpArity kArity[] = {
#define WAM_OP(name, min_inputs, max_inputs, summary) {min_inputs, max_inputs},
#include "graph/ops.def"
#undef WAM_OP
  };
  return kArity[static_cast<size_t>(op)];
}

Shape broadcast(const Shape& a, const Shape& b) {
  Shape out(std::max(a.size(), b.size()));
  for (size_t i = 0; i < out.size(); ++i) {
    const int64_t da = i < out.size() - a.size() ? 1 : a[i - (out.size() - a.size())];
    const int64_t db = i < out.size() - b.size() ? 1 : b[i - (out.size() - b.size())];
    if (da != db && da != 1 && db != 1) fail("shapes ", shape_str(a), " and ", shape_str(b), " do not broadcast");
    out[i] = da == 1 ? db : da;
  }
  return out;
}

int64_t normalize_axis(int64_t axis, size_t rank) {
  const int64_t r = static_cast<int64_t>(rank);
  if (axis < -r || axis >= r) fail("axis ", axis, " out of range for rank ", r);
  return axis < 0 ? axis + r : axis;
}

void require(bool ok, const std::string& what) {
  if (!ok) throw Error(what);
}

}  // namespace

Value infer_node(Op op, const std::string& name, const std::vector<const Value*>& in, const Attrs& attrs) {
  Value out;
  out.name = name;
  out.role = Role::Activation;
  out.dtype = DType::F32;
  const auto& s0 = in[0]->shape;
  switch (op) {
    case Op::Linear: {
      const Shape& w = in[1]->shape;
      require(w.size() >= 2 && !s0.empty(), "Linear needs x of rank >= 1 and a weight of rank >= 2");
      const int64_t k = numel(Shape(w.begin() + 1, w.end()));
      require(s0.back() == k, cat("Linear: x has ", s0.back(), " features, weight ", shape_str(w), " expects ", k));
      if (in.size() == 3) require(in[2]->shape == Shape{w[0]}, cat("Linear: bias ", shape_str(in[2]->shape), " for ", w[0], " outputs"));
      out.shape = s0;
      out.shape.back() = w[0];
      break;
    }
    case Op::Add:
    case Op::Sub:
    case Op::Mul:
      out.shape = broadcast(s0, in[1]->shape);
      break;
    case Op::Affine:
    case Op::SiLU:
    case Op::GeluTanh:
    case Op::GeluErf:
    case Op::Sigmoid:
      out.shape = s0;
      break;
    case Op::LayerNorm:
    case Op::RMSNormSiLU:
    case Op::RMSNorm: {
      require(!s0.empty(), "norm needs rank >= 1");
      for (size_t i = 1; i < in.size(); ++i)
        require(in[i]->shape == Shape{s0.back()}, cat(op_name(op), ": parameter ", shape_str(in[i]->shape), " for width ", s0.back()));
      attrs.scalar("eps");
      out.shape = s0;
      break;
    }
    case Op::Attention: {
      const int64_t heads = static_cast<int64_t>(attrs.scalar("heads"));
      const int64_t head_dim = static_cast<int64_t>(attrs.scalar("head_dim"));
      const Shape& k = in[1]->shape;
      const Shape& v = in[2]->shape;
      require(s0.size() == 2 && k.size() == 2 && v.size() == 2, "Attention: q, k, v must be [tokens, heads*head_dim]");
      require(s0[1] == heads * head_dim && k[1] == heads * head_dim && v[1] == heads * head_dim,
              cat("Attention: widths q ", s0[1], ", k ", k[1], ", v ", v[1], " vs heads*head_dim ", heads * head_dim));
      require(k[0] == v[0], "Attention: k and v token counts differ");
      if (in.size() == 4) {
        const Shape& m = in[3]->shape;
        require(in[3]->dtype == DType::U8, "Attention: mask must be U8");
        require(m == Shape{k[0]} || m == Shape{s0[0], k[0]}, cat("Attention: mask ", shape_str(m), " for ", s0[0], " queries, ", k[0], " keys"));
      }
      out.shape = s0;
      break;
    }
    case Op::Rope: {
      const int64_t heads = static_cast<int64_t>(attrs.scalar("heads"));
      // heads > 0 first: `%` by zero was a SIGFPE instead of an error (tests/graph/ir_test.cpp).
      require(heads > 0 && s0.size() == 2 && s0[1] % (2 * heads) == 0, cat("Rope: x ", shape_str(s0), " for ", heads, " heads"));
      const Shape table{s0[0], s0[1] / heads / 2};
      require(in[1]->shape == table && in[2]->shape == table, cat("Rope: tables must be ", shape_str(table)));
      out.shape = s0;
      break;
    }
    case Op::Concat: {
      const int64_t axis = normalize_axis(static_cast<int64_t>(attrs.scalar("axis")), s0.size());
      out.shape = s0;
      out.dtype = in[0]->dtype;  // F32 values, or U8 masks joined (the keys of streams in one attention)
      require(out.dtype == DType::F32 || out.dtype == DType::U8, cat("Concat: ", dtype_name(out.dtype), " values"));
      for (size_t i = 1; i < in.size(); ++i) {
        const Shape& s = in[i]->shape;
        require(in[i]->dtype == out.dtype, cat("Concat: input ", i, " is ", dtype_name(in[i]->dtype), ", input 0 ", dtype_name(out.dtype)));
        require(s.size() == s0.size(), "Concat: ranks differ");
        for (size_t d = 0; d < s.size(); ++d)
          if (static_cast<int64_t>(d) != axis) require(s[d] == s0[d], cat("Concat: ", shape_str(s), " vs ", shape_str(s0)));
        out.shape[axis] += s[axis];
      }
      break;
    }
    case Op::Slice: {
      const int64_t axis = normalize_axis(static_cast<int64_t>(attrs.scalar("axis")), s0.size());
      const int64_t start = static_cast<int64_t>(attrs.scalar("start"));
      const int64_t length = static_cast<int64_t>(attrs.scalar("length"));
      require(start >= 0 && length >= 0 && start + length <= s0[axis], cat("Slice: [", start, ", +", length, ") out of ", s0[axis]));
      out.shape = s0;
      out.shape[axis] = length;
      break;
    }
    case Op::Reshape: {
      const auto& shape = attrs.list("shape");
      // Negative dims whose product matched used to pass (numel() assumes validated shapes).
      require(std::all_of(shape.begin(), shape.end(), [](int64_t d) { return d >= 0; }) && numel(shape) == numel(s0),
              cat("Reshape: ", shape_str(s0), " to ", shape_str(shape)));
      out.shape = shape;
      break;
    }
    case Op::Sinusoid: {
      const int64_t dim = static_cast<int64_t>(attrs.scalar("dim"));
      attrs.scalar("scale");
      require(s0 == Shape{1} && dim > 0 && dim % 2 == 0, "Sinusoid: t must be [1] and dim even");
      out.shape = {dim};
      break;
    }
    case Op::Patchify: {
      const auto& p = attrs.list("patch");
      require(s0.size() == 4 && p.size() == 3, "Patchify: x must be [C, F, H, W] and patch 3 numbers");
      // A zero patch size reached `%` by zero (SIGFPE) instead of an error.
      require(p[0] > 0 && p[1] > 0 && p[2] > 0, cat("Patchify: patch ", shape_str(p), " must be positive"));
      require(s0[1] % p[0] == 0 && s0[2] % p[1] == 0 && s0[3] % p[2] == 0, cat("Patchify: ", shape_str(s0), " not divisible by patch"));
      out.shape = {(s0[1] / p[0]) * (s0[2] / p[1]) * (s0[3] / p[2]), s0[0] * p[0] * p[1] * p[2]};
      break;
    }
    case Op::ReduceMean:
    case Op::ReduceRms: {
      const int64_t axis = normalize_axis(static_cast<int64_t>(attrs.scalar("axis")), s0.size());
      out.shape = s0;
      out.shape.erase(out.shape.begin() + axis);
      break;
    }
    case Op::LinearGeluTanh:
    case Op::LinearGatedResidual: {
      const Shape& w = in[1]->shape;
      require(w.size() >= 2 && !s0.empty(), cat(op_name(op), " needs x of rank >= 1 and a weight of rank >= 2"));
      require(s0.back() == numel(Shape(w.begin() + 1, w.end())), cat(op_name(op), ": x width ", s0.back(), " vs weight ", shape_str(w)));
      require(in[2]->shape == Shape{w[0]}, cat(op_name(op), ": bias ", shape_str(in[2]->shape), " for ", w[0], " outputs"));
      out.shape = s0;
      out.shape.back() = w[0];
      if (op == Op::LinearGatedResidual) {
        require(in[3]->shape == out.shape, cat("LinearGatedResidual: residual ", shape_str(in[3]->shape), " vs output ", shape_str(out.shape)));
        require(in[4]->shape == Shape{w[0]}, cat("LinearGatedResidual: gate ", shape_str(in[4]->shape), " for ", w[0], " outputs"));
      }
      break;
    }
    case Op::LayerNormScaleShift: {
      require(!s0.empty() && in[1]->shape == Shape{s0.back()} && in[2]->shape == Shape{s0.back()},
              cat("LayerNormScaleShift: mul and add must be [", s0.empty() ? 0 : s0.back(), "]"));
      attrs.scalar("eps");
      out.shape = s0;
      break;
    }
    case Op::RMSNormRope: {
      const int64_t heads = static_cast<int64_t>(attrs.scalar("heads"));
      attrs.scalar("eps");
      require(heads > 0 && s0.size() == 2 && s0[1] % (2 * heads) == 0 && in[1]->shape == Shape{s0[1]}, cat("RMSNormRope: x ", shape_str(s0), " weight ", shape_str(in[1]->shape)));
      const Shape table{s0[0], s0[1] / heads / 2};
      require(in[2]->shape == table && in[3]->shape == table, cat("RMSNormRope: tables must be ", shape_str(table)));
      out.shape = s0;
      break;
    }
    case Op::Conv2d: {
      const Shape& w = in[1]->shape;
      const int64_t stride = static_cast<int64_t>(attrs.scalar("stride"));
      const auto& pad = attrs.list("pad");
      require(s0.size() == 3 && w.size() == 4 && w[3] == s0[2],
              cat("Conv2d: x ", shape_str(s0), " must be [H, W, Ci] and w ", shape_str(w), " [Co, kh, kw, Ci]"));
      require(stride > 0 && pad.size() == 4 && std::all_of(pad.begin(), pad.end(), [](int64_t p) { return p >= 0; }),
              "Conv2d: stride must be positive and pad 4 non-negative numbers");
      const int64_t h = s0[0] + pad[0] + pad[2] - w[1], wd = s0[1] + pad[1] + pad[3] - w[2];
      require(w[1] > 0 && w[2] > 0 && h >= 0 && wd >= 0, cat("Conv2d: kernel ", shape_str(w), " larger than padded x ", shape_str(s0)));
      if (in.size() == 3) require(in[2]->shape == Shape{w[0]}, cat("Conv2d: bias ", shape_str(in[2]->shape), " for ", w[0], " outputs"));
      out.shape = {h / stride + 1, wd / stride + 1, w[0]};
      break;
    }
    case Op::Conv2dResidual: {
      const Value conv = infer_node(Op::Conv2d, name, {in[0], in[1], in[2]}, attrs);
      require(in[3]->shape == conv.shape, cat("Conv2dResidual: residual ", shape_str(in[3]->shape), " vs output ", shape_str(conv.shape)));
      out.shape = conv.shape;
      break;
    }
    case Op::AvgPool2d: {
      const int64_t k = static_cast<int64_t>(attrs.scalar("kernel"));
      require(s0.size() == 3 && k > 0 && s0[0] % k == 0 && s0[1] % k == 0,
              cat("AvgPool2d: x ", shape_str(s0), " must be [H, W, C] with H and W multiples of the kernel ", k));
      out.shape = {s0[0] / k, s0[1] / k, s0[2]};
      break;
    }
    case Op::Transpose: {
      const auto& perm = attrs.list("perm");
      std::vector<bool> seen(s0.size(), false);
      bool ok = perm.size() == s0.size();
      for (int64_t p : perm) {
        ok = ok && p >= 0 && p < int64_t(s0.size()) && !seen[size_t(p)];
        if (ok) seen[size_t(p)] = true;
      }
      require(ok, cat("Transpose: perm ", shape_str(perm), " is not a permutation of ", s0.size(), " axes"));
      out.shape.clear();
      for (int64_t p : perm) out.shape.push_back(s0[size_t(p)]);
      break;
    }
    case Op::MaskedMean: {
      require(s0.size() == 2 && in[1]->shape == Shape{s0[0]} && in[1]->dtype == DType::U8, "MaskedMean: x [T, C] with U8 mask [T]");
      out.shape = {s0[1]};
      break;
    }
  }
  return out;
}

ValueId Graph::add_value(Value value) {
  if (by_name_.count(value.name)) fail(name_, ": value name '", value.name, "' used twice");
  const ValueId id = static_cast<ValueId>(values_.size());
  by_name_[value.name] = id;
  values_.push_back(std::move(value));
  return id;
}

ValueId Graph::add_input(const std::string& name, DType dtype, Shape shape) {
  Value v{name, dtype, std::move(shape), Role::Input, -1, {}};
  const ValueId id = add_value(std::move(v));
  inputs_.push_back(id);
  return id;
}

ValueId Graph::add_weight(const std::string& name, Shape shape, DType dtype) {
  if (auto it = by_name_.find(name); it != by_name_.end()) {
    const Value& existing = values_[it->second];
    if (existing.role != Role::Weight || existing.shape != shape)
      fail(name_, ": weight '", name, "' declared twice with different shapes");
    return it->second;
  }
  return add_value(Value{name, dtype, std::move(shape), Role::Weight, -1, {}});
}

ValueId Graph::add_constant(const std::string& name, Tensor data) {
  Value v{name, data.dtype(), data.shape(), Role::Constant, -1, data};
  return add_value(std::move(v));
}

ValueId Graph::add_node(Op op, const std::string& name, std::vector<ValueId> inputs, Attrs attrs) {
  const OpArity a = arity(op);
  if (static_cast<int>(inputs.size()) < a.min_inputs || static_cast<int>(inputs.size()) > a.max_inputs)
    fail(name_, ": node '", name, "' (", op_name(op), ") takes ", a.min_inputs, "..", a.max_inputs, " inputs, got ", inputs.size());
  std::vector<const Value*> in;
  for (ValueId id : inputs) {
    if (id < 0 || id >= static_cast<ValueId>(values_.size())) fail(name_, ": node '", name, "' has a dangling input");
    in.push_back(&values_[id]);
  }
  Value out = with_context(cat(name_, ": node '", name, "' (", op_name(op), ")"),
                           [&] { return infer_node(op, name, in, attrs); });
  out.producer = static_cast<int>(nodes_.size());
  const ValueId id = add_value(std::move(out));
  nodes_.push_back(Node{op, name, std::move(inputs), id, std::move(attrs)});
  return id;
}

void Graph::add_output(const std::string& name, ValueId value) {
  for (const auto& [existing, id] : outputs_)
    if (existing == name) fail(name_, ": output '", name, "' declared twice");
  outputs_.emplace_back(name, value);
}

ValueId Graph::find(const std::string& name) const {
  auto it = by_name_.find(name);
  return it == by_name_.end() ? -1 : it->second;
}

std::vector<ValueId> Graph::weights() const {
  std::vector<ValueId> ids;
  for (ValueId i = 0; i < static_cast<ValueId>(values_.size()); ++i)
    if (values_[i].role == Role::Weight) ids.push_back(i);
  return ids;
}

}  // namespace wam
