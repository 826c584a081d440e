#!/usr/bin/python3
"""End to end: camera images through `wam encode` / `wam run --images` (the canvas and the Wan2.2 VAE encoder)
against upstream's Pillow canvas and upstream's encoder restated in float64 (upstream_wan_vae.py).

    /usr/bin/python3 tests/reference/vae_end_to_end_test.py --wam WAM [--workdir DIR] [--keep]
                                                            [--tasks robotwin,libero]

The CLI it drives (../shared/specs/pixels.md section 4; the exact fragments asserted are in CONTRACT below):
    wam synth --family fastwam --preset tiny [--task libero] -o EXPORT
    wam convert EXPORT --vae VAE.safetensors -o M.wamb --dtype f32|bf16
    wam encode M.wamb --images P1,P2[,P3] -o OUT.safetensors        OUT: canvas U8 [H, W, 3], obs_latent F32 [z, 1, h, w]
    wam run M.wamb --images P1,... -o R.safetensors --seed S        R also holds canvas and obs_latent
    wam run M.wamb --inputs R.safetensors -o R2.safetensors         replays R's call bitwise

0. upstream_wan_vae.self_check: the 2D restatement of pixels.md 1.2 equals the 3D modules within 1e-12 (float64).
1. For each task (robotwin: the tiny preset's 64 x 96 canvas of 3 cameras; libero: upstream's 224 x 448 canvas of
   2 rotated, cover-cropped cameras), z = the export's video.in_dim (8):
   - VAE files from upstream_wan_vae.make_state_dict in 4 variants: F32 and BF16 tensors, names with and without
     `model.`, two of them also holding decoder / conv2 tensors (ignored); widths 16 (robotwin) and 8 (libero);
   - each converted into an f32 and a bf16 bundle (`wam convert --vae`);
   - random PNGs of several sizes per camera; `wam encode`; OUT.canvas must equal the canvas Pillow builds
     (upstream_canvas.config_canvas, and for libero upstream's own deployment code libero_canvas) byte for byte;
     OUT.obs_latent is compared with the float64 upstream encode of the canvas' float32 pixels u8 * (2/255) - 1,
     using the VAE file's own values (a BF16 file's bf16 values) and the config's latent_mean / latent_std:
       f32 bundle:  |a - b| <= 1e-5 + 1e-4 |b| elementwise (the worst ratio to that bar is reported);
       bf16 bundle: |a - b| <= BF16_SCALE_TOL * max|b| elementwise and ||a - b|| <= BF16_L2_TOL ||b|| (below).
2. Errors, each exit code 1 with one `wam: error: ...` line naming the problem: a wrong image count, a 16-bit
   PNG, `wam encode` on a bundle converted without --vae, a VAE file with a missing tensor and with a misshapen
   one (the message names the tensor, prefixed file or not; no bundle is left), z != in_dim, and `wam run
   --images` with obs_latent also given in --inputs.
3. Replay: `wam run M --images ... -o R`, then `wam run M --inputs R -o R2`: equal actions bit for bit; R's
   canvas and obs_latent equal `wam encode`'s bit for bit.
4. The whole call from pixels and words: `wam run M --images ... --instruction TASK --text-cache DIR` equals the
   call given `wam encode`'s latent and the cache entry's embeddings as tensors (`--inputs`), bit for bit.

The bf16 tolerance (measured, not guessed): PyTorch emulations of a bf16 bundle against float64, on these tiny
models and at the real width (dim 160, z 48, 64 x 96), seeds 0-3: with bf16-rounded weights only, max |a - b| up
to 0.0079 max|b|; with bf16 weights AND every conv input rounded to bf16 (as an AVX512_BF16 dot product sees it),
up to 0.0124 max|b| and a relative L2 error up to 0.0089 (0.0068 at dim 160: the error does not grow with the
width, each conv adds ~2^-9 relative rounding and some 25 of them chain). The bars are 2.4x (max) and 2.2x (L2)
those worst cases, to leave room for the engine rounding at other points than the emulation; this test prints the
emulation's figure beside the engine's for every case. Elementwise-relative bars do not fit bf16: a latent value
near 0 carries the absolute error of the activations it came from (the emulation's worst |a - b| / |b| over
|b| > 0.5 is 0.056). First run against the engine (the integrator's build of 2026-12-22): fp32 bundles at most 0.24
of the fp32 bar; bf16 bundles at most 0.0089 max|b| and a relative L2 of 0.0087, beside the emulation's 0.0100 /
0.0099 on the same cases; 239 checks in 44 s.

Exit 0 when every check passed; the last line is `N passed, M failed`.
"""

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import torch
from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import safetensors_io  # noqa: E402
import upstream_canvas  # noqa: E402
import upstream_wan_vae as uv  # noqa: E402
from tally import Tally  # noqa: E402

