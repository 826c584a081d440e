#!/usr/bin/python3
"""End to end: an upstream-layout FastWAM release checkpoint through scripts/import-fastwam, `wam convert` and
`wam run --policy fixed:K`, against upstream's infer_action in float64 (upstream_fastwam.py).

Usage: release_end_to_end_test.py WAM_BINARY REPO_ROOT [--workdir DIR] [--tasks robotwin,libero] [--seed S]
                                  [--budgets 1,2,4,10] [--own-fixture] [--own-converter] [--no-bf16]

For each task (robotwin: z-score stats, A = P = 14; libero: min/max stats, A = 7, P = 8):
1. tests/reference/make_release_fixture.py OUT --task T --seed S: a tiny checkpoint in upstream's layout
   (`<name>.pt` with mot / step / torch_dtype / proprio_encoder, bf16; `<name>_dataset_stats.json`; config.yaml).
2. scripts/import-fastwam CKPT.pt --stats STATS.json --task T --config config.yaml -o EXPORT --dtype f32.
3. WAM convert EXPORT -o M.wamb --dtype f32 (and, reported only, --dtype bf16).
4. For K in the budgets: an inputs file (noise [H, A], text [L, text_dim] with its last rows zeroed as upstream's
   encode_prompt pads, text_mask all ones, state [P] in robot units around the stats, obs_latent
   [in_dim, 1, h, w]); WAM run M.wamb --policy fixed:K and WAM run EXPORT --policy fixed:K (the reference
   executor); `action_normalized` and `action` must equal upstream's infer_action on the .pt within
   1e-5 + 1e-4 |b| elementwise (b = upstream, float64). The bf16 bundle's errors are printed, not asserted.
   One case per task uses upstream's own default noise (seed 42) and one state component beyond the clamp.

--own-fixture / --own-converter replace steps 1 / 2 by this file's own minimal versions (for development while
those scripts did not exist; the converter writes a teacher-only export, and adds the exact no-op bridge of
spec 4.2 step 6 if `wam convert` refuses it). A missing script without its flag is a failure.
Exit 0 when every check passed; the last line is `N passed, M failed`.
"""

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import safetensors_io  # noqa: E402
import upstream_fastwam as uf  # noqa: E402
from tally import Tally  # noqa: E402

ATOL, RTOL = 1e-5, 1e-4


def run(cmd, what):
    """-> (ok, combined output)."""
    p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if p.returncode != 0:
        return False, f"{what} failed ({p.returncode}): {' '.join(cmd)}\n{p.stdout.strip()}"
    return True, p.stdout


def script_cmd(path):
    """An executable script runs as itself; a plain .py file through this Python."""
    return [path] if os.access(path, os.X_OK) else [sys.executable, path]


# --------------------------------------------------------------------------------------------------------
# Own fixture (--own-fixture): a tiny model in upstream's .pt layout, bf16, upstream's stats format, a config.yaml

TINY = {
    "robotwin": {"action_dim": 14, "proprio_dim": 14, "mode": "z-score", "video_size": [64, 96],
                 "name": "robotwin_uncond_3cam_384"},
    "libero": {"action_dim": 7, "proprio_dim": 8, "mode": "min/max", "video_size": [64, 128],
               "name": "libero_uncond_2cam224"},
}


