// `wam label`, `wam label merge` and `wam calibrate` end to end on the real binary (tiny models): a label file
// from a folder of `wam run` outputs, shards merged equal byte for byte to the unsharded run, a run killed part
// way and started again resuming its finished samples (and equal to a clean run), a teacher-only model, the
// thresholds written into an export, and every refusal as one error line.
#include <gtest/gtest.h>
#include <signal.h>

#include <chrono>
#include <cmath>
#include <nlohmann/json.hpp>
#include <thread>

#include "base/error.h"
#include "importer/config.h"
#include "importer/safetensors.h"
#include "runtime/label_file.h"
#include "tests/tools/cli_fixture.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using testing::read_text_file;
using Result = testing::WamResult;

class Label : public testing::CliFixture {
 protected:
  // The tiny export converted with its teacher plans.
  const fs::path& keep() {
    if (keep_.empty()) {
      keep_ = tmp / "keep.wamb";
      const Result r = wam({"convert", model().string(), "--keep-lora", "-o", keep_.string()});
      EXPECT_EQ(r.code, 0) << r;
    }
    return keep_;
  }
  // `count` samples: the output files of `wam run --seed i`, which hold every input the call generated.
  fs::path data(int count, const std::string& name = "data") {
    const fs::path dir = tmp / name;
    fs::create_directories(dir);
    for (int i = 0; i < count; ++i) {
      const Result r = wam({"run", bundle().string(), "--policy", "fixed:1", "--seed", std::to_string(100 + i), "-o",
                            (dir / cat("sample", i, ".safetensors")).string()});
      EXPECT_EQ(r.code, 0) << r;
    }
    return dir;
  }
  fs::path keep_;
};

TEST_F(Label, WritesTheLabelFileOfAFolderOfRunOutputs) {
  const fs::path d = data(3), out = tmp / "labels.safetensors";
  const Result r = wam({"label", keep().string(), "--data", d.string(), "-o", out.string(), "--reference-steps", "8"});
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_NE(r.out.find("labelled 3 samples on the engine"), std::string::npos) << r;
  EXPECT_NE(r.out.find("46 student and"), std::string::npos) << r;  // 1 + sum_K (K - 1) for budgets 1..10
  EXPECT_NE(r.err.find("label: 1/3 samples"), std::string::npos) << r;  // the progress line
  EXPECT_NE(r.err.find("label: 3/3 samples"), std::string::npos) << r;
  EXPECT_FALSE(fs::exists(tmp / "labels.safetensors.partial"));
  const LabelTable t = read_label_file(out);
  EXPECT_EQ(t.rows, 3);
  EXPECT_EQ(t.run.samples, (std::vector<std::string>{"sample0.safetensors", "sample1.safetensors", "sample2.safetensors"}));
  EXPECT_EQ(t.run.reference_steps, 8);
  const nlohmann::json id = nlohmann::json::parse(t.run.model);
  EXPECT_EQ(id["kind"], "bundle");
  EXPECT_EQ(id["name"], "keep.wamb");
  EXPECT_EQ(id["sha256"].get<std::string>().size(), 64u);
  const SafetensorsFile f = SafetensorsFile::open(out);
  EXPECT_EQ(f.entry("benefit").shape, (Shape{3, 10, 1}));
  EXPECT_EQ(f.entry("features.action_hidden").shape, (Shape{3, 2 * read_config(model() / "config.json").action.hidden_dim}));
  const std::vector<float> s = f.tensor("benefit").to_f32();
  for (float v : s) {
    EXPECT_GE(v, 0.0f);
    EXPECT_LE(v, 1.0f);
  }
  // The noise is each file's own (wam run wrote it).
  const SafetensorsFile first = SafetensorsFile::open(d / "sample0.safetensors");
  const std::vector<float> noise = f.tensor("noise").to_f32(), x1 = first.tensor("noise").to_f32();
  EXPECT_EQ(std::vector<float>(noise.begin(), noise.begin() + long(x1.size())), x1);

  // --json, on the reference executor (the export directory).
  const Result j = wam({"label", model().string(), "--data", d.string(), "-o", (tmp / "ref.safetensors").string(), "--reference-steps", "3",
                        "--json"});
  ASSERT_EQ(j.code, 0) << j;
  const nlohmann::json summary = nlohmann::json::parse(j.out);
  EXPECT_EQ(summary["executor"], "reference");
  EXPECT_EQ(summary["labelled"], 3);
  EXPECT_EQ(nlohmann::json::parse(read_label_file(tmp / "ref.safetensors").run.model)["kind"], "export");
}

