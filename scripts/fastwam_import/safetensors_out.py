"""A streaming safetensors writer and the HF shard plan.

The format, with every rule the engine's reader enforces (importer/safetensors.cpp, parse_header): an 8-byte
little-endian header length N; N bytes of UTF-8 JSON, one object, followed only by space padding (we pad so the
data section starts at a multiple of 8); then the data. Each tensor entry has exactly dtype, shape and
data_offsets [BEGIN, END] relative to the data section, END - BEGIN = the dtype size x the element count; in
offset order the first tensor begins at 0 and each begins where the previous ends (no gap, no overlap), and the
last ends at the end of the file (no trailing bytes). "__metadata__" maps strings to strings. Names are unique.

The header is built from the shapes alone, then the tensors are written ONE AT A TIME, straight from the tensor's
memory (a bf16 tensor is written as the raw bits of tensor.view(torch.int16): bit-exact, no copy), so the writer
never holds a second copy of the model.
"""

import json
import os
import struct
import sys

import torch

from .common import Refusal, human_bytes, log

# Output dtypes: the safetensors name, the torch dtype the bytes are written as, the element size. u8: a text-cache
# entry's text_mask (text_cache.py), whose file mixes dtypes (each Entry carries its own).
DTYPES = {"bf16": ("BF16", torch.bfloat16, 2), "f32": ("F32", torch.float32, 4), "u8": ("U8", torch.uint8, 1)}
SHARD_NAME = "model-{:05d}-of-{:05d}.safetensors"  # Hugging Face's shard names
INDEX_NAME = "model.safetensors.index.json"


class Entry:
    def __init__(self, name, tensor, dtype):
        self.name = name
        self.tensor = tensor
        self.dtype = dtype
        self.shape = list(tensor.shape)
        count = 1
        for d in self.shape:
            count *= d
        self.nbytes = count * DTYPES[dtype][2]


def plan(tensors, dtype, shard_bytes):
    """[[Entry]] in the given order: one file, or shards as Hugging Face cuts them (a new shard when the next
    tensor would overflow a non-empty one; a tensor larger than the limit gets a shard of its own)."""
    entries = [Entry(n, t, dtype) for n, t in tensors.items()]
    if shard_bytes is None:
        return [entries]
    shards, current, size = [], [], 0
    for e in entries:
        if current and size + e.nbytes > shard_bytes:
            shards.append(current)
            current, size = [], 0
        current.append(e)
        size += e.nbytes
    if current:
        shards.append(current)
    return shards


def header_bytes(entries, dtype, metadata):
    header = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    offset = 0
    for e in entries:
        if e.name in header:
            raise Refusal(f"tensor name {e.name!r} appears twice")
        header[e.name] = {"dtype": DTYPES[e.dtype][0], "shape": e.shape, "data_offsets": [offset, offset + e.nbytes]}
        offset += e.nbytes
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    text += b" " * ((-len(text)) % 8)
    return struct.pack("<Q", len(text)) + text


class Rounding:
    """Counts the tensors whose values the dtype conversion changed (f32 -> bf16, f64 -> f32)."""

    def __init__(self):
        self.names = []


def _raw(tensor, dtype, rounding, name):
    """The tensor's bytes as a C-contiguous numpy array in the output dtype (a view when nothing changes)."""
    target = DTYPES[dtype][1]
    t = tensor.detach()
    if t.dtype != target:
        exact = (t.dtype == torch.bfloat16 or t.dtype == torch.float16) and target == torch.float32
        if not exact:
            rounding.names.append(name)
        t = t.to(target)
    t = t.contiguous()
    if target == torch.bfloat16:
        return t.view(torch.int16).numpy()  # numpy has no bf16: the raw bits
    return t.numpy()


def write_file(path, entries, dtype, metadata, rounding, progress_every=None):
    """Writes one safetensors file, tensor by tensor; fsyncs it."""
    if sys.byteorder != "little":
        raise Refusal("safetensors data is little-endian; this host is big-endian")
    total = sum(e.nbytes for e in entries)
    written, next_report = 0, progress_every
    try:
        with open(path, "xb") as f:
            f.write(header_bytes(entries, dtype, metadata))
            for e in entries:
                arr = _raw(e.tensor, e.dtype, rounding, e.name)
                if arr.nbytes != e.nbytes:
                    raise Refusal(f"tensor {e.name!r}: {arr.nbytes} bytes, expected {e.nbytes}")
                if arr.nbytes:
                    f.write(memoryview(arr).cast("B"))
                written += e.nbytes
                if next_report and written >= next_report and written < total:
                    log(f"  {os.path.basename(path)}: {human_bytes(written)} of {human_bytes(total)}")
                    while next_report <= written:
                        next_report += progress_every
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        raise Refusal(f"{path}: cannot write: {e.strerror or e}") from None


def write_weights(out_dir, tensors, dtype, shard_bytes, metadata):
    """model.safetensors, or HF shards + model.safetensors.index.json. Returns (file names, total bytes,
    names of the tensors whose values the dtype changed)."""
    shards = plan(tensors, dtype, shard_bytes)
    rounding = Rounding()
    total = sum(e.nbytes for s in shards for e in s)
    if shard_bytes is None:
        names = ["model.safetensors"]
    else:
        names = [SHARD_NAME.format(i + 1, len(shards)) for i in range(len(shards))]
    for i, (name, entries) in enumerate(zip(names, shards)):
        size = sum(e.nbytes for e in entries)
        log(f"writing {'shard ' + str(i + 1) + '/' + str(len(shards)) + ' ' if shard_bytes else ''}{name}: "
            f"{len(entries)} tensors, {human_bytes(size)}")
        every = size // 4 if size > (1 << 30) else None  # a line per quarter of a file over 1 GiB
        write_file(os.path.join(out_dir, name), entries, dtype, metadata, rounding, every)
    if shard_bytes is not None:
        index = {"metadata": {"total_size": total},
                 "weight_map": {e.name: name for name, entries in zip(names, shards) for e in entries}}
        write_text(os.path.join(out_dir, INDEX_NAME), json.dumps(index, indent=2, sort_keys=True) + "\n")
        names.append(INDEX_NAME)
    return names, total, rounding.names


def write_text(path, text):
    try:
        with open(path, "x", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        raise Refusal(f"{path}: cannot write: {e.strerror or e}") from None
