"""Upstream FastWAM's camera canvases, restated from its deployment code with Pillow and numpy
(yuantianyuan01/FastWAM at 45d8e14; ../shared/specs/pixels.md section 2). The engine's canvas
(runtime/canvas.h) must equal these byte for byte; tests/reference/canvas_test.py compares them.

- RoboTwin, experiments/robotwin/fastwam_policy/deploy_policy.py: `_resize_rgb` (PIL BILINEAR on u8 RGB) of the
  head camera to 320 x 256 and of each wrist to 160 x 128 (W x H), then `_build_robotwin_image_tensor`'s
  `[head ; left | right]`, 384 x 320 (H x W).
- LIBERO, experiments/libero/libero_utils.py `get_libero_image` (each frame `[::-1, ::-1]`) and
  experiments/libero/eval_libero_single.py `_center_crop_resize` to the 224 x 224 of shape_meta.images, then
  `_obs_to_model_input`'s horizontal concatenation (concat_multi_camera "horizontal"), 224 x 448.
- Both: `image * (2.0 / 255.0) - 1.0` on the u8 canvas as a [3, H, W] tensor (`pixels`, here in float32).

`config_canvas` builds any observation.canvas section the same way (Pillow, per camera: rotate, fit, paste),
for layouts upstream has no code for (the synthetic presets' smaller RoboTwin canvases).
"""

import numpy as np
import torch
from PIL import Image


def resize_rgb(image, size_wh):
    """deploy_policy.py _resize_rgb."""
    pil_image = Image.fromarray(image.astype(np.uint8), mode="RGB")
    resized = pil_image.resize(size_wh, resample=Image.BILINEAR)
    return np.asarray(resized, dtype=np.uint8)


def robotwin_canvas(head, left, right):
    """deploy_policy.py _build_robotwin_image_tensor, before the tensor: u8 [384, 320, 3]."""
    head = resize_rgb(head, (320, 256))
    left = resize_rgb(left, (160, 128))
    right = resize_rgb(right, (160, 128))
    bottom = np.concatenate([left, right], axis=1)
    return np.concatenate([head, bottom], axis=0)


def center_crop_resize(image, width, height):
    """eval_libero_single.py _center_crop_resize."""
    pil_image = Image.fromarray(image)
    src_w, src_h = pil_image.size
    scale = max(width / src_w, height / src_h)
    resized = pil_image.resize((round(src_w * scale), round(src_h * scale)), resample=Image.BILINEAR)
    rw, rh = resized.size
    left = max((rw - width) // 2, 0)
    top = max((rh - height) // 2, 0)
    cropped = resized.crop((left, top, left + width, top + height))
    return np.asarray(cropped, dtype=np.uint8)


def libero_canvas(agentview, wrist, height=224, width=224):
    """get_libero_image (both frames rotated 180 degrees), then _obs_to_model_input's two center-crop-resizes
    side by side: u8 [224, 448, 3]."""
    agentview = np.ascontiguousarray(agentview[::-1, ::-1])
    wrist = np.ascontiguousarray(wrist[::-1, ::-1])
    primary = center_crop_resize(agentview, width=width, height=height)
    wrist = center_crop_resize(wrist, width=width, height=height)
    return np.concatenate([primary, wrist], axis=1)


def pixels(canvas):
    """The model's input image from a u8 canvas [H, W, 3]: float32 [3, H, W], `x * (2.0 / 255.0) - 1.0`."""
    x = torch.from_numpy(np.ascontiguousarray(canvas)).permute(2, 0, 1).to(dtype=torch.float32)
    return (x * (2.0 / 255.0) - 1.0).numpy()


def config_canvas(section, frames):
    """Any observation.canvas section (docs/export-format.md) built with Pillow: per camera, in order, the frame
    rotated if `rotate180`, fitted (`stretch`: resize_rgb to the tile; `cover`: center_crop_resize), pasted `at`."""
    out = np.zeros((section["height"], section["width"], 3), np.uint8)
    for camera, frame in zip(section["cameras"], frames, strict=True):
        h, w = camera["size"]
        top, left = camera["at"]
        if camera["rotate180"]:
            frame = np.ascontiguousarray(frame[::-1, ::-1])
        tile = resize_rgb(frame, (w, h)) if camera["fit"] == "stretch" else center_crop_resize(frame, w, h)
        out[top:top + h, left:left + w] = tile
    return out
