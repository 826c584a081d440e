"""Loading an upstream FastWAM `.pt` and validating its top level (spec 1.2).

Upstream's FastWAM.save_checkpoint (src/fastwam/models/wan22/fastwam.py, line 1088) writes, with torch.save's zip
format:
    {"mot": self.mot.state_dict(), "step": step, "torch_dtype": str(self.torch_dtype),
     "proprio_encoder": self.proprio_encoder.state_dict()}       (+ "optimizer" only when given one)
Its load_checkpoint also accepts a legacy {"dit": ...} payload: the video expert alone.

The file is read ONLY with torch.load(path, map_location="cpu", weights_only=True): the restricted unpickler,
which builds nothing but tensors, dicts, lists, strings and numbers (spec 4.1). mmap=True is added where torch has
it (torch >= 2.1), so the 12 GB of weights are not read into memory at once.
"""

import collections
import inspect
import os
import zipfile

import torch

from .common import Refusal, human_bytes, log, plural, warn

# The top-level keys of spec 1.2, in upstream's order.
TOP_LEVEL = ("mot", "step", "torch_dtype", "proprio_encoder")
FLOAT_DTYPES = (torch.bfloat16, torch.float16, torch.float32, torch.float64)


class Checkpoint:
    """A validated checkpoint: `tensors` maps our names (the mot names, then proprio_encoder.weight / .bias) to
    tensors, in the file's order."""

    def __init__(self, path, tensors, step, torch_dtype, stripped):
        self.path = path
        self.tensors = tensors
        self.step = step
        self.torch_dtype = torch_dtype
        self.stripped = stripped  # how many names lost a module. / _orig_mod. prefix


def torch_load_kwargs():
    """weights_only always; mmap where this torch has it (2.1 and later)."""
    kwargs = {"map_location": "cpu", "weights_only": True}
    if "mmap" in inspect.signature(torch.load).parameters:
        kwargs["mmap"] = True
    return kwargs


def load_restricted(path, what):
    """torch.load with weights_only=True, every failure turned into a Refusal naming the file."""
    if not os.path.exists(path):
        raise Refusal(f"{path}: no such file")
    if not os.path.isfile(path):
        raise Refusal(f"{path}: not a regular file")
    # torch.save has written zip archives since torch 1.6, and upstream never used the legacy format.
    if not zipfile.is_zipfile(path):
        raise Refusal(f"{path}: not a torch zip archive (torch.save's format), so not a {what}")
    try:
        return torch.load(path, **torch_load_kwargs())
    except KeyboardInterrupt:
        raise
    except MemoryError:
        raise Refusal(f"{path}: out of memory while loading it (torch {torch.__version__} without mmap holds the "
                      f"whole file in memory)") from None
    except Exception as e:  # the restricted unpickler and the zip reader raise many types
        first = " ".join(str(e).split()) or type(e).__name__
        if "WeightsUnpickler error:" in first:
            # torch's message also suggests weights_only=False, which is exactly what must not be done here.
            first = "the restricted unpickler refused it: " + first.split("WeightsUnpickler error:", 1)[1].strip()
        if "Unsupported operand" in first:
            # torch 1.13's restricted unpickler lacks some opcodes of plain values (71, BINFLOAT: a float, as in an
            # optimizer state's lr); later versions read them.
            first += (f" (torch {torch.__version__}'s weights_only unpickler cannot read some plain values, such "
                      f"as the floats of an optimizer state; a newer torch can)")
        raise Refusal(f"{path}: cannot be loaded with torch.load(weights_only=True): {first}") from None


def strip_prefixes(name):
    """Drops a leading `module.` (DistributedDataParallel) and every `_orig_mod.` component (torch.compile).
    Defensive: upstream unwraps the model before saving and never compiles it (spec 1.2)."""
    parts = name.split(".")
    while parts and parts[0] == "module":
        parts = parts[1:]
    parts = [p for p in parts if p != "_orig_mod"]
    return ".".join(parts)


