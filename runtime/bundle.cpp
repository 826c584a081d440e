#include "runtime/bundle.h"

#include <chrono>
#include <cmath>
#include <cstring>
#include <set>

#include "base/error.h"
#include "base/random.h"
#include "engine/plan.h"
#include "engine/reference_executor.h"
#include "graph/builders/fastwam.h"
#include "graph/builders/wan_vae.h"
#include "graph/serialize.h"
#include "importer/config.h"
#include "importer/strict_json.h"
#include "importer/wan_vae.h"
#include "kernels/kernels.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;


// Names of the weights that some graph multiplies by (input 1 of a GEMM): these are stored packed.
std::set<std::string> gemm_weights(const std::vector<const Graph*>& graphs) {
  std::set<std::string> names;
  for (const Graph* g : graphs)
    for (const Node& n : g->nodes())
      if (gemm_op(n.op)) names.insert(g->value(n.inputs[1]).name);
  return names;
}

std::string hex(uint64_t v) {
  char text[17];
  std::snprintf(text, sizeof text, "%016llx", static_cast<unsigned long long>(v));
  return text;
}

uint64_t manifest_checksum(const std::string& text) { return fnv1a(text); }

// The most fp32 values of a weight the bundle writer resolves at once (64 MiB).
constexpr int64_t kPackBlockFloats = int64_t(16) << 20;

// A weight's values as floats: an F32 tensor's own bytes, any other float dtype widened into `widened`.
const float* f32_values(const Tensor& t, std::vector<float>& widened) {
  if (t.dtype() == DType::F32) return t.data_as<float>();
  widened = t.to_f32();
  return widened.data();
}

// stats.json's form, so that parse_stats reads the manifest's copy back (the gate section only if present).
json stats_json(const NormStats& s) {
  json out = {{"state", {{"mean", s.state_mean}, {"std", s.state_std}}}, {"action", {{"mean", s.action_mean}, {"std", s.action_std}}}};
  if (s.gate)
    out["gate"] = {{"coordination", s.gate->coordination}, {"visual", s.gate->visual}, {"combined", s.gate->combined},
                   {"arms", s.gate->arms}, {"max_budget", s.gate->max_budget}, {"gamma", s.gate->gamma}};
  return out;
}

// The manifest's checksum detects damage, not a hostile writer (anyone can recompute it), so the loader
// trusts no number in it. Before a graph is rebuilt, every number that becomes a size (a dimension, a shape's
// element count, an attribute) is bounded by kMaxCount, which keeps the IR's shape arithmetic (products of
// two such numbers) inside int64. The real models are far below it (the largest tensor of `full`: 44M).
constexpr double kMaxCount = 2147483648.0;  // 2^31

void check_graph_numbers(const json& g, const std::string& label) {
  const json& values = g.at("values");
  const json& nodes = g.at("nodes");
  if (!values.is_array() || !nodes.is_array()) fail("graph '", label, "': values and nodes must be arrays");
  auto count_of = [&](const json& list, bool allow_negative, const std::string& what) {
    if (!list.is_array()) fail("graph '", label, "': ", what, " must be an array of integers, got ", list.type_name());
    double count = 1;
    for (const json& d : list) {
      const bool ok = d.is_number_integer() && !(d.is_number_unsigned() && d.get<uint64_t>() > uint64_t(kMaxCount)) &&
                      (allow_negative || d.get<int64_t>() >= 0) && std::fabs(double(d.get<int64_t>())) <= kMaxCount;
      if (!ok) fail("graph '", label, "': ", what, " holds ", d.dump(), " (expected integers of magnitude at most 2^31)");
      count *= std::fabs(double(d.get<int64_t>()));
    }
    if (count > kMaxCount) fail("graph '", label, "': ", what, " spans more than 2^31 elements");
  };
  for (size_t i = 0; i < values.size(); ++i)
    if (!values[i].is_null()) count_of(values[i].at("shape"), false, cat("the shape of value ", i));
  for (size_t i = 0; i < nodes.size(); ++i) {
    for (const auto& [key, x] : nodes[i].at("scalars").items())
      if (!x.is_number() || !(std::fabs(x.get<double>()) <= kMaxCount))
        fail("graph '", label, "': node ", i, " attribute '", key, "' is ", x.dump(), " (expected a number of magnitude at most 2^31)");
    for (const auto& [key, list] : nodes[i].at("lists").items()) count_of(list, true, cat("node ", i, " attribute '", key, "'"));
  }
}

