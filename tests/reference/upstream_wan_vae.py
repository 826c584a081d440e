#!/usr/bin/python3
"""Upstream FastWAM's Wan2.2 VAE ENCODER, restated in PyTorch with upstream's module structure and state-dict names.

Restated from yuantianyuan01/FastWAM at 45d8e1458921d83f8ad6cf9ce993d371208dabd0 (45d8e14), file
src/fastwam/models/wan22/wan_video_vae.py (line numbers at that commit):

    CausalConv3d        l.33    causal time padding (2 p_t frames in front, none behind) and the chunk cache
    RMS_norm            l.55    F.normalize over channels * sqrt(C) * gamma (no bias in the encoder)
    Resample.forward    l.120   inherited by Resample38; its downsample3d branch (l.162-173) stores the first
                                chunk in the cache and runs time_conv only from the second chunk on
    patchify            l.199   "b c f (h q) (w r) -> b (c r q) f h w", patch 2
    Resample38          l.227   downsample2d / downsample3d (ZeroPad2d(0,1,0,1) + Conv2d 3x3 stride 2; time_conv
                                (3,1,1) stride (2,1,1)); the upsample modes belong to the decoder: not restated
    ResidualBlock       l.267   RMS_norm, SiLU, CausalConv3d 3, RMS_norm, SiLU, Dropout, CausalConv3d 3 (+ 1x1x1
                                shortcut when the width changes); each 3x3x3 conv through the cache
    AttentionBlock      l.304   one head over all h*w positions of a frame, scale 1/sqrt(C), no mask
    AvgDown3D           l.345   the shortcut of a Down_ResidualBlock: (t, 2, 2) unfold averaged in groups
    Down_ResidualBlock  l.442   residual blocks + Resample38, plus AvgDown3D of the block's input
    Encoder3d_38        l.619   conv1 (12 -> dim), 4 Down_ResidualBlocks, middle (res, attn, res), head
    VideoVAE_.clear_cache l.1047, VideoVAE38_ l.1270, VideoVAE38_.encode l.1299: patchify, the encoder on chunks
                                (first chunk 1 frame, then 4 frames each) sharing one cache, conv1 (1x1x1),
                                chunk(2) into mu / log_var, mu = (mu - mean) * (1 / std)
    WanVideoVAE38       l.1355  the 48 mean / std literals (l.1360-1375); scale = [mean, 1.0 / std] in float32
                                (l.1376-1378); encode (l.1218) -> single_encode (l.1206) -> model.encode
Also: fastwam.py l.254 `_encode_input_image_latents_tensor` (the image [3, H, W] becomes [3, 1, H, W], one frame);
helpers/state_dict_converters.py l.1-7 (an optional `model_state` level; FastWAM's module adds `model.`);
helpers/loader.py l.33-52 (the registered Wan2.2_VAE file).

Nothing is copied or imported from upstream (it needs einops and torch >= 2.0's scaled_dot_product_attention,
which Debian's torch 1.13 lacks): the semantics are restated. Modules keep upstream's attribute names, so
`VideoVAE38Encoder(dim, z).load_state_dict(sd, strict=True)` takes exactly the encoder + conv1 tensors of
upstream's VideoVAE38_ (`encoder.*`, `conv1.*`; upstream's own file also holds `conv2.*` and `decoder.*`).

Also here:
- `encode_2d`: ../shared/specs/pixels.md section 1.2, the encoder on ONE frame written as plain 2D convolutions
  (every 3x3x3 kernel reduced to its last temporal tap, time_conv never run, AvgDown3D as avgpool / interleave).
  `self_check` requires it to equal the 3D module within 1e-12 in float64.
- `make_state_dict(dim, z_dim, seed, unused=False)`: random weights with the real names and 3D shapes (non-trivial
  gammas, a non-zero attention proj); `unused=True` adds a few decoder / conv2 tensors (which importers ignore).
- `expected_shapes(dim, z_dim)`: the 86 encoder + conv1 names and shapes (at dim 160, z 48: 149.6 M parameters).
- `load_vae_file(path)`: a VAE safetensors file (optional `model.` prefix, F32 / BF16) as float64 tensors.
- `count_macs`: the multiply-accumulates of one encode, those executed by upstream's 3D convs and the useful ones
  (the 2D restatement's; pixels.md 1.5: 100.0 GMAC at 384 x 320, 81.6 at 224 x 448).

    /usr/bin/python3 tests/reference/upstream_wan_vae.py --self-check      # prints the checks, exit 0 if they pass
    /usr/bin/python3 tests/reference/upstream_wan_vae.py --upstream FASTWAM/src/fastwam/models/wan22/wan_video_vae.py

--upstream imports upstream's own file from a checkout (with stand-ins for einops, tqdm and torch 2's
scaled_dot_product_attention when missing) and compares: at 45d8e14 the restatement equals upstream's
VideoVAE38_.encode exactly (max |diff| 0, float64) on 1 and 9 frames, z 48 and 8, both canvases' sizes.
"""

