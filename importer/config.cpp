#include "importer/config.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <fstream>
#include <nlohmann/json.hpp>
#include <set>
#include <sstream>
#include <tuple>

#include "base/error.h"
#include "base/text_file.h"
#include "importer/prompt_template.h"
#include "importer/strict_json.h"

namespace wam {
namespace {

using nlohmann::json;

constexpr int kFormatVersion = 1;

// Caps far above any real model (FastWAM: widths <= 14336, 30 layers, a few hundred tokens). The config is
// read before any weight, and the graph builders size their graphs and RoPE tables from it, so without caps
// a few bytes of config.json could demand terabytes, hours or an int64 overflow before the weights are
// compared with it (found by fuzz/export_fuzz.cpp).
constexpr int64_t kMaxWidth = int64_t(1) << 16;          // every width, dimension and head count
constexpr int64_t kMaxLayers = 128;                      // layers of an expert or of the scheduler
constexpr int64_t kMaxTokens = int64_t(1) << 16;         // text_len, horizon, latent_h, latent_w, video tokens
constexpr int64_t kMaxRopeElements = int64_t(1) << 22;   // tokens x head_dim of one RoPE table
constexpr int64_t kMaxCanvasSide = 8192;                 // observation.canvas pixels per side (upstream: 448)
constexpr size_t kMaxCameras = 16;                       // observation.canvas.cameras (upstream: 3)
constexpr size_t kMaxCameraName = 64;

// Reads typed fields of one JSON object, naming `path.field` in every error.
class Fields {
 public:
  Fields(const json& object, std::string path) : j_(object), path_(std::move(path)) {
    if (!j_.is_object()) fail(where(""), "expected an object, got ", shown(j_));
  }

  Fields object(const std::string& key) const { return Fields(get(key), field(key)); }

  int64_t positive_int(const std::string& key, int64_t max = kMaxWidth) const {
    const json& v = get(key);
    if (!v.is_number_integer() || v.get<int64_t>() <= 0) fail(where(key), "expected a positive integer, got ", shown(v));
    if (v.get<int64_t>() > max) fail(where(key), "expected at most ", max, ", got ", shown(v));
    return v.get<int64_t>();
  }

  int64_t positive_even_int(const std::string& key) const {
    const int64_t v = positive_int(key);
    if (v % 2) fail(where(key), "expected a positive even integer, got ", v);
    return v;
  }

  double number(const std::string& key, double low, double high, bool open_low = false) const {
    const json& v = get(key);
    if (!v.is_number()) fail(where(key), "expected a number, got ", shown(v));
    const double x = v.get<double>();
    if (!std::isfinite(x) || x < low || x > high || (open_low && x == low))
      fail(where(key), "expected a number in ", open_low ? "(" : "[", low, ", ", high, "], got ", shown(v));
    return x;
  }

  std::string string(const std::string& key) const {
    const json& v = get(key);
    if (!v.is_string()) fail(where(key), "expected a string, got ", shown(v));
    return v.get<std::string>();
  }

  const json& get(const std::string& key) const {
    if (!j_.contains(key)) fail(where(key), "missing");
    return j_.at(key);
  }
  bool has(const std::string& key) const { return j_.contains(key); }

  // A misspelt field must not be silently ignored: every key of the object must be one this engine reads.
  void only(std::initializer_list<const char*> known) const {
    for (const auto& [key, value] : j_.items()) {
      bool ok = false;
      for (const char* k : known) ok = ok || key == k;
      if (!ok) {
        std::string list;
        for (const char* k : known) list += std::string(list.empty() ? "" : ", ") + k;
        fail(where(key), "unknown field (expected one of: ", list, ")");
      }
    }
  }
  std::string field(const std::string& key) const { return path_.empty() ? key : path_ + "." + key; }
  std::string where(const std::string& key) const {
    // The root object has no path: its own errors must read "config.json: expected ...", not "config.json: : ...".
    const std::string path = key.empty() ? path_ : field(key);
    return path.empty() ? "" : path + ": ";
  }
  const json& raw() const { return j_; }

