// Writes the fuzz targets' seed corpora: make_seeds CORPUS_DIR (fuzz/corpus) fills CORPUS_DIR/<target>/.
//
// Seeds come from a `wam synth --preset tiny` export, made here with the same code (importer/synth.h), and are
// then shrunk so each one is a few KB: the tiny config with every dimension cut to its minimum (one layer,
// one head of 6, width 8, two budgets), its weights re-made for those shapes under the same names, and the
// tiny export's adapter_config.json (its target_modules regex, modules_to_save), stats.json (truncated) and
// file layout. libFuzzer mutates bytes, so a seed far from a valid file would waste the run: make_seeds loads
// every export and bundle seed before writing it, and fails if one does not load.
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <nlohmann/json.hpp>
#include <regex>
#include <set>
#include <string>
#include <unistd.h>
#include <vector>

#include "base/error.h"
#include "base/random.h"
#include "fuzz/fuzz_util.h"
#include "graph/builders/blocks.h"
#include "graph/builders/fastwam.h"
#include "importer/config.h"
#include "importer/export.h"
#include "importer/safetensors.h"
#include "importer/synth.h"
#include "runtime/bundle.h"
#include "runtime/call_io.h"
#include "runtime/engine_runner.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using Files = std::vector<std::pair<std::string, std::string>>;
using Tensors = std::vector<std::pair<std::string, Tensor>>;

std::string read_bytes(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) fail(path.string(), ": cannot read");
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

void write_bytes(const fs::path& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out << bytes;
  if (!out) fail(path.string(), ": cannot write");
}

// A scratch directory of this program, removed at exit.
struct Work {
  fs::path dir;
  Work() {
    std::string pattern = (fs::temp_directory_path() / "wam-make-seeds-XXXXXX").string();
    if (!::mkdtemp(pattern.data())) fail("mkdtemp failed");
    dir = pattern;
  }
  ~Work() {
    std::error_code ec;
    fs::remove_all(dir, ec);
  }
};

std::string safetensors_bytes(const fs::path& scratch, const Tensors& tensors, const std::map<std::string, std::string>& metadata = {}) {
  const fs::path path = scratch / "seed.safetensors";
  write_safetensors(path, tensors, metadata);
  std::string bytes = read_bytes(path);
  fs::remove(path);
  return bytes;
}

// Deterministic values in [-0.5, 0.5) keyed by the tensor's name, in `dtype`.
Tensor make_tensor(const std::string& name, const Shape& shape, DType dtype) {
  const uint64_t key = stream_key(0, name);
  std::vector<float> values(size_t(numel(shape)));
  for (size_t i = 0; i < values.size(); ++i) values[i] = 0.5f * uniform_at(key, i);
  if (dtype == DType::F32) return Tensor::from_f32(shape, values);
  Tensor t = Tensor::zeros(dtype, shape);
  auto* out = t.mutable_data_as<uint16_t>();
  for (size_t i = 0; i < values.size(); ++i) out[i] = dtype == DType::BF16 ? f32_to_bf16(values[i]) : f32_to_f16(values[i]);
  return t;
}

// The tiny preset with every dimension at the smallest the format allows (docs/export-format.md).
ModelConfig shrink(ModelConfig c) {
  for (ExpertConfig* e : {static_cast<ExpertConfig*>(&c.video), static_cast<ExpertConfig*>(&c.action)}) {
    e->hidden_dim = 8, e->ffn_dim = 8, e->num_heads = 1, e->head_dim = 6, e->num_layers = 1;
    e->text_dim = 4, e->freq_dim = 4;
  }
  c.video.in_dim = c.video.out_dim = 2;
  c.video.patch_size = {1, 2, 2};
  c.action.action_dim = 2, c.action.horizon = 2;
  c.text_len = 2, c.proprio_dim = 2, c.latent_h = 2, c.latent_w = 2;
  c.canvas.reset();  // the tiny preset's canvas is 16 x its latent: it would no longer match
  c.budgets = {1, 2};
  c.scheduler.width = 4, c.scheduler.layers = 1, c.scheduler.heads = 1, c.scheduler.ffn = 4;
  return c;
}

std::vector<double> first(const json& values, int64_t count) {
  std::vector<double> out;
  for (int64_t i = 0; i < count; ++i) out.push_back(values.at(size_t(i)).get<double>());
  return out;
}

bool ends_with(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}

struct ExportSeed {
  DType base_dtype = DType::F32;
  DType adapter_dtype = DType::F32;
  bool sharded = false;
};