// A session copies its inputs into a graph's input slots and reads its outputs by name, with buffers sized by
// the config: every input of `compiled` must be an input of `built` (the builder's graph for this config) or
// an output of `provider` (for a step the prologue, for the prologue the instruction graph), with the same
// dtype and shape; every output of `built` named in `outputs` must be an output of `compiled` with its dtype
// and shape.
void check_interface(const Graph& compiled, const Graph& built, const Graph* provider, const std::vector<std::string>& outputs) {
  const std::string what = cat("graph '", compiled.name(), "'");
  for (const auto& [name, id] : compiled.outputs())
    if (id < 0 || size_t(id) >= compiled.values().size()) fail(what, ": output '", name, "' names value ", id, ", which does not exist");
  auto output_of = [](const Graph& g, const std::string& name) -> const Value* {
    for (const auto& [n, id] : g.outputs())
      if (n == name) return &g.value(id);
    return nullptr;
  };
  for (ValueId id : compiled.inputs()) {
    const Value& v = compiled.value(id);
    const ValueId b = built.find(v.name);
    const Value* want = b >= 0 && built.value(b).role == Role::Input ? &built.value(b) : provider ? output_of(*provider, v.name) : nullptr;
    if (!want) fail(what, ": input '", v.name, "' is not an input of this config's graph", provider ? cat(" nor an output of '", provider->name(), "'") : "");
    if (want->dtype != v.dtype || want->shape != v.shape)
      fail(what, ": input '", v.name, "' is ", dtype_name(v.dtype), shape_str(v.shape), ", this config needs ", dtype_name(want->dtype),
           shape_str(want->shape));
  }
  for (const std::string& name : outputs) {
    const Value* want = output_of(built, name);
    const Value* have = output_of(compiled, name);
    if (!want) fail(what, ": this config's graph has no output '", name, "'");
    if (!have) fail(what, ": no output '", name, "'");
    if (want->dtype != have->dtype || want->shape != have->shape)
      fail(what, ": output '", name, "' is ", dtype_name(have->dtype), shape_str(have->shape), ", this config needs ",
           dtype_name(want->dtype), shape_str(want->shape));
  }
}

}  // namespace

