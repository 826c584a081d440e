#include "graph/builders/fastwam.h"

#include "base/error.h"

namespace wam {
namespace {

const std::string kVideo = "mixtures.video";
const std::string kAction = "mixtures.action";

std::string layer(const std::string& expert, int64_t n) { return expert + ".blocks." + std::to_string(n); }

// Time conditioning shared by an expert's blocks: temb and time_projection(temb).
struct TimeConditioning {
  ValueId temb = -1, projection = -1;
};

TimeConditioning time_conditioning(Builder& b, const std::string& expert, const ExpertConfig& cfg, ValueId temb) {
  return {temb, b.time_projection(expert, temb, cfg.hidden_dim)};
}

void build_prologue(Graph& g, const ModelConfig& c, const LoraMap& lora) {
  Builder b(g, lora);
  const VideoConfig& vc = c.video;
  const ActionConfig& ac = c.action;
  const ValueId text = g.add_input("text", DType::F32, {c.text_len, vc.text_dim});
  const ValueId mask = g.add_input("context_mask", DType::U8, {c.context_tokens()});
  const ValueId state = g.add_input("state", DType::F32, {c.proprio_dim});
  const auto& p = vc.patch_size;
  const ValueId latent = g.add_input("obs_latent", DType::F32, {vc.in_dim, p[0], c.latent_h, c.latent_w});

  // Context = [text ; proprio token], shared raw by both experts.
  ValueId proprio = b.linear("proprio_encoder", b.op(Op::Reshape, "state:row", {state}, Attrs().set("shape", Shape{1, c.proprio_dim})), vc.text_dim);
  const ValueId ctx = b.op(Op::Concat, "context", {text, proprio}, Attrs().set("axis", 0));

  // The action expert's embedded context; its cross-attention K/V are computed in the step, as upstream
  // does, and hoisted into the prologue by the compiler (graph/passes/hoisting.cpp).
  g.add_output("action_context", b.text_mlp(kAction + ".text_embedding", ctx, ac.hidden_dim));

  // Video prefix at t = 0.
  const ValueId video_ctx = b.text_mlp(kVideo + ".text_embedding", ctx, vc.hidden_dim);
  const ValueId patches = b.op(Op::Patchify, kVideo + ".patch_embedding:patches", {latent},
                               Attrs().set("patch", Shape{p[0], p[1], p[2]}));
  const ValueId pw = g.add_weight(kVideo + ".patch_embedding.weight", {vc.hidden_dim, vc.in_dim, p[0], p[1], p[2]});
  const ValueId pb = g.add_weight(kVideo + ".patch_embedding.bias", {vc.hidden_dim});
  ValueId x = b.op(Op::Linear, kVideo + ".patch_embedding:out", {patches, pw, pb});

  const ValueId t0 = g.add_constant("video_t", Tensor::from_f32({1}, {0.0f}));
  const ValueId temb = b.time_mlp(kVideo + ".time_embedding", b.sinusoid(kVideo + ":sinusoid", t0, vc.freq_dim), vc.hidden_dim);
  const TimeConditioning time = time_conditioning(b, kVideo, vc, temb);
  WanBlockInputs in;
  in.time_projection = time.projection;
  in.rope = rope_3d(g, kVideo + ":rope", 1, c.latent_h / p[1], c.latent_w / p[2], vc.head_dim);
  in.context_mask = mask;
  for (int64_t n = 0; n < vc.num_layers; ++n) {
    const std::string path = layer(kVideo, n);
    std::tie(in.cross_k, in.cross_v) = cross_kv(b, path, vc, video_ctx);
    WanBlockOutputs out = wan_block(b, path, vc, x, in);
    g.add_output("video." + std::to_string(n) + ".k", out.k);
    g.add_output("video." + std::to_string(n) + ".v", out.v);
    x = out.x;
  }

  // The video head (shift, scale = head.modulation + temb); inference does not need it.
  const std::string head = kVideo + ".head";
  const ValueId hm = g.add_weight(head + ".modulation", {1, 2, vc.hidden_dim});
  const ValueId e = b.op(Op::Add, head + ".modulation:out", {hm, temb});
  ValueId n = b.op(Op::LayerNorm, head + ".norm:out", {x}, Attrs().set("eps", vc.eps));
  n = b.op(Op::Mul, head + ":scaled", {n, b.affine(head + ":one_plus_scale", b.row(head + ":scale", e, 1), 1.0, 1.0)});
  n = b.op(Op::Add, head + ":modulated", {n, b.row(head + ":shift", e, 0)});
  g.add_output("video_head", b.linear(head + ".head", n, vc.out_dim * p[0] * p[1] * p[2]));
}

void build_step(Graph& g, const ModelConfig& c, const FastWamOptions& o) {
  Builder b(g, o.lora);
  const ActionConfig& ac = c.action;
  const ValueId x_in = g.add_input("x", DType::F32, {ac.horizon, ac.action_dim});
  const ValueId t = g.add_input("t", DType::F32, {1});
  const ValueId r = g.add_input("r", DType::F32, {1});
  const ValueId mask = g.add_input("context_mask", DType::U8, {c.context_tokens()});

  // e = (1 - g) time_embedding(sin(t)) + g interval_embedding(sin(t - r)) (AnyFlow interval conditioning).
  ValueId temb = b.time_mlp(kAction + ".time_embedding", b.sinusoid(kAction + ":sinusoid_t", t, ac.freq_dim), ac.hidden_dim);
  if (o.interval && c.has_interval) {
    const ValueId dt = b.op(Op::Sub, kAction + ":interval", {t, r});
    const ValueId iemb = b.time_mlp(kAction + ".interval_embedding", b.sinusoid(kAction + ":sinusoid_interval", dt, ac.freq_dim), ac.hidden_dim);
    temb = b.op(Op::Add, kAction + ":temb", {b.affine(kAction + ":temb_time", temb, 1.0 - c.interval_gate, 0.0),
                                              b.affine(kAction + ":temb_interval", iemb, c.interval_gate, 0.0)});
  }
  const TimeConditioning time = time_conditioning(b, kAction, ac, temb);

  const int64_t nv = c.video_tokens();
  const ValueId context = g.add_input("action_context", DType::F32, {c.context_tokens(), ac.hidden_dim});
  ValueId x = b.linear(kAction + ".action_encoder", x_in, ac.hidden_dim);
  WanBlockInputs in;
  in.time_projection = time.projection;
  in.rope = rope_1d(g, kAction + ":rope", ac.horizon, ac.head_dim);
  in.context_mask = mask;
  for (int64_t n = 0; n < ac.num_layers; ++n) {
    const std::string id = std::to_string(n);
    in.prefix_k = g.add_input("video." + id + ".k", DType::F32, {nv, ac.attn_dim()});
    in.prefix_v = g.add_input("video." + id + ".v", DType::F32, {nv, ac.attn_dim()});
    std::tie(in.cross_k, in.cross_v) = cross_kv(b, layer(kAction, n), ac, context);
    x = wan_block(b, layer(kAction, n), ac, x, in).x;
  }
  g.add_output("hidden", x);
  g.add_output("velocity", b.linear(kAction + ".head", x, ac.action_dim));
}

// The scheduler's inputs (the preview's `hidden` and `velocity`, the normalized state, the text and its mask)
// summarized into one feature per group, in fastwam_feature_groups' order (docs/fastwam.md). The scheduler
// graph and the features graph (what the offline labels record, runtime/labels.h) are both built on this.
std::vector<ValueId> scheduler_features(Builder& b, const ModelConfig& c) {
  Graph& g = b.graph();
  const ActionConfig& ac = c.action;
  const ValueId hidden = g.add_input("action_hidden", DType::F32, {ac.horizon, ac.hidden_dim});
  const ValueId velocity = g.add_input("action_velocity", DType::F32, {ac.horizon, ac.action_dim});
  const ValueId state = g.add_input("state", DType::F32, {c.proprio_dim});
  const ValueId text = g.add_input("text", DType::F32, {c.text_len, ac.text_dim});
  const ValueId text_mask = g.add_input("text_mask", DType::U8, {c.text_len});
  auto summary = [&](const std::string& name, ValueId x) {  // [mean over tokens ; RMS over tokens]
    const Attrs axis0 = Attrs().set("axis", 0);
    return b.op(Op::Concat, name, {b.op(Op::ReduceMean, name + ":mean", {x}, axis0), b.op(Op::ReduceRms, name + ":rms", {x}, axis0)}, axis0);
  };
  return {summary("features.action_hidden", hidden), summary("features.action_velocity", velocity), state,
          b.op(Op::MaskedMean, "features.instruction", {text, text_mask})};
}

void build_scheduler(Graph& g, const ModelConfig& c) {
  const LoraMap no_lora;
  Builder b(g, no_lora);
  const SchedulerConfig& s = c.scheduler;
  const std::vector<ValueId> features = scheduler_features(b, c);

  const auto groups = fastwam_feature_groups(c);
  const ValueId group_embedding = g.add_weight("group_embedding", {int64_t(groups.size()), s.width});
  std::vector<ValueId> tokens;
  for (size_t i = 0; i < groups.size(); ++i) {
    const std::string& group = groups[i].first;
    ValueId tok = b.linear("groups." + group, features[i], s.width);
    tok = b.op(Op::Add, "groups." + group + ":embedded", {tok, b.row("group_embedding:" + group, group_embedding, int64_t(i))});
    tokens.push_back(b.op(Op::Reshape, "groups." + group + ":token", {tok}, Attrs().set("shape", Shape{1, s.width})));
  }
  const int64_t budgets = static_cast<int64_t>(c.budgets.size());
  tokens.push_back(g.add_weight("risk_query", {1, s.width}));
  tokens.push_back(g.add_weight("budget_queries", {budgets, s.width}));
  ValueId x = b.op(Op::Concat, "sequence", tokens, Attrs().set("axis", 0));

  const Attrs ln = Attrs().set("eps", 1e-5);
  const Attrs attn = Attrs().set("heads", double(s.heads)).set("head_dim", double(s.width / s.heads));
  for (int64_t i = 0; i < s.layers; ++i) {
    // nn.TransformerEncoderLayer, norm_first=True: x += SA(norm1(x)); x += FF(norm2(x)).
    const std::string p = "encoder.layers." + std::to_string(i);
    ValueId h = b.op(Op::LayerNorm, p + ".norm1:out", {x, g.add_weight(p + ".norm1.weight", {s.width}), g.add_weight(p + ".norm1.bias", {s.width})}, ln);
    const ValueId qkv = b.op(Op::Linear, p + ".self_attn:in_proj", {h, g.add_weight(p + ".self_attn.in_proj_weight", {3 * s.width, s.width}),
                                                                      g.add_weight(p + ".self_attn.in_proj_bias", {3 * s.width})});
    auto part = [&](const char* name, int64_t index) {
      return b.op(Op::Slice, p + ".self_attn:" + name, {qkv}, Attrs().set("axis", 1).set("start", double(index * s.width)).set("length", double(s.width)));
    };
    h = b.op(Op::Attention, p + ".self_attn:attention", {part("q", 0), part("k", 1), part("v", 2)}, attn);
    h = b.linear(p + ".self_attn.out_proj", h, s.width);
    x = b.op(Op::Add, p + ":residual1", {x, h});
    h = b.op(Op::LayerNorm, p + ".norm2:out", {x, g.add_weight(p + ".norm2.weight", {s.width}), g.add_weight(p + ".norm2.bias", {s.width})}, ln);
    h = b.op(Op::GeluErf, p + ".activation:out", {b.linear(p + ".linear1", h, s.ffn)});
    x = b.op(Op::Add, p + ":residual2", {x, b.linear(p + ".linear2", h, s.width)});
  }
  x = b.op(Op::LayerNorm, "norm_out:out", {x, g.add_weight("norm_out.weight", {s.width}), g.add_weight("norm_out.bias", {s.width})}, ln);
  const int64_t modalities = static_cast<int64_t>(s.modalities.size());
  const int64_t ng = static_cast<int64_t>(groups.size());
  const ValueId risk_query = b.op(Op::Slice, "risk_query:out", {x}, Attrs().set("axis", 0).set("start", double(ng)).set("length", 1));
  const ValueId risk = b.op(Op::Sigmoid, "risk", {b.linear("risk_head", risk_query, modalities)});
  g.add_output("risk", b.op(Op::Reshape, "risk:vector", {risk}, Attrs().set("shape", Shape{modalities})));
  const ValueId budget_rows = b.op(Op::Slice, "budget_queries:out", {x}, Attrs().set("axis", 0).set("start", double(ng + 1)).set("length", double(budgets)));
  g.add_output("benefit", b.op(Op::Sigmoid, "benefit", {b.linear("benefit_head", budget_rows, modalities)}));
}

}  // namespace

Graph build_fastwam_features(const ModelConfig& c) {
  Graph g("features");
  const LoraMap no_lora;
  Builder b(g, no_lora);
  const std::vector<ValueId> features = scheduler_features(b, c);
  const auto groups = fastwam_feature_groups(c);
  for (size_t i = 0; i < groups.size(); ++i) g.add_output("features." + groups[i].first, features[i]);
  return g;
}

std::vector<std::pair<std::string, int64_t>> fastwam_feature_groups(const ModelConfig& c) {
  return {{"action_hidden", 2 * c.action.hidden_dim},
          {"action_velocity", 2 * c.action.action_dim},
          {"state", c.proprio_dim},
          {"instruction", c.action.text_dim}};
}

std::vector<std::string> fastwam_modalities() { return {"action"}; }

ModelGraphs build_fastwam(const ModelConfig& config, const FastWamOptions& options) {
  if (config.family != "fastwam") fail("build_fastwam: family is '", config.family, "'");
  ModelGraphs graphs;
  build_prologue(graphs.prologue, config, options.lora);
  build_step(graphs.step, config, options);
  if (config.has_scheduler) build_scheduler(graphs.scheduler, config);  // else it stays empty
  graphs.instruction_inputs = {"text"};  // the T5 embeddings; the mask reaches only the attentions
  return graphs;
}

}  // namespace wam
