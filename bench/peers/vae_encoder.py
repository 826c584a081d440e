#!/usr/bin/python3
"""The engine's Wan2.2 VAE encoder beside PyTorch's: upstream's encoder timed at the real width, in the same run.

    /usr/bin/python3 bench/peers/vae_encoder.py [--threads 2] [--calls 5] [--warmup 1]
                                                [--rows fp32,bf16,fp32:2d,engine:f32,engine:bf16]
                                                [--canvases robotwin,libero] [--skip ROW@CANVAS,...] [--seed 0]
                                                [--wam build/tools/wam] [--workdir DIR] [--profile] [--json OUT.json]

The PyTorch model is tests/reference/upstream_wan_vae.py (upstream FastWAM 45d8e14's VideoVAE38_ encoder restated
with its modules; equal to upstream's own module in float64), at the real width: dim 160, z 48, random weights
(make_state_dict, --seed), one frame, as FastWAM's infer_action encodes its observation:
- RoboTwin canvas 384 x 320 (H x W): 200.0 GFLOP of useful work (../shared/specs/pixels.md 1.5);
- LIBERO canvas 224 x 448: 163.2 GFLOP.
A row is PRECISION[:FORM] (PyTorch) or engine:DTYPE:
- fp32 / bf16: the module in float32 / bfloat16 (upstream deploys the VAE in the model's torch_dtype, bf16);
- FORM 3d (default): upstream's modules as they run, CausalConv3d over the two zero frames in front of the one
  real frame (so a 3x3x3 conv executes 3x the useful multiply-adds: 571 / 466 GFLOP executed); 2d: the same math as
  plain 2D convolutions (upstream_wan_vae.encode_2d, pixels.md 1.2), what a CPU implementation would run.
- engine:f32 / engine:bf16 (need --wam): the engine on a bundle converted with `wam convert --vae --dtype f32|bf16`
  from ONE VAE file holding the PyTorch rows' weights (F32). One call = one `wam encode BUNDLE --images ... --json
  --threads N` subprocess, timed by the encoder_ms it reports (the encoder plan alone: its weights are in memory,
  the bundle is prefaulted at load); the canvas it builds from the camera images first is canvas_ms, reported
  beside it; the subprocess's wall time (load included) is kept in the JSON.
GFLOP/s is the useful figure (200.0 or 163.2 GFLOP per call) over the median; `exec` the 3D modules' executed
multiply-adds (counted with hooks on the warm-up call) over the median.

The bundles (--wam): an engine bundle needs an export with the task's canvas and video.in_dim 48, and only
`wam synth`'s base and full presets have in_dim 48; base is the smaller. Per task: `wam synth --family fastwam
--preset base --teacher-only --dtype bf16 [--task libero] -o EXPORT` (the DiT's weights are not used here;
--teacher-only leaves out the adapter and scheduler it would not use either), the VAE file written once from the
same make_state_dict weights, `wam convert EXPORT --vae VAE -o TASK-DTYPE.wamb --dtype DTYPE`, then the export is
deleted. The bundles are 8.2 GB (f32) and 4.1 GB (bf16) each: they live in --workdir (kept, and reused by the
next run when their stamp matches: seed, dim, z, task, dtype) or, without it, in a temporary directory removed at
the end. With --wam the camera images are random PNGs at the real cameras' sizes (RoboTwin 3 x 240 x 320, LIBERO
2 x 256 x 256), and EVERY row encodes their canvas (Pillow's, upstream_canvas.config_canvas of the bundle's
observation.canvas); without it the PyTorch rows encode random canvases.

Before timing:
- each PyTorch row's latent on a 64 x 96 canvas (same weights) is checked against float64: fp32 within
  1e-5 + 1e-4 |b| elementwise; bf16, whose every op (activations, norms, softmax) runs in bfloat16 as in upstream's
  bf16 module, within a relative L2 error of 0.25 (measured: 0.16 for 3d, 0.13 for 2d; far looser than an engine
  with bf16 weights and fp32 activations): a peer computing something else is off by order 1;
- each engine row's output on the REAL canvas: its canvas equal to Pillow's byte for byte, its obs_latent against
  upstream's encoder in float64 on that canvas (encode_2d in float64, equal to the 3D modules within 1e-12):
  engine:f32 within 1e-5 + 1e-4 |b| elementwise (the worst ratio to that bar is reported; --f32-gate loosens
  the stop), engine:bf16 within the bars of the engine's own tests (tests/reference/vae_end_to_end_test.py):
  |a - b| <= 0.03 max|b| elementwise and a relative L2 error <= 0.02.
A failure stops the run. The rows take turns call by call (round robin: warm-up calls first, then the timed
ones), so that a drift of the host falls on every row alike. torch.set_num_threads(--threads); the engine gets
--threads N. --skip ROW@CANVAS leaves one (row, canvas) pair out (e.g. bf16:3d@libero, ~100 s a call here).

--profile: after the timing, one profiled call per engine bundle (`wam run BUNDLE --images ... --policy fixed:1
--json --trace T`) and the encoder plan's time split by op kind (the profile's plan_steps of plan `encoder`).
"""