import argparse
import collections
import math
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

UPSTREAM = "yuantianyuan01/FastWAM 45d8e1458921d83f8ad6cf9ce993d371208dabd0"

# WanVideoVAE38.__init__ (l.1360-1375): the latent normalization of the 48 channels (not in the checkpoint).
LATENT_MEAN = [
    -0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557,
    -0.1382, 0.0542, 0.2813, 0.0891, 0.1570, -0.0098, 0.0375, -0.1825,
    -0.2246, -0.1207, -0.0698, 0.5109, 0.2665, -0.2108, -0.2158, 0.2502,
    -0.2055, -0.0322, 0.1109, 0.1567, -0.0729, 0.0899, -0.2799, -0.1230,
    -0.0313, -0.1649, 0.0117, 0.0723, -0.2839, -0.2083, -0.0520, 0.3748,
    0.0152, 0.1957, 0.1433, -0.2944, 0.3573, -0.0548, -0.1681, -0.0667,
]
LATENT_STD = [
    0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.4990, 0.4818, 0.5013,
    0.8158, 1.0344, 0.5894, 1.0901, 0.6885, 0.6165, 0.8454, 0.4978,
    0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146, 0.8986, 0.5659,
    0.7069, 0.5338, 0.4889, 0.4917, 0.4069, 0.4999, 0.6866, 0.4093,
    0.5709, 0.6065, 0.6415, 0.4944, 0.5726, 1.2042, 0.5458, 1.6887,
    0.3971, 1.0600, 0.3943, 0.5537, 0.5444, 0.4089, 0.7468, 0.7744,
]

# VideoVAE38_'s configuration in WanVideoVAE38 (z_dim=48, dim=160): dim_mult [1, 2, 4, 4], 2 residual blocks per
# stage, temporal downsampling in stages 1 and 2, dropout 0 (eval), attn_scales [] (unused by Encoder3d_38).
DIM_MULT = (1, 2, 4, 4)
NUM_RES_BLOCKS = 2
TEMPORAL_DOWNSAMPLE = (False, True, True)
CACHE_T = 2  # frames of a conv's input kept for the next chunk


def latent_scale(mean, std):
    """upstream's `scale`: [mean, 1.0 / std], both computed and kept in float32 (WanVideoVAE38.__init__)."""
    mean32 = torch.tensor([float(m) for m in mean], dtype=torch.float32)
    std32 = torch.tensor([float(s) for s in std], dtype=torch.float32)
    return mean32, 1.0 / std32


# ---------------------------------------------------------------- the modules (upstream's names)

class CausalConv3d(nn.Conv3d):
    """A Conv3d whose time axis is padded causally: 2 * p_t frames in front (zeros, or the previous chunk's cached
    frames), none behind; height and width padded p_h, p_w both sides."""

    def __init__(self, in_channels, out_channels, kernel_size, stride=1, padding=0):
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=0)
        p = (padding,) * 3 if isinstance(padding, int) else tuple(padding)
        self.causal_pad = (p[2], p[2], p[1], p[1], 2 * p[0], 0)  # F.pad order: w, h, t

    def forward(self, x, cache_x=None):
        pad = list(self.causal_pad)
        if cache_x is not None and pad[4] > 0:
            # cached frames of the previous chunk stand in for (some of) the front zeros
            x = torch.cat([cache_x.to(x.device), x], dim=2)
            pad[4] -= cache_x.shape[2]
        return super().forward(F.pad(x, pad))


def _cached(conv, x, feat_cache, feat_idx):
    """A CausalConv3d through the encoder's chunk cache (upstream repeats this in ResidualBlock, Encoder3d_38.conv1
    and .head): the conv sees the cached frames in front; the cache then keeps this input's last CACHE_T frames,
    topped up with the previous cache's last frame when the chunk is shorter."""
    i = feat_idx[0]
    keep = x[:, :, -CACHE_T:].clone()
    if keep.shape[2] < CACHE_T and feat_cache[i] is not None:
        keep = torch.cat([feat_cache[i][:, :, -1:].to(keep.device), keep], dim=2)
    x = conv(x, feat_cache[i])
    feat_cache[i] = keep
    feat_idx[0] += 1
    return x


class RMS_norm(nn.Module):
    """x / max(||x||_2 over channels, 1e-12) * sqrt(C) * gamma; gamma [C, 1, 1, 1] (5D, images=False) or [C, 1, 1]
    (4D, images=True). The encoder's norms have no bias."""

    def __init__(self, dim, images=True):
        super().__init__()
        self.scale = dim ** 0.5
        self.gamma = nn.Parameter(torch.ones((dim, 1, 1) if images else (dim, 1, 1, 1)))

    def forward(self, x):
        return F.normalize(x, dim=1) * self.scale * self.gamma


