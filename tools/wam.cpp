// `wam`: the engine's command line. Every failure a user can cause ends here as one line on stderr and exit 1.
#include <iostream>

#include "base/error.h"
#include "tools/commands.h"

int main(int argc, char** argv) {
  CLI::App app{"wam: AnyStep world-action models on CPUs"};
  app.require_subcommand(1);
  const wam::Command commands[] = {wam::add_synth_command(app), wam::add_inspect_command(app), wam::add_convert_command(app),
                                     wam::add_run_command(app), wam::add_bench_command(app),
                                     wam::add_canvas_command(app), wam::add_encode_command(app),
                                     wam::add_label_command(app), wam::add_calibrate_command(app)};
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  }
  try {
    for (const wam::Command& command : commands)
      if (command.app->parsed()) return command.run();
  } catch (const wam::Error& e) {
    std::cerr << "wam: error: " << e.what() << "\n";
    return 1;
  } catch (const std::exception& e) {
    std::cerr << "wam: error: " << e.what() << "\n";
    return 1;
  }
  return 1;
}