  static std::string shown(const json& v) {
    std::string text = v.dump();
    return text.size() > 60 ? text.substr(0, 57) + "..." : text;
  }

 private:
  const json& j_;
  std::string path_;
};

void read_expert(const Fields& f, ExpertConfig& e) {
  e.hidden_dim = f.positive_int("hidden_dim");
  e.ffn_dim = f.positive_int("ffn_dim");
  e.num_heads = f.positive_int("num_heads");
  e.head_dim = f.positive_even_int("head_dim");
  e.num_layers = f.positive_int("num_layers", kMaxLayers);
  e.text_dim = f.positive_int("text_dim");
  e.freq_dim = f.positive_even_int("freq_dim");
  e.eps = f.number("eps", 0.0, 1.0, true);
}

// [a, b] of integers in [low, kMaxCanvasSide]: a tile's size (low 1) or its position (low 0).
std::array<int64_t, 2> canvas_pair(const Fields& f, const std::string& key, int64_t low) {
  const json& v = f.get(key);
  const char* what = low > 0 ? "2 positive integers" : "2 non-negative integers";
  if (!v.is_array() || v.size() != 2) fail(f.where(key), "expected ", what, ", got ", Fields::shown(v));
  std::array<int64_t, 2> out{};
  for (size_t i = 0; i < 2; ++i) {
    if (!v[i].is_number_integer() || v[i].get<int64_t>() < low || v[i].get<int64_t>() > kMaxCanvasSide)
      fail(f.where(key), "expected ", what, " of at most ", kMaxCanvasSide, ", got ", Fields::shown(v));
    out[i] = v[i].get<int64_t>();
  }
  return out;
}

bool overlaps(const CanvasCamera& a, const CanvasCamera& b) {
  return a.top < b.top + b.height && b.top < a.top + a.height && a.left < b.left + b.width && b.left < a.left + a.width;
}

bool covers(const CanvasCamera& k, int64_t row, int64_t col) {
  return row >= k.top && row < k.top + k.height && col >= k.left && col < k.left + k.width;
}

// observation.canvas (docs/export-format.md): a canvas of the latent's size in pixels, its tiles inside it,
// covering it exactly without overlapping, under unique camera names.
CanvasConfig read_canvas(const Fields& obs, const ModelConfig& c) {
  const Fields f = obs.object("canvas");
  f.only({"height", "width", "resample", "cameras"});
  CanvasConfig canvas;
  canvas.height = f.positive_int("height", kMaxCanvasSide);
  canvas.width = f.positive_int("width", kMaxCanvasSide);
  // The Wan2.2 VAE downsamples by 16 per side, and the DiT patchifies that latent: the canvas is a whole number
  // of patches of 16 x 16 pixels, the latent's size in pixels.
  for (const auto& [key, pixels, patch, latent] : {std::tuple{"height", canvas.height, c.video.patch_size[1], c.latent_h},
                                                   std::tuple{"width", canvas.width, c.video.patch_size[2], c.latent_w}}) {
    if (pixels % (16 * patch))
      fail(f.where(key), "expected a multiple of ", 16 * patch, " (16 for the VAE x the patch's ", patch, "), got ", pixels);
    if (pixels != 16 * latent)
      fail(f.where(key), pixels, " pixels encode to ", pixels / 16, " latent rows or columns, but observation.latent_",
           key[0] == 'h' ? "h" : "w", " is ", latent, " (expected ", 16 * latent, ")");
  }
  canvas.resample = f.string("resample");
  if (canvas.resample != "pil-bilinear")
    fail(f.where("resample"), "expected \"pil-bilinear\" (Pillow's Image.BILINEAR, the only resampling built), got ",
         Fields::shown(f.get("resample")));

  const json& cameras = f.get("cameras");
  if (!cameras.is_array() || cameras.empty() || cameras.size() > kMaxCameras)
    fail(f.where("cameras"), "expected an array of 1 to ", kMaxCameras, " cameras, got ", Fields::shown(cameras));
  for (size_t i = 0; i < cameras.size(); ++i) {
    const Fields cam(cameras[i], f.field("cameras") + "[" + std::to_string(i) + "]");
    cam.only({"name", "fit", "size", "at", "rotate180"});
    CanvasCamera k;
    k.name = cam.string("name");
    const bool plain = std::all_of(k.name.begin(), k.name.end(), [](char ch) {
      return (ch >= 'a' && ch <= 'z') || (ch >= 'A' && ch <= 'Z') || (ch >= '0' && ch <= '9') || ch == '_' || ch == '-';
    });
    if (k.name.empty() || k.name.size() > kMaxCameraName || !plain)
      fail(cam.where("name"), "expected 1 to ", kMaxCameraName, " letters, digits, '_' or '-', got ", Fields::shown(cam.get("name")));
    for (const CanvasCamera& other : canvas.cameras)
      if (other.name == k.name) fail(cam.where("name"), "\"", k.name, "\" is already the name of an earlier camera");
    const std::string fit = cam.string("fit");
    if (fit == "stretch") k.fit = CanvasFit::kStretch;
    else if (fit == "cover") k.fit = CanvasFit::kCover;
    else fail(cam.where("fit"), "expected \"stretch\" or \"cover\", got ", Fields::shown(cam.get("fit")));
    const auto size = canvas_pair(cam, "size", 1);
    const auto at = canvas_pair(cam, "at", 0);
    k.height = size[0], k.width = size[1], k.top = at[0], k.left = at[1];
    const json& rotate = cam.get("rotate180");
    if (!rotate.is_boolean()) fail(cam.where("rotate180"), "expected true or false, got ", Fields::shown(rotate));
    k.rotate180 = rotate.get<bool>();
    if (k.top + k.height > canvas.height || k.left + k.width > canvas.width)
      fail(cam.where("at"), "the ", k.height, " x ", k.width, " tile at [", k.top, ", ", k.left, "] reaches past the ",
           canvas.height, " x ", canvas.width, " canvas");
    for (const CanvasCamera& other : canvas.cameras)
      if (overlaps(k, other))
        fail(cam.where("at"), "the ", k.height, " x ", k.width, " tile at [", k.top, ", ", k.left, "] overlaps camera \"",
             other.name, "\"'s ", other.height, " x ", other.width, " tile at [", other.top, ", ", other.left, "]");
    canvas.cameras.push_back(k);
  }
  // Inside and disjoint, the tiles cover the canvas exactly when their areas add up to it. Otherwise name the
  // first uncovered pixel in row-major order: its row is 0 or a tile's bottom edge (the pixel above it is
  // covered), its column 0 or a tile's right edge (likewise the pixel to its left), so only those are tried.
  int64_t area = 0;
  for (const CanvasCamera& k : canvas.cameras) area += k.height * k.width;
  if (area != canvas.height * canvas.width) {
    std::set<int64_t> rows{0}, cols{0};
    for (const CanvasCamera& k : canvas.cameras) rows.insert(k.top + k.height), cols.insert(k.left + k.width);
    for (int64_t row : rows)
      for (int64_t col : cols) {
        if (row >= canvas.height || col >= canvas.width) continue;
        if (std::none_of(canvas.cameras.begin(), canvas.cameras.end(), [&](const CanvasCamera& k) { return covers(k, row, col); }))
          fail(f.where("cameras"), "the tiles cover ", area, " of the ", canvas.height, " x ", canvas.width,
               " canvas's pixels, not [", row, ", ", col, "] (they must cover it exactly)");
      }
    fail(f.where("cameras"), "the tiles cover ", area, " of the ", canvas.height, " x ", canvas.width, " canvas's pixels");
  }
  return canvas;
}

// The video section, the same fields for both families: Wan's DiT.
void read_video(const Fields& top, ModelConfig& c) {
  const Fields video = top.object("video");
  video.only({"hidden_dim", "ffn_dim", "num_heads", "head_dim", "num_layers", "text_dim", "freq_dim", "eps", "in_dim",
              "out_dim", "patch_size"});
  read_expert(video, c.video);
  c.video.in_dim = video.positive_int("in_dim");
  c.video.out_dim = video.positive_int("out_dim");
  const json& patch = video.get("patch_size");
  if (!patch.is_array() || patch.size() != 3) fail("video.patch_size: expected 3 positive integers, got ", Fields::shown(patch));
  for (size_t i = 0; i < 3; ++i) {
    if (!patch[i].is_number_integer() || patch[i].get<int64_t>() <= 0)
      fail("video.patch_size: expected 3 positive integers, got ", Fields::shown(patch));
    if (patch[i].get<int64_t>() > kMaxTokens) fail("video.patch_size: expected at most ", kMaxTokens, ", got ", Fields::shown(patch));
    c.video.patch_size[i] = patch[i].get<int64_t>();
  }
  if (c.video.head_dim < 6) fail("video.head_dim: 3D RoPE needs at least 6, got ", c.video.head_dim);
}

// fastwam's action, context and observation sections (docs/export-format.md).
void read_fastwam(const Fields& top, ModelConfig& c) {
  if (c.video.patch_size[0] != 1) fail("video.patch_size: the first-frame prefix needs a temporal patch of 1, got ", c.video.patch_size[0]);
  const Fields video = top.object("video");
  const Fields action = top.object("action");
  action.only({"hidden_dim", "ffn_dim", "num_heads", "head_dim", "num_layers", "text_dim", "freq_dim", "eps", "action_dim",
               "horizon"});
  read_expert(action, c.action);
  c.action.action_dim = action.positive_int("action_dim");
  c.action.horizon = action.positive_int("horizon", kMaxTokens);

  // Joint attention concatenates both experts' q/k/v per layer: heads, head size and depth must agree.
  for (const char* key : {"num_heads", "head_dim", "num_layers", "text_dim"}) {
    if (video.get(key) != action.get(key))
      fail("action.", key, ": must equal video.", key, " (", Fields::shown(video.get(key)), ") for joint attention, got ",
           Fields::shown(action.get(key)));
  }
  if (c.action.attn_dim() > kMaxWidth)
    fail("action.num_heads: num_heads x head_dim = ", c.action.attn_dim(), " exceeds ", kMaxWidth);
  if (c.action.horizon * c.action.head_dim > kMaxRopeElements)
    fail("action.horizon: horizon x head_dim = ", c.action.horizon * c.action.head_dim, " exceeds ", kMaxRopeElements,
         " (the action RoPE table)");

  const Fields context = top.object("context");
  context.only({"text_len", "proprio_dim", "prompt_template"});
  c.text_len = context.positive_int("text_len", kMaxTokens);
  c.proprio_dim = context.positive_int("proprio_dim");
  if (context.has("prompt_template")) {
    // What `wam run --instruction` formats the instruction into (runtime/text_cache.h); checked here so that a
    // bad template fails at import, naming the field, not at the first call.
    c.prompt_template = context.string("prompt_template");
    with_context("context.prompt_template", [&] { check_prompt_template(c.prompt_template); });
  }
  const Fields obs = top.object("observation");
  obs.only({"latent_h", "latent_w", "canvas", "encoder", "latent_mean", "latent_std"});
  c.latent_h = obs.positive_int("latent_h", kMaxTokens);
  c.latent_w = obs.positive_int("latent_w", kMaxTokens);
  if (c.latent_h % c.video.patch_size[1]) fail("observation.latent_h: ", c.latent_h, " is not divisible by the patch height ", c.video.patch_size[1]);
  if (c.latent_w % c.video.patch_size[2]) fail("observation.latent_w: ", c.latent_w, " is not divisible by the patch width ", c.video.patch_size[2]);
  if (c.video_tokens() > kMaxTokens || c.video_tokens() * c.video.head_dim > kMaxRopeElements)
    fail("observation: ", c.video_tokens(), " video tokens of head_dim ", c.video.head_dim, " exceed ", kMaxTokens,
         " tokens or ", kMaxRopeElements, " RoPE table elements");
  if (obs.has("canvas")) c.canvas = read_canvas(obs, c);
  if (obs.has("encoder") || obs.has("latent_mean") || obs.has("latent_std")) {
    // The three come together: the encoder names what made the latent, the statistics normalize it.
    c.encoder = obs.string("encoder");
    if (c.encoder != "wan2.2-vae") fail(obs.where("encoder"), "expected \"wan2.2-vae\" (the only image encoder), got \"", c.encoder, "\"");
    for (auto [key, values, positive] : {std::tuple{"latent_mean", &c.latent_mean, false}, std::tuple{"latent_std", &c.latent_std, true}}) {
      const json& v = obs.get(key);
      if (!v.is_array() || int64_t(v.size()) != c.video.in_dim)
        fail(obs.where(key), "expected an array of video.in_dim = ", c.video.in_dim, " numbers, got ", Fields::shown(v));
      for (size_t i = 0; i < v.size(); ++i) {
        const bool ok = v[i].is_number() && std::isfinite(v[i].get<double>()) && (!positive || v[i].get<double>() > 0) &&
                        std::abs(v[i].get<double>()) < 1e6;
        if (!ok) fail(obs.where(key), "[", i, "] = ", Fields::shown(v[i]), ": expected a finite number", positive ? " > 0" : "", " below 1e6 in magnitude");
        values->push_back(v[i].get<float>());
      }
    }
  }
}

// motus's action, und, context and observation sections (docs/export-format.md, "family motus"): three experts
// of different widths in one attention, in the video's head space.
void read_motus(const Fields& top, ModelConfig& c) {
  if (c.video.patch_size != std::array<int64_t, 3>{1, 2, 2})
    fail("video.patch_size: motus's token grid is [T, latent_h / 2, latent_w / 2] (upstream's grid_sizes), so it must be [1, 2, 2], got ",
         Fields::shown(top.object("video").get("patch_size")));
  if (c.video.hidden_dim != c.video.attn_dim())
    fail("video.hidden_dim: Wan's width is num_heads x head_dim = ", c.video.attn_dim(), ", got ", c.video.hidden_dim);
  const Fields action = top.object("action");
  // No num_heads, head_dim or text_dim: the action expert attends in the video's head space and has no
  // cross-attention.
  action.only({"hidden_dim", "ffn_dim", "num_layers", "freq_dim", "eps", "action_dim", "horizon", "num_registers"});
  c.action.hidden_dim = action.positive_int("hidden_dim");
  c.action.ffn_dim = action.positive_int("ffn_dim");
  c.action.num_layers = action.positive_int("num_layers", kMaxLayers);
  c.action.freq_dim = action.positive_int("freq_dim");
  if (c.action.freq_dim != 256) fail("action.freq_dim: must be 256 (upstream's ActionExpert hard-codes it), got ", c.action.freq_dim);
  c.action.eps = action.number("eps", 0.0, 1.0, true);
  c.action.action_dim = action.positive_int("action_dim");
  c.action.horizon = action.positive_int("horizon", kMaxTokens);
  c.action.num_registers = action.positive_int("num_registers", kMaxTokens);
  c.action.num_heads = c.video.num_heads, c.action.head_dim = c.video.head_dim;

  const Fields und = top.object("und");
  und.only({"hidden_dim", "ffn_dim", "num_layers", "eps", "vlm_input_dim", "vlm_projector_type"});
  c.und.hidden_dim = und.positive_int("hidden_dim");
  c.und.ffn_dim = und.positive_int("ffn_dim");
  c.und.num_layers = und.positive_int("num_layers", kMaxLayers);
  c.und.eps = und.number("eps", 0.0, 1.0, true);
  c.und.vlm_input_dim = und.positive_int("vlm_input_dim");
  c.und.vlm_projector_type = und.string("vlm_projector_type");
  if (projector_layers(c.und.vlm_projector_type) == 0)
    fail("und.vlm_projector_type: expected \"linear\" or \"mlp<N>x_silu\" with N in 1..", kMaxLayers, ", got \"",
         c.und.vlm_projector_type, "\"");

  // The three experts' blocks run side by side, one joint attention per layer.
  for (const auto& [key, layers] : {std::pair{"action", c.action.num_layers}, std::pair{"und", c.und.num_layers}})
    if (layers != c.video.num_layers)
      fail(key, ".num_layers: must equal video.num_layers (", c.video.num_layers, "): the three experts share one attention per layer, got ",
           layers);

  const Fields context = top.object("context");
  context.only({"text_len", "proprio_dim", "vlm_max_len"});
  c.text_len = context.positive_int("text_len", kMaxTokens);
  c.proprio_dim = context.positive_int("proprio_dim");
  c.vlm_max_len = context.positive_int("vlm_max_len", kMaxTokens);

  const Fields obs = top.object("observation");
  obs.only({"latent_h", "latent_w", "num_video_frames"});
  c.latent_h = obs.positive_even_int("latent_h");
  c.latent_w = obs.positive_even_int("latent_w");
  c.num_video_frames = obs.positive_int("num_video_frames", kMaxTokens);
  if (c.num_video_frames % 4)
    fail("observation.num_video_frames: expected a multiple of 4 (the VAE's time stride: 1 + num_video_frames / 4 latent frames), got ",
         c.num_video_frames);
  if (c.action.horizon % c.num_video_frames)
    fail("action.horizon: expected a multiple of observation.num_video_frames (", c.num_video_frames,
         ": upstream's chunk is num_video_frames x video_action_freq_ratio), got ", c.action.horizon);
  const int64_t video = c.latent_frames() * c.video_tokens();
  const int64_t joint = video + c.action_tokens() + c.vlm_max_len;
  if (c.latent_h > kMaxTokens || c.latent_w > kMaxTokens || joint > kMaxTokens || video * c.video.head_dim > kMaxRopeElements)
    fail("observation: ", video, " video tokens, ", joint, " in the joint attention, exceed ", kMaxTokens, " tokens or ",
         kMaxRopeElements, " RoPE table elements");
}

ModelConfig parse(const json& root) {
  const Fields top(root, "");
  // `synth` is what `wam synth` records about how it made the export, `source` what a converter records about
  // the checkpoint it read (scripts/import-fastwam); both informational only. `und` is motus's.
  if (root.is_object() && root.contains("family") && root["family"] == "motus")
    top.only({"format", "format_version", "family", "video", "action", "und", "context", "observation", "schedule", "budgets",
              "interval", "scheduler", "thresholds", "source", "synth"});
  else
    top.only({"format", "format_version", "family", "video", "action", "context", "observation", "schedule", "budgets",
              "interval", "scheduler", "thresholds", "source", "synth"});
  ModelConfig c;
  if (top.string("format") != "anystep-wam-export") fail("format: expected \"anystep-wam-export\", got ", Fields::shown(top.get("format")));
  if (top.positive_int("format_version") != kFormatVersion)
    fail("format_version: this engine reads version ", kFormatVersion, ", got ", Fields::shown(top.get("format_version")));
  c.family = top.string("family");
  if (c.family != "fastwam" && c.family != "motus") fail("family: expected \"fastwam\" or \"motus\", got \"", c.family, "\"");
  read_video(top, c);
  if (c.family == "motus") read_motus(top, c);
  else read_fastwam(top, c);
  top.object("schedule").only({"shift"});
  c.shift = top.object("schedule").number("shift", 0.0, 1000.0, true);
  if (c.family == "motus") {
    if (c.shift != 1.0)
      fail("schedule.shift: motus denoises on the linear schedule t_i = 1 - i/K (upstream's), so it must be 1, got ", c.shift);
    for (const char* key : {"interval", "scheduler", "thresholds"})
      if (top.has(key))
        fail(key, ": not built for family motus yet (issue 22: a motus export is a teacher so far; its interval branch and "
             "scheduler come with its runtime)");
  }

  if (top.has("budgets")) {
    const json& budgets = top.get("budgets");
    if (!budgets.is_array() || budgets.empty()) fail("budgets: expected a non-empty array of integers in 1..64, got ", Fields::shown(budgets));
    for (const json& k : budgets) {
      if (!k.is_number_integer() || k.get<int64_t>() < 1 || k.get<int64_t>() > 64)
        fail("budgets: expected integers in 1..64, got ", Fields::shown(k));
      if (!c.budgets.empty() && k.get<int>() <= c.budgets.back())
        fail("budgets: expected distinct budgets in ascending order, got ", Fields::shown(budgets));
      c.budgets.push_back(k.get<int>());
    }
  } else {
    for (int k = 1; k <= 10; ++k) c.budgets.push_back(k);
  }
  // The interval branch and the scheduler are optional (a plain teacher has neither); thresholds belong to the
  // scheduler and come with it.
  c.has_interval = top.has("interval");
  if (c.has_interval) {
    top.object("interval").only({"gate"});
    c.interval_gate = top.object("interval").number("gate", 0.0, 1.0);
  }
  c.has_scheduler = top.has("scheduler");
  if (!c.has_scheduler) {
    if (top.has("thresholds")) fail("thresholds: given without a scheduler section (the thresholds are the scheduler's)");
  } else {
    const Fields s = top.object("scheduler");
    s.only({"width", "layers", "heads", "ffn", "modalities"});
    c.scheduler.width = s.positive_int("width");
    c.scheduler.layers = s.positive_int("layers", kMaxLayers);
    c.scheduler.heads = s.positive_int("heads");
    c.scheduler.ffn = s.positive_int("ffn");
    if (c.scheduler.width % c.scheduler.heads)
      fail("scheduler.heads: ", c.scheduler.heads, " does not divide scheduler.width ", c.scheduler.width);
    const json& modalities = s.get("modalities");
    if (!modalities.is_array() || modalities.empty()) fail("scheduler.modalities: expected a non-empty array of strings, got ", Fields::shown(modalities));
    std::set<std::string> seen;
    for (const json& m : modalities) {
      if (!m.is_string()) fail("scheduler.modalities: expected strings, got ", Fields::shown(m));
      if (!seen.insert(m.get<std::string>()).second) fail("scheduler.modalities: \"", m.get<std::string>(), "\" listed twice");
      c.scheduler.modalities.push_back(m.get<std::string>());
    }

    const Fields thresholds = top.object("thresholds");
    for (const std::string& m : c.scheduler.modalities) {
      const Fields t = thresholds.object(m);
      t.only({"easy", "hard"});
      c.thresholds[m] = {t.number("easy", 0.0, 1.0), t.number("hard", 0.0, 1.0)};
    }
    for (const auto& [key, value] : thresholds.raw().items())
      if (!seen.count(key)) fail("thresholds.", key, ": not a modality in scheduler.modalities");
  }

  if (top.has("source")) {
    // Provenance: a flat object of strings, numbers, booleans, nulls and arrays of those, kept as written.
    const json& source = top.get("source");
    if (!source.is_object()) fail("source: expected an object, got ", Fields::shown(source));
    auto scalar = [](const json& v) { return v.is_string() || v.is_number() || v.is_boolean() || v.is_null(); };
    for (const auto& [key, value] : source.items()) {
      bool ok = scalar(value);
      if (value.is_array()) ok = std::all_of(value.begin(), value.end(), scalar);
      if (!ok) fail("source.", key, ": expected a string, number, boolean, null or an array of those, got ", Fields::shown(value));
    }
    c.source = source.dump();
  }
  return c;
}

}  // namespace

ModelConfig parse_config(const std::string& json_text, const std::string& file_label) {
  json root;
  root = with_context(file_label, [&] { return parse_strict_json(json_text, "field"); });
  return with_context(file_label, [&] { return parse(root); });
}

ModelConfig read_config(const std::filesystem::path& path) { return parse_config(read_text_file(path), path.string()); }

std::string config_to_json(const ModelConfig& c) {
  auto expert = [](const ExpertConfig& e) {
    return json{{"hidden_dim", e.hidden_dim}, {"ffn_dim", e.ffn_dim}, {"num_heads", e.num_heads}, {"head_dim", e.head_dim},
                {"num_layers", e.num_layers}, {"text_dim", e.text_dim}, {"freq_dim", e.freq_dim}, {"eps", e.eps}};
  };
  const bool motus = c.family == "motus";
  json video = expert(c.video);
  video["in_dim"] = c.video.in_dim;
  video["out_dim"] = c.video.out_dim;
  video["patch_size"] = c.video.patch_size;
  json action = motus ? json{{"hidden_dim", c.action.hidden_dim}, {"ffn_dim", c.action.ffn_dim}, {"num_layers", c.action.num_layers},
                             {"freq_dim", c.action.freq_dim}, {"eps", c.action.eps}}
                      : expert(c.action);
  action["action_dim"] = c.action.action_dim;
  action["horizon"] = c.action.horizon;
  if (motus) action["num_registers"] = c.action.num_registers;
  json context = {{"text_len", c.text_len}, {"proprio_dim", c.proprio_dim}};
  if (motus) context["vlm_max_len"] = c.vlm_max_len;
  if (!c.prompt_template.empty()) context["prompt_template"] = c.prompt_template;
  json observation = {{"latent_h", c.latent_h}, {"latent_w", c.latent_w}};
  if (motus) observation["num_video_frames"] = c.num_video_frames;
  if (c.canvas) {
    json cameras = json::array();
    for (const CanvasCamera& k : c.canvas->cameras)
      cameras.push_back({{"name", k.name}, {"fit", canvas_fit_name(k.fit)}, {"size", json::array({k.height, k.width})},
                         {"at", json::array({k.top, k.left})}, {"rotate180", k.rotate180}});
    observation["canvas"] = {{"height", c.canvas->height}, {"width", c.canvas->width}, {"resample", c.canvas->resample},
                             {"cameras", cameras}};
  }
  if (!c.encoder.empty()) {
    observation["encoder"] = c.encoder;
    observation["latent_mean"] = c.latent_mean;
    observation["latent_std"] = c.latent_std;
  }
  json root = {{"format", "anystep-wam-export"},
               {"format_version", kFormatVersion},
               {"family", c.family},
               {"video", video},
               {"action", action},
               {"context", context},
               {"observation", observation},
               {"schedule", {{"shift", c.shift}}},
               {"budgets", c.budgets}};
  if (motus)
    root["und"] = {{"hidden_dim", c.und.hidden_dim}, {"ffn_dim", c.und.ffn_dim}, {"num_layers", c.und.num_layers},
                   {"eps", c.und.eps}, {"vlm_input_dim", c.und.vlm_input_dim}, {"vlm_projector_type", c.und.vlm_projector_type}};
  if (c.has_interval) root["interval"] = {{"gate", c.interval_gate}};
  if (c.has_scheduler) {
    json thresholds = json::object();
    for (const auto& [m, t] : c.thresholds) thresholds[m] = {{"easy", t.easy}, {"hard", t.hard}};
    root["scheduler"] = {{"width", c.scheduler.width}, {"layers", c.scheduler.layers}, {"heads", c.scheduler.heads},
                         {"ffn", c.scheduler.ffn}, {"modalities", c.scheduler.modalities}};
    root["thresholds"] = thresholds;
  }
  if (!c.source.empty()) root["source"] = json::parse(c.source);
  return root.dump(2) + "\n";
}

}  // namespace wam