import argparse
import collections
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "tests", "reference"))
import safetensors_io  # noqa: E402
import upstream_canvas  # noqa: E402
import upstream_wan_vae as uv  # noqa: E402

CANVASES = {"robotwin": (384, 320, 200.0), "libero": (224, 448, 163.2)}  # H, W, pixels.md 1.5 GFLOP
CAMERAS = {"robotwin": [(240, 320)] * 3, "libero": [(256, 256)] * 2}  # the real cameras' frames (H, W)
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
DIM, Z = 160, 48
# bf16 rows run every op in bfloat16 (activations too, as upstream's bf16 module): measured here against float64 on
# these random weights, a relative L2 error of 0.16 (3d) and 0.13 (2d); the bar only catches a peer computing
# something else (that is of order 1).
BF16_L2_BAR = 0.25
# The engine's bars (tests/reference/vae_end_to_end_test.py): fp32 elementwise, bf16 bundles scale and L2.
ATOL, RTOL = 1e-5, 1e-4
ENGINE_BF16_SCALE_BAR, ENGINE_BF16_L2_BAR = 0.03, 0.02


def percentile(values, p):
    v = sorted(values)
    return v[min(len(v) - 1, max(0, int(np.ceil(p * len(v))) - 1))]  # nearest rank, as wam bench


