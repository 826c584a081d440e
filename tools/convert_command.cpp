#include <algorithm>
#include <iostream>
#include <nlohmann/json.hpp>

#include "base/error.h"
#include "importer/weight_check.h"
#include "runtime/bundle.h"
#include "tools/commands.h"

namespace wam {
namespace {

// "1-10", "1,2,4" or "1-4,8" -> the budgets.
std::vector<int> parse_budgets(const std::string& text) {
  std::vector<int> out;
  size_t pos = 0;
  while (pos <= text.size()) {
    const size_t comma = std::min(text.find(',', pos), text.size());
    const std::string part = text.substr(pos, comma - pos);
    const size_t dash = part.find('-');
    try {
      size_t used = 0;
      const int first = std::stoi(part.substr(0, dash), &used);
      if (used != (dash == std::string::npos ? part.size() : dash)) throw std::invalid_argument(part);
      int last = first;
      if (dash != std::string::npos) {
        last = std::stoi(part.substr(dash + 1), &used);
        if (used != part.size() - dash - 1) throw std::invalid_argument(part);
      }
      if (first < 1 || last < first) throw std::invalid_argument(part);
      for (int k = first; k <= last; ++k)
        if (std::find(out.begin(), out.end(), k) == out.end()) out.push_back(k);
    } catch (const std::logic_error&) {
      fail("--budgets: expected a list like 1-10 or 1,2,4, got '", text, "'");
    }
    pos = comma + 1;
  }
  std::sort(out.begin(), out.end());
  return out;
}

}  // namespace

Command add_convert_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("convert", "compile an export into one .wamb bundle");
  struct Args {
    std::string export_dir, output, dtype = "f32", budgets;
    bool keep_lora = false, force = false, json = false, check_weights = false;
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("export", a->export_dir, "export directory")->required();
  cmd->add_option("-o,--output", a->output, "bundle to write (.wamb)")->required();
  cmd->add_option("--dtype", a->dtype, "GEMM weight dtype: f32 | bf16")->default_val("f32");
  cmd->add_option("--budgets", a->budgets, "candidate budgets to compile, e.g. 1-10 (default: the export's)");
  cmd->add_flag("--keep-lora", a->keep_lora, "keep the low-rank side paths instead of fusing them");
  cmd->add_flag("--force", a->force, "overwrite an existing output");
  cmd->add_flag("--check-weights", a->check_weights, "scan every weight (base, adapter, scheduler) for NaN / Inf first; fail naming them");
  cmd->add_flag("--json", a->json, "print the compiler's report as JSON");
  return {cmd, [a] {
    ConvertOptions o;
    if (a->dtype == "f32") o.dtype = DType::F32;
    else if (a->dtype == "bf16") o.dtype = DType::BF16;
    else fail("--dtype: expected f32 or bf16, got '", a->dtype, "'");
    if (!a->budgets.empty()) o.budgets = parse_budgets(a->budgets);
    o.keep_lora = a->keep_lora;
    o.force = a->force;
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
