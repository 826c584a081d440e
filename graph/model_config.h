// The model description a graph builder needs, as parsed from an export's config.json by the importer
// (importer/config.h). Field names follow config.json; docs/export-format.md documents each one.
#pragma once

#include <array>
#include <cstdint>
#include <map>
#include <optional>
#include <string>
#include <vector>

namespace wam {

struct ExpertConfig {
  int64_t hidden_dim = 0;
  int64_t ffn_dim = 0;
  int64_t num_heads = 0;
  int64_t head_dim = 0;
  int64_t num_layers = 0;
  int64_t text_dim = 0;
  int64_t freq_dim = 0;
  double eps = 1e-6;
  int64_t attn_dim() const { return num_heads * head_dim; }
};

struct VideoConfig : ExpertConfig {
  int64_t in_dim = 0;
  int64_t out_dim = 0;
  std::array<int64_t, 3> patch_size{1, 2, 2};
};

struct ActionConfig : ExpertConfig {
  int64_t action_dim = 0;
  int64_t horizon = 0;
  int64_t num_registers = 0;  // motus: register tokens after the actions (fastwam has none)
};

// motus's understanding expert (docs/motus.md): no time input and no cross-attention; it attends in the video
// expert's head space. Its input is a VLM's last hidden states, through `vlm_adapter`.
struct UndConfig {
  int64_t hidden_dim = 0;
  int64_t ffn_dim = 0;
  int64_t num_layers = 0;
  double eps = 1e-5;
  int64_t vlm_input_dim = 0;
  // "linear" (one Linear) or "mlp<N>x_silu" (N Linears with SiLU between), upstream's build_mlp names.
  std::string vlm_projector_type;
};

// The Linear layers of a projector type (upstream's build_mlp): "linear" 1, "mlp<N>x_silu" N (N in 1..128);
// 0 for anything else.
inline int64_t projector_layers(const std::string& type) {
  if (type == "linear") return 1;
  const std::string head = "mlp", tail = "x_silu";
  if (type.size() <= head.size() + tail.size() || type.compare(0, head.size(), head) != 0 ||
      type.compare(type.size() - tail.size(), tail.size(), tail) != 0)
    return 0;
  const std::string digits = type.substr(head.size(), type.size() - head.size() - tail.size());
  if (digits.size() > 3 || digits[0] == '0' || digits.find_first_not_of("0123456789") != std::string::npos) return 0;
  const int64_t n = std::stoll(digits);
  return n <= 128 ? n : 0;
}

struct SchedulerConfig {
  int64_t width = 0;
  int64_t layers = 0;
  int64_t heads = 0;
  int64_t ffn = 0;
  std::vector<std::string> modalities;
};

struct Thresholds {
  double easy = 0;
  double hard = 0;
};

// One camera of the observation canvas (observation.canvas.cameras[i]): its frame, optionally rotated by 180
// degrees, is fitted to a height x width tile whose top-left corner is at (top, left) of the canvas.
enum class CanvasFit {
  kStretch,  // "stretch": resized to the tile, aspect ratio not kept (RoboTwin's deployment)
  kCover,    // "cover": scaled to cover the tile, aspect ratio kept, then center-cropped (LIBERO's)
};

inline const char* canvas_fit_name(CanvasFit fit) { return fit == CanvasFit::kCover ? "cover" : "stretch"; }

struct CanvasCamera {
  std::string name;
  CanvasFit fit = CanvasFit::kStretch;
  int64_t height = 0, width = 0;  // size
  int64_t top = 0, left = 0;      // at
  bool rotate180 = false;
  bool operator==(const CanvasCamera&) const = default;
};

// observation.canvas: the one RGB image the camera frames are pasted into, the VAE encoder's input
// (runtime/canvas.h builds it; docs/export-format.md gives the rules). Tiles cover it exactly.
struct CanvasConfig {
  int64_t height = 0, width = 0;
  std::string resample = "pil-bilinear";  // the only one: Pillow's Image.BILINEAR (runtime/pil_resize.h)
  std::vector<CanvasCamera> cameras;      // in the order images are given
  bool operator==(const CanvasConfig&) const = default;
};

struct ModelConfig {
  std::string family;  // "fastwam" or "motus"
  VideoConfig video;
  ActionConfig action;  // motus: attends in the video's head space (num_heads, head_dim copied from video), no text
  UndConfig und;        // motus only
  int64_t text_len = 0;       // context.text_len
  int64_t proprio_dim = 0;    // context.proprio_dim
  int64_t vlm_max_len = 0;    // motus: context.vlm_max_len, the most VLM feature rows a call may give
  // context.prompt_template: what an instruction is formatted into before its text embeddings are looked up
  // (importer/prompt_template.h, runtime/text_cache.h). Empty: none given, so `wam run --instruction` refuses.
  std::string prompt_template;
  int64_t latent_h = 0;       // observation.latent_h
  int64_t latent_w = 0;       // observation.latent_w
  int64_t num_video_frames = 0;  // motus: observation.num_video_frames, predicted frames (a multiple of 4)
  std::optional<CanvasConfig> canvas;  // observation.canvas; absent: images cannot be fed, only obs_latent
  // observation.encoder ("wan2.2-vae"), latent_mean and latent_std (video.in_dim each): the image encoder the
  // latent comes from and its per-channel normalization z = (mu - mean) / std. Empty: not given (a bundle
  // then takes no --vae, and images cannot be fed).
  std::string encoder;
  std::vector<float> latent_mean, latent_std;
  double shift = 1.0;         // schedule.shift
  std::vector<int> budgets;   // candidate budgets K, ascending
  // The two AnyStep parts are optional: a plain teacher (the released FastWAM checkpoints) has neither.
  bool has_interval = true;   // the `interval` section: the student's interval branch (AnyFlow conditioning)
  double interval_gate = 0;   // interval.gate
  bool has_scheduler = true;  // the `scheduler` and `thresholds` sections, with scheduler.safetensors
  SchedulerConfig scheduler;
  std::map<std::string, Thresholds> thresholds;  // per modality
  // The `source` object: where the export came from (converter, checkpoint file and sha256, ...), as JSON
  // text; informational, shown by `wam inspect`, never read by a graph. Empty: none.
  std::string source;

  // A teacher-only model: the base model alone, no interval branch and no scheduler. Its adapter, if any,
  // is fused like a student's.
  bool teacher_only() const { return !has_interval && !has_scheduler; }

  // The tokens of one latent frame (fastwam's whole video prefix).
  int64_t video_tokens() const {
    return (latent_h / video.patch_size[1]) * (latent_w / video.patch_size[2]);
  }
  int64_t context_tokens() const { return text_len + 1; }  // fastwam: text + the proprio token
  // motus: the latent's frames (the conditioning frame and num_video_frames / 4 predicted ones), and the action
  // stream's tokens [state ; H actions ; registers].
  int64_t latent_frames() const { return 1 + num_video_frames / 4; }
  int64_t action_tokens() const { return 1 + action.horizon + action.num_registers; }
};

}  // namespace wam
