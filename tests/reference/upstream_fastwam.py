"""Upstream FastWAM's `infer_action`, written independently in PyTorch from upstream's own code.

Upstream is yuantianyuan01/FastWAM at commit 45d8e14; the spec is ../shared/specs/fastwam-release.md. This file
follows upstream's modules (not our docs/fastwam.md, which tests/reference/fastwam_reference.py implements):

    src/fastwam/models/wan22/fastwam.py           FastWAM.infer_action (l. 906), _append_proprio_to_context,
                                                  encode_prompt (pads zeroed, all-ones mask), load_checkpoint
    src/fastwam/models/wan22/mot.py               MoT.prefill_video_cache, forward_action_with_video_cache
    src/fastwam/models/wan22/wan_video_dit.py     DiTBlock, RMSNorm (in float32 at least), rope_apply (complex128),
                                                  precompute_freqs_cis_3d (d - 2(d//3), d//3, d//3),
                                                  sinusoidal_embedding_1d (float64), WanVideoDiT.pre_dit
    src/fastwam/models/wan22/action_dit.py        ActionDiT (plain Linear head)
    src/fastwam/models/wan22/schedulers/scheduler_continuous.py   build_inference_schedule (float32), step
    src/fastwam/datasets/lerobot/utils/normalizer.py              SingleFieldLinearNormalizer

No upstream code is copied or imported; module attribute names match upstream's, so the `.pt`'s `mot` state dict
loads with load_state_dict(strict=True) (upstream itself loads it with strict=False).

    model = UpstreamFastWAM("ckpt.pt", "ckpt_dataset_stats.json", arch="config.yaml")     # or arch=dict, mode=...
    out = model.infer_action(text, obs_latent, noise=noise, state=state_robot_units, num_inference_steps=10)
    out["action_normalized"], out["action"]     # [H, A] float64 tensors (upstream's latents, and denormalized)

dtype=torch.float64 (default) computes upstream's math in float64: weights, activations, the normalizer's scale and
offset (from the file's float32 numbers). Upstream's own casts that only lose precision (RMSNorm's `x.float()`, the
final `.to(float32)`) are not applied in float64 mode; everything upstream does in float64 or float32 regardless
of the model dtype (the schedule in float32, the sinusoid and RoPE in float64) is kept. dtype=torch.float32 (or
torch.bfloat16) runs the model in that dtype with upstream's casts, as upstream does with that torch_dtype.
schedule_dtype=torch.float64 computes the schedule in float64 instead of upstream's float32: only for comparisons
with our own reference, whose schedule is float64.

Run as a script it checks itself against tests/reference/fastwam_reference.py (our docs' reference) on a synthetic
export: `upstream_fastwam.py --self-check WAM_BINARY` (see tests/reference/README.md).
"""

import json
import math
import os
import sys

import numpy as np
import torch
import torch.nn as nn

try:
    from . import safetensors_io
except ImportError:  # run as a plain script from this directory
    import safetensors_io

F64 = torch.float64
UPSTREAM_COMMIT = "45d8e14"


# --------------------------------------------------------------------------------------------------------
# Building blocks (wan_video_dit.py)


def sinusoidal_embedding_1d(dim, position):
    """[cos(p f_i) ; sin(p f_i)], f_i = 10000^(-i/(dim/2)), computed in float64 and returned in position's dtype.
    p is the timestep in upstream's 0..1000 units (no factor here: the factor 1000 is in the schedule)."""
    half = dim // 2
    f = torch.pow(torch.tensor(10000.0, dtype=F64), -torch.arange(half, dtype=F64) / half)
    arg = position.to(F64).reshape(-1, 1) * f.reshape(1, -1)
    return torch.cat([torch.cos(arg), torch.sin(arg)], dim=1).to(position.dtype)


