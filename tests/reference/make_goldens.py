#!/usr/bin/python3
"""Writes golden tensors for a fastwam export, computed by the float64 reference (fastwam_reference.py).

    /usr/bin/python3 tests/reference/make_goldens.py EXPORT_DIR OUT.safetensors [--seed S]

Inputs are drawn as float32 with numpy's default_rng(S); every computation runs in float64 from those float32
values; the outputs are stored as float32 (the context mask as U8). See README.md for the tensor names.
"""

import argparse
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gate_reference  # noqa: E402
import safetensors_io  # noqa: E402
from fastwam_reference import (FastWAMReference, apply_rope, encoder_by_hand,  # noqa: E402
                               rope_angles_1d)

U_CASES = [(1.0, 0.0), (0.75, 0.25), (0.5, 0.5), (0.3, 0.0)]
TEACHER_CASES = [(0.6, 0.6), (1.0, 1.0)]
ROLLOUT_BUDGETS = [1, 2, 4, 10]
ADAPTIVE_SEEDS = range(1000, 1048)  # input seeds searched for the adaptive policy's cases
ADAPTIVE_MARGIN = 1e-3              # |S - tau| every case keeps, so that float32 cannot flip a comparison


def select_budget(risk, benefit, budgets, thresholds):
    """Eq. risk_threshold: tau_m = easy + (hard - easy) rho_m; K* = the smallest K with S_{K,m} >= tau_m for every m,
    else the K with the largest sum of S_{K,m} (the smaller on a tie). -> (K*, fallback, margin)."""
    tau = np.array([t["easy"] + (t["hard"] - t["easy"]) * float(r) for t, r in zip(thresholds, risk)])
    s = np.asarray(benefit, dtype=np.float64)
    margin = float(np.min(np.abs(s - tau[None, :])))
    for i, k in enumerate(budgets):
        if np.all(s[i] >= tau):
            return k, False, margin
    sums = s.sum(axis=1)
    return budgets[int(np.argmax(sums))], True, margin


GATE_SEEDS = range(2000, 2048)  # input seeds searched for the gate policy's cases
GATE_MARGIN = 1e-4              # relative distance of every raw metric from the ECDF samples it is ranked among


def gate_cases(ref, export_dir):
    """Whole calls of the gate policy (appendix D): the probe x0_hat, the metrics of its denormalized action
    and of three frames (gate_reference.py), N, then N = 1: the probe, else a complete N-step run from x_1.
    One case per range of N (1, 2..5, 6..K) where the seeds reach it, each keeping GATE_MARGIN."""
    with open(os.path.join(export_dir, "stats.json")) as f:
        gate = json.load(f)["gate"]
    action_dim = ref.config["action"]["action_dim"]
    if "arms" not in gate and action_dim != 14:  # as importer/export.cpp parse_gate: only A = 14 has default arms
        raise SystemExit(f"{export_dir}/stats.json: gate.arms: missing; it may be left out only for action_dim 14, not {action_dim}")
    arms = gate.get("arms", gate_reference.ROBOTWIN_ARMS)

    def margin(x, samples):
        return float(np.min(np.abs(np.asarray(samples, dtype=np.float64) - x))) / max(abs(x), 1e-12)

    found = {}
    for seed in GATE_SEEDS:
        if len(found) == 3:
            break
        inp, _, _ = make_inputs(ref, seed)
        rng = np.random.default_rng(seed)
        steps = [(2.0, 2.0), (1.0, 30.0), (20.0, 2.0), (5.0, 8.0)][seed % 4]  # regular and irregular scenes
        frames = gate_reference.make_frames(rng, 37, 53, *steps)
        mask_u8 = (inp["text_mask"] != 0).astype(np.uint8)
        state_n = ref.normalize_state(inp["state"])
        pro = ref.prologue(inp["text"], np.concatenate([mask_u8, np.ones(1, np.uint8)]), state_n, inp["obs_latent"])
        x1 = torch.as_tensor(inp["noise"], dtype=torch.float64)
        u_pre, _ = ref.u(inp["noise"], 1.0, 0.0, pro)
        x0_hat = x1 - u_pre
        probe = ref.denormalize_action(x0_hat).detach().numpy()
        c_raw = gate_reference.coordination_raw(probe, arms)
        v_raw = gate_reference.visual_raw(frames)
        d = gate_reference.decide(c_raw, v_raw, gate)
        n = d["budget"]
        key = "one" if n == 1 else "few" if n <= 5 else "many"
        if key in found or min(margin(c_raw, gate["coordination"]), margin(v_raw, gate["visual"]),
                               margin(d["combined"], gate["combined"])) < GATE_MARGIN:
            continue
        x = x0_hat
        if n > 1:  # the complete N-step schedule from the same noise
            s = ref.sigmas(n)
            x = x1
            for i in range(n):
                vel, _ = ref.u(x, float(s[i]), float(s[i + 1]), pro)
                x = x - (s[i] - s[i + 1]) * vel.to(x.dtype)
        found[key] = {"seed": seed, "budget": n, "inputs": inp, "frames": frames, "action_normalized": x,
                      "coordination_raw": c_raw, "visual_raw": v_raw}
    return found


