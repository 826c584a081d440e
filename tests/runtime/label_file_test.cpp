// Label files (runtime/label_file.h): the shard ranges, a round trip, merge equal byte for byte to the file of
// the whole run and its refusals, the checks of a read, resume records, the data directory and its samples.
#include "runtime/label_file.h"

#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <fstream>
#include <functional>

#include "base/error.h"
#include "base/text_file.h"
#include "importer/config.h"
#include "importer/safetensors.h"
#include "importer/synth.h"
#include "tests/test_util.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using testing::throws_with;

LabelRun test_run(int64_t samples) {
  LabelRun run;
  run.model = R"({"kind":"bundle","name":"m.wamb","bytes":10,"sha256":"00"})";
  run.config = config_to_json(preset_config("tiny"));
  run.reference_steps = 50;
  run.epsilon = 1e-8;
  run.seed = 3;
  run.budgets = {1, 2, 4};
  run.modalities = {"action"};
  run.groups = {{"action_hidden", 6}, {"state", 2}};
  run.horizon = 2;
  run.action_dim = 3;
  for (int64_t i = 0; i < samples; ++i) run.samples.push_back(cat("s", i, ".safetensors"));
  return run;
}

// Sample i's labels: distinct values per sample, so a misplaced row shows.
SampleLabels sample_labels(int64_t i) {
  SampleLabels l;
  l.features = {std::vector<float>(6, float(i) + 0.25f), {float(-i), 0.5f}};
  l.kappa_dir = {0.01 * double(i)};
  l.kappa_rel = {0.1 + double(i)};
  l.benefit = {0.2, 0.5 + 0.01 * double(i), 0.9};
  return l;
}

Tensor sample_noise(int64_t i) { return Tensor::from_f32({2, 3}, {float(i), 1, 2, 3, 4, -float(i)}); }

LabelTable table_of(const LabelRun& run, const Shard& shard) {
  LabelTable t = empty_label_table(run, shard);
  const auto [begin, end] = shard_range(shard, int64_t(run.samples.size()));
  for (int64_t i = begin; i < end; ++i) append_label_row(t, i, sample_labels(i), sample_noise(i));
  return t;
}

TEST(LabelShards, ParseAndCoverTheSamplesOnce) {
  EXPECT_EQ(parse_shard("0/1"), (Shard{0, 1}));
  EXPECT_EQ(parse_shard("3/4"), (Shard{3, 4}));
  for (const char* bad : {"4/4", "-1/4", "1", "a/b", "1/0", "1/2/3", "/2", "1/"})
    EXPECT_TRUE(throws_with([&] { parse_shard(bad); }, {"--shard", "i/n", bad})) << bad;
  for (int64_t samples : {0, 1, 5, 7, 100})
    for (int n : {1, 2, 3, 8}) {
      int64_t next = 0;
      for (int i = 0; i < n; ++i) {
        const auto [begin, end] = shard_range({i, n}, samples);
        EXPECT_EQ(begin, next) << samples << " " << i << "/" << n;
        EXPECT_LE(end - begin, samples / n + 1);
        next = end;
      }
      EXPECT_EQ(next, samples);
    }
}

TEST(LabelFile, RoundTripsEveryTensorAndTheRun) {
  testing::TempDir tmp;
  const LabelTable t = table_of(test_run(5), {});
  write_label_file(tmp / "l.safetensors", t, false);
  const LabelTable back = read_label_file(tmp / "l.safetensors");
  EXPECT_EQ(back.run, t.run);
  EXPECT_EQ(back.rows, 5);
  ASSERT_EQ(back.columns.size(), t.columns.size());
  for (size_t c = 0; c < t.columns.size(); ++c) {
    EXPECT_EQ(back.columns[c].name, t.columns[c].name);
    EXPECT_EQ(back.columns[c].data, t.columns[c].data) << t.columns[c].name;
  }
  // What a safetensors reader sees: the documented names, dtypes and shapes, in this order.
  const SafetensorsFile f = SafetensorsFile::open(tmp / "l.safetensors");
  std::vector<std::string> names;
  for (const auto& e : f.entries()) names.push_back(e.name);
  EXPECT_EQ(names, (std::vector<std::string>{"features.action_hidden", "features.state", "kappa_dir", "kappa_rel", "benefit", "noise", "sample_id"}));
  EXPECT_EQ(f.entry("benefit").shape, (Shape{5, 3, 1}));
  EXPECT_EQ(f.entry("noise").shape, (Shape{5, 2, 3}));
  EXPECT_EQ(f.entry("sample_id").dtype, DType::I64);
  EXPECT_EQ(f.metadata().at("wam.format"), "anystep-wam-labels");
  EXPECT_EQ(f.metadata().count("shard"), 0u);
  EXPECT_EQ(back.sample_ids(), (std::vector<int64_t>{0, 1, 2, 3, 4}));
  const float* benefit = reinterpret_cast<const float*>(back.column("benefit").data.data());
  EXPECT_FLOAT_EQ(benefit[3 * 4 + 1], 0.54f);
}

