"""An independent float64 PyTorch implementation of the fastwam family, written from docs/fastwam.md and
docs/export-format.md (the engine's contract), for golden tests of the C++ engine.

    ref = FastWAMReference("EXPORT_DIR")
    pro = ref.prologue(text, context_mask, state_normalized, obs_latent)
    velocity, hidden = ref.u(x, t, r, pro)                 # student (LoRA + interval embedding)
    velocity, hidden = ref.u(x, t, r, ref.prologue(..., teacher=True), teacher=True)
    risk, benefit = ref.scheduler(hidden, velocity, state_normalized, text, text_mask)
    action_n, preview = ref.rollout(noise, K, pro)

Every weight is loaded from the export's files and converted to float64; inputs may be numpy arrays or
tensors of any float dtype and are converted to float64. Module attribute names mirror the FastWAM
state-dict names, so the base weights load with load_state_dict(strict=True).

FastWAMReference(EXPORT_DIR, dtype=torch.float32 or torch.bfloat16, merge_lora=True) is the same model in a
deployment's precision, for the PyTorch and ONNX Runtime peers in bench/peers/ (the goldens use the float64
default only).
"""

import json
import math
import os

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

try:
    from . import safetensors_io
except ImportError:  # run as a plain script from this directory
    import safetensors_io

DT = torch.float64


def _t(x, dtype=DT):
    """numpy / tensor / number -> float64 (or `dtype`) tensor."""
    if isinstance(x, torch.Tensor):
        return x.to(dtype)
    return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=DT).to(dtype)


# --------------------------------------------------------------------------------------------------------
# Building blocks (docs/fastwam.md "Building blocks")


class AdapterSwitch:
    """Shared by every Linear: the student runs with adapters enabled, the teacher with them disabled."""

    def __init__(self):
        self.enabled = True


class Linear(nn.Linear):
    """x W^T + b, plus an optional unmerged LoRA branch s * B (A x) (+ bias delta) when adapters are on."""

    def __init__(self, in_features, out_features, switch, dtype=DT):
        super().__init__(in_features, out_features, bias=True, dtype=dtype)
        self.switch = switch
        self.lora = None  # (A [r, in], B [out, r], scale, bias_delta [out] or None); not in the state dict

    def forward(self, x):
        y = F.linear(x, self.weight, self.bias)
        if self.lora is not None and self.switch.enabled:
            a, b, scale, bias_delta = self.lora
            y = y + scale * F.linear(F.linear(x, a), b)
            if bias_delta is not None:
                y = y + bias_delta
        return y


class RMSNorm(nn.Module):
    """x / sqrt(mean(x^2) + eps) * w over the whole last axis (the full Ai width, not per head)."""

    def __init__(self, dim, eps, dtype=DT):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim, dtype=dtype))

    def forward(self, x):
        return x / torch.sqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


def layer_norm(x, eps):
    """LayerNorm over the last axis without affine."""
    return F.layer_norm(x, (x.shape[-1],), eps=eps)


def sinusoid(t, freq_dim, dtype=DT):
    """[cos(1000 t f_i) ; sin(1000 t f_i)], f_i = 10000^(-i/h), i < h = freq_dim/2; t in sigma units. t may be
    a 0-dim tensor (a traced input)."""
    h = freq_dim // 2
    f = torch.pow(torch.tensor(10000.0, dtype=DT), -torch.arange(h, dtype=DT) / h).to(dtype)
    arg = 1000.0 * _t(t, dtype).reshape(()) * f
    return torch.cat([torch.cos(arg), torch.sin(arg)])