def adaptive_cases(ref):
    """Cases of the adaptive policy: inputs, (rho, S), K* and the action, one per branch of the selection
    with the export's thresholds (K* = 1, an intermediate K, the fallback) where the seeds reach it, and the
    fallback forced by thresholds no budget meets. Each case keeps ADAPTIVE_MARGIN."""
    cfg = ref.config
    budgets = cfg["budgets"]
    modalities = cfg["scheduler"]["modalities"]
    own = [cfg["thresholds"][m] for m in modalities]
    strict = [{"easy": 0.999, "hard": 0.999} for _ in modalities]
    wanted = {"one": own, "intermediate": own, "fallback": own, "forced_fallback": strict}
    found = {}
    for seed in ADAPTIVE_SEEDS:
        if len(found) == len(wanted):
            break
        inp, _, _ = make_inputs(ref, seed)
        mask_u8 = (inp["text_mask"] != 0).astype(np.uint8)
        state_n = ref.normalize_state(inp["state"])
        pro = ref.prologue(inp["text"], np.concatenate([mask_u8, np.ones(1, np.uint8)]), state_n, inp["obs_latent"])
        preview = ref.u(inp["noise"], 1.0, 0.0, pro)
        risk, benefit = ref.scheduler(preview[1], preview[0], state_n, inp["text"], mask_u8)
        for branch, thresholds in wanted.items():
            if branch in found:
                continue
            k, fallback, margin = select_budget(risk.numpy(), benefit.numpy(), budgets, thresholds)
            kind = "forced_fallback" if thresholds is strict else ("fallback" if fallback else "one" if k == budgets[0] else "intermediate")
            if kind != branch or margin < ADAPTIVE_MARGIN:
                continue
            act_n, _, _, _ = ref.rollout(inp["noise"], k, pro, preview=preview)
            found[branch] = {"seed": seed, "thresholds": thresholds, "budget": k, "fallback": fallback, "margin": margin,
                             "inputs": inp, "risk": risk, "benefit": benefit, "action_normalized": act_n}
    return found


