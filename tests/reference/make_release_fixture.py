#!/usr/bin/python3
"""Writes a TINY FastWAM release in exactly upstream's file layout, for testing scripts/import-fastwam.

    /usr/bin/python3 tests/reference/make_release_fixture.py OUT_DIR --task robotwin|libero [--seed S] [--layers 2]
                     [--step 12345]

OUT_DIR receives (the layouts are those of ../shared/specs/fastwam-release.md, FastWAM at 45d8e14):

  <task>_tiny.pt                    the checkpoint, as upstream's FastWAM.save_checkpoint writes it (spec 1.2):
                                    torch.save({"mot": OrderedDict, "step": int, "torch_dtype": "torch.bfloat16",
                                    "proprio_encoder": {"weight", "bias"}}), every tensor bf16
  <task>_tiny_dataset_stats.json    the normalization statistics, as save_dataset_stats_to_json writes them
                                    (spec 1.3): 12 arrays per group, json.dump(indent=2) of float32 values
  config.yaml                       a training run's config.yaml (upstream's run_training saves the resolved
                                    Hydra config there), describing the tiny architecture
  <sha256(prompt)>.t5_len<L>.wan22ti2v5b.pt
                                    a training text cache (spec 1.4): {"context": bf16 [L, text_dim],
                                    "mask": bool [L]}, its padded rows NOT zeroed (as upstream's cache)

The module tree below mirrors upstream's module registration order (WanVideoDiT, ActionDiT, DiTBlock, Head,
MoT with mixtures {"video", "action"}), so `state_dict()` yields upstream's key order: a module's own parameters
before its children's (a block's `modulation` first, the video head's `modulation` before `head.head`).
It is written from the spec and upstream's module layout, not from upstream's code, and shares nothing with
the converter, so a converter that reads the layout wrongly fails the tests.

Values are initialized as `wam synth` does (docs/synth.md) so activations stay of order 1: Linear and Conv
weights uniform with std 1/sqrt(fan_in), the residual branches (attn.o, ffn.2) damped by 1/sqrt(2 layers),
norm weights 1 +- 0.1, biases std 0.02, modulations std 1/sqrt(C). Deterministic for a seed.

The module is importable: the tests build refused variants from make_checkpoint / make_stats / make_config.
"""

import argparse
import collections
import hashlib
import json
import math
import os
import sys

import torch
from torch import nn

try:
    import yaml
except ImportError:  # pragma: no cover
    yaml = None

# The tiny architecture (both tasks): small widths, the task's real A, P, horizon and stats mode. head_dim 24:
# upstream's 3D RoPE splits a head as d - 2(d//3), d//3, d//3 and fails unless d//3 is even (spec 3, item 15), so
# 16 would make a model upstream itself cannot run; at 24 both splits are 8/8/8, as 44/42/42 at the real 128.
TINY = {
    "video": {"hidden_dim": 64, "ffn_dim": 128, "num_heads": 2, "attn_head_dim": 24, "text_dim": 32, "freq_dim": 16,
              "eps": 1.0e-06, "in_dim": 16, "out_dim": 16, "patch_size": [1, 2, 2]},
    "action": {"hidden_dim": 32, "ffn_dim": 64, "num_heads": 2, "attn_head_dim": 24, "text_dim": 32, "freq_dim": 16,
               "eps": 1.0e-06},
    "text_len": 16,
    "num_frames": 33,  # horizon 32
}
# Per task: A, P, the stats mode (spec section 2), and a small video_size (latent = video_size // 16).
TASKS = {
    "robotwin": {"action_dim": 14, "proprio_dim": 14, "mode": "z-score", "video_size": [128, 96],
                 "concat": "robotwin"},
    "libero": {"action_dim": 7, "proprio_dim": 8, "mode": "min/max", "video_size": [64, 128],
               "concat": "horizontal"},
}
DEFAULT_PROMPT = "A video recorded from a robot's point of view executing the following instruction: {task}"


class RMSNorm(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))


class Attention(nn.Module):
    """SelfAttention and CrossAttention have the same parameters: q, k, v, o, norm_q, norm_k."""

    def __init__(self, hidden, attn):
        super().__init__()
        self.q = nn.Linear(hidden, attn)
        self.k = nn.Linear(hidden, attn)
        self.v = nn.Linear(hidden, attn)
        self.o = nn.Linear(attn, hidden)
        self.norm_q = RMSNorm(attn)
        self.norm_k = RMSNorm(attn)