class ResidualBlock(nn.Module):
    def __init__(self, in_dim, out_dim, dropout=0.0):
        super().__init__()
        self.in_dim, self.out_dim = in_dim, out_dim
        self.residual = nn.Sequential(
            RMS_norm(in_dim, images=False), nn.SiLU(), CausalConv3d(in_dim, out_dim, 3, padding=1),
            RMS_norm(out_dim, images=False), nn.SiLU(), nn.Dropout(dropout), CausalConv3d(out_dim, out_dim, 3, padding=1))
        self.shortcut = CausalConv3d(in_dim, out_dim, 1) if in_dim != out_dim else nn.Identity()

    def forward(self, x, feat_cache, feat_idx):
        h = self.shortcut(x)  # a 1x1x1 conv: no padding, no cache
        for layer in self.residual:
            x = _cached(layer, x, feat_cache, feat_idx) if isinstance(layer, CausalConv3d) else layer(x)
        return x + h


class AttentionBlock(nn.Module):
    """Per frame: RMS_norm, 1x1 to_qkv (rows: Q, K, V), one head of width C over the h*w positions with the
    scale 1/sqrt(C) and no mask (upstream leaves its block-causal mask commented out), 1x1 proj, + input."""

    def __init__(self, dim):
        super().__init__()
        self.dim = dim
        self.norm = RMS_norm(dim)
        self.to_qkv = nn.Conv2d(dim, dim * 3, 1)
        self.proj = nn.Conv2d(dim, dim, 1)

    def forward(self, x):
        identity = x
        b, c, t, h, w = x.shape
        x = x.permute(0, 2, 1, 3, 4).reshape(b * t, c, h, w)
        x = self.norm(x)
        qkv = self.to_qkv(x).reshape(b * t, 3 * c, h * w).transpose(1, 2)  # [bt, hw, 3c]
        q, k, v = qkv.chunk(3, dim=-1)
        attn = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(c), dim=-1)
        x = (attn @ v).transpose(1, 2).reshape(b * t, c, h, w)
        x = self.proj(x)
        x = x.reshape(b, t, c, h, w).permute(0, 2, 1, 3, 4)
        return x + identity


