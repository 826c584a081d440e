#include "graph/builders/motus.h"

#include <algorithm>

#include "base/error.h"
#include "graph/builders/blocks.h"

namespace wam {
namespace {

const std::string kVideo = "video_model.wan_model";
const std::string kAction = "action_expert";
const std::string kUnd = "und_expert";

std::string block(const std::string& expert, int64_t n) { return expert + ".blocks." + std::to_string(n); }

// The projector's Linear layers as Builder::silu_mlp takes them: 0 for "linear" (one Linear with no index).
int64_t mlp_layers(const std::string& type) { return type == "linear" ? 0 : projector_layers(type); }

// Projection `index` (0 q, 1 k, 2 v) of an einsum q/k/v weight [3, N, C, d] applied to h [L, C]:
// out[l, n d + e] = sum_c h[l, c] qkv[index, n, c, e], i.e. a Linear of weight W[n d + e, c] = qkv[index, n, c, e],
// no bias. The weight is the checkpoint's tensor re-laid out by Slice, Reshape and Transpose on the weight alone.
ValueId einsum_projection(Builder& b, const std::string& path, ValueId h, ValueId qkv, int64_t index) {
  const Shape s = b.graph().value(qkv).shape;  // a copy: adding nodes may move the values
  const std::string part = path + ":" + "qkv"[index];
  ValueId w = b.op(Op::Slice, part + ":slice", {qkv}, Attrs().set("axis", 0).set("start", double(index)).set("length", 1));
  w = b.op(Op::Reshape, part + ":heads", {w}, Attrs().set("shape", Shape{s[1], s[2], s[3]}));
  w = b.op(Op::Transpose, part + ":transposed", {w}, Attrs().set("perm", Shape{0, 2, 1}));
  w = b.op(Op::Reshape, part, {w}, Attrs().set("shape", Shape{s[1] * s[3], s[2]}));
  return b.op(Op::Linear, part + ":out", {h, w});
}

void build_prologue(Graph& g, const ModelConfig& c) {
  const LoraMap no_lora;
  Builder b(g, no_lora);
  const ValueId text = g.add_input("text", DType::F32, {c.text_len, c.video.text_dim});
  const ValueId features = g.add_input("vlm_features", DType::F32, {c.vlm_max_len, c.und.vlm_input_dim});
  const ValueId state = g.add_input("state", DType::F32, {c.proprio_dim});
  g.add_output("video_context", b.text_mlp(kVideo + ".text_embedding", text, c.video.hidden_dim));
  g.add_output("und_tokens", b.silu_mlp(kUnd + ".vlm_adapter", features, c.und.hidden_dim, mlp_layers(c.und.vlm_projector_type)));
  const ValueId row = b.op(Op::Reshape, "state:row", {state}, Attrs().set("shape", Shape{1, c.proprio_dim}));
  g.add_output("state_token", b.silu_mlp(kAction + ".input_encoder.state_encoder", row, c.action.hidden_dim, 3));
}

// The time conditioning of an expert: e = time_embedding(sinusoid(1000 t)) and time_projection(e) [6C].
std::pair<ValueId, ValueId> time_conditioning(Builder& b, const std::string& expert, ValueId t, int64_t freq_dim, int64_t width) {
  const ValueId e = b.time_mlp(expert + ".time_embedding", b.sinusoid(expert + ":sinusoid", t, freq_dim), width);
  return {e, b.time_projection(expert, e, width)};
}

// head(LN(x) (1 + scale) + shift) with (shift, scale) = modulation [1, 2, C] + e: Wan's Head and the ActionDecoder.
ValueId modulated_head(Builder& b, const std::string& path, const std::string& linear, ValueId x, ValueId e, int64_t width,
                       int64_t out, double eps) {
  const ValueId m = b.op(Op::Add, path + ".modulation:out", {b.graph().add_weight(path + ".modulation", {1, 2, width}), e});
  const ValueId shift = b.row(path + ":shift", m, 0);
  const ValueId scale = b.row(path + ":scale", m, 1);
  return b.linear(linear, modulate(b, path + ".norm", x, shift, scale, eps), out);
}

ValueId rms_norm(Builder& b, const std::string& weight, ValueId x, double eps) {
  const int64_t width = b.graph().value(x).shape.back();
  return b.op(Op::RMSNorm, weight + ":out", {x, b.graph().add_weight(weight + ".weight", {width})}, Attrs().set("eps", eps));
}

ValueId gated_residual(Builder& b, const std::string& name, ValueId x, ValueId gate, ValueId y) {
  return b.op(Op::Add, name + ":residual", {x, b.op(Op::Mul, name + ":gated", {gate, y})});
}

void build_step(Graph& g, const ModelConfig& c) {
  const LoraMap no_lora;
  Builder b(g, no_lora);
  const VideoConfig& vc = c.video;
  const ActionConfig& ac = c.action;
  const UndConfig& uc = c.und;
  const auto& p = vc.patch_size;
  const int64_t frames = c.latent_frames(), gh = c.latent_h / p[1], gw = c.latent_w / p[2];
  const int64_t video_tokens = frames * gh * gw, action_tokens = c.action_tokens(), ai = vc.attn_dim();

  const ValueId video = g.add_input("video", DType::F32, {vc.in_dim, frames, c.latent_h, c.latent_w});
  const ValueId x_in = g.add_input("x", DType::F32, {ac.horizon, ac.action_dim});
  const ValueId t = g.add_input("t", DType::F32, {1});
  const ValueId vlm_mask = g.add_input("vlm_mask", DType::U8, {c.vlm_max_len});
  const ValueId context = g.add_input("video_context", DType::F32, {c.text_len, vc.hidden_dim});
  ValueId x_u = g.add_input("und_tokens", DType::F32, {c.vlm_max_len, uc.hidden_dim});
  const ValueId state_token = g.add_input("state_token", DType::F32, {1, ac.hidden_dim});

  // Tokens: the video latent's patches; [state ; actions ; registers] + the sincos table; the und input.
  const ValueId patches = b.op(Op::Patchify, kVideo + ".patch_embedding:patches", {video}, Attrs().set("patch", Shape{p[0], p[1], p[2]}));
  ValueId x_v = b.op(Op::Linear, kVideo + ".patch_embedding:out",
                     {patches, g.add_weight(kVideo + ".patch_embedding.weight", {vc.hidden_dim, vc.in_dim, p[0], p[1], p[2]}),
                      g.add_weight(kVideo + ".patch_embedding.bias", {vc.hidden_dim})});
  const ValueId actions = b.silu_mlp(kAction + ".input_encoder.action_encoder", x_in, ac.hidden_dim, 3);
  const ValueId registers = b.op(Op::Reshape, kAction + ".registers:rows",
                                 {g.add_weight(kAction + ".registers", {1, ac.num_registers, ac.hidden_dim})},
                                 Attrs().set("shape", Shape{ac.num_registers, ac.hidden_dim}));
  ValueId x_a = b.op(Op::Concat, kAction + ".input_encoder:tokens", {state_token, actions, registers}, Attrs().set("axis", 0));
  const int64_t table_rows = ac.horizon + ac.num_registers + 2;  // upstream's chunk_size + 1 + R, chunk_size = H + 1
  ValueId pos = b.op(Op::Reshape, kAction + ".input_encoder.pos_embedding:rows",
                     {g.add_weight(kAction + ".input_encoder.pos_embedding", {1, table_rows, ac.hidden_dim})},
                     Attrs().set("shape", Shape{table_rows, ac.hidden_dim}));
  pos = b.op(Op::Slice, kAction + ".input_encoder.pos_embedding:used", {pos},
             Attrs().set("axis", 0).set("start", 0).set("length", double(action_tokens)));
  x_a = b.op(Op::Add, kAction + ".input_encoder:out", {x_a, pos});

  // One timestep for every token of both experts; the und expert has none.
  const auto [e_v, tp_v] = time_conditioning(b, kVideo, t, vc.freq_dim, vc.hidden_dim);
  const auto [e_a, tp_a] = time_conditioning(b, kAction, t, ac.freq_dim, ac.hidden_dim);

  // Every query sees every video and action key and the und keys the call gives (padded ones masked out).
  Tensor ones = Tensor::zeros(DType::U8, {video_tokens + action_tokens});
  std::fill_n(ones.mutable_data_as<uint8_t>(), ones.numel(), uint8_t(1));
  const ValueId mask = b.op(Op::Concat, "joint_mask", {g.add_constant("joint_mask:video_action", ones), vlm_mask}, Attrs().set("axis", 0));
  const RopeTables rope = rope_3d(g, kVideo + ":rope", frames, gh, gw, vc.head_dim);
  const Attrs heads = Attrs().set("heads", double(vc.num_heads));
  const Attrs attn = Attrs().set("heads", double(vc.num_heads)).set("head_dim", double(vc.head_dim));

  for (int64_t n = 0; n < vc.num_layers; ++n) {
    const std::string pv = block(kVideo, n), pa = block(kAction, n), pu = block(kUnd, n), sa = pv + ".self_attn";
    const std::array<ValueId, 6> mv = modulation_rows(b, pv, tp_v, vc.hidden_dim);
    const std::array<ValueId, 6> ma = modulation_rows(b, pa, tp_a, ac.hidden_dim);

    const ValueId h_v = modulate(b, pv + ".norm1", x_v, mv[0], mv[1], vc.eps);
    const ValueId q_v = b.op(Op::Rope, sa + ":rope_q", {rms_norm(b, sa + ".norm_q", b.linear(sa + ".q", h_v, ai), vc.eps), rope.cos, rope.sin}, heads);
    const ValueId k_v = b.op(Op::Rope, sa + ":rope_k", {rms_norm(b, sa + ".norm_k", b.linear(sa + ".k", h_v, ai), vc.eps), rope.cos, rope.sin}, heads);
    const ValueId v_v = b.linear(sa + ".v", h_v, ai);

    const ValueId h_a = modulate(b, pa + ".norm1", x_a, ma[0], ma[1], ac.eps);
    const ValueId qkv_a = g.add_weight(pa + ".wan_action_qkv", {3, vc.num_heads, ac.hidden_dim, vc.head_dim});
    const ValueId q_a = rms_norm(b, pa + ".wan_action_norm_q", einsum_projection(b, pa + ".wan_action_qkv", h_a, qkv_a, 0), ac.eps);
    const ValueId k_a = rms_norm(b, pa + ".wan_action_norm_k", einsum_projection(b, pa + ".wan_action_qkv", h_a, qkv_a, 1), ac.eps);
    const ValueId v_a = einsum_projection(b, pa + ".wan_action_qkv", h_a, qkv_a, 2);

    const ValueId h_u = b.op(Op::LayerNorm, pu + ".norm1:out", {x_u}, Attrs().set("eps", uc.eps));
    const ValueId qkv_u = g.add_weight(pu + ".wan_und_qkv", {3, vc.num_heads, uc.hidden_dim, vc.head_dim});
    const ValueId q_u = rms_norm(b, pu + ".wan_und_norm_q", einsum_projection(b, pu + ".wan_und_qkv", h_u, qkv_u, 0), uc.eps);
    const ValueId k_u = rms_norm(b, pu + ".wan_und_norm_k", einsum_projection(b, pu + ".wan_und_qkv", h_u, qkv_u, 1), uc.eps);
    const ValueId v_u = einsum_projection(b, pu + ".wan_und_qkv", h_u, qkv_u, 2);

    const std::vector<ValueId> o = joint_attention(b, sa, {{q_v, k_v, v_v}, {q_a, k_a, v_a}, {q_u, k_u, v_u}}, mask, attn);
    x_v = gated_residual(b, sa, x_v, mv[2], b.linear(sa + ".o", o[0], vc.hidden_dim));
    x_a = gated_residual(b, pa + ".wan_action_o", x_a, ma[2], b.linear(pa + ".wan_action_o", o[1], ac.hidden_dim, false));
    x_u = b.op(Op::Add, pu + ".wan_und_o:residual", {x_u, b.linear(pu + ".wan_und_o", o[2], uc.hidden_dim, false)});

    // The video expert's cross-attention over every text row (no gate, no mask).
    const std::string ca = pv + ".cross_attn";
    const auto [cross_k, cross_v] = cross_kv(b, pv, vc, context);
    const ValueId n3 = b.op(Op::LayerNorm, pv + ".norm3:out",
                            {x_v, g.add_weight(pv + ".norm3.weight", {vc.hidden_dim}), g.add_weight(pv + ".norm3.bias", {vc.hidden_dim})},
                            Attrs().set("eps", vc.eps));
    const ValueId cq = rms_norm(b, ca + ".norm_q", b.linear(ca + ".q", n3, ai), vc.eps);
    const ValueId co = b.op(Op::Attention, ca + ":attention", {cq, cross_k, cross_v}, attn);
    x_v = b.op(Op::Add, ca + ":residual", {x_v, b.linear(ca + ".o", co, vc.hidden_dim)});

    x_v = gated_residual(b, pv + ".ffn", x_v, mv[5], b.gelu_mlp(pv + ".ffn", modulate(b, pv + ".norm2", x_v, mv[3], mv[4], vc.eps), vc.ffn_dim, vc.hidden_dim));
    x_a = gated_residual(b, pa + ".ffn", x_a, ma[5], b.gelu_mlp(pa + ".ffn", modulate(b, pa + ".norm2", x_a, ma[3], ma[4], ac.eps), ac.ffn_dim, ac.hidden_dim));
    const ValueId n2u = b.op(Op::LayerNorm, pu + ".norm2:out", {x_u}, Attrs().set("eps", uc.eps));
    x_u = b.op(Op::Add, pu + ".ffn:residual", {x_u, b.gelu_mlp(pu + ".ffn", n2u, uc.ffn_dim, uc.hidden_dim)});
  }
  g.add_output("video_hidden", x_v);
  g.add_output("hidden", b.op(Op::Slice, kAction + ":action_hidden", {x_a},
                              Attrs().set("axis", 0).set("start", 1).set("length", double(ac.horizon))));

  // The video head, unpatchified: y[(f, i, j), (q pw + r) C + c] -> v[c, f, ph i + q, pw j + r] (p[0] = 1).
  const ValueId y_v = modulated_head(b, kVideo + ".head", kVideo + ".head.head", x_v, e_v, vc.hidden_dim,
                                     vc.out_dim * p[0] * p[1] * p[2], vc.eps);
  ValueId v = b.op(Op::Reshape, kVideo + ".head:patches", {y_v}, Attrs().set("shape", Shape{frames, gh, gw, p[0], p[1], p[2], vc.out_dim}));
  v = b.op(Op::Transpose, kVideo + ".head:unpatchified", {v}, Attrs().set("perm", Shape{6, 0, 3, 1, 4, 2, 5}));
  g.add_output("video_velocity", b.op(Op::Reshape, "video_velocity", {v}, Attrs().set("shape", Shape{vc.out_dim, frames, c.latent_h, c.latent_w})));

  // The action decoder on every token; the velocity is the action tokens' rows (not the state's or registers').
  const ValueId y_a = modulated_head(b, kAction + ".decoder", kAction + ".decoder.action_head.0", x_a, e_a, ac.hidden_dim,
                                     ac.action_dim, ac.eps);
  g.add_output("velocity", b.op(Op::Slice, "velocity", {y_a}, Attrs().set("axis", 0).set("start", 1).set("length", double(ac.horizon))));
}

}  // namespace

std::vector<std::pair<std::string, std::string>> motus_experts() {
  return {{kVideo, "video"}, {kAction, "action"}, {kUnd, "und"}};
}

ModelGraphs build_motus(const ModelConfig& config) {
  if (config.family != "motus") fail("build_motus: family is '", config.family, "'");
  ModelGraphs graphs;
  build_prologue(graphs.prologue, config);
  build_step(graphs.step, config);
  graphs.instruction_inputs = {"text"};  // the T5 embeddings; the VLM features depend on the camera image too
  return graphs;
}

}  // namespace wam
