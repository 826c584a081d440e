"""Translating upstream's <ckpt>_dataset_stats.json into the engine's stats.json (spec 1.3 and 4.3).

Upstream (src/fastwam/datasets/lerobot/utils/normalizer.py, SingleFieldLinearNormalizer) normalizes
    forward  (the state):  clamp(x * scale + offset, -5, 5)        backward (the action): (x - offset) / scale
with, from the file's stats[group]["default"]["global_*"] arrays (use_stepwise_action_norm: False):
    z-score              scale = 1 / (std + 1e-8)        offset = -mean / (std + 1e-8)
    min/max              scale = 2 / (max - min)         offset = -1 - scale * min
    min/max, range<1e-4  scale = 1                       offset = -min
    q01/q99              as min/max with q01 / q99
    "lo/hi" (constants)  as min/max with min = lo, max = hi for every dimension (upstream's NormMode const form)
The engine computes (x - mean) / (std + 1e-8) and a * (std + 1e-8) + mean, which equals these exactly with
    z-score: mean = global_mean, std = global_std
    min/max: mean = (max + min) / 2, std = (max - min) / 2 - 1e-8;  range < 1e-4: mean = min, std = 1 - 1e-8
Every number is first rounded to float32, as upstream's load_dataset_stats_from_json does (a no-op on the files
upstream writes, whose numbers are float32 values), then the translation is computed in float64. The range < 1e-4
branch is decided as upstream decides it: on float32 tensors (float32 max - min compared with float32 1e-4).
"""

import json
import math

import numpy as np

from .common import Refusal, warn

STD_REG = 1e-8     # SingleFieldLinearNormalizer.std_reg
RANGE_TOL = 1e-4   # SingleFieldLinearNormalizer.range_tol
# Named modes -> the global_* keys they read (the low key, the high key; or mean and std for z-score).
MODES = {"z-score": ("global_mean", "global_std"), "min/max": ("global_min", "global_max"),
         "q01/q99": ("global_q01", "global_q99")}
GROUPS = (("state", "context.proprio_dim"), ("action", "action.action_dim"))


def parse_mode(mode, source):
    """-> ("z-score" | "range", keys, constants). Refuses a mode the engine cannot express; `source` says where
    the mode came from."""
    if mode in MODES:
        return ("z-score" if mode == "z-score" else "range"), MODES[mode], None
    parts = mode.split("/") if isinstance(mode, str) else []
    if len(parts) == 2:
        try:
            lo, hi = float(parts[0]), float(parts[1])
        except ValueError:
            lo = hi = None
        if lo is not None and math.isfinite(lo) and math.isfinite(hi):
            return "range", (), (lo, hi)
    raise Refusal(f"stats mode {mode!r} ({source}): not one the engine can express (z-score, min/max, q01/q99 or "
                  f"constant bounds 'lo/hi'; upstream's normalizer.py NormMode)")


