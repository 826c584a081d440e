#include <filesystem>
#include <iostream>
#include <nlohmann/json.hpp>

#include "base/error.h"
#include "graph/dump.h"
#include "importer/config.h"
#include "importer/export.h"
#include "importer/safetensors.h"
#include "runtime/engine_runner.h"
#include "runtime/policy.h"
#include "tools/commands.h"
#include "tools/isa_flag.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

bool starts_with(const std::string& s, const std::string& prefix) { return s.rfind(prefix, 0) == 0; }

// Which part of the model a tensor belongs to, for parameter counts.
std::string part_of(const std::string& name) {
  if (name.find(".lora_") != std::string::npos) return "lora";
  if (name.find("interval_embedding") != std::string::npos) return "interval_embedding";
  if (starts_with(name, "mixtures.video.") || starts_with(name, "video_model.wan_model.")) return "video";
  if (starts_with(name, "mixtures.action.") || starts_with(name, "action_expert.")) return "action";
  if (starts_with(name, "und_expert.")) return "und";
  if (starts_with(name, "proprio_encoder.")) return "proprio_encoder";
  return "other";
}

json graph_json(const Graph& g) {
  const GraphStats s = graph_stats(g);
  return {{"nodes", s.nodes}, {"inputs", s.inputs}, {"weights", s.weights}, {"parameters", s.weight_elements},
          {"constants", s.constants}, {"outputs", s.outputs}};
}

// What kind of model this is and where it came from: a teacher-only model runs fixed:K only.
json model_json(const ModelConfig& c, size_t lora_applied, const std::vector<int>& budgets) {
  const std::string kind = c.teacher_only() ? (lora_applied ? "teacher-only (base model with a fused LoRA; no interval branch, no scheduler)"
                                                            : "teacher-only (the base model alone: no adapter, interval branch or scheduler)")
                           : c.has_scheduler ? "AnyStep student with a scheduler"
                                             : "AnyStep student without a scheduler";
  return {{"kind", kind},
          {"teacher_only", c.teacher_only()},
          {"interval_branch", c.has_interval},
          {"scheduler", c.has_scheduler},
          {"default_policy", default_policy(c, budgets).name()},
          {"source", c.source.empty() ? json(nullptr) : json::parse(c.source)},
          {"canvas", c.canvas ? json::parse(config_to_json(c))["observation"]["canvas"] : json(nullptr)}};
}

json inspect_export(const fs::path& dir) {
  const Export ex = load_export(dir);
  json parameters = json::object();
  int64_t total = 0;
  for (const auto& [name, t] : ex.weights) {
    parameters[part_of(name)] = parameters.value(part_of(name), int64_t(0)) + t.numel();
    total += t.numel();
  }
  int64_t scheduler = 0;
  for (const auto& [name, t] : ex.scheduler_weights) scheduler += t.numel();
  if (ex.config.has_scheduler) parameters["scheduler"] = scheduler;
  parameters["total"] = total + scheduler;
  json files = json::array();
  for (const auto& f : ex.weight_files) files.push_back(fs::relative(f, dir).string());

  const ModelGraphs graphs = ex.student_graphs();
  const auto& ac = ex.adapter.config;
  json graph_sizes = {{"prologue", graph_json(graphs.prologue)}, {"step", graph_json(graphs.step)}};
  if (ex.config.has_scheduler) graph_sizes["scheduler"] = graph_json(graphs.scheduler);
  json ignored = json::array();
  for (const IgnoredTensors& g : ex.ignored)
    ignored.push_back({{"rule", g.rule}, {"tensors", g.tensors}, {"parameters", g.elements}, {"example", g.example}});
  return {{"path", dir.string()},
          {"kind", "export"},
          {"family", ex.config.family},
          {"weight_files", files},
          {"weight_naming", ex.weight_naming},
          {"tensors", ex.weights.size() + ex.scheduler_weights.size()},
          {"ignored", ignored},
          {"parameters", parameters},
          {"lora", {{"naming", ex.adapter.naming}, {"rank", ac.r}, {"alpha", ac.lora_alpha}, {"use_rslora", ac.use_rslora},
                    {"applied", ex.adapter.lora.size()}, {"expected", ex.lora_expected}}},
          {"budgets", ex.config.budgets},
          {"model", model_json(ex.config, ex.adapter.lora.size(), ex.config.budgets)},
          {"graphs", graph_sizes}};
}

json plan_json(const Plan& p, const Graph& g) {
  const PlanStats& s = p.stats();
  return {{"arena_bytes", s.arena_bytes}, {"lower_bound_bytes", s.lower_bound_bytes}, {"naive_bytes", s.naive_bytes},
          {"flops", s.flops}, {"nodes", g.nodes().size()}, {"weight_bytes_read", s.weight_bytes}};
}

