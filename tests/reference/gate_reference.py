#!/usr/bin/python3
"""The gate baseline's metrics (paper appendix "Training-free gating baseline") in numpy, and their golden file.

An independent implementation of runtime/gate.h, written from its formulas with numpy only (no OpenCV, no
engine code). Every function takes float64 or uint8 numpy arrays.

Usage: gate_reference.py OUT.safetensors [--seed S]   # S defaults to 0; the same S gives a byte-identical file
"""
import argparse
import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import safetensors_io  # noqa: E402

EPS = 1e-6       # in both p_{t,j} and V_raw
QUANTILE = 0.9   # np.quantile's default method, linear interpolation
GRID = 4         # patches per side
ROBOTWIN_ARMS = [[0, 1, 2, 3, 4, 5], [7, 8, 9, 10, 11, 12]]
FORMAT = "anystep-gate-golden"


def coordination_terms(probe, arm):
    """p [H-1, len(arm)] and c [H-2] of one arm of the probe action [H, A]."""
    q = np.asarray(probe, dtype=np.float64)[:, arm]
    motion = np.abs(q[1:] - q[:-1])
    p = motion / (motion.sum(axis=1, keepdims=True) + EPS)
    c = np.abs(p[1:] - p[:-1]).sum(axis=1)
    return p, c


def arm_coordination(probe, arm):
    return float(np.quantile(coordination_terms(probe, arm)[1], QUANTILE))


def coordination_raw(probe, arms):
    return max(arm_coordination(probe, arm) for arm in arms)