class Block(nn.Module):
    def __init__(self, hidden, attn, ffn, eps):
        super().__init__()
        self.self_attn = Attention(hidden, attn)
        self.cross_attn = Attention(hidden, attn)
        self.norm1 = nn.LayerNorm(hidden, eps=eps, elementwise_affine=False)
        self.norm2 = nn.LayerNorm(hidden, eps=eps, elementwise_affine=False)
        self.norm3 = nn.LayerNorm(hidden, eps=eps)
        self.ffn = nn.Sequential(nn.Linear(hidden, ffn), nn.GELU(approximate="tanh"), nn.Linear(ffn, hidden))
        self.modulation = nn.Parameter(torch.zeros(1, 6, hidden))


def _embeddings(module, hidden, text_dim, freq_dim):
    module.text_embedding = nn.Sequential(nn.Linear(text_dim, hidden), nn.GELU(approximate="tanh"),
                                          nn.Linear(hidden, hidden))
    module.time_embedding = nn.Sequential(nn.Linear(freq_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
    module.time_projection = nn.Sequential(nn.SiLU(), nn.Linear(hidden, hidden * 6))


class VideoHead(nn.Module):
    def __init__(self, hidden, out, patch, eps):
        super().__init__()
        self.norm = nn.LayerNorm(hidden, eps=eps, elementwise_affine=False)
        self.head = nn.Linear(hidden, out * math.prod(patch))
        self.modulation = nn.Parameter(torch.zeros(1, 2, hidden))


class VideoExpert(nn.Module):
    def __init__(self, c, layers):
        super().__init__()
        hidden, attn = c["hidden_dim"], c["num_heads"] * c["attn_head_dim"]
        self.patch_embedding = nn.Conv3d(c["in_dim"], hidden, kernel_size=c["patch_size"], stride=c["patch_size"])
        _embeddings(self, hidden, c["text_dim"], c["freq_dim"])
        self.blocks = nn.ModuleList([Block(hidden, attn, c["ffn_dim"], c["eps"]) for _ in range(layers)])
        self.head = VideoHead(hidden, c["out_dim"], c["patch_size"], c["eps"])


class ActionExpert(nn.Module):
    def __init__(self, c, layers, action_dim):
        super().__init__()
        hidden, attn = c["hidden_dim"], c["num_heads"] * c["attn_head_dim"]
        self.action_encoder = nn.Linear(action_dim, hidden)
        _embeddings(self, hidden, c["text_dim"], c["freq_dim"])
        self.blocks = nn.ModuleList([Block(hidden, attn, c["ffn_dim"], c["eps"]) for _ in range(layers)])
        self.head = nn.Linear(hidden, action_dim)  # a plain Linear (spec 1.2)


class MoT(nn.Module):
    def __init__(self, video, action):
        super().__init__()
        self.mixtures = nn.ModuleDict({"video": video, "action": action})  # upstream's order: video, action


def _init_(name, p, layers, gen):
    """docs/synth.md's scheme, with a uniform u in [-1, 1) from `gen`."""
    def uniform(offset, std):
        u = torch.rand(p.shape, generator=gen, dtype=torch.float64) * 2 - 1
        p.copy_((offset + math.sqrt(3) * std * u).to(p.dtype))

    if name.endswith(".bias"):
        uniform(0.0, 0.02)
    elif "norm" in name:
        p.copy_((1.0 + 0.1 * (torch.rand(p.shape, generator=gen, dtype=torch.float64) * 2 - 1)).to(p.dtype))
    elif name.endswith("modulation"):
        uniform(0.0, 1.0 / math.sqrt(p.shape[-1]))
    else:
        std = 1.0 / math.sqrt(p[0].numel())
        if name.endswith("attn.o.weight") or name.endswith("ffn.2.weight"):
            std /= math.sqrt(2.0 * layers)
        uniform(0.0, std)


def make_checkpoint(task, seed=0, layers=2, step=12345):
    """The payload FastWAM.save_checkpoint would write for the tiny model (spec 1.2): a dict in the key order
    mot, step, torch_dtype, proprio_encoder, every tensor bf16."""
    t = TASKS[task]
    torch.manual_seed(seed)  # nn.Module constructors draw from the global generator; overwritten below anyway
    mot = MoT(VideoExpert(TINY["video"], layers), ActionExpert(TINY["action"], layers, t["action_dim"]))
    proprio = nn.Linear(t["proprio_dim"], TINY["video"]["text_dim"])
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in mot.named_parameters():
            _init_(name, p, layers, gen)
        for name, p in proprio.named_parameters():
            _init_("proprio_encoder." + name, p, layers, gen)
    mot = mot.to(torch.bfloat16)
    proprio = proprio.to(torch.bfloat16)
    return {"mot": mot.state_dict(), "step": step, "torch_dtype": "torch.bfloat16",
            "proprio_encoder": proprio.state_dict()}


def _f32_list(x):
    """float32 values as save_dataset_stats_to_json writes them (tensor.numpy().tolist())."""
    return x.to(torch.float32).numpy().tolist()


def _group_stats(dim, rows, gen, constant=(), narrow=()):
    """The 12 arrays of one group (spec 1.3): stepwise_* [rows, dim], global_* [dim]. Dims in `constant` get
    max - min < 1e-4 (3e-5, or exactly 0 for the first), dims in `narrow` a range of 2e-4."""
    mean = torch.rand(dim, generator=gen, dtype=torch.float64) * 2 - 1
    std = 0.5 + torch.rand(dim, generator=gen, dtype=torch.float64)
    lo, hi = mean - 2.5 * std, mean + 2.5 * std
    q01, q99 = mean - 2.0 * std, mean + 2.2 * std
    for k, i in enumerate(constant):
        half = 0.0 if k == 0 else 1.5e-5
        lo[i], hi[i], q01[i], q99[i], std[i] = mean[i] - half, mean[i] + half, mean[i] - half, mean[i] + half, half
    for i in narrow:
        lo[i], hi[i] = mean[i] - 1e-4, mean[i] + 1e-4
        q01[i], q99[i] = mean[i] - 0.9e-4, mean[i] + 0.9e-4
    jitter = lambda v: v.unsqueeze(0) + 0.01 * torch.randn((rows, dim), generator=gen, dtype=torch.float64)
    out = collections.OrderedDict()
    out["stepwise_min"], out["stepwise_max"] = _f32_list(jitter(lo)), _f32_list(jitter(hi))
    out["global_min"], out["global_max"] = _f32_list(lo), _f32_list(hi)
    out["stepwise_q01"], out["stepwise_q99"] = _f32_list(jitter(q01)), _f32_list(jitter(q99))
    out["global_q01"], out["global_q99"] = _f32_list(q01), _f32_list(q99)
    out["stepwise_mean"], out["stepwise_std"] = _f32_list(jitter(mean)), _f32_list(jitter(std).abs())
    out["global_mean"], out["global_std"] = _f32_list(mean), _f32_list(std)
    return out


def make_stats(task, seed=0):
    """The dataset_stats.json content (spec 1.3). LIBERO gets near-constant dims (state 6 and 7, action 5) and a
    narrow one (action 3, range 2e-4) to exercise both min/max branches."""
    t = TASKS[task]
    gen = torch.Generator().manual_seed(seed + 1000)
    libero = task == "libero"
    horizon = TINY["num_frames"] - 1
    return collections.OrderedDict([
        ("state", {"default": _group_stats(t["proprio_dim"], 1, gen, constant=(7, 6) if libero else ())}),
        ("action", {"default": _group_stats(t["action_dim"], horizon, gen, constant=(5,) if libero else (),
                                            narrow=(3,) if libero else ())}),
        ("num_episodes", 50),
        ("num_transition", 12345),
    ])


def make_config(task, layers=2):
    """A training run's config.yaml content: the resolved Hydra config (upstream's run_training saves
    OmegaConf.to_container(cfg, resolve=True)), trimmed to the groups the converter reads plus a few neighbours."""
    t = TASKS[task]
    video = dict(TINY["video"], num_layers=layers)
    action = dict(TINY["action"], num_layers=layers)
    video_cfg = {"has_image_input": False, "patch_size": video["patch_size"], "in_dim": video["in_dim"],
                 "hidden_dim": video["hidden_dim"], "ffn_dim": video["ffn_dim"], "freq_dim": video["freq_dim"],
                 "text_dim": video["text_dim"], "out_dim": video["out_dim"], "num_heads": video["num_heads"],
                 "attn_head_dim": video["attn_head_dim"], "num_layers": layers, "eps": video["eps"],
                 "seperated_timestep": True, "require_clip_embedding": False, "require_vae_embedding": False,
                 "fuse_vae_embedding_in_latents": True, "use_gradient_checkpointing": False,
                 "video_attention_mask_mode": "first_frame_causal", "action_conditioned": False,
                 "action_dim": t["action_dim"], "action_group_causal_mask_mode": "group_diagonal"}
    action_cfg = {"action_dim": t["action_dim"], "hidden_dim": action["hidden_dim"], "ffn_dim": action["ffn_dim"],
                  "num_heads": action["num_heads"], "attn_head_dim": action["attn_head_dim"], "num_layers": layers,
                  "text_dim": action["text_dim"], "freq_dim": action["freq_dim"], "eps": action["eps"],
                  "use_gradient_checkpointing": False}
    scheduler = {"train_shift": 5.0, "infer_shift": 5.0, "num_train_timesteps": 1000}
    processor = {"_target_": "fastwam.datasets.lerobot.processors.fastwam_processor.FastWAMProcessor",
                 "num_obs_steps": TINY["num_frames"], "action_output_dim": t["action_dim"],
                 "proprio_output_dim": t["proprio_dim"], "action_state_transforms": None,
                 "use_stepwise_action_norm": False, "norm_default_mode": t["mode"], "norm_exception_mode": None}
    return {
        "output_dir": f"./runs/train/{task}_tiny",
        "batch_size": 16,
        "learning_rate": 0.0001,
        "eval_num_inference_steps": 10,
        "mixed_precision": "bf16",
        "seed": 42,
        "data": {"train": {
            "_target_": "fastwam.datasets.lerobot.robot_video_dataset.RobotVideoDataset",
            "shape_meta": {"action": [{"key": "default", "raw_shape": t["action_dim"], "shape": t["action_dim"]}],
                           "state": [{"key": "default", "raw_shape": t["proprio_dim"], "shape": t["proprio_dim"]}]},
            "num_frames": TINY["num_frames"],
            "action_video_freq_ratio": 4,
            "video_size": t["video_size"],
            "concat_multi_camera": t["concat"],
            "processor": processor,
            "text_embedding_cache_dir": f"./data/text_embeds_cache/{task}",
            "context_len": TINY["text_len"],
        }},
        "model": {
            "_target_": "fastwam.runtime.create_fastwam",
            "model_id": "Wan-AI/Wan2.2-TI2V-5B",
            "tokenizer_max_len": TINY["text_len"],
            "load_text_encoder": False,
            "proprio_dim": t["proprio_dim"],
            "video_dit_config": video_cfg,
            "action_dit_config": action_cfg,
            "video_scheduler": dict(scheduler),
            "action_scheduler": dict(scheduler),
            "loss": {"lambda_action": 1.0},
        },
    }


def make_text_cache(seed=0, text_len=None, text_dim=None, real_tokens=5):
    """A training text cache payload (spec 1.4): context bf16 [L, D] with nonzero padded rows, mask bool [L]
    true for the first `real_tokens` rows."""
    text_len = text_len or TINY["text_len"]
    text_dim = text_dim or TINY["video"]["text_dim"]
    gen = torch.Generator().manual_seed(seed + 2000)
    context = torch.randn((text_len, text_dim), generator=gen).to(torch.bfloat16)
    mask = torch.zeros(text_len, dtype=torch.bool)
    mask[:real_tokens] = True
    return {"context": context, "mask": mask}


def text_cache_name(prompt, text_len):
    return f"{hashlib.sha256(prompt.encode('utf-8')).hexdigest()}.t5_len{text_len}.wan22ti2v5b.pt"


def write_fixture(out_dir, task, seed=0, layers=2, step=12345):
    """Writes the four files; returns their paths as a dict (checkpoint, stats, config, text_cache)."""
    if yaml is None:
        raise SystemExit("make_release_fixture.py: needs PyYAML (Debian: apt-get install python3-yaml)")
    os.makedirs(out_dir, exist_ok=True)
    paths = {
        "checkpoint": os.path.join(out_dir, f"{task}_tiny.pt"),
        "stats": os.path.join(out_dir, f"{task}_tiny_dataset_stats.json"),
        "config": os.path.join(out_dir, "config.yaml"),
    }
    torch.save(make_checkpoint(task, seed, layers, step), paths["checkpoint"])
    with open(paths["stats"], "w", encoding="utf-8") as f:
        json.dump(make_stats(task, seed), f, ensure_ascii=False, indent=2)
    with open(paths["config"], "w", encoding="utf-8") as f:
        yaml.safe_dump(make_config(task, layers), f, sort_keys=False)
    prompt = DEFAULT_PROMPT.format(task="put the red block in the basket")
    paths["text_cache"] = os.path.join(out_dir, text_cache_name(prompt, TINY["text_len"]))
    torch.save(make_text_cache(seed), paths["text_cache"])
    return paths


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out_dir")
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--layers", type=int, default=2)
    p.add_argument("--step", type=int, default=12345)
    a = p.parse_args()
    if a.layers < 1:
        p.error("--layers: expected a positive integer")
    for what, path in write_fixture(a.out_dir, a.task, a.seed, a.layers, a.step).items():
        print(f"{what}: {path} ({os.path.getsize(path)} bytes)", file=sys.stderr)


if __name__ == "__main__":
    main()