json convert_export(const fs::path& export_dir, const fs::path& out, const ConvertOptions& options,
                    const std::function<void(const std::string&)>& progress) {
  auto say = [&](const std::string& line) { if (progress) progress(line); };
  if (options.dtype != DType::F32 && options.dtype != DType::BF16) fail("--dtype: expected f32 or bf16");
  if (fs::exists(out) && !options.force) fail(out.string(), ": exists; refusing to overwrite it (use --force)");
  if (fs::is_directory(out)) fail(out.string(), ": is a directory");
  const auto start = std::chrono::steady_clock::now();
  const Export ex = load_export(export_dir);
  say(cat("imported ", export_dir.string(), ": ", ex.weights.size() + ex.scheduler_weights.size(), " tensors, LoRA ",
          ex.adapter.lora.size(), " of ", ex.lora_expected, " projections"));
  if (ex.config.teacher_only())
    say("a teacher-only model (no interval branch, no scheduler): its base model becomes the prologue and step plans, "
        "folded per interval; it runs fixed:K, upstream's K-step Euler call");
  else if (!ex.config.has_scheduler)
    say("no scheduler: the bundle runs fixed:K and the gate, not adaptive");
  CompileOptions co;
  co.keep_lora = options.keep_lora;
  co.budgets = options.budgets.empty() ? ex.config.budgets : options.budgets;
  for (int k : co.budgets)
    if (std::find(ex.config.budgets.begin(), ex.config.budgets.end(), k) == ex.config.budgets.end())
      fail("--budgets: ", k, " is not one of the export's budgets");
  ModelGraphs graphs = ex.student_graphs();
  TensorMap weights = ex.all_weights();
  json encoder_info;
  if (!options.vae.empty()) {
    const std::string vae_where = options.vae.string();
    if (!ex.config.canvas) fail("--vae ", vae_where, ": the export's config.json has no observation.canvas (the encoder's input)");
    if (ex.config.encoder.empty())
      fail("--vae ", vae_where, ": the export's config.json has no observation.encoder, latent_mean and latent_std (the latent's "
           "normalization; scripts/import-fastwam writes them)");
    const WanVaeEncoder vae = load_wan_vae_encoder(options.vae);
    if (vae.z != ex.config.video.in_dim)
      fail(vae_where, ": the VAE's latent has ", vae.z, " channels (encoder.head.2.weight), the model's video.in_dim is ", ex.config.video.in_dim);
    graphs.encoder = build_wan_vae_encoder({vae.dim, vae.z, ex.config.canvas->height, ex.config.canvas->width, ex.config.latent_mean, ex.config.latent_std});
    for (const auto& [name, t] : vae.weights) weights[name] = t;
    encoder_info = {{"kind", ex.config.encoder}, {"file", options.vae.filename().string()}, {"dim", vae.dim}, {"z", vae.z},
                    {"tensors", vae.weights.size()}, {"ignored", vae.ignored}, {"prefixed", vae.prefixed}};
    say(cat("VAE encoder from ", vae_where, ": width ", vae.dim, ", ", vae.z, " latent channels, ", vae.weights.size(), " tensors used on one frame, ",
            vae.ignored, " ignored (decoder, conv2, time_conv)"));
  }
  const int64_t flops_before = graph_flops(graphs.step);  // the builder's step, before any pass
  say("compiling: LoRA fusion, hoisting, per-interval folding, fusion");
  const ModelGraphs teacher = ex.teacher_graphs();
  const CompiledModel m = compile_model(ex.config, graphs, weights, co,
                                        [](const Graph& g, const TensorMap& w, const TensorMap& in) { return run_reference(g, w, in); },
                                        options.keep_lora ? &teacher : nullptr);
  say(cat("compiled ", m.steps.size(), " step intervals; LoRA applied ", m.report.count("lora.applied") ? m.report.at("lora.applied") : 0));

  // Tensors: packed GEMM weights, plain weights, constants (deduplicated by content).
  std::vector<const Graph*> all_graphs = {&m.instruction, &m.prologue};
  if (!m.encoder.nodes().empty()) all_graphs.push_back(&m.encoder);
  if (ex.config.has_scheduler) all_graphs.push_back(&m.scheduler);
  for (const Graph& s : m.steps) all_graphs.push_back(&s);
  if (m.teacher) all_graphs.push_back(&m.teacher->prologue), all_graphs.push_back(&m.teacher->step);
  const std::set<std::string> packed = gemm_weights(all_graphs);
  std::vector<TensorSpec> specs;
  std::vector<std::function<void(std::vector<std::byte>&)>> fills;
  json weight_index = json::object();
  uint64_t weight_bytes = 0;
  // The packed weights first: the data section is kDataAlignment-aligned and a packed weight's size is a
  // multiple of 64 bytes (16-column panels of k floats or k/2 bf16 pairs), so every one of them is cache-line
  // aligned in the mapping. Misaligned, each weight vector a GEMM loads spans two lines: on Zen 5, 0-4%
  // slower in bf16 and 6-11% in fp32 on one thread (docs/performance.md).
  for (const bool packed_pass : {true, false}) {
    for (const auto& [name, shape] : m.weight_shapes) {
      if (bool(packed.count(name)) != packed_pass) continue;
      // Each fill resolves its weight (a derived one, LoRA-fused or merged, is computed there), writes it and
      // drops it; the fills run one at a time.
      if (packed_pass) {
        const int64_t n = shape.at(0), k = numel(shape) / n;
        const bool bf16 = options.dtype == DType::BF16;
        const int64_t elements = int64_t(bf16 ? kernels::packed_bf16_elements(n, k) : kernels::packed_f32_elements(n, k));
        specs.push_back({name, options.dtype, {elements}});
        // In blocks of whole 16-row panels, each contiguous in the packed layout, of at most kPackBlockFloats
        // (one panel at least): a derived weight's fp32 copy is computed block by block, so the largest (the
        // layers' cross-attention K/V, merged into one GEMM: [178176, 3072] in `full`) never lives whole.
        const int64_t block = std::max<int64_t>(1, kPackBlockFloats / (k * kernels::kPanel)) * kernels::kPanel;
        // Init-captures: clang 14 cannot capture a structured binding by name.
        fills.push_back([&m, name = name, n, k, bf16, block](std::vector<std::byte>& bytes) {
          for (int64_t begin = 0; begin < n; begin += block) {
            const int64_t end = std::min(n, begin + block);
            const Tensor rows = m.weight_rows(name, begin, end);
            std::vector<float> widened;
            const float* values = f32_values(rows, widened);
            if (bf16) kernels::pack_bf16(values, end - begin, k, reinterpret_cast<uint16_t*>(bytes.data()) + kernels::packed_bf16_elements(begin, k));
            else kernels::pack_f32(values, end - begin, k, reinterpret_cast<float*>(bytes.data()) + kernels::packed_f32_elements(begin, k));
          }
        });
        weight_index[name] = {{"kind", "packed"}, {"shape", shape}, {"dtype", std::string(dtype_name(options.dtype))}};
        weight_bytes += uint64_t(elements) * dtype_size(options.dtype);
      } else {
        specs.push_back({name, DType::F32, shape});
        fills.push_back([&m, name = name](std::vector<std::byte>& bytes) {
          const Tensor t = m.weight(name);
          std::vector<float> widened;
          std::memcpy(bytes.data(), f32_values(t, widened), bytes.size());
        });
        weight_index[name] = {{"kind", "plain"}, {"shape", shape}};
        weight_bytes += uint64_t(numel(shape)) * 4;
      }
    }
  }
  std::map<std::pair<uint64_t, Shape>, std::string> constant_names;  // content -> tensor name
  size_t constant_count = 0;
  uint64_t constant_bytes = 0;
  auto constant_tensor = [&](const Graph& g) {
    return [&](ValueId id) {
      const Tensor& data = g.value(id).data;
      std::string bytes(static_cast<const char*>(data.data()), data.nbytes());
      const auto key = std::make_pair(fnv1a(bytes) ^ uint64_t(data.dtype()), data.shape());
      if (auto it = constant_names.find(key); it != constant_names.end()) return it->second;
      const std::string name = cat("const.", constant_count++);
      specs.push_back({name, data.dtype(), data.shape()});
      fills.push_back([data](std::vector<std::byte>& out) { std::memcpy(out.data(), data.data(), out.size()); });
      constant_bytes += data.nbytes();
      return constant_names[key] = name;
    };
  };

  json steps_constants = json::array();
  json step_graph = graph_to_json(m.steps.front(), constant_tensor(m.steps.front()));
  for (const Graph& s : m.steps) {
    json index = json::object();
    for (ValueId id = 0; id < ValueId(s.values().size()); ++id)
      if (s.value(id).role == Role::Constant) index[s.value(id).name] = constant_tensor(s)(id);
    steps_constants.push_back(std::move(index));
  }
  json intervals = json::array();
  for (const Interval& iv : m.intervals) intervals.push_back({{"t", iv.t}, {"r", iv.r}, {"label", iv.label}});
  json report = m.report;
  report["step_flops_before"] = flops_before;
  report["constants"] = constant_count;
  report["constant_bytes"] = constant_bytes;
  report["weights_bytes"] = weight_bytes;
  json manifest = {{"family", ex.config.family},
                   {"config", json::parse(config_to_json(ex.config))},
                   {"stats", stats_json(ex.stats)},
                   {"gemm_dtype", std::string(dtype_name(options.dtype))},
                   {"budgets", co.budgets},
                   {"keep_lora", options.keep_lora},
                   {"lora", {{"applied", m.report.count("lora.applied") ? m.report.at("lora.applied") : 0}, {"expected", ex.lora_expected}}},
                   {"intervals", intervals},
                   {"graphs", {{"prologue", graph_to_json(m.prologue, constant_tensor(m.prologue))},
                               {"step", step_graph},
                               {"step_constants", steps_constants}}},
                   {"weights", weight_index},
                   {"report", report}};
  if (ex.config.has_scheduler) manifest["graphs"]["scheduler"] = graph_to_json(m.scheduler, constant_tensor(m.scheduler));
  if (!m.instruction.nodes().empty()) manifest["graphs"]["instruction"] = graph_to_json(m.instruction, constant_tensor(m.instruction));
  if (!m.encoder.nodes().empty()) {
    manifest["graphs"]["encoder"] = graph_to_json(m.encoder, constant_tensor(m.encoder));
    manifest["encoder"] = encoder_info;
  }
  if (m.teacher)
    manifest["graphs"]["teacher"] = {{"prologue", graph_to_json(m.teacher->prologue, constant_tensor(m.teacher->prologue))},
                                     {"step", graph_to_json(m.teacher->step, constant_tensor(m.teacher->step))}};
  const std::string text = manifest.dump();
  say(cat("writing ", out.string(), ": ", specs.size(), " tensors, ", (weight_bytes + constant_bytes) >> 20, " MiB"));
  uint64_t total = weight_bytes + constant_bytes, done = 0;
  int reported = 0;
  write_safetensors_streamed(out, specs,
                             {{"wam.format", "anystep-wam-bundle"},
                              {"wam.format_version", std::to_string(kBundleFormatVersion)},
                              {"wam.manifest", text},
                              {"wam.manifest_fnv1a", hex(manifest_checksum(text))}},
                             [&](size_t i, std::vector<std::byte>& bytes) {
                               fills[i](bytes);
                               done += bytes.size();
                               const int percent = total ? int(100 * done / total) : 100;
                               if (total > (64u << 20) && percent / 10 > reported / 10) {
                                 reported = percent;
                                 say(cat("  ", percent, "%"));
                               }
                             });
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  report["convert_seconds"] = seconds;
  // The most derived weights (fp32 copies, whole or a block of rows) alive at once, compilation included: 1
  // unless a fused bias was read beside its fused weight (a folded projection with a LoRA bias delta).
  report["derived_weights_peak_alive"] = m.derived.peak_live_tensors();
  say(cat("done in ", seconds, " s"));
  return report;
}