json inspect_bundle(const fs::path& path, std::optional<kernels::Isa> isa) {
  const auto model = EngineModel::load(path, EngineOptions{isa, 1, /*prefault=*/false});
  const Bundle& b = model->bundle();
  const json& m = b.manifest();
  json steps = json::array();
  for (size_t i = 0; i < model->step_count(); ++i) {
    json j = plan_json(model->step(i), b.step(i));
    j["interval"] = {{"t", b.intervals()[i].t}, {"r", b.intervals()[i].r}, {"label", b.intervals()[i].label}};
    steps.push_back(std::move(j));
  }
  const kernels::KernelTable& k = model->prologue().kernels();
  const json& report = m.at("report");
  json plans = {{"prologue", plan_json(model->prologue(), b.prologue())}, {"step", steps}};
  if (model->has_scheduler()) plans["scheduler"] = plan_json(model->scheduler(), b.scheduler());
  if (model->has_instruction()) {
    plans["instruction"] = plan_json(model->instruction(), b.instruction());
    plans["instruction"]["outputs"] = model->instruction().outputs().size();
  }
  if (model->has_encoder()) {
    plans["encoder"] = plan_json(model->encoder(), b.encoder());
    plans["encoder"]["source"] = m.at("encoder");
  }
  return {{"path", path.string()},
          {"kind", "bundle"},
          {"family", m.at("family")},
          {"file_size", b.file_size()},
          {"gemm_dtype", m.at("gemm_dtype")},
          {"budgets", m.at("budgets")},
          {"model", model_json(b.config(), m.at("lora").at("applied").get<size_t>(), m.at("budgets").get<std::vector<int>>())},
          {"lora", m.at("lora")},
          {"isa", std::string(kernels::isa_name(model->isa()))},
          {"kernels", {{"f32_gemm", k.f32_gemm_name}, {"bf16_gemm", k.bf16_gemm_name}, {"attention", k.attention_name}}},
          {"weights_bytes", report.at("weights_bytes")},
          {"packed_weights", {{"count", b.packed_weights().size()}, {"misaligned", b.misaligned_packed_weights()}}},
          {"folded_constants", {{"tensors", report.at("constants")}, {"bytes", report.at("constant_bytes")}}},
          {"step_flops_before_compilation", report.at("step_flops_before")},
          {"report", report},
          {"plans", plans}};
}

json inspect_file(const fs::path& path) {
  const SafetensorsFile file = SafetensorsFile::open(path);
  json tensors = json::array();
  int64_t elements = 0;
  for (const auto& e : file.entries()) {
    tensors.push_back({{"name", e.name}, {"dtype", std::string(dtype_name(e.dtype))}, {"shape", e.shape},
                       {"data_offsets", {e.begin, e.end}}});
    elements += numel(e.shape);
  }
  return {{"path", path.string()}, {"kind", "safetensors"}, {"file_size", file.file_size()}, {"metadata", file.metadata()},
          {"elements", elements}, {"tensors", tensors}};
}

// The model line (and its provenance) of an export or a bundle.
void print_model(const json& j) {
  const json& m = j["model"];
  std::cout << "  model: " << m["kind"].get<std::string>() << "; default policy " << m["default_policy"].get<std::string>();
  if (!m["scheduler"].get<bool>()) std::cout << " (adaptive cannot run: no scheduler)";
  std::cout << "\n";
  if (m["source"].is_object()) {
    std::cout << "  source:";
    for (const auto& [key, value] : m["source"].items())
      std::cout << " " << key << " " << (value.is_string() ? value.get<std::string>() : value.dump()) << ";";
    std::cout << "\n";
  }
  // The camera canvas (wam canvas shows it for given images): size, then each camera's tile in image order.
  if (const json& c = m["canvas"]; c.is_object()) {
    std::cout << "  canvas: " << c["height"] << " x " << c["width"] << " (" << c["resample"].get<std::string>() << "), images in order:";
    for (const json& k : c["cameras"])
      std::cout << " " << k["name"].get<std::string>() << " " << k["size"][0] << "x" << k["size"][1] << " at " << k["at"].dump()
                << " " << k["fit"].get<std::string>() << (k["rotate180"].get<bool>() ? " rotated 180" : "") << ";";
    std::cout << "\n";
  }
}