TEST(LabelFile, RefusesToOverwriteWithoutForce) {
  testing::TempDir tmp;
  const LabelTable t = table_of(test_run(2), {});
  { std::ofstream(tmp / "mine.safetensors") << "my own file"; }
  EXPECT_TRUE(throws_with([&] { write_label_file(tmp / "mine.safetensors", t, false); }, {"mine.safetensors", "exists", "--force"}));
  EXPECT_EQ(read_text_file(tmp / "mine.safetensors"), "my own file");
  write_label_file(tmp / "mine.safetensors", t, true);
  EXPECT_EQ(read_label_file(tmp / "mine.safetensors").rows, 2);
}

TEST(LabelMerge, ShardsInAnyOrderEqualTheWholeRunByteForByte) {
  testing::TempDir tmp;
  const LabelRun run = test_run(7);
  write_label_file(tmp / "all.safetensors", table_of(run, {}), false);
  for (int n : {1, 2, 3, 7}) {
    std::vector<fs::path> shards;
    for (int i = n - 1; i >= 0; --i) {  // given in reverse
      shards.push_back(tmp / cat("shard", i, "of", n, ".safetensors"));
      write_label_file(shards.back(), table_of(run, {i, n}), false);
    }
    if (n > 1) {
      EXPECT_EQ(SafetensorsFile::open(shards.front()).metadata().at("shard"), cat(n - 1, "/", n));
    }
    const fs::path merged = tmp / cat("merged", n, ".safetensors");
    write_label_file(merged, merge_label_files(shards), false);
    EXPECT_EQ(read_text_file(merged), read_text_file(tmp / "all.safetensors")) << n << " shards";
  }
}

TEST(LabelMerge, RefusesMissingDuplicateAndForeignShards) {
  testing::TempDir tmp;
  const LabelRun run = test_run(6);
  for (int i = 0; i < 3; ++i) write_label_file(tmp / cat("s", i), table_of(run, {i, 3}), false);
  write_label_file(tmp / "half", table_of(run, {0, 2}), false);
  LabelRun other = run;
  other.reference_steps = 20;
  write_label_file(tmp / "other", table_of(other, {2, 3}), false);
  LabelRun other_data = run;
  other_data.samples.back() = "renamed.safetensors";
  write_label_file(tmp / "other_data", table_of(other_data, {2, 3}), false);
  EXPECT_TRUE(throws_with([&] { merge_label_files({tmp / "s0", tmp / "s1"}); }, {"shard 2/3 is missing"}));
  EXPECT_TRUE(throws_with([&] { merge_label_files({tmp / "s0", tmp / "s1", tmp / "s1"}); }, {"s1", "shard 1/3 again"}));
  EXPECT_TRUE(throws_with([&] { merge_label_files({tmp / "s0", tmp / "half"}); }, {"half", "shard 0/2", "share n"}));
  EXPECT_TRUE(throws_with([&] { merge_label_files({tmp / "s0", tmp / "s1", tmp / "other"}); }, {"other", "another labelling run", "other options"}));
  EXPECT_TRUE(throws_with([&] { merge_label_files({tmp / "s0", tmp / "s1", tmp / "other_data"}); }, {"other_data", "another data set"}));
  EXPECT_TRUE(throws_with([&] { merge_label_files({}); }, {"no shard files"}));
}

// A label file with one thing changed, through the plain safetensors writer.
fs::path altered(const testing::TempDir& tmp, const std::string& name, const std::function<void(std::vector<std::pair<std::string, Tensor>>&,
                                                                                                  std::map<std::string, std::string>&)>& change) {
  write_label_file(tmp / "base", table_of(test_run(3), {}), true);
  const SafetensorsFile f = SafetensorsFile::open(tmp / "base");
  std::vector<std::pair<std::string, Tensor>> tensors;
  for (const auto& e : f.entries()) tensors.emplace_back(e.name, f.tensor(e.name).clone());
  std::map<std::string, std::string> metadata = f.metadata();
  change(tensors, metadata);
  write_safetensors(tmp / name, tensors, metadata);
  return tmp / name;
}

