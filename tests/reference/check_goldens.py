#!/usr/bin/python3
"""Regenerates the goldens into a temporary directory and checks they equal the committed ones.

Usage: check_goldens.py WAM_BINARY GOLDEN_DIR

For each committed golden file it synthesizes the export the file names in its metadata (`export`,
`export_seed`, and `export_task`, robotwin when absent) with WAM_BINARY, reruns make_goldens.py with the same input seed (for the gate golden, format
`anystep-gate-golden`: reruns gate_reference.py with its seed; for the motus goldens, format `anystep-motus-goldens`:
`wam synth --family motus` and make_motus_goldens.py), and compares: the same tensor
names, dtypes, shapes and metadata, and values equal within 1e-7 + 1e-6 |b| (float64 PyTorch may differ in the
last bits between BLAS builds and CPUs; anything larger means the goldens are stale: run scripts/make-goldens).
Metadata values that are JSON are compared as JSON, their non-integer numbers (such as gate_cases' raw metrics,
computed from those float64 results) within the same tolerance; everything else in them must be equal.
"""
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import safetensors_io  # noqa: E402


def _close(a, b):
    """JSON values: integers, strings, booleans and null equal; other numbers within the tensors' tolerance."""
    if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None:
        return a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        if isinstance(a, int) and isinstance(b, int):
            return a == b
        return abs(a - b) <= 1e-7 + 1e-6 * abs(b)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    return a == b


def metadata_differences(fresh, committed):
    """The metadata keys whose values differ (see the module docstring), sorted."""
    keys = []
    for key in sorted(set(fresh) | set(committed)):
        if key not in fresh or key not in committed:
            keys.append(key)
            continue
        a, b = fresh[key], committed[key]
        if a == b:
            continue
        try:
            same = _close(json.loads(a), json.loads(b))
        except ValueError:  # plain strings (format, notes, export)
            same = False
        if not same:
            keys.append(key)
    return keys


def main():
    wam, golden_dir = sys.argv[1], sys.argv[2]
    here = os.path.dirname(os.path.abspath(__file__))
    files = sorted(f for f in os.listdir(golden_dir) if f.endswith(".safetensors"))
    if not files:
        sys.exit(f"{golden_dir}: no golden files")
    failures = []
    for name in files:
        committed, meta = safetensors_io.read(os.path.join(golden_dir, name))
        with tempfile.TemporaryDirectory() as tmp:
            fresh_path = os.path.join(tmp, name)
            if meta.get("format") == "anystep-gate-golden":  # the gate metrics: numpy only, no export
                subprocess.run([sys.executable, os.path.join(here, "gate_reference.py"), fresh_path,
                                "--seed", meta["seed"]], check=True, stdout=subprocess.DEVNULL)
            elif meta.get("format") == "anystep-motus-goldens":  # the motus family (make_motus_goldens.py)
                export = os.path.join(tmp, "export")
                subprocess.run([wam, "synth", "--family", "motus", "--preset", meta["export"], "--seed", meta["export_seed"],
                                "-o", export], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                subprocess.run([sys.executable, os.path.join(here, "make_motus_goldens.py"), export, fresh_path,
                                "--seed", meta["seed"]], check=True, stdout=subprocess.DEVNULL)
            else:
                export = os.path.join(tmp, "export")
                task = meta.get("export_task", "robotwin")  # the goldens from before `--task` have no such key
                subprocess.run([wam, "synth", "--preset", meta["export"], "--task", task, "--seed", meta["export_seed"],
                                "-o", export],
                               check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                subprocess.run([sys.executable, os.path.join(here, "make_goldens.py"), export, fresh_path,
                                "--seed", meta["seed"]], check=True, stdout=subprocess.DEVNULL)
            fresh, fresh_meta = safetensors_io.read(fresh_path)
        differing = metadata_differences(fresh_meta, meta)
        if differing:
            failures.append(f"{name}: metadata differs: {differing}")
        if sorted(fresh) != sorted(committed):
            failures.append(f"{name}: tensor names differ: {sorted(set(fresh) ^ set(committed))}")
            continue
        for key in committed:
            a, b = fresh[key], committed[key]
            if a.dtype != b.dtype or a.shape != b.shape:
                failures.append(f"{name}: {key}: {a.dtype}{a.shape} vs committed {b.dtype}{b.shape}")
            elif not np.all(np.abs(a.astype(np.float64) - b.astype(np.float64)) <= 1e-7 + 1e-6 * np.abs(b.astype(np.float64))):
                worst = float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))))
                failures.append(f"{name}: {key}: regenerated values differ (max |diff| {worst:.3e})")
        print(f"{name}: {len(committed)} tensors regenerated and compared")
    if failures:
        print("\n".join(failures), file=sys.stderr)
        print("the goldens are stale: regenerate with scripts/make-goldens", file=sys.stderr)
        sys.exit(1)
    print("goldens reproducible")


if __name__ == "__main__":
    main()