void print_text(const json& j) {
  if (j["kind"] == "bundle") {
    const json& p = j["plans"];
    std::cout << j["path"].get<std::string>() << ": " << j["family"].get<std::string>() << " bundle, " << j["file_size"]
              << " bytes, GEMM weights " << j["gemm_dtype"].get<std::string>() << ", budgets " << j["budgets"].dump() << "\n"
              << "  lora: " << j["lora"]["applied"] << " of " << j["lora"]["expected"] << " fused; kernels (" << j["isa"].get<std::string>()
              << "): " << j["kernels"]["f32_gemm"].get<std::string>() << ", " << j["kernels"]["bf16_gemm"].get<std::string>() << ", "
              << j["kernels"]["attention"].get<std::string>() << "\n";
    if (const json& w = j["packed_weights"]; w["misaligned"] != 0)
      std::cout << "  packed weights: " << w["misaligned"] << " of " << w["count"]
                << " not 64-byte aligned (written by an older wam; convert again for faster GEMMs)\n";
    auto line = [](const std::string& name, const json& plan) {
      std::cout << "  " << name << ": " << plan["nodes"] << " nodes, " << plan["flops"] << " FLOP, arena " << plan["arena_bytes"]
                << " B (lower bound " << plan["lower_bound_bytes"] << ", naive " << plan["naive_bytes"] << ")\n";
    };
    if (p.contains("instruction"))
      line("instruction (once per instruction, kept while it is unchanged; " + std::to_string(p["instruction"]["outputs"].get<size_t>()) +
               " outputs)",
           p["instruction"]);
    if (p.contains("encoder")) {
      const json& e = p["encoder"]["source"];
      line("encoder (" + e["kind"].get<std::string>() + " from " + e["file"].get<std::string>() + ", width " + std::to_string(e["dim"].get<int64_t>()) +
               ", camera canvas to obs_latent, every call with images)",
           p["encoder"]);
    }
    line("prologue", p["prologue"]);
    line("step (" + std::to_string(p["step"].size()) + " intervals, first)", p["step"][0]);
    if (p.contains("scheduler")) line("scheduler", p["scheduler"]);
    print_model(j);
    return;
  }
  if (j["kind"] == "safetensors") {
    std::cout << j["path"].get<std::string>() << ": valid safetensors, " << j["tensors"].size() << " tensors, "
              << j["elements"] << " elements, " << j["file_size"] << " bytes\n";
    for (const auto& t : j["tensors"])
      std::cout << "  " << t["name"].get<std::string>() << "  " << t["dtype"].get<std::string>() << " "
                << shape_str(t["shape"].get<Shape>()) << "\n";
    return;
  }
  std::cout << j["path"].get<std::string>() << ": " << j["family"].get<std::string>() << " export, "
            << j["tensors"] << " tensors (" << j["weight_naming"].get<std::string>() << " names)\n  parameters:";
  for (const auto& [part, count] : j["parameters"].items()) std::cout << " " << part << " " << count;
  const json& l = j["lora"];
  if (l["naming"].get<std::string>().empty()) std::cout << "\n  lora: none (no adapter/)\n  graphs:";
  else
    std::cout << "\n  lora: " << l["naming"].get<std::string>() << ", rank " << l["rank"] << ", " << l["applied"] << " of "
              << l["expected"] << " target projections adapted\n  graphs:";
  for (const auto& [name, g] : j["graphs"].items())
    std::cout << " " << name << " " << g["nodes"] << " nodes / " << g["parameters"] << " parameters;";
  std::cout << "\n";
  // What the weight files hold that the model does not use, by the rule that recognised it.
  for (const json& g : j["ignored"])
    std::cout << "  ignored: " << g["tensors"] << " tensors, " << g["parameters"] << " parameters: " << g["rule"].get<std::string>()
              << " (e.g. " << g["example"].get<std::string>() << ")\n";
  if (j["family"] == "motus")
    std::cout << "  runtime: not built for motus yet (issue 22): wam convert and wam run refuse it\n";
  print_model(j);
}

}  // namespace

Command add_inspect_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("inspect", "validate and describe an export directory, a .wamb bundle or a .safetensors file");
  struct Args {
    std::string path, graph, isa;
    bool json = false, dot = false;
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("path", a->path, "export directory or .safetensors file")->required();
  cmd->add_flag("--json", a->json, "print JSON");
  cmd->add_option("--graph", a->graph, "print one graph of an export: prologue | step | scheduler | teacher-step");
  cmd->add_flag("--dot", a->dot, "with --graph: Graphviz DOT instead of text");
  cmd->add_option("--isa", a->isa, "for a bundle: the ISA whose kernels to report (default: the best)");
  return {cmd, [a] {
    const fs::path path = a->path;
    if (!fs::exists(path)) fail(path.string(), ": no such file or directory");
    if (!a->graph.empty()) {
      if (!fs::is_directory(path)) fail("--graph needs an export directory");
      const Export ex = load_export(path);
      const ModelGraphs graphs = a->graph == "teacher-step" ? ex.teacher_graphs() : ex.student_graphs();
      const Graph* g = a->graph == "prologue" ? &graphs.prologue
                     : a->graph == "step" || a->graph == "teacher-step" ? &graphs.step
                     : a->graph == "scheduler" ? &graphs.scheduler : nullptr;
      if (!g) fail("--graph: expected prologue, step, scheduler or teacher-step, got '", a->graph, "'");
      if (g == &graphs.scheduler && !ex.config.has_scheduler)
        fail("--graph scheduler: ", path.string(), " has no scheduler (", no_scheduler_reason(ex.config), ")");
      std::cout << (a->dot ? graph_to_dot(*g) : graph_to_text(*g));
      return 0;
    }
    const std::optional<kernels::Isa> isa = parse_isa_flag(a->isa);
    // A safetensors file whose metadata says it is a bundle is inspected as one.
    const bool bundle = !fs::is_directory(path) && SafetensorsFile::open(path).metadata().count("wam.format");
    const json j = fs::is_directory(path) ? inspect_export(path) : bundle ? inspect_bundle(path, isa) : inspect_file(path);
    if (a->json) std::cout << j.dump(2) << "\n";
    else print_text(j);
    return 0;
  }};
}

}  // namespace wam