TEST_F(Label, ShardsMergeIntoTheUnshardedFileByteForByte) {
  const fs::path d = data(5);
  const fs::path whole = tmp / "whole.safetensors";
  ASSERT_EQ(wam({"label", keep().string(), "--data", d.string(), "-o", whole.string(), "--reference-steps", "6"}).code, 0);
  std::vector<std::string> merge = {"label", "merge"};
  for (int i : {2, 0, 1}) {
    const std::string shard = (tmp / cat("shard", i, ".safetensors")).string();
    const Result r = wam({"label", keep().string(), "--data", d.string(), "-o", shard, "--reference-steps", "6", "--shard",
                          cat(i, "/3")});
    ASSERT_EQ(r.code, 0) << r;
    EXPECT_NE(r.out.find(" of shard " + cat(i, "/3")), std::string::npos) << r;
    merge.push_back(shard);
  }
  EXPECT_EQ(read_label_file(tmp / "shard0.safetensors").rows, 1);  // [0, 1), [1, 3), [3, 5)
  merge.insert(merge.end(), {"-o", (tmp / "merged.safetensors").string()});
  const Result m = wam(merge);
  ASSERT_EQ(m.code, 0) << m;
  EXPECT_NE(m.out.find("merged 3 shards: 5 samples"), std::string::npos) << m;
  EXPECT_EQ(read_text_file(tmp / "merged.safetensors"), read_text_file(whole));

  EXPECT_TRUE(fails_with({"label", "merge", (tmp / "shard0.safetensors").string(), (tmp / "shard2.safetensors").string(), "-o",
                          (tmp / "m2.safetensors").string()},
                         {"shard 1/3 is missing"}));
  EXPECT_TRUE(fails_with({"label", "merge", (tmp / "shard0.safetensors").string(), "-o", whole.string()}, {"whole.safetensors", "exists", "--force"}));
}

TEST_F(Label, AKilledRunResumesItsFinishedSamples) {
  const fs::path d = data(24), out = tmp / "resumed.safetensors", partial = tmp / "resumed.safetensors.partial";
  const std::vector<std::string> args = {"label", keep().string(), "--data", d.string(), "-o", out.string(), "--reference-steps", "80",
                                         "--threads", "1"};
  const pid_t pid = testing::spawn_wam(args, tmp / "killed.err");
  auto records = [&] {
    std::error_code ec;
    size_t n = 0;
    for (const auto& e : fs::directory_iterator(partial, ec))
      if (e.path().extension() == ".safetensors") ++n;
    return n;
  };
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(120);
  while (records() < 2 && std::chrono::steady_clock::now() < deadline) std::this_thread::sleep_for(std::chrono::milliseconds(2));
  ::kill(pid, SIGKILL);
  int status = 0;
  ::waitpid(pid, &status, 0);
  ASSERT_TRUE(WIFSIGNALED(status)) << "the run ended before it could be killed: " << read_text_file(tmp / "killed.err");
  ASSERT_FALSE(fs::exists(out));
  const size_t finished = records();
  ASSERT_GE(finished, 2u);
  ASSERT_LT(finished, 24u);

  // Other options find the records of another run.
  std::vector<std::string> other = args;
  other[7] = "79";
  EXPECT_TRUE(fails_with(other, {"resumed.safetensors.partial", "another labelling run", "remove"}));

  const Result r = wam(args);
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_NE(r.err.find(cat("resuming from ", partial.string(), ": ", finished, " of 24 samples done")), std::string::npos) << r;
  EXPECT_NE(r.out.find(cat("labelled ", 24 - finished, " samples (", finished, " more resumed)")), std::string::npos) << r;
  EXPECT_FALSE(fs::exists(partial));
  std::vector<std::string> clean = args;
  clean[5] = (tmp / "clean.safetensors").string();
  ASSERT_EQ(wam(clean).code, 0);
  EXPECT_EQ(read_text_file(out), read_text_file(tmp / "clean.safetensors"));
}

TEST_F(Label, ATeacherOnlyModelIsLabelledOnItsOwnKStepSchedules) {
  const fs::path teacher = tmp / "teacher", bundle = tmp / "teacher.wamb", d = data(4), out = tmp / "teacher-labels.safetensors";
  ASSERT_EQ(wam({"synth", "--preset", "tiny", "--teacher-only", "-o", teacher.string()}).code, 0);
  ASSERT_EQ(wam({"convert", teacher.string(), "-o", bundle.string()}).code, 0);
  EXPECT_TRUE(fails_with({"label", bundle.string(), "--data", d.string(), "-o", out.string()}, {"has no teacher", "--keep-lora"}));
  ASSERT_EQ(wam({"convert", teacher.string(), "--keep-lora", "-o", (tmp / "teacher-keep.wamb").string()}).code, 0);
  const Result r = wam({"label", (tmp / "teacher-keep.wamb").string(), "--data", d.string(), "-o", out.string(), "--reference-steps", "20"});
  ASSERT_EQ(r.code, 0) << r;
  const LabelTable t = read_label_file(out);
  const float* s = reinterpret_cast<const float*>(t.column("benefit").data.data());
  // More of the teacher's own steps follow its fine solution more closely: S_10 above S_1 on every sample.
  for (int64_t i = 0; i < t.rows; ++i) EXPECT_GT(s[i * 10 + 9], s[i * 10 + 0]) << i;
}

