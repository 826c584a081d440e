// `wam convert` streams its derived weights (graph/derived_weights.h): the LoRA-fused and merged projections
// are computed one at a time, inside the bundle writer's fill of each, and dropped once written, so the
// conversion's memory does not grow with the model.
#include <gtest/gtest.h>

#include "importer/synth.h"
#include "runtime/bundle.h"
#include "tests/test_util.h"

namespace wam {
namespace {

// The report counts the derived tensors alive at once over the whole conversion (compilation's folding
// included), through the owner of each resolved tensor's bytes. tiny has every kind: LoRA-fused projections,
// merged q/k/v whose parts are themselves fused (resolved inside the merge), and with --keep-lora merges of
// the base weights. An up-front resolution of them all would show as many as there are.
TEST(ConvertStreaming, HoldsOneDerivedWeightAtATime) {
  testing::TempDir dir;
  SynthOptions o;
  o.preset = "tiny";
  synthesize_export(dir / "export", o);
  for (const bool keep_lora : {false, true})
    for (const DType dtype : {DType::F32, DType::BF16}) {
      SCOPED_TRACE(std::string(keep_lora ? "keep-lora " : "") + std::string(dtype_name(dtype)));
      ConvertOptions options;
      options.dtype = dtype;
      options.keep_lora = keep_lora;
      options.force = true;
      const nlohmann::json report = convert_export(dir / "export", dir / "model.wamb", options);
      EXPECT_EQ(report.at("derived_weights_peak_alive"), 1);
    }
}

}  // namespace
}  // namespace wam
