// The observation canvas (config.json's observation.canvas, docs/export-format.md): the one RGB image that the
// cameras' frames are pasted into and that the VAE encodes. Upstream FastWAM's deployment path, restated
// (../shared/specs/pixels.md, section 2):
//   - each frame, given in the order of observation.canvas.cameras, is first rotated by 180 degrees if its
//     camera says so (LIBERO: robosuite renders upside down; eval_libero_single.py's get_libero_image);
//   - then fitted to its camera's tile with Pillow's BILINEAR resize (runtime/pil_resize.h):
//       stretch (RoboTwin, deploy_policy.py): resized to the tile's size;
//       cover (LIBERO, _center_crop_resize): scale = max(tile_w / w, tile_h / h), resized to
//         (round(w * scale), round(h * scale)) with Python's round (half to even), then the tile-sized window at
//         left = (rw - tile_w) // 2, top = (rh - tile_h) // 2 cut out;
//   - and pasted at the tile's position. The tiles cover the canvas exactly (the config's parser checks).
// The VAE's input is then u8 * (2/255) - 1 in float32, channels first.
#pragma once

#include <array>
#include <cstdint>
#include <span>
#include <vector>

#include "graph/model_config.h"
#include "runtime/rgb_image.h"

namespace wam {

// The canvas [height, width, 3] of `frames`, one per camera in the config's order. Throws wam::Error naming
// the camera for a wrong number of frames (the first one missing, or how many too many) or an empty or
// over-large frame.
RgbImage build_canvas(const CanvasConfig& canvas, std::span<const RgbView> frames);

// One camera's tile [camera.height, camera.width, 3]: the frame rotated if asked and fitted to the tile.
RgbImage fit_camera(const CanvasCamera& camera, const RgbView& frame);

// The size a cover fit resizes a w x h frame to before cropping, as upstream computes it in Python:
// (round(w * s), round(h * s)) with s = max(tile_w / w, tile_h / h), half to even. {height, width}.
std::array<int64_t, 2> cover_size(const CanvasCamera& camera, int64_t height, int64_t width);

// The VAE's input pixels from a canvas: [3, height, width] float32, u8 * (2/255) - 1 rounded in float32 as
// upstream's fp32 `image * (2.0 / 255.0) - 1.0` is. `out` holds 3 * height * width floats.
void canvas_pixels(const RgbView& canvas, float* out);
std::vector<float> canvas_pixels(const RgbView& canvas);

}  // namespace wam