ATOL, RTOL = 1e-5, 1e-4            # the project's fp32 bar
BF16_SCALE_TOL = 0.03              # bf16 bundle: |a - b| <= 0.03 max|b| elementwise
BF16_L2_TOL = 0.02                 # bf16 bundle: ||a - b|| <= 0.02 ||b||

# What the test expects of the CLI beyond exit codes: fragments of the one `wam: error: ...` line (case-sensitive
# unless marked), and the output tensors. Kept here, in one place, for the integrator.
CONTRACT = {
    "encode_outputs": {"canvas": "U8", "obs_latent": "F32"},       # at least these, shapes [H, W, 3], [z, 1, h, w]
    "wrong_count": ["--images", "expected"],                       # and the count expected, e.g. "expected 3 images"
    "sixteen_bit": ["16-bit"],                                      # and the file's name
    "no_encoder": ["encoder|VAE|vae"],                              # any of these (the bundle has no VAE encoder)
    "missing_tensor": ["encoder.middle.1.proj.weight"],             # the tensor, as named in the file or unprefixed
    "misshapen_tensor": ["encoder.downsamples.1.downsamples.0.shortcut.weight"],
    "z_mismatch": ["in_dim"],                                       # z (from encoder.head.2) vs video.in_dim
    "latent_twice": ["obs_latent"],                                 # --images with obs_latent also in --inputs
}

