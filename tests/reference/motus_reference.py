"""An independent float64 PyTorch implementation of the motus family, written from docs/motus.md (the math) and
docs/export-format.md (files and names), for golden tests of the C++ engine.

    ref = MotusReference("EXPORT_DIR")                 # or MotusReference.from_tensors(config, tensors)
    out = ref.u(video, action, t, state_n, text, vlm_features)       # one evaluation (the teacher: no r)
    out["video_velocity"] [C, T, H, W], out["action_velocity"] [H, A], out["video_hidden"] [L_v, C_v],
    out["action_hidden"] [1 + H + R, C_a]
    video, action = ref.rollout(cond_latent, video_noise, action_noise, K, state_n, text, vlm_features)
    ref.normalize_state(state), ref.denormalize_action(action_n)   # stats.json: none or min_max

Plain tensor functions over a {name: float64 tensor} map (no modules): tests/reference/upstream_motus.py restates
upstream's modules, and the two are checked against each other (`upstream_motus.py --self-check`). Inputs may be
numpy arrays or tensors of any float dtype.
"""

import json
import math
import os

import numpy as np
import torch
import torch.nn.functional as F

try:
    from . import safetensors_io
except ImportError:  # run as a plain script from this directory
    import safetensors_io

DT = torch.float64


def _t(x):
    return x.to(DT) if torch.is_tensor(x) else torch.as_tensor(np.asarray(x, dtype=np.float64))


def layer_norm(x, eps, weight=None, bias=None):
    return F.layer_norm(x, (x.shape[-1],), weight, bias, eps)


def rms_norm(x, weight, eps):
    """Over the whole last axis (the 3072-wide q or k, not per head)."""
    return x / torch.sqrt(x.pow(2).mean(-1, keepdim=True) + eps) * weight


def gelu_tanh(x):
    return 0.5 * x * (1 + torch.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x ** 3)))


def sinusoid(s, dim):
    """[cos(s f_i) ; sin(s f_i)], f_i = 10000^(-i/(dim/2)); s = 1000 t."""
    half = dim // 2
    arg = s * torch.pow(torch.tensor(10000.0, dtype=DT), -torch.arange(half, dtype=DT) / half)
    return torch.cat([torch.cos(arg), torch.sin(arg)])