class AvgDown3D(nn.Module):
    """Pads (factor_t - T % factor_t) % factor_t zero frames in front, unfolds (factor_t, factor_s, factor_s) into
    channels ordered (c, t, i, j), and averages consecutive groups of in * factor / out of them."""

    def __init__(self, in_channels, out_channels, factor_t, factor_s=1):
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.factor_t, self.factor_s = factor_t, factor_s
        self.factor = factor_t * factor_s * factor_s
        assert in_channels * self.factor % out_channels == 0
        self.group_size = in_channels * self.factor // out_channels

    def forward(self, x):
        ft, fs = self.factor_t, self.factor_s
        x = F.pad(x, (0, 0, 0, 0, (ft - x.shape[2] % ft) % ft, 0))
        b, c, t, h, w = x.shape
        x = x.reshape(b, c, t // ft, ft, h // fs, fs, w // fs, fs)
        x = x.permute(0, 1, 3, 5, 7, 2, 4, 6)  # b, c, ft, fs_h, fs_w, t', h', w'
        x = x.reshape(b, self.out_channels, self.group_size, t // ft, h // fs, w // fs)
        return x.mean(dim=2)


class Resample38(nn.Module):
    """The encoder's two modes. downsample2d: per frame ZeroPad2d((0, 1, 0, 1)) then a 3x3 stride-2 Conv2d.
    downsample3d: the same, then time_conv (3, 1, 1) stride (2, 1, 1), run on [previous chunk's last frame ;
    this chunk] from the second chunk on; the first chunk only fills the cache (Resample.forward l.162-173)."""

    def __init__(self, dim, mode):
        super().__init__()
        assert mode in ("downsample2d", "downsample3d"), mode  # upsample2d / upsample3d: the decoder's
        self.dim, self.mode = dim, mode
        self.resample = nn.Sequential(nn.ZeroPad2d((0, 1, 0, 1)), nn.Conv2d(dim, dim, 3, stride=(2, 2)))
        if mode == "downsample3d":
            self.time_conv = CausalConv3d(dim, dim, (3, 1, 1), stride=(2, 1, 1), padding=(0, 0, 0))
        self.time_conv_runs = 0  # how often time_conv ran (self_check: never on one frame)

    def forward(self, x, feat_cache, feat_idx):
        b, c, t, h, w = x.shape
        x = self.resample(x.permute(0, 2, 1, 3, 4).reshape(b * t, c, h, w))
        x = x.reshape(b, t, c, x.shape[2], x.shape[3]).permute(0, 2, 1, 3, 4)
        if self.mode == "downsample3d":
            i = feat_idx[0]
            if feat_cache[i] is None:
                feat_cache[i] = x.clone()  # first chunk: cached, not convolved in time
            else:
                keep = x[:, :, -1:].clone()
                x = self.time_conv(torch.cat([feat_cache[i][:, :, -1:], x], dim=2))
                self.time_conv_runs += 1
                feat_cache[i] = keep
            feat_idx[0] += 1
        return x


class Down_ResidualBlock(nn.Module):
    def __init__(self, in_dim, out_dim, dropout, mult, temperal_downsample=False, down_flag=False):
        super().__init__()
        self.avg_shortcut = AvgDown3D(in_dim, out_dim, factor_t=2 if temperal_downsample else 1,
                                      factor_s=2 if down_flag else 1)
        blocks = []
        for _ in range(mult):
            blocks.append(ResidualBlock(in_dim, out_dim, dropout))
            in_dim = out_dim
        if down_flag:
            blocks.append(Resample38(out_dim, "downsample3d" if temperal_downsample else "downsample2d"))
        self.downsamples = nn.Sequential(*blocks)

    def forward(self, x, feat_cache, feat_idx):
        shortcut = self.avg_shortcut(x)
        for module in self.downsamples:
            x = module(x, feat_cache, feat_idx)
        return x + shortcut


class Encoder3d_38(nn.Module):
    def __init__(self, dim, z_dim, dim_mult=DIM_MULT, num_res_blocks=NUM_RES_BLOCKS,
                 temperal_downsample=TEMPORAL_DOWNSAMPLE, dropout=0.0):
        super().__init__()
        self.dim, self.z_dim = dim, z_dim
        dims = [dim * u for u in (1,) + tuple(dim_mult)]
        self.conv1 = CausalConv3d(12, dims[0], 3, padding=1)
        stages = []
        for i, (in_dim, out_dim) in enumerate(zip(dims[:-1], dims[1:])):
            stages.append(Down_ResidualBlock(
                in_dim, out_dim, dropout, num_res_blocks,
                temperal_downsample=temperal_downsample[i] if i < len(temperal_downsample) else False,
                down_flag=i != len(dim_mult) - 1))
        self.downsamples = nn.Sequential(*stages)
        self.middle = nn.Sequential(ResidualBlock(out_dim, out_dim, dropout), AttentionBlock(out_dim),
                                    ResidualBlock(out_dim, out_dim, dropout))
        self.head = nn.Sequential(RMS_norm(out_dim, images=False), nn.SiLU(),
                                  CausalConv3d(out_dim, z_dim, 3, padding=1))

    def forward(self, x, feat_cache, feat_idx):
        x = _cached(self.conv1, x, feat_cache, feat_idx)
        for stage in self.downsamples:
            x = stage(x, feat_cache, feat_idx)
        for layer in self.middle:
            x = layer(x, feat_cache, feat_idx) if isinstance(layer, ResidualBlock) else layer(x)
        for layer in self.head:
            x = _cached(layer, x, feat_cache, feat_idx) if isinstance(layer, CausalConv3d) else layer(x)
        return x


def patchify(x, patch_size=2):
    """[b, c, f, H, W] -> [b, c*p*p, f, H/p, W/p], channel c*p*p + r*p + q for pixel (p*i + q, p*j + r)."""
    p = patch_size
    b, c, f, hh, ww = x.shape
    x = x.reshape(b, c, f, hh // p, p, ww // p, p)  # b, c, f, h, q, w, r
    return x.permute(0, 1, 6, 4, 2, 3, 5).reshape(b, c * p * p, f, hh // p, ww // p)


class VideoVAE38Encoder(nn.Module):
    """upstream's VideoVAE38_ without its decoder and conv2: `encoder` and `conv1` (1x1x1, 2z -> 2z)."""

    def __init__(self, dim=160, z_dim=48):
        super().__init__()
        self.dim, self.z_dim = dim, z_dim
        self.encoder = Encoder3d_38(dim, z_dim * 2)
        self.conv1 = CausalConv3d(z_dim * 2, z_dim * 2, 1)

    def clear_cache(self):
        """One cache slot per CausalConv3d of the encoder (VideoVAE_.clear_cache); every encode starts empty."""
        self._enc_feat_map = [None] * sum(isinstance(m, CausalConv3d) for m in self.encoder.modules())

    def encode(self, x, scale):
        """x [b, 3, T, H, W] in [-1, 1] -> the normalized mean [b, z, 1 + (T - 1) // 4, H / 16, W / 16].
        scale = (mean, inv_std), float32 tensors of z values (latent_scale), cast to x's dtype as upstream."""
        self.clear_cache()
        x = patchify(x, 2)
        t = x.shape[2]
        out = []
        for i in range(1 + (t - 1) // 4):
            self._enc_conv_idx = [0]
            chunk = x[:, :, :1] if i == 0 else x[:, :, 1 + 4 * (i - 1):1 + 4 * i]
            out.append(self.encoder(chunk, self._enc_feat_map, self._enc_conv_idx))
        mu, _log_var = self.conv1(torch.cat(out, dim=2)).chunk(2, dim=1)
        mean, inv_std = (s.to(dtype=mu.dtype, device=mu.device).view(1, self.z_dim, 1, 1, 1) for s in scale)
        mu = (mu - mean) * inv_std
        self.clear_cache()
        return mu


def build(state_dict, dtype=torch.float64):
    """A VideoVAE38Encoder holding exactly `state_dict` (unprefixed encoder.* / conv1.* names; strict), in dtype.
    dim and z come from encoder.conv1.weight [dim, 12, 3, 3, 3] and encoder.head.2.weight [2z, 4 dim, 3, 3, 3]."""
    dim = int(state_dict["encoder.conv1.weight"].shape[0])
    z = int(state_dict["encoder.head.2.weight"].shape[0]) // 2
    model = VideoVAE38Encoder(dim, z).to(dtype)  # first: loading copies (and widens) into the params' dtype
    model.load_state_dict({k: torch.as_tensor(np.asarray(v)) if not isinstance(v, torch.Tensor) else v
                           for k, v in state_dict.items()}, strict=True)
    return model.eval().requires_grad_(False)


def encode_image(model, pixels, mean, std):
    """FastWAM's one-image call: pixels [3, H, W] (numpy or tensor) -> obs_latent [z, 1, H/16, W/16], computed in
    the model's dtype; mean/std are the z-value lists (latent_mean / latent_std)."""
    dtype = next(model.parameters()).dtype
    x = (pixels if isinstance(pixels, torch.Tensor) else torch.as_tensor(np.asarray(pixels)))
    x = x.to(dtype)[None, :, None]  # [1, 3, 1, H, W]
    with torch.no_grad():
        return model.encode(x, latent_scale(mean, std))[0]


# ---------------------------------------------------------------- names, shapes and random weights

def expected_shapes(dim=160, z_dim=48):
    """OrderedDict name -> shape of upstream's encoder + conv1, in its state-dict order (86 tensors)."""
    model = VideoVAE38Encoder(dim, z_dim)
    return collections.OrderedDict((k, tuple(v.shape)) for k, v in model.state_dict().items())


def _extra_unused(dim, z_dim, dec_dim):
    """A few of upstream's decoder / conv2 tensors (Decoder3d_38 conv1 and head, VideoVAE38_.conv2)."""
    top = dec_dim * DIM_MULT[-1]
    return collections.OrderedDict([
        ("conv2.weight", (z_dim, z_dim, 1, 1, 1)), ("conv2.bias", (z_dim,)),
        ("decoder.conv1.weight", (top, z_dim, 3, 3, 3)), ("decoder.conv1.bias", (top,)),
        ("decoder.head.0.gamma", (dec_dim, 1, 1, 1)),
        ("decoder.head.2.weight", (12, dec_dim, 3, 3, 3)), ("decoder.head.2.bias", (12,))])


def make_state_dict(dim, z_dim, seed, unused=False, dec_dim=None):
    """Random float32 weights with upstream's names and 3D shapes, in its state-dict order, deterministic for a
    seed. Scaled so a single frame's activations stay of order 1: a conv's weights have std 1/sqrt(C_in kh kw) (the
    taps one frame sees), the second conv of each residual branch 0.5 of that; gammas uniform in [0.5, 1.5];
    biases std 0.05; the attention's proj std 1/sqrt(C) (upstream zero-initialises it; a trained one is not zero).
    unused=True appends conv2.* and a few decoder.* tensors (dec_dim, default 2 dim) that an importer must ignore."""
    gen = torch.Generator().manual_seed(int(seed))
    out = collections.OrderedDict()
    shapes = expected_shapes(dim, z_dim)
    if unused:
        shapes.update(_extra_unused(dim, z_dim, dec_dim or 2 * dim))
    for name, shape in shapes.items():
        if name.endswith(".gamma"):
            t = 0.5 + torch.rand(shape, generator=gen, dtype=torch.float64)
        elif name.endswith(".bias"):
            t = 0.05 * torch.randn(shape, generator=gen, dtype=torch.float64)
        else:
            fan = shape[1] * (shape[-1] * shape[-2] if len(shape) >= 4 else 1)
            gain = 0.5 if name.endswith("residual.6.weight") else 1.0
            t = gain / math.sqrt(fan) * torch.randn(shape, generator=gen, dtype=torch.float64)
        out[name] = t.to(torch.float32)
    return out


def load_vae_file(path):
    """A VAE safetensors file -> (OrderedDict of unprefixed encoder.* / conv1.* names -> float64 tensors, the
    dtypes seen, whether the names carried `model.`). decoder.* / conv2.* are dropped. BF16 is widened exactly."""
    import safetensors_io
    tensors, _ = safetensors_io.read(path)
    header = safetensors_io.read_header(path)[0]
    prefixed = all(k.startswith("model.") for k in tensors)
    out = collections.OrderedDict()
    for name, arr in tensors.items():
        short = name[len("model."):] if prefixed else name
        if short.startswith("encoder.") or short.startswith("conv1."):
            out[short] = torch.from_numpy(np.asarray(arr, dtype=np.float64))
    return out, sorted({v["dtype"] for v in header.values()}), prefixed


def live_parameters(shapes):
    """The parameters one frame uses: the last temporal tap of each 3x3x3 kernel, no time_conv, conv1's mu half."""
    live = 0
    for name, shape in shapes.items():
        if ".time_conv." in name:
            continue
        n = int(np.prod(shape))
        if len(shape) == 5 and shape[2] == 3:
            n //= 3
        if name.startswith("conv1."):
            n //= 2
        live += n
    return live


# ---------------------------------------------------------------- pixels.md 1.2: one frame as 2D convolutions

def encode_2d(pixels, sd, mean, std):
    """pixels [3, H, W] -> obs_latent [z, 1, H/16, W/16], written from ../shared/specs/pixels.md 1.2 (names as the
    checkpoint's, unprefixed; every 3x3x3 kernel as W[:, :, 2], 1x1x1 as a matrix). Computed in sd's dtype."""
    w = lambda name: sd[name]
    dtype = sd["encoder.conv1.weight"].dtype
    p = (pixels if isinstance(pixels, torch.Tensor) else torch.as_tensor(np.asarray(pixels))).to(dtype)

    def rs(x, g):  # over channels: x / max(||x||, 1e-12) * sqrt(C) * g[c]
        norm = torch.sqrt((x * x).sum(dim=0, keepdim=True)).clamp_min(1e-12)
        return x / norm * math.sqrt(x.shape[0]) * g.reshape(-1, 1, 1)

    def silu(x):
        return x * torch.sigmoid(x)

    def conv3(x, prefix):
        return F.conv2d(x[None], w(prefix + ".weight")[:, :, 2], w(prefix + ".bias"), padding=1)[0]

    def conv1x1(x, prefix):
        k = w(prefix + ".weight")
        return torch.einsum("oi,ihw->ohw", k.reshape(k.shape[0], k.shape[1]), x) + w(prefix + ".bias")[:, None, None]

    def res(x, prefix):
        y1 = conv3(silu(rs(x, w(prefix + ".residual.0.gamma"))), prefix + ".residual.2")
        y2 = conv3(silu(rs(y1, w(prefix + ".residual.3.gamma"))), prefix + ".residual.6")
        h = conv1x1(x, prefix + ".shortcut") if prefix + ".shortcut.weight" in sd else x
        return h + y2

    def avgpool(x):
        return F.avg_pool2d(x[None], 2)[0]

    c, hh, ww = p.shape
    # patchify: x[c*4 + r*2 + q, i, j] = p[c, 2i + q, 2j + r]
    x = p.reshape(c, hh // 2, 2, ww // 2, 2).permute(0, 4, 2, 1, 3).reshape(c * 4, hh // 2, ww // 2)
    x = conv3(x, "encoder.conv1")
    for i in range(4):
        stage = f"encoder.downsamples.{i}.downsamples"
        y = res(res(x, stage + ".0"), stage + ".1")
        if i < 3:
            y = F.conv2d(F.pad(y[None], (0, 1, 0, 1)), w(stage + ".2.resample.1.weight"),
                         w(stage + ".2.resample.1.bias"), stride=2)[0]
        if i == 0:
            s = avgpool(x)
        elif i in (1, 2):  # interleave(0, avgpool2x2(x)): out[2c] = 0, out[2c + 1] = avgpool(x)[c]
            a = avgpool(x)
            s = torch.stack([torch.zeros_like(a), a], dim=1).reshape(2 * a.shape[0], *a.shape[1:])
        else:
            s = x
        x = y + s
    x = res(x, "encoder.middle.0")
    qkv = conv1x1(rs(x, w("encoder.middle.1.norm.gamma")), "encoder.middle.1.to_qkv")
    cc, h, ww2 = x.shape
    q, k, v = (qkv[j * cc:(j + 1) * cc].reshape(cc, h * ww2).T for j in range(3))  # [hw, C] each
    att = torch.softmax(q @ k.T / math.sqrt(cc), dim=-1) @ v
    x = x + conv1x1(att.T.reshape(cc, h, ww2), "encoder.middle.1.proj")
    x = res(x, "encoder.middle.2")
    y = conv3(silu(rs(x, w("encoder.head.0.gamma"))), "encoder.head.2")
    z = y.shape[0] // 2
    k1 = w("conv1.weight").reshape(2 * z, 2 * z)[:z]
    mu = torch.einsum("oi,ihw->ohw", k1, y) + w("conv1.bias")[:z, None, None]
    mean32, inv32 = latent_scale(mean, std)
    out = (mu - mean32.to(dtype)[:, None, None]) * inv32.to(dtype)[:, None, None]
    return out[:, None]


# ---------------------------------------------------------------- MAC counts (pixels.md 1.5)

def count_macs(model, height, width):
    """(executed, useful) multiply-accumulates of one single-frame encode at height x width. executed: what
    upstream's modules compute (a 3x3x3 conv over the two front zero frames counts all 27 taps); useful: the 2D
    restatement's (the last temporal tap only), the figure pixels.md 1.5 gives. Attention counts Q K^T and A V."""
    executed, useful = [0], [0]

    def conv_hook(module, inputs, output):
        k = module.weight.shape
        per = k[1] * int(np.prod(k[2:]))
        executed[0] += output.numel() * per
        if isinstance(module, nn.Conv3d):
            useful[0] += output.numel() * k[1] * k[-1] * k[-2]
        else:
            useful[0] += output.numel() * per

    def attn_hook(module, inputs, output):
        b, c, t, h, w = inputs[0].shape
        n = (h * w) ** 2 * c * 2 * b * t
        executed[0] += n
        useful[0] += n

    hooks = [m.register_forward_hook(conv_hook) for m in model.modules() if isinstance(m, (nn.Conv2d, nn.Conv3d))]
    hooks += [m.register_forward_hook(attn_hook) for m in model.modules() if isinstance(m, AttentionBlock)]
    try:
        dtype = next(model.parameters()).dtype
        with torch.no_grad():
            z = model.z_dim
            model.encode(torch.zeros(1, 3, 1, height, width, dtype=dtype), (torch.zeros(z), torch.ones(z)))
    finally:
        for h in hooks:
            h.remove()
    return executed[0], useful[0]


# ---------------------------------------------------------------- self-check

def self_check(dim=16, z_dim=48, sizes=((64, 96), (224, 448)), seed=0, tol=1e-12, log=print):
    """The checks the end-to-end test runs first; returns a list of failure strings (empty = all passed).
    1. encode_2d == the 3D module (float64, one frame) within tol, at each size, with the real mean / std (z 48)
       and with z_dim's first entries for other z; 2. time_conv never runs on one frame; 3. causality: the first
    latent of a 5-frame clip equals the single-frame latent (chunking: 1 frame, then 4); 4. the tensor set is
    upstream's 86 at any width, with 149.6 M parameters at dim 160, z 48 (pixels.md 1.3)."""
    failures = []
    mean = (LATENT_MEAN * 2)[:z_dim]
    std = (LATENT_STD * 2)[:z_dim]
    sd = {k: v.to(torch.float64) for k, v in make_state_dict(dim, z_dim, seed).items()}
    model = build(sd)
    rng = np.random.default_rng(seed)
    for h, w in sizes:
        pixels = rng.integers(0, 256, (3, h, w)).astype(np.float32) * np.float32(2 / 255) - np.float32(1)
        a = encode_image(model, pixels, mean, std)
        b = encode_2d(pixels, sd, mean, std)
        err = float((a - b).abs().max())
        log(f"upstream_wan_vae self-check: 2D restatement vs 3D module at {h} x {w} (dim {dim}, z {z_dim}): max |diff| "
            f"{err:.3g} (max |z| {float(a.abs().max()):.3g}; bar {tol:g})")
        if not err <= tol:
            failures.append(f"2D restatement differs from the 3D module by {err:.3g} at {h} x {w}")
        if tuple(a.shape) != (z_dim, 1, h // 16, w // 16):
            failures.append(f"latent shape {tuple(a.shape)} at {h} x {w}")
    runs = sum(m.time_conv_runs for m in model.modules() if isinstance(m, Resample38))
    if runs:
        failures.append(f"time_conv ran {runs} times on single frames")
    h, w = sizes[0]
    clip = torch.as_tensor(rng.uniform(-1, 1, (1, 3, 5, h, w)))
    with torch.no_grad():
        many = model.encode(clip, latent_scale(mean, std))
        one = model.encode(clip[:, :, :1], latent_scale(mean, std))
    runs = sum(m.time_conv_runs for m in model.modules() if isinstance(m, Resample38))
    err = float((many[:, :, :1] - one).abs().max())
    log(f"upstream_wan_vae self-check: 5-frame clip -> {many.shape[2]} latents; the first equals the single-frame "
        f"latent to {err:.3g}; time_conv ran {runs} times (2 expected: stages 1 and 2 on the second chunk)")
    if many.shape[2] != 2 or err > tol or runs != 2:
        failures.append(f"chunked encode: {many.shape[2]} latents, first-frame diff {err:.3g}, time_conv runs {runs}")
    shapes = expected_shapes(160, 48)
    params = sum(int(np.prod(s)) for s in shapes.values())
    live = live_parameters(shapes)
    log(f"upstream_wan_vae self-check: encoder + conv1 at dim 160, z 48: {len(shapes)} tensors, {params:,} parameters; "
        f"one frame uses {live:,} of them (pixels.md 1.3: 53.9 M)")
    if len(shapes) != 86 or round(params / 1e6, 1) != 149.6 or len(expected_shapes(dim, z_dim)) != 86 or \
            round(live / 1e6, 1) != 53.9:
        failures.append(f"tensor set: {len(shapes)} tensors, {params} parameters, {live} live (pixels.md 1.3: 86, "
                        f"149.6 M, 53.9 M)")
    return failures


def _load_upstream(path):
    """Imports upstream's own wan_video_vae.py from `path` (a checkout's file; never vendored here). Debian has no
    einops or tqdm and torch 1.13 no F.scaled_dot_product_attention: when missing, minimal stand-ins cover exactly
    what its encoder path calls (three rearrange patterns, tqdm as identity, unmasked softmax attention)."""
    import importlib.util
    import types
    try:
        import einops  # noqa: F401
    except ImportError:
        def rearrange(x, pattern, **kw):
            p = " ".join(pattern.replace("->", " -> ").split())
            if p == "b c t h w -> (b t) c h w":
                b, c, t, h, w = x.shape
                return x.permute(0, 2, 1, 3, 4).reshape(b * t, c, h, w)
            if p == "(b t) c h w -> b c t h w":
                bt, c, h, w = x.shape
                return x.reshape(bt // kw["t"], kw["t"], c, h, w).permute(0, 2, 1, 3, 4)
            if p == "b c f (h q) (w r) -> b (c r q) f h w":
                return patchify(x, kw["q"])
            raise NotImplementedError(f"einops stand-in: pattern {pattern!r}")
        sys.modules["einops"] = types.SimpleNamespace(rearrange=rearrange, repeat=None)
    if "tqdm" not in sys.modules:
        try:
            import tqdm  # noqa: F401
        except ImportError:
            sys.modules["tqdm"] = types.SimpleNamespace(tqdm=lambda x, **k: x)
    if not hasattr(F, "scaled_dot_product_attention"):
        F.scaled_dot_product_attention = lambda q, k, v, attn_mask=None: torch.softmax(
            q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), dim=-1) @ v
    spec = importlib.util.spec_from_file_location("upstream_wan_video_vae", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def compare_with_upstream(path, log=print):
    """This file against upstream's VideoVAE38_ itself (float64, random weights through both, strict=False there
    as upstream loads): 1 and 9 frames (chunks 1, 4, 4), both canvases' sizes, z 48 and z 8. Returns failures."""
    up = _load_upstream(path)
    failures = []
    rng = np.random.default_rng(1)
    for dim, z in ((16, 48), (8, 8)):
        model = up.VideoVAE38_(dim=dim, z_dim=z, dec_dim=2 * dim).eval().requires_grad_(False)
        sd = make_state_dict(dim, z, seed=3)
        missing, unexpected = model.load_state_dict(sd, strict=False)
        ours_keys = [k for k in model.state_dict() if k.startswith(("encoder.", "conv1."))]
        if unexpected or [k for k in missing if not k.startswith(("decoder.", "conv2."))] or ours_keys != list(sd):
            failures.append(f"dim {dim}, z {z}: the names or their order differ from upstream's")
        model.double()
        ref = build({k: v.double() for k, v in sd.items()})
        scale = latent_scale((LATENT_MEAN * 2)[:z], (LATENT_STD * 2)[:z])
        for frames, h, w in ((1, 64, 96), (1, 224, 448), (9, 64, 96)):
            x = torch.from_numpy(rng.uniform(-1, 1, (1, 3, frames, h, w)))
            with torch.no_grad():
                a = model.encode(x, [s.clone() for s in scale])
                b = ref.encode(x, scale)
            err = float((a - b).abs().max())
            log(f"upstream_wan_vae: vs upstream's VideoVAE38_.encode, dim {dim}, z {z}, {frames} frame(s) of {h} x {w}: "
                f"max |diff| {err:.3g} (latent {tuple(a.shape[1:])})")
            if a.shape != b.shape or not err <= 1e-12:
                failures.append(f"dim {dim}, z {z}, {frames} x {h} x {w}: differs from upstream by {err:.3g}")
    return failures


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--self-check", action="store_true", help="run self_check() and the MAC counts")
    ap.add_argument("--upstream", metavar="wan_video_vae.py",
                    help="also compare with upstream's own module, imported from this file of a FastWAM checkout")
    ap.add_argument("--dim", type=int, default=16)
    args = ap.parse_args(argv)
    if not args.self_check and not args.upstream:
        ap.print_help()
        return 0
    if args.upstream:
        failures = compare_with_upstream(args.upstream)
        if not args.self_check:
            print("upstream_wan_vae: " + ("equal to upstream" if not failures else "; ".join(failures)))
            return 1 if failures else 0
    failures = (failures if args.upstream else []) + self_check(dim=args.dim)
    model = VideoVAE38Encoder(160, 48).to(torch.float32)
    for h, w, want in ((384, 320, 100.0), (224, 448, 81.6)):
        executed, useful = count_macs(model, h, w)
        print(f"upstream_wan_vae: {h} x {w} at dim 160: {useful / 1e9:.2f} GMAC useful (pixels.md 1.5: {want}), "
              f"{executed / 1e9:.2f} GMAC executed by the 3D convs")
        if round(useful / 1e9, 1) != want:
            failures.append(f"{h} x {w}: {useful / 1e9:.2f} GMAC, pixels.md says {want}")
    for f in failures:
        print("FAILED: " + f)
    print("upstream_wan_vae self-check: " + ("passed" if not failures else f"{len(failures)} failed"))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