TEST_F(Label, CalibrateWritesTheThresholdsIntoTheExport) {
  const fs::path d = data(4), labels = tmp / "l.safetensors";
  ASSERT_EQ(wam({"label", keep().string(), "--data", d.string(), "-o", labels.string(), "--reference-steps", "6"}).code, 0);
  const Result r = wam({"calibrate", model().string(), "--labels", labels.string(), "--json"});
  ASSERT_EQ(r.code, 0) << r;
  const nlohmann::json j = nlohmann::json::parse(r.out);
  EXPECT_EQ(j["thresholds"]["action"]["easy_percentile"], 20.0);
  EXPECT_EQ(j["thresholds"]["action"]["hard_percentile"], 80.0);
  const ModelConfig c = read_config(model() / "config.json");
  EXPECT_DOUBLE_EQ(c.thresholds.at("action").easy, j["thresholds"]["action"]["easy"].get<double>());
  EXPECT_DOUBLE_EQ(c.thresholds.at("action").hard, j["thresholds"]["action"]["hard"].get<double>());
  EXPECT_LE(c.thresholds.at("action").easy, c.thresholds.at("action").hard);
  const Result text = wam({"calibrate", model().string(), "--labels", labels.string(), "--easy-percentile", "5", "--hard-percentile", "95"});
  ASSERT_EQ(text.code, 0) << text;
  EXPECT_NE(text.out.find("action: easy "), std::string::npos) << text;
  EXPECT_NE(text.out.find("(percentile 95)"), std::string::npos) << text;
  EXPECT_TRUE(fails_with({"calibrate", model().string(), "--labels", labels.string(), "--easy-percentile", "5"}, {"come together"}));
  EXPECT_TRUE(fails_with({"calibrate", model().string(), "--labels", (tmp / "none.safetensors").string()}, {"none.safetensors"}));
  EXPECT_EQ(wam({"inspect", model().string()}).code, 0);  // the export still imports
}

TEST_F(Label, RefusalsAreOneErrorLine) {
  const fs::path d = data(2), out = tmp / "out.safetensors";
  EXPECT_TRUE(fails_with({"label", keep().string(), "-o", out.string()}, {"--data DIR is required"}));
  EXPECT_TRUE(fails_with({"label", keep().string(), "--data", d.string()}, {"-o LABELS is required"}));
  EXPECT_TRUE(fails_with({"label", (tmp / "absent.wamb").string(), "--data", d.string(), "-o", out.string()}, {"absent.wamb", "no such bundle"}));
  EXPECT_TRUE(fails_with({"label", keep().string(), "--data", (tmp / "nodata").string(), "-o", out.string()}, {"--data", "no such directory"}));
  EXPECT_TRUE(fails_with({"label", keep().string(), "--data", d.string(), "-o", out.string(), "--shard", "2/2"}, {"--shard", "2/2"}));
  EXPECT_TRUE(fails_with({"label", keep().string(), "--data", d.string(), "-o", (tmp / "nodir" / "l.safetensors").string()},
                         {"nodir", "its directory does not exist"}));
  EXPECT_FALSE(fs::exists(tmp / "nodir"));
  EXPECT_TRUE(fails_with({"label", keep().string(), "--data", d.string(), "-o", out.string(), "--reference-steps", "1"}, {"--reference-steps", "at least 2"}));
  EXPECT_TRUE(fails_with({"label", bundle().string(), "--data", d.string(), "-o", out.string()}, {"model.wamb", "has no teacher", "--keep-lora"}));
  { std::ofstream(out) << "mine"; }
  EXPECT_TRUE(fails_with({"label", keep().string(), "--data", d.string(), "-o", out.string()}, {"out.safetensors", "exists", "--force"}));
  EXPECT_EQ(read_text_file(out), "mine");
  // A sample without its state names the file and the tensor.
  const fs::path bad = tmp / "bad";
  fs::create_directories(bad);
  const SafetensorsFile good = SafetensorsFile::open(d / "sample0.safetensors");
  write_safetensors(bad / "s.safetensors", {{"text", good.tensor("text")}, {"obs_latent", good.tensor("obs_latent")}});
  EXPECT_TRUE(fails_with({"label", keep().string(), "--data", bad.string(), "-o", (tmp / "o2.safetensors").string()},
                         {"s.safetensors", "no tensor 'state'"}));
}

}  // namespace
}  // namespace wam
