"""Upstream Motus's denoiser evaluation and its K-step loop, written independently in PyTorch from upstream's code.

Upstream is thu-ml/Motus (../shared/specs/motus.md is the exact description). Its code was read here in the fork
QuanyiLi/Motus at 05a3604 (which starts from upstream's initial commit ee9fcf7 and has no LoRA), whose denoiser is
the one the spec describes in every version it read. This file follows upstream's modules, not our docs/motus.md
(tests/reference/motus_reference.py implements that):

    models/motus.py              VideoModule: prepare_input, preprocess_t5_embeddings, get_time_embedding,
                                 compute_adaln_modulation, process_joint_attention, process_cross_attention,
                                 process_ffn, apply_output_head; UndModule.process_ffn (extract_und_features' last
                                 step, vlm_adapter); ActionModule: get_time_embedding, compute_adaln_modulation,
                                 process_ffn; Motus.inference_step (the Euler loop, frame 0 re-imposed)
    models/action_expert.py      get_1d_sincos_pos_embed_from_grid, StateActionEncoder, ActionExpertBlock,
                                 ActionDecoder, ActionExpert (freq_dim 256 hard-coded)
    models/und_expert.py         UndExpertBlock, UndExpert (build_condition_adapter)
    bak/wan/modules/model.py     sinusoidal_embedding_1d, rope_params, rope_apply, WanRMSNorm, WanLayerNorm,
                                 WanSelfAttention (its tri-modal branch), WanCrossAttention, WanAttentionBlock,
                                 Head, WanModel (freqs, unpatchify)

No upstream code is copied or imported; module attribute names are upstream's, so a state dict under the
canonical prefixes `video_model.wan_model.*`, `action_expert.*`, `und_expert.*` loads with
load_state_dict(strict=True).

    model = UpstreamMotus(config)                    # config: an export's config.json as a dict (docs/export-format.md)
    model.load(tensors)                              # {name: array} with the canonical names
    out = model.evaluate(video_latent, action_latent, t, state_n, text, vlm_features)
    out["video_velocity"] [C, T, H, W], out["action_velocity"] [H, A], out["video_hidden"], out["action_hidden"]
    video, action = model.inference_step(cond_latent, state_n, text, vlm_features, K, video_noise, action_noise)

Precision: with dtype=torch.float64 (the default) upstream's math is computed in float64; upstream's casts that only
lose precision (WanRMSNorm's and WanLayerNorm's x.float(), the heads' float32) are left out, and what upstream does
in float64 whatever the model dtype (the sinusoid, RoPE in complex128) is kept. Upstream's flash_attention is exact
softmax attention here (it is called with k_lens = the full length: no mask).

Where this file departs from upstream, and why:
- VideoModule.get_time_embedding reshapes time_projection's output to (6, 3072) with the width hard-coded; here it
  is the model's width (the same at real size, and tiny test models have others).
- the timesteps of the loop are float64 t_i = 1 - i/K (upstream: torch.linspace in bf16; the spec, section 6, has
  the engine use the exact ones), or given by the caller.
- the VLM is not run: `vlm_features` is its last hidden state, which upstream passes to und_expert.vlm_adapter.

`upstream_motus.py --self-check [--wam WAM]` checks this file against motus_reference.py (README.md).
"""

import math
import os
import re
import sys

import numpy as np
import torch
import torch.nn as nn

F64 = torch.float64
UPSTREAM = "thu-ml/Motus (read in the fork QuanyiLi/Motus at 05a3604, from upstream's ee9fcf7)"


# --------------------------------------------------------------------------------------------------------
# bak/wan/modules/model.py


def sinusoidal_embedding_1d(dim, position):
    """[cos(p f_i) ; sin(p f_i)], f_i = 10000^(-i/half), in float64 (position is upstream's 0..1000 timestep)."""
    half = dim // 2
    position = position.to(F64)
    sinusoid = torch.outer(position, torch.pow(10000, -torch.arange(half, dtype=F64).div(half)))
    return torch.cat([torch.cos(sinusoid), torch.sin(sinusoid)], dim=1)


def rope_params(max_seq_len, dim, theta=10000):
    """complex128 [max_seq_len, dim/2]: exp(i p theta^(-2j/dim))."""
    freqs = torch.outer(torch.arange(max_seq_len, dtype=F64),
                        1.0 / torch.pow(theta, torch.arange(0, dim, 2, dtype=F64).div(dim)))
    return torch.polar(torch.ones_like(freqs), freqs)


