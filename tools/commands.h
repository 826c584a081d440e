// The `wam` subcommands; each file registers one on the CLI11 app and runs it.
#pragma once

#include <CLI/CLI.hpp>
#include <functional>
#include <string>

namespace wam {

// A registered subcommand and its body; main() runs the parsed one inside the one error handler.
struct Command {
  CLI::App* app;
  std::function<int()> run;
};

// A motus export is imported, validated and inspected, and its graphs are built (issue 22), but it is not yet compiled
// into a bundle nor run: `wam convert` and `wam run` on one fail here, saying so, instead of deep in the runtime.
void refuse_uncompiled_family(const std::string& export_dir);

Command add_synth_command(CLI::App& app);
Command add_inspect_command(CLI::App& app);
Command add_run_command(CLI::App& app);
Command add_convert_command(CLI::App& app);
Command add_bench_command(CLI::App& app);
Command add_canvas_command(CLI::App& app);
Command add_encode_command(CLI::App& app);
Command add_label_command(CLI::App& app);
Command add_calibrate_command(CLI::App& app);

}  // namespace wam
