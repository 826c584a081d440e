"""A small numpy-only safetensors reader and writer for the reference scripts.

Format: an 8-byte little-endian header length N, then N bytes of UTF-8 JSON (padded with spaces), then the
data section. Each JSON key other than "__metadata__" is a tensor
{"dtype": ..., "shape": [...], "data_offsets": [begin, end]} with offsets relative to the data section;
data is little-endian and C-contiguous. "__metadata__" maps strings to strings.

BF16 has no numpy dtype: it is read as uint16 and widened to float32 by a 16-bit left shift, and written from
float32 with round-to-nearest-even (NaN stays NaN).
"""

import json
import struct

import numpy as np

# safetensors dtype name -> numpy little-endian dtype (BF16 is handled separately)
_NUMPY = {
    "F64": np.dtype("<f8"),
    "F32": np.dtype("<f4"),
    "F16": np.dtype("<f2"),
    "I64": np.dtype("<i8"),
    "I32": np.dtype("<i4"),
    "I16": np.dtype("<i2"),
    "I8": np.dtype("i1"),
    "U8": np.dtype("u1"),
    "BOOL": np.dtype("?"),
}
_BF16 = "BF16"
_MAX_HEADER = 100_000_000


def bf16_bits_to_f32(bits):
    """uint16 array of bfloat16 bit patterns -> float32 array."""
    return (np.asarray(bits, dtype=np.uint16).astype(np.uint32) << 16).view(np.float32)


def f32_to_bf16_bits(x):
    """float32 array -> uint16 bfloat16 bit patterns, round to nearest even."""
    u = np.ascontiguousarray(x, dtype=np.float32).view(np.uint32)
    rounded = (u + (np.uint32(0x7FFF) + ((u >> 16) & np.uint32(1)))) >> 16
    nan = np.isnan(np.ascontiguousarray(x, dtype=np.float32))
    out = rounded.astype(np.uint16)
    out[nan] = ((u[nan] >> 16) | np.uint32(0x0040)).astype(np.uint16)  # keep a quiet NaN
    return out


def _dtype_name(arr):
    for name, dt in _NUMPY.items():
        if arr.dtype == dt or (arr.dtype.kind == dt.kind and arr.dtype.itemsize == dt.itemsize and
                               arr.dtype.kind != "V"):
            return name
    raise TypeError(f"unsupported numpy dtype {arr.dtype}")


def read_header(path):
    """Returns (header dict without __metadata__, metadata dict, data-section start offset)."""
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) != 8:
            raise ValueError(f"{path}: file shorter than 8 bytes")
        (n,) = struct.unpack("<Q", head)
        if n > _MAX_HEADER:
            raise ValueError(f"{path}: header length {n} too large")
        raw = f.read(n)
        if len(raw) != n:
            raise ValueError(f"{path}: truncated header")
    header = json.loads(raw.decode("utf-8"))
    if not isinstance(header, dict):
        raise ValueError(f"{path}: header is not a JSON object")
    metadata = header.pop("__metadata__", None) or {}
    return header, metadata, 8 + n


def read(path, bf16="float32"):
    """Reads a safetensors file. Returns (tensors, metadata): tensors maps name -> np.ndarray (in the
    header's offset order), metadata maps str -> str. BF16 tensors come back as float32 (bf16="float32")
    or as raw uint16 bit patterns (bf16="bits")."""
    header, metadata, start = read_header(path)
    with open(path, "rb") as f:
        f.seek(start)
        data = f.read()
    tensors = {}
    end_max = 0
    for name, info in sorted(header.items(), key=lambda kv: kv[1]["data_offsets"][0]):
        dtype = info["dtype"]
        shape = tuple(int(d) for d in info["shape"])
        begin, end = (int(o) for o in info["data_offsets"])
        count = int(np.prod(shape, dtype=np.int64)) if shape else 1
        if dtype == _BF16:
            itemsize, npdt = 2, np.dtype("<u2")
        elif dtype in _NUMPY:
            npdt = _NUMPY[dtype]
            itemsize = npdt.itemsize
        else:
            raise ValueError(f"{path}: tensor {name}: unknown dtype {dtype}")
        if end - begin != count * itemsize or end > len(data) or begin < 0:
            raise ValueError(f"{path}: tensor {name}: bad data_offsets {[begin, end]}")
        arr = np.frombuffer(data, dtype=npdt, count=count, offset=begin).reshape(shape).copy()
        if dtype == _BF16 and bf16 == "float32":
            arr = bf16_bits_to_f32(arr)
        tensors[name] = arr
        end_max = max(end_max, end)
    if end_max != len(data):
        raise ValueError(f"{path}: {len(data) - end_max} trailing bytes after the last tensor")
    return tensors, dict(metadata)


def write(path, tensors, metadata=None, dtypes=None):
    """Writes tensors (a dict or a list of (name, array) pairs, written in that order) to path.
    dtypes optionally maps a name to a safetensors dtype to store it as ("BF16", "F16", "F32", ...);
    otherwise the array's own dtype is used (bool -> BOOL). The header is padded with spaces so the data
    section starts at a multiple of 8."""
    items = list(tensors.items()) if isinstance(tensors, dict) else list(tensors)
    dtypes = dtypes or {}
    header = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    blobs = []
    offset = 0
    for name, arr in items:
        if name in header:
            raise ValueError(f"duplicate tensor name {name}")
        arr = np.asarray(arr)
        want = dtypes.get(name)
        if want == _BF16:
            raw = f32_to_bf16_bits(arr.astype(np.float32)).astype("<u2")
            dt = _BF16
        else:
            dt = want or _dtype_name(arr)
            raw = np.ascontiguousarray(arr.astype(_NUMPY[dt]))
        buf = raw.tobytes(order="C")
        header[name] = {"dtype": dt, "shape": list(arr.shape), "data_offsets": [offset, offset + len(buf)]}
        offset += len(buf)
        blobs.append(buf)
    text = json.dumps(header, separators=(",", ":")).encode("utf-8")
    text += b" " * ((-len(text)) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for buf in blobs:
            f.write(buf)