def own_fixture(out, task, seed):
    t = TINY[task]
    os.makedirs(out, exist_ok=True)
    vcfg = {"has_image_input": False, "patch_size": [1, 2, 2], "in_dim": 8, "hidden_dim": 48, "ffn_dim": 96,
            "freq_dim": 16, "text_dim": 32, "out_dim": 8, "num_heads": 2, "attn_head_dim": 12, "num_layers": 2,
            "eps": 1e-6, "seperated_timestep": True, "require_clip_embedding": False, "require_vae_embedding": False,
            "fuse_vae_embedding_in_latents": True, "use_gradient_checkpointing": False,
            "video_attention_mask_mode": "first_frame_causal", "action_conditioned": False,
            "action_dim": t["action_dim"], "action_group_causal_mask_mode": "group_diagonal"}
    acfg = {"action_dim": t["action_dim"], "hidden_dim": 32, "ffn_dim": 64, "num_heads": 2, "attn_head_dim": 12,
            "num_layers": 2, "text_dim": 32, "freq_dim": 16, "eps": 1e-6, "use_gradient_checkpointing": False}
    gen = torch.Generator().manual_seed(1000 + seed)
    mot = uf.MoT(uf.WanVideoDiT(**vcfg), uf.ActionDiT(**acfg))
    pe = torch.nn.Linear(t["proprio_dim"], vcfg["text_dim"])
    with torch.no_grad():
        for mod in (mot, pe):
            for name, p in mod.named_parameters():
                if name.endswith("modulation"):
                    p.copy_(torch.randn(p.shape, generator=gen) / p.shape[-1] ** 0.5)
                elif "norm" in name:
                    p.copy_(1 + 0.1 * (2 * torch.rand(p.shape, generator=gen) - 1))
                elif name.endswith("bias"):
                    p.copy_(0.02 * torch.randn(p.shape, generator=gen))
                else:
                    fan_in = int(np.prod(p.shape[1:]))
                    p.copy_(torch.randn(p.shape, generator=gen) / fan_in ** 0.5)
    bf = lambda sd: {k: v.detach().to(torch.bfloat16).clone() for k, v in sd.items()}  # noqa: E731
    torch.save({"mot": bf(mot.state_dict()), "step": 2500, "torch_dtype": "torch.bfloat16",
                "proprio_encoder": bf(pe.state_dict())}, os.path.join(out, t["name"] + ".pt"))
    rng = np.random.default_rng(2000 + seed)
    stats = {}
    for group, n, rows in (("state", t["proprio_dim"], 1), ("action", t["action_dim"], 32)):
        mean = rng.uniform(-1, 1, n)
        std = rng.uniform(0.5, 1.5, n)
        lo, hi = mean - 2 * std, mean + 2 * std
        if task == "libero":  # a constant dim: min/max's range < 1e-4 case (scale 1, offset -min)
            hi[n - 1] = lo[n - 1] + 5e-5
        g = {}
        for kind, v in (("min", lo), ("max", hi), ("q01", lo + 0.1 * std), ("q99", hi - 0.1 * std),
                        ("mean", mean), ("std", std)):
            v = np.asarray(v, dtype=np.float32)
            g[f"stepwise_{kind}"] = np.tile(v, (rows, 1)).tolist()
            g[f"global_{kind}"] = v.tolist()
        stats[group] = {"default": g}
    stats["num_episodes"], stats["num_transition"] = 3, 300
    with open(os.path.join(out, t["name"] + "_dataset_stats.json"), "w", encoding="utf-8") as f:
        json.dump(stats, f, ensure_ascii=False, indent=2)
    cfg = {"model": {"tokenizer_max_len": 16, "proprio_dim": t["proprio_dim"], "video_dit_config": vcfg,
                     "action_dit_config": acfg,
                     "action_scheduler": {"train_shift": 5.0, "infer_shift": 5.0, "num_train_timesteps": 1000}},
           "data": {"train": {"num_frames": 33, "video_size": t["video_size"], "context_len": 16,
                              "processor": {"action_output_dim": t["action_dim"], "proprio_output_dim": t["proprio_dim"],
                                            "use_stepwise_action_norm": False, "norm_default_mode": t["mode"],
                                            "norm_exception_mode": None}}},
           "mixed_precision": "bf16", "eval_num_inference_steps": 10}
    import yaml
    with open(os.path.join(out, "config.yaml"), "w") as f:
        yaml.safe_dump(cfg, f, sort_keys=False)


# --------------------------------------------------------------------------------------------------------
# Own converter (--own-converter): spec section 4 (names, stats translation 4.3), teacher-only, f32


def translate_stats(st, mode):
    """Upstream's global stats -> the engine's {mean, std} with (x - mean)/(std + 1e-8) (spec 4.3), in float64."""
    out = {}
    for g in ("state", "action"):
        s = {k: np.asarray(v, dtype=np.float64) for k, v in st[g].items()}
        if mode == "z-score":
            mean, std = s["mean"], s["std"]
        else:
            lo, hi = (s["min"], s["max"]) if mode == "min/max" else (s["q01"], s["q99"])
            rng = hi - lo
            small = rng < 1e-4
            mean = np.where(small, lo, (hi + lo) / 2)
            std = np.where(small, 1 - 1e-8, rng / 2 - 1e-8)
        out[g] = {"mean": mean.tolist(), "std": std.tolist()}
    return out


