#include <algorithm>
#include <filesystem>
#include <iostream>
#include <nlohmann/json.hpp>

#include "base/error.h"
#include "importer/config.h"
#include "importer/weight_check.h"
#include "runtime/bundle.h"
#include "tools/budget_list.h"
#include "tools/commands.h"

namespace wam {

void refuse_uncompiled_family(const std::string& export_dir) {
  const std::filesystem::path config = std::filesystem::path(export_dir) / "config.json";
  if (!std::filesystem::is_regular_file(config)) return;  // the import names what is missing
  const ModelConfig c = read_config(config);
  if (c.family == "motus")
    fail(export_dir, ": family motus: its import, wam inspect and graphs are built, but compiling it into a bundle and running it "
         "(the two-modality runtime) are not yet (issue 22)");
}

Command add_convert_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("convert", "compile an export into one .wamb bundle");
  struct Args {
    std::string export_dir, output, dtype = "f32", budgets, vae;
    bool keep_lora = false, force = false, json = false, check_weights = false;
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("export", a->export_dir, "export directory")->required();
  cmd->add_option("-o,--output", a->output, "bundle to write (.wamb)")->required();
  cmd->add_option("--dtype", a->dtype, "GEMM weight dtype: f32 | bf16")->default_val("f32");
  cmd->add_option("--budgets", a->budgets, "candidate budgets to compile, e.g. 1-10 (default: the export's)");
  cmd->add_option("--vae", a->vae, "the Wan2.2 VAE (Wan2.2_VAE.safetensors) whose encoder turns camera images into obs_latent");
  cmd->add_flag("--keep-lora", a->keep_lora, "keep the low-rank side paths instead of fusing them");
  cmd->add_flag("--force", a->force, "overwrite an existing output");
  cmd->add_flag("--check-weights", a->check_weights, "scan every weight (base, adapter, scheduler) for NaN / Inf first; fail naming them");
  cmd->add_flag("--json", a->json, "print the compiler's report as JSON");
  return {cmd, [a] {
    refuse_uncompiled_family(a->export_dir);
    ConvertOptions o;
    if (a->dtype == "f32") o.dtype = DType::F32;
    else if (a->dtype == "bf16") o.dtype = DType::BF16;
    else fail("--dtype: expected f32 or bf16, got '", a->dtype, "'");
    if (!a->budgets.empty()) o.budgets = parse_budget_list(a->budgets);
    o.keep_lora = a->keep_lora;
    o.force = a->force;
    o.vae = a->vae;
    WeightCheck checked;
    if (a->check_weights) {
      // Before compiling: a NaN folded into the bundle would be much harder to trace back to its tensor.
      checked = check_weights_finite(export_weight_files(load_export(a->export_dir)));
      std::cerr << "checked " << checked.tensors << " weight tensors (" << checked.values << " values): all finite\n";
    }
    nlohmann::json report = convert_export(a->export_dir, a->output, o, [](const std::string& line) { std::cerr << line << "\n"; });
    if (a->check_weights) report["weights_checked"] = {{"tensors", checked.tensors}, {"values", checked.values}};
    if (a->json) std::cout << report.dump(2) << "\n";
    else std::cout << "wrote " << a->output << "\n";
    return 0;
  }};
}

}  // namespace wam
