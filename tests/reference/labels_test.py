#!/usr/bin/python3
"""`wam label` against the paper's formulas in float64 PyTorch (labels_reference.py), ctest `labels_pytorch`.

Usage: labels_test.py --wam WAM

For tiny and small students and a tiny teacher-only model: `wam synth`, `wam convert --keep-lora` (fp32), a
data folder of three samples (noise given; noise left out, so the label file's own is used; a text mask with
invalid tokens), `wam label`, then every label recomputed on the same model and noise: the features, kappa_dir,
kappa_rel and S_K of every budget within the fp32 tolerance 1e-5 + 1e-4 |b|, S_K in [0, 1], and the noise of
the samples that gave one equal to theirs. For K = 1 the reference uses nothing but the preview and the
teacher's endpoint (eq:budget_benefit's first interval alone), so its agreement checks that the engine does too.
Prints the worst |a - b| / (1e-5 + 1e-4 |b|) of each tensor.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import fastwam_reference as fr  # noqa: E402
import labels_reference  # noqa: E402
import safetensors_io  # noqa: E402

ATOL, RTOL = 1e-5, 1e-4
CASES = [("tiny", False, 50), ("small", False, 20), ("tiny", True, 30)]  # preset, teacher-only, reference steps


def run(cmd):
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout}{r.stderr}")
    return r


def write_samples(config, directory, rng):
    """Three samples; returns {name: the tensors written}."""
    a, c = config["action"], config
    shapes = {"noise": (a["horizon"], a["action_dim"]), "text": (c["context"]["text_len"], a["text_dim"]),
              "state": (c["context"]["proprio_dim"],),
              "obs_latent": (c["video"]["in_dim"], 1, c["observation"]["latent_h"], c["observation"]["latent_w"])}
    samples = {}
    for name, drop_noise, masked in [("a.safetensors", False, False), ("b.safetensors", True, False), ("c.safetensors", False, True)]:
        t = {k: rng.standard_normal(s).astype(np.float32) for k, s in shapes.items()}
        if drop_noise:
            del t["noise"]
        if masked:
            mask = np.ones(shapes["text"][0], dtype=np.float32)
            mask[-max(1, shapes["text"][0] // 4):] = 0
            t["text_mask"] = mask
        safetensors_io.write(os.path.join(directory, name), t)
        samples[name] = t
    return samples


def check_case(wam, tmp, preset, teacher_only, steps):
    label = f"{preset}{' teacher-only' if teacher_only else ''}"
    export, bundle, data, out = (os.path.join(tmp, f"{label}-{x}".replace(" ", "-")) for x in ("export", "m.wamb", "data", "l.safetensors"))
    run([wam, "synth", "--preset", preset, "-o", export] + (["--teacher-only"] if teacher_only else []))
    run([wam, "convert", export, "--keep-lora", "-o", bundle])
    os.makedirs(data)
    with open(os.path.join(export, "config.json")) as f:
        config = json.load(f)
    samples = write_samples(config, data, np.random.default_rng(7))
    run([wam, "label", bundle, "--data", data, "-o", out, "--reference-steps", str(steps)])
    labels, meta = safetensors_io.read(out)
    names = json.loads(meta["samples"])
    assert names == sorted(samples), names
    ref = fr.FastWAMReference(export)
    worst = {}
    for row, name in enumerate(names):
        s = samples[name]
        noise = labels["noise"][row]
        if "noise" in s:
            assert np.array_equal(noise, s["noise"]), f"{label} {name}: the label file's noise is not the sample's"
        mask = s.get("text_mask", np.ones(s["text"].shape[0], dtype=np.float32))
        expected = labels_reference.label_sample(ref, noise, s["text"], mask, s["state"], s["obs_latent"], steps)
        for key, want in expected.items():
            got = torch.as_tensor(labels[key][row].astype(np.float64))
            want = want.reshape(got.shape)
            ratio = float(((got - want).abs() / (ATOL + RTOL * want.abs())).max())
            worst[key] = max(worst.get(key, 0.0), ratio)
        b = labels["benefit"][row]
        assert (b >= 0).all() and (b <= 1).all(), f"{label} {name}: S_K outside [0, 1]: {b.ravel()}"
    print(f"{label}: {len(names)} samples, {steps} reference steps; worst |a - b| / ({ATOL} + {RTOL} |b|): "
          + ", ".join(f"{k} {v:.3f}" for k, v in sorted(worst.items())))
    bad = {k: v for k, v in worst.items() if not v <= 1.0}
    if bad:
        raise SystemExit(f"{label}: out of tolerance: {bad}")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--wam", required=True)
    args = p.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        for preset, teacher_only, steps in CASES:
            check_case(args.wam, tmp, preset, teacher_only, steps)
    print("labels_test: every label within the fp32 tolerance")


if __name__ == "__main__":
    main()