def rope_apply(x, grid_sizes, freqs):
    """x [B, L, N, d] with L = f h w video tokens in (f, h, w) order; pairs (2j, 2j+1) of every head rotated in
    complex128 by the frame / row / column parts of `freqs` (c - 2(c//3), c//3, c//3 of c = d/2 pairs)."""
    b, length, n, dd = x.shape
    c = dd // 2
    fpart, hpart, wpart = freqs.split([c - 2 * (c // 3), c // 3, c // 3], dim=1)
    f, h, w = grid_sizes
    if f * h * w != length:
        raise ValueError(f"rope_apply: {length} tokens for a grid {grid_sizes}")
    grid = torch.cat([fpart[:f].view(f, 1, 1, -1).expand(f, h, w, -1),
                      hpart[:h].view(1, h, 1, -1).expand(f, h, w, -1),
                      wpart[:w].view(1, 1, w, -1).expand(f, h, w, -1)], dim=-1).reshape(length, 1, -1)
    xc = torch.view_as_complex(x.to(F64).reshape(b, length, n, -1, 2).contiguous())
    return torch.view_as_real(xc * grid).reshape(b, length, n, -1).to(x.dtype)


def flash_attention(q, k, v):
    """Exact softmax(q k^T / sqrt(d)) v per head; q [B, Lq, N, d], k/v [B, Lk, N, d] -> [B, Lq, N, d]."""
    qh, kh, vh = (t.transpose(1, 2) for t in (q, k, v))
    scores = (qh @ kh.transpose(-1, -2)) / math.sqrt(q.shape[-1])
    return (torch.softmax(scores, dim=-1) @ vh).transpose(1, 2)


class WanRMSNorm(nn.Module):
    def __init__(self, dim, eps=1e-5):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        xf = x if x.dtype == F64 else x.float()
        return (xf * torch.rsqrt(xf.pow(2).mean(dim=-1, keepdim=True) + self.eps)).type_as(x) * self.weight


class WanLayerNorm(nn.LayerNorm):
    def __init__(self, dim, eps=1e-6, elementwise_affine=False):
        super().__init__(dim, elementwise_affine=elementwise_affine, eps=eps)

    def forward(self, x):
        xf = x if x.dtype == F64 else x.float()
        return super().forward(xf).type_as(x)


class WanSelfAttention(nn.Module):
    def __init__(self, dim, num_heads, eps=1e-6):
        super().__init__()
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.o = nn.Linear(dim, dim)
        self.norm_q = WanRMSNorm(dim, eps=eps)
        self.norm_k = WanRMSNorm(dim, eps=eps)

    def forward(self, x, grid_sizes, freqs, action_q, action_k, action_v, und_q, und_k, und_v):
        """The tri-modal MoT branch: RoPE on the video q/k only, attention over [video ; action ; und], the
        output split back; the video part through `o`, the others returned in head shape."""
        b, s, n, d = x.shape[0], x.shape[1], self.num_heads, self.head_dim
        q = self.norm_q(self.q(x)).view(b, s, n, d)
        k = self.norm_k(self.k(x)).view(b, s, n, d)
        v = self.v(x).view(b, s, n, d)
        q_cat = torch.cat([rope_apply(q, grid_sizes, freqs), action_q, und_q], dim=1)
        k_cat = torch.cat([rope_apply(k, grid_sizes, freqs), action_k, und_k], dim=1)
        v_cat = torch.cat([v, action_v, und_v], dim=1)
        out = flash_attention(q_cat, k_cat, v_cat)
        la = action_q.shape[1]
        return self.o(out[:, :s].flatten(2)), out[:, s:s + la], out[:, s + la:]


class WanCrossAttention(WanSelfAttention):
    def forward(self, x, context, context_lens=None):
        b, n, d = x.shape[0], self.num_heads, self.head_dim
        q = self.norm_q(self.q(x)).view(b, -1, n, d)
        k = self.norm_k(self.k(context)).view(b, -1, n, d)
        v = self.v(context).view(b, -1, n, d)
        return self.o(flash_attention(q, k, v).flatten(2))


class WanAttentionBlock(nn.Module):
    def __init__(self, dim, ffn_dim, num_heads, eps):
        super().__init__()
        self.norm1 = WanLayerNorm(dim, eps)
        self.self_attn = WanSelfAttention(dim, num_heads, eps)
        self.norm3 = WanLayerNorm(dim, eps, elementwise_affine=True)  # cross_attn_norm=True (Wan2.2-TI2V-5B)
        self.cross_attn = WanCrossAttention(dim, num_heads, eps)
        self.norm2 = WanLayerNorm(dim, eps)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.GELU(approximate="tanh"), nn.Linear(ffn_dim, dim))
        self.modulation = nn.Parameter(torch.randn(1, 6, dim) / dim ** 0.5)


class Head(nn.Module):
    def __init__(self, dim, out_dim, patch_size, eps):
        super().__init__()
        self.norm = WanLayerNorm(dim, eps)
        self.head = nn.Linear(dim, math.prod(patch_size) * out_dim)
        self.modulation = nn.Parameter(torch.randn(1, 2, dim) / dim ** 0.5)

    def forward(self, x, e):
        """x [B, L, C], e [B, L, C] (the time embedding itself): head(LN(x) (1 + scale) + shift)."""
        e = (self.modulation.unsqueeze(0) + e.unsqueeze(2)).chunk(2, dim=2)
        return self.head(self.norm(x) * (1 + e[1].squeeze(2)) + e[0].squeeze(2))


class WanModel(nn.Module):
    def __init__(self, patch_size, text_len, in_dim, dim, ffn_dim, freq_dim, text_dim, out_dim, num_heads,
                 num_layers, eps):
        super().__init__()
        self.patch_size, self.text_len, self.dim, self.freq_dim = tuple(patch_size), text_len, dim, freq_dim
        self.out_dim, self.num_heads = out_dim, num_heads
        self.patch_embedding = nn.Conv3d(in_dim, dim, kernel_size=self.patch_size, stride=self.patch_size)
        self.text_embedding = nn.Sequential(nn.Linear(text_dim, dim), nn.GELU(approximate="tanh"), nn.Linear(dim, dim))
        self.time_embedding = nn.Sequential(nn.Linear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.time_projection = nn.Sequential(nn.SiLU(), nn.Linear(dim, dim * 6))
        self.blocks = nn.ModuleList([WanAttentionBlock(dim, ffn_dim, num_heads, eps) for _ in range(num_layers)])
        self.head = Head(dim, out_dim, self.patch_size, eps)
        d = dim // num_heads
        # a plain attribute, not a buffer: not in the state dict
        self.freqs = torch.cat([rope_params(1024, d - 4 * (d // 6)), rope_params(1024, 2 * (d // 6)),
                                rope_params(1024, 2 * (d // 6))], dim=1)

    def unpatchify(self, x, grid_sizes):
        """[L, C_out prod(patch)] -> [C_out, F, H, W] (einsum 'fhwpqrc->cfphqwr')."""
        c = self.out_dim
        u = x[:math.prod(grid_sizes)].view(*grid_sizes, *self.patch_size, c)
        u = torch.einsum("fhwpqrc->cfphqwr", u)
        return u.reshape(c, *[i * j for i, j in zip(grid_sizes, self.patch_size)])


class WanVideoModel(nn.Module):
    """models/wan_model.py's wrapper: the DiT under `wan_model` (the VAE is not a module of the state dict)."""

    def __init__(self, **wan):
        super().__init__()
        self.wan_model = WanModel(**wan)


# --------------------------------------------------------------------------------------------------------
# models/action_expert.py, models/und_expert.py


def get_1d_sincos_pos_embed_from_grid(embed_dim, pos):
    """[M, D]: [sin(p w_i) ; cos(p w_i)], w_i = 10000^(-i/(D/2)), computed in float64 and returned as float32."""
    omega = np.arange(embed_dim // 2, dtype=np.float64) / (embed_dim / 2.0)
    omega = 1.0 / 10000 ** omega
    out = np.einsum("m,d->md", np.asarray(pos, dtype=np.float64).reshape(-1), omega)
    return torch.from_numpy(np.concatenate([np.sin(out), np.cos(out)], axis=1)).float()


def build_mlp(projector_type, in_features, out_features):
    """'linear' or 'mlp<N>x_silu': N Linear layers with SiLU between them."""
    if projector_type == "linear":
        return nn.Linear(in_features, out_features)
    m = re.match(r"^mlp(\d+)x_silu$", projector_type)
    if not m:
        raise ValueError(f"Unknown projector type: {projector_type}")
    modules = [nn.Linear(in_features, out_features)]
    for _ in range(1, int(m.group(1))):
        modules += [nn.SiLU(), nn.Linear(out_features, out_features)]
    return nn.Sequential(*modules)


class StateActionEncoder(nn.Module):
    def __init__(self, dim, state_dim, action_dim, chunk_size, num_registers):
        super().__init__()
        self.state_encoder = build_mlp("mlp3x_silu", state_dim, dim)
        self.action_encoder = build_mlp("mlp3x_silu", action_dim, dim)
        pos = get_1d_sincos_pos_embed_from_grid(dim, np.arange(chunk_size + 1 + num_registers))
        self.register_buffer("pos_embedding", pos.unsqueeze(0))  # persistent: in the state dict

    def forward(self, state_tokens, action_tokens, registers):
        encoded = torch.cat([self.state_encoder(state_tokens), self.action_encoder(action_tokens), registers], dim=1)
        return encoded + self.pos_embedding[:, :encoded.shape[1], :]


def add_head_space_block(module, stream, dim, ffn_dim, eps, wan_dim, wan_num_heads):
    """What ActionExpertBlock and UndExpertBlock declare alike, under `wan_<stream>_*` names: their norms, the einsum
    q/k/v into the video's head space [3, N, dim, d], the bias-free `o` back, the q/k RMSNorms over the whole head
    space, the FFN."""
    d = wan_dim // wan_num_heads
    module.norm1 = WanLayerNorm(dim, eps=eps)
    module.norm2 = WanLayerNorm(dim, eps=eps)
    setattr(module, f"wan_{stream}_qkv", nn.Parameter(torch.randn(3, wan_num_heads, dim, d) / (dim * d) ** 0.5))
    setattr(module, f"wan_{stream}_o", nn.Linear(wan_dim, dim, bias=False))
    setattr(module, f"wan_{stream}_norm_q", WanRMSNorm(wan_dim, eps=eps))
    setattr(module, f"wan_{stream}_norm_k", WanRMSNorm(wan_dim, eps=eps))
    module.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.GELU(approximate="tanh"), nn.Linear(ffn_dim, dim))


class ActionExpertBlock(nn.Module):
    def __init__(self, dim, ffn_dim, eps, wan_dim, wan_num_heads):
        super().__init__()
        add_head_space_block(self, "action", dim, ffn_dim, eps, wan_dim, wan_num_heads)
        self.modulation = nn.Parameter(torch.randn(1, 6, dim) / dim ** 0.5)


class ActionDecoder(nn.Module):
    def __init__(self, dim, action_dim, eps):
        super().__init__()
        self.norm = WanLayerNorm(dim, eps=eps)
        self.action_head = build_mlp("mlp1x_silu", dim, action_dim)
        self.modulation = nn.Parameter(torch.randn(1, 2, dim) / dim ** 0.5)

    def forward(self, x, time_emb):
        e0, e1 = (self.modulation.unsqueeze(0) + time_emb.unsqueeze(2)).chunk(2, dim=2)
        return self.action_head(self.norm(x) * (1 + e1.squeeze(2)) + e0.squeeze(2))


class ActionExpert(nn.Module):
    def __init__(self, dim, ffn_dim, num_layers, state_dim, action_dim, chunk_size, num_registers, eps, wan_dim,
                 wan_num_heads):
        super().__init__()
        self.freq_dim, self.dim, self.num_registers = 256, dim, num_registers  # freq_dim: hard-coded upstream
        self.input_encoder = StateActionEncoder(dim, state_dim, action_dim, chunk_size, num_registers)
        self.time_embedding = nn.Sequential(nn.Linear(self.freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.time_projection = nn.Sequential(nn.SiLU(), nn.Linear(dim, dim * 6))
        self.blocks = nn.ModuleList([ActionExpertBlock(dim, ffn_dim, eps, wan_dim, wan_num_heads)
                                     for _ in range(num_layers)])
        self.registers = nn.Parameter(torch.empty(1, num_registers, dim).normal_(std=0.02))
        self.decoder = ActionDecoder(dim, action_dim, eps)


class UndExpertBlock(nn.Module):
    def __init__(self, dim, ffn_dim, eps, wan_dim, wan_num_heads):
        super().__init__()
        add_head_space_block(self, "und", dim, ffn_dim, eps, wan_dim, wan_num_heads)


class UndExpert(nn.Module):
    def __init__(self, dim, ffn_dim, num_layers, vlm_input_dim, vlm_projector_type, eps, wan_dim, wan_num_heads):
        super().__init__()
        self.vlm_adapter = build_mlp(vlm_projector_type, vlm_input_dim, dim)
        self.blocks = nn.ModuleList([UndExpertBlock(dim, ffn_dim, eps, wan_dim, wan_num_heads)
                                     for _ in range(num_layers)])


# --------------------------------------------------------------------------------------------------------
# models/motus.py


class UpstreamMotus(nn.Module):
    """Motus's three experts under their state-dict names, and inference_step's evaluation and loop."""

    def __init__(self, config, dtype=F64):
        super().__init__()
        v, a, u = config["video"], config["action"], config["und"]
        obs, ctx = config["observation"], config["context"]
        heads, dim = v["num_heads"], v["hidden_dim"]
        if heads * v["head_dim"] != dim:
            raise ValueError(f"video: hidden_dim {dim} != num_heads {heads} x head_dim {v['head_dim']} (Wan's rule)")
        self.video_model = WanVideoModel(patch_size=v["patch_size"], text_len=ctx["text_len"], in_dim=v["in_dim"],
                                         dim=dim, ffn_dim=v["ffn_dim"], freq_dim=v["freq_dim"],
                                         text_dim=v["text_dim"], out_dim=v["out_dim"], num_heads=heads,
                                         num_layers=v["num_layers"], eps=v["eps"])
        self.chunk_size = a["horizon"]
        # finetune mode: the expert's chunk holds the state token too (Motus.__init__: action_chunk_size + 1)
        self.action_expert = ActionExpert(a["hidden_dim"], a["ffn_dim"], a["num_layers"], ctx["proprio_dim"],
                                          a["action_dim"], a["horizon"] + 1, a["num_registers"], a["eps"], dim, heads)
        self.und_expert = UndExpert(u["hidden_dim"], u["ffn_dim"], u["num_layers"], u["vlm_input_dim"],
                                    u["vlm_projector_type"], u["eps"], dim, heads)
        t = 1 + obs["num_video_frames"] // 4
        self.grid_sizes = (t, obs["latent_h"] // v["patch_size"][1], obs["latent_w"] // v["patch_size"][2])
        self.dtype = dtype
        self.to(dtype)

    def load(self, tensors):
        """Loads {canonical name: array or tensor} with load_state_dict(strict=True), exactly (bf16 and f32 values
        are exact in float64)."""
        sd = {k: (v if torch.is_tensor(v) else torch.from_numpy(np.ascontiguousarray(v))).to(self.dtype)
              for k, v in tensors.items()}
        self.load_state_dict(sd, strict=True)
        return self

    # ---- VideoModule

    def _wan(self):
        return self.video_model.wan_model

    def preprocess_t5_embeddings(self, emb):
        """Zero-padded (or cut) to text_len rows, then text_embedding."""
        n = self._wan().text_len
        emb = torch.cat([emb, emb.new_zeros(n - emb.shape[0], emb.shape[1])]) if emb.shape[0] <= n else emb[:n]
        return self._wan().text_embedding(emb[None])

    def video_time_embedding(self, t_scaled, seq_len):
        wan = self._wan()
        t = t_scaled.reshape(1, 1).expand(1, seq_len).flatten()
        t_emb = wan.time_embedding(sinusoidal_embedding_1d(wan.freq_dim, t).unflatten(0, (1, seq_len)).to(self.dtype))
        return t_emb, wan.time_projection(t_emb).unflatten(2, (6, wan.dim))

    def action_time_embedding(self, t_scaled, seq_len):
        ae = self.action_expert
        t = t_scaled.reshape(1, 1).expand(1, seq_len).flatten()
        a_e = ae.time_embedding(sinusoidal_embedding_1d(ae.freq_dim, t).unflatten(0, (1, seq_len)).to(self.dtype))
        return a_e, ae.time_projection(a_e).unflatten(2, (6, ae.dim))

    @staticmethod
    def adaln_modulation(modulation, params):
        return (modulation.unsqueeze(0) + params).chunk(6, dim=2)

    def process_joint_attention(self, video_tokens, action_tokens, v_mod, a_mod, layer_idx, und_tokens):
        wan_layer = self._wan().blocks[layer_idx]
        action_block = self.action_expert.blocks[layer_idx]
        und_block = self.und_expert.blocks[layer_idx]
        norm_video = wan_layer.norm1(video_tokens) * (1 + v_mod[1].squeeze(2)) + v_mod[0].squeeze(2)
        norm_action = action_block.norm1(action_tokens) * (1 + a_mod[1].squeeze(2)) + a_mod[0].squeeze(2)
        b, _, c = norm_video.shape
        la, n = norm_action.shape[1], self._wan().num_heads
        d = c // n
        a_qkv = torch.einsum("BTD,KNDE->KBTNE", norm_action, action_block.wan_action_qkv)
        a_q = action_block.wan_action_norm_q(a_qkv[0].flatten(-2)).view(b, la, n, d)
        a_k = action_block.wan_action_norm_k(a_qkv[1].flatten(-2)).view(b, la, n, d)
        a_v = a_qkv[2].view(b, la, n, d)
        norm_und = und_block.norm1(und_tokens)
        lu = norm_und.shape[1]
        u_qkv = torch.einsum("BTD,KNDE->KBTNE", norm_und, und_block.wan_und_qkv)
        u_q = und_block.wan_und_norm_q(u_qkv[0].flatten(-2)).view(b, lu, n, d)
        u_k = und_block.wan_und_norm_k(u_qkv[1].flatten(-2)).view(b, lu, n, d)
        u_v = u_qkv[2].view(b, lu, n, d)
        y, action_out_h, und_out_h = wan_layer.self_attn(norm_video, self.grid_sizes, self._wan().freqs,
                                                         a_q, a_k, a_v, u_q, u_k, u_v)
        und_out = und_block.wan_und_o(und_out_h.flatten(2))
        action_out = action_block.wan_action_o(action_out_h.flatten(2))
        return (video_tokens + y * v_mod[2].squeeze(2), action_tokens + action_out * a_mod[2].squeeze(2),
                und_tokens + und_out)

    def process_cross_attention(self, video_tokens, layer_idx, t5_context):
        blk = self._wan().blocks[layer_idx]
        return video_tokens + blk.cross_attn(blk.norm3(video_tokens), t5_context, None)

    @staticmethod
    def process_ffn(block, tokens, mod):
        return tokens + block.ffn(block.norm2(tokens) * (1 + mod[4].squeeze(2)) + mod[3].squeeze(2)) * mod[5].squeeze(2)

    def und_ffn(self, und_tokens, layer_idx):
        block = self.und_expert.blocks[layer_idx]
        return und_tokens + block.ffn(block.norm2(und_tokens))

    # ---- one evaluation and the loop

    def _t(self, x):
        return (x if torch.is_tensor(x) else torch.as_tensor(np.asarray(x))).to(self.dtype)

    @torch.no_grad()
    def evaluate(self, video_latent, action_latent, t, state_n, text, vlm_features):
        """One pass of inference_step's loop body at t (sigma units): video_latent [C, T, H, W] (frame 0 the
        conditioning latent), action_latent [H, A], state_n [P] (normalized), text [L, text_dim] T5 embeddings,
        vlm_features [L_u, vlm_dim] (the VLM's last hidden states). -> video_velocity, action_velocity and the
        tokens after the last layer (video_hidden [L_v, C_v], action_hidden [1 + H + R, C_a])."""
        video_latent, action_latent = self._t(video_latent), self._t(action_latent)
        t5_context = self.preprocess_t5_embeddings(self._t(text))
        und_tokens = self.und_expert.vlm_adapter(self._t(vlm_features)[None])  # extract_und_features' adapter
        t_scaled = torch.as_tensor(float(t) * 1000.0, dtype=F64)
        wan = self._wan()
        video_tokens = wan.patch_embedding(video_latent[None]).flatten(2).transpose(1, 2)  # prepare_input
        ae = self.action_expert
        action_tokens = ae.input_encoder(self._t(state_n).reshape(1, 1, -1), action_latent[None], ae.registers)
        video_head_time_emb, video_adaln_params = self.video_time_embedding(t_scaled, video_tokens.shape[1])
        action_head_time_emb, action_adaln_params = self.action_time_embedding(t_scaled, action_tokens.shape[1])
        for i in range(len(wan.blocks)):
            v_mod = self.adaln_modulation(wan.blocks[i].modulation, video_adaln_params)
            a_mod = self.adaln_modulation(ae.blocks[i].modulation, action_adaln_params)
            video_tokens, action_tokens, und_tokens = self.process_joint_attention(video_tokens, action_tokens,
                                                                                   v_mod, a_mod, i, und_tokens)
            video_tokens = self.process_cross_attention(video_tokens, i, t5_context)
            video_tokens = self.process_ffn(wan.blocks[i], video_tokens, v_mod)
            action_tokens = self.process_ffn(ae.blocks[i], action_tokens, a_mod)
            und_tokens = self.und_ffn(und_tokens, i)
        video_velocity = wan.unpatchify(wan.head(video_tokens, video_head_time_emb)[0], self.grid_sizes)
        action_full = ae.decoder(action_tokens, action_head_time_emb)
        return {"video_velocity": video_velocity, "action_velocity": action_full[0, 1:-ae.num_registers],
                "video_hidden": video_tokens[0], "action_hidden": action_tokens[0]}

    @torch.no_grad()
    def inference_step(self, cond_latent, state_n, text, vlm_features, num_inference_steps, video_noise, action_noise,
                       timesteps=None):
        """inference_step's loop from given noise: video [C, T, H, W] with frame 0 := cond_latent [C, 1, H, W]
        (in the initial state and after every update), Euler steps x += (t_{i+1} - t_i) v at t_i = 1 - i/K (or the
        given timesteps). -> (video latent, action latent); decoding the frames is the caller's VAE job."""
        cond = self._t(cond_latent)
        video = self._t(video_noise).clone()
        video[:, 0:1] = cond
        action = self._t(action_noise).clone()
        k = int(num_inference_steps)
        ts = timesteps if timesteps is not None else [1.0 - i / k for i in range(k)] + [0.0]
        for i in range(k):
            out = self.evaluate(video, action, ts[i], state_n, text, vlm_features)
            dt = ts[i + 1] - ts[i]
            video = video + out["video_velocity"] * dt
            action = action + out["action_velocity"] * dt
            video[:, 0:1] = cond
        return video, action


# --------------------------------------------------------------------------------------------------------
# Self-check against motus_reference.py (our docs' reference)


TINY = {
    "video": {"hidden_dim": 32, "ffn_dim": 64, "num_heads": 2, "head_dim": 16, "num_layers": 2, "text_dim": 24,
              "freq_dim": 16, "eps": 1e-6, "in_dim": 8, "out_dim": 8, "patch_size": [1, 2, 2]},
    "action": {"hidden_dim": 24, "ffn_dim": 48, "num_layers": 2, "freq_dim": 256, "eps": 1e-6, "action_dim": 6,
               "horizon": 8, "num_registers": 2},
    "und": {"hidden_dim": 16, "ffn_dim": 40, "num_layers": 2, "eps": 1e-5, "vlm_input_dim": 20,
            "vlm_projector_type": "mlp3x_silu"},
    "context": {"text_len": 8, "proprio_dim": 5, "vlm_max_len": 6},
    "observation": {"latent_h": 4, "latent_w": 6, "num_video_frames": 8},
}


def random_model(config, seed):
    """Upstream's own initialization (randn modulations and q/k/v, normal registers), with every zero-initialized
    tensor (biases, the norms' ones) given random values too, so that nothing can hide behind a zero."""
    torch.manual_seed(seed)
    m = UpstreamMotus(config)
    with torch.no_grad():
        for name, p in m.named_parameters():
            if name.endswith(".bias") or "norm" in name:
                p.copy_(torch.randn_like(p) * 0.1 + (1.0 if name.endswith(".weight") else 0.0))
    return m


def random_inputs(config, seed, und_len=None):
    """Float32 inputs (as a call's tensors) drawn in a fixed order."""
    rng = np.random.default_rng(seed)
    v, a, ctx, obs = config["video"], config["action"], config["context"], config["observation"]
    frames = 1 + obs["num_video_frames"] // 4
    lat = (v["in_dim"], frames, obs["latent_h"], obs["latent_w"])
    text = rng.standard_normal((ctx["text_len"], v["text_dim"])).astype(np.float32)
    text[ctx["text_len"] - max(1, ctx["text_len"] // 4):] = 0  # T5 pads are zero rows
    lu = ctx["vlm_max_len"] if und_len is None else und_len
    return {"video": rng.standard_normal(lat).astype(np.float32),
            "action": rng.standard_normal((a["horizon"], a["action_dim"])).astype(np.float32),
            "state": rng.standard_normal(ctx["proprio_dim"]).astype(np.float32),
            "text": text,
            "vlm_features": rng.standard_normal((lu, config["und"]["vlm_input_dim"])).astype(np.float32)}


def compare(up, ref, inputs, cases=(1.0, 0.6, 0.25), budgets=(1, 2, 4)):
    """Largest |upstream - reference| over evaluations at `cases` and K-step loops -> list of (what, diff)."""
    out = []
    for t in cases:
        a = up.evaluate(inputs["video"], inputs["action"], t, inputs["state"], inputs["text"], inputs["vlm_features"])
        b = ref.u(inputs["video"], inputs["action"], t, inputs["state"], inputs["text"], inputs["vlm_features"])
        for key in ("video_velocity", "action_velocity", "video_hidden", "action_hidden"):
            out.append((f"t={t} {key}", float((a[key] - b[key]).abs().max())))
    cond = inputs["video"][:, :1]
    for k in budgets:
        va, aa = up.inference_step(cond, inputs["state"], inputs["text"], inputs["vlm_features"], k, inputs["video"],
                                   inputs["action"])
        vb, ab = ref.rollout(cond, inputs["video"], inputs["action"], k, inputs["state"], inputs["text"],
                             inputs["vlm_features"])
        out.append((f"K={k} video", float((va - vb).abs().max())))
        out.append((f"K={k} action", float((aa - ab).abs().max())))
    return out


def self_check(tally, wam=None, workdir=None, tol=1e-12):
    """This file against motus_reference.py: on random upstream-initialized models at the TINY size (seeds 0, 1,
    the und stream at full and at a shorter length), and with `wam` on `wam synth --family motus` exports (tiny
    and small), whose pos_embedding must also be upstream's sincos table. One tally (tally.py) line per check."""
    import motus_reference as mr

    def report(label, diffs):
        worst = max(diffs, key=lambda x: x[1])
        tally.check(worst[1] <= tol, f"{label}: max |upstream - reference| {worst[1]:.1e} ({len(diffs)} comparisons; "
                                     f"worst {worst[0]})")

    for seed in (0, 1):
        up = random_model(TINY, seed)
        tensors = {k: v.detach().numpy() for k, v in up.state_dict().items()}
        ref = mr.MotusReference.from_tensors(TINY, tensors)
        for lu in (TINY["context"]["vlm_max_len"], 3):
            report(f"random tiny model, seed {seed}, L_u {lu}", compare(up, ref, random_inputs(TINY, 10 + seed, lu)))
    if not wam:
        return
    import subprocess
    for preset in ("tiny", "small"):
        ex = os.path.join(workdir, f"motus-{preset}")
        if not os.path.exists(os.path.join(ex, "config.json")):
            subprocess.run([wam, "synth", "--family", "motus", "--preset", preset, "-o", ex], check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        ref = mr.MotusReference(ex)
        up = UpstreamMotus(ref.config).load(ref.tensors)
        pos = ref.tensors["action_expert.input_encoder.pos_embedding"]
        table = get_1d_sincos_pos_embed_from_grid(ref.config["action"]["hidden_dim"], np.arange(pos.shape[1]))
        dpos = float((torch.as_tensor(pos[0]).double() - table.double()).abs().max())
        tally.check(dpos == 0.0, f"wam synth {preset}: pos_embedding = upstream's float32 sincos table (max diff {dpos:.1e})")
        report(f"wam synth {preset}", compare(up, ref, random_inputs(ref.config, 20, 3), budgets=(1, 2)))


def main(argv):
    import argparse
    import tempfile
    from tally import Tally
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--self-check", action="store_true", help="cross-check with motus_reference.py")
    ap.add_argument("--wam", help="also on `WAM synth --family motus` exports")
    args = ap.parse_args(argv)
    if not args.self_check:
        ap.print_help()
        return 2
    tally = Tally()
    with tempfile.TemporaryDirectory() as tmp:
        self_check(tally, args.wam, tmp)
    print(f"{tally.passed} passed, {tally.failed} failed")
    return 1 if tally.failed else 0

if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    sys.exit(main(sys.argv[1:]))
