// libFuzzer target: `wam run --inputs FILE` (tools/run_command.cpp): the file is opened as safetensors, the
// tensors named like a run's outputs are skipped (a run's output file reproduces it), and the rest go through
// complete_inputs (runtime/call_io.h) for the tiny preset's config, which validates and completes them (with
// the gate policy's camera frames when the file has some); then check_call, the check every policy call
// makes first (sizes, and NaN / Inf / huge values by default).
#include <cstddef>
#include <cstdint>
#include <set>

#include "fuzz/fuzz_util.h"
#include "importer/safetensors.h"
#include "importer/synth.h"
#include "runtime/call_io.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace wam;
  static const ModelConfig config = preset_config("tiny");
  return fuzz::run_one([&] {
    const auto path = fuzz::write_scratch("inputs.safetensors", {reinterpret_cast<const char*>(data), size});
    const SafetensorsFile file = SafetensorsFile::open(path);
    // The same names tools/run_command.cpp passes over.
    const std::set<std::string> outputs = {"action", "action_normalized", "preview", "risk", "benefit", "budget", "evaluations"};
    TensorMap given;
    for (const SafetensorsEntry& e : file.entries())
      if (!outputs.count(e.name)) given[e.name] = file.tensor(e.name);
    TensorMap generated;
    // With camera frames in the file, as the gate policy reads them.
    const bool frames = given.count("frames") != 0;
    const CallInputs in = with_context(path.string(), [&] { return complete_inputs(config, given, 0, generated, frames); });
    CallOutputs out(config);
    check_call(config, input_views(in), out.view, RunOptions{});
  });
}