size_t Bundle::misaligned_packed_weights() const {
  size_t count = 0;
  for (const auto& [name, t] : packed_) count += reinterpret_cast<uintptr_t>(t.data()) % kDataAlignment != 0;
  return count;
}

Bundle Bundle::open(const fs::path& path) {
  Bundle b;
  b.path_ = path;
  b.file_ = std::make_shared<SafetensorsFile>(SafetensorsFile::open(path));
  const std::string where = path.string();
  const auto& meta = b.file_->metadata();
  auto field = [&](const char* key) -> const std::string& {
    auto it = meta.find(key);
    if (it == meta.end()) fail(where, ": not a .wamb bundle (no ", key, " in its metadata)");
    return it->second;
  };
  if (field("wam.format") != "anystep-wam-bundle") fail(where, ": not a .wamb bundle (wam.format is '", field("wam.format"), "')");
  if (field("wam.format_version") != std::to_string(kBundleFormatVersion))
    fail(where, ": bundle format version ", field("wam.format_version"), ", this engine reads version ", kBundleFormatVersion,
         "; convert the export again with this wam");
  const std::string& text = field("wam.manifest");
  if (field("wam.manifest_fnv1a") != hex(manifest_checksum(text)))
    fail(where, ": the manifest does not match its checksum (the file was modified or damaged)");
  return with_context(where, [&] {
    try {
      b.manifest_ = parse_strict_json(text, "manifest field");
      const json& m = b.manifest_;
      b.config_ = parse_config(m.at("config").dump(), "manifest config");
      b.stats_ = parse_stats(m.at("stats").dump(), "manifest stats", b.config_.proprio_dim, b.config_.action.action_dim);
      const auto dtype = dtype_from_name(m.at("gemm_dtype").get<std::string>());
      if (!dtype || (*dtype != DType::F32 && *dtype != DType::BF16)) fail("gemm_dtype: expected F32 or BF16");
      b.gemm_dtype_ = *dtype;
      // Every weight the index names must be in the file with the recorded shape (packed: the packed size).
      std::map<std::string, Shape> shapes;  // every weight's shape in the graphs' terms
      for (const auto& [name, w] : m.at("weights").items()) {
        const Shape shape = w.at("shape").get<Shape>();
        checked_numel(shape, cat("weight '", name, "' in the manifest"));
        shapes[name] = shape;
        if (!b.file_->contains(name)) fail("weight '", name, "' is in the manifest but not in the file");
        const Tensor t = b.file_->tensor(name);
        if (w.at("kind") == "packed") {
          // A GEMM weight [N, K...]: N and K > 0 (N = 0 divided by zero here once; found by fuzz/bundle_fuzz.cpp).
          if (shape.empty() || shape[0] <= 0 || numel(shape) == 0)
            fail("packed weight '", name, "': shape ", shape_str(shape), " in the manifest is not a GEMM weight [N, K] with N, K > 0");
          const int64_t n = shape.at(0), k = numel(shape) / n;
          const size_t expected = b.gemm_dtype_ == DType::BF16 ? kernels::packed_bf16_elements(n, k) : kernels::packed_f32_elements(n, k);
          if (t.dtype() != b.gemm_dtype_ || t.shape() != Shape{int64_t(expected)})
            fail("packed weight '", name, "' is ", dtype_name(t.dtype()), shape_str(t.shape()), ", expected ", dtype_name(b.gemm_dtype_), "[", expected, "]");
          b.packed_[name] = t;
        } else {
          if (t.dtype() != DType::F32 || t.shape() != shape) fail("weight '", name, "' is ", dtype_name(t.dtype()), shape_str(t.shape()), ", expected F32", shape_str(shape));
          b.plain_[name] = t;
        }
      }
      auto constant = [&](const std::string& name) {
        if (!b.file_->contains(name)) fail("constant tensor '", name, "' is not in the file");
        return b.file_->tensor(name);
      };
      const json& graphs = m.at("graphs");
      for (const char* g : {"prologue", "step"}) check_graph_numbers(graphs.at(g), g);
      // The scheduler's graph is there exactly when the config has a scheduler.
      if (graphs.contains("scheduler") != b.config_.has_scheduler)
        fail(b.config_.has_scheduler ? "the config has a scheduler but the bundle no scheduler graph"
                                     : "the bundle has a scheduler graph but its config no scheduler");
      if (b.config_.has_scheduler) check_graph_numbers(graphs.at("scheduler"), "scheduler");
      if (graphs.contains("instruction")) check_graph_numbers(graphs.at("instruction"), "instruction");
      if (graphs.contains("encoder")) check_graph_numbers(graphs.at("encoder"), "encoder");
      if (graphs.contains("teacher"))
        for (const char* g : {"prologue", "step"}) check_graph_numbers(graphs.at("teacher").at(g), cat("teacher ", g));
      b.instruction_ = std::make_unique<Graph>(graphs.contains("instruction") ? graph_from_json(graphs.at("instruction"), constant) : Graph("instruction"));
      b.prologue_ = std::make_unique<Graph>(graph_from_json(graphs.at("prologue"), constant));
      b.encoder_ = std::make_unique<Graph>(graphs.contains("encoder") ? graph_from_json(graphs.at("encoder"), constant) : Graph("encoder"));
      b.scheduler_ = std::make_unique<Graph>(b.config_.has_scheduler ? graph_from_json(graphs.at("scheduler"), constant) : Graph("scheduler"));
      const json& index = graphs.at("step_constants");
      const json& intervals = m.at("intervals");
      if (!index.is_array() || index.size() != intervals.size() || intervals.empty()) fail("step_constants: one entry per interval expected");
      for (size_t i = 0; i < intervals.size(); ++i) {
        b.intervals_.push_back({intervals[i].at("t").get<double>(), intervals[i].at("r").get<double>(), intervals[i].at("label").get<std::string>()});
        // The step's structure with interval i's constants.
        const json& constants = index[i];
        json step = graphs.at("step");
        for (json& v : step.at("values"))
          if (!v.is_null() && v.at("role") == "constant") {
            const std::string name = v.at("name").get<std::string>();
            if (!constants.contains(name)) fail("step_constants[", i, "]: no tensor for constant '", name, "'");
            v["tensor"] = constants.at(name);
          }
        b.steps_.push_back(graph_from_json(step, constant));
      }
      if (graphs.contains("teacher")) {
        b.teacher_prologue_ = std::make_unique<Graph>(graph_from_json(graphs.at("teacher").at("prologue"), constant));
        b.teacher_step_ = std::make_unique<Graph>(graph_from_json(graphs.at("teacher").at("step"), constant));
      }
      // What sessions copy in and out, checked against the graphs this config builds.
      const ModelGraphs student = build_fastwam(b.config_, FastWamOptions{{}, true});
      check_interface(*b.instruction_, student.prologue, nullptr, {});
      check_interface(*b.prologue_, student.prologue, b.instruction_.get(), {});
      if (b.config_.has_scheduler) check_interface(*b.scheduler_, student.scheduler, nullptr, {"risk", "benefit"});
      if (b.has_encoder()) {
        // The canvas in, the prologue's obs_latent out.
        if (!b.config_.canvas) fail("the bundle has an encoder graph but its config no observation.canvas");
        Graph pixels("encoder interface");
        pixels.add_output("obs_latent", pixels.add_input("obs_latent", DType::F32, student.prologue.value(student.prologue.find("obs_latent")).shape));
        pixels.add_input("pixels", DType::F32, {3, 1, b.config_.canvas->height, b.config_.canvas->width});
        check_interface(*b.encoder_, pixels, nullptr, {"obs_latent"});
      }
      for (const Graph& step : b.steps_) check_interface(step, student.step, b.prologue_.get(), {"velocity", "hidden"});
      if (b.teacher_step_) {
        const ModelGraphs teacher = build_fastwam(b.config_, FastWamOptions{{}, false});
        check_interface(*b.teacher_prologue_, teacher.prologue, nullptr, {});
        check_interface(*b.teacher_step_, teacher.step, b.teacher_prologue_.get(), {"velocity", "hidden"});
      }
      // Every weight a graph reads is in the index with the graph's shape.
      // An absent scheduler or instruction graph reads none.
      std::vector<const Graph*> all = {b.instruction_.get(), b.encoder_.get(), b.prologue_.get(), b.scheduler_.get(), &b.steps_.front()};
      if (b.teacher_step_) all.push_back(b.teacher_prologue_.get()), all.push_back(b.teacher_step_.get());
      for (const Graph* g : all)
        for (ValueId id : g->weights()) {
          const Value& v = g->value(id);
          auto it = shapes.find(v.name);
          if (it == shapes.end()) fail("graph '", g->name(), "' reads weight '", v.name, "', which the bundle does not hold");
          if (it->second != v.shape) fail("weight '", v.name, "': ", shape_str(it->second), " in the index, ", shape_str(v.shape), " in graph '", g->name(), "'");
        }
    } catch (const json::exception& e) {
      fail("malformed manifest: ", e.what());
    }
    return std::move(b);
  });
}

}  // namespace wam
