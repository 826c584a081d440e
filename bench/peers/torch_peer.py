#!/usr/bin/python3
"""The PyTorch peer of scripts/bench-peers: an export run in PyTorch eager the way its users would run it.

    /usr/bin/python3 bench/peers/torch_peer.py EXPORT_DIR --inputs S0.safetensors,S1,... --precision fp32|bf16|autocast
        [--budgets 1,4,10] [--adaptive] [--warmup W] [--threads auto|N] [--check POLICY:FILE:ATOL:RTOL,...]
        [--json OUT.json]

The model is tests/reference/fastwam_reference.py built in the deployment's precision (not written twice):
- fp32: float32 weights and activations; fp32 Linear goes to OpenBLAS (its own 2 threads), the rest to ATen.
- bf16: bfloat16 weights and activations (model.to(bfloat16), as upstream FastWAM deploys), oneDNN GEMMs.
- autocast: float32 weights under torch.autocast("cpu", torch.bfloat16), opened once per call (its weight cache
  lasts one call, so each call pays for casting the weights once).
LoRA is merged into the weights (W + s B A in float64, then cast), as a deployment would and as our compiler
does; the cross-attention K/V of the context are computed once per call in the prologue (upstream recomputes
them every step: keeping that would make the peer slower than it needs to be). Sinusoids, RoPE angles and the
denoising state stay float32; the scheduler runs in float32.

The policy is FastWAM's infer_action loop with preview recycling (docs/fastwam.md "The policy"): the preview
u(x1, 1, 0), x0_hat = x1 - u, x_{t1} = t1 x1 + (1 - t1) x0_hat, then K-1 updates x_r = x_t - (t - r) u(x_t, t, r);
the adaptive policy (DESIGN.md "The AnyStep runtime") runs the scheduler on the preview's features and picks K*
by Eq. 9 before recycling.

Inputs: `wam run` output files (docs/run-io.md), one per seed: the first W are warm-up calls, the others timed,
so that the timed calls see the same seeds as `wam bench`'s. Before timing, every `--check` item must hold,
or it exits 1: POLICY is K (our `wam run --policy fixed:K` output FILE on the first input) or adaptive@I (our
`wam run --policy adaptive` output on input I: the same K* is required too), and the peer's action_normalized
must be within |a - b| <= ATOL + RTOL |b| of FILE's. ATOL ending in "s" is a fraction of max |b| (the action
scale): bf16 rounding errors are relative to the activations' size, not to each small action value.

--threads auto tries torch.set_num_threads(1 .. --max-threads) on a few steps and keeps the fastest; the JSON says
which.
Per-step latency is every u evaluation of the timed calls, per-call latency the whole call (normalization,
prologue, scheduler, steps, denormalization); both p50 (with p90 and max) in milliseconds. The policies take
turns on each input (interleaved), so load from other tenants falls on every row alike.
"""

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "tests", "reference"))
import safetensors_io  # noqa: E402
from fastwam_reference import FastWAMReference  # noqa: E402

PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16, "autocast": torch.float32}
INPUT_NAMES = ("noise", "text", "text_mask", "state", "obs_latent")


