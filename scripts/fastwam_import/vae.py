"""The Wan2.2 VAE (../shared/specs/pixels.md section 1; upstream FastWAM 45d8e14,
src/fastwam/models/wan22/wan_video_vae.py): the latent normalization config.json records, and the `vae`
subcommand's validation of a Wan2.2_VAE.pth state dict.

- observation_fields(in_dim): config.json's observation.encoder / latent_mean / latent_std. The mean and std are not
  in any checkpoint: they are literals of WanVideoVAE38.__init__ (l.1360-1375), one per latent channel (48). The
  engine normalizes z = (mu - mean) * fp32(1 / std), as upstream multiplies by its float32 reciprocal (l.1378).
- read_state_dict(path): the .pth (torch.load with weights_only=True only, checkpoint.load_restricted), optionally
  under `model_state` (upstream helpers/state_dict_converters.py l.3-4), optionally with FastWAM's `model.` prefix
  (the same converter adds it) -> the encoder + conv1 tensors, checked against encoder_shapes exactly.
"""

import collections

import torch

from .checkpoint import load_restricted
from .common import Refusal, listed, log, plural, warn

ENCODER = "wan2.2-vae"
WAN22_DIM, WAN22_Z = 160, 48  # WanVideoVAE38(z_dim=48, dim=160)

# WanVideoVAE38.__init__ (wan_video_vae.py l.1360-1375), channel by channel.
LATENT_MEAN = [
    -0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557,
    -0.1382, 0.0542, 0.2813, 0.0891, 0.1570, -0.0098, 0.0375, -0.1825,
    -0.2246, -0.1207, -0.0698, 0.5109, 0.2665, -0.2108, -0.2158, 0.2502,
    -0.2055, -0.0322, 0.1109, 0.1567, -0.0729, 0.0899, -0.2799, -0.1230,
    -0.0313, -0.1649, 0.0117, 0.0723, -0.2839, -0.2083, -0.0520, 0.3748,
    0.0152, 0.1957, 0.1433, -0.2944, 0.3573, -0.0548, -0.1681, -0.0667]
LATENT_STD = [
    0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.4990, 0.4818, 0.5013,
    0.8158, 1.0344, 0.5894, 1.0901, 0.6885, 0.6165, 0.8454, 0.4978,
    0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146, 0.8986, 0.5659,
    0.7069, 0.5338, 0.4889, 0.4917, 0.4069, 0.4999, 0.6866, 0.4093,
    0.5709, 0.6065, 0.6415, 0.4944, 0.5726, 1.2042, 0.5458, 1.6887,
    0.3971, 1.0600, 0.3943, 0.5537, 0.5444, 0.4089, 0.7468, 0.7744]


def observation_fields(in_dim):
    """(the fields to add to config.json's observation, or None; a sentence saying why there are none)."""
    if in_dim != WAN22_Z:
        return None, (f"video.in_dim is {in_dim}, not the {WAN22_Z} channels of the Wan2.2 VAE latent: feed "
                      f"obs_latent")
    return {"encoder": ENCODER, "latent_mean": list(LATENT_MEAN), "latent_std": list(LATENT_STD)}, None


# ---------------------------------------------------------------- the weights

