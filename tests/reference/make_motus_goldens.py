#!/usr/bin/python3
"""Writes golden tensors for a motus export, computed by the float64 reference (motus_reference.py).

    /usr/bin/python3 tests/reference/make_motus_goldens.py EXPORT_DIR OUT.safetensors [--seed S]

Inputs are drawn as float32 with numpy's default_rng(S); every computation runs in float64 from those float32
values; the outputs are stored as float32. The time t is an input too: u is evaluated at t rounded to float32, as
the engine's step takes it (a graph input or folded constant of dtype F32; upstream's is bf16), while a loop's steps
(t_i - t_{i+1}) are exact. See README.md for the tensor names.
"""

import argparse
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import safetensors_io  # noqa: E402
from motus_reference import MotusReference  # noqa: E402

U_CASES = [1.0, 0.75, 0.5, 0.3]
ROLLOUT_BUDGETS = [1, 2, 4, 10]


def f32(t):
    """t as the engine's float32 input holds it."""
    return float(np.float32(t))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("export_dir")
    ap.add_argument("out")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ref = MotusReference(args.export_dir)
    cfg = ref.config
    v, a, ctx, obs = cfg["video"], cfg["action"], cfg["context"], cfg["observation"]
    frames = 1 + obs["num_video_frames"] // 4
    latent = (v["in_dim"], frames, obs["latent_h"], obs["latent_w"])
    rng = np.random.default_rng(args.seed)

    def normal(shape):
        return rng.standard_normal(shape).astype(np.float32)

    # The call's context. The und stream is shorter than the plan's maximum, so the engine pads and masks it.
    text = normal((ctx["text_len"], v["text_dim"]))
    text[ctx["text_len"] - max(1, ctx["text_len"] // 4):] = 0  # T5 pads are zero rows
    und_len = max(1, ctx["vlm_max_len"] - 2)
    vlm = normal((und_len, cfg["und"]["vlm_input_dim"]))
    vlm_full = normal((ctx["vlm_max_len"], cfg["und"]["vlm_input_dim"]))
    lo, hi = np.asarray(ref.stats["min"]), np.asarray(ref.stats["max"])
    state = (lo + (hi - lo) * rng.uniform(0.0, 1.0, ctx["proprio_dim"])).astype(np.float32)
    state_n = ref.normalize_state(state)
    cond = normal((v["in_dim"], 1, obs["latent_h"], obs["latent_w"]))
    out = [("input.text", text), ("input.vlm_features", vlm), ("input.vlm_features_full", vlm_full),
           ("input.state", state), ("input.state_normalized", state_n), ("input.obs_latent", cond)]

    def evaluation(prefix, t, features):
        z = normal(latent)
        z[:, :1] = cond
        x = normal((a["horizon"], a["action_dim"]))
        u = ref.u(z, x, f32(t), state_n, text, features)
        out.extend([(f"{prefix}.video", z), (f"{prefix}.x", x), (f"{prefix}.video_velocity", u["video_velocity"]),
                    (f"{prefix}.velocity", u["action_velocity"]), (f"{prefix}.video_hidden", u["video_hidden"]),
                    (f"{prefix}.hidden", u["action_hidden"][1:1 + a["horizon"]])])
        return u

    for i, t in enumerate(U_CASES):
        evaluation(f"u.{i}", t, vlm)
    evaluation("u_full", 0.6, vlm_full)

    video_noise, action_noise = normal(latent), normal((a["horizon"], a["action_dim"]))
    out += [("input.video_noise", video_noise), ("input.noise", action_noise)]
    for k in ROLLOUT_BUDGETS:
        z, x = ref.rollout(cond, video_noise, action_noise, k, state_n, text, vlm, evaluate_at=f32)
        out += [(f"rollout.{k}.video_latent", z), (f"rollout.{k}.action_normalized", x),
                (f"rollout.{k}.action", ref.denormalize_action(x))]

    final = []
    for name, value in out:
        arr = value.detach().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
        if not np.all(np.isfinite(arr)):
            raise SystemExit(f"{name} is not finite")
        final.append((name, arr.astype(np.float32)))
    meta = {"format": "anystep-motus-goldens", "seed": json.dumps(args.seed), "u_cases": json.dumps(U_CASES),
            "u_full_t": json.dumps(0.6), "rollout_budgets": json.dumps(ROLLOUT_BUDGETS), "und_len": json.dumps(und_len),
            "notes": ("float64 motus reference stored as float32, evaluated at float32(t); u.I.* evaluate input.vlm_features (und_len rows, fewer "
                      "than context.vlm_max_len), u_full.* input.vlm_features_full (all of them); *.hidden are the action "
                      "tokens' rows (no state, no registers); rollout.K.* are upstream's K-step Euler loop from "
                      "input.video_noise (frame 0 := input.obs_latent) and input.noise")}
    synth = cfg.get("synth", {})
    if "preset" in synth:
        meta["export"] = str(synth["preset"])
    if "seed" in synth:
        meta["export_seed"] = str(synth["seed"])
    safetensors_io.write(args.out, final, meta)
    size = os.path.getsize(args.out)
    d = float(np.abs(final[[n for n, _ in final].index(f"rollout.{ROLLOUT_BUDGETS[-1]}.action_normalized")][1]
                     - final[[n for n, _ in final].index("rollout.1.action_normalized")][1]).max())
    print(f"{args.out}: {len(final)} tensors, {size} bytes; |rollout K={ROLLOUT_BUDGETS[-1]} - K=1| {d:.3e}")
    if size > 2_000_000:
        print(f"  warning: golden file is {size} bytes (> 2 MB)")


if __name__ == "__main__":
    main()
