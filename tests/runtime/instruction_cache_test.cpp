// The instruction's stage kept across calls (RunOptions::reuse_instruction, graph/passes/instruction_split.h):
// a session that keeps it computes, bit for bit, what one that recomputes it every call does, through a run of
// calls whose instruction changes in the middle and comes back, on every ISA this host has, fp32 and bf16.
#include <cstring>

#include "base/error.h"
#include "importer/synth.h"
#include "runtime/bundle.h"
#include "runtime/engine_runner.h"
#include "tests/kernels/kernel_test_util.h"
#include "tests/runtime/run_util.h"
#include "tests/test_util.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using testing::run_call;

bool bitwise_equal(const Tensor& a, const Tensor& b) {
  return a.dtype() == b.dtype() && a.shape() == b.shape() && std::memcmp(a.data(), b.data(), a.nbytes()) == 0;
}

class InstructionCacheTest : public ::testing::Test {
 protected:
  void SetUp() override {  // in SetUp, so that a failure fails (not skips) the tests
    if (dir_) return;
    dir_ = new testing::TempDir();
    SynthOptions o;
    o.preset = "tiny";
    synthesize_export(*dir_ / "export", o);
    convert_export(*dir_ / "export", *dir_ / "f32.wamb", {});
    ConvertOptions bf16;
    bf16.dtype = DType::BF16;
    convert_export(*dir_ / "export", *dir_ / "bf16.wamb", bf16);
  }
  static void TearDownTestSuite() { delete dir_; }
  static fs::path path(const std::string& name) { return *dir_ / name; }
  static testing::TempDir* dir_;

  // A run of calls as in an episode whose instruction changes, and one that only changes the mask (the
  // instruction's stage does not read it: it is kept, and the attentions read the new mask).
  static std::vector<CallInputs> episode(const ModelConfig& config) {
    TensorMap generated;
    std::vector<CallInputs> calls;
    for (uint64_t seed : {1, 2, 3, 4, 5, 6}) calls.push_back(complete_inputs(config, {}, seed, generated));
    calls[1].text = calls[0].text;  // same instruction, new state, observation and noise
    calls[1].text_mask = calls[0].text_mask;
    calls[3].text = calls[2].text;  // the instruction changed at call 2; call 3 keeps it
    calls[3].text_mask = calls[2].text_mask.clone();
    calls[3].text_mask.mutable_data_as<uint8_t>()[0] ^= 1;  // a different mask, the same embeddings
    calls[4].text = calls[0].text;  // back to the first instruction
    calls[4].text_mask = calls[0].text_mask;
    calls[5].text = calls[4].text;
    calls[5].text_mask = calls[4].text_mask;
    return calls;
  }
};
testing::TempDir* InstructionCacheTest::dir_ = nullptr;

TEST_F(InstructionCacheTest, KeptOrRecomputedTheOutputsAreBitwiseEqual) {
  const std::vector<bool> expected_reuse = {false, true, false, true, false, true};
  for (const char* bundle : {"f32.wamb", "bf16.wamb"})
    for (kernels::Isa isa : testing::all_isas()) {
      if (!kernels::isa_supported(isa)) continue;
      SCOPED_TRACE(cat(bundle, " ", kernels::isa_name(isa)));
      EngineOptions eo;
      eo.isa = isa;
      eo.threads = 2;
      auto model = EngineModel::load(path(bundle), eo);
      ASSERT_TRUE(model->has_instruction());
      EngineSession kept(model), recomputed(model);
      const std::vector<CallInputs> calls = episode(model->config());
      for (size_t i = 0; i < calls.size(); ++i) {
        SCOPED_TRACE("call " + std::to_string(i));
        for (const Policy policy : {Policy{Policy::Kind::adaptive, 0}, Policy{Policy::Kind::fixed, 4}}) {
          RunOptions reuse, fresh;
          reuse.policy = fresh.policy = policy;
          fresh.reuse_instruction = false;
          const CallOutputs a = run_call(kept, calls[i], reuse);
          const CallOutputs b = run_call(recomputed, calls[i], fresh);
          // The second policy's call repeats the first's inputs: kept, whatever the first found.
          const bool first = policy.kind == Policy::Kind::adaptive;
          EXPECT_EQ(a.view.instruction_reused, first ? bool(expected_reuse[i]) : true);
          EXPECT_FALSE(b.view.instruction_reused);
          EXPECT_EQ(a.view.instruction_ms == 0, a.view.instruction_reused);
          EXPECT_GT(b.view.instruction_ms, 0);
          EXPECT_EQ(a.view.budget, b.view.budget);
          EXPECT_TRUE(bitwise_equal(a.action, b.action));
          EXPECT_TRUE(bitwise_equal(a.preview, b.preview));
          EXPECT_TRUE(bitwise_equal(a.risk, b.risk));
          EXPECT_TRUE(bitwise_equal(a.benefit, b.benefit));
        }
      }
    }
}

// The kept stage is what this call would compute: a session that saw another instruction in between, and
// a new session, agree bit for bit with one that kept it all along.
TEST_F(InstructionCacheTest, AChangedInstructionIsNeverServedFromTheCache) {
  auto model = EngineModel::load(path("f32.wamb"), {});
  const std::vector<CallInputs> calls = episode(model->config());
  EngineSession session(model);
  const RunOptions options = testing::fixed_budget(2);
  const CallOutputs first = run_call(session, calls[0], options);
  const CallOutputs other = run_call(session, calls[2], options);
  EXPECT_FALSE(other.view.instruction_reused);
  EXPECT_FALSE(bitwise_equal(first.action, other.action));
  const CallOutputs again = run_call(session, calls[0], options);
  EXPECT_FALSE(again.view.instruction_reused);
  EXPECT_TRUE(bitwise_equal(first.action, again.action));
  EngineSession fresh(model);
  EXPECT_TRUE(bitwise_equal(run_call(fresh, calls[2], options).action, other.action));
}

}  // namespace
}  // namespace wam
