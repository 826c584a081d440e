// Reusable pieces of DiT graphs: Linear layers with optional LoRA side paths, the time conditioning MLPs,
// RoPE tables, AdaLN modulation, attention over joined streams and the Wan block. Family builders (fastwam.cpp,
// motus.cpp, later lingbotva) compose these; weight names are the checkpoint's own (prefix + ".weight").
#pragma once

#include <array>
#include <map>
#include <string>
#include <vector>

#include "graph/ir.h"
#include "graph/model_config.h"

namespace wam {

// One LoRA adapter on a base projection: y = W x + b + scale * B (A x) (+ bias delta).
struct LoraSpec {
  int64_t rank = 0;
  double scale = 1.0;
  bool bias_delta = false;  // the adapter carries a bias delta (ComfyUI `.diff_b`, PEFT `lora_B.bias`)
};

// Keyed by the projection's path, e.g. "mixtures.action.blocks.0.self_attn.q".
using LoraMap = std::map<std::string, LoraSpec>;

// Names of a projection's adapter tensors inside the engine (whatever naming the adapter file used).
std::string lora_down_name(const std::string& projection);  // P.lora_A.weight [rank, in]
std::string lora_up_name(const std::string& projection);    // P.lora_B.weight [out, rank]
std::string lora_bias_name(const std::string& projection);  // P.lora_B.bias [out]

class Builder {
 public:
  Builder(Graph& graph, const LoraMap& lora) : g_(graph), lora_(lora) {}
  Graph& graph() { return g_; }

  // x[..., in] -> [..., out] with weight `path.weight` [out, in] and bias `path.bias` (unless `bias` is false);
  // adds the LoRA side path when `lora` has an entry for `path`.
  ValueId linear(const std::string& path, ValueId x, int64_t out, bool bias = true);
  ValueId op(Op op, const std::string& name, std::vector<ValueId> inputs, Attrs attrs = {}) {
    return g_.add_node(op, name, std::move(inputs), std::move(attrs));
  }
  ValueId affine(const std::string& name, ValueId x, double alpha, double beta) {
    return op(Op::Affine, name, {x}, Attrs().set("alpha", alpha).set("beta", beta));
  }
  // Row `row` of a [1, rows, C] or [rows, C] tensor as a [C] vector.
  ValueId row(const std::string& name, ValueId x, int64_t row);
  // [cos(1000 t f_i) ; sin(1000 t f_i)], `dim` wide, of t [1] in sigma units (the model timestep is 1000 t).
  ValueId sinusoid(const std::string& name, ValueId t, int64_t dim) {
    return op(Op::Sinusoid, name, {t}, Attrs().set("dim", double(dim)).set("scale", 1000.0));
  }
  // Wan's time_projection: Linear(expert.time_projection.1)(SiLU(temb)), 6 C wide.
  ValueId time_projection(const std::string& expert, ValueId temb, int64_t width) {
    return linear(expert + ".time_projection.1", op(Op::SiLU, expert + ".time_projection.0:out", {temb}), 6 * width);
  }

  // `layers` Linears of output `width` at path.0, path.2, ... with SiLU between (upstream Motus's build_mlp
  // "mlp<N>x_silu"; one Linear at `path` itself for "linear", layers = 0 here).
  ValueId silu_mlp(const std::string& path, ValueId x, int64_t width, int64_t layers);
  // Linear -> SiLU -> Linear on a sinusoid (Wan's time_embedding, AnyFlow's interval_embedding).
  ValueId time_mlp(const std::string& path, ValueId sinusoid, int64_t width) { return silu_mlp(path, sinusoid, width, 2); }
  // Linear(path.0, hidden) -> GELU(tanh) -> Linear(path.2, out): Wan's FFNs and its text_embedding.
  ValueId gelu_mlp(const std::string& path, ValueId x, int64_t hidden, int64_t out);
  ValueId text_mlp(const std::string& path, ValueId context, int64_t width) { return gelu_mlp(path, context, width, width); }

 private:
  Graph& g_;
  const LoraMap& lora_;
};

// RoPE angle tables, cos and sin [tokens, head_dim / 2], as graph constants.
struct RopeTables {
  ValueId cos = -1, sin = -1;
};
RopeTables rope_1d(Graph& g, const std::string& name, int64_t tokens, int64_t head_dim);
RopeTables rope_3d(Graph& g, const std::string& name, int64_t frames, int64_t height, int64_t width, int64_t head_dim);

// AdaLN: the six rows shift1, scale1, gate1, shift2, scale2, gate2 of `path.modulation` [1, 6, C] +
// time_projection [6C], each a [C] vector.
std::array<ValueId, 6> modulation_rows(Builder& b, const std::string& path, ValueId time_projection, int64_t width);
// LN(x) * (1 + scale) + shift, LayerNorm without affine; `name` prefixes the nodes.
ValueId modulate(Builder& b, const std::string& name, ValueId x, ValueId shift, ValueId scale, double eps);

// Attention over streams joined along the token axis: the streams' queries, keys and values concatenated in stream
// order, every query attending to every key not masked out, and the output split back into one value per stream.
// Each stream's q, k and v are [tokens_i, heads * head_dim] (the streams' own widths, before their projections
// into the shared head space, may differ). `mask` U8 [all keys] or -1; `attn` holds heads and head_dim.
struct AttentionStream {
  ValueId q = -1, k = -1, v = -1;
};
std::vector<ValueId> joint_attention(Builder& b, const std::string& name, const std::vector<AttentionStream>& streams,
                                     ValueId mask, const Attrs& attn);

// Inputs of one Wan block beyond the residual stream.
struct WanBlockInputs {
  ValueId time_projection = -1;       // [6C], shared by all blocks of the expert
  RopeTables rope;                    // for this expert's own tokens
  ValueId prefix_k = -1, prefix_v = -1;  // joint attention: other tokens' K/V placed before this expert's
  ValueId cross_k = -1, cross_v = -1;    // the embedded context's K/V (per layer)
  ValueId context_mask = -1;             // U8 [context tokens]
};

struct WanBlockOutputs {
  ValueId x = -1;
  ValueId k = -1, v = -1;  // this expert's self-attention K (after RMSNorm and RoPE) and V
};

// One Wan block (docs/fastwam.md): self-attention (joint with the prefix K/V if given), cross-attention,
// FFN, each with its AdaLN modulation. `path` is e.g. "mixtures.action.blocks.3".
WanBlockOutputs wan_block(Builder& b, const std::string& path, const ExpertConfig& cfg, ValueId x,
                          const WanBlockInputs& in);

// The context K/V of one block's cross-attention: RMSNorm(k(ctx)), v(ctx).
std::pair<ValueId, ValueId> cross_kv(Builder& b, const std::string& path, const ExpertConfig& cfg, ValueId ctx);

}  // namespace wam