TEST(LabelFile, ReadNamesTheFileAndWhatIsWrong) {
  testing::TempDir tmp;
  auto refused = [&](const std::string& name, auto change, const std::vector<std::string>& parts) {
    std::vector<std::string> all = {name};
    all.insert(all.end(), parts.begin(), parts.end());
    return throws_with([&] { read_label_file(altered(tmp, name, change)); }, all);
  };
  using T = std::vector<std::pair<std::string, Tensor>>;
  using M = std::map<std::string, std::string>;
  EXPECT_TRUE(refused("no_benefit", [](T& t, M&) { std::erase_if(t, [](auto& p) { return p.first == "benefit"; }); }, {"no tensor 'benefit'"}));
  EXPECT_TRUE(refused("extra", [](T& t, M&) { t.emplace_back("risk", Tensor::zeros(DType::F32, {3})); }, {"'risk'", "not one a label file holds"}));
  EXPECT_TRUE(refused("f64", [](T& t, M&) { t[2].second = Tensor::zeros(DType::F64, {3, 1}); }, {"kappa_dir", "dtype F32", "F64"}));
  EXPECT_TRUE(refused("shape", [](T& t, M&) { t[4].second = Tensor::zeros(DType::F32, {3, 2, 1}); }, {"benefit", "[3, 3, 1]", "[3, 2, 1]"}));
  EXPECT_TRUE(refused("nan", [](T& t, M&) { t[3].second.mutable_data_as<float>()[1] = NAN; }, {"kappa_rel", "element 1", "not finite"}));
  EXPECT_TRUE(refused("order", [](T& t, M&) { std::swap(t[6].second.mutable_data_as<int64_t>()[0], t[6].second.mutable_data_as<int64_t>()[1]); },
                      {"sample_id[1] = 0", "does not ascend"}));
  EXPECT_TRUE(refused("beyond", [](T& t, M&) { t[6].second.mutable_data_as<int64_t>()[2] = 9; }, {"sample_id[2] = 9", "not a sample"}));
  EXPECT_TRUE(refused("format", [](T&, M& m) { m["wam.format"] = "anystep-wam-bundle"; }, {"wam.format", "anystep-wam-labels"}));
  EXPECT_TRUE(refused("version", [](T&, M& m) { m["wam.format_version"] = "9"; }, {"version 9"}));
  EXPECT_TRUE(refused("nometa", [](T&, M& m) { m.erase("labels"); }, {"no 'labels'"}));
  EXPECT_TRUE(refused("badjson", [](T&, M& m) { m["samples"] = "[1, 2"; }, {"samples", "not JSON"}));
  EXPECT_TRUE(refused("badshard", [](T&, M& m) { m["shard"] = "5/2"; }, {"shard", "i/n"}));
  EXPECT_TRUE(refused("partial", [](T&, M& m) { m["shard"] = "0/2"; }, {"holds 3 rows", "shard 0/2"}));
  EXPECT_TRUE(refused("badconfig", [](T&, M& m) { m["config"] = "{}"; }, {"__metadata__ config"}));
}

TEST(LabelRecords, ResumeTheFinishedSamplesAndRefuseOthers) {
  testing::TempDir tmp;
  const LabelRun run = test_run(6);
  const Shard shard{1, 2};  // samples 3..5
  const fs::path dir = label_partial_dir(tmp / "out.safetensors");
  EXPECT_EQ(dir, tmp / "out.safetensors.partial");
  EXPECT_EQ(read_label_records(dir, run, shard).rows, 0);  // no directory yet: nothing done
  for (int64_t id : {5, 3}) {
    LabelTable one = empty_label_table(run, shard);
    append_label_row(one, id, sample_labels(id), sample_noise(id));
    write_label_record(dir, one);
  }
  const LabelTable back = read_label_records(dir, run, shard);
  EXPECT_EQ(back.sample_ids(), (std::vector<int64_t>{3, 5}));
  // Completed, the records make the shard's file.
  LabelTable one = empty_label_table(run, shard);
  append_label_row(one, 4, sample_labels(4), sample_noise(4));
  write_label_record(dir, one);
  write_label_file(tmp / "from_records", read_label_records(dir, run, shard), false);
  write_label_file(tmp / "direct", table_of(run, shard), false);
  EXPECT_EQ(read_text_file(tmp / "from_records"), read_text_file(tmp / "direct"));

  LabelRun other = run;
  other.seed = 4;
  EXPECT_TRUE(throws_with([&] { read_label_records(dir, other, shard); }, {"000000003.safetensors", "another labelling run", "remove"}));
  EXPECT_TRUE(throws_with([&] { read_label_records(dir, run, Shard{0, 2}); }, {"sample 3", "outside shard 0/2", "its own -o"}));
  fs::rename(dir / "000000004.safetensors", dir / "000000002.safetensors");
  EXPECT_TRUE(throws_with([&] { read_label_records(dir, run, shard); }, {"000000002.safetensors", "does not match its name"}));
}