def patch_means(a, b):
    """[4, 4] mean |a - b| over each patch's pixels and channels; patch row i = rows [i h // 4, (i+1) h // 4)."""
    diff = np.abs(a.astype(np.int32) - b.astype(np.int32)).astype(np.float64)
    h, w = diff.shape[0], diff.shape[1]
    rows = [i * h // GRID for i in range(GRID + 1)]
    cols = [j * w // GRID for j in range(GRID + 1)]
    return np.array([[diff[rows[i]:rows[i + 1], cols[j]:cols[j + 1]].mean() for j in range(GRID)] for i in range(GRID)])


def patch_difference(a, b):
    return float(np.quantile(patch_means(a, b).ravel(), QUANTILE))


def visual_raw(frames):
    """frames [3, h, w, 3] uint8, oldest first."""
    older = patch_difference(frames[0], frames[1])
    newer = patch_difference(frames[1], frames[2])
    return abs(newer - older) / (0.5 * (newer + older) + EPS)


def ecdf(samples, x):
    samples = np.asarray(samples, dtype=np.float64)
    return float(np.count_nonzero(samples <= x)) / samples.size


def budget(u, max_budget, gamma):
    return min(max_budget, math.floor(max_budget * u ** gamma) + 1)


def decide(c_raw, v_raw, gate):
    """The ECDF stage; gate is stats.json's "gate" object (a dict)."""
    c = ecdf(gate["coordination"], c_raw)
    v = 1.0 - ecdf(gate["visual"], v_raw)
    s = 0.5 * (c + v)
    u = ecdf(gate["combined"], s)
    return {"coordination": c, "visual": v, "combined": s, "u": u,
            "budget": budget(u, gate.get("max_budget", 10), gate.get("gamma", 1.6965))}


# --- golden inputs ----------------------------------------------------------------------------------------------

def make_probe(rng, horizon, jerk):
    """[H, 14] float32: smooth sinusoids per joint plus `jerk` times a random walk."""
    t = np.arange(horizon, dtype=np.float64)[:, None]
    smooth = rng.uniform(0.2, 1.0, 14) * np.sin(rng.uniform(0.05, 0.4, 14) * t + rng.uniform(0, 2 * np.pi, 14))
    walk = np.cumsum(rng.normal(0.0, 0.3, (horizon, 14)), axis=0)
    return (smooth + jerk * walk).astype(np.float32)


def make_frames(rng, h, w, step1, step2):
    """[3, h, w, 3] uint8: a random image, then two updates with noise of scale step1, step2."""
    f0 = rng.integers(0, 256, (h, w, 3)).astype(np.float64)
    f1 = np.clip(f0 + rng.normal(0, step1, f0.shape), 0, 255).round()
    f2 = np.clip(f1 + rng.normal(0, step2, f0.shape), 0, 255).round()
    return np.stack([f0, f1, f2]).astype(np.uint8)


def calibrate(rng, calls=64):
    """A gate section built as one would from logged calls: the raw metrics of `calls` random calls, and the
    S_CV of each call under those ECDFs."""
    coordination, visual = [], []
    for _ in range(calls):
        coordination.append(coordination_raw(make_probe(rng, 32, rng.uniform(0, 1)), ROBOTWIN_ARMS))
        visual.append(visual_raw(make_frames(rng, 12, 16, rng.uniform(1, 30), rng.uniform(1, 30))))
    combined = [0.5 * (ecdf(coordination, c) + 1.0 - ecdf(visual, v)) for c, v in zip(coordination, visual)]
    return {"coordination": coordination, "visual": visual, "combined": combined, "arms": ROBOTWIN_ARMS,
            "max_budget": 10, "gamma": 1.6965}


def golden_cases(rng):
    """(probe, frames) pairs: random blends, a frozen arm, constant velocity, a still and a repeated frame."""
    cases = []
    for horizon, jerk in [(8, 0.5), (32, 0.3), (32, 1.0), (8, 0.05)]:
        cases.append((make_probe(rng, horizon, jerk), make_frames(rng, 37, 53, rng.uniform(1, 30), rng.uniform(1, 30))))
    frozen = make_probe(rng, 8, 0.5)
    frozen[:, 7:13] = frozen[0, 7:13]                      # the right arm does not move: its p and c are 0
    cases.append((frozen, make_frames(rng, 9, 6, 10.0, 20.0)))
    steady = make_probe(rng, 32, 0.5)
    steady[:, 0:6] = (np.arange(32)[:, None] * rng.normal(0, 0.1, 6)).astype(np.float32)  # constant velocity
    still = make_frames(rng, 37, 53, 0.0, 0.0)             # three identical frames: D = 0, V_raw = 0
    cases.append((steady, still))
    repeat = make_frames(rng, 37, 53, 15.0, 0.0)
    repeat[2] = repeat[1]                                  # D(I_{t-1}, I_t) = 0: V_raw close to 2
    cases.append((make_probe(rng, 32, 0.2), repeat))
    return cases


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    gate = calibrate(rng)
    stats = {"state": {"mean": [0.0] * 14, "std": [1.0] * 14}, "action": {"mean": [0.0] * 14, "std": [1.0] * 14},
             "gate": gate}
    tensors = []
    budgets = []
    cases = golden_cases(rng)
    for i, (probe, frames) in enumerate(cases):
        name = f"case.{i}."
        tensors += [(name + "probe", probe), (name + "frames", frames)]
        for a, arm in enumerate(gate["arms"]):
            p, c = coordination_terms(probe, arm)
            tensors += [(name + f"p.arm.{a}", p), (name + f"c.arm.{a}", c)]
        tensors.append((name + "arm_coordination", np.array([arm_coordination(probe, arm) for arm in gate["arms"]])))
        tensors.append((name + "patch_means", np.stack([patch_means(frames[0], frames[1]), patch_means(frames[1], frames[2])])))
        tensors.append((name + "patch_difference",
                        np.array([patch_difference(frames[0], frames[1]), patch_difference(frames[1], frames[2])])))
        c_raw, v_raw = coordination_raw(probe, gate["arms"]), visual_raw(frames)
        d = decide(c_raw, v_raw, gate)
        for key, value in [("coordination_raw", c_raw), ("visual_raw", v_raw), ("coordination", d["coordination"]),
                           ("visual", d["visual"]), ("combined", d["combined"]), ("u", d["u"])]:
            tensors.append((name + key, np.array([value], dtype=np.float64)))
        tensors.append((name + "budget", np.array([d["budget"]], dtype=np.int32)))
        budgets.append(d["budget"])
    for name, value in tensors:
        if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
            sys.exit(f"{name}: not finite")
    metadata = {"format": FORMAT, "seed": str(args.seed), "cases": str(len(cases)), "stats_json": json.dumps(stats),
                "notes": "float64 intermediates of tests/reference/gate_reference.py; budget I32; patch_means[0] is "
                         "(I_{t-2}, I_{t-1}), [1] is (I_{t-1}, I_t)"}
    safetensors_io.write(args.out, tensors, metadata)
    print(f"{args.out}: {len(cases)} cases, budgets {budgets}")


if __name__ == "__main__":
    main()