def _tensor_dict(path, value, field):
    """A dict of str -> floating tensor, names stripped; returns (OrderedDict, stripped count)."""
    if not isinstance(value, dict):
        raise Refusal(f"{path}: {field}: expected a dict of tensors (a state dict), got {type(value).__name__}")
    out = collections.OrderedDict()
    origin = {}
    stripped = 0
    for key, t in value.items():
        if not isinstance(key, str):
            raise Refusal(f"{path}: {field}: key {key!r} is not a string")
        if not isinstance(t, torch.Tensor):
            raise Refusal(f"{path}: {field}[{key!r}]: expected a tensor, got {type(t).__name__}")
        if t.dtype not in FLOAT_DTYPES:
            raise Refusal(f"{path}: {field}[{key!r}]: dtype {t.dtype} is not a floating-point weight")
        name = strip_prefixes(key)
        stripped += name != key
        if name in out:
            raise Refusal(f"{path}: {field}: {origin[name]!r} and {key!r} are the same tensor {name!r} once the "
                          f"module./_orig_mod. prefixes are dropped")
        out[name] = t
        origin[name] = key
    return out, stripped


def read_checkpoint(path):
    size = f" ({human_bytes(os.path.getsize(path))})" if os.path.isfile(path) else ""
    mmap = ", mmap=True" if "mmap" in torch_load_kwargs() else ""
    log(f"loading {path}{size} with torch.load(weights_only=True{mmap})")
    payload = load_restricted(path, "FastWAM checkpoint")
    if not isinstance(payload, dict):
        raise Refusal(f"{path}: the top level is a {type(payload).__name__}, not the dict FastWAM.save_checkpoint "
                      f"writes ({', '.join(TOP_LEVEL)})")
    keys = list(payload.keys())
    if "dit" in payload:
        raise Refusal(f"{path}: a legacy {{\"dit\": ...}} payload: the video expert alone (upstream's load_checkpoint "
                      f"loads it into the video expert only, with strict=False); it has no action expert and no "
                      f"proprio encoder, so there is no policy to convert")
    unknown = [k for k in keys if k not in TOP_LEVEL and k != "optimizer"]
    if unknown:
        raise Refusal(f"{path}: unknown top-level key{'s' if len(unknown) > 1 else ''} "
                      f"{', '.join(repr(k) for k in unknown)} (a FastWAM checkpoint has {', '.join(TOP_LEVEL)})")
    missing = [k for k in TOP_LEVEL if k not in payload]
    if missing:
        raise Refusal(f"{path}: missing top-level key{'s' if len(missing) > 1 else ''} "
                      f"{', '.join(repr(k) for k in missing)} (FastWAM.save_checkpoint writes {', '.join(TOP_LEVEL)})")
    if "optimizer" in payload:
        warn(f"{path}: ignoring the top-level 'optimizer' (optimizer state, not weights)")
        del payload["optimizer"]

    step = payload["step"]
    if step is not None and (isinstance(step, bool) or not isinstance(step, int)):
        raise Refusal(f"{path}: step: expected an integer or None, got {type(step).__name__} {step!r}")
    torch_dtype = payload["torch_dtype"]
    if not isinstance(torch_dtype, str):
        raise Refusal(f"{path}: torch_dtype: expected a string such as 'torch.bfloat16', got "
                      f"{type(torch_dtype).__name__}")

    mot, stripped = _tensor_dict(path, payload["mot"], "mot")
    proprio, stripped_p = _tensor_dict(path, payload["proprio_encoder"], "proprio_encoder")
    # nn.Linear(P, text_dim).state_dict(), loaded upstream with strict=True: exactly weight and bias.
    if set(proprio) != {"weight", "bias"}:
        raise Refusal(f"{path}: proprio_encoder: expected exactly the keys 'weight' and 'bias' (an nn.Linear state "
                      f"dict), got {', '.join(repr(k) for k in proprio) or 'none'}")
    tensors = collections.OrderedDict(mot)
    for k in ("weight", "bias"):
        name = "proprio_encoder." + k
        if name in tensors:
            raise Refusal(f"{path}: mot holds a tensor named {name!r}, the name of the proprio encoder's {k}")
        tensors[name] = proprio[k]
    if stripped + stripped_p:
        log(f"dropped a module./_orig_mod. prefix from {plural(stripped + stripped_p, 'name')}")
    return Checkpoint(path, tensors, step, torch_dtype, stripped + stripped_p)
