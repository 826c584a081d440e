// wam encode: the camera canvas and its latent alone (no policy call), for checking the encoder and for
// computing obs_latent once to replay calls with.
#include <iostream>
#include <nlohmann/json.hpp>

#include "base/error.h"
#include "importer/safetensors.h"
#include "runtime/engine_runner.h"
#include "tools/camera_files.h"
#include "tools/commands.h"
#include "tools/isa_flag.h"

namespace wam {

Command add_encode_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("encode", "encode camera images to the model's obs_latent (canvas + the VAE encoder of a bundle)");
  struct Args {
    std::string model, output, isa;
    std::vector<std::string> images;
    int threads = ThreadPool::default_threads();
    bool json = false;
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("model", a->model, "bundle (.wamb) converted with --vae")->required();
  cmd->add_option("--images", a->images, "one image per camera (PNG or JPEG), in the order of observation.canvas.cameras "
                                         "(comma-separated or repeated)")
      ->required()
      ->delimiter(',');
  cmd->add_option("-o,--output", a->output, "OUT.safetensors: canvas U8 [H, W, 3] and obs_latent F32 [C, 1, h, w]")->required();
  cmd->add_option("--threads", a->threads, "threads of the engine's pool (default: the machine's cores)");
  cmd->add_option("--isa", a->isa, "force a kernel ISA: portable | avx2 | avx512 | avx512bf16 | amx (default: the best, or WAM_ISA)");
  cmd->add_flag("--json", a->json, "print a JSON summary");
  return {cmd, [a] {
    namespace fs = std::filesystem;
    if (fs::is_directory(a->output)) fail("-o ", a->output, ": is a directory");
    if (!fs::is_regular_file(a->model)) fail(a->model, ": not a bundle (wam encode needs a .wamb converted with --vae)");
    const std::optional<kernels::Isa> isa = parse_isa_flag(a->isa);
    const auto engine = EngineModel::load(a->model, EngineOptions{isa, a->threads, true, false});
    const Plan& encoder = engine->encoder();  // fails naming --vae for a bundle without one
    const CameraFiles files = read_camera_files(a->images);
    const std::vector<RgbView> views = files.views();
    const ModelConfig& c = engine->config();
    Tensor canvas = Tensor::zeros(DType::U8, {c.canvas->height, c.canvas->width, 3});
    Tensor latent = Tensor::zeros(DType::F32, encoder.output("obs_latent").shape);
    double canvas_ms = 0, encoder_ms = 0;
    EngineSession session(engine);
    with_context("--images", [&] {
      session.encode(views, canvas.mutable_data_as<uint8_t>(), latent.mutable_data_as<float>(), &canvas_ms, &encoder_ms);
    });
    nlohmann::json images = nlohmann::json::array();
    for (const std::string& path : a->images) images.push_back(path);
    write_safetensors(a->output, {{"canvas", canvas}, {"obs_latent", latent}}, {{"images", images.dump()}, {"model", a->model}});
    if (a->json) {
      std::cout << nlohmann::json{{"output", a->output}, {"canvas_ms", canvas_ms}, {"encoder_ms", encoder_ms},
                                  {"canvas", canvas.shape()}, {"obs_latent", latent.shape()}, {"encoder_flops", encoder.stats().flops}}
                       .dump(2)
                << "\n";
    } else {
      std::cout << "canvas " << c.canvas->height << " x " << c.canvas->width << " in " << canvas_ms << " ms, encoder ("
                << encoder.stats().flops / 1e9 << " GFLOP, " << kernels::isa_name(engine->isa()) << ") in " << encoder_ms
                << " ms; wrote canvas, obs_latent " << shape_str(latent.shape()) << " to " << a->output << "\n";
    }
    return 0;
  }};
}

}  // namespace wam