class TimedModel(FastWAMReference):
    """The reference model with every step evaluation timed (the loop itself is the reference's rollout)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.step_ms = []

    def u(self, x, t, r, pro, teacher=False):
        start = time.perf_counter()
        out = super().u(x, t, r, pro, teacher)
        self.step_ms.append((time.perf_counter() - start) * 1e3)
        return out


def read_inputs(path):
    """The call inputs a `wam run` output file holds (those it generated from its seed)."""
    tensors, _ = safetensors_io.read(path)
    missing = [n for n in INPUT_NAMES if n != "text_mask" and n not in tensors]
    if missing:
        raise SystemExit(f"torch_peer: {path}: no input tensor {missing[0]} (expected a `wam run` output file "
                         "written without --inputs)")
    return {n: tensors[n] for n in INPUT_NAMES if n in tensors}


def read_outputs(path):
    """What a `wam run` output file says we computed."""
    tensors, _ = safetensors_io.read(path)
    if "action_normalized" not in tensors or "budget" not in tensors:
        raise SystemExit(f"torch_peer: {path}: no action_normalized / budget (expected a `wam run` output file)")
    return tensors


def select_budget(risk, benefit, budgets, thresholds):
    """Eq. 9: tau_m = tau_easy_m + (tau_hard_m - tau_easy_m) rho_m; K* = the smallest budget whose S_{K,m} >= tau_m
    for every modality, else the one with the largest summed benefit (the smaller on a tie)."""
    tau = np.array([e + (h - e) * float(r) for (e, h), r in zip(thresholds, risk)])
    benefit = np.asarray(benefit, dtype=np.float64)
    for i, k in enumerate(budgets):
        if np.all(benefit[i] >= tau):
            return k
    sums = benefit.sum(axis=1)
    return budgets[int(np.argmax(sums))]  # argmax keeps the first (smallest) of equal sums


class Peer:
    def __init__(self, export_dir, precision):
        self.precision = precision
        self.ref = TimedModel(export_dir, dtype=PRECISIONS[precision], merge_lora=True)
        torch.set_grad_enabled(False)
        for p in list(self.ref.model.parameters()) + list(self.ref.sched.parameters()):
            p.requires_grad_(precision == "autocast")  # autocast caches only the casts of leaf tensors needing grad
        cfg = self.ref.config
        self.budgets = sorted(self.ref.budgets)
        self.thresholds = [(float(cfg["thresholds"][m]["easy"]), float(cfg["thresholds"][m]["hard"]))
                           for m in cfg["scheduler"]["modalities"]]

    def call(self, inp, policy):
        """One whole call: -> (action_normalized float32 numpy, budget used)."""
        ref = self.ref
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.precision == "autocast"):
            length = inp["text"].shape[0]
            text_mask = inp.get("text_mask", np.ones(length, np.float32))
            context_mask = np.concatenate([(text_mask != 0).astype(np.uint8), np.ones(1, np.uint8)])
            state_n = ref.normalize_state(inp["state"])
            pro = ref.prologue(inp["text"], context_mask, state_n, inp["obs_latent"])
            preview = ref.u(inp["noise"], 1.0, 0.0, pro)
            if policy == "adaptive":
                with torch.autocast("cpu", enabled=False):  # the scheduler is float32 in every precision
                    risk, benefit = ref.scheduler(preview[1].float(), preview[0].float(), state_n, inp["text"],
                                                  text_mask)
                k = select_budget(risk.float().numpy(), benefit.float().numpy(), self.budgets, self.thresholds)
            else:
                k = policy
            action_n, _, _, _ = ref.rollout(inp["noise"], k, pro, preview=preview)
            ref.denormalize_action(action_n)  # part of the call, as infer_action returns robot units
        return action_n.float().numpy(), k

    def time_calls(self, inputs, policies, warmup):
        """Per policy: (step ms, call ms, budgets used) over inputs[warmup:]. The policies take turns on each input,
        so that a burst of load from other tenants falls on every row alike."""
        out = {p: ([], [], []) for p in policies}
        for i, inp in enumerate(inputs):
            for policy in policies:
                self.ref.step_ms.clear()
                start = time.perf_counter()
                _, k = self.call(inp, policy)
                total = (time.perf_counter() - start) * 1e3
                if i < warmup:
                    continue
                step_ms, call_ms, budgets = out[policy]
                call_ms.append(total)
                step_ms += self.ref.step_ms
                budgets.append(k)
        return out

    def probe_threads(self, inp, candidates):
        """Median step time of a K = 4 call per torch.set_num_threads value (after one warm-up call)."""
        out = {}
        for n in candidates:
            torch.set_num_threads(n)
            self.call(inp, 4)
            self.ref.step_ms.clear()
            self.call(inp, 4)
            out[n] = float(np.median(self.ref.step_ms))
        return out


def percentiles(v):
    v = np.sort(np.asarray(v, dtype=np.float64))
    rank = lambda p: float(v[min(len(v) - 1, max(0, int(np.ceil(p * len(v))) - 1))])  # nearest rank, as wam bench
    return {"p50": rank(0.5), "p90": rank(0.9), "max": float(v[-1])}


def check(name, got, want, atol, rtol):
    """atol: a number, or "Fs" for F x max |want|."""
    got, want = got.astype(np.float64), want.astype(np.float64)
    scale = float(np.abs(want).max())
    atol = float(atol[:-1]) * scale if atol.endswith("s") else float(atol)
    diff = np.abs(got - want)
    bad = diff > atol + rtol * np.abs(want)
    l2 = float(np.linalg.norm(got - want) / max(np.linalg.norm(want), 1e-30))
    print(f"torch_peer: check {name}: max |torch - ours| = {diff.max():.3g}, relative L2 {l2:.2g}, max |ours| = "
          f"{scale:.3g} (tolerance {atol:.3g} + {rtol:g}|ours|)", file=sys.stderr)
    if bad.any():
        raise SystemExit(f"torch_peer: check {name} FAILED: {int(bad.sum())} of {bad.size} action values differ "
                         f"beyond tolerance (max {diff.max():.3g}); not timing a peer that computes something else")
    return float(diff.max())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("export_dir")
    ap.add_argument("--inputs", required=True, help="comma-separated `wam run` output files, one per seed")
    ap.add_argument("--precision", choices=sorted(PRECISIONS), default="fp32")
    ap.add_argument("--budgets", default="1,4,10")
    ap.add_argument("--adaptive", action="store_true", help="also time the adaptive policy")
    ap.add_argument("--warmup", type=int, default=1, help="the first W inputs are untimed warm-up calls")
    ap.add_argument("--threads", default="auto", help="torch.set_num_threads: N, or auto (tries 1 .. --max-threads)")
    ap.add_argument("--max-threads", type=int, default=2)
    ap.add_argument("--check", default="", help="POLICY:FILE:ATOL:RTOL,... (POLICY = K or adaptive@I)")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)

    paths = [p for p in args.inputs.split(",") if p]
    if len(paths) <= args.warmup:
        raise SystemExit(f"torch_peer: --inputs: {len(paths)} files for {args.warmup} warm-up calls: none left to time")
    inputs = [read_inputs(p) for p in paths]
    budgets = [int(k) for k in args.budgets.split(",") if k]

    start = time.perf_counter()
    peer = Peer(args.export_dir, args.precision)
    load_s = time.perf_counter() - start
    print(f"torch_peer: {args.precision}: loaded {args.export_dir} in {load_s:.1f} s", file=sys.stderr)

    checks = {}
    for item in [c for c in args.check.split(",") if c]:
        try:
            policy, path, atol, rtol = item.rsplit(":", 3)
            float(atol[:-1] if atol.endswith("s") else atol)
            rtol = float(rtol)
            index = int(policy.split("@")[1]) if policy.startswith("adaptive@") else 0
            policy = "adaptive" if policy.startswith("adaptive@") else int(policy)
        except (ValueError, IndexError):
            raise SystemExit(f"torch_peer: --check: '{item}' is not POLICY:FILE:ATOL:RTOL")
        ours = read_outputs(path)
        got, k = peer.call(inputs[index], policy)
        name = f"{policy if policy == 'adaptive' else f'fixed:{policy}'} on input {index} vs {os.path.basename(path)}"
        if k != int(ours["budget"][0]):
            raise SystemExit(f"torch_peer: check {name} FAILED: the peer chose K* = {k}, ours {int(ours['budget'][0])}")
        checks[name] = check(name, got, ours["action_normalized"], atol, rtol)

    probe = {}
    if args.threads == "auto":
        probe = peer.probe_threads(inputs[0], list(range(1, args.max_threads + 1)))
        threads = min(probe, key=probe.get)
        print(f"torch_peer: {args.precision}: median step ms by torch.set_num_threads: "
              f"{ {n: round(v, 2) for n, v in probe.items()} } -> {threads}", file=sys.stderr)
    else:
        threads = int(args.threads)
    torch.set_num_threads(threads)

    rows = []
    policies = list(budgets) + (["adaptive"] if args.adaptive else [])
    timed = peer.time_calls(inputs, policies, args.warmup)
    for policy in policies:
        step_ms, call_ms, used = timed[policy]
        row = {"policy": policy if policy == "adaptive" else f"fixed:{policy}", "step_ms": percentiles(step_ms),
               "call_ms": percentiles(call_ms), "calls": len(call_ms), "steps": len(step_ms)}
        if policy == "adaptive":
            row["budgets"] = used
            row["mean_budget"] = float(np.mean(used))
        rows.append(row)
        print(f"torch_peer: {args.precision} {row['policy']:<9} step p50 {row['step_ms']['p50']:9.2f} ms   "
              f"call p50 {row['call_ms']['p50']:9.2f} ms" + (f"   K* {used}" if policy == "adaptive" else ""),
              file=sys.stderr)

    out = {"impl": "torch-" + args.precision, "precision": args.precision, "torch": torch.__version__,
           "torch_threads": threads, "thread_probe_step_ms": {str(k): v for k, v in probe.items()},
           "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE", "(auto)"), "load_s": load_s,
           "checks": checks, "rows": rows}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