def run(cmd):
    """-> (exit code, stdout, stderr)."""
    p = subprocess.run([str(c) for c in cmd], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return p.returncode, p.stdout, p.stderr


def refused(tally, cmd, fragments, what, must_not_exist=None):
    """Checks exit code 1 with exactly one `wam: error:` line containing every fragment ("a|b" = any of them,
    case-insensitive)."""
    rc, out, err = run(cmd)
    lines = [l for l in err.splitlines() if l.startswith("wam: error: ")]
    line = lines[0] if len(lines) == 1 else None
    missing = []
    for f in fragments:
        options = f.split("|")
        text = line or ""
        if len(options) > 1:
            ok = any(o.lower() in text.lower() for o in options)
        else:
            ok = f in text
        if not ok:
            missing.append(f)
    ok = rc == 1 and line is not None and not missing and "Traceback" not in err
    if must_not_exist is not None and os.path.exists(must_not_exist):
        ok = False
        missing.append(f"{must_not_exist} must not be written")
    detail = line if line is not None else f"stderr: {err.strip()[-300:]!r}"
    tally.check(ok, f"{what}: exit {rc}; {detail}" + (f"  (missing: {missing})" if missing else ""))


# ---------------------------------------------------------------- fixtures

def synth(wam, out, task):
    cmd = [wam, "synth", "--family", "fastwam", "--preset", "tiny", "-o", out]
    if task != "robotwin":
        cmd += ["--task", task]
    rc, _, err = run(cmd)
    if rc != 0:
        raise SystemExit(f"vae_end_to_end_test: {' '.join(map(str, cmd))} failed: {err.strip()}")
    path = os.path.join(out, "config.json")
    with open(path) as f:
        config = json.load(f)
    obs = config["observation"]
    if obs.get("encoder") != "wan2.2-vae" or len(obs.get("latent_mean", [])) != config["video"]["in_dim"]:
        raise SystemExit(f"vae_end_to_end_test: {path}: wam synth wrote no observation.encoder / latent_mean / latent_std")
    return config


def write_vae(path, sd, dtype, prefixed, unused_extra=None):
    """sd: OrderedDict of float32 tensors (upstream names); dtype "F32" or "BF16"."""
    items = list(sd.items()) + list((unused_extra or {}).items())
    tensors = [(("model." if prefixed else "") + k, v.numpy()) for k, v in items]
    safetensors_io.write(path, tensors, metadata={"format": "pt"},
                         dtypes={name: dtype for name, _ in tensors})


def random_frames(rng, sizes):
    """RGB u8 frames; noise over smooth structure so both the resize and the convs see detail."""
    frames = []
    for h, w in sizes:
        y, x = np.mgrid[0:h, 0:w]
        base = np.stack([x * 255 // max(w - 1, 1), y * 255 // max(h - 1, 1), (x + 2 * y) % 256], axis=-1)
        noise = rng.integers(-60, 61, (h, w, 3))
        frames.append(np.clip(base + noise, 0, 255).astype(np.uint8))
    return frames


def save_pngs(directory, tag, frames):
    paths = []
    for i, frame in enumerate(frames):
        path = os.path.join(directory, f"{tag}-{i}.png")
        Image.fromarray(frame, mode="RGB").save(path)
        paths.append(path)
    return paths


def read_pngs(paths):
    out = []
    for p in paths:
        with Image.open(p) as im:
            out.append(np.asarray(im.convert("RGB")))
    return out


def emulate_bf16(sd64, pixels, mean, std):
    """A bf16 bundle as PyTorch would compute it: bf16-rounded weights, every conv input rounded to bf16, float32
    elsewhere (for the report beside the engine's figure)."""
    rbf = lambda t: t.to(torch.bfloat16).to(torch.float32)
    model = uv.build({k: rbf(v.to(torch.float32)) for k, v in sd64.items()}, torch.float32)
    hooks = [m.register_forward_pre_hook(lambda mod, inp: tuple(rbf(i) if i is not None else None for i in inp))
             for m in model.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Conv3d))]
    try:
        return uv.encode_image(model, pixels, mean, std).to(torch.float64)
    finally:
        for h in hooks:
            h.remove()


def compare(got, want):
    """-> (worst ratio to the fp32 bar, max |a - b| / max|b|, relative L2)."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    d = np.abs(got - want)
    ratio = float((d / (ATOL + RTOL * np.abs(want))).max())
    scale = float(np.abs(want).max())
    return ratio, float(d.max()) / scale, float(np.linalg.norm(got - want) / np.linalg.norm(want))


# ---------------------------------------------------------------- the test

TASKS = {
    # dim of the synthetic VAE, the camera image sizes (H, W) per image set
    "robotwin": {"dim": 16, "image_sets": [[(240, 320), (240, 320), (240, 320)], [(37, 53), (128, 160), (5, 301)],
                                           [(1, 1), (480, 640), (17, 9)]]},
    "libero": {"dim": 8, "image_sets": [[(256, 256), (256, 256)], [(200, 300), (301, 199)]]},
}
VARIANTS = [  # (name, VAE dtype, `model.` prefix, decoder / conv2 tensors too)
    ("F32", "F32", False, False),
    ("BF16+model.+decoder", "BF16", True, True),
    ("F32+model.+decoder", "F32", True, True),
    ("BF16", "BF16", False, False),
]


def task_cases(tally, wam, work, task, seed, summary):
    spec = TASKS[task]
    export = os.path.join(work, f"{task}-export")
    config = synth(wam, export, task)
    obs = config["observation"]
    z = config["video"]["in_dim"]
    section = obs["canvas"]
    mean, std = obs["latent_mean"], obs["latent_std"]
    tally.check(len(mean) == z and len(std) == z, f"{task}: observation.latent_mean / latent_std have in_dim = {z} "
                                                  f"values")
    sd = uv.make_state_dict(spec["dim"], z, seed)
    extra = uv._extra_unused(spec["dim"], z, 2 * spec["dim"])
    gen = torch.Generator().manual_seed(seed + 100)
    extra = {k: torch.randn(s, generator=gen, dtype=torch.float64).to(torch.float32) for k, s in extra.items()}

    rng = np.random.default_rng(seed)
    image_sets = []
    for i, sizes in enumerate(spec["image_sets"]):
        frames = random_frames(rng, sizes)
        paths = save_pngs(work, f"{task}-set{i}", frames)
        frames = read_pngs(paths)  # what the files hold (PNG is lossless: the same bytes)
        want = upstream_canvas.config_canvas(section, frames)
        if task == "libero":  # the config's canvas is upstream's deployment canvas: its own code must agree
            tally.check(np.array_equal(upstream_canvas.libero_canvas(*frames), want),
                        f"{task} set {i}: Pillow canvas from the config == upstream's deployment canvas")
        image_sets.append((paths, sizes, want))

    bundles = {}
    for name, vdtype, prefixed, unused in VARIANTS:
        vae = os.path.join(work, f"{task}-vae-{name.replace('+', '_').replace('.', '')}.safetensors")
        write_vae(vae, sd, vdtype, prefixed, extra if unused else None)
        sd64, dtypes, was_prefixed = uv.load_vae_file(vae)
        assert was_prefixed == prefixed and dtypes == [vdtype]
        model = uv.build(sd64)
        refs = [uv.encode_image(model, upstream_canvas.pixels(want), mean, std).numpy()
                for _, _, want in image_sets]
        emulated = [emulate_bf16(sd64, upstream_canvas.pixels(want), mean, std).numpy() for _, _, want in image_sets]
        for bdtype in ("f32", "bf16"):
            bundle = os.path.join(work, f"{task}-{name.replace('+', '_').replace('.', '')}-{bdtype}.wamb")
            rc, out, err = run([wam, "convert", export, "--vae", vae, "-o", bundle, "--dtype", bdtype])
            label = f"{task} VAE {name} (dim {spec['dim']}, z {z}) -> {bdtype} bundle"
            if not tally.check(rc == 0, f"{label}: wam convert --vae" + ("" if rc == 0 else f": {err.strip()}")):
                continue
            bundles[(name, bdtype)] = bundle
            rc, _, err = run([wam, "inspect", bundle])
            tally.check(rc == 0, f"{label}: wam inspect" + ("" if rc == 0 else f": {err.strip()}"))
            for i, ((paths, sizes, want), ref, emu) in enumerate(zip(image_sets, refs, emulated)):
                tag = f"{label}, images {'/'.join(f'{h}x{w}' for h, w in sizes)}"
                out_path = os.path.join(work, f"enc-{os.path.basename(bundle)}-{i}.safetensors")
                rc, _, err = run([wam, "encode", bundle, "--images", ",".join(paths), "-o", out_path])
                if not tally.check(rc == 0, f"{tag}: wam encode" + ("" if rc == 0 else f": {err.strip()}")):
                    continue
                header = safetensors_io.read_header(out_path)[0]
                tensors, _ = safetensors_io.read(out_path)
                h, w = section["height"], section["width"]
                shapes = {"canvas": ("U8", [h, w, 3]), "obs_latent": ("F32", [z, 1, h // 16, w // 16])}
                got_shapes = {k: (header[k]["dtype"], header[k]["shape"]) for k in shapes if k in header}
                if not tally.check(got_shapes == shapes, f"{tag}: output tensors {got_shapes} (expected {shapes})"):
                    continue
                others = sorted(set(header) - set(shapes))
                if others:
                    tally.info(f"{tag}: the output also holds {others}")
                canvas = tensors["canvas"]
                tally.check(np.array_equal(canvas, want),
                            f"{tag}: canvas equals Pillow's byte for byte ({int((canvas != want).sum())} of "
                            f"{want.size} bytes differ)")
                ratio, rel_max, rel_l2 = compare(tensors["obs_latent"], ref)
                _, emu_max, emu_l2 = compare(emu, ref)
                if bdtype == "f32":
                    tally.check(ratio <= 1.0, f"{tag}: obs_latent within 1e-5 + 1e-4|b| of upstream (float64): worst "
                                              f"{ratio:.3f} of the bar")
                else:
                    tally.check(rel_max <= BF16_SCALE_TOL and rel_l2 <= BF16_L2_TOL,
                                f"{tag}: obs_latent max |a - b| = {rel_max:.4f} max|b| (bar {BF16_SCALE_TOL}), relative "
                                f"L2 {rel_l2:.4f} (bar {BF16_L2_TOL}); PyTorch bf16 emulation {emu_max:.4f} / "
                                f"{emu_l2:.4f}; {ratio:.0f}x the fp32 bar")
                summary.append((task, name, bdtype, ratio, rel_max, rel_l2, emu_max))
    return export, config, sd, extra, image_sets, bundles


def error_cases(tally, wam, work, task, export, config, sd, image_sets, bundles):
    z = config["video"]["in_dim"]
    bundle = bundles.get(("F32", "f32"))
    paths = image_sets[0][0]
    out = os.path.join(work, f"err-{task}.safetensors")
    if bundle is None:
        tally.check(False, f"{task}: no f32 bundle with a VAE to run the error cases on")
        return
    n = len(config["observation"]["canvas"]["cameras"])
    refused(tally, [wam, "encode", bundle, "--images", ",".join(paths[:-1]), "-o", out],
            CONTRACT["wrong_count"] + [f"expected {n}"], f"{task}: wam encode with {n - 1} of {n} images", out)
    refused(tally, [wam, "encode", bundle, "--images", ",".join(paths + paths[:1]), "-o", out],
            CONTRACT["wrong_count"] + [f"expected {n}"], f"{task}: wam encode with {n + 1} images", out)
    deep = os.path.join(work, "deep-16bit.png")
    Image.fromarray(np.full((48, 64), 40000, np.uint16)).save(deep)
    with Image.open(deep) as im:
        assert im.mode in ("I;16", "I"), im.mode
    refused(tally, [wam, "encode", bundle, "--images", ",".join([deep] + paths[1:]), "-o", out],
            CONTRACT["sixteen_bit"] + ["deep-16bit.png"], f"{task}: wam encode with a 16-bit PNG", out)

    plain = os.path.join(work, f"{task}-no-vae.wamb")
    rc, _, err = run([wam, "convert", export, "-o", plain, "--dtype", "f32"])
    if tally.check(rc == 0, f"{task}: wam convert without --vae" + ("" if rc == 0 else f": {err.strip()}")):
        refused(tally, [wam, "encode", plain, "--images", ",".join(paths), "-o", out], CONTRACT["no_encoder"],
                f"{task}: wam encode on a bundle converted without --vae", out)

    for prefixed in (False, True):
        p = "model." if prefixed else ""
        label = "model.-prefixed " if prefixed else ""
        broken = dict(sd)
        del broken["encoder.middle.1.proj.weight"]
        vae = os.path.join(work, f"{task}-missing-{int(prefixed)}.safetensors")
        write_vae(vae, broken, "F32", prefixed)
        target = os.path.join(work, f"{task}-missing-{int(prefixed)}.wamb")
        refused(tally, [wam, "convert", export, "--vae", vae, "-o", target], CONTRACT["missing_tensor"],
                f"{task}: a {label}VAE file without {p}encoder.middle.1.proj.weight", target)
        broken = dict(sd)
        name = "encoder.downsamples.1.downsamples.0.shortcut.weight"
        w = broken[name]
        broken[name] = torch.zeros(w.shape[0], w.shape[1] + 1, *w.shape[2:])
        vae = os.path.join(work, f"{task}-misshapen-{int(prefixed)}.safetensors")
        write_vae(vae, broken, "F32", prefixed)
        target = os.path.join(work, f"{task}-misshapen-{int(prefixed)}.wamb")
        refused(tally, [wam, "convert", export, "--vae", vae, "-o", target], CONTRACT["misshapen_tensor"],
                f"{task}: a {label}VAE file with {p}{name} {list(broken[name].shape)} (expected {list(w.shape)})",
                target)

    dim = int(sd["encoder.conv1.weight"].shape[0])
    other = uv.make_state_dict(dim, 2 * z, seed=7)
    vae = os.path.join(work, f"{task}-z{2 * z}.safetensors")
    write_vae(vae, other, "F32", False)
    target = os.path.join(work, f"{task}-z{2 * z}.wamb")
    refused(tally, [wam, "convert", export, "--vae", vae, "-o", target], CONTRACT["z_mismatch"] + [str(z)],
            f"{task}: a VAE with z = {2 * z} for video.in_dim = {z}", target)

    # --images and obs_latent in --inputs: the latent would come from two places.
    given = os.path.join(work, f"{task}-given-latent.safetensors")
    h, w = config["observation"]["latent_h"], config["observation"]["latent_w"]
    safetensors_io.write(given, {"obs_latent": np.zeros((z, 1, h, w), np.float32)})
    refused(tally, [wam, "run", bundle, "--images", ",".join(paths), "--inputs", given, "-o", out],
            CONTRACT["latent_twice"], f"{task}: wam run --images with obs_latent also in --inputs", out)


def replay_cases(tally, wam, work, task, image_sets, bundles):
    for bdtype in ("f32", "bf16"):
        bundle = bundles.get(("F32", bdtype))
        if bundle is None:
            continue
        paths = image_sets[0][0]
        label = f"{task} {bdtype} bundle"
        r1 = os.path.join(work, f"replay-{task}-{bdtype}-1.safetensors")
        r2 = os.path.join(work, f"replay-{task}-{bdtype}-2.safetensors")
        enc = os.path.join(work, f"replay-{task}-{bdtype}-enc.safetensors")
        rc, _, err = run([wam, "run", bundle, "--images", ",".join(paths), "-o", r1, "--seed", "3"])
        if not tally.check(rc == 0, f"{label}: wam run --images" + ("" if rc == 0 else f": {err.strip()}")):
            continue
        rc, _, err = run([wam, "run", bundle, "--inputs", r1, "-o", r2, "--seed", "4"])
        if not tally.check(rc == 0, f"{label}: wam run --inputs (its own output)" +
                           ("" if rc == 0 else f": {err.strip()}")):
            continue
        a, _ = safetensors_io.read(r1)
        b, _ = safetensors_io.read(r2)
        same = all(k in a and k in b and a[k].dtype == b[k].dtype and np.array_equal(a[k].view(np.uint8),
                                                                                    b[k].view(np.uint8))
                   for k in ("action", "action_normalized"))
        tally.check(same, f"{label}: the replay's action and action_normalized equal the first run's bit for bit")
        tally.check("canvas" in a and "obs_latent" in a, f"{label}: wam run --images writes canvas and obs_latent "
                                                        f"(has {sorted(a)})")
        rc, _, err = run([wam, "encode", bundle, "--images", ",".join(paths), "-o", enc])
        if rc == 0 and "canvas" in a and "obs_latent" in a:
            e, _ = safetensors_io.read(enc)
            tally.check(np.array_equal(e["canvas"], a["canvas"]) and
                        np.array_equal(e["obs_latent"].view(np.uint32), a["obs_latent"].view(np.uint32)),
                        f"{label}: wam run's canvas and obs_latent equal wam encode's bit for bit")
        instruction_case(tally, wam, work, f"{task}-{bdtype}", label, bundle, paths, enc)


def instruction_case(tally, wam, work, tag, label, bundle, paths, encoded):
    """The whole call from pixels and words: `wam run --images ... --instruction TASK --text-cache DIR` equals, bit
    for bit, the call given the images' latent (wam encode's) and the cache entry's embeddings as tensors."""
    with open(os.path.join(work, f"{tag.split('-')[0]}-export", "config.json")) as f:
        config = json.load(f)
    L, D = config["context"]["text_len"], config["action"]["text_dim"]
    instruction = "put the red block in the basket"
    prompt = config["context"]["prompt_template"].replace("{task}", instruction)
    digest = hashlib.sha256(prompt.encode("utf-8")).hexdigest()
    cache = os.path.join(work, f"text-cache-{tag}")
    os.makedirs(cache, exist_ok=True)
    rng = np.random.default_rng(7)
    text = rng.standard_normal((L, D)).astype(np.float32)
    mask = np.zeros(L, np.uint8)
    mask[: L - 3] = 1
    text[L - 3:] = 0  # pad rows zeroed, as upstream feeds them
    safetensors_io.write(os.path.join(cache, f"{digest}.t5_len{L}.wan22ti2v5b.safetensors"),
                         {"text": text, "text_mask": mask}, {"prompt": prompt, "prompt_sha256": digest})
    # The same text as tensors: upcast (exact) and the all-ones mask upstream attends with.
    given = os.path.join(work, f"text-{tag}.safetensors")
    safetensors_io.write(given, {"text": text, "text_mask": np.ones(L, np.uint8)})
    whole = os.path.join(work, f"whole-{tag}.safetensors")
    parts = os.path.join(work, f"parts-{tag}.safetensors")
    rc, _, err = run([wam, "run", bundle, "--images", ",".join(paths), "--instruction", instruction, "--text-cache", cache,
                      "-o", whole, "--seed", "5"])
    if not tally.check(rc == 0, f"{label}: wam run --images --instruction" + ("" if rc == 0 else f": {err.strip()}")):
        return
    enc, _ = safetensors_io.read(encoded)
    latent = os.path.join(work, f"latent-{tag}.safetensors")
    safetensors_io.write(latent, {"obs_latent": enc["obs_latent"]})
    rc, _, err = run([wam, "run", bundle, "--inputs", latent, "--inputs", given, "-o", parts, "--seed", "5"])
    if not tally.check(rc == 0, f"{label}: wam run --inputs latent, text" + ("" if rc == 0 else f": {err.strip()}")):
        return
    a, _ = safetensors_io.read(whole)
    b, _ = safetensors_io.read(parts)
    same = all(np.array_equal(a[k].view(np.uint8), b[k].view(np.uint8)) for k in ("action", "action_normalized", "budget"))
    tally.check(same, f"{label}: --images + --instruction equals the call on wam encode's latent and the entry's text "
                      f"as tensors, bit for bit")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--wam", required=True)
    ap.add_argument("--workdir")
    ap.add_argument("--keep", action="store_true", help="keep the work directory")
    ap.add_argument("--tasks", default="robotwin,libero")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    tally = Tally()

    failures = uv.self_check(dim=8, z_dim=8, sizes=((64, 96), (224, 448)), log=tally.info)
    tally.check(not failures, "upstream_wan_vae self-check (2D restatement == 3D modules within 1e-12, causal "
                              "chunking, tensor set)" + (f": {failures}" if failures else ""))

    work = args.workdir or tempfile.mkdtemp(prefix="vae-e2e-")
    os.makedirs(work, exist_ok=True)
    summary = []
    try:
        for task in [t for t in args.tasks.split(",") if t]:
            export, config, sd, extra, image_sets, bundles = task_cases(tally, args.wam, work, task, args.seed,
                                                                        summary)
            error_cases(tally, args.wam, work, task, export, config, sd, image_sets, bundles)
            replay_cases(tally, args.wam, work, task, image_sets, bundles)
    finally:
        if not args.keep and not args.workdir:
            shutil.rmtree(work, ignore_errors=True)
        elif args.keep:
            print(f"work directory kept: {work}")

    if summary:
        print("\nobs_latent against upstream (float64), worst over the image sets:")
        print(f"{'task':<9} {'VAE file':<22} {'bundle':<6} {'x fp32 bar':>11} {'max|d|/max|b|':>14} {'rel L2':>9} "
              f"{'bf16 emul.':>11}")
        worst = {}
        for task, name, bdtype, ratio, rel_max, rel_l2, emu in summary:
            key = (task, name, bdtype)
            old = worst.get(key, (0, 0, 0, 0))
            worst[key] = tuple(max(x, y) for x, y in zip(old, (ratio, rel_max, rel_l2, emu)))
        for (task, name, bdtype), (ratio, rel_max, rel_l2, emu) in worst.items():
            print(f"{task:<9} {name:<22} {bdtype:<6} {ratio:>11.3f} {rel_max:>14.2e} {rel_l2:>9.2e} "
                  f"{(f'{emu:.2e}' if bdtype == 'bf16' else '-'):>11}")
    print(f"{tally.passed} passed, {tally.failed} failed")
    return 0 if tally.failed == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