// The shrunk export's files (names as in fuzz_util.h export_file_names()).
Files shrunk_export(const fs::path& tiny, const fs::path& scratch, const ExportSeed& seed) {
  const ModelConfig c = shrink(read_config(tiny / "config.json"));
  json adapter_config = json::parse(read_bytes(tiny / "adapter" / "adapter_config.json"));
  const int64_t rank = 1;
  adapter_config["r"] = rank;
  adapter_config["lora_alpha"] = 1.0;
  const std::regex targets(adapter_config.at("target_modules").get<std::string>());

  // The adapted projections, chosen by the tiny export's own target_modules (as `wam synth` chooses them).
  const ModelGraphs base = build_fastwam(c, FastWamOptions{{}, true});
  LoraMap lora;
  for (const Graph* g : {&base.prologue, &base.step})
    for (ValueId id : g->weights()) {
      const std::string& name = g->value(id).name;
      if (!ends_with(name, ".weight") || g->value(id).shape.size() != 2) continue;
      const std::string module = name.substr(0, name.size() - 7);
      if (std::regex_match(module, targets)) lora[module] = LoraSpec{rank, 1.0, false};
    }
  const ModelGraphs adapted = build_fastwam(c, FastWamOptions{lora, true});
  Tensors base_tensors, adapter_tensors, scheduler_tensors;
  std::set<std::string> seen;
  for (const Graph* g : {&adapted.prologue, &adapted.step})
    for (ValueId id : g->weights()) {
      const Value& v = g->value(id);
      if (!seen.insert(v.name).second) continue;
      const bool in_adapter = v.name.find(".lora_") != std::string::npos || v.name.find("interval_embedding") != std::string::npos;
      if (in_adapter) adapter_tensors.emplace_back("base_model.model." + v.name, make_tensor(v.name, v.shape, seed.adapter_dtype));
      else base_tensors.emplace_back(v.name, make_tensor(v.name, v.shape, seed.base_dtype));
    }
  for (ValueId id : adapted.scheduler.weights()) {
    const Value& v = adapted.scheduler.value(id);
    scheduler_tensors.emplace_back(v.name, make_tensor("scheduler." + v.name, v.shape, DType::F32));
  }

  const json tiny_stats = json::parse(read_bytes(tiny / "stats.json"));
  const json stats = {{"state", {{"mean", first(tiny_stats["state"]["mean"], c.proprio_dim)},
                                 {"std", first(tiny_stats["state"]["std"], c.proprio_dim)}}},
                      {"action", {{"mean", first(tiny_stats["action"]["mean"], c.action.action_dim)},
                                  {"std", first(tiny_stats["action"]["std"], c.action.action_dim)}}}};
  Files files = {{"config.json", config_to_json(c)}};
  if (seed.sharded) {
    const size_t half = base_tensors.size() / 2;
    const Tensors one(base_tensors.begin(), base_tensors.begin() + long(half)), two(base_tensors.begin() + long(half), base_tensors.end());
    json weight_map = json::object();
    for (const auto& [name, t] : one) weight_map[name] = "model-00001-of-00002.safetensors";
    for (const auto& [name, t] : two) weight_map[name] = "model-00002-of-00002.safetensors";
    files.emplace_back("model.safetensors.index.json", json{{"metadata", json::object()}, {"weight_map", weight_map}}.dump());
    files.emplace_back("model-00001-of-00002.safetensors", safetensors_bytes(scratch, one, {{"format", "pt"}}));
    files.emplace_back("model-00002-of-00002.safetensors", safetensors_bytes(scratch, two, {{"format", "pt"}}));
  } else {
    files.emplace_back("model.safetensors", safetensors_bytes(scratch, base_tensors, {{"format", "pt"}}));
  }
  files.emplace_back("adapter/adapter_config.json", adapter_config.dump());
  files.emplace_back("adapter/adapter_model.safetensors", safetensors_bytes(scratch, adapter_tensors, {{"format", "pt"}}));
  files.emplace_back("scheduler.safetensors", safetensors_bytes(scratch, scheduler_tensors, {{"format", "pt"}}));
  files.emplace_back("stats.json", stats.dump());
  return files;
}

fs::path write_export(const Files& files, const fs::path& dir) {
  for (const auto& [name, body] : files) {
    fs::create_directories((dir / name).parent_path());
    write_bytes(dir / name, body);
  }
  return dir;
}

void save(const fs::path& corpus, const std::string& target, const std::string& name, const std::string& bytes) {
  fs::create_directories(corpus / target);
  write_bytes(corpus / target / name, bytes);
  std::printf("%s/%s: %zu bytes\n", target.c_str(), name.c_str(), bytes.size());
}