def rope_freqs_1d(dim, end=1024, theta=10000.0):
    """complex128 [end, dim//2]: exp(i * pos * theta^(-2j/dim)) for j < dim//2 (upstream takes the even indices
    0, 2, .. of range(dim) and keeps dim//2 of them)."""
    j = torch.arange(0, dim, 2, dtype=F64)[: dim // 2]
    w = 1.0 / torch.pow(torch.tensor(theta, dtype=F64), j / dim)
    ang = torch.arange(end, dtype=F64).reshape(-1, 1) * w.reshape(1, -1)
    return torch.polar(torch.ones_like(ang), ang)


def rope_freqs_3d(dim, end=1024):
    """Upstream's frame / height / width split of a head: d - 2(d//3), d//3, d//3 dims."""
    parts = (dim - 2 * (dim // 3), dim // 3, dim // 3)
    return tuple(rope_freqs_1d(p, end) for p in parts)


def rope_apply(x, freqs, num_heads):
    """x [B, S, heads*d]; freqs complex [S, d/2] (or [S, 1, d/2]). Pairs (2j, 2j+1) of every head are one complex
    number, multiplied in complex128; the result is cast back to x's dtype."""
    b, s, _ = x.shape
    xc = torch.view_as_complex(x.to(F64).reshape(b, s, num_heads, -1, 2).contiguous())
    fr = freqs.reshape(s, 1, -1)
    if fr.shape[-1] != xc.shape[-1]:
        raise ValueError(f"RoPE: {fr.shape[-1]} frequencies for a head of {2 * xc.shape[-1]} dims "
                         "(upstream's split fails when head_dim // 3 is odd)")
    out = torch.view_as_real(xc * fr[None]).reshape(b, s, -1)
    return out.to(x.dtype)


def attention(q, k, v, num_heads, mask=None):
    """Upstream's flash_attention (F.scaled_dot_product_attention with a bool mask, True = attend), written out:
    per head softmax(q k^T / sqrt(d)) v. q [B, Sq, heads*d], k/v [B, Sk, heads*d]; mask broadcastable to
    [B, heads, Sq, Sk]."""
    b, sq, _ = q.shape
    sk = k.shape[1]
    qh = q.reshape(b, sq, num_heads, -1).transpose(1, 2)
    kh = k.reshape(b, sk, num_heads, -1).transpose(1, 2)
    vh = v.reshape(b, sk, num_heads, -1).transpose(1, 2)
    scores = (qh @ kh.transpose(-1, -2)) * (1.0 / math.sqrt(qh.shape[-1]))
    if mask is not None:
        scores = scores.masked_fill(~mask.to(torch.bool), float("-inf"))
    out = torch.softmax(scores, dim=-1) @ vh
    return out.transpose(1, 2).reshape(b, sq, -1)


def modulate(x, shift, scale):
    return x * (1 + scale) + shift


class RMSNorm(nn.Module):
    """x * rsqrt(mean(x^2) + eps) over the whole attention width, computed in float32 when x is narrower (upstream's
    x.float()) and in float64 for float64 x; then cast back and multiplied by the weight."""

    def __init__(self, dim, eps):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        dt = x.dtype
        xf = x if dt == F64 else x.float()
        n = xf * torch.rsqrt(xf.pow(2).mean(dim=-1, keepdim=True) + self.eps)
        return n.to(dt) * self.weight


class SelfAttention(nn.Module):
    def __init__(self, hidden_dim, attn_head_dim, num_heads, eps):
        super().__init__()
        self.num_heads = num_heads
        ai = num_heads * attn_head_dim
        self.q = nn.Linear(hidden_dim, ai)
        self.k = nn.Linear(hidden_dim, ai)
        self.v = nn.Linear(hidden_dim, ai)
        self.o = nn.Linear(ai, hidden_dim)
        self.norm_q = RMSNorm(ai, eps)
        self.norm_k = RMSNorm(ai, eps)


class CrossAttention(SelfAttention):
    def forward(self, x, ctx, ctx_mask=None):
        q = self.norm_q(self.q(x))
        k = self.norm_k(self.k(ctx))
        v = self.v(ctx)
        return self.o(attention(q, k, v, self.num_heads, ctx_mask))


class DiTBlock(nn.Module):
    """One Wan block. The MoT splits it: qkv() before the joint attention, post() after it."""

    def __init__(self, hidden_dim, attn_head_dim, num_heads, ffn_dim, eps):
        super().__init__()
        self.num_heads = num_heads
        self.self_attn = SelfAttention(hidden_dim, attn_head_dim, num_heads, eps)
        self.cross_attn = CrossAttention(hidden_dim, attn_head_dim, num_heads, eps)
        self.norm1 = nn.LayerNorm(hidden_dim, eps=eps, elementwise_affine=False)
        self.norm2 = nn.LayerNorm(hidden_dim, eps=eps, elementwise_affine=False)
        self.norm3 = nn.LayerNorm(hidden_dim, eps=eps)
        self.ffn = nn.Sequential(nn.Linear(hidden_dim, ffn_dim), nn.GELU(approximate="tanh"),
                                 nn.Linear(ffn_dim, hidden_dim))
        self.modulation = nn.Parameter(torch.zeros(1, 6, hidden_dim))

    def split_modulation(self, t_mod):
        """t_mod [B, 6, C] (one per sample) or [B, S, 6, C] (per token) -> 6 tensors broadcastable to [B, S, C]."""
        per_token = t_mod.dim() == 4
        m = self.modulation.to(t_mod.dtype) + t_mod
        parts = m.chunk(6, dim=2 if per_token else 1)
        return [p.squeeze(2) if per_token else p for p in parts]

    def qkv(self, x, freqs, mods):
        shift_msa, scale_msa = mods[0], mods[1]
        h = modulate(self.norm1(x), shift_msa, scale_msa)
        q = rope_apply(self.self_attn.norm_q(self.self_attn.q(h)), freqs, self.num_heads)
        k = rope_apply(self.self_attn.norm_k(self.self_attn.k(h)), freqs, self.num_heads)
        v = self.self_attn.v(h)
        return q, k, v

    def post(self, x, attn_out, mods, context, context_mask):
        gate_msa, shift_mlp, scale_mlp, gate_mlp = mods[2], mods[3], mods[4], mods[5]
        x = x + gate_msa * self.self_attn.o(attn_out)
        if context_mask is not None and context_mask.dim() == 3:
            context_mask = context_mask.unsqueeze(1)  # [B, 1, S, L]: one mask for every head
        x = x + self.cross_attn(self.norm3(x), context, context_mask)
        x = x + gate_mlp * self.ffn(modulate(self.norm2(x), shift_mlp, scale_mlp))
        return x


def add_wan_conditioning_and_blocks(module, hidden_dim, ffn_dim, text_dim, freq_dim, eps, num_heads, attn_head_dim,
                                    num_layers):
    """What both of upstream's experts build alike (WanVideoDiT and ActionDiT): the text and time embeddings, the
    6-way time projection and the blocks, under upstream's attribute names."""
    module.text_embedding = nn.Sequential(nn.Linear(text_dim, hidden_dim), nn.GELU(approximate="tanh"),
                                          nn.Linear(hidden_dim, hidden_dim))
    module.time_embedding = nn.Sequential(nn.Linear(freq_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim))
    module.time_projection = nn.Sequential(nn.SiLU(), nn.Linear(hidden_dim, hidden_dim * 6))
    module.blocks = nn.ModuleList([DiTBlock(hidden_dim, attn_head_dim, num_heads, ffn_dim, eps)
                                   for _ in range(num_layers)])


class Head(nn.Module):
    """The video head (unused by infer_action, loaded so the state dict is complete)."""

    def __init__(self, dim, out_dim, patch_size, eps):
        super().__init__()
        self.norm = nn.LayerNorm(dim, eps=eps, elementwise_affine=False)
        self.head = nn.Linear(dim, out_dim * math.prod(patch_size))
        self.modulation = nn.Parameter(torch.zeros(1, 2, dim))


class WanVideoDiT(nn.Module):
    def __init__(self, hidden_dim, in_dim, ffn_dim, out_dim, text_dim, freq_dim, eps, patch_size, num_heads,
                 attn_head_dim, num_layers, action_conditioned=False, action_dim=7, **unused):
        super().__init__()
        self.hidden_dim, self.freq_dim, self.num_heads = hidden_dim, freq_dim, num_heads
        self.patch_size = tuple(int(p) for p in patch_size)
        self.patch_embedding = nn.Conv3d(in_dim, hidden_dim, kernel_size=self.patch_size, stride=self.patch_size)
        add_wan_conditioning_and_blocks(self, hidden_dim, ffn_dim, text_dim, freq_dim, eps, num_heads, attn_head_dim,
                                        num_layers)
        self.head = Head(hidden_dim, out_dim, self.patch_size, eps)
        if action_conditioned:  # present in the state dict; never used by infer_action (one frame, no action)
            self.action_embedding = nn.Linear(action_dim, hidden_dim)
        self.freqs = rope_freqs_3d(attn_head_dim)  # plain attributes, not buffers (not in the state dict)

    def pre_dit(self, x, timestep, context, context_mask):
        """x [B, in_dim, f, H, W] -> tokens [B, f h w, C], per-token t_mod [B, S, 6, C] (seperated_timestep with the
        first frame's timestep forced to 0), embedded context, the [B, S, L] context mask and the RoPE table."""
        b = x.shape[0]
        ph, pw = self.patch_size[1], self.patch_size[2]
        tokens_per_frame = (x.shape[3] // ph) * (x.shape[4] // pw)
        tt = torch.ones((b, x.shape[2], tokens_per_frame), dtype=timestep.dtype) * timestep.view(b, 1, 1)
        tt[:, 0, :] = 0
        t = self.time_embedding(sinusoidal_embedding_1d(self.freq_dim, tt.reshape(-1))).reshape(b, -1, self.hidden_dim)
        t_mod = self.time_projection(t).unflatten(2, (6, self.hidden_dim))
        emb = self.patch_embedding(x)  # [B, C, f, h, w]
        f, h, w = emb.shape[2:]
        ctx = self.text_embedding(context)
        ctx_mask = context_mask.unsqueeze(1).expand(-1, f * h * w, -1)
        tokens = emb.flatten(2).transpose(1, 2)  # (f, h, w) order, w fastest
        freqs = torch.cat([self.freqs[0][:f].view(f, 1, 1, -1).expand(f, h, w, -1),
                           self.freqs[1][:h].view(1, h, 1, -1).expand(f, h, w, -1),
                           self.freqs[2][:w].view(1, 1, w, -1).expand(f, h, w, -1)], dim=-1).reshape(f * h * w, -1)
        return {"tokens": tokens, "t_mod": t_mod, "context": ctx, "context_mask": ctx_mask, "freqs": freqs,
                "tokens_per_frame": tokens_per_frame}


class ActionDiT(nn.Module):
    def __init__(self, hidden_dim, action_dim, ffn_dim, text_dim, freq_dim, eps, num_heads, attn_head_dim,
                 num_layers, **unused):
        super().__init__()
        self.hidden_dim, self.freq_dim, self.action_dim = hidden_dim, freq_dim, action_dim
        self.action_encoder = nn.Linear(action_dim, hidden_dim)
        add_wan_conditioning_and_blocks(self, hidden_dim, ffn_dim, text_dim, freq_dim, eps, num_heads, attn_head_dim,
                                        num_layers)
        self.head = nn.Linear(hidden_dim, action_dim)
        self.freqs = rope_freqs_1d(attn_head_dim, end=1024)

    def pre_dit(self, action_tokens, timestep, context, context_mask):
        s = action_tokens.shape[1]
        t = self.time_embedding(sinusoidal_embedding_1d(self.freq_dim, timestep))
        t_mod = self.time_projection(t).unflatten(1, (6, self.hidden_dim))  # [B, 6, C]
        return {"tokens": self.action_encoder(action_tokens), "t_mod": t_mod,
                "context": self.text_embedding(context),
                "context_mask": context_mask.unsqueeze(1).expand(-1, s, -1), "freqs": self.freqs[:s]}


class MoT(nn.Module):
    """The two experts; their blocks share one self-attention per layer. Only the cached path of infer_action."""

    def __init__(self, video, action):
        super().__init__()
        self.mixtures = nn.ModuleDict({"video": video, "action": action})
        self.num_heads = video.num_heads

    def prefill_video_cache(self, pre, video_mask):
        """The video prefix through every video block with video-only self-attention; per layer its K (after
        RMSNorm and RoPE) and V."""
        x, cache = pre["tokens"], []
        for blk in self.mixtures["video"].blocks:
            mods = blk.split_modulation(pre["t_mod"])
            q, k, v = blk.qkv(x, pre["freqs"], mods)
            x = blk.post(x, attention(q, k, v, self.num_heads, video_mask), mods, pre["context"], pre["context_mask"])
            cache.append((k, v))
        return cache

    def forward_action_with_video_cache(self, pre, cache, action_mask):
        """Action queries against [cached video K/V ; current action K/V], the action rows of the joint mask."""
        x = pre["tokens"]
        for blk, (kv, vv) in zip(self.mixtures["action"].blocks, cache):
            mods = blk.split_modulation(pre["t_mod"])
            q, k, v = blk.qkv(x, pre["freqs"], mods)
            out = attention(q, torch.cat([kv, k], dim=1), torch.cat([vv, v], dim=1), self.num_heads, action_mask)
            x = blk.post(x, out, mods, pre["context"], pre["context_mask"])
        return x


# --------------------------------------------------------------------------------------------------------
# The normalizer (normalizer.py, SingleFieldLinearNormalizer, use_stepwise_action_norm: False)


class LinearNormalizer:
    """forward: clamp(x * scale + offset, -5, 5); backward: (x - offset) / scale (no clamp)."""

    STD_REG, RANGE_TOL = 1e-8, 1e-4

    def __init__(self, stats_global, mode, dtype=F64):
        s = {k: torch.as_tensor(np.asarray(v, dtype=np.float32)).to(dtype) for k, v in stats_global.items()}
        if mode == "z-score":
            scale = 1.0 / (s["std"] + self.STD_REG)
            offset = -s["mean"] / (s["std"] + self.STD_REG)
        else:
            if mode == "min/max":
                lo, hi = s["min"], s["max"]
            elif mode == "q01/q99":
                lo, hi = s["q01"], s["q99"]
            else:  # "const_min/const_max"
                a, b = (float(v) for v in mode.split("/"))
                lo, hi = torch.full_like(s["min"], a), torch.full_like(s["max"], b)
            rng = hi - lo
            ignore = rng < self.RANGE_TOL
            rng = torch.where(ignore, torch.full_like(rng, 2.0), rng)
            scale = 2.0 / rng
            offset = torch.where(ignore, -lo, -1.0 - scale * lo)
        self.mode, self.scale, self.offset, self.dtype = mode, scale, offset, dtype

    def forward(self, x):
        return torch.clamp(torch.as_tensor(x).to(self.dtype) * self.scale + self.offset, -5.0, 5.0)

    def backward(self, x):
        return (torch.as_tensor(x).to(self.dtype) - self.offset) / self.scale


def load_dataset_stats(path):
    """An upstream `<ckpt>_dataset_stats.json` -> {"state": {name: array}, "action": {...}} of the global_* arrays
    of the single merged key "default" (float32, as upstream's load_dataset_stats_from_json)."""
    with open(path, encoding="utf-8") as f:
        data = json.load(f)
    out = {}
    for group in ("state", "action"):
        field = data[group]
        if list(field.keys()) != ["default"]:
            raise ValueError(f"{path}: {group}: expected the single key 'default', got {list(field.keys())}")
        g = field["default"]
        out[group] = {k[len("global_"):]: np.asarray(v, dtype=np.float32) for k, v in g.items() if k.startswith("global_")}
    return out


# --------------------------------------------------------------------------------------------------------
# Architecture


def _plain(cfg):
    return {k: v for k, v in cfg.items()}


def arch_from_config_yaml(path):
    """An upstream training run's resolved config.yaml (runtime.py run_training: OmegaConf.save of the whole cfg)."""
    import yaml
    with open(path) as f:
        cfg = yaml.safe_load(f)
    m, proc = cfg["model"], cfg["data"]["train"]["processor"]
    if proc.get("use_stepwise_action_norm", False):
        raise ValueError(f"{path}: data.train.processor.use_stepwise_action_norm: true is not supported")
    if proc.get("norm_exception_mode") not in (None, {}):
        raise ValueError(f"{path}: data.train.processor.norm_exception_mode is not supported")
    sched = m.get("action_scheduler") or {}
    return {
        "video_dit_config": _plain(m["video_dit_config"]),
        "action_dit_config": _plain(m["action_dit_config"]),
        "proprio_dim": m.get("proprio_dim", proc.get("proprio_output_dim")),
        "infer_shift": float(sched.get("infer_shift", 5.0)),
        "num_train_timesteps": int(sched.get("num_train_timesteps", 1000)),
        "norm_default_mode": proc.get("norm_default_mode"),
    }


def arch_from_export_config(path):
    """Our export's config.json -> the same dict (for checking against fastwam_reference.py on `wam synth`)."""
    with open(path) as f:
        c = json.load(f)

    def expert(e):
        d = dict(c[e])
        d["attn_head_dim"] = d.pop("head_dim")
        d.pop("horizon", None)
        return d

    return {"video_dit_config": expert("video"), "action_dit_config": expert("action"),
            "proprio_dim": c["context"]["proprio_dim"], "infer_shift": float(c["schedule"]["shift"]),
            "num_train_timesteps": 1000, "norm_default_mode": None}


def _check_arch(arch):
    v, a = arch["video_dit_config"], arch["action_dit_config"]
    for k, want in (("seperated_timestep", True), ("fuse_vae_embedding_in_latents", True),
                    ("video_attention_mask_mode", "first_frame_causal")):
        if v.get(k, want) != want:
            raise ValueError(f"video_dit_config.{k}: infer_action needs {want!r}, got {v.get(k)!r}")
    for k in ("num_heads", "attn_head_dim", "num_layers"):
        if int(v[k]) != int(a[k]):
            raise ValueError(f"{k}: the experts differ ({v[k]} vs {a[k]}); MoT needs them equal")
    d = int(v["attn_head_dim"])
    pairs = sum(p // 2 for p in (d - 2 * (d // 3), d // 3, d // 3))
    if d % 2 or pairs != d // 2:
        raise ValueError(f"video_dit_config.attn_head_dim {d}: upstream's 3D RoPE split ({d - 2 * (d // 3)}, {d // 3}, "
                         f"{d // 3}) gives {pairs} frequencies for the {d // 2} pairs of a head, so upstream's "
                         "rope_apply fails on this model (it needs head_dim // 3 even: 12, 24, 32, ..., 128)")


# --------------------------------------------------------------------------------------------------------
# The model


def default_noise(horizon, action_dim, seed=42):
    """Upstream's x_1: torch.randn((1, H, A), generator=torch.Generator('cpu').manual_seed(seed)), float32 [H, A]."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    return torch.randn((1, horizon, action_dim), generator=g, device="cpu", dtype=torch.float32)[0]


def build_inference_schedule(k, shift, num_train_timesteps=1000, dtype=torch.float32):
    """u = linspace(1, 0, K+1), sigma = shift u / (1 + (shift - 1) u), timesteps = 1000 sigma[:-1],
    deltas = sigma[1:] - sigma[:-1]; upstream computes it in float32."""
    u = torch.linspace(1.0, 0.0, k + 1, dtype=dtype)
    sigma = shift * u / (1.0 + (shift - 1.0) * u)
    return sigma[:-1] * float(num_train_timesteps), sigma[1:] - sigma[:-1], sigma


class UpstreamFastWAM(nn.Module):
    def __init__(self, ckpt, stats=None, arch=None, mode=None, dtype=F64):
        """ckpt: a `.pt` path or an already loaded payload dict. stats: an upstream *_dataset_stats.json path (or
        None: no normalizer). arch: a dict (see arch_from_config_yaml) or a config.yaml path. mode: the stats mode
        (z-score | min/max | q01/q99); default the arch's norm_default_mode."""
        super().__init__()
        if isinstance(arch, str):
            arch = arch_from_config_yaml(arch)
        _check_arch(arch)
        self.arch, self.dtype = arch, dtype
        vcfg, acfg = arch["video_dit_config"], arch["action_dit_config"]
        self.mot = MoT(WanVideoDiT(**vcfg), ActionDiT(**acfg))
        text_dim = int(vcfg["text_dim"])
        self.proprio_dim = arch.get("proprio_dim")
        self.proprio_encoder = nn.Linear(int(self.proprio_dim), text_dim) if self.proprio_dim else None
        payload = ckpt if isinstance(ckpt, dict) else torch.load(ckpt, map_location="cpu", weights_only=True)
        self.to(F64)  # load every weight exactly (bf16 and f32 values are exact in float64), then cast
        self._load(payload)
        self.to(dtype)
        self.eval()
        self.shift = float(arch.get("infer_shift", 5.0))
        self.num_train_timesteps = int(arch.get("num_train_timesteps", 1000))
        self.mode = mode or arch.get("norm_default_mode")
        self.normalizers = None
        if stats is not None:
            if self.mode is None:
                raise ValueError("a stats file needs a mode (z-score | min/max | q01/q99)")
            st = load_dataset_stats(stats) if isinstance(stats, str) else stats
            ndt = F64 if dtype == F64 else torch.float32  # upstream's normalizer is float32
            self.normalizers = {g: LinearNormalizer(st[g], self.mode, ndt) for g in ("state", "action")}

    def _load(self, payload):
        if "mot" not in payload:
            raise ValueError("checkpoint: no 'mot' key" + (" (a legacy video-only 'dit' payload)" if "dit" in payload else ""))
        mot = {k: v.float() if v.dtype == torch.bfloat16 else v for k, v in payload["mot"].items()}
        self.mot.load_state_dict({k: v.to(F64) for k, v in mot.items()}, strict=True)
        if self.proprio_encoder is not None:
            pe = payload.get("proprio_encoder")
            if pe is None:
                raise ValueError("checkpoint: no 'proprio_encoder' but the architecture has proprio_dim")
            self.proprio_encoder.load_state_dict({k: v.to(F64) for k, v in pe.items()}, strict=True)

    # ---- the normalizer

    def normalize_state(self, state):
        return self.normalizers["state"].forward(state)

    def denormalize_action(self, action_n):
        return self.normalizers["action"].backward(action_n)

    # ---- infer_action

    @torch.no_grad()
    def prefill(self, text, obs_latent, proprio, text_mask=None):
        """Context (text then the proprio token, mask + one True) and the video prefill at t = 0 over the
        observation latent [in_dim, 1, h, w]. -> (context, context_mask, video K/V cache, video_seq_len)."""
        dt = self.dtype
        ctx = torch.as_tensor(np.asarray(text, dtype=np.float32) if not torch.is_tensor(text) else text).to(dt)[None]
        mask = torch.ones(ctx.shape[:2], dtype=torch.bool) if text_mask is None else \
            (torch.as_tensor(np.asarray(text_mask)).reshape(1, -1) != 0)
        if self.proprio_encoder is not None and proprio is not None:
            p = torch.as_tensor(proprio).reshape(1, -1).to(dt)
            tok = self.proprio_encoder(p.unsqueeze(1)).to(ctx.dtype)
            ctx = torch.cat([ctx, tok], dim=1)
            mask = torch.cat([mask, torch.ones((1, 1), dtype=torch.bool)], dim=1)
        lat = torch.as_tensor(obs_latent).to(dt)
        if lat.dim() == 4:
            lat = lat[None]
        video = self.mot.mixtures["video"]
        pre = video.pre_dit(lat, torch.zeros((1,), dtype=dt), ctx, mask)
        sv, tpf = pre["tokens"].shape[1], pre["tokens_per_frame"]
        vmask = torch.ones((sv, sv), dtype=torch.bool)  # first_frame_causal: the first frame sees only itself
        vmask[: min(tpf, sv), min(tpf, sv):] = False
        cache = self.mot.prefill_video_cache(pre, vmask)
        return ctx, mask, cache, sv, tpf

    @torch.no_grad()
    def velocity(self, x, timestep, ctx, mask, cache, sv, tpf):
        """One action evaluation: x [1, H, A], timestep [1] (0..1000 units) -> pred [1, H, A]."""
        action = self.mot.mixtures["action"]
        pre = action.pre_dit(x, timestep, ctx, mask)
        h = x.shape[1]
        amask = torch.zeros((h, sv + h), dtype=torch.bool)  # action rows of the joint mask
        amask[:, : min(tpf, sv)] = True  # the first video frame
        amask[:, sv:] = True  # every action token
        return action.head(self.mot.forward_action_with_video_cache(pre, cache, amask))

    @torch.no_grad()
    def infer_action(self, text, obs_latent, noise=None, state=None, proprio=None, num_inference_steps=10,
                     sigma_shift=None, text_mask=None, horizon=32, seed=42, schedule_dtype=torch.float32,
                     schedule=None):
        """text [L, text_dim] (pad rows already zeroed, as encode_prompt does), obs_latent [in_dim, 1, h, w],
        noise [H, A] (default: upstream's seeded randn with `horizon` and `seed`), state [P] in robot units
        (normalized here) or proprio [P] already normalized. -> dict of float64 (or the model dtype) tensors:
        action_normalized [H, A] (infer_action's output), action [H, A] (denormalized, if stats were given),
        proprio [P] (the normalized state), timesteps, deltas, sigmas. schedule=(timesteps, deltas) replaces
        upstream's schedule (for diagnosing schedule rounding only)."""
        dt = self.dtype
        if proprio is None and state is not None:
            proprio = self.normalize_state(state)
        if noise is None:
            noise = default_noise(horizon, self.mot.mixtures["action"].action_dim, seed)
        x = torch.as_tensor(noise).reshape(1, -1, self.mot.mixtures["action"].action_dim).to(dt)
        ctx, mask, cache, sv, tpf = self.prefill(text, obs_latent, proprio, text_mask)
        shift = self.shift if sigma_shift is None else float(sigma_shift)
        ts, ds, sig = build_inference_schedule(num_inference_steps, shift, self.num_train_timesteps, schedule_dtype)
        if schedule is not None:
            ts, ds = schedule
        for t, d in zip(ts, ds):
            v = self.velocity(x, t.reshape(1).to(dt), ctx, mask, cache, sv, tpf)
            x = x + v * d.to(x.dtype)  # scheduler.step: sample + model_output * delta
        out = {"action_normalized": x[0], "proprio": proprio, "timesteps": ts, "deltas": ds, "sigmas": sig}
        if self.normalizers is not None:
            out["action"] = self.denormalize_action(x[0].to(self.normalizers["action"].dtype))
        return out


# --------------------------------------------------------------------------------------------------------
# Self-check against tests/reference/fastwam_reference.py (our docs' reference) on a `wam synth` export


def pt_payload_from_export(export_dir, step=0):
    """A `.pt` payload in upstream's layout (mot, step, torch_dtype, proprio_encoder) from an export's base
    weights (FastWAM names: the mot keys plus proprio_encoder.*)."""
    tensors, _ = safetensors_io.read(os.path.join(export_dir, "model.safetensors"))
    mot, pe = {}, {}
    for name, arr in tensors.items():
        t = torch.from_numpy(np.ascontiguousarray(arr).astype(np.float32))
        if name.startswith("proprio_encoder."):
            pe[name[len("proprio_encoder."):]] = t
        else:
            mot[name] = t
    return {"mot": mot, "step": step, "torch_dtype": "torch.float32", "proprio_encoder": pe}


def upstream_stats_from_export(export_dir, path):
    """Writes an upstream-format stats file (z-score) with the export's stats.json mean/std (float32-rounded)."""
    with open(os.path.join(export_dir, "stats.json")) as f:
        s = json.load(f)
    out = {}
    for g in ("state", "action"):
        m = np.asarray(s[g]["mean"], dtype=np.float32)
        sd = np.asarray(s[g]["std"], dtype=np.float32)
        d = {}
        for kind, base in (("min", m - 2 * sd), ("max", m + 2 * sd), ("q01", m - 1.5 * sd), ("q99", m + 1.5 * sd),
                           ("mean", m), ("std", sd)):
            base = np.asarray(base, dtype=np.float32)
            d[f"stepwise_{kind}"] = [base.tolist()]
            d[f"global_{kind}"] = base.tolist()
        out[g] = {"default": d}
    out["num_episodes"], out["num_transition"] = 1, 1
    with open(path, "w", encoding="utf-8") as f:
        json.dump(out, f, ensure_ascii=False, indent=2)


def _teacher_rollout(ref, noise, k, pro):
    """Our reference's fixed-budget policy with the teacher u (docs/fastwam.md "The policy": preview, recycling,
    K - 1 updates)."""
    x1 = torch.as_tensor(np.asarray(noise, dtype=np.float64))
    u_pre, _ = ref.u(x1, 1.0, 0.0, pro, teacher=True)
    x0_hat = x1 - u_pre
    if k == 1:
        return x0_hat
    s = ref.sigmas(k)
    x = s[1] * x1 + (1 - s[1]) * x0_hat
    for i in range(1, k):
        vel, _ = ref.u(x, float(s[i]), float(s[i + 1]), pro, teacher=True)
        x = x - (s[i] - s[i + 1]) * vel
    return x


def self_check(wam, workdir, presets=("tiny", "small"), tasks=("robotwin", "libero"), seeds=(0, 1),
               budgets=(1, 2, 4, 10), tol=1e-10):
    """Cross-checks UpstreamFastWAM (this file, from upstream's code) with FastWAMReference (from our docs) on
    `wam synth` exports: normalized and robot-unit actions with the same float64 schedule must agree within `tol`;
    the difference with upstream's own float32 schedule is reported. Returns (failures, lines)."""
    import subprocess
    import fastwam_reference as fr
    fails, lines = 0, []
    for preset in presets:
        for task in tasks:
            for seed in seeds:
                ex = os.path.join(workdir, f"{preset}-{task}-{seed}")
                if not os.path.exists(os.path.join(ex, "config.json")):
                    subprocess.run([wam, "synth", "--preset", preset, "--task", task, "--seed", str(seed), "-o", ex],
                                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                ref = fr.FastWAMReference(ex)
                arch = arch_from_export_config(os.path.join(ex, "config.json"))
                stats_path = os.path.join(workdir, f"{preset}-{task}-{seed}_dataset_stats.json")
                upstream_stats_from_export(ex, stats_path)
                up = UpstreamFastWAM(pt_payload_from_export(ex), stats_path, arch, mode="z-score")
                stats32 = {g: {k: np.asarray(v, np.float32).astype(np.float64) for k, v in ref.stats[g].items()}
                           for g in ("state", "action")}  # what the upstream-format file holds
                cfg = ref.config
                h, a, l = cfg["action"]["horizon"], cfg["action"]["action_dim"], cfg["context"]["text_len"]
                td, p = cfg["video"]["text_dim"], cfg["context"]["proprio_dim"]
                lat = (cfg["video"]["in_dim"], 1, cfg["observation"]["latent_h"], cfg["observation"]["latent_w"])
                rng = np.random.default_rng(100 + seed)
                noise = rng.standard_normal((h, a)).astype(np.float32)
                text = rng.standard_normal((l, td)).astype(np.float32)
                text[l - max(1, l // 4):] = 0  # pads zeroed, mask all ones (upstream's encode_prompt)
                state = (stats32["state"]["mean"] + stats32["state"]["std"] * rng.standard_normal(p)).astype(np.float32)
                obs = rng.standard_normal(lat).astype(np.float32)
                up_prop = up.normalize_state(state)
                dprop = float((up_prop - fr.normalize_state(state, stats32)).abs().max())
                pro = ref.prologue(text, np.ones(l + 1, np.uint8), up_prop, obs, teacher=True)
                for k in budgets:
                    mine = up.infer_action(text, obs, noise=noise, state=state, num_inference_steps=k,
                                           schedule_dtype=F64)
                    mine32 = up.infer_action(text, obs, noise=noise, state=state, num_inference_steps=k)
                    ours = _teacher_rollout(ref, noise, k, pro)
                    ours_a = fr.denormalize_action(ours, stats32)
                    d64 = float((mine["action_normalized"] - ours).abs().max())
                    d64a = float((mine["action"] - ours_a).abs().max())
                    d32 = float((mine32["action_normalized"] - ours).abs().max())
                    ok = max(d64, d64a, dprop) <= tol
                    fails += not ok
                    lines.append(f"{'ok  ' if ok else 'FAIL'} {preset} {task} seed {seed} K={k:2d}: |upstream - ours| "
                                 f"{d64:.1e} normalized, {d64a:.1e} robot units, {dprop:.1e} normalized state "
                                 f"(float64 schedule); {d32:.1e} with upstream's float32 schedule; "
                                 f"max|a| {float(ours.abs().max()):.2f}")
    return fails, lines


def main(argv):
    import argparse
    import tempfile
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--self-check", metavar="WAM", help="cross-check with fastwam_reference.py on `WAM synth` exports")
    ap.add_argument("--workdir", help="where the synthetic exports go (default: a temporary directory)")
    ap.add_argument("--presets", default="tiny,small")
    args = ap.parse_args(argv)
    if not args.self_check:
        ap.print_help()
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        fails, lines = self_check(args.self_check, args.workdir or tmp, presets=args.presets.split(","))
    print("\n".join(lines))
    print(f"{len(lines) - fails} passed, {fails} failed")
    return 1 if fails else 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    sys.exit(main(sys.argv[1:]))