def run(cmd, what):
    p = subprocess.run([str(c) for c in cmd], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if p.returncode != 0:
        raise SystemExit(f"vae_encoder: {what}: `{' '.join(map(str, cmd))}` failed (exit {p.returncode}): "
                         f"{p.stderr.strip()[-600:]}")
    return p.stdout


class Row:
    """A PyTorch row."""
    engine = False

    def __init__(self, spec, sd32):
        precision, _, form = spec.partition(":")
        form = form or "3d"
        self.name, self.precision, self.form, self.dtype = spec if ":" in spec else f"{spec}:3d", precision, form, \
            DTYPES[precision]
        self.scale = uv.latent_scale(uv.LATENT_MEAN, uv.LATENT_STD)
        if form == "3d":
            self.model = uv.build(sd32, self.dtype)
        else:
            self.sd = {k: v.to(self.dtype) for k, v in sd32.items()}
        self.times = {}     # canvas -> [ms]
        self.executed = {}  # canvas -> executed MACs (3d)

    def encode(self, pixels):
        """pixels: float32 [3, H, W] tensor -> latent [48, 1, h, w] in the row's dtype."""
        with torch.no_grad():
            if self.form == "3d":
                return self.model.encode(pixels.to(self.dtype)[None, :, None], self.scale)[0]
            return uv.encode_2d(pixels.to(self.dtype), self.sd, uv.LATENT_MEAN, uv.LATENT_STD)

    def call(self, c, pixels, first):
        """One call (the first with the MAC-counting hooks of a 3d row) -> its ms."""
        t0 = time.perf_counter()
        if first and self.form == "3d":
            self.executed[c] = self.count(pixels)
        else:
            self.encode(pixels)
        return (time.perf_counter() - t0) * 1e3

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


class EngineRow:
    """engine:f32 / engine:bf16: `wam encode` subprocesses on the bundles of each canvas."""
    engine = True
    form = "engine"

    def __init__(self, spec, wam, threads):
        self.name, self.precision = spec, spec.partition(":")[2]
        self.wam, self.threads = wam, threads
        self.bundles, self.images, self.out = {}, {}, {}  # canvas -> bundle, image paths, output file
        self.times, self.canvas_ms, self.wall_ms, self.executed = {}, {}, {}, {}
        self.encoder_flops, self.checks, self.profile = {}, {}, {}

    def encode_json(self, c):
        cmd = [self.wam, "encode", self.bundles[c], "--images", ",".join(self.images[c]), "-o", self.out[c], "--json",
               "--threads", self.threads]
        t0 = time.perf_counter()
        j = json.loads(run(cmd, f"{self.name} {c}"))
        return j, (time.perf_counter() - t0) * 1e3

    def call(self, c, pixels, first):
        j, wall = self.encode_json(c)
        self.canvas_ms.setdefault(c, []).append(j["canvas_ms"])
        self.wall_ms.setdefault(c, []).append(wall)
        self.encoder_flops[c] = j["encoder_flops"]
        return j["encoder_ms"]


def check(rows, sd32, seed):
    """Each PyTorch row against float64 on a small canvas; exits 1 on a failure."""
    rng = np.random.default_rng(seed + 1)
    u8 = rng.integers(0, 256, (64, 96, 3)).astype(np.uint8)
    pixels = torch.from_numpy(u8).permute(2, 0, 1).to(torch.float32) * (2.0 / 255.0) - 1.0
    ref = uv.encode_image(uv.build({k: v.double() for k, v in sd32.items()}), pixels.numpy(), uv.LATENT_MEAN,
                          uv.LATENT_STD)
    for row in rows:
        got = row.encode(pixels).to(torch.float64)
        d = (got - ref).abs()
        if row.precision == "fp32":
            worst = float((d / (ATOL + RTOL * ref.abs())).max())
            ok, what = worst <= 1.0, f"worst {worst:.3f} of 1e-5 + 1e-4|b|"
        else:
            l2 = float(torch.linalg.norm(got - ref) / torch.linalg.norm(ref))
            ok, what = l2 <= BF16_L2_BAR, (f"relative L2 {l2:.3f} (bar {BF16_L2_BAR}), max |a - b| = "
                                           f"{float(d.max() / ref.abs().max()):.3f} max|b|")
        print(f"vae_encoder: check {row.name} at 64 x 96 vs float64: {what}", file=sys.stderr, flush=True)
        if not ok:
            raise SystemExit(f"vae_encoder: check {row.name} FAILED: not timing a peer that computes something else")


# ---------------------------------------------------------------- the engine's bundles

def stamp_of(task, dtype, seed):
    return {"seed": seed, "dim": DIM, "z": Z, "task": task, "dtype": dtype, "synth": "base --teacher-only --dtype bf16"}


def make_bundles(wam, work, tasks, dtypes, sd32, seed):
    """-> {task: (config.json's observation section, {dtype: bundle path})}, building what is missing."""
    log = lambda s: print(f"vae_encoder: {s}", file=sys.stderr, flush=True)
    vae = os.path.join(work, f"vae-d{DIM}-z{Z}-s{seed}.safetensors")
    out = {}
    for task in tasks:
        config_path = os.path.join(work, f"{task}-config.json")
        bundles, missing = {}, []
        for dtype in dtypes:
            path = os.path.join(work, f"{task}-{dtype}.wamb")
            bundles[dtype] = path
            try:
                with open(path + ".stamp.json") as f:
                    fresh = json.load(f) == stamp_of(task, dtype, seed) and os.path.exists(path) and \
                        os.path.exists(config_path)
            except (OSError, ValueError):
                fresh = False
            if not fresh:
                missing.append(dtype)
        if missing:
            if not os.path.exists(vae):
                tensors = [(k, v.numpy()) for k, v in sd32.items()]
                safetensors_io.write(vae, tensors, metadata={"format": "pt"}, dtypes={k: "F32" for k, _ in tensors})
                log(f"wrote {vae} (dim {DIM}, z {Z}, seed {seed}, F32: the PyTorch rows' weights)")
            export = os.path.join(work, f"{task}-export")
            shutil.rmtree(export, ignore_errors=True)
            t0 = time.perf_counter()
            cmd = [wam, "synth", "--family", "fastwam", "--preset", "base", "--teacher-only", "--dtype", "bf16",
                   "--task", task, "-o", export]
            run(cmd, "synth")
            with open(os.path.join(export, "config.json")) as f:
                config = json.load(f)
            h, w, _ = CANVASES[task]
            canvas = config["observation"]["canvas"]
            if config["video"]["in_dim"] != Z or (canvas["height"], canvas["width"]) != (h, w):
                raise SystemExit(f"vae_encoder: {export}: video.in_dim {config['video']['in_dim']}, canvas "
                                 f"{canvas['height']} x {canvas['width']}: expected {Z} and {h} x {w}")
            shutil.copy(os.path.join(export, "config.json"), config_path)
            log(f"{' '.join(map(str, cmd))}: {time.perf_counter() - t0:.0f} s")
            for dtype in missing:
                t0 = time.perf_counter()
                cmd = [wam, "convert", export, "--vae", vae, "-o", bundles[dtype], "--dtype", dtype, "--force"]
                run(cmd, "convert")
                with open(bundles[dtype] + ".stamp.json", "w") as f:
                    json.dump(stamp_of(task, dtype, seed), f)
                log(f"{' '.join(map(str, cmd))}: {time.perf_counter() - t0:.0f} s, "
                    f"{os.path.getsize(bundles[dtype]) / 1e9:.1f} GB")
            shutil.rmtree(export)  # 3.9 GB; the bundles hold what the rows need
        with open(config_path) as f:
            config = json.load(f)
        out[task] = (config["observation"], bundles)
    if os.path.exists(vae):
        os.remove(vae)  # 0.6 GB; written again from the seed when a bundle is rebuilt
    return out


def camera_images(work, task, seed):
    """Random RGB PNGs at the task's camera sizes (noise over smooth structure) -> (paths, frames)."""
    from PIL import Image
    rng = np.random.default_rng(seed + 10 + list(CANVASES).index(task))
    paths, frames = [], []
    for i, (h, w) in enumerate(CAMERAS[task]):
        y, x = np.mgrid[0:h, 0:w]
        base = np.stack([x * 255 // (w - 1), y * 255 // (h - 1), (x + 2 * y) % 256], axis=-1)
        frame = np.clip(base + rng.integers(-60, 61, (h, w, 3)), 0, 255).astype(np.uint8)
        path = os.path.join(work, f"{task}-camera{i}.png")
        Image.fromarray(frame, mode="RGB").save(path)
        paths.append(path)
        frames.append(frame)
    return paths, frames


def check_engine(rows, canvases, refs, f32_gate):
    """Each engine row's canvas and obs_latent on the real canvas (one untimed call each); exits 1 on a failure."""
    for row in rows:
        for c in canvases:
            if (row.name, c) in refs["skip"]:
                continue
            row.encode_json(c)
            tensors, _ = safetensors_io.read(row.out[c])
            canvas, ref = refs["canvas"][c], refs["latent"][c]
            got = tensors["obs_latent"].astype(np.float64)
            if not np.array_equal(tensors["canvas"], canvas):
                raise SystemExit(f"vae_encoder: check {row.name} {c} FAILED: its canvas differs from Pillow's in "
                                 f"{int((tensors['canvas'] != canvas).sum())} bytes")
            if got.shape != ref.shape:
                raise SystemExit(f"vae_encoder: check {row.name} {c} FAILED: obs_latent {got.shape}, expected "
                                 f"{ref.shape}")
            d = np.abs(got - ref)
            ratio = float((d / (ATOL + RTOL * np.abs(ref))).max())
            rel_max = float(d.max() / np.abs(ref).max())
            rel_l2 = float(np.linalg.norm(got - ref) / np.linalg.norm(ref))
            if row.precision == "f32":
                ok = ratio <= f32_gate
                what = f"worst {ratio:.3f} of 1e-5 + 1e-4|b| ({'within' if ratio <= 1 else 'BEYOND'} the fp32 bar)"
            else:
                ok = rel_max <= ENGINE_BF16_SCALE_BAR and rel_l2 <= ENGINE_BF16_L2_BAR
                what = (f"max |a - b| = {rel_max:.4f} max|b| (bar {ENGINE_BF16_SCALE_BAR}), relative L2 {rel_l2:.4f} "
                        f"(bar {ENGINE_BF16_L2_BAR})")
            row.checks[c] = {"canvas_equal": True, "fp32_bar_ratio": ratio, "max_rel": rel_max, "rel_l2": rel_l2}
            print(f"vae_encoder: check {row.name} {c} {CANVASES[c][0]} x {CANVASES[c][1]} vs float64: canvas equals "
                  f"Pillow's; obs_latent {what}", file=sys.stderr, flush=True)
            if not ok:
                raise SystemExit(f"vae_encoder: check {row.name} {c} FAILED: not timing an engine that computes "
                                 f"something else")


def profile_engine(row, c, work):
    """One `wam run --images --trace` call: the encoder plan's ms per op kind."""
    trace = os.path.join(work, f"trace-{row.precision}-{c}.json")
    out = os.path.join(work, f"run-{row.precision}-{c}.safetensors")
    j = json.loads(run([row.wam, "run", row.bundles[c], "--images", ",".join(row.images[c]), "--policy", "fixed:1",
                        "--json", "--trace", trace, "-o", out, "--threads", row.threads], f"profile {row.name} {c}"))
    for p in (trace, out):
        os.remove(p)
    ops = collections.OrderedDict()
    for s in j["profile"]["plan_steps"]:
        if s["plan"] != "encoder":
            continue
        o = ops.setdefault(s["op"], {"ms": 0.0, "flops": 0, "count": 0, "steps": []})
        o["ms"] += s["total_ms"]
        o["flops"] += s["flops"]
        o["count"] += s["count"]
        o["steps"].append(s["name"])
    total = sum(o["ms"] for o in ops.values())
    return {"encoder_ms": j["encoder_ms"], "canvas_ms": j["canvas_ms"], "ops_total_ms": total,
            "ops": {k: {"ms": v["ms"], "share": v["ms"] / total, "count": v["count"], "flops": v["flops"],
                        "gflops": v["flops"] / (v["ms"] * 1e6) if v["ms"] > 0 else 0.0}
                    for k, v in sorted(ops.items(), key=lambda kv: -kv[1]["ms"])}}


def cpu_mhz():
    try:
        with open("/proc/cpuinfo") as f:
            return [float(l.split(":")[1]) for l in f if l.startswith("cpu MHz")]
    except OSError:
        return []


def probe_rates(gemm_bench):
    """bench/gemm_bench's probe/clock, probe/fma_f32 and probe/dpbf16 (GHz, GFLOP/s per core; dpbf16 is absent or
    0 on a host without AVX512_BF16), or None when there is no such binary."""
    if not gemm_bench or not os.path.exists(gemm_bench):
        return None
    out = subprocess.run([gemm_bench, "--benchmark_filter=^probe/", "--benchmark_format=json"], check=True,
                         capture_output=True, text=True).stdout
    rates = {}
    for b in json.loads(out)["benchmarks"]:
        name = b["name"].split("/")[1]
        rates[name] = b.get("ghz") if name == "clock" else b.get("gflops")
    return rates if rates.get("fma_f32") else None


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            return next((l.split(":", 1)[1].strip() for l in f if l.startswith("model name")), platform.processor())
    except OSError:
        return platform.processor()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads and the engine's --threads (2)")
    ap.add_argument("--calls", type=int, default=5, help="timed calls per row and canvas (default 5)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed calls first, per row and canvas (default 1)")
    ap.add_argument("--rows", default="fp32,bf16",
                    help="PRECISION[:FORM],... (fp32|bf16, 3d|2d; default 3d) and engine:f32, engine:bf16")
    ap.add_argument("--canvases", default="robotwin,libero")
    ap.add_argument("--skip", default="", help="ROW@CANVAS,... pairs not to run, e.g. bf16:3d@libero")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--wam", help="the wam binary (needed by engine rows)")
    ap.add_argument("--workdir", help="where the engine's bundles are built and kept (reused when fresh); default: "
                                      "a temporary directory, removed at the end")
    ap.add_argument("--f32-gate", type=float, default=1.0,
                    help="engine:f32 stops the run beyond this multiple of 1e-5 + 1e-4|b| (default 1: the bar)")
    ap.add_argument("--profile", action="store_true", help="profile one call per engine row and canvas")
    ap.add_argument("--probe", help="bench/gemm_bench, whose probes measure the cores' FMA and bf16 dot-product "
                                    "rates (default: the one beside --wam's build)")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)
    if args.calls < 1 or args.warmup < 1:
        raise SystemExit("vae_encoder: --calls and --warmup must be at least 1 (the warm-up call counts the MACs)")
    canvases = [c for c in args.canvases.split(",") if c]
    for c in canvases:
        if c not in CANVASES:
            raise SystemExit(f"vae_encoder: --canvases: {c!r} is not robotwin or libero")
    specs = [s if ":" in s or s.startswith("engine") else f"{s}:3d" for s in args.rows.split(",") if s]
    for s in specs:
        p, _, f = s.partition(":")
        if not ((p in DTYPES and f in ("3d", "2d")) or (p == "engine" and f in ("f32", "bf16"))):
            raise SystemExit(f"vae_encoder: --rows: {s!r} is not PRECISION[:FORM] (fp32|bf16, 3d|2d) or "
                             f"engine:f32|bf16")
    skip = set()
    for pair in [p for p in args.skip.split(",") if p]:
        r, _, c = pair.partition("@")
        r = r if ":" in r or r.startswith("engine") else f"{r}:3d"
        if r not in specs or c not in canvases:
            raise SystemExit(f"vae_encoder: --skip: {pair!r} is not ROW@CANVAS of the rows and canvases run")
        skip.add((r, c))
    if any(s.startswith("engine") for s in specs) and not args.wam:
        raise SystemExit("vae_encoder: --rows engine:...: needs --wam PATH/TO/wam")
    torch.set_num_threads(args.threads)
    torch.set_grad_enabled(False)
    start = time.perf_counter()
    load_start = os.getloadavg()

    sd32 = uv.make_state_dict(DIM, Z, args.seed)
    rows = [EngineRow(s, args.wam, args.threads) if s.startswith("engine") else Row(s, sd32) for s in specs]
    torch_rows = [r for r in rows if not r.engine]
    engine_rows = [r for r in rows if r.engine]
    check(torch_rows, sd32, args.seed)

    pixels = {}
    work = temporary = None
    refs = {"skip": skip, "canvas": {}, "latent": {}}
    try:
        if engine_rows:
            work = args.workdir or tempfile.mkdtemp(prefix="vae-encoder-bench-")
            temporary = None if args.workdir else work
            os.makedirs(work, exist_ok=True)
            built = make_bundles(args.wam, work, canvases, sorted({r.precision for r in engine_rows}), sd32, args.seed)
            sd64 = {k: v.double() for k, v in sd32.items()}
            for c in canvases:
                section, bundles = built[c]
                paths, frames = camera_images(work, c, args.seed)
                canvas = upstream_canvas.config_canvas(section["canvas"], frames)
                refs["canvas"][c] = canvas
                pixels[c] = torch.from_numpy(upstream_canvas.pixels(canvas))
                t0 = time.perf_counter()
                refs["latent"][c] = uv.encode_2d(pixels[c].double(), sd64, section["latent_mean"],
                                                 section["latent_std"]).numpy()
                print(f"vae_encoder: float64 reference for {c}: {time.perf_counter() - t0:.0f} s", file=sys.stderr,
                      flush=True)
                for row in engine_rows:
                    row.bundles[c], row.images[c] = bundles[row.precision], paths
                    row.out[c] = os.path.join(work, f"out-{row.precision}-{c}.safetensors")
            del sd64
            check_engine(engine_rows, canvases, refs, args.f32_gate)
        else:
            rng = np.random.default_rng(args.seed)
            for c in canvases:
                h, w, _ = CANVASES[c]
                u8 = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
                pixels[c] = torch.from_numpy(u8).permute(2, 0, 1).to(torch.float32) * (2.0 / 255.0) - 1.0

        pairs = [(row, c) for row in rows for c in canvases if (row.name, c) not in skip]
        total = (args.warmup + args.calls) * len(pairs)
        done = 0
        for i in range(args.warmup + args.calls):  # round robin: each pass runs every (row, canvas) once
            for row, c in pairs:
                ms = row.call(c, pixels[c], first=i == 0)
                done += 1
                if i >= args.warmup:
                    row.times.setdefault(c, []).append(ms)
                extra = f" (canvas {row.canvas_ms[c][-1]:.1f} ms, process {row.wall_ms[c][-1]:.0f} ms)" if row.engine \
                    else ""
                print(f"vae_encoder: [{done}/{total}] {row.name} {c} {'warm-up' if i < args.warmup else 'timed'} "
                      f"{ms:.0f} ms{extra}", file=sys.stderr, flush=True)
        if args.profile:
            for row in engine_rows:
                for c in canvases:
                    if (row.name, c) not in skip:
                        row.profile[c] = profile_engine(row, c, work)
    finally:
        for row in engine_rows:
            for p in row.out.values():
                if os.path.exists(p):
                    os.remove(p)
        if temporary:
            shutil.rmtree(temporary, ignore_errors=True)

    elapsed = time.perf_counter() - start
    load_end = os.getloadavg()
    results = []
    print(f"\nWan2.2 VAE encoder (upstream's, restated; dim {DIM}, z {Z}, one frame), PyTorch {torch.__version__}"
          f"{' and the engine' if engine_rows else ''}, {args.threads} threads, {args.calls} timed calls per row "
          f"after {args.warmup} warm-up, round robin; {cpu_model()}")
    print(f"{'row':<12} {'canvas':<17} {'median ms':>10} {'p90 ms':>10} {'GFLOP/s':>8} {'exec GFLOP/s':>13} "
          f"{'canvas ms':>10}")
    median = {}
    for row in rows:
        for c in canvases:
            if (row.name, c) in skip:
                continue
            h, w, gflop = CANVASES[c]
            t = row.times[c]
            med, p90 = float(np.median(t)), float(percentile(t, 0.9))
            median[(row.name, c)] = med
            executed = 2 * row.executed[c] / 1e9 if c in row.executed else gflop
            r = {"row": row.name, "precision": row.precision, "form": row.form, "canvas": c, "height": h, "width": w,
                 "calls_ms": t, "median_ms": med, "p90_ms": p90, "useful_gflop": gflop,
                 "gflops": gflop / (med / 1e3), "executed_gflop": executed, "executed_gflops": executed / (med / 1e3)}
            if row.engine:
                r.update({"canvas_ms": row.canvas_ms[c][args.warmup:], "process_ms": row.wall_ms[c][args.warmup:],
                          "encoder_flops": row.encoder_flops[c], "check": row.checks.get(c),
                          "canvas_median_ms": float(np.median(row.canvas_ms[c][args.warmup:])),
                          "bundle": os.path.basename(row.bundles[c])})
                if c in row.profile:
                    r["profile"] = row.profile[c]
            results.append(r)
            canvas_col = f"{r['canvas_median_ms']:.1f}" if row.engine else "-"
            print(f"{row.name:<12} {c + f' {h}x{w}':<17} {med:>10.0f} {p90:>10.0f} {r['gflops']:>8.1f} "
                  f"{r['executed_gflops']:>13.1f} {canvas_col:>10}")
    print(f"(GFLOP/s: pixels.md's useful 200.0 / 163.2 GFLOP per call over the median; exec: what the 3D modules "
          f"execute; engine rows: encoder_ms of `wam encode`, canvas ms beside it; total run {elapsed:.0f} s; load "
          f"average {load_start[0]:.1f} at the start, {load_end[0]:.1f} at the end)")
    ratios = []
    for eng, peer in (("engine:f32", "fp32:3d"), ("engine:f32", "fp32:2d"), ("engine:bf16", "bf16:3d"),
                      ("engine:bf16", "bf16:2d"), ("engine:bf16", "fp32:2d")):
        for c in canvases:
            if (eng, c) in median and (peer, c) in median:
                ratios.append({"engine": eng, "peer": peer, "canvas": c,
                               "speedup": median[(peer, c)] / median[(eng, c)]})
    if ratios:
        print("\nengine / PyTorch (PyTorch's median over the engine's: how many times faster)")
        for r in ratios:
            print(f"  {r['engine']:<12} vs {r['peer']:<8} {r['canvas']:<9} {r['speedup']:6.2f}x")
    for row in engine_rows:
        for c, p in row.profile.items():
            print(f"\nprofile {row.name} {c}: encoder plan {p['ops_total_ms']:.0f} ms over its ops "
                  f"(wam run --images --trace; the call's encoder_ms {p['encoder_ms']:.0f})")
            for op, o in p["ops"].items():
                print(f"  {op:<12} {o['ms']:8.1f} ms {100 * o['share']:5.1f}%  x{o['count']:<3} {o['gflops']:7.1f} "
                      f"GFLOP/s")
    mhz = cpu_mhz()
    probe = probe_rates(args.probe or (os.path.join(os.path.dirname(args.wam), "..", "bench", "gemm_bench")
                                       if args.wam else None))
    if probe:
        # The cores' measured rates (bench/gemm_bench's probes: one core, thread CPU time, best of a few tries)
        # times the threads: what the f32 rows are against (FMA) and the bf16 rows (vdpbf16ps, where the host
        # has it; else the FMA rate, which the bf16-weight kernels then run at).
        fma = probe["fma_f32"] * args.threads
        dot = (probe.get("dpbf16") or probe["fma_f32"]) * args.threads
        print(f"\nmeasured (gemm_bench probes): clock {probe['clock']:.2f} GHz, fp32 FMA {fma:.1f} GFLOP/s and bf16 "
              f"dot product {dot:.1f} GFLOP/s on {args.threads} cores (/proc/cpuinfo says {mhz[0] if mhz else 0:.0f} MHz)")
        for r in results:
            if r["form"] == "engine":
                rate, name = (dot, "bf16 dot-product") if r["row"].endswith("bf16") else (fma, "fp32 FMA")
                print(f"  {r['row']:<12} {r['canvas']:<9} {r['gflops']:6.1f} GFLOP/s = {r['gflops'] / rate:.2f} of the "
                      f"{name} rate")
    else:
        print("\nno gemm_bench (--probe) to measure the cores' rates: no fraction of peak printed")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"impl": "vae-encoder", "torch": torch.__version__, "threads": args.threads,
                       "calls": args.calls, "warmup": args.warmup, "host": platform.node(), "cpu": cpu_model(),
                       "cpu_mhz": mhz, "probe": probe, "loadavg_start": load_start, "loadavg_end": load_end, "skip": sorted(f"{r}@{c}" for r, c in skip), "elapsed_s": elapsed,
                       "rows": results, "ratios": ratios}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