void make_seeds(const fs::path& corpus) {
  Work work;
  const fs::path tiny = work.dir / "tiny";
  synthesize_export(tiny, SynthOptions{});

  // export: single file F32, single file BF16 base with an F16 adapter, HF shards.
  const std::vector<std::pair<std::string, ExportSeed>> exports = {
      {"f32", {}}, {"bf16-f16", {DType::BF16, DType::F16, false}}, {"sharded", {DType::F32, DType::F32, true}}};
  for (const auto& [label, seed] : exports) {
    const Files files = shrunk_export(tiny, work.dir, seed);
    const fs::path dir = write_export(files, work.dir / ("export-" + label));
    (void)load_export(dir);  // a seed must be valid
    save(corpus, "export", label, fuzz::join_files(files));
  }

  // safetensors: the shrunk export's scheduler and adapter files, and one file with every dtype, a rank-0
  // tensor, a zero-size one and metadata.
  const fs::path small = work.dir / "export-f32";
  save(corpus, "safetensors", "scheduler", read_bytes(small / "scheduler.safetensors"));
  save(corpus, "safetensors", "adapter", read_bytes(small / "adapter" / "adapter_model.safetensors"));
  Tensors every;
  for (DType d : {DType::F32, DType::F16, DType::BF16, DType::F64, DType::I64, DType::I32, DType::I16, DType::I8, DType::U8, DType::BOOL}) {
    Tensor t = Tensor::zeros(d, {2, 3});
    auto* bytes = static_cast<unsigned char*>(t.mutable_data());
    for (size_t i = 0; i < t.nbytes(); ++i) bytes[i] = d == DType::BOOL ? uint8_t(i % 2) : uint8_t(17 * i + 3);
    every.emplace_back(cat("t.", dtype_name(d)), t);
  }
  every.emplace_back("scalar", Tensor::from_f32({}, {1.5f}));
  every.emplace_back("empty", Tensor::zeros(DType::F32, {0, 4}));
  save(corpus, "safetensors", "every-dtype", safetensors_bytes(work.dir, every, {{"format", "pt"}, {"note", "seed"}}));

  // bundle: the shrunk export compiled, once plain and once with --keep-lora (teacher plans).
  for (const auto& [label, keep_lora] : {std::pair<std::string, bool>{"f32", false}, {"keep-lora", true}}) {
    const fs::path out = work.dir / (label + ".wamb");
    ConvertOptions options;
    options.keep_lora = keep_lora;
    convert_export(small, out, options);
    (void)EngineModel::load(out, EngineOptions{kernels::Isa::portable, 1});
    save(corpus, "bundle", label, read_bytes(out));
  }

  // run_inputs: what `wam run` writes for the tiny preset (inputs and outputs), and the inputs alone with a
  // U8 text mask.
  const ModelConfig config = preset_config("tiny");
  TensorMap generated;
  (void)complete_inputs(config, {}, 7, generated);
  Tensors inputs(generated.begin(), generated.end());
  Tensor mask = Tensor::zeros(DType::U8, {config.text_len});
  for (int64_t i = 0; i < config.text_len; ++i) mask.mutable_data_as<uint8_t>()[i] = uint8_t(i < config.text_len - 2);
  Tensors with_mask = inputs;
  with_mask.emplace_back("text_mask", mask);
  save(corpus, "run_inputs", "inputs-u8-mask", safetensors_bytes(work.dir, with_mask));
  Tensors with_frames = inputs;
  Tensor frames = Tensor::zeros(DType::U8, {3, 6, 8, 3});
  for (int64_t i = 0; i < frames.numel(); ++i) frames.mutable_data_as<uint8_t>()[i] = uint8_t(37 * i);
  with_frames.emplace_back("frames", frames);
  save(corpus, "run_inputs", "inputs-frames", safetensors_bytes(work.dir, with_frames));
  Tensors run_output = inputs;
  const Shape chunk = {config.action.horizon, config.action.action_dim};
  for (const char* name : {"action", "action_normalized", "preview"}) run_output.emplace_back(name, make_tensor(name, chunk, DType::F32));
  Tensor budget = Tensor::zeros(DType::I32, {1});
  budget.mutable_data_as<int32_t>()[0] = 4;
  run_output.emplace_back("budget", budget);
  save(corpus, "run_inputs", "run-output",
       safetensors_bytes(work.dir, run_output, {{"policy", "fixed:4"}, {"executor", "reference"}, {"seed", "7"}}));
}

}  // namespace
}  // namespace wam

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: %s CORPUS_DIR (fuzz/corpus)\n", argv[0]);
    return 2;
  }
  try {
    wam::make_seeds(argv[1]);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "make_seeds: %s\n", e.what());
    return 1;
  }
  return 0;
}