def _read_json(path):
    def strict_pairs(pairs):
        out = {}
        for k, v in pairs:
            if k in out:
                raise Refusal(f"{path}: key {k!r} appears twice in one object")
            out[k] = v
        return out

    # NaN / Infinity (Python's json.dump writes them) are read as floats; the arrays the mode uses are then
    # refused naming their JSON path.

    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise Refusal(f"{path}: cannot read: {e.strerror or e}") from None
    try:
        return json.loads(raw.decode("utf-8"), object_pairs_hook=strict_pairs)
    except UnicodeDecodeError as e:
        raise Refusal(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise Refusal(f"{path}: not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None


def _array(path, group, key, size):
    """group[key] as a float64 array of float32-rounded values; errors name the JSON path."""
    where = f"{path}: {key}"
    if key.split(".")[-1] not in group:
        raise Refusal(f"{where}: missing")
    values = group[key.split(".")[-1]]
    if not isinstance(values, list):
        raise Refusal(f"{where}: expected an array of {size} numbers, got {type(values).__name__}")
    if len(values) != size:
        raise Refusal(f"{where}: expected {size} numbers, got {len(values)}")
    for i, x in enumerate(values):
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise Refusal(f"{where}[{i}]: expected a finite number, got {json.dumps(x)}")
        if not math.isfinite(float(np.float32(x))):
            raise Refusal(f"{where}[{i}]: {x!r} overflows float32 (upstream reads the file as float32)")
    return np.asarray(values, dtype=np.float64).astype(np.float32)


def translate(path, mode, mode_source, sizes):
    """sizes: {"state": P, "action": A}. Returns (stats.json object, the global_* keys read, the dims that took
    the range < 1e-4 branch as "group[i]")."""
    kind, keys, constants = parse_mode(mode, mode_source)
    root = _read_json(path)
    if not isinstance(root, dict):
        raise Refusal(f"{path}: expected an object {{\"state\": ..., \"action\": ...}}, got {type(root).__name__}")
    extra = [k for k in root if k not in ("state", "action", "num_episodes", "num_transition")]
    if extra:
        warn(f"{path}: ignoring top-level key{'s' if len(extra) > 1 else ''} {', '.join(map(repr, extra))}")
    out, narrow = {}, []
    for group, _ in GROUPS:
        size = sizes[group]
        if group not in root:
            raise Refusal(f"{path}: {group}: missing (upstream's stats file has state and action groups)")
        g = root[group]
        if not isinstance(g, dict):
            raise Refusal(f"{path}: {group}: expected an object {{\"default\": {{...}}}}, got {type(g).__name__}")
        # "default" is the shape_meta key of the single merged state / action (configs/data/*.yaml).
        if "default" not in g:
            raise Refusal(f"{path}: {group}.default: missing (the stats of the merged {group}; found "
                          f"{', '.join(map(repr, g)) or 'no keys'})")
        others = [k for k in g if k != "default"]
        if others:
            raise Refusal(f"{path}: {group}: keys other than 'default' ({', '.join(map(repr, others))}): several "
                          f"shape_meta entries, which the engine's single {group} vector cannot express")
        d = g["default"]
        if not isinstance(d, dict):
            raise Refusal(f"{path}: {group}.default: expected an object of global_*/stepwise_* arrays, got "
                          f"{type(d).__name__}")
        prefix = f"{group}.default."
        if kind == "z-score":
            mean = _array(path, d, prefix + keys[0], size).astype(np.float64)
            std = _array(path, d, prefix + keys[1], size).astype(np.float64)
            for i, s in enumerate(std):
                if s < 0:
                    raise Refusal(f"{path}: {prefix}{keys[1]}[{i}]: a standard deviation cannot be negative, got "
                                  f"{float(s)!r}")
        else:
            if constants is None:
                lo32 = _array(path, d, prefix + keys[0], size)
                hi32 = _array(path, d, prefix + keys[1], size)
            else:
                lo32 = np.full(size, constants[0], dtype=np.float32)
                hi32 = np.full(size, constants[1], dtype=np.float32)
            ignore = (hi32 - lo32) < np.float32(RANGE_TOL)  # float32, as upstream's `input_range < self.range_tol`
            lo, hi = lo32.astype(np.float64), hi32.astype(np.float64)
            mean = np.where(ignore, lo, (hi + lo) / 2)
            std = np.where(ignore, 1.0 - STD_REG, (hi - lo) / 2 - STD_REG)
            narrow += [f"{group}[{i}]" for i in np.nonzero(ignore)[0]]
        out[group] = {"mean": [float(x) for x in mean], "std": [float(x) for x in std]}
    return out, list(keys), narrow


def stats_json_text(stats):
    """stats.json text: Python's float repr is the shortest string that reads back to the same double (at most
    17 significant digits), so no precision is lost."""
    return json.dumps(stats, indent=2) + "\n"
