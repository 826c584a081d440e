"""Label files (docs/labels.md; runtime/label_file.h writes them) read with numpy, and the targets made of them.

A label file is safetensors: features.<group> F32 [N, dim], kappa_dir / kappa_rel F32 [N, M], benefit F32
[N, B, M], noise F32 [N, H, A], sample_id I64 [N]; __metadata__ wam.format "anystep-wam-labels", "config",
"labels" (its feature_groups, budgets, modalities), "samples", "model".
"""
import json
import struct

import numpy as np

from fastwam_import.common import Refusal

FORMAT = "anystep-wam-labels"
_DTYPES = {"F32": np.dtype("<f4"), "I64": np.dtype("<i8")}


def read_safetensors(path):
    """(tensors {name: numpy array}, metadata) of a safetensors file of F32 and I64 tensors."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise Refusal(f"{path}: cannot read: {e.strerror or e}") from None
    if len(data) < 8:
        raise Refusal(f"{path}: not a safetensors file (shorter than its 8-byte header length)")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8:
        raise Refusal(f"{path}: not a safetensors file (header length {n} beyond the file)")
    try:
        header = json.loads(data[8:8 + n].decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise Refusal(f"{path}: not a safetensors file (its header is not JSON: {e})") from None
    meta = header.pop("__metadata__", {}) or {}
    tensors, base = {}, 8 + n
    for name, e in header.items():
        if e.get("dtype") not in _DTYPES:
            raise Refusal(f"{path}: tensor {name!r}: dtype {e.get('dtype')}, a label file holds F32 and I64 only")
        begin, end = e["data_offsets"]
        tensors[name] = np.frombuffer(data, dtype=_DTYPES[e["dtype"]], count=(end - begin) // _DTYPES[e["dtype"]].itemsize,
                                      offset=base + begin).reshape(e["shape"])
    return tensors, meta


class Labels:
    """A label file's arrays and what its metadata says: groups [(name, dim)], budgets, modalities, config."""

    def __init__(self, path):
        tensors, meta = read_safetensors(path)
        if meta.get("wam.format") != FORMAT:
            raise Refusal(f"{path}: not a label file (__metadata__ wam.format is {meta.get('wam.format')!r}, "
                          f"expected {FORMAT!r}; wam label writes them)")
        if "shard" in meta:
            raise Refusal(f"{path}: is shard {meta['shard']} of a run; join the shards first (wam label merge)")
        try:
            labels = json.loads(meta["labels"])
            self.config = json.loads(meta["config"])
            self.model = json.loads(meta["model"])
            self.groups = [(g, int(d)) for g, d in labels["feature_groups"]]
            self.budgets = list(labels["budgets"])
            self.modalities = list(labels["modalities"])
        except (KeyError, ValueError, TypeError) as e:
            raise Refusal(f"{path}: __metadata__: a field is missing or malformed ({e})") from None
        self.path = path
        n = tensors["sample_id"].shape[0] if "sample_id" in tensors else None
        need = {f"features.{g}": (n, d) for g, d in self.groups}
        m, b = len(self.modalities), len(self.budgets)
        need.update({"kappa_dir": (n, m), "kappa_rel": (n, m), "benefit": (n, b, m)})
        for name, shape in need.items():
            if name not in tensors or tuple(tensors[name].shape) != shape:
                got = tuple(tensors[name].shape) if name in tensors else "absent"
                raise Refusal(f"{path}: tensor {name!r}: expected shape {list(shape)}, got {got}")
        self.features = {g: tensors[f"features.{g}"].astype(np.float64) for g, _ in self.groups}
        self.kappa_dir = tensors["kappa_dir"].astype(np.float64)
        self.kappa_rel = tensors["kappa_rel"].astype(np.float64)
        self.benefit = tensors["benefit"].astype(np.float64)
        self.count = n
        if n < 2:
            raise Refusal(f"{path}: {n} samples; training needs at least 2 (one held out)")


def percentile_ranks(train, values):
    """F(x) = (#{train < x} + #{train <= x}) / (2 n) per column: the training set's empirical percentile
    mapping to [0, 1] (ties at their mid-rank), applied to `values` [N, M]."""
    out = np.empty_like(values, dtype=np.float64)
    for m in range(values.shape[1]):
        ref = np.sort(train[:, m])
        below = np.searchsorted(ref, values[:, m], side="left")
        at_or_below = np.searchsorted(ref, values[:, m], side="right")
        out[:, m] = (below + at_or_below) / (2.0 * len(ref))
    return out


def risk_targets(labels, train_rows, rows):
    """rho_m = (F_dir(kappa_dir) + F_rel(kappa_rel)) / 2 with F from the training rows (paper Sec. 3.2)."""
    return 0.5 * (percentile_ranks(labels.kappa_dir[train_rows], labels.kappa_dir[rows])
                  + percentile_ranks(labels.kappa_rel[train_rows], labels.kappa_rel[rows]))