TEST(LabelData, SamplesAreTheFoldersSafetensorsFilesInNameOrder) {
  testing::TempDir tmp;
  EXPECT_TRUE(throws_with([&] { list_label_samples(tmp / "absent"); }, {"--data", "absent", "no such directory"}));
  { std::ofstream(tmp / "file") << "x"; }
  EXPECT_TRUE(throws_with([&] { list_label_samples(tmp / "file"); }, {"--data", "not a directory"}));
  fs::create_directories(tmp / "d" / "sub.safetensors");
  EXPECT_TRUE(throws_with([&] { list_label_samples(tmp / "d"); }, {"no .safetensors files"}));
  for (const char* name : {"b.safetensors", "a.safetensors", "notes.txt", "c.safetensors.tmp-12"}) std::ofstream(tmp / "d" / name) << "x";
  EXPECT_EQ(list_label_samples(tmp / "d"), (std::vector<std::string>{"a.safetensors", "b.safetensors"}));
}

TEST(LabelData, ASampleNeedsItsObservationAndGetsItsOwnNoise) {
  testing::TempDir tmp;
  const ModelConfig c = preset_config("tiny");
  TensorMap generated;
  const CallInputs full = complete_inputs(c, {}, 1, generated);
  auto write = [&](const std::string& name, std::vector<std::string> keep, std::vector<std::pair<std::string, Tensor>> extra = {}) {
    std::vector<std::pair<std::string, Tensor>> t;
    const TensorMap all = {{"noise", full.noise}, {"text", full.text}, {"state", full.state}, {"obs_latent", full.obs_latent}};
    for (const std::string& k : keep) t.emplace_back(k, all.at(k));
    t.insert(t.end(), extra.begin(), extra.end());
    write_safetensors(tmp / name, t);
    return tmp / name;
  };
  // A wam run output file: its outputs are passed over.
  const fs::path with_noise = write("a.safetensors", {"noise", "text", "state", "obs_latent"}, {{"action", Tensor::zeros(DType::F32, {8, 14})}});
  EXPECT_EQ(read_label_sample(c, with_noise, 0).noise.to_f32(), full.noise.to_f32());
  // Without noise: generated from the seed and the file's name, the same every time.
  const fs::path x = write("x.safetensors", {"text", "state", "obs_latent"}), y = write("y.safetensors", {"text", "state", "obs_latent"});
  const std::vector<float> nx = read_label_sample(c, x, 0).noise.to_f32();
  EXPECT_EQ(read_label_sample(c, x, 0).noise.to_f32(), nx);
  EXPECT_NE(read_label_sample(c, y, 0).noise.to_f32(), nx);
  EXPECT_NE(read_label_sample(c, x, 1).noise.to_f32(), nx);
  EXPECT_TRUE(throws_with([&] { read_label_sample(c, write("s.safetensors", {"text", "obs_latent"}), 0); }, {"s.safetensors", "no tensor 'state'", "observation"}));
  Tensor bad = full.state.clone();
  bad.mutable_data_as<float>()[2] = INFINITY;
  EXPECT_TRUE(throws_with([&] { read_label_sample(c, write("inf.safetensors", {"text", "obs_latent"}, {{"state", bad}}), 0); },
                          {"inf.safetensors", "state", "non-finite", "index 2"}));
  EXPECT_TRUE(throws_with([&] { read_label_sample(c, write("shape.safetensors", {"text", "obs_latent"}, {{"state", Tensor::zeros(DType::F32, {3})}}), 0); },
                          {"shape.safetensors", "state", "shape"}));
}

}  // namespace
}  // namespace wam
