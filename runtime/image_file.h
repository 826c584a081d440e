// Camera images from files: PNG and JPEG, decoded by OpenCV, as 8-bit RGB.
//
// What is accepted, decided to match what upstream's Pillow path would see after `Image.open(p).convert("RGB")`:
//   - 8-bit RGB: as is (OpenCV's BGR order swapped back to RGB);
//   - 8-bit gray (and 1-, 2- and 4-bit gray PNGs, which both decoders widen to 8 bits): each value copied to R, G, B;
//   - palette PNGs: the palette's colors (OpenCV expands them);
//   - RGBA and gray + alpha: the alpha dropped, not composited (as convert("RGB") does);
//   - 16-bit PNGs: refused (there is no one right way to 8 bits), naming the file;
//   - JPEG: accepted, but bit-exactness then also depends on the JPEG decoder, which may differ between
//     libraries and versions; PNG is the exact path.
// The file's EXIF orientation is ignored, as Pillow's Image.open ignores it. Any other format (by its first
// bytes, not its name) is refused, and so are PNGs whose chunks are truncated or fail their CRC (checked here,
// before libpng, which would report them on stderr itself) and JPEGs cut short (which libjpeg would decode,
// filling in gray, and Pillow refuses). Errors name the file.
#pragma once

#include <filesystem>

#include "runtime/rgb_image.h"

namespace wam {

RgbImage read_rgb_image(const std::filesystem::path& path);

// Writes `image` as an 8-bit RGB PNG, atomically (base/atomic_file.h).
void write_rgb_png(const std::filesystem::path& path, const RgbView& image);

}  // namespace wam
