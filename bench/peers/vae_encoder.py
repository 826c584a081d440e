#!/usr/bin/python3
"""The PyTorch peer of the engine's Wan2.2 VAE encoder: upstream's encoder, timed at the real width.

    /usr/bin/python3 bench/peers/vae_encoder.py [--threads 2] [--calls 5] [--warmup 1] [--rows fp32,bf16]
                                                [--canvases robotwin,libero] [--seed 0] [--json OUT.json]

The model is tests/reference/upstream_wan_vae.py (upstream FastWAM 45d8e14's VideoVAE38_ encoder restated with its
modules; equal to upstream's own module in float64), at the real width: dim 160, z 48, random weights
(make_state_dict), one frame, as FastWAM's infer_action encodes its observation:
- RoboTwin canvas 384 x 320 (H x W): 200.0 GFLOP of useful work (../shared/specs/pixels.md 1.5);
- LIBERO canvas 224 x 448: 163.2 GFLOP.
A row is PRECISION[:FORM]:
- fp32 / bf16: the module in float32 / bfloat16 (upstream deploys the VAE in the model's torch_dtype, bf16);
- FORM 3d (default): upstream's modules as they run, CausalConv3d over the two zero frames in front of the one
  real frame (so a 3x3x3 conv executes 3x the useful multiply-adds: 571 / 466 GFLOP executed); 2d: the same math as
  plain 2D convolutions (upstream_wan_vae.encode_2d, pixels.md 1.2), what a CPU implementation would run.
GFLOP/s is the useful figure (200.0 or 163.2 GFLOP per call) over the median; `exec` the 3D modules' executed
multiply-adds (counted with hooks on the warm-up call) over the median.

Before timing, each row's latent on a 64 x 96 canvas (same weights) is checked against float64: fp32 within
1e-5 + 1e-4 |b| elementwise; bf16, whose every op (activations, norms, softmax) runs in bfloat16 as in upstream's
bf16 module, within a relative L2 error of 0.25 (measured: 0.16 for 3d, 0.13 for 2d; far looser than an engine with
bf16 weights and fp32 activations, 0.009): a peer computing something else is off by order 1. A failure stops
the run. The rows take turns call by call (round robin: warm-up calls first, then the timed ones),
so that a drift of the host falls on every row alike. torch.set_num_threads(--threads).
"""

import argparse
import json
import os
import platform
import sys
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "tests", "reference"))
import upstream_wan_vae as uv  # noqa: E402

CANVASES = {"robotwin": (384, 320, 200.0), "libero": (224, 448, 163.2)}  # H, W, pixels.md 1.5 GFLOP
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
DIM, Z = 160, 48
# bf16 rows run every op in bfloat16 (activations too, as upstream's bf16 module): measured here against float64 on
# these random weights, a relative L2 error of 0.16 (3d) and 0.13 (2d); the bar only catches a peer computing
# something else (that is of order 1).
BF16_L2_BAR = 0.25


def percentile(values, p):
    v = sorted(values)
    return v[min(len(v) - 1, max(0, int(np.ceil(p * len(v))) - 1))]  # nearest rank, as wam bench


class Row:
    def __init__(self, spec, sd32, seed):
        precision, _, form = spec.partition(":")
        form = form or "3d"
        if precision not in DTYPES or form not in ("3d", "2d"):
            raise SystemExit(f"vae_encoder: --rows: {spec!r} is not PRECISION[:FORM] with PRECISION fp32|bf16 and "
                             f"FORM 3d|2d")
        self.name, self.precision, self.form, self.dtype = spec if ":" in spec else f"{spec}:3d", precision, form, \
            DTYPES[precision]
        self.scale = uv.latent_scale(uv.LATENT_MEAN, uv.LATENT_STD)
        if form == "3d":
            self.model = uv.build(sd32, self.dtype)
        else:
            self.sd = {k: v.to(self.dtype) for k, v in sd32.items()}
        self.times = {}   # canvas -> [ms]
        self.executed = {}  # canvas -> executed MACs (3d)

    def encode(self, pixels):
        """pixels: float32 [3, H, W] tensor -> latent [48, 1, h, w] in the row's dtype."""
        with torch.no_grad():
            if self.form == "3d":
                return self.model.encode(pixels.to(self.dtype)[None, :, None], self.scale)[0]
            return uv.encode_2d(pixels.to(self.dtype), self.sd, uv.LATENT_MEAN, uv.LATENT_STD)

    def count(self, pixels):
        """One call with MAC-counting hooks on the 3D modules (the warm-up call)."""
        macs = [0]

        def conv_hook(module, inputs, output):
            k = module.weight.shape
            macs[0] += output.numel() * k[1] * int(np.prod(k[2:]))

        def attn_hook(module, inputs, output):
            b, c, t, h, w = inputs[0].shape
            macs[0] += 2 * (h * w) ** 2 * c * b * t

        hooks = [m.register_forward_hook(conv_hook) for m in self.model.modules()
                 if isinstance(m, (torch.nn.Conv2d, torch.nn.Conv3d))]
        hooks += [m.register_forward_hook(attn_hook) for m in self.model.modules() if isinstance(m, uv.AttentionBlock)]
        try:
            self.encode(pixels)
        finally:
            for h in hooks:
                h.remove()
        return macs[0]