def encoder_shapes(dim, z):
    """OrderedDict name -> shape of VideoVAE38_'s encoder (Encoder3d_38(dim, 2z), dim_mult [1, 2, 4, 4], 2 residual
    blocks per stage, temporal downsampling in stages 1 and 2) and conv1 (1x1x1, 2z -> 2z), in upstream's state-dict
    order: 86 tensors, 149,637,088 parameters at dim 160, z 48 (pixels.md 1.3)."""
    out = collections.OrderedDict()
    out["encoder.conv1.weight"] = [dim, 12, 3, 3, 3]
    out["encoder.conv1.bias"] = [dim]

    def residual(prefix, cin, cout):
        out[prefix + "residual.0.gamma"] = [cin, 1, 1, 1]
        out[prefix + "residual.2.weight"] = [cout, cin, 3, 3, 3]
        out[prefix + "residual.2.bias"] = [cout]
        out[prefix + "residual.3.gamma"] = [cout, 1, 1, 1]
        out[prefix + "residual.6.weight"] = [cout, cout, 3, 3, 3]
        out[prefix + "residual.6.bias"] = [cout]
        if cin != cout:
            out[prefix + "shortcut.weight"] = [cout, cin, 1, 1, 1]
            out[prefix + "shortcut.bias"] = [cout]

    dims = [dim, dim, 2 * dim, 4 * dim, 4 * dim]
    for i in range(4):
        stage = f"encoder.downsamples.{i}.downsamples."
        residual(stage + "0.", dims[i], dims[i + 1])
        residual(stage + "1.", dims[i + 1], dims[i + 1])
        c = dims[i + 1]
        if i < 3:  # Resample38: downsample2d in stage 0, downsample3d (with time_conv) in stages 1 and 2
            out[stage + "2.resample.1.weight"] = [c, c, 3, 3]
            out[stage + "2.resample.1.bias"] = [c]
            if i > 0:
                out[stage + "2.time_conv.weight"] = [c, c, 3, 1, 1]
                out[stage + "2.time_conv.bias"] = [c]
    c = dims[-1]
    residual("encoder.middle.0.", c, c)
    out["encoder.middle.1.norm.gamma"] = [c, 1, 1]
    out["encoder.middle.1.to_qkv.weight"] = [3 * c, c, 1, 1]
    out["encoder.middle.1.to_qkv.bias"] = [3 * c]
    out["encoder.middle.1.proj.weight"] = [c, c, 1, 1]
    out["encoder.middle.1.proj.bias"] = [c]
    residual("encoder.middle.2.", c, c)
    out["encoder.head.0.gamma"] = [c, 1, 1, 1]
    out["encoder.head.2.weight"] = [2 * z, c, 3, 3, 3]
    out["encoder.head.2.bias"] = [2 * z]
    out["conv1.weight"] = [2 * z, 2 * z, 1, 1, 1]
    out["conv1.bias"] = [2 * z]
    return out


KEPT = ("encoder.", "conv1.")      # what the engine's encoder reads
DROPPED = ("decoder.", "conv2.")   # the decoder side of VideoVAE38_: not written
FLOAT_DTYPES = (torch.bfloat16, torch.float16, torch.float32, torch.float64)


class VaeWeights:
    def __init__(self, tensors, dim, z, dtype, dropped, prefixed, nested):
        self.tensors = tensors    # OrderedDict: encoder_shapes' names and order -> tensor
        self.dim, self.z = dim, z
        self.dtype = dtype        # "bf16" or "f32": the output dtype
        self.dropped = dropped    # how many decoder / conv2 tensors were left out
        self.prefixed = prefixed  # how many names lost `model.`
        self.nested = nested      # True if the state dict was under `model_state`