def own_converter(pt, stats_path, config_yaml, export, bridge=False):
    arch = uf.arch_from_config_yaml(config_yaml)
    import yaml
    with open(config_yaml) as f:
        cfg = yaml.safe_load(f)
    payload = torch.load(pt, map_location="cpu", weights_only=True)
    os.makedirs(export, exist_ok=True)
    tensors = [(k, v.float().numpy()) for k, v in payload["mot"].items()]
    tensors += [("proprio_encoder." + k, v.float().numpy()) for k, v in payload["proprio_encoder"].items()]
    safetensors_io.write(os.path.join(export, "model.safetensors"), tensors)
    v, a = arch["video_dit_config"], arch["action_dit_config"]

    def expert(c, keys):
        d = {k: c[k] for k in keys}
        d["head_dim"] = c["attn_head_dim"]
        return d

    common = ["hidden_dim", "ffn_dim", "num_heads", "num_layers", "text_dim", "freq_dim", "eps"]
    vs = cfg["data"]["train"]["video_size"]
    conf = {"format": "anystep-wam-export", "format_version": 1, "family": "fastwam",
            "video": expert(v, common + ["in_dim", "out_dim", "patch_size"]),
            "action": dict(expert(a, common + ["action_dim"]), horizon=cfg["data"]["train"]["num_frames"] - 1),
            "context": {"text_len": cfg["model"]["tokenizer_max_len"], "proprio_dim": arch["proprio_dim"]},
            "observation": {"latent_h": vs[0] // 16, "latent_w": vs[1] // 16},
            "schedule": {"shift": arch["infer_shift"]}, "budgets": list(range(1, 11))}
    st = uf.load_dataset_stats(stats_path)
    with open(os.path.join(export, "stats.json"), "w") as f:
        json.dump(translate_stats(st, arch["norm_default_mode"]), f)
    if bridge:  # exact no-ops: a zero LoRA B, a zero interval embedding with gate 0, a zero scheduler
        c, fd = a["hidden_dim"], a["freq_dim"]
        ai = a["num_heads"] * a["attn_head_dim"]
        conf["interval"] = {"gate": 0.0}
        conf["scheduler"] = {"width": 8, "layers": 1, "heads": 1, "ffn": 8, "modalities": ["action"]}
        conf["thresholds"] = {"action": {"easy": 0.5, "hard": 0.5}}
        os.makedirs(os.path.join(export, "adapter"), exist_ok=True)
        with open(os.path.join(export, "adapter", "adapter_config.json"), "w") as f:
            json.dump({"peft_type": "LORA", "r": 1, "lora_alpha": 1,
                       "target_modules": ["mixtures.action.blocks.0.self_attn.q"],
                       "modules_to_save": ["interval_embedding"]}, f)
        p = "base_model.model.mixtures.action."
        z = lambda *s: np.zeros(s, np.float32)  # noqa: E731
        safetensors_io.write(os.path.join(export, "adapter", "adapter_model.safetensors"), [
            (p + "blocks.0.self_attn.q.lora_A.weight", np.random.default_rng(0).standard_normal((1, c)).astype(np.float32)),
            (p + "blocks.0.self_attn.q.lora_B.weight", z(ai, 1)),
            (p + "interval_embedding.0.weight", z(c, fd)),
            (p + "interval_embedding.0.bias", z(c)),
            (p + "interval_embedding.2.weight", z(c, c)),
            (p + "interval_embedding.2.bias", z(c))])
        w, td, A, P, B = 8, v["text_dim"], a["action_dim"], arch["proprio_dim"], 10
        sch = [("groups.action_hidden.weight", z(w, 2 * c)), ("groups.action_hidden.bias", z(w)),
               ("groups.action_velocity.weight", z(w, 2 * A)), ("groups.action_velocity.bias", z(w)),
               ("groups.state.weight", z(w, P)), ("groups.state.bias", z(w)),
               ("groups.instruction.weight", z(w, td)), ("groups.instruction.bias", z(w)), ("group_embedding", z(4, w)),
               ("risk_query", z(1, w)), ("budget_queries", z(B, w))]
        lp = "encoder.layers.0."
        sch += [(lp + "self_attn.in_proj_weight", z(3 * w, w)), (lp + "self_attn.in_proj_bias", z(3 * w)),
                (lp + "self_attn.out_proj.weight", z(w, w)), (lp + "self_attn.out_proj.bias", z(w)),
                (lp + "linear1.weight", z(8, w)), (lp + "linear1.bias", z(8)), (lp + "linear2.weight", z(w, 8)),
                (lp + "linear2.bias", z(w)), (lp + "norm1.weight", np.ones(w, np.float32)), (lp + "norm1.bias", z(w)),
                (lp + "norm2.weight", np.ones(w, np.float32)), (lp + "norm2.bias", z(w)),
                ("norm_out.weight", np.ones(w, np.float32)), ("norm_out.bias", z(w)),
                ("risk_head.weight", z(1, w)), ("risk_head.bias", z(1)), ("benefit_head.weight", z(1, w)),
                ("benefit_head.bias", z(1))]
        safetensors_io.write(os.path.join(export, "scheduler.safetensors"), sch)
    with open(os.path.join(export, "config.json"), "w") as f:
        json.dump(conf, f, indent=2)


# --------------------------------------------------------------------------------------------------------
# Inputs and comparison


def make_inputs(cfg, stats, mode, seed, upstream_noise=False, beyond_clamp=False):
    """Float32 inputs in the engine's names (docs/run-io.md) for an export config.json."""
    rng = np.random.default_rng(seed)
    h, a = cfg["action"]["horizon"], cfg["action"]["action_dim"]
    l, td, p = cfg["context"]["text_len"], cfg["video"]["text_dim"], cfg["context"]["proprio_dim"]
    lat = (cfg["video"]["in_dim"], 1, cfg["observation"]["latent_h"], cfg["observation"]["latent_w"])
    noise = uf.default_noise(h, a, 42).numpy() if upstream_noise else rng.standard_normal((h, a)).astype(np.float32)
    text = rng.standard_normal((l, td)).astype(np.float32)
    real = int(rng.integers(max(1, l // 4), l))  # tokens before the pad
    text[real:] = 0
    s = stats["state"]
    if mode == "z-score":
        state = s["mean"] + s["std"] * rng.standard_normal(p)
    else:
        lo, hi = (s["min"], s["max"]) if mode == "min/max" else (s["q01"], s["q99"])
        state = lo + (hi - lo) * rng.uniform(-0.1, 1.1, p)
    if beyond_clamp:  # normalizes far beyond +5: both sides must clamp
        state[0] = s["mean"][0] + 9 * max(float(s["std"][0]), 1e-3) if mode == "z-score" else \
            s["max"][0] + 5 * max(float(s["max"][0] - s["min"][0]), 1e-3)
    return {"noise": noise, "text": text, "text_mask": np.ones(l, np.float32), "state": state.astype(np.float32),
            "obs_latent": rng.standard_normal(lat).astype(np.float32)}, real


def engine_style_schedule(k, shift):
    """(timesteps, deltas) as the engine computes them: sigma_i in float64, the step's F32 input t = float32(sigma),
    the timestep 1000 t in float64, deltas sigma_{i+1} - sigma_i in float64."""
    u = 1.0 - torch.arange(k + 1, dtype=torch.float64) / k
    sigma = shift * u / (1.0 + (shift - 1.0) * u)
    return 1000.0 * sigma[:-1].float().double(), sigma[1:] - sigma[:-1]


def compare(got, want):
    """-> (ok, max |a - b|, max |a - b| / (atol + rtol |b|))."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    if got.shape != want.shape:
        return False, float("inf"), float("inf")
    err = np.abs(got - want)
    ratio = err / (ATOL + RTOL * np.abs(want))
    return bool(np.all(ratio <= 1) and np.all(np.isfinite(got))), float(err.max()), float(ratio.max())


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("wam")
    ap.add_argument("repo")
    ap.add_argument("--workdir")
    ap.add_argument("--tasks", default="robotwin,libero")
    ap.add_argument("--budgets", default="1,2,4,10")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--own-fixture", action="store_true")
    ap.add_argument("--own-converter", action="store_true")
    ap.add_argument("--no-bf16", action="store_true")
    args = ap.parse_args()
    wam, repo = os.path.abspath(args.wam), os.path.abspath(args.repo)
    budgets = [int(k) for k in args.budgets.split(",")]
    tally = Tally()
    work = args.workdir or tempfile.mkdtemp(prefix="release-e2e-")
    os.makedirs(work, exist_ok=True)
    fixture_script = os.path.join(repo, "tests", "reference", "make_release_fixture.py")
    importer = os.path.join(repo, "scripts", "import-fastwam")
    summary = []
    try:
        # 0. upstream_fastwam.py itself against our docs' reference (fastwam_reference.py) on `wam synth` tiny
        #    exports, both tasks: two independent implementations must agree to 1e-10 in float64
        selfdir = os.path.join(work, "self-check")
        os.makedirs(selfdir, exist_ok=True)
        _, lines = uf.self_check(wam, selfdir, presets=("tiny",), tasks=tuple(args.tasks.split(",")), seeds=(args.seed,))
        for line in lines:
            tally.check(line.startswith("ok"), "self-check: " + line[5:])
        for task in args.tasks.split(","):
            tdir = os.path.join(work, task)
            shutil.rmtree(tdir, ignore_errors=True)
            fixture = os.path.join(tdir, "fixture")
            # 1. the fixture
            if args.own_fixture:
                own_fixture(fixture, task, args.seed)
            elif not os.path.exists(fixture_script):
                tally.check(False, f"{task}: {fixture_script} does not exist (--own-fixture uses this file's own)")
                continue
            else:
                ok, out = run(script_cmd(fixture_script) + [fixture, "--task", task, "--seed", str(args.seed)],
                              "make_release_fixture.py")
                if not tally.check(ok, f"{task}: fixture" + ("" if ok else "\n" + out)):
                    continue
            # the checkpoint is the .pt with a `<name>_dataset_stats.json` beside it (a text cache .pt may be there too)
            pts = sorted(p for p in glob.glob(os.path.join(fixture, "*.pt"))
                         if os.path.exists(p[: -len(".pt")] + "_dataset_stats.json"))
            if not tally.check(len(pts) == 1, f"{task}: the fixture has one checkpoint with its stats "
                                              f"({[os.path.basename(p) for p in pts]})"):
                continue
            pt = pts[0]
            stats_path = pt[: -len(".pt")] + "_dataset_stats.json"
            config_yaml = os.path.join(fixture, "config.yaml")
            payload = torch.load(pt, map_location="cpu", weights_only=True)
            tally.check(list(payload.keys())[:1] == ["mot"] and "proprio_encoder" in payload
                        and all(v.dtype == torch.bfloat16 for v in payload["mot"].values()),
                        f"{task}: upstream layout: keys {list(payload.keys())}, every mot tensor bf16")
            # 2. the export
            export = os.path.join(tdir, "export")
            if args.own_converter:
                own_converter(pt, stats_path, config_yaml, export)
            elif not os.path.exists(importer):
                tally.check(False, f"{task}: {importer} does not exist (--own-converter uses this file's own)")
                continue
            else:
                ok, out = run(script_cmd(importer) + [pt, "--stats", stats_path, "--task", task, "--config", config_yaml,
                                                      "-o", export, "--dtype", "f32", "--wam", wam], "import-fastwam")
                if not tally.check(ok, f"{task}: import-fastwam" + ("" if ok else "\n" + out)):
                    continue
            # 3. the bundles
            bundles = {}
            for dt in ("f32",) if args.no_bf16 else ("f32", "bf16"):
                path = os.path.join(tdir, f"model-{dt}.wamb")
                ok, out = run([wam, "convert", export, "-o", path, "--dtype", dt], f"wam convert --dtype {dt}")
                if not ok and args.own_converter and dt == "f32":
                    tally.info(f"{task}: wam convert refused the teacher-only export; retrying with the no-op bridge\n"
                               + out.splitlines()[-1])
                    shutil.rmtree(export)
                    own_converter(pt, stats_path, config_yaml, export, bridge=True)
                    ok, out = run([wam, "convert", export, "-o", path, "--dtype", dt], f"wam convert --dtype {dt}")
                if tally.check(ok, f"{task}: wam convert --dtype {dt}" + ("" if ok else "\n" + out)):
                    bundles[dt] = path
            # upstream's side: the .pt, the stats file and config.yaml only
            try:
                arch = uf.arch_from_config_yaml(config_yaml)
                mode = arch["norm_default_mode"]
                model = uf.UpstreamFastWAM(pt, stats_path, arch)
            except (ValueError, KeyError) as e:
                tally.check(False, f"{task}: upstream's model cannot be built from the fixture: {e}")
                continue
            with open(os.path.join(export, "config.json")) as f:
                cfg = json.load(f)
            stats = uf.load_dataset_stats(stats_path)
            a_dim, p_dim = cfg["action"]["action_dim"], cfg["context"]["proprio_dim"]
            tally.check(a_dim == arch["action_dit_config"]["action_dim"] and p_dim == arch["proprio_dim"]
                        and cfg["schedule"]["shift"] == arch["infer_shift"],
                        f"{task}: the export's A = {a_dim}, P = {p_dim}, shift {cfg['schedule']['shift']} match config.yaml")
            for i, k in enumerate(budgets):
                inputs, real = make_inputs(cfg, stats, mode, 7000 + 100 * args.seed + k,
                                           upstream_noise=(i == len(budgets) - 1), beyond_clamp=(i == 1))
                in_path = os.path.join(tdir, f"inputs-k{k}.safetensors")
                safetensors_io.write(in_path, inputs)
                want = model.infer_action(inputs["text"], inputs["obs_latent"], noise=inputs["noise"],
                                          state=inputs["state"], num_inference_steps=k)
                # Diagnosis only: the same with the engine's schedule instead of upstream's float32 arithmetic
                # (sigma in float64 rounded once to float32 as the step's F32 input t, deltas in float64) separates
                # the schedule's rounding from the engine's arithmetic error.
                want_es = model.infer_action(inputs["text"], inputs["obs_latent"], noise=inputs["noise"],
                                             state=inputs["state"], num_inference_steps=k,
                                             schedule=engine_style_schedule(k, cfg["schedule"]["shift"]))
                targets = [("engine f32", bundles.get("f32"), True), ("reference executor", export, True),
                           ("engine bf16", bundles.get("bf16"), False)]
                for label, model_path, asserted in targets:
                    if model_path is None:
                        continue
                    out_path = os.path.join(tdir, f"out-{label.replace(' ', '-')}-k{k}.safetensors")
                    ok, out = run([wam, "run", model_path, "--policy", f"fixed:{k}", "--inputs", in_path, "-o", out_path],
                                  f"wam run ({label})")
                    if not ok:
                        tally.check(False, f"{task} K={k:2d} {label}: {out}")
                        continue
                    got, _ = safetensors_io.read(out_path)
                    okn, en, rn = compare(got["action_normalized"], want["action_normalized"])
                    oka, ea, ra = compare(got["action"], want["action"])
                    _, ees, _ = compare(got["action_normalized"], want_es["action_normalized"])
                    line = (f"{task} K={k:2d} {label:18s}: max|err| normalized {en:.2e} (x{rn:.3f} of tol), "
                            f"robot units {ea:.2e} (x{ra:.3f} of tol); normalized vs the engine's schedule {ees:.2e}; "
                            f"{real}/{cfg['context']['text_len']} text rows real"
                            + (", upstream noise seed 42" if i == len(budgets) - 1 else "")
                            + (", state beyond the clamp" if i == 1 else ""))
                    if asserted:
                        tally.check(okn and oka, line)
                    else:
                        tally.info(line + " (bf16: reported, not asserted)")
                    summary.append(f"{task:8s} K={k:2d} {label:18s} {en:9.2e} {ea:9.2e} {max(rn, ra):7.3f}")
                # upstream's own PyTorch in float32 and bf16 (the release's precision) against its float64, for scale
                for name, dt in (("float32", torch.float32), ("bf16", torch.bfloat16)):
                    mx = uf.UpstreamFastWAM(pt, stats_path, arch, dtype=dt)
                    wx = mx.infer_action(inputs["text"], inputs["obs_latent"], noise=inputs["noise"],
                                         state=inputs["state"], num_inference_steps=k)
                    _, ex, _ = compare(wx["action_normalized"].double(), want["action_normalized"])
                    _, exa, _ = compare(wx["action"].double(), want["action"])
                    tally.info(f"{task} K={k:2d} upstream PyTorch {name} vs float64: max|err| normalized {ex:.2e}, "
                               f"robot units {exa:.2e}")
    finally:
        if not args.workdir:
            shutil.rmtree(work, ignore_errors=True)
    if summary:
        print("\nmax |err| against upstream's float64 infer_action (normalized, robot units, worst fraction of the "
              "tolerance; bf16 not asserted):")
        print("\n".join(summary))
    print(f"{tally.passed} passed, {tally.failed} failed")
    return 0 if tally.failed == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