def rope_angles_1d(positions, dim):
    """[S, dim/2] angles pos * w_j with w_j = 10000^(-2j/dim)."""
    j = torch.arange(dim // 2, dtype=DT)
    w = torch.pow(torch.tensor(10000.0, dtype=DT), -2.0 * j / dim)
    return positions.to(DT)[:, None] * w[None, :]


def video_rope_parts(d):
    """Wan's split of the head dim into frame / height / width parts."""
    return d - 4 * (d // 6), 2 * (d // 6), 2 * (d // 6)


def rope_angles_video(coords, d):
    """coords [S, 3] (f, h, w) -> [S, d/2] angles, the three parts concatenated in (f, h, w) order."""
    parts = video_rope_parts(d)
    return torch.cat([rope_angles_1d(coords[:, i], parts[i]) for i in range(3)], dim=1)


def apply_rope(x, angles, heads, d):
    """x [S, heads*d]; every head's pairs (2j, 2j+1) rotated as complex numbers by angles [S, d/2]."""
    s = x.shape[0]
    xp = x.reshape(s, heads, d // 2, 2)
    re, im = xp[..., 0], xp[..., 1]
    c = torch.cos(angles)[:, None, :].to(x.dtype)  # angles stay float64: only their cos / sin take x's dtype
    sn = torch.sin(angles)[:, None, :].to(x.dtype)
    out = torch.stack([re * c - im * sn, re * sn + im * c], dim=-1)
    return out.reshape(s, heads * d)


def attention(q, k, v, heads, d, key_mask=None):
    """q [Sq, heads*d], k/v [Sk, heads*d]; softmax(q k^T / sqrt(d)) v per head; key_mask [Sk] bool keeps keys."""
    sq, sk = q.shape[0], k.shape[0]
    qh = q.reshape(sq, heads, d).transpose(0, 1)
    kh = k.reshape(sk, heads, d).transpose(0, 1)
    vh = v.reshape(sk, heads, d).transpose(0, 1)
    scores = qh @ kh.transpose(1, 2) / math.sqrt(d)
    if key_mask is not None:
        scores = scores.masked_fill(~key_mask[None, None, :], float("-inf"))
    out = torch.softmax(scores, dim=-1) @ vh
    return out.transpose(0, 1).reshape(sq, heads * d)


# --------------------------------------------------------------------------------------------------------
# Modules named as FastWAM's state dict


def _mlp(i, o, act, switch, dtype=DT):
    return nn.Sequential(Linear(i, o, switch, dtype), act, Linear(o, o, switch, dtype))


class Attn(nn.Module):
    def __init__(self, c, ai, eps, switch, dtype=DT):
        super().__init__()
        self.q = Linear(c, ai, switch, dtype)
        self.k = Linear(c, ai, switch, dtype)
        self.v = Linear(c, ai, switch, dtype)
        self.o = Linear(ai, c, switch, dtype)
        self.norm_q = RMSNorm(ai, eps, dtype)
        self.norm_k = RMSNorm(ai, eps, dtype)


class Block(nn.Module):
    """One Wan block (docs/fastwam.md "Wan block"), split so the joint attention can be assembled outside."""

    def __init__(self, c, f, ai, eps, switch, dtype=DT):
        super().__init__()
        self.eps = eps
        self.modulation = nn.Parameter(torch.zeros(1, 6, c, dtype=dtype))
        self.self_attn = Attn(c, ai, eps, switch, dtype)
        self.norm3 = nn.LayerNorm(c, eps=eps, elementwise_affine=True, dtype=dtype)
        self.cross_attn = Attn(c, ai, eps, switch, dtype)
        self.ffn = nn.Sequential(Linear(c, f, switch, dtype), nn.GELU(approximate="tanh"), Linear(f, c, switch, dtype))

    def mod(self, t_proj):
        """modulation + time_projection(e) -> rows shift1, scale1, gate1, shift2, scale2, gate2."""
        m = self.modulation[0] + t_proj.reshape(6, -1)
        return [m[i] for i in range(6)]

    def qkv(self, x, mods, angles, heads, d):
        shift1, scale1 = mods[0], mods[1]
        m1 = layer_norm(x, self.eps) * (1 + scale1) + shift1
        q = self.self_attn.norm_q(self.self_attn.q(m1))
        k = self.self_attn.norm_k(self.self_attn.k(m1))
        v = self.self_attn.v(m1)
        return apply_rope(q, angles, heads, d), apply_rope(k, angles, heads, d), v

    def cross_kv(self, ctx_e):
        return self.cross_attn.norm_k(self.cross_attn.k(ctx_e)), self.cross_attn.v(ctx_e)

    def finish(self, x, attn_out, mods, k_ctx, v_ctx, ctx_mask, heads, d):
        gate1, shift2, scale2, gate2 = mods[2], mods[3], mods[4], mods[5]
        x = x + gate1 * self.self_attn.o(attn_out)
        n3 = self.norm3(x)
        q = self.cross_attn.norm_q(self.cross_attn.q(n3))
        x = x + self.cross_attn.o(attention(q, k_ctx, v_ctx, heads, d, ctx_mask))
        m2 = layer_norm(x, self.eps) * (1 + scale2) + shift2
        return x + gate2 * self.ffn(m2)


class Expert(nn.Module):
    def __init__(self, cfg, switch, dtype=DT):
        super().__init__()
        c, f = cfg["hidden_dim"], cfg["ffn_dim"]
        ai = cfg["num_heads"] * cfg["head_dim"]
        self.text_embedding = _mlp(cfg["text_dim"], c, nn.GELU(approximate="tanh"), switch, dtype)
        self.time_embedding = _mlp(cfg["freq_dim"], c, nn.SiLU(), switch, dtype)
        self.time_projection = nn.Sequential(nn.SiLU(), Linear(c, 6 * c, switch, dtype))
        self.blocks = nn.ModuleList([Block(c, f, ai, cfg["eps"], switch, dtype) for _ in range(cfg["num_layers"])])


class VideoHead(nn.Module):
    def __init__(self, c, out, switch, dtype=DT):
        super().__init__()
        self.head = Linear(c, out, switch, dtype)
        self.modulation = nn.Parameter(torch.zeros(1, 2, c, dtype=dtype))


class VideoExpert(Expert):
    def __init__(self, cfg, switch, dtype=DT):
        super().__init__(cfg, switch, dtype)
        c = cfg["hidden_dim"]
        p = cfg["patch_size"]
        self.patch_embedding = nn.Conv3d(cfg["in_dim"], c, kernel_size=p, stride=p, dtype=dtype)
        self.head = VideoHead(c, cfg["out_dim"] * p[0] * p[1] * p[2], switch, dtype)


class ActionExpert(Expert):
    def __init__(self, cfg, switch, dtype=DT):
        super().__init__(cfg, switch, dtype)
        c = cfg["hidden_dim"]
        self.action_encoder = Linear(cfg["action_dim"], c, switch, dtype)
        self.head = Linear(c, cfg["action_dim"], switch, dtype)


class FastWAM(nn.Module):
    def __init__(self, config, switch, dtype=DT):
        super().__init__()
        v, a = config["video"], config["action"]
        self.proprio_encoder = Linear(config["context"]["proprio_dim"], v["text_dim"], switch, dtype)
        self.mixtures = nn.ModuleDict({"video": VideoExpert(v, switch, dtype),
                                       "action": ActionExpert(a, switch, dtype)})


class Scheduler(nn.Module):
    """The risk-benefit scheduler (docs/fastwam.md "Scheduler graph"); names as scheduler.safetensors."""

    GROUPS = ("action_hidden", "action_velocity", "state", "instruction")

    def __init__(self, config, group_keys):
        super().__init__()
        s = config["scheduler"]
        w, c, a = s["width"], config["action"]["hidden_dim"], config["action"]["action_dim"]
        dims = (2 * c, 2 * a, config["context"]["proprio_dim"], config["action"]["text_dim"])
        switch = AdapterSwitch()
        self.groups = nn.ModuleDict({k: Linear(d, w, switch) for k, d in zip(group_keys, dims)})
        self.group_keys = list(group_keys)
        self.group_embedding = nn.Parameter(torch.zeros(4, w, dtype=DT))
        self.risk_query = nn.Parameter(torch.zeros(1, w, dtype=DT))
        self.budget_queries = nn.Parameter(torch.zeros(len(config["budgets"]), w, dtype=DT))
        self.encoder = nn.Module()
        self.encoder.layers = nn.ModuleList([
            nn.TransformerEncoderLayer(d_model=w, nhead=s["heads"], dim_feedforward=s["ffn"], dropout=0.0,
                                       activation="gelu", norm_first=True, batch_first=True,
                                       layer_norm_eps=1e-5, dtype=DT)
            for _ in range(s["layers"])])
        self.norm_out = nn.LayerNorm(w, eps=1e-5, dtype=DT)
        m = len(s["modalities"])
        self.risk_head = Linear(w, m, switch)
        self.benefit_head = Linear(w, m, switch)

    def tokens(self, hidden, velocity, state, text, text_mask):
        """The input sequence [4 + 1 + B, W] before the encoder."""
        keep = text_mask != 0
        if bool(keep.any()):
            instruction = text[keep].mean(0)
        else:
            instruction = torch.zeros(text.shape[1], dtype=text.dtype)
        feats = [
            torch.cat([hidden.mean(0), hidden.pow(2).mean(0).sqrt()]),
            torch.cat([velocity.mean(0), velocity.pow(2).mean(0).sqrt()]),
            state,
            instruction,
        ]
        toks = [self.groups[k](f) + self.group_embedding[g] for g, (k, f) in enumerate(zip(self.group_keys, feats))]
        return torch.cat([torch.stack(toks), self.risk_query, self.budget_queries], dim=0)

    def encode(self, seq):
        x = seq[None]
        for layer in self.encoder.layers:
            x = layer(x)
        return x[0]

    def forward(self, hidden, velocity, state, text, text_mask):
        seq = self.norm_out(self.encode(self.tokens(hidden, velocity, state, text, text_mask)))
        risk = torch.sigmoid(self.risk_head(seq[4]))
        benefit = torch.sigmoid(self.benefit_head(seq[5:]))
        return risk, benefit


def encoder_by_hand(sched, seq):
    """The pre-LN encoder stack written out from its formula (used to check nn.TransformerEncoderLayer):
    x += out_proj(MHA(LN1(x))); x += linear2(GELU_erf(linear1(LN2(x))))."""
    x = seq
    for layer in sched.encoder.layers:
        w = x.shape[1]
        heads = layer.self_attn.num_heads
        d = w // heads
        h = F.layer_norm(x, (w,), layer.norm1.weight, layer.norm1.bias, 1e-5)
        wq, wk, wv = layer.self_attn.in_proj_weight.split(w, 0)
        bq, bk, bv = layer.self_attn.in_proj_bias.split(w, 0)
        a = attention(h @ wq.T + bq, h @ wk.T + bk, h @ wv.T + bv, heads, d)
        x = x + a @ layer.self_attn.out_proj.weight.T + layer.self_attn.out_proj.bias
        h = F.layer_norm(x, (w,), layer.norm2.weight, layer.norm2.bias, 1e-5)
        g = h @ layer.linear1.weight.T + layer.linear1.bias
        g = 0.5 * g * (1 + torch.erf(g / math.sqrt(2.0)))
        x = x + g @ layer.linear2.weight.T + layer.linear2.bias
    return x


# --------------------------------------------------------------------------------------------------------
# Loading

# diffusers (WanTransformer3DModel) names -> Wan names, inside mixtures.<e>.
_DIFFUSERS_BLOCK = [
    ("attn1.to_q.", "self_attn.q."), ("attn1.to_k.", "self_attn.k."), ("attn1.to_v.", "self_attn.v."),
    ("attn1.to_out.0.", "self_attn.o."), ("attn1.norm_q.", "self_attn.norm_q."),
    ("attn1.norm_k.", "self_attn.norm_k."),
    ("attn2.to_q.", "cross_attn.q."), ("attn2.to_k.", "cross_attn.k."), ("attn2.to_v.", "cross_attn.v."),
    ("attn2.to_out.0.", "cross_attn.o."), ("attn2.norm_q.", "cross_attn.norm_q."),
    ("attn2.norm_k.", "cross_attn.norm_k."),
    ("norm2.", "norm3."), ("ffn.net.0.proj.", "ffn.0."), ("ffn.net.2.", "ffn.2."),
]
_DIFFUSERS_TOP = [
    ("condition_embedder.time_embedder.linear_1.", "time_embedding.0."),
    ("condition_embedder.time_embedder.linear_2.", "time_embedding.2."),
    ("condition_embedder.time_proj.", "time_projection.1."),
    ("condition_embedder.text_embedder.linear_1.", "text_embedding.0."),
    ("condition_embedder.text_embedder.linear_2.", "text_embedding.2."),
]


def to_fastwam_name(name):
    """Maps a diffusers-named tensor to its FastWAM name; FastWAM names pass through unchanged."""
    for e in ("video", "action"):
        pre = f"mixtures.{e}."
        if not name.startswith(pre):
            continue
        rest = name[len(pre):]
        if rest.startswith("blocks."):
            _, n, tail = rest.split(".", 2)
            if tail == "scale_shift_table":
                return f"{pre}blocks.{n}.modulation"
            for a, b in _DIFFUSERS_BLOCK:
                if tail.startswith(a):
                    return f"{pre}blocks.{n}.{b}{tail[len(a):]}"
            return name
        if rest == "scale_shift_table":
            return pre + "head.modulation"
        if rest.startswith("proj_out."):  # the video head's Linear (the action head is a plain `head`)
            return pre + ("head.head." if e == "video" else "head.") + rest[len("proj_out."):]
        for a, b in _DIFFUSERS_TOP:
            if rest.startswith(a):
                return pre + b + rest[len(a):]
    return name


def base_weight_files(export_dir):
    """model.safetensors, or the shards the HF index names."""
    single = os.path.join(export_dir, "model.safetensors")
    index = os.path.join(export_dir, "model.safetensors.index.json")
    if os.path.exists(single):
        return [single]
    if os.path.exists(index):
        with open(index) as f:
            weight_map = json.load(f)["weight_map"]
        return [os.path.join(export_dir, s) for s in sorted(set(weight_map.values()))]
    raise FileNotFoundError(f"{export_dir}: neither model.safetensors nor model.safetensors.index.json")


def load_base_weights(export_dir):
    """model.safetensors, or the HF index plus shards -> {FastWAM name: float64 tensor}."""
    files = base_weight_files(export_dir)
    out = {}
    for path in files:
        tensors, _ = safetensors_io.read(path)
        for name, arr in tensors.items():
            fw = to_fastwam_name(name)
            if fw in out:
                raise ValueError(f"{path}: tensor {fw} given twice ({name})")
            out[fw] = _t(arr.astype(np.float64))
    return out


def copy_base_weights(model, export_dir):
    """Copies the base weights into `model`'s parameters (of any dtype) one memory-mapped tensor at a time, with
    the checks of load_state_dict(strict=True): for exports too big to hold twice in memory (base: 2 B values)."""
    params = dict(model.named_parameters())
    seen = set()
    for path in base_weight_files(export_dir):
        header, _, start = safetensors_io.read_header(path)
        data = np.memmap(path, dtype=np.uint8, mode="r")
        for name, info in header.items():
            fw = to_fastwam_name(name)
            if fw not in params:
                raise ValueError(f"{path}: tensor {name} is no parameter of the model")
            if fw in seen:
                raise ValueError(f"{path}: tensor {fw} given twice ({name})")
            seen.add(fw)
            shape = tuple(int(d) for d in info["shape"])
            if shape != tuple(params[fw].shape):
                raise ValueError(f"{path}: tensor {name}: shape {list(shape)}, the model wants {list(params[fw].shape)}")
            begin, end = (start + int(o) for o in info["data_offsets"])
            raw = data[begin:end]
            if info["dtype"] == "BF16":
                arr = safetensors_io.bf16_bits_to_f32(raw.view("<u2"))
            elif info["dtype"] in ("F32", "F64", "F16"):
                arr = raw.view({"F32": "<f4", "F64": "<f8", "F16": "<f2"}[info["dtype"]])
            else:
                raise ValueError(f"{path}: tensor {name}: dtype {info['dtype']} is not a float type")
            with torch.no_grad():
                params[fw].copy_(torch.from_numpy(np.ascontiguousarray(arr).reshape(shape)))
    missing = sorted(set(params) - seen)
    if missing:
        raise ValueError(f"{export_dir}: base weights missing: {missing}")


def load_stats(export_dir):
    with open(os.path.join(export_dir, "stats.json")) as f:
        s = json.load(f)
    return {g: {k: np.asarray(s[g][k], dtype=np.float64) for k in ("mean", "std")} for g in ("state", "action")}


def normalize_state(state, stats):
    """state_n = clamp((state - mean) / (std + 1e-8), -5, 5)."""
    m, s = _t(stats["state"]["mean"]), _t(stats["state"]["std"])
    return torch.clamp((_t(state) - m) / (s + 1e-8), -5.0, 5.0)


def denormalize_action(action_n, stats):
    """action = action_n * (std + 1e-8) + mean."""
    m, s = _t(stats["action"]["mean"]), _t(stats["action"]["std"])
    return _t(action_n) * (s + 1e-8) + m


def sigmas(k, shift):
    """sigma_i = shift u_i / (1 + (shift - 1) u_i), u_i = 1 - i/K, i = 0..K (float64 tensor [K+1])."""
    u = 1.0 - torch.arange(k + 1, dtype=DT) / k
    return shift * u / (1.0 + (shift - 1.0) * u)


class FastWAMReference:
    def __init__(self, export_dir, dtype=DT, merge_lora=False):
        """dtype: the model's weights and activations (float64 for the goldens; bench/peers runs float32 and
        bfloat16, with sinusoids, RoPE angles and the denoising state kept in float32 and the scheduler in
        float32). merge_lora: fold every adapter into its weight, W + s B A in float64, as a deployment does."""
        self.dir = export_dir
        self.dtype = dtype
        self.state_dtype = DT if dtype == DT else torch.float32
        with open(os.path.join(export_dir, "config.json")) as f:
            self.config = json.load(f)
        cfg = self.config
        if cfg.get("family") != "fastwam":
            raise ValueError(f"config.json: family: expected \"fastwam\", got {cfg.get('family')!r}")
        self.v, self.a = cfg["video"], cfg["action"]
        self.heads, self.d = self.a["num_heads"], self.a["head_dim"]
        assert self.v["num_heads"] == self.heads and self.v["head_dim"] == self.d
        # A teacher-only export (docs/export-format.md) has no interval section and no scheduler.
        self.gate = float(cfg["interval"]["gate"]) if "interval" in cfg else 0.0
        self.shift = float(cfg["schedule"]["shift"])
        self.budgets = list(cfg.get("budgets", list(range(1, 11))))
        self.switch = AdapterSwitch()
        self.model = FastWAM(cfg, self.switch, dtype)
        if dtype == DT:
            self.model.load_state_dict(load_base_weights(export_dir), strict=True)
        else:
            copy_base_weights(self.model, export_dir)
        self.model.eval()
        self.interval_embedding = None
        self.adapted = []
        self._load_adapter()
        if merge_lora:
            self._merge_lora()
        self._lora_to_dtype()
        self.sched = self._load_scheduler().to(self.state_dtype) if "scheduler" in cfg else None
        self.stats = load_stats(export_dir)

    # ---- loading

    def _load_adapter(self):
        adir = os.path.join(self.dir, "adapter")
        if not os.path.isdir(adir):
            return
        with open(os.path.join(adir, "adapter_config.json")) as f:
            acfg = json.load(f)
        if acfg.get("peft_type", "LORA") != "LORA":
            raise ValueError(f"adapter_config.json: peft_type: expected LORA, got {acfg.get('peft_type')}")
        r = int(acfg["r"])
        alpha = float(acfg["lora_alpha"])
        scale = alpha / math.sqrt(r) if acfg.get("use_rslora", False) else alpha / r
        tensors, _ = safetensors_io.read(os.path.join(adir, "adapter_model.safetensors"))
        tensors = {k: _t(v.astype(np.float64)) for k, v in tensors.items()}
        pre = "base_model.model."
        ie_pre = "mixtures.action.interval_embedding."
        c, fd = self.a["hidden_dim"], self.a["freq_dim"]
        ie = _mlp(fd, c, nn.SiLU(), self.switch)
        ie_state, lora = {}, {}
        unknown = []
        for key, val in tensors.items():
            name = key[len(pre):] if key.startswith(pre) else None
            if name is None:
                unknown.append(key)
                continue
            name = name.replace(".modules_to_save.default.", ".")
            if name.startswith(ie_pre):
                ie_state[name[len(ie_pre):]] = val
            elif name.endswith(".lora_A.weight"):
                lora.setdefault(name[: -len(".lora_A.weight")], {})["A"] = val
            elif name.endswith(".lora_B.weight"):
                lora.setdefault(name[: -len(".lora_B.weight")], {})["B"] = val
            else:
                unknown.append(key)
        modules = dict(self.model.named_modules())
        for p, ab in lora.items():
            mod = modules.get(p)
            if not isinstance(mod, Linear) or "A" not in ab or "B" not in ab:
                unknown.append(p)
                continue
            a_, b_ = ab["A"], ab["B"]
            assert a_.shape == (r, mod.in_features) and b_.shape == (mod.out_features, r), p
            mod.lora = (a_, b_, scale, None)
            self.adapted.append(p)
        if unknown:
            raise ValueError(f"adapter_model.safetensors: keys match no base projection: {unknown}")
        if ie_state:
            ie.load_state_dict(ie_state, strict=True)
            self.interval_embedding = ie.to(self.dtype)
        elif self.gate != 0:
            raise ValueError("adapter_model.safetensors: interval_embedding missing but interval.gate != 0")

    @torch.no_grad()
    def _merge_lora(self):
        modules = dict(self.model.named_modules())
        for p in self.adapted:
            mod = modules[p]
            a_, b_, scale, bias_delta = mod.lora
            mod.weight.copy_(mod.weight.to(DT) + scale * (b_ @ a_))
            if bias_delta is not None:
                mod.bias.copy_(mod.bias.to(DT) + bias_delta)
            mod.lora = None

    def _lora_to_dtype(self):
        modules = dict(self.model.named_modules())
        for p in self.adapted:
            if modules[p].lora is not None:
                a_, b_, scale, bias_delta = modules[p].lora
                modules[p].lora = (a_.to(self.dtype), b_.to(self.dtype), scale,
                                   None if bias_delta is None else bias_delta.to(self.dtype))

    def _in(self, x):
        return _t(x, self.dtype)

    def _sinusoid(self, t, freq_dim):
        return sinusoid(t, freq_dim, self.state_dtype).to(self.dtype)

    def _load_scheduler(self):
        path = os.path.join(self.dir, "scheduler.safetensors")
        tensors, _ = safetensors_io.read(path)
        named = all(f"groups.{g}.weight" in tensors for g in Scheduler.GROUPS)
        keys = Scheduler.GROUPS if named else tuple(str(i) for i in range(4))
        sched = Scheduler(self.config, keys)
        sched.load_state_dict({k: _t(v.astype(np.float64)) for k, v in tensors.items()}, strict=True)
        sched.eval()
        return sched

    # ---- graphs

    def _video_coords(self, f, h, w):
        ff, hh, ww = torch.meshgrid(torch.arange(f), torch.arange(h), torch.arange(w), indexing="ij")
        return torch.stack([ff.reshape(-1), hh.reshape(-1), ww.reshape(-1)], dim=1)

    @torch.no_grad()
    def prologue(self, text, context_mask, state_normalized, obs_latent, teacher=False):
        """-> {"video.N.k", "video.N.v", "action.N.cross_k", "action.N.cross_v", "video_head",
        plus "context_mask" (bool [L+1]) for the step graph}. teacher=True disables the adapters."""
        self.switch.enabled = not teacher
        m = self.model
        vid, act = m.mixtures["video"], m.mixtures["action"]
        heads, d = self.heads, self.d
        mask = torch.as_tensor(np.asarray(context_mask)).reshape(-1) != 0
        ctx = torch.cat([self._in(text), m.proprio_encoder(self._in(state_normalized).reshape(1, -1))], dim=0)
        out = {"context_mask": mask}
        # the action expert's cross-attention K/V
        ctx_a = act.text_embedding(ctx)
        for n, blk in enumerate(act.blocks):
            out[f"action.{n}.cross_k"], out[f"action.{n}.cross_v"] = blk.cross_kv(ctx_a)
        # the video prefix at t = 0
        lat = self._in(obs_latent)[None]
        emb = vid.patch_embedding(lat)[0]  # [C, f, h, w]
        c, fr, hp, wp = emb.shape
        x = emb.permute(1, 2, 3, 0).reshape(fr * hp * wp, c)  # (f, h, w) order, w fastest
        angles = rope_angles_video(self._video_coords(fr, hp, wp), d)
        e_v = vid.time_embedding(self._sinusoid(0.0, self.v["freq_dim"]))
        t_proj = vid.time_projection(e_v)
        ctx_v = vid.text_embedding(ctx)
        for n, blk in enumerate(vid.blocks):
            mods = blk.mod(t_proj)
            q, k, v = blk.qkv(x, mods, angles, heads, d)
            out[f"video.{n}.k"], out[f"video.{n}.v"] = k, v
            k_ctx, v_ctx = blk.cross_kv(ctx_v)
            x = blk.finish(x, attention(q, k, v, heads, d), mods, k_ctx, v_ctx, mask, heads, d)
        hm = vid.head.modulation[0] + e_v
        shift, scale = hm[0], hm[1]
        out["video_head"] = vid.head.head(layer_norm(x, self.v["eps"]) * (1 + scale) + shift)
        self.switch.enabled = True
        return out

    @torch.no_grad()
    def u(self, x, t, r, pro, teacher=False):
        """The step graph u(x_t, t, r; c) -> (velocity [H, A], hidden [H, C]). The teacher ignores r and must
        be given a teacher prologue."""
        self.switch.enabled = not teacher
        act = self.model.mixtures["action"]
        heads, d, fd = self.heads, self.d, self.a["freq_dim"]
        # numbers, or 0-dim tensors when bench/peers traces this step for ONNX
        t = t if isinstance(t, torch.Tensor) else float(t)
        r = r if isinstance(r, torch.Tensor) else float(r)
        e = act.time_embedding(self._sinusoid(t, fd))
        if not teacher and self.interval_embedding is not None:
            e = (1 - self.gate) * e + self.gate * self.interval_embedding(self._sinusoid(t - r, fd))
        t_proj = act.time_projection(e)
        h = act.action_encoder(self._in(x))
        angles = rope_angles_1d(torch.arange(h.shape[0]), d)
        mask = pro["context_mask"]
        for n, blk in enumerate(act.blocks):
            mods = blk.mod(t_proj)
            q, k, v = blk.qkv(h, mods, angles, heads, d)
            kj = torch.cat([pro[f"video.{n}.k"], k], dim=0)
            vj = torch.cat([pro[f"video.{n}.v"], v], dim=0)
            h = blk.finish(h, attention(q, kj, vj, heads, d), mods,
                           pro[f"action.{n}.cross_k"], pro[f"action.{n}.cross_v"], mask, heads, d)
        velocity = act.head(h)
        self.switch.enabled = True
        return velocity, h

    @torch.no_grad()
    def scheduler(self, hidden, velocity, state_n, text, text_mask):
        """-> (risk [M], benefit [B, M])."""
        sd = self.state_dtype
        return self.sched(_t(hidden, sd), _t(velocity, sd), _t(state_n, sd), _t(text, sd),
                          torch.as_tensor(np.asarray(text_mask)).reshape(-1))

    def sigmas(self, k):
        return sigmas(k, self.shift)

    @torch.no_grad()
    def rollout(self, noise, k, pro, preview=None):
        """Fixed budget K (docs/fastwam.md "The policy"): -> (action_normalized [H, A], x0_hat [H, A], velocity
        and hidden of the preview). preview=(velocity, hidden) reuses an already computed u(x_1, 1, 0)."""
        x1 = _t(noise, self.state_dtype)
        u_pre, h_pre = preview if preview is not None else self.u(x1, 1.0, 0.0, pro)
        x0_hat = x1 - u_pre
        if k == 1:
            return x0_hat, x0_hat, u_pre, h_pre
        s = self.sigmas(k)
        x = s[1] * x1 + (1 - s[1]) * x0_hat
        for i in range(1, k):
            vel, _ = self.u(x, float(s[i]), float(s[i + 1]), pro)
            x = x - (s[i] - s[i + 1]) * vel.to(x.dtype)
        return x, x0_hat, u_pre, h_pre

    def normalize_state(self, state):
        return normalize_state(state, self.stats)

    def denormalize_action(self, action_n):
        return denormalize_action(action_n, self.stats)
