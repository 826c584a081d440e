"""config.json's observation.canvas for a --task (docs/export-format.md): the camera canvas upstream's deployment
code builds (../shared/specs/pixels.md section 2; FastWAM 45d8e14), which the engine reproduces from images.

- robotwin (experiments/robotwin/fastwam_policy/deploy_policy.py `_build_robotwin_image_tensor`): the head camera
  resized to 256 x 320 (H x W) on top, the left and right wrists to 128 x 160 each side by side below; 384 x 320.
- libero (experiments/libero/eval_libero_single.py `_center_crop_resize`, libero_utils.py `get_libero_image`):
  agentview and wrist, each rotated 180 degrees (robosuite renders upside down), scaled to cover 224 x 224 and
  center-cropped, side by side; 224 x 448.

These sizes are fixed in upstream's deployment code (RoboTwin) or come with the released run's shape_meta
(LIBERO); a model whose latent is another size (a --config with another video_size) has no canvas upstream
deploys, so none is written for it.
"""

import copy


def _camera(name, fit, size, at, rotate180):
    return {"name": name, "fit": fit, "size": list(size), "at": list(at), "rotate180": rotate180}


CANVASES = {
    "robotwin": {"height": 384, "width": 320, "resample": "pil-bilinear", "cameras": [
        _camera("head", "stretch", (256, 320), (0, 0), False),
        _camera("left", "stretch", (128, 160), (256, 0), False),
        _camera("right", "stretch", (128, 160), (256, 160), False)]},
    "libero": {"height": 224, "width": 448, "resample": "pil-bilinear", "cameras": [
        _camera("agentview", "cover", (224, 224), (0, 0), True),
        _camera("wrist", "cover", (224, 224), (0, 224), True)]},
}


def canvas_section(task, latent_h, latent_w):
    """(section or None, a sentence saying why there is none). The Wan2.2 VAE encodes 16 x 16 pixels into one
    latent position, so the canvas must be 16 times the latent."""
    if task is None:
        return None, "no --task, so no camera layout: feed obs_latent"
    canvas = CANVASES[task]
    if (canvas["height"], canvas["width"]) != (16 * latent_h, 16 * latent_w):
        return None, (f"the {latent_h} x {latent_w} latent is not that of {task}'s {canvas['height']} x "
                      f"{canvas['width']} deployment canvas (its latent is {canvas['height'] // 16} x "
                      f"{canvas['width'] // 16}): feed obs_latent")
    return copy.deepcopy(canvas), None
