// pil_resize_probe: the engine's image decoding and Pillow-exact resize on files, for
// tests/reference/canvas_test.py, which compares the results with Pillow byte for byte.
//
//   pil_resize_probe IN OUT_HEIGHT OUT_WIDTH OUT.png [IN OUT_HEIGHT OUT_WIDTH OUT.png ...]
//
// Each IN (PNG or JPEG) is read as RGB (runtime/image_file.h), resized to OUT_HEIGHT x OUT_WIDTH
// (runtime/pil_resize.h; the same size is a copy, so that shows the decoded image) and written as PNG.
// A failure prints one `pil_resize_probe: error: ...` line and exits 1.
#include <iostream>
#include <string>

#include "base/error.h"
#include "runtime/image_file.h"
#include "runtime/pil_resize.h"

int main(int argc, char** argv) {
  try {
    if (argc < 5 || (argc - 1) % 4 != 0) wam::fail("usage: pil_resize_probe IN OUT_HEIGHT OUT_WIDTH OUT.png [...]");
    for (int i = 1; i < argc; i += 4) {
      const wam::RgbImage in = wam::read_rgb_image(argv[i]);
      const wam::RgbImage out = wam::pil_resize_bilinear(in.view(), std::stoll(argv[i + 1]), std::stoll(argv[i + 2]));
      wam::write_rgb_png(argv[i + 3], out.view());
    }
  } catch (const std::exception& e) {
    std::cerr << "pil_resize_probe: error: " << e.what() << "\n";
    return 1;
  }
  return 0;
}