def video_rope_angles(frames, height, width, d):
    """[f h w, d/2]: the first d_f/2 pairs turn by the frame index at 10000^(-2j/d_f), the next d_h/2 by the row,
    the last d_h/2 by the column (d_h = 2 (d // 6), d_f = d - 2 d_h)."""
    dh = 2 * (d // 6)
    df = d - 2 * dh

    def part(pos, n):
        return pos[:, None] * torch.pow(torch.tensor(10000.0, dtype=DT), -2.0 * torch.arange(n // 2, dtype=DT) / n)

    f, h, w = torch.meshgrid(torch.arange(frames, dtype=DT), torch.arange(height, dtype=DT),
                             torch.arange(width, dtype=DT), indexing="ij")
    return torch.cat([part(f.reshape(-1), df), part(h.reshape(-1), dh), part(w.reshape(-1), dh)], dim=1)


def rope(x, angles, heads):
    """x [L, heads d]: the pairs (2j, 2j+1) of every head rotated by angles [L, d/2]."""
    length = x.shape[0]
    p = x.reshape(length, heads, -1, 2)
    c, s = torch.cos(angles)[:, None, :], torch.sin(angles)[:, None, :]
    return torch.stack([p[..., 0] * c - p[..., 1] * s, p[..., 0] * s + p[..., 1] * c], dim=-1).reshape(length, -1)


def attention(q, k, v, heads, key_mask=None):
    """softmax(q k^T / sqrt(d)) v per head; key_mask [Lk] bool keeps keys."""
    d = q.shape[1] // heads
    qh, kh, vh = (x.reshape(x.shape[0], heads, d).transpose(0, 1) for x in (q, k, v))
    scores = qh @ kh.transpose(1, 2) / math.sqrt(d)
    if key_mask is not None:
        scores = scores.masked_fill(~key_mask[None, None, :], float("-inf"))
    return (torch.softmax(scores, dim=-1) @ vh).transpose(0, 1).reshape(q.shape[0], -1)


def load_export_tensors(export_dir):
    """model.safetensors, or the shards model.safetensors.index.json names -> {name: float64 tensor}."""
    single = os.path.join(export_dir, "model.safetensors")
    if os.path.exists(single):
        files = [single]
    else:
        with open(os.path.join(export_dir, "model.safetensors.index.json")) as f:
            files = [os.path.join(export_dir, s) for s in sorted(set(json.load(f)["weight_map"].values()))]
    out = {}
    for path in files:
        tensors, _ = safetensors_io.read(path)
        for name, arr in tensors.items():
            if name in out:
                raise ValueError(f"{path}: tensor {name} given twice")
            out[name] = arr
    return out


class MotusReference:
    def __init__(self, export_dir):
        with open(os.path.join(export_dir, "config.json")) as f:
            config = json.load(f)
        with open(os.path.join(export_dir, "stats.json")) as f:
            self.stats = json.load(f)
        self._setup(config, load_export_tensors(export_dir))

    @classmethod
    def from_tensors(cls, config, tensors, stats=None):
        self = cls.__new__(cls)
        self.stats = stats or {"normalization": "none"}
        self._setup(config, tensors)
        return self

    def _setup(self, config, tensors):
        self.config, self.tensors = config, tensors
        self.W = {k: _t(np.asarray(v, dtype=np.float64)) for k, v in tensors.items()}
        v, obs = config["video"], config["observation"]
        self.frames = 1 + obs["num_video_frames"] // 4
        self.grid = (self.frames, obs["latent_h"] // v["patch_size"][1], obs["latent_w"] // v["patch_size"][2])
        self.angles = video_rope_angles(*self.grid, v["head_dim"])

    # ---- pieces

    def lin(self, x, p, bias=True):
        y = x @ self.W[p + ".weight"].reshape(self.W[p + ".weight"].shape[0], -1).T
        return y + self.W[p + ".bias"] if bias else y

    def projector(self, x, p, kind):
        """'linear': one Linear at p; 'mlpNx_silu': N Linears at p.0, p.2, ... with SiLU between."""
        if kind == "linear":
            return self.lin(x, p)
        n = int(kind[len("mlp"):-len("x_silu")])
        for i in range(n):
            x = self.lin(x if i == 0 else F.silu(x), f"{p}.{2 * i}")
        return x

    def time_embedding(self, p, t, freq_dim):
        """e = time_embedding(sinusoid(1000 t)) and time_projection(e) as 6 rows."""
        e = self.lin(F.silu(self.lin(sinusoid(1000.0 * t, freq_dim), p + ".time_embedding.0")), p + ".time_embedding.2")
        return e, self.lin(F.silu(e), p + ".time_projection.1").reshape(6, -1)

    def einsum_qkv(self, h, w):
        """q/k/v [L, N d] of h [L, C] from an einsum weight [3, N, C, d]: out[n d + e] = sum_c h[c] w[i, n, c, e]."""
        return [torch.einsum("lc,nce->lne", h, w[i]).reshape(h.shape[0], -1) for i in range(3)]

    def patchify(self, z):
        c, f, hh, ww = z.shape
        ph, pw = self.config["video"]["patch_size"][1:]
        return z.reshape(c, f, hh // ph, ph, ww // pw, pw).permute(1, 2, 4, 0, 3, 5).reshape(f * (hh // ph) * (ww // pw), -1)

    def unpatchify(self, y):
        """y [L, (q pw + r) C + c] -> [C, F, H, W] with [c, f, ph h + q, pw w + r] = y[(f, h, w), ...]."""
        f, gh, gw = self.grid
        ph, pw = self.config["video"]["patch_size"][1:]
        c = self.config["video"]["out_dim"]
        return y.reshape(f, gh, gw, ph, pw, c).permute(5, 0, 1, 3, 2, 4).reshape(c, f, gh * ph, gw * pw)

    # ---- one evaluation (docs/motus.md "One evaluation")

    def u(self, video, action, t, state_n, text, vlm_features, und_mask=None):
        cfg, W = self.config, self.W
        vc, ac, uc = cfg["video"], cfg["action"], cfg["und"]
        heads, t = vc["num_heads"], float(t)
        V, A, U = "video_model.wan_model", "action_expert", "und_expert"
        video, action, text, feats = _t(video), _t(action), _t(text), _t(vlm_features)
        n_text = cfg["context"]["text_len"]
        text = torch.cat([text, text.new_zeros(n_text - text.shape[0], text.shape[1])]) if text.shape[0] < n_text else text[:n_text]

        ctx = self.lin(gelu_tanh(self.lin(text, V + ".text_embedding.0")), V + ".text_embedding.2")
        x_v = self.lin(self.patchify(video), V + ".patch_embedding")
        regs = W[A + ".registers"][0]
        x_a = torch.cat([self.projector(_t(state_n)[None], A + ".input_encoder.state_encoder", "mlp3x_silu"),
                         self.projector(action, A + ".input_encoder.action_encoder", "mlp3x_silu"), regs])
        x_a = x_a + W[A + ".input_encoder.pos_embedding"][0, :x_a.shape[0]]
        x_u = self.projector(feats, U + ".vlm_adapter", uc["vlm_projector_type"])
        lv, la = x_v.shape[0], x_a.shape[0]
        key_mask = None
        if und_mask is not None:
            key_mask = torch.cat([torch.ones(lv + la, dtype=torch.bool), torch.as_tensor(np.asarray(und_mask)) != 0])

        e_v, m_v = self.time_embedding(V, t, vc["freq_dim"])
        e_a, m_a = self.time_embedding(A, t, ac["freq_dim"])
        for n in range(vc["num_layers"]):
            bv, ba, bu = f"{V}.blocks.{n}", f"{A}.blocks.{n}", f"{U}.blocks.{n}"
            mv = W[bv + ".modulation"][0] + m_v
            ma = W[ba + ".modulation"][0] + m_a
            h_v = layer_norm(x_v, vc["eps"]) * (1 + mv[1]) + mv[0]
            q_v = rope(rms_norm(self.lin(h_v, bv + ".self_attn.q"), W[bv + ".self_attn.norm_q.weight"], vc["eps"]), self.angles, heads)
            k_v = rope(rms_norm(self.lin(h_v, bv + ".self_attn.k"), W[bv + ".self_attn.norm_k.weight"], vc["eps"]), self.angles, heads)
            v_v = self.lin(h_v, bv + ".self_attn.v")
            h_a = layer_norm(x_a, ac["eps"]) * (1 + ma[1]) + ma[0]
            q_a, k_a, v_a = self.einsum_qkv(h_a, W[ba + ".wan_action_qkv"])
            q_a = rms_norm(q_a, W[ba + ".wan_action_norm_q.weight"], ac["eps"])
            k_a = rms_norm(k_a, W[ba + ".wan_action_norm_k.weight"], ac["eps"])
            h_u = layer_norm(x_u, uc["eps"])
            q_u, k_u, v_u = self.einsum_qkv(h_u, W[bu + ".wan_und_qkv"])
            q_u = rms_norm(q_u, W[bu + ".wan_und_norm_q.weight"], uc["eps"])
            k_u = rms_norm(k_u, W[bu + ".wan_und_norm_k.weight"], uc["eps"])
            o = attention(torch.cat([q_v, q_a, q_u]), torch.cat([k_v, k_a, k_u]), torch.cat([v_v, v_a, v_u]), heads,
                          key_mask)
            x_v = x_v + mv[2] * self.lin(o[:lv], bv + ".self_attn.o")
            x_a = x_a + ma[2] * self.lin(o[lv:lv + la], ba + ".wan_action_o", bias=False)
            x_u = x_u + self.lin(o[lv + la:], bu + ".wan_und_o", bias=False)
            n3 = layer_norm(x_v, vc["eps"], W[bv + ".norm3.weight"], W[bv + ".norm3.bias"])
            cq = rms_norm(self.lin(n3, bv + ".cross_attn.q"), W[bv + ".cross_attn.norm_q.weight"], vc["eps"])
            ck = rms_norm(self.lin(ctx, bv + ".cross_attn.k"), W[bv + ".cross_attn.norm_k.weight"], vc["eps"])
            x_v = x_v + self.lin(attention(cq, ck, self.lin(ctx, bv + ".cross_attn.v"), heads), bv + ".cross_attn.o")
            x_v = x_v + mv[5] * self.ffn(layer_norm(x_v, vc["eps"]) * (1 + mv[4]) + mv[3], bv + ".ffn")
            x_a = x_a + ma[5] * self.ffn(layer_norm(x_a, ac["eps"]) * (1 + ma[4]) + ma[3], ba + ".ffn")
            x_u = x_u + self.ffn(layer_norm(x_u, uc["eps"]), bu + ".ffn")

        hv = W[V + ".head.modulation"][0] + e_v
        y_v = self.lin(layer_norm(x_v, vc["eps"]) * (1 + hv[1]) + hv[0], V + ".head.head")
        ha = W[A + ".decoder.modulation"][0] + e_a
        y_a = self.lin(layer_norm(x_a, ac["eps"]) * (1 + ha[1]) + ha[0], A + ".decoder.action_head.0")
        return {"video_velocity": self.unpatchify(y_v), "action_velocity": y_a[1:1 + ac["horizon"]],
                "video_hidden": x_v, "action_hidden": x_a}

    def ffn(self, x, p):
        return self.lin(gelu_tanh(self.lin(x, p + ".0")), p + ".2")

    # ---- the loop (docs/motus.md "The teacher's loop")

    def rollout(self, cond_latent, video_noise, action_noise, k, state_n, text, vlm_features, und_mask=None,
                evaluate_at=float):
        """K Euler steps x -= (t_i - t_{i+1}) u(x, t_i) at t_i = 1 - i/K from (video_noise with frame 0 := cond,
        action_noise), frame 0 := cond after every update. -> (video latent, action latent). `evaluate_at(t_i)` is
        the time u is evaluated at (the engine's: t_i rounded to its float32 input); the steps are exact."""
        cond = _t(cond_latent)
        video = _t(video_noise).clone()
        video[:, :1] = cond
        action = _t(action_noise).clone()
        for i in range(k):
            t, r = 1.0 - i / k, 1.0 - (i + 1) / k
            out = self.u(video, action, evaluate_at(t), state_n, text, vlm_features, und_mask)
            video = video - (t - r) * out["video_velocity"]
            action = action - (t - r) * out["action_velocity"]
            video[:, :1] = cond
        return video, action

    # ---- stats.json (docs/export-format.md "stats.json for motus")

    def normalize_state(self, state):
        s = self.stats
        if s["normalization"] == "none":
            return _t(state)
        lo, hi = _t(s["min"]), _t(s["max"])
        return (_t(state) - lo) / (hi - lo)

    def denormalize_action(self, action_n):
        s = self.stats
        if s["normalization"] == "none":
            return _t(action_n)
        lo, hi = _t(s["min"]), _t(s["max"])
        return _t(action_n) * (hi - lo) + lo
