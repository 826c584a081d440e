#include <iostream>

#include "base/error.h"
#include "importer/synth.h"
#include "tools/commands.h"

namespace wam {

Command add_synth_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("synth", "write a complete, deterministic synthetic export with real names");
  auto options = std::make_shared<SynthOptions>();
  auto out = std::make_shared<std::string>();
  auto dtype = std::make_shared<std::string>("f32");
  cmd->add_option("--family", options->family, "model family: fastwam | motus")->default_val("fastwam");
  cmd->add_option("--preset", options->preset, "tiny | small | base | full: widths and depths (motus: tiny | small | full)")
      ->default_val("tiny");
  cmd->add_option("--task", options->task,
                  "robotwin | libero: the layout; robotwin 14-D actions and state at the preset's latent size, "
                  "libero 7-D actions, 8-D state, a 14 x 28 latent (98 video tokens), min/max stats")
      ->default_val("robotwin");
  cmd->add_option("-o,--output", *out, "export directory to create (must not exist or be empty)")->required();
  cmd->add_option("--seed", options->seed, "weight seed")->default_val(0);
  cmd->add_option("--lora-rank", options->lora_rank, "LoRA rank (default: 4 tiny, 16 small, 128 base/full)");
  cmd->add_option("--dtype", *dtype, "weight dtype: f32 | bf16")->default_val("f32");
  cmd->add_option("--shards", options->shards, "write an HF sharded checkpoint with this many shards")->default_val(1);
  cmd->add_flag("--teacher-only", options->teacher_only,
                "the base model alone, as the released FastWAM checkpoints: no adapter/, no scheduler (the same base weights)");
  return {cmd, [=] {
    if (*dtype == "f32") options->dtype = DType::F32;
    else if (*dtype == "bf16") options->dtype = DType::BF16;
    else fail("--dtype: expected f32 or bf16, got '", *dtype, "'");
    synthesize_export(*out, *options, [](const std::string& line) { std::cerr << line << "\n"; });
    std::cout << "wrote " << options->family << " preset " << options->preset << " to " << *out << "\n";
    return 0;
  }};
}

}  // namespace wam
