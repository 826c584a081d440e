// The .wamb bundle: convert writes one valid safetensors file atomically; loading validates it; the engine
// run of a bundle equals the reference executor on the export.
#include "runtime/bundle.h"

#include <gmock/gmock.h>

#include <fstream>

#include "base/error.h"
#include "importer/synth.h"
#include "runtime/engine_runner.h"
#include "runtime/reference_runner.h"
#include "tests/runtime/run_util.h"
#include "tests/safetensors_util.h"
#include "tests/test_util.h"

namespace wam {
namespace {

using ::testing::HasSubstr;
using testing::run_call;
using testing::all_close;

class BundleTest : public ::testing::Test {
 protected:
  void SetUp() override {
    SynthOptions o;
    o.preset = "tiny";
    synthesize_export(dir_ / "export", o);
  }
  std::string error_of(const std::function<void()>& f) {
    try {
      f();
    } catch (const Error& e) {
      return e.what();
    }
    return "";
  }
  testing::TempDir dir_;
};

TEST_F(BundleTest, EngineRunOfTheBundleEqualsTheReferenceOnTheExport) {
  for (DType dtype : {DType::F32, DType::BF16}) {
    const auto path = dir_ / (std::string("model-") + std::string(dtype_name(dtype)) + ".wamb");
    ConvertOptions o;
    o.dtype = dtype;
    const nlohmann::json report = convert_export(dir_ / "export", path, o);
    EXPECT_EQ(report.at("lora.applied"), 23);
    const Export ex = load_export(dir_ / "export");
    TensorMap generated;
    const CallInputs in = complete_inputs(ex.config, {}, 5, generated);
    ReferenceRunner reference(ex);
    EngineSession session(EngineModel::load(path, EngineOptions{std::nullopt, 2}));
    for (int k : {1, 2, 4, 10}) {
      const CallOutputs want = run_call(reference, in, testing::fixed_budget(k));
      const CallOutputs got = run_call(session, in, testing::fixed_budget(k));
      EXPECT_EQ(got.view.evaluations, k);
      const double atol = dtype == DType::BF16 ? 0.02 : testing::kAtol, rtol = dtype == DType::BF16 ? 0.01 : testing::kRtol;
      EXPECT_TRUE(all_close(got.action_normalized, want.action_normalized, atol, rtol)) << k << " " << dtype_name(dtype);
      EXPECT_TRUE(all_close(got.preview, want.preview, atol, rtol)) << k;
    }
  }
}

TEST_F(BundleTest, IsValidSafetensorsWithTheManifestInItsMetadata) {
  convert_export(dir_ / "export", dir_ / "m.wamb", {});
  const SafetensorsFile file = SafetensorsFile::open(dir_ / "m.wamb");
  EXPECT_EQ(file.metadata().at("wam.format"), "anystep-wam-bundle");
  EXPECT_EQ(file.metadata().at("wam.format_version"), "2");
  const auto manifest = nlohmann::json::parse(file.metadata().at("wam.manifest"));
  EXPECT_TRUE(manifest.at("graphs").contains("instruction"));
  EXPECT_EQ(manifest.at("intervals").size(), 55u);
  EXPECT_EQ(manifest.at("graphs").at("step_constants").size(), 55u);
  for (const auto& entry : std::filesystem::directory_iterator(dir_.path()))
    EXPECT_EQ(entry.path().filename().string().find(".tmp-"), std::string::npos) << entry.path();
}

TEST_F(BundleTest, RefusesToOverwriteWithoutForce) {
  convert_export(dir_ / "export", dir_ / "m.wamb", {});
  const auto size = std::filesystem::file_size(dir_ / "m.wamb");
  EXPECT_THAT(error_of([&] { convert_export(dir_ / "export", dir_ / "m.wamb", {}); }), HasSubstr("refusing to overwrite"));
  EXPECT_EQ(std::filesystem::file_size(dir_ / "m.wamb"), size);
  ConvertOptions o;
  o.force = true;
  o.budgets = {1, 4};
  convert_export(dir_ / "export", dir_ / "m.wamb", o);
  EXPECT_EQ(Bundle::open(dir_ / "m.wamb").intervals().size(), 1u + 4u);
}

TEST_F(BundleTest, RejectsABudgetTheExportDoesNotHave) {
  ConvertOptions o;
  o.budgets = {11};
  EXPECT_THAT(error_of([&] { convert_export(dir_ / "export", dir_ / "m.wamb", o); }), HasSubstr("not one of the export's budgets"));
  EXPECT_FALSE(std::filesystem::exists(dir_ / "m.wamb"));
}

// Rewrites the bundle with one metadata entry changed (the tensors kept).
void rewrite_metadata(const std::filesystem::path& path, const std::string& key, const std::string& value) {
  const SafetensorsFile file = SafetensorsFile::open(path);
  auto meta = file.metadata();
  meta[key] = value;
  write_safetensors(path, testing::all_tensors(file), meta);
}

TEST_F(BundleTest, LoadRejectsAnotherFormatVersionAModifiedManifestAndATruncatedFile) {
  convert_export(dir_ / "export", dir_ / "m.wamb", {});
  std::filesystem::copy_file(dir_ / "m.wamb", dir_ / "v1.wamb");
  rewrite_metadata(dir_ / "v1.wamb", "wam.format_version", "1");  // before the instruction's graph was split out
  EXPECT_THAT(error_of([&] { Bundle::open(dir_ / "v1.wamb"); }),
              HasSubstr("bundle format version 1, this engine reads version 2; convert the export again"));

  std::filesystem::copy_file(dir_ / "m.wamb", dir_ / "edit.wamb");
  std::string manifest = SafetensorsFile::open(dir_ / "edit.wamb").metadata().at("wam.manifest");
  manifest.replace(manifest.find("\"budgets\""), 9, "\"budgetz\"");
  rewrite_metadata(dir_ / "edit.wamb", "wam.manifest", manifest);
  EXPECT_THAT(error_of([&] { Bundle::open(dir_ / "edit.wamb"); }), HasSubstr("does not match its checksum"));

  std::filesystem::copy_file(dir_ / "m.wamb", dir_ / "cut.wamb");
  std::filesystem::resize_file(dir_ / "cut.wamb", std::filesystem::file_size(dir_ / "cut.wamb") - 100);
  EXPECT_THAT(error_of([&] { Bundle::open(dir_ / "cut.wamb"); }), HasSubstr("cut.wamb"));

  EXPECT_THAT(error_of([&] { Bundle::open(dir_ / "export" / "scheduler.safetensors"); }), HasSubstr("not a .wamb bundle"));
}

// Convert puts the packed weights first in the 64-byte aligned data section: every one is cache-line
// aligned in the mapping. A bundle of the older layout (here: a 4-byte tensor ahead of them) still loads
// and runs to the same bytes, and says how many are misaligned.
TEST_F(BundleTest, PackedWeightsAreCacheLineAlignedAndAnOlderLayoutStillRuns) {
  const Export ex = load_export(dir_ / "export");
  TensorMap generated;
  const CallInputs in = complete_inputs(ex.config, {}, 3, generated);
  for (DType dtype : {DType::F32, DType::BF16}) {
    SCOPED_TRACE(dtype_name(dtype));
    ConvertOptions o;
    o.dtype = dtype;
    o.budgets = {1, 2};
    const auto path = dir_ / "m.wamb", shifted = dir_ / "shifted.wamb";
    std::filesystem::remove(path);
    convert_export(dir_ / "export", path, o);
    const Bundle bundle = Bundle::open(path);
    ASSERT_FALSE(bundle.packed_weights().empty());
    for (const auto& [name, t] : bundle.packed_weights())
      EXPECT_EQ(reinterpret_cast<uintptr_t>(t.data()) % 64, 0u) << name;
    EXPECT_EQ(bundle.misaligned_packed_weights(), 0u);

    testing::write_misaligned_copy(path, shifted);
    EXPECT_EQ(Bundle::open(shifted).misaligned_packed_weights(), bundle.packed_weights().size());

    EngineSession aligned_session(EngineModel::load(path, EngineOptions{std::nullopt, 2}));
    EngineSession shifted_session(EngineModel::load(shifted, EngineOptions{std::nullopt, 2}));
    EXPECT_EQ(run_call(aligned_session, in, testing::fixed_budget(2)).action_normalized.to_f32(),
              run_call(shifted_session, in, testing::fixed_budget(2)).action_normalized.to_f32());
  }
}

TEST_F(BundleTest, RejectsABudgetNotCompiledIn) {
  ConvertOptions o;
  o.budgets = {1, 2};
  convert_export(dir_ / "export", dir_ / "m.wamb", o);
  const Export ex = load_export(dir_ / "export");
  TensorMap generated;
  const CallInputs in = complete_inputs(ex.config, {}, 5, generated);
  EngineSession session(EngineModel::load(dir_ / "m.wamb", EngineOptions{std::nullopt, 1}));
  EXPECT_THAT(error_of([&] { run_call(session, in, testing::fixed_budget(4)); }), HasSubstr("budget 4 is not one this model can run"));
}

// --keep-lora keeps the side paths (same actions as the fused bundle) and adds the teacher, whose velocity
// equals the reference executor's teacher on the export.
TEST_F(BundleTest, KeepLoraBundleServesStudentAndTeacher) {
  ConvertOptions keep;
  keep.keep_lora = true;
  keep.budgets = {1, 4};
  convert_export(dir_ / "export", dir_ / "keep.wamb", keep);
  ConvertOptions fused;
  fused.budgets = {1, 4};
  convert_export(dir_ / "export", dir_ / "fused.wamb", fused);
  EXPECT_TRUE(Bundle::open(dir_ / "keep.wamb").has_teacher());
  EXPECT_FALSE(Bundle::open(dir_ / "fused.wamb").has_teacher());

  const Export ex = load_export(dir_ / "export");
  TensorMap generated;
  const CallInputs in = complete_inputs(ex.config, {}, 9, generated);
  EngineSession keep_session(EngineModel::load(dir_ / "keep.wamb", EngineOptions{std::nullopt, 2}));
  EngineSession fused_session(EngineModel::load(dir_ / "fused.wamb", EngineOptions{std::nullopt, 2}));
  EXPECT_TRUE(all_close(run_call(keep_session, in, testing::fixed_budget(4)).action_normalized,
                        run_call(fused_session, in, testing::fixed_budget(4)).action_normalized, testing::kAtol, testing::kRtol));

  const ReferenceRunner teacher(ex, /*teacher=*/true);
  const TensorMap context = teacher.prologue(in);
  keep_session.run_teacher_prologue(in);
  for (double t : {1.0, 0.6, 0.05}) {
    const std::vector<float> x = in.noise.to_f32();
    EXPECT_TRUE(all_close(keep_session.teacher_velocity(x, t), teacher.velocity(context, x, t, t), testing::kAtol, testing::kRtol)) << t;
  }
  EXPECT_THAT(error_of([&] { fused_session.run_teacher_prologue(in); }), HasSubstr("has no teacher"));
}

}  // namespace
}  // namespace wam