def check(rows, sd32, seed):
    """Each row against float64 on a small canvas; exits 1 on a failure."""
    rng = np.random.default_rng(seed + 1)
    u8 = rng.integers(0, 256, (64, 96, 3)).astype(np.uint8)
    pixels = torch.from_numpy(u8).permute(2, 0, 1).to(torch.float32) * (2.0 / 255.0) - 1.0
    ref = uv.encode_image(uv.build({k: v.double() for k, v in sd32.items()}), pixels.numpy(), uv.LATENT_MEAN,
                          uv.LATENT_STD)
    for row in rows:
        got = row.encode(pixels).to(torch.float64)
        d = (got - ref).abs()
        if row.precision == "fp32":
            worst = float((d / (1e-5 + 1e-4 * ref.abs())).max())
            ok, what = worst <= 1.0, f"worst {worst:.3f} of 1e-5 + 1e-4|b|"
        else:
            l2 = float(torch.linalg.norm(got - ref) / torch.linalg.norm(ref))
            ok, what = l2 <= BF16_L2_BAR, (f"relative L2 {l2:.3f} (bar {BF16_L2_BAR}), max |a - b| = "
                                           f"{float(d.max() / ref.abs().max()):.3f} max|b|")
        print(f"vae_encoder: check {row.name} at 64 x 96 vs float64: {what}", file=sys.stderr, flush=True)
        if not ok:
            raise SystemExit(f"vae_encoder: check {row.name} FAILED: not timing a peer that computes something else")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    ap.add_argument("--calls", type=int, default=5, help="timed calls per row and canvas (default 5)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed calls first, per row and canvas (default 1)")
    ap.add_argument("--rows", default="fp32,bf16", help="PRECISION[:FORM],... (fp32|bf16, 3d|2d; default 3d)")
    ap.add_argument("--canvases", default="robotwin,libero")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)
    if args.calls < 1 or args.warmup < 1:
        raise SystemExit("vae_encoder: --calls and --warmup must be at least 1 (the warm-up call counts the MACs)")
    canvases = [c for c in args.canvases.split(",") if c]
    for c in canvases:
        if c not in CANVASES:
            raise SystemExit(f"vae_encoder: --canvases: {c!r} is not robotwin or libero")
    torch.set_num_threads(args.threads)
    torch.set_grad_enabled(False)
    start = time.perf_counter()

    sd32 = uv.make_state_dict(DIM, Z, args.seed)
    rows = [Row(spec, sd32, args.seed) for spec in args.rows.split(",") if spec]
    check(rows, sd32, args.seed)
    rng = np.random.default_rng(args.seed)
    pixels = {}
    for c in canvases:
        h, w, _ = CANVASES[c]
        u8 = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
        pixels[c] = torch.from_numpy(u8).permute(2, 0, 1).to(torch.float32) * (2.0 / 255.0) - 1.0

    total = (args.warmup + args.calls) * len(rows) * len(canvases)
    done = 0
    for i in range(args.warmup + args.calls):  # round robin: each pass runs every (row, canvas) once
        for row in rows:
            for c in canvases:
                t0 = time.perf_counter()
                if i == 0 and row.form == "3d":
                    row.executed[c] = row.count(pixels[c])
                else:
                    row.encode(pixels[c])
                ms = (time.perf_counter() - t0) * 1e3
                done += 1
                if i >= args.warmup:
                    row.times.setdefault(c, []).append(ms)
                print(f"vae_encoder: [{done}/{total}] {row.name} {c} {'warm-up' if i < args.warmup else 'timed'} "
                      f"{ms:.0f} ms", file=sys.stderr, flush=True)

    elapsed = time.perf_counter() - start
    results = []
    print(f"\nWan2.2 VAE encoder (upstream's, restated; dim {DIM}, z {Z}, one frame), PyTorch {torch.__version__}, "
          f"{args.threads} threads, {args.calls} timed calls per row after {args.warmup} warm-up, round robin")
    print(f"{'row':<9} {'canvas':<17} {'median ms':>10} {'p90 ms':>10} {'GFLOP/s':>8} {'exec GFLOP/s':>13}")
    for row in rows:
        for c in canvases:
            h, w, gflop = CANVASES[c]
            t = row.times[c]
            med, p90 = float(np.median(t)), float(percentile(t, 0.9))
            executed = 2 * row.executed[c] / 1e9 if c in row.executed else gflop
            r = {"row": row.name, "precision": row.precision, "form": row.form, "canvas": c, "height": h, "width": w,
                 "calls_ms": t, "median_ms": med, "p90_ms": p90, "useful_gflop": gflop,
                 "gflops": gflop / (med / 1e3), "executed_gflop": executed, "executed_gflops": executed / (med / 1e3)}
            results.append(r)
            print(f"{row.name:<9} {c + f' {h}x{w}':<17} {med:>10.0f} {p90:>10.0f} {r['gflops']:>8.1f} "
                  f"{r['executed_gflops']:>13.1f}")
    print(f"(GFLOP/s: pixels.md's useful 200.0 / 163.2 GFLOP per call over the median; exec: what the 3D modules "
          f"execute; total run {elapsed:.0f} s)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"impl": "torch-vae-encoder", "torch": torch.__version__, "threads": args.threads,
                       "calls": args.calls, "warmup": args.warmup, "host": platform.node(),
                       "processor": platform.processor(), "elapsed_s": elapsed, "rows": results}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
