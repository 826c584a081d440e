// Pillow's `Image.resize((width, height), Image.BILINEAR)` on an 8-bit RGB image, bit for bit.
//
// Why a hand-made resampler, the only one in the engine: upstream FastWAM builds its camera canvas with
// Pillow (../shared/specs/pixels.md, section 2), and Pillow's BILINEAR is not what OpenCV calls bilinear.
// Pillow antialiases: its triangle filter widens with the downscale factor, so 320 -> 160 takes 4 taps per
// axis (1/8, 3/8, 3/8, 1/8), where cv::resize's INTER_LINEAR takes 2 (no antialiasing) and INTER_AREA averages
// a box; and Pillow rounds to 8 bits between its two passes, in its own fixed point. Any other resize gives the
// VAE different pixels from the ones the model saw in deployment.
//
// The algorithm (Pillow src/libImaging/Resample.c, as the spec restates it):
//   1. Per axis (in -> out pixels): scale = in / out, filterscale = max(scale, 1), support = filterscale.
//      Output pixel o is centered at (o + 0.5) * scale and reads inputs [xmin, xmin + n):
//      xmin = max((int)(center - support + 0.5), 0), n = min((int)(center + support + 0.5), in) - xmin,
//      with weights tri((x + xmin - center + 0.5) / filterscale), tri(t) = max(0, 1 - |t|), divided by their
//      sum, then to fixed point: (int)(w * 2^22 + 0.5). All in double.
//   2. The horizontal pass first (only if the width changes), over just the input rows the vertical pass
//      reads, each output `clamp((2^21 + sum u8 * k) >> 22, 0, 255)`, stored as u8; then the vertical pass
//      (only if the height changes) on that u8 intermediate, the same way. Neither changes: a copy.
// tests/reference/canvas_test.py compares it with Debian's Pillow byte for byte.
#pragma once

#include <cstdint>

#include "runtime/rgb_image.h"

namespace wam {

// Throws wam::Error for an empty or over-large input or output size (sides in 1..kMaxImageSide).
RgbImage pil_resize_bilinear(const RgbView& in, int64_t out_height, int64_t out_width);

}  // namespace wam
