// `wam canvas MODEL --images P1,P2[,P3] -o OUT`: the camera canvas a model's VAE would see (runtime/canvas.h),
// built from image files in the order of the model's observation.canvas.cameras. OUT.png: the canvas;
// OUT.safetensors: `canvas` U8 [H, W, 3] and `pixels` F32 [3, H, W] (u8 * 2/255 - 1). docs/run-io.md.
#include <filesystem>
#include <iostream>
#include <nlohmann/json.hpp>

#include "base/error.h"
#include "importer/config.h"
#include "importer/safetensors.h"
#include "runtime/bundle.h"
#include "runtime/canvas.h"
#include "runtime/image_file.h"
#include "tools/camera_files.h"
#include "tools/commands.h"

namespace wam {
namespace {

namespace fs = std::filesystem;

bool ends_with(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}

// The model's config: an export directory's config.json (only that file is read), a config.json itself, or a
// bundle's manifest.
ModelConfig model_config(const fs::path& model) {
  if (!fs::exists(model)) fail(model.string(), ": no such bundle, export directory or config.json");
  if (fs::is_directory(model)) return read_config(model / "config.json");
  if (ends_with(model.string(), ".json")) return read_config(model);
  return Bundle::open(model).config();
}

}  // namespace

Command add_canvas_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("canvas", "build the camera canvas a model sees from image files (PNG or JPEG)");
  struct Args {
    std::string model, output;
    std::vector<std::string> images;
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("model", a->model, "bundle (.wamb), export directory or config.json with an observation.canvas")->required();
  cmd->add_option("--images", a->images, "one image per camera, in the order of observation.canvas.cameras (comma-separated "
                                         "or repeated)")
      ->required()
      ->delimiter(',');
  cmd->add_option("-o,--output", a->output, "OUT.png (the canvas) or OUT.safetensors (canvas U8 [H, W, 3], pixels F32 [3, H, W])")
      ->required();
  return {cmd, [a] {
    const bool png = ends_with(a->output, ".png"), tensors = ends_with(a->output, ".safetensors");
    if (!png && !tensors) fail("-o ", a->output, ": expected a .png or .safetensors file name");
    if (fs::is_directory(a->output)) fail("-o ", a->output, ": is a directory");
    const ModelConfig config = model_config(a->model);
    if (!config.canvas)
      fail(a->model, ": has no observation.canvas in its config (scripts/import-fastwam --task and wam synth write one; "
           "docs/export-format.md)");
    const CanvasConfig& canvas = *config.canvas;
    const CameraFiles files = read_camera_files(a->images);
    const std::vector<RgbImage>& frames = files.frames;
    const RgbImage out = with_context("--images", [&] { return build_canvas(canvas, files.views()); });

    if (png) {
      write_rgb_png(a->output, out.view());
    } else {
      Tensor u8 = Tensor::zeros(DType::U8, {out.height, out.width, 3});
      std::copy(out.pixels.begin(), out.pixels.end(), u8.mutable_data_as<uint8_t>());
      Tensor pixels = Tensor::zeros(DType::F32, {3, out.height, out.width});
      canvas_pixels(out.view(), pixels.mutable_data_as<float>());
      nlohmann::json cameras = nlohmann::json::array(), images = nlohmann::json::array();
      for (size_t i = 0; i < canvas.cameras.size(); ++i) cameras.push_back(canvas.cameras[i].name), images.push_back(a->images[i]);
      write_safetensors(a->output, {{"canvas", u8}, {"pixels", pixels}},
                        {{"cameras", cameras.dump()}, {"images", images.dump()}, {"resample", canvas.resample}});
    }
    std::cout << "canvas " << out.height << " x " << out.width << " (H x W, " << canvas.resample << "):\n";
    for (size_t i = 0; i < canvas.cameras.size(); ++i) {
      const CanvasCamera& k = canvas.cameras[i];
      std::cout << "  " << k.name << ": " << a->images[i] << " " << frames[i].height << " x " << frames[i].width << ", "
                << (k.rotate180 ? "rotated 180, " : "") << canvas_fit_name(k.fit);
      if (k.fit == CanvasFit::kCover) {
        const auto [rh, rw] = cover_size(k, frames[i].height, frames[i].width);
        std::cout << " (resized to " << rh << " x " << rw << ", cropped)";
      }
      std::cout << " to " << k.height << " x " << k.width << " at [" << k.top << ", " << k.left << "]\n";
    }
    std::cout << "wrote " << a->output << "\n";
    return 0;
  }};
}

}  // namespace wam
