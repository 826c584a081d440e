#include "graph/builders/blocks.h"

#include <cmath>

#include "base/error.h"

namespace wam {

std::string lora_down_name(const std::string& projection) { return projection + ".lora_A.weight"; }
std::string lora_up_name(const std::string& projection) { return projection + ".lora_B.weight"; }
std::string lora_bias_name(const std::string& projection) { return projection + ".lora_B.bias"; }

ValueId Builder::linear(const std::string& path, ValueId x, int64_t out, bool bias) {
  const int64_t in = g_.value(x).shape.back();
  const ValueId w = g_.add_weight(path + ".weight", {out, in});
  ValueId y = bias ? op(Op::Linear, path + ":out", {x, w, g_.add_weight(path + ".bias", {out})}) : op(Op::Linear, path + ":out", {x, w});
  auto it = lora_.find(path);
  if (it == lora_.end()) return y;
  // The explicit low-rank side path; graph/passes/lora_fusion folds it into W later.
  const LoraSpec& spec = it->second;
  const ValueId down = g_.add_weight(lora_down_name(path), {spec.rank, in});
  const ValueId up = g_.add_weight(lora_up_name(path), {out, spec.rank});
  ValueId side = op(Op::Linear, path + ":lora_down", {x, down});
  side = spec.bias_delta ? op(Op::Linear, path + ":lora_up", {side, up, g_.add_weight(lora_bias_name(path), {out})})
                         : op(Op::Linear, path + ":lora_up", {side, up});
  side = affine(path + ":lora_scale", side, spec.scale, 0.0);
  return op(Op::Add, path + ":lora_add", {y, side});
}

ValueId Builder::row(const std::string& name, ValueId x, int64_t index) {
  const Shape s = g_.value(x).shape;  // a copy: adding nodes may move the values
  const int axis = static_cast<int>(s.size()) - 2;
  ValueId r = op(Op::Slice, name + ":slice", {x}, Attrs().set("axis", axis).set("start", index).set("length", 1));
  return op(Op::Reshape, name, {r}, Attrs().set("shape", Shape{s.back()}));
}

ValueId Builder::silu_mlp(const std::string& path, ValueId x, int64_t width, int64_t layers) {
  if (layers == 0) return linear(path, x, width);
  for (int64_t i = 0; i < layers; ++i) {
    if (i > 0) x = op(Op::SiLU, path + "." + std::to_string(2 * i - 1) + ":out", {x});
    x = linear(path + "." + std::to_string(2 * i), x, width);
  }
  return x;
}

ValueId Builder::gelu_mlp(const std::string& path, ValueId x, int64_t hidden, int64_t out) {
  ValueId h = linear(path + ".0", x, hidden);
  h = op(Op::GeluTanh, path + ".1:out", {h});
  return linear(path + ".2", h, out);
}

namespace {

// Angles pos * 10000^(-2j/dim) for j < dim/2, written into columns [col, col + dim/2) of a [tokens, half] table.
void fill_angles(std::vector<double>& angles, int64_t half, int64_t token, int64_t col, int64_t dim, double pos) {
  for (int64_t j = 0; j < dim / 2; ++j)
    angles[token * half + col + j] = pos * std::pow(10000.0, -2.0 * double(j) / double(dim));
}

RopeTables tables_from_angles(Graph& g, const std::string& name, int64_t tokens, int64_t half,
                              const std::vector<double>& angles) {
  std::vector<float> c(angles.size()), s(angles.size());
  for (size_t i = 0; i < angles.size(); ++i) {
    c[i] = static_cast<float>(std::cos(angles[i]));
    s[i] = static_cast<float>(std::sin(angles[i]));
  }
  return {g.add_constant(name + ".cos", Tensor::from_f32({tokens, half}, c)),
          g.add_constant(name + ".sin", Tensor::from_f32({tokens, half}, s))};
}

}  // namespace

RopeTables rope_1d(Graph& g, const std::string& name, int64_t tokens, int64_t head_dim) {
  const int64_t half = head_dim / 2;
  std::vector<double> angles(static_cast<size_t>(tokens * half));
  for (int64_t t = 0; t < tokens; ++t) fill_angles(angles, half, t, 0, head_dim, double(t));
  return tables_from_angles(g, name, tokens, half, angles);
}

RopeTables rope_3d(Graph& g, const std::string& name, int64_t frames, int64_t height, int64_t width, int64_t head_dim) {
  // Wan's split of the head dim into frame / height / width parts, each even.
  const int64_t hw_dim = 2 * (head_dim / 6);
  const int64_t f_dim = head_dim - 2 * hw_dim;
  const int64_t half = head_dim / 2;
  const int64_t tokens = frames * height * width;
  std::vector<double> angles(static_cast<size_t>(tokens * half));
  int64_t t = 0;
  for (int64_t f = 0; f < frames; ++f)
    for (int64_t h = 0; h < height; ++h)
      for (int64_t w = 0; w < width; ++w, ++t) {
        fill_angles(angles, half, t, 0, f_dim, double(f));
        fill_angles(angles, half, t, f_dim / 2, hw_dim, double(h));
        fill_angles(angles, half, t, f_dim / 2 + hw_dim / 2, hw_dim, double(w));
      }
  return tables_from_angles(g, name, tokens, half, angles);
}

std::pair<ValueId, ValueId> cross_kv(Builder& b, const std::string& path, const ExpertConfig& cfg, ValueId ctx) {
  Graph& g = b.graph();
  const std::string p = path + ".cross_attn";
  ValueId k = b.linear(p + ".k", ctx, cfg.attn_dim());
  k = b.op(Op::RMSNorm, p + ".norm_k:out", {k, g.add_weight(p + ".norm_k.weight", {cfg.attn_dim()})},
           Attrs().set("eps", cfg.eps));
  ValueId v = b.linear(p + ".v", ctx, cfg.attn_dim());
  return {k, v};
}

std::array<ValueId, 6> modulation_rows(Builder& b, const std::string& path, ValueId time_projection, int64_t width) {
  const ValueId modulation = b.graph().add_weight(path + ".modulation", {1, 6, width});
  const ValueId tp = b.op(Op::Reshape, path + ".time_projection:rows", {time_projection}, Attrs().set("shape", Shape{1, 6, width}));
  const ValueId e = b.op(Op::Add, path + ".modulation:out", {modulation, tp});
  std::array<ValueId, 6> rows;
  for (int i = 0; i < 6; ++i) rows[size_t(i)] = b.row(path + ".modulation:" + std::to_string(i), e, i);
  return rows;
}

ValueId modulate(Builder& b, const std::string& name, ValueId x, ValueId shift, ValueId scale, double eps) {
  const ValueId n = b.op(Op::LayerNorm, name + ":norm", {x}, Attrs().set("eps", eps));
  const ValueId s1 = b.affine(name + ":one_plus_scale", scale, 1.0, 1.0);
  return b.op(Op::Add, name + ":out", {b.op(Op::Mul, name + ":scaled", {n, s1}), shift});
}

std::vector<ValueId> joint_attention(Builder& b, const std::string& name, const std::vector<AttentionStream>& streams,
                                     ValueId mask, const Attrs& attn) {
  if (streams.empty()) fail(name, ": joint attention over no stream");
  std::vector<ValueId> q, k, v;
  for (const AttentionStream& s : streams) q.push_back(s.q), k.push_back(s.k), v.push_back(s.v);
  const Attrs axis0 = Attrs().set("axis", 0);
  auto joined = [&](const char* what, const std::vector<ValueId>& parts) {
    return parts.size() == 1 ? parts[0] : b.op(Op::Concat, name + ":joint_" + what, parts, axis0);
  };
  std::vector<ValueId> inputs = {joined("q", q), joined("k", k), joined("v", v)};
  if (mask >= 0) inputs.push_back(mask);
  const ValueId o = b.op(Op::Attention, name + ":attention", inputs, attn);
  if (streams.size() == 1) return {o};
  std::vector<ValueId> out;
  int64_t start = 0;
  for (size_t i = 0; i < streams.size(); ++i) {
    const int64_t rows = b.graph().value(q[i]).shape[0];
    out.push_back(b.op(Op::Slice, name + ":out." + std::to_string(i), {o},
                       Attrs().set("axis", 0).set("start", double(start)).set("length", double(rows))));
    start += rows;
  }
  return out;
}

WanBlockOutputs wan_block(Builder& b, const std::string& path, const ExpertConfig& cfg, ValueId x,
                          const WanBlockInputs& in) {
  Graph& g = b.graph();
  const int64_t C = cfg.hidden_dim;
  const Attrs eps = Attrs().set("eps", cfg.eps);
  const Attrs attn = Attrs().set("heads", double(cfg.num_heads)).set("head_dim", double(cfg.head_dim));

  // e = modulation + time_projection(temb), rows shift1, scale1, gate1, shift2, scale2, gate2.
  const std::array<ValueId, 6> mod = modulation_rows(b, path, in.time_projection, C);

  // Self-attention, joint with the prefix tokens' K/V.
  const std::string sa = path + ".self_attn";
  const ValueId m1 = modulate(b, path + ".norm1", x, mod[0], mod[1], cfg.eps);
  ValueId q = b.linear(sa + ".q", m1, cfg.attn_dim());
  ValueId k = b.linear(sa + ".k", m1, cfg.attn_dim());
  const ValueId v = b.linear(sa + ".v", m1, cfg.attn_dim());
  q = b.op(Op::RMSNorm, sa + ".norm_q:out", {q, g.add_weight(sa + ".norm_q.weight", {cfg.attn_dim()})}, eps);
  k = b.op(Op::RMSNorm, sa + ".norm_k:out", {k, g.add_weight(sa + ".norm_k.weight", {cfg.attn_dim()})}, eps);
  const Attrs heads = Attrs().set("heads", double(cfg.num_heads));
  q = b.op(Op::Rope, sa + ":rope_q", {q, in.rope.cos, in.rope.sin}, heads);
  k = b.op(Op::Rope, sa + ":rope_k", {k, in.rope.cos, in.rope.sin}, heads);
  ValueId keys = k, values = v;
  if (in.prefix_k >= 0) {
    keys = b.op(Op::Concat, sa + ":joint_k", {in.prefix_k, k}, Attrs().set("axis", 0));
    values = b.op(Op::Concat, sa + ":joint_v", {in.prefix_v, v}, Attrs().set("axis", 0));
  }
  ValueId o = b.op(Op::Attention, sa + ":attention", {q, keys, values}, attn);
  o = b.linear(sa + ".o", o, C);
  x = b.op(Op::Add, sa + ":residual", {x, b.op(Op::Mul, sa + ":gated", {mod[2], o})});

  // Cross-attention over the embedded context (affine LayerNorm, no gate).
  const std::string ca = path + ".cross_attn";
  const ValueId n3 = b.op(Op::LayerNorm, path + ".norm3:out",
                          {x, g.add_weight(path + ".norm3.weight", {C}), g.add_weight(path + ".norm3.bias", {C})}, eps);
  ValueId cq = b.linear(ca + ".q", n3, cfg.attn_dim());
  cq = b.op(Op::RMSNorm, ca + ".norm_q:out", {cq, g.add_weight(ca + ".norm_q.weight", {cfg.attn_dim()})}, eps);
  ValueId co = b.op(Op::Attention, ca + ":attention", {cq, in.cross_k, in.cross_v, in.context_mask}, attn);
  co = b.linear(ca + ".o", co, C);
  x = b.op(Op::Add, ca + ":residual", {x, co});

  // Feed-forward.
  const std::string ffn = path + ".ffn";
  const ValueId m2 = modulate(b, path + ".norm2", x, mod[3], mod[4], cfg.eps);
  const ValueId h = b.gelu_mlp(ffn, m2, cfg.ffn_dim, C);
  x = b.op(Op::Add, ffn + ":residual", {x, b.op(Op::Mul, ffn + ":gated", {mod[5], h})});
  return {x, k, v};
}

}  // namespace wam