def read_state_dict(path):
    payload = load_restricted(path, "VAE state dict")
    if not isinstance(payload, dict):
        raise Refusal(f"{path}: the top level is a {type(payload).__name__}, not a state dict (a dict of tensors, "
                      f"as Wan2.2_VAE.pth)")
    nested = "model_state" in payload
    if nested:
        others = [k for k in payload if k != "model_state"]
        if others:
            warn(f"{path}: using its 'model_state' and ignoring {plural(len(others), 'other top-level key')} "
                 f"{listed([repr(k) for k in others], 5)} (as upstream's loader does)")
        payload = payload["model_state"]
        if not isinstance(payload, dict):
            raise Refusal(f"{path}: model_state: expected a dict of tensors (a state dict), got "
                          f"{type(payload).__name__}")
    where = "model_state" if nested else "the state dict"

    tensors, origin, dropped, prefixed, unknown = collections.OrderedDict(), {}, 0, 0, []
    for key, t in payload.items():
        if not isinstance(key, str):
            raise Refusal(f"{path}: {where}: key {key!r} is not a string")
        name = key[len("model."):] if key.startswith("model.") else key
        prefixed += name != key
        if name.startswith(DROPPED):
            dropped += 1
            continue
        if not name.startswith(KEPT):
            unknown.append(key)
            continue
        if not isinstance(t, torch.Tensor):
            raise Refusal(f"{path}: {key}: expected a tensor, got {type(t).__name__}")
        if t.dtype not in FLOAT_DTYPES:
            raise Refusal(f"{path}: {key}: dtype {t.dtype} is not a floating-point weight")
        if name in tensors:
            raise Refusal(f"{path}: {origin[name]!r} and {key!r} are the same tensor {name!r} once the model. "
                          f"prefix is dropped")
        tensors[name] = t
        origin[name] = key
    if unknown:
        raise Refusal(f"{path}: {plural(len(unknown), 'tensor')} outside the VAE's encoder, conv1, conv2 and decoder "
                      f"(not a Wan2.2 VAE state dict?): {listed(unknown, 5)}")

    # dim and z from the two tensors that carry them (pixels.md 1.3), then the exact set.
    for name, rank in (("encoder.conv1.weight", 5), ("encoder.head.2.weight", 5)):
        if name not in tensors:
            raise Refusal(f"{path}: no tensor {name} (it gives the VAE's {'width' if 'conv1' in name else 'z'}); "
                          f"{plural(len(tensors), 'encoder / conv1 tensor')} in the file")
        if tensors[name].dim() != rank:
            raise Refusal(f"{path}: {name}: shape {list(tensors[name].shape)}, expected {rank} dimensions")
    dim = int(tensors["encoder.conv1.weight"].shape[0])
    rows = int(tensors["encoder.head.2.weight"].shape[0])
    if rows % 2 or dim <= 0:
        raise Refusal(f"{path}: encoder.head.2.weight has {rows} output channels: expected 2 z (mean and log-variance)")
    z = rows // 2
    expected = encoder_shapes(dim, z)
    missing = [f"{n} {s}" for n, s in expected.items() if n not in tensors]
    unexpected = [f"{origin[n]} {list(t.shape)}" for n, t in tensors.items() if n not in expected]
    misshapen = [f"{origin[n]} {list(tensors[n].shape)} (expected {s})" for n, s in expected.items()
                 if n in tensors and list(tensors[n].shape) != s]
    if missing or unexpected or misshapen:
        parts = [f"{len(items)} {label}: {listed(items)}" for label, items in
                 (("missing", missing), ("unexpected", unexpected), ("misshapen", misshapen)) if items]
        raise Refusal(f"{path}: the encoder tensors do not match a Wan2.2 VAE encoder of width {dim} and z {z} "
                      f"({len(expected)} expected, {len(tensors)} in the file): {'; '.join(parts)}")

    dtypes = {t.dtype for t in tensors.values()}
    wide = [origin[n] for n, t in tensors.items() if t.dtype == torch.float64]
    if wide:
        raise Refusal(f"{path}: {plural(len(wide), 'tensor')} in float64 ({listed(wide, 3)}): the engine reads F32 "
                      f"or BF16, and rounding would change the weights; convert them to float32 first")
    dtype = "bf16" if dtypes == {torch.bfloat16} else "f32"
    if dtype == "f32" and dtypes != {torch.float32}:
        log(f"{path}: mixed or float16 tensors ({', '.join(sorted(str(d).replace('torch.', '') for d in dtypes))}): "
            f"written as F32 (an exact widening)")
    for name, t in tensors.items():
        bad = (~torch.isfinite(t)).nonzero()
        if len(bad):
            index = [int(x) for x in bad[0]]
            raise Refusal(f"{path}: {origin[name]}{index}: {float(t[tuple(index)])} is not finite")
    ordered = collections.OrderedDict((n, tensors[n]) for n in expected)
    return VaeWeights(ordered, dim, z, dtype, dropped, prefixed, nested)