def make_inputs(ref, seed):
    """Deterministic float32 inputs, drawn in a fixed order."""
    cfg = ref.config
    rng = np.random.default_rng(seed)
    h, a = cfg["action"]["horizon"], cfg["action"]["action_dim"]
    length, p = cfg["context"]["text_len"], cfg["context"]["proprio_dim"]
    f32 = np.float32
    inp = {}
    inp["noise"] = rng.standard_normal((h, a)).astype(f32)
    inp["text"] = rng.standard_normal((length, cfg["action"]["text_dim"])).astype(f32)
    mask = np.ones(length, dtype=f32)
    mask[length - length // 4:] = 0.0  # the last quarter of the tokens is padding
    inp["text_mask"] = mask
    st = ref.stats["state"]
    inp["state"] = (rng.standard_normal(p) * st["std"] + st["mean"]).astype(f32)
    inp["obs_latent"] = rng.standard_normal(
        (cfg["video"]["in_dim"], 1, cfg["observation"]["latent_h"], cfg["observation"]["latent_w"])).astype(f32)
    u_x = [rng.standard_normal((h, a)).astype(f32) for _ in U_CASES]
    t_x = [rng.standard_normal((h, a)).astype(f32) for _ in TEACHER_CASES]
    return inp, u_x, t_x


def self_checks(ref, seq):
    """Proves the semantics the goldens rely on; raises AssertionError if any fails."""
    # 1. PyTorch's TransformerEncoderLayer stack (norm_first, GELU erf, eps 1e-5) == the pre-LN formula.
    with torch.no_grad():
        by_module = ref.sched.encode(seq)
        by_hand = encoder_by_hand(ref.sched, seq)
    err = float((by_module - by_hand).abs().max())
    assert err < 1e-12, f"scheduler encoder: nn.TransformerEncoderLayer differs from the formula by {err}"
    # 2. RoPE on pairs (2j, 2j+1) == complex multiplication by exp(i angle).
    heads, d, s = ref.heads, ref.d, 5
    x = torch.linspace(-1, 1, s * heads * d, dtype=torch.float64).reshape(s, heads * d)
    ang = rope_angles_1d(torch.arange(s), d)
    xc = torch.view_as_complex(x.reshape(s, heads, d // 2, 2).contiguous())
    want = torch.view_as_real(xc * torch.polar(torch.ones_like(ang), ang)[:, None, :]).reshape(s, heads * d)
    err = float((apply_rope(x, ang, heads, d) - want).abs().max())
    assert err < 1e-12, f"RoPE differs from complex rotation by {err}"
    return {"encoder_err": float((by_module - by_hand).abs().max())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("export_dir")
    ap.add_argument("out")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    torch.set_grad_enabled(False)
    ref = FastWAMReference(args.export_dir)
    cfg = ref.config
    inp, u_x, t_x = make_inputs(ref, args.seed)
    nl = cfg["action"]["num_layers"]
    layers = sorted({0, nl - 1})

    text_mask_u8 = (inp["text_mask"] != 0).astype(np.uint8)
    context_mask = np.concatenate([text_mask_u8, np.ones(1, np.uint8)])
    state_n = ref.normalize_state(inp["state"])

    out = [(f"input.{k}", v) for k, v in inp.items()]
    out.append(("input.context_mask", context_mask))
    out.append(("input.state_normalized", state_n))

    pro = ref.prologue(inp["text"], context_mask, state_n, inp["obs_latent"])
    pro_t = ref.prologue(inp["text"], context_mask, state_n, inp["obs_latent"], teacher=True)
    for n in layers:
        out += [(f"prologue.video.{n}.k", pro[f"video.{n}.k"]), (f"prologue.video.{n}.v", pro[f"video.{n}.v"])]
    for n in layers:
        out += [(f"prologue.action.{n}.cross_k", pro[f"action.{n}.cross_k"]),
                (f"prologue.action.{n}.cross_v", pro[f"action.{n}.cross_v"])]
    out.append(("prologue.video_head", pro["video_head"]))
    for n in layers:
        out += [(f"teacher.prologue.action.{n}.cross_k", pro_t[f"action.{n}.cross_k"]),
                (f"teacher.prologue.action.{n}.cross_v", pro_t[f"action.{n}.cross_v"])]

    for i, ((t, r), x) in enumerate(zip(U_CASES, u_x)):
        vel, hid = ref.u(x, t, r, pro)
        out += [(f"u.{i}.x", x), (f"u.{i}.velocity", vel), (f"u.{i}.hidden", hid)]
    teacher_vel = []
    for j, ((t, r), x) in enumerate(zip(TEACHER_CASES, t_x)):
        vel, hid = ref.u(x, t, r, pro_t, teacher=True)
        teacher_vel.append(vel)
        out += [(f"teacher.{j}.x", x), (f"teacher.{j}.velocity", vel), (f"teacher.{j}.hidden", hid)]

    preview = ref.u(inp["noise"], 1.0, 0.0, pro)
    out += [("preview.velocity", preview[0]), ("preview.hidden", preview[1])]
    rollouts = {}
    for k in ROLLOUT_BUDGETS:
        act_n, x0_hat, _, _ = ref.rollout(inp["noise"], k, pro, preview=preview)
        rollouts[k] = act_n
        out += [(f"rollout.{k}.action_normalized", act_n), (f"rollout.{k}.preview", x0_hat),
                (f"rollout.{k}.action", ref.denormalize_action(act_n))]

    risk, benefit = ref.scheduler(preview[1], preview[0], state_n, inp["text"], text_mask_u8)
    out += [("scheduler.risk", risk), ("scheduler.benefit", benefit)]
    seq = ref.sched.tokens(preview[1], preview[0], state_n, torch.as_tensor(inp["text"], dtype=torch.float64),
                           torch.as_tensor(text_mask_u8))
    checks = self_checks(ref, seq)

    gates = gate_cases(ref, args.export_dir)
    gate_meta = []
    for i, (key, case) in enumerate(sorted(gates.items())):
        for name in ("noise", "text", "text_mask", "state", "obs_latent"):
            out.append((f"gate.{i}.input.{name}", case["inputs"][name]))
        out += [(f"gate.{i}.input.frames", case["frames"]), (f"gate.{i}.action_normalized", case["action_normalized"])]
        gate_meta.append({"range": key, "seed": case["seed"], "budget": case["budget"],
                          "coordination_raw": case["coordination_raw"], "visual_raw": case["visual_raw"]})

    cases = adaptive_cases(ref)
    case_meta = []
    for i, (branch, case) in enumerate(sorted(cases.items())):
        for key in ("noise", "text", "text_mask", "state", "obs_latent"):
            out.append((f"adaptive.{i}.input.{key}", case["inputs"][key]))
        out += [(f"adaptive.{i}.risk", case["risk"]), (f"adaptive.{i}.benefit", case["benefit"]),
                (f"adaptive.{i}.action_normalized", case["action_normalized"])]
        case_meta.append({"branch": branch, "seed": case["seed"], "budget": case["budget"], "fallback": case["fallback"],
                          "thresholds": case["thresholds"]})

    # float32 storage; the mask stays U8
    final = []
    for name, v in out:
        arr = v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v)
        if arr.dtype != np.uint8:
            assert np.all(np.isfinite(arr)), f"{name} is not finite"
            arr = arr.astype(np.float32)
        final.append((name, arr))

    meta = {
        "format": "anystep-wam-goldens",
        "seed": json.dumps(args.seed),
        "u_cases": json.dumps([list(c) for c in U_CASES]),
        "teacher_cases": json.dumps([list(c) for c in TEACHER_CASES]),
        "rollout_budgets": json.dumps(ROLLOUT_BUDGETS),
        "prologue_layers": json.dumps(layers),
        "schedule_shift": json.dumps(ref.shift),
        "adapted_modules": json.dumps(len(ref.adapted)),
        "adaptive_cases": json.dumps(case_meta),
        "gate_cases": json.dumps(gate_meta),
        "notes": ("float64 reference stored as float32; rollout.K.preview = x0_hat = noise - preview.velocity; "
                  "preview.* = u(noise, 1, 0); teacher.* use the teacher prologue (no adapters); "
                  "scheduler.* use preview.hidden/velocity, input.state_normalized, input.text, input.text_mask; "
                  "adaptive.I.* are whole adaptive calls on their own inputs, described by adaptive_cases; "
                  "gate.I.* whole gate calls (frames included), described by gate_cases"),
    }
    # `wam synth` records what it made, so the C++ tests can synthesize the very same export.
    synth = cfg.get("synth", {})
    if "preset" in synth:
        meta["export"] = str(synth["preset"])
    if "seed" in synth:
        meta["export_seed"] = str(synth["seed"])
    # The task layout (`wam synth --task`); robotwin, the default, is left out (check_goldens.py assumes it when
    # absent), so the RoboTwin goldens keep the metadata they had before tasks existed.
    if synth.get("task", "robotwin") != "robotwin":
        meta["export_task"] = str(synth["task"])
    safetensors_io.write(args.out, final, meta)

    # report (warnings only: an export with zero-initialised LoRA B legitimately has student == teacher)
    size = os.path.getsize(args.out)
    print(f"{args.out}: {len(final)} tensors, {size} bytes; encoder self-check err {checks['encoder_err']:.2e}")
    v_s, _ = ref.u(t_x[0], *TEACHER_CASES[0], pro)
    d_st = float((v_s - teacher_vel[0]).abs().max())
    d_k = float((rollouts[ROLLOUT_BUDGETS[-1]] - rollouts[1]).abs().max())
    for c in gate_meta:
        print(f"  gate {c['range']}: seed {c['seed']}, N = {c['budget']}")
    for c in case_meta:
        print(f"  adaptive {c['branch']}: seed {c['seed']}, K* = {c['budget']}, fallback {c['fallback']}")
    missing = sorted(set(["one", "intermediate", "fallback", "forced_fallback"]) - set(cases))
    if missing:
        print(f"  note: no seed in {ADAPTIVE_SEEDS.start}..{ADAPTIVE_SEEDS.stop - 1} reaches the adaptive branch(es) {missing}")
    print(f"  |student - teacher| at {TEACHER_CASES[0]}: {d_st:.3e}; |rollout K={ROLLOUT_BUDGETS[-1]} - K=1|: {d_k:.3e}")
    if d_st == 0:
        print("  warning: student equals teacher (adapters have no effect)")
    if size > 2_000_000:
        print(f"  warning: golden file is {size} bytes (> 2 MB)")


if __name__ == "__main__":
    main()
