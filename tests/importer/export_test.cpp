#include "importer/export.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <fstream>
#include <functional>
#include <iterator>
#include <map>
#include <nlohmann/json.hpp>
#include <regex>
#include <set>
#include <string>
#include <utility>
#include <vector>

#include "base/error.h"
#include "importer/config.h"
#include "importer/name_map.h"
#include "importer/safetensors.h"
#include "importer/synth.h"
#include "tests/test_util.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using ::testing::AllOf;
using ::testing::HasSubstr;
using ::testing::Not;
using ::testing::StartsWith;

using Tensors = std::vector<std::pair<std::string, Tensor>>;

std::string bytes_of(const Tensor& t) { return std::string(static_cast<const char*>(t.data()), t.nbytes()); }

std::string read_bytes(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

void write_text(const fs::path& path, const std::string& text) { std::ofstream(path, std::ios::binary) << text; }

// Every tensor of a file, in offset order (views that keep the old mapping alive across a rewrite).
Tensors read_all(const fs::path& path) {
  const SafetensorsFile file = SafetensorsFile::open(path);
  Tensors out;
  for (const SafetensorsEntry& e : file.entries()) out.emplace_back(e.name, file.tensor(e.name));
  return out;
}

// Rewrites a safetensors file through `edit`.
void rewrite(const fs::path& path, const std::function<void(Tensors&)>& edit) {
  Tensors tensors = read_all(path);
  edit(tensors);
  write_safetensors(path, tensors);
}

void drop(Tensors& tensors, const std::string& name) {
  const auto before = tensors.size();
  std::erase_if(tensors, [&](const auto& t) { return t.first == name; });
  ASSERT_EQ(tensors.size(), before - 1) << "no tensor " << name;
}

Tensor& find(Tensors& tensors, const std::string& name) {
  for (auto& [n, t] : tensors)
    if (n == name) return t;
  throw Error("test: no tensor " + name);
}

// The inverse of the fastwam name map: a canonical base tensor name in diffusers' WanTransformer3DModel
// naming (docs/export-format.md), written independently of importer/name_map.cpp.
std::string to_diffusers(const std::string& name) {
  static const std::vector<std::pair<std::regex, std::string>> rules = [] {
    const std::string blk = R"(^(mixtures\.(?:video|action)\.blocks\.\d+\.))";
    const std::string e = R"(^(mixtures\.(?:video|action)\.))";
    std::vector<std::pair<std::string, std::string>> text = {
        {blk + R"(self_attn\.(q|k|v)\.(weight|bias)$)", "$1attn1.to_$2.$3"},
        {blk + R"(self_attn\.o\.(weight|bias)$)", "$1attn1.to_out.0.$2"},
        {blk + R"(self_attn\.(norm_q|norm_k)\.weight$)", "$1attn1.$2.weight"},
        {blk + R"(cross_attn\.(q|k|v)\.(weight|bias)$)", "$1attn2.to_$2.$3"},
        {blk + R"(cross_attn\.o\.(weight|bias)$)", "$1attn2.to_out.0.$2"},
        {blk + R"(cross_attn\.(norm_q|norm_k)\.weight$)", "$1attn2.$2.weight"},
        {blk + R"(norm3\.(weight|bias)$)", "$1norm2.$2"},
        {blk + R"(ffn\.0\.(weight|bias)$)", "$1ffn.net.0.proj.$2"},
        {blk + R"(ffn\.2\.(weight|bias)$)", "$1ffn.net.2.$2"},
        {blk + R"(modulation$)", "$1scale_shift_table"},
        {e + R"(time_embedding\.0\.(weight|bias)$)", "$1condition_embedder.time_embedder.linear_1.$2"},
        {e + R"(time_embedding\.2\.(weight|bias)$)", "$1condition_embedder.time_embedder.linear_2.$2"},
        {e + R"(time_projection\.1\.(weight|bias)$)", "$1condition_embedder.time_proj.$2"},
        {e + R"(text_embedding\.0\.(weight|bias)$)", "$1condition_embedder.text_embedder.linear_1.$2"},
        {e + R"(text_embedding\.2\.(weight|bias)$)", "$1condition_embedder.text_embedder.linear_2.$2"},
        {R"(^(mixtures\.video\.)head\.head\.(weight|bias)$)", "$1proj_out.$2"},
        {R"(^(mixtures\.video\.)head\.modulation$)", "$1scale_shift_table"},
        {R"(^(mixtures\.action\.)head\.(weight|bias)$)", "$1proj_out.$2"},
    };
    std::vector<std::pair<std::regex, std::string>> compiled;
    for (auto& [pattern, replacement] : text) compiled.emplace_back(std::regex(pattern), replacement);
    return compiled;
  }();
  for (const auto& [pattern, replacement] : rules)
    if (std::regex_match(name, pattern)) return std::regex_replace(name, pattern, replacement);
  return name;
}

std::set<std::string> weight_names(std::initializer_list<const Graph*> graphs) {
  std::set<std::string> out;
  for (const Graph* g : graphs)
    for (ValueId id : g->weights()) out.insert(g->value(id).name);
  return out;
}

template <class Map>
std::set<std::string> keys_of(const Map& map) {
  std::set<std::string> out;
  for (const auto& [key, value] : map) out.insert(key);
  return out;
}

// Every file under `dir` (relative path -> bytes).
std::map<std::string, std::string> tree_of(const fs::path& dir) {
  std::map<std::string, std::string> out;
  for (const auto& item : fs::recursive_directory_iterator(dir))
    if (item.is_regular_file()) out[fs::relative(item.path(), dir).string()] = read_bytes(item.path());
  return out;
}

// Identical tensor sets: same names, dtypes, shapes and bytes.
void expect_same_tensors(const TensorMap& a, const TensorMap& b) {
  EXPECT_EQ(keys_of(a), keys_of(b));
  for (const auto& [name, t] : a) {
    const auto it = b.find(name);
    if (it == b.end()) continue;
    EXPECT_EQ(t.dtype(), it->second.dtype()) << name;
    EXPECT_EQ(t.shape(), it->second.shape()) << name;
    EXPECT_TRUE(bytes_of(t) == bytes_of(it->second)) << name << ": bytes differ";
  }
}

class ExportTest : public ::testing::Test {
 protected:
  fs::path synth(const std::string& name, SynthOptions options = {}) {
    const fs::path dir = tmp_ / name;
    synthesize_export(dir, options);
    return dir;
  }
  // The tiny export of seed 0, synthesized once per test.
  const fs::path& tiny() {
    if (tiny_.empty()) tiny_ = synth("tiny");
    return tiny_;
  }
  fs::path model() { return tiny() / "model.safetensors"; }
  fs::path adapter() { return tiny() / "adapter" / "adapter_model.safetensors"; }

  static std::string load_error(const fs::path& dir) {
    try {
      load_export(dir);
    } catch (const Error& e) {
      return e.what();
    } catch (const std::exception& e) {
      ADD_FAILURE() << "load_export threw a non-wam::Error: " << e.what();
      return "";
    }
    ADD_FAILURE() << "load_export accepted " << dir;
    return "";
  }
  std::string load_error() { return load_error(tiny()); }

  testing::TempDir tmp_;
  fs::path tiny_;
};

// --- a good export ---------------------------------------------------------------------------------------

TEST_F(ExportTest, LoadsTheTinyExport) {
  const Export ex = load_export(tiny());
  EXPECT_EQ(ex.dir, tiny());
  EXPECT_EQ(ex.config.family, "fastwam");
  EXPECT_EQ(ex.config.video.hidden_dim, preset_config("tiny").video.hidden_dim);
  EXPECT_EQ(ex.weight_naming, "fastwam");
  EXPECT_EQ(ex.weight_files, std::vector<fs::path>{tiny() / "model.safetensors"});
  EXPECT_EQ(ex.adapter.naming, "peft");
  EXPECT_EQ(ex.lora_expected, 23);
  EXPECT_EQ(ex.adapter.lora.size(), 23u);
  EXPECT_EQ(ex.lora.size(), 23u);
  for (const LoraAdapter& a : ex.adapter.lora) {
    SCOPED_TRACE(a.projection);
    EXPECT_EQ(a.projection.rfind("mixtures.action.", 0), 0u);
    EXPECT_EQ(a.rank(), 4);
    EXPECT_DOUBLE_EQ(a.scale, 0.5);
    ASSERT_TRUE(ex.lora.count(a.projection));
    EXPECT_EQ(ex.lora.at(a.projection).rank, 4);
  }
  EXPECT_EQ(ex.adapter.saved.size(), 4u);  // interval_embedding.{0,2}.{weight,bias}

  // Every weight of the student's denoiser graphs, and nothing else.
  const ModelGraphs student = ex.student_graphs();
  const std::set<std::string> needed = weight_names({&student.prologue, &student.step});
  EXPECT_EQ(ex.weights.size(), needed.size());
  EXPECT_EQ(keys_of(ex.weights), needed);
  for (const Graph* g : {&student.prologue, &student.step})
    for (ValueId id : g->weights()) {
      const Value& v = g->value(id);
      ASSERT_TRUE(ex.weights.count(v.name)) << v.name;
      EXPECT_EQ(ex.weights.at(v.name).shape(), v.shape) << v.name;
      EXPECT_EQ(ex.weights.at(v.name).dtype(), DType::F32) << v.name;
    }
  EXPECT_EQ(keys_of(ex.scheduler_weights), weight_names({&student.scheduler}));
  // The teacher needs a subset: no adapters, no interval branch.
  const ModelGraphs teacher = ex.teacher_graphs();
  for (const std::string& name : weight_names({&teacher.prologue, &teacher.step})) EXPECT_TRUE(ex.weights.count(name)) << name;

  EXPECT_EQ(ex.stats.state_mean.size(), 14u);
  EXPECT_EQ(ex.stats.state_std.size(), 14u);
  EXPECT_EQ(ex.stats.action_mean.size(), 14u);
  EXPECT_EQ(ex.stats.action_std.size(), 14u);
}

TEST_F(ExportTest, LoadsABf16Export) {
  SynthOptions o;
  o.dtype = DType::BF16;
  const Export ex = load_export(synth("bf16", o));
  const Export f32 = load_export(tiny());
  EXPECT_EQ(keys_of(ex.weights), keys_of(f32.weights));
  for (const auto& [name, t] : ex.weights) {
    EXPECT_EQ(t.dtype(), DType::BF16) << name;
    // The same values, rounded to bf16.
    EXPECT_TRUE(testing::all_close(t, f32.weights.at(name), 0.0, 1.0 / 128)) << name;
  }
  for (const auto& [name, t] : ex.scheduler_weights) EXPECT_EQ(t.dtype(), DType::F32) << name;
  EXPECT_EQ(ex.lora_expected, 23);
}

TEST_F(ExportTest, ShardedExportLoadsTheSameTensors) {
  SynthOptions o;
  o.shards = 3;
  const fs::path dir = synth("sharded", o);
  EXPECT_TRUE(fs::is_regular_file(dir / "model.safetensors.index.json"));
  EXPECT_FALSE(fs::exists(dir / "model.safetensors"));
  for (int i = 1; i <= 3; ++i) {
    const fs::path shard = dir / ("model-0000" + std::to_string(i) + "-of-00003.safetensors");
    EXPECT_TRUE(fs::is_regular_file(shard)) << shard;
    if (fs::exists(shard)) {
      EXPECT_FALSE(SafetensorsFile::open(shard).entries().empty()) << shard << " is empty";
    }
  }
  const json index = json::parse(read_bytes(dir / "model.safetensors.index.json"));
  std::set<std::string> files;
  for (const auto& [name, file] : index.at("weight_map").items()) files.insert(file.get<std::string>());
  EXPECT_EQ(files.size(), 3u);

  const Export sharded = load_export(dir);
  const Export single = load_export(tiny());
  EXPECT_EQ(sharded.weight_files.size(), 3u);
  EXPECT_EQ(sharded.weight_naming, "fastwam");
  expect_same_tensors(sharded.weights, single.weights);
  expect_same_tensors(sharded.scheduler_weights, single.scheduler_weights);
  EXPECT_EQ(sharded.lora_expected, 23);
}

// --- base weights that do not match the model ------------------------------------------------------------

TEST_F(ExportTest, MissingTensorIsListed) {
  rewrite(model(), [](Tensors& t) { drop(t, "mixtures.action.blocks.1.ffn.2.weight"); });
  EXPECT_THAT(load_error(), AllOf(StartsWith(tiny().string() + ": the tensors do not match the model"),
                                  HasSubstr("\n  missing (1):\n    mixtures.action.blocks.1.ffn.2.weight [32, 64]"),
                                  Not(HasSubstr("misshapen")), Not(HasSubstr("unused"))));
}

TEST_F(ExportTest, MisshapenTensorShowsBothShapes) {
  rewrite(model(), [](Tensors& t) { find(t, "mixtures.video.blocks.0.norm3.weight") = Tensor::zeros(DType::F32, {47}); });
  EXPECT_THAT(load_error(), AllOf(StartsWith(tiny().string() + ": the tensors do not match the model"),
                                  HasSubstr("\n  misshapen (1):\n    mixtures.video.blocks.0.norm3.weight in " +
                                            model().string() + ": [47], expected [48]"),
                                  Not(HasSubstr("missing")), Not(HasSubstr("unused"))));
}

TEST_F(ExportTest, UnusedTensorIsListed) {
  rewrite(model(), [](Tensors& t) { t.emplace_back("mixtures.action.extra.weight", Tensor::zeros(DType::F32, {2, 3})); });
  EXPECT_THAT(load_error(), AllOf(StartsWith(tiny().string() + ": the tensors do not match the model"),
                                  HasSubstr("\n  unused (1):\n    mixtures.action.extra.weight [2, 3] in " + model().string()),
                                  Not(HasSubstr("missing")), Not(HasSubstr("misshapen"))));
}

TEST_F(ExportTest, MissingMisshapenAndUnusedInOneMessage) {
  rewrite(model(), [](Tensors& t) {
    drop(t, "mixtures.action.blocks.1.ffn.2.weight");
    drop(t, "proprio_encoder.bias");
    find(t, "mixtures.video.blocks.0.norm3.weight") = Tensor::zeros(DType::F32, {47});
    t.emplace_back("mixtures.action.extra.weight", Tensor::zeros(DType::F32, {2, 3}));
  });
  const std::string message = load_error();
  EXPECT_THAT(message, AllOf(HasSubstr("missing (2):"), HasSubstr("mixtures.action.blocks.1.ffn.2.weight [32, 64]"),
                             HasSubstr("proprio_encoder.bias [32]"), HasSubstr("misshapen (1):"),
                             HasSubstr("mixtures.video.blocks.0.norm3.weight in "), HasSubstr("unused (1):"),
                             HasSubstr("mixtures.action.extra.weight [2, 3]")));
  // In that order, once each.
  EXPECT_LT(message.find("missing"), message.find("misshapen"));
  EXPECT_LT(message.find("misshapen"), message.find("unused"));
  EXPECT_EQ(message.find("missing ("), message.rfind("missing ("));
}

TEST_F(ExportTest, LongListsAreCut) {
  rewrite(model(), [](Tensors& t) {
    for (int i = 0; i < 25; ++i) t.emplace_back("extra." + std::to_string(100 + i), Tensor::zeros(DType::F32, {1}));
  });
  EXPECT_THAT(load_error(), AllOf(HasSubstr("unused (25):"), HasSubstr("extra.119 [1]"), Not(HasSubstr("extra.120")),
                                  HasSubstr("... and 5 more")));
}

TEST_F(ExportTest, IntegerTensorIsRejected) {
  rewrite(model(), [](Tensors& t) {
    Tensor& w = find(t, "mixtures.action.head.weight");
    w = Tensor::zeros(DType::I32, w.shape());
  });
  EXPECT_THAT(load_error(), AllOf(StartsWith(model().string() + ": "), HasSubstr("'mixtures.action.head.weight'"),
                                  HasSubstr("dtype I32"), HasSubstr("F32, BF16 or F16")));
}

// --- diffusers naming ------------------------------------------------------------------------------------

TEST_F(ExportTest, DiffusersNamesImportIdentically) {
  const Export fastwam = load_export(tiny());
  const fs::path dir = tmp_ / "diffusers";
  fs::copy(tiny(), dir, fs::copy_options::recursive);
  size_t renamed = 0;
  rewrite(dir / "model.safetensors", [&](Tensors& tensors) {
    for (auto& [name, t] : tensors) {
      const std::string d = to_diffusers(name);
      renamed += d != name;
      EXPECT_EQ(fastwam_canonical_name(d), name);
      name = d;
    }
  });
  // Everything but proprio_encoder.*, patch_embedding.* and action_encoder.* (2 tensors each) has a new name.
  EXPECT_EQ(renamed + 6, fastwam.weights.size() - 2 * 23 - 4);
  for (const std::string& name : WeightStore::open_file(dir / "model.safetensors").names())
    EXPECT_THAT(name, AllOf(Not(HasSubstr("self_attn")), Not(HasSubstr("cross_attn")), Not(HasSubstr("embedding.0"))));

  const Export diffusers = load_export(dir);
  EXPECT_EQ(diffusers.weight_naming, "diffusers");
  expect_same_tensors(diffusers.weights, fastwam.weights);
  EXPECT_EQ(diffusers.lora_expected, 23);
}

TEST_F(ExportTest, OneTensorUnderTwoNamesIsRejected) {
  rewrite(model(), [](Tensors& t) {
    t.emplace_back("mixtures.action.blocks.0.attn1.to_q.weight", find(t, "mixtures.action.blocks.0.self_attn.q.weight"));
  });
  EXPECT_THAT(load_error(), AllOf(StartsWith(model().string() + ": "), HasSubstr("'mixtures.action.blocks.0.attn1.to_q.weight'"),
                                  HasSubstr("'mixtures.action.blocks.0.self_attn.q.weight'"),
                                  HasSubstr("(mixtures.action.blocks.0.self_attn.q.weight) under two names")));
}

// --- the adapter -----------------------------------------------------------------------------------------

TEST_F(ExportTest, ProjectionWithoutAdapterIsNamed) {
  rewrite(adapter(), [](Tensors& t) {
    drop(t, "base_model.model.mixtures.action.blocks.1.ffn.2.lora_A.weight");
    drop(t, "base_model.model.mixtures.action.blocks.1.ffn.2.lora_B.weight");
  });
  EXPECT_THAT(load_error(), AllOf(StartsWith(adapter().string() + ": target_modules selects 23 projections but 1"),
                                  HasSubstr("have no adapter:\n    mixtures.action.blocks.1.ffn.2")));
}

TEST_F(ExportTest, HalfALoraPairIsRejected) {
  rewrite(adapter(), [](Tensors& t) { drop(t, "base_model.model.mixtures.action.blocks.0.self_attn.q.lora_B.weight"); });
  EXPECT_THAT(load_error(), AllOf(StartsWith(adapter().string() + ": "),
                                  HasSubstr("projection \"mixtures.action.blocks.0.self_attn.q\" has no up (B) tensor")));
}

TEST_F(ExportTest, MissingAdapterConfigIsAClearError) {
  fs::remove(tiny() / "adapter" / "adapter_config.json");
  EXPECT_THAT(load_error(), StartsWith((tiny() / "adapter" / "adapter_config.json").string() +
                                       ": missing; the peft naming requires adapter_config.json"));
}

TEST_F(ExportTest, MissingAdapterWeightsIsAClearError) {
  fs::remove(adapter());
  EXPECT_THAT(load_error(), StartsWith(adapter().string() + ": missing"));
}

TEST_F(ExportTest, AdapterKeyWithoutTargetIsListed) {
  rewrite(adapter(), [](Tensors& t) {
    t.emplace_back("base_model.model.mixtures.action.blocks.0.nonexistent.lora_A.weight", Tensor::zeros(DType::F32, {4, 32}));
    t.emplace_back("base_model.model.mixtures.action.blocks.0.nonexistent.lora_B.weight", Tensor::zeros(DType::F32, {32, 4}));
  });
  EXPECT_THAT(load_error(), AllOf(StartsWith(adapter().string() + ": 2 keys match no base projection or saved module"),
                                  HasSubstr("\"base_model.model.mixtures.action.blocks.0.nonexistent.lora_A.weight\""),
                                  HasSubstr("\"base_model.model.mixtures.action.blocks.0.nonexistent.lora_B.weight\"")));
}

TEST_F(ExportTest, AdapterOnAnUntargetedProjectionIsRejected) {
  // A real projection, but target_modules selects only the action expert's.
  rewrite(adapter(), [](Tensors& t) {
    t.emplace_back("base_model.model.mixtures.video.blocks.0.self_attn.q.lora_A.weight", Tensor::zeros(DType::F32, {4, 48}));
    t.emplace_back("base_model.model.mixtures.video.blocks.0.self_attn.q.lora_B.weight", Tensor::zeros(DType::F32, {24, 4}));
  });
  EXPECT_THAT(load_error(), AllOf(StartsWith(adapter().string() + ": "),
                                  HasSubstr("\"mixtures.video.blocks.0.self_attn.q\" is not covered by target_modules")));
}

TEST_F(ExportTest, MissingIntervalEmbeddingIsListed) {
  rewrite(adapter(), [](Tensors& t) {
    for (const char* name : {"0.weight", "0.bias", "2.weight", "2.bias"})
      drop(t, std::string("base_model.model.mixtures.action.interval_embedding.") + name);
  });
  EXPECT_THAT(load_error(), AllOf(StartsWith(tiny().string() + ": the tensors do not match the model"),
                                  HasSubstr("missing (4):"), HasSubstr("mixtures.action.interval_embedding.0.weight [32, 16]"),
                                  HasSubstr("mixtures.action.interval_embedding.2.bias [32]")));
}

TEST_F(ExportTest, MisshapenIntervalEmbeddingIsRejected) {
  rewrite(adapter(), [](Tensors& t) {
    find(t, "base_model.model.mixtures.action.interval_embedding.0.weight") = Tensor::zeros(DType::F32, {32, 15});
  });
  EXPECT_THAT(load_error(), AllOf(StartsWith(adapter().string() + ": "), HasSubstr("interval_embedding.0.weight"),
                                  HasSubstr("[32, 16]"), HasSubstr("[32, 15]")));
}

// --- scheduler, stats and missing files ------------------------------------------------------------------

TEST_F(ExportTest, SchedulerTensorMissingIsListed) {
  rewrite(tiny() / "scheduler.safetensors", [](Tensors& t) { drop(t, "risk_head.bias"); });
  const std::string path = (tiny() / "scheduler.safetensors").string();
  EXPECT_THAT(load_error(), AllOf(StartsWith(path + ": the tensors do not match the model"),
                                  HasSubstr("missing (1):\n    risk_head.bias [1]")));
}

TEST_F(ExportTest, SchedulerTensorMisshapenOrUnusedIsListed) {
  rewrite(tiny() / "scheduler.safetensors", [](Tensors& t) {
    find(t, "budget_queries") = Tensor::zeros(DType::F32, {9, 16});
    t.emplace_back("risk_head.extra", Tensor::zeros(DType::F32, {1}));
  });
  EXPECT_THAT(load_error(), AllOf(HasSubstr("misshapen (1):\n    budget_queries in "), HasSubstr("[9, 16], expected [10, 16]"),
                                  HasSubstr("unused (1):\n    risk_head.extra [1]")));
}

TEST_F(ExportTest, MissingFilesAreNamed) {
  for (const std::string file : {"config.json", "model.safetensors", "scheduler.safetensors", "stats.json"}) {
    SCOPED_TRACE(file);
    const fs::path dir = tmp_ / ("without-" + file);
    fs::copy(tiny(), dir, fs::copy_options::recursive);
    fs::remove(dir / file);
    EXPECT_THAT(load_error(dir), StartsWith((dir / file).string() + ": missing ("));
  }
  EXPECT_THAT(load_error(tmp_ / "absent"), StartsWith((tmp_ / "absent").string() + ": not a directory"));
}

TEST_F(ExportTest, BadConfigIsNamed) {
  json config = json::parse(read_bytes(tiny() / "config.json"));
  config["action"]["num_heads"] = -3;
  write_text(tiny() / "config.json", config.dump());
  EXPECT_EQ(load_error(), (tiny() / "config.json").string() + ": action.num_heads: expected a positive integer, got -3");
}

TEST_F(ExportTest, BadStatsFileIsNamed) {
  json stats = json::parse(read_bytes(tiny() / "stats.json"));
  stats["action"]["std"][3] = -1.0;
  write_text(tiny() / "stats.json", stats.dump());
  EXPECT_EQ(load_error(), (tiny() / "stats.json").string() +
                              ": action.std[3]: expected a finite non-negative number, got -1");
}

class StatsTest : public ::testing::Test {
 protected:
  json good_ = {{"state", {{"mean", {0.5, -1.0, 2.0}}, {"std", {1.0, 0.0, 3.5}}}},
                {"action", {{"mean", {0.0, 1.0}}, {"std", {0.25, 2.0}}}}};

  std::string error_of(const std::string& text) {
    try {
      parse_stats(text, "stats.json", 3, 2);
    } catch (const Error& e) {
      return e.what();
    } catch (const std::exception& e) {
      ADD_FAILURE() << "parse_stats threw a non-wam::Error: " << e.what();
      return "";
    }
    ADD_FAILURE() << "parse_stats accepted " << text;
    return "";
  }
  std::string error_of(const std::function<void(json&)>& mutate) {
    json j = good_;
    mutate(j);
    return error_of(j.dump());
  }
};

TEST_F(StatsTest, ParsesEveryVector) {
  const NormStats s = parse_stats(good_.dump(), "stats.json", 3, 2);
  EXPECT_EQ(s.state_mean, (std::vector<double>{0.5, -1.0, 2.0}));
  EXPECT_EQ(s.state_std, (std::vector<double>{1.0, 0.0, 3.5}));  // a zero std is allowed (std + 1e-8)
  EXPECT_EQ(s.action_mean, (std::vector<double>{0.0, 1.0}));
  EXPECT_EQ(s.action_std, (std::vector<double>{0.25, 2.0}));
}

TEST_F(StatsTest, RejectsWrongLength) {
  EXPECT_EQ(error_of([](json& j) { j["state"]["mean"].erase(0); }), "stats.json: state.mean: expected 3 numbers, got 2");
  EXPECT_EQ(error_of([](json& j) { j["action"]["std"].push_back(1.0); }), "stats.json: action.std: expected 2 numbers, got 3");
  EXPECT_EQ(error_of([](json& j) { j["action"]["mean"] = 1.0; }), "stats.json: action.mean: expected an array of 2 numbers");
}

TEST_F(StatsTest, RejectsNegativeStd) {
  EXPECT_EQ(error_of([](json& j) { j["state"]["std"][1] = -0.5; }),
            "stats.json: state.std[1]: expected a finite non-negative number, got -0.5");
  // A negative mean is fine.
  json j = good_;
  j["action"]["mean"][0] = -3.0;
  EXPECT_NO_THROW(parse_stats(j.dump(), "stats.json", 3, 2));
}

TEST_F(StatsTest, RejectsNonNumbers) {
  EXPECT_EQ(error_of([](json& j) { j["state"]["std"][0] = "nan"; }), R"(stats.json: state.std[0]: expected a number, got "nan")");
  EXPECT_EQ(error_of([](json& j) { j["action"]["mean"][1] = nullptr; }), "stats.json: action.mean[1]: expected a number, got null");
  // JSON has no NaN; a number too large for a double is the nearest thing.
  std::string text = good_.dump();
  text.replace(text.find("3.5"), 3, "1e999");
  EXPECT_THAT(error_of(text), StartsWith("stats.json: not valid JSON"));
}

TEST_F(StatsTest, RejectsMissingGroupsAndFields) {
  EXPECT_THAT(error_of([](json& j) { j.erase("action"); }), StartsWith("stats.json: action: expected an object"));
  EXPECT_THAT(error_of([](json& j) { j["state"] = json::array(); }), StartsWith("stats.json: state: expected an object"));
  EXPECT_EQ(error_of([](json& j) { j["state"].erase("std"); }), "stats.json: state.std: missing");
  EXPECT_EQ(error_of([](json& j) { j["action"].erase("mean"); }), "stats.json: action.mean: missing");
  EXPECT_THAT(error_of(std::string("[1, 2]")), StartsWith("stats.json: state: expected an object"));
  EXPECT_THAT(error_of(std::string("{")), StartsWith("stats.json: not valid JSON"));
}

// --- synthesize_export -----------------------------------------------------------------------------------

TEST_F(ExportTest, SynthRefusesANonEmptyDirectory) {
  const fs::path dir = tmp_ / "occupied";
  fs::create_directories(dir);
  write_text(dir / "keep.txt", "precious");
  try {
    synthesize_export(dir, SynthOptions{});
    ADD_FAILURE() << "synthesize_export wrote into a non-empty directory";
  } catch (const Error& e) {
    EXPECT_THAT(std::string(e.what()), AllOf(StartsWith(dir.string() + ": "), HasSubstr("not an empty directory")));
  }
  EXPECT_EQ(tree_of(dir), (std::map<std::string, std::string>{{"keep.txt", "precious"}}));
  // A regular file in the way is refused too, and left alone.
  write_text(tmp_ / "file", "data");
  EXPECT_THROW(synthesize_export(tmp_ / "file", SynthOptions{}), Error);
  EXPECT_EQ(read_bytes(tmp_ / "file"), "data");
}

TEST_F(ExportTest, SynthAcceptsAnEmptyDirectory) {
  const fs::path dir = tmp_ / "empty";
  fs::create_directories(dir);
  synthesize_export(dir, SynthOptions{});
  EXPECT_EQ(load_export(dir).lora_expected, 23);
}

TEST_F(ExportTest, SynthIsDeterministicPerSeed) {
  SynthOptions seven;
  seven.seed = 7;
  const auto a = tree_of(synth("a", seven));
  const auto b = tree_of(synth("b", seven));
  EXPECT_EQ(keys_of(a), (std::set<std::string>{"adapter/adapter_config.json", "adapter/adapter_model.safetensors",
                                               "config.json", "model.safetensors", "scheduler.safetensors",
                                               "stats.json"}));
  for (const auto& [file, bytes] : a) EXPECT_TRUE(b.at(file) == bytes) << file << " differs between two runs";

  const auto other = tree_of(synth("c", SynthOptions{}));  // seed 0
  EXPECT_EQ(other.at("model.safetensors").size(), a.at("model.safetensors").size());
  EXPECT_FALSE(other.at("model.safetensors") == a.at("model.safetensors"));
  EXPECT_FALSE(other.at("adapter/adapter_model.safetensors") == a.at("adapter/adapter_model.safetensors"));
  EXPECT_FALSE(other.at("stats.json") == a.at("stats.json"));
}


// --task: the two FastWAM release layouts (docs/synth.md) ---------------------------------------------------

// The LIBERO layout imports and validates: 7-D actions, 8-D state, a 14 x 28 latent of 98 video tokens, with
// the preset's widths and depths, and every shape that follows from them (encoders, heads, scheduler groups,
// stats, the gate's one arm).
TEST_F(ExportTest, SynthLiberoTaskImportsWithItsShapes) {
  for (const char* preset : {"tiny", "small"}) {
    SCOPED_TRACE(preset);
    SynthOptions o;
    o.preset = preset;
    o.task = "libero";
    const fs::path dir = synth(std::string("libero-") + preset, o);
    const Export ex = load_export(dir);
    const ModelConfig robotwin = preset_config(preset);
    const ModelConfig& c = ex.config;
    EXPECT_EQ(c.action.action_dim, 7);
    EXPECT_EQ(c.proprio_dim, 8);
    EXPECT_EQ(c.latent_h, 14);
    EXPECT_EQ(c.latent_w, 28);
    EXPECT_EQ(c.video_tokens(), 98);
    for (auto [got, want] : {std::pair{c.video.hidden_dim, robotwin.video.hidden_dim}, {c.action.hidden_dim, robotwin.action.hidden_dim},
                             {c.video.ffn_dim, robotwin.video.ffn_dim}, {c.action.num_heads, robotwin.action.num_heads},
                             {c.action.head_dim, robotwin.action.head_dim}, {c.action.num_layers, robotwin.action.num_layers},
                             {c.action.horizon, robotwin.action.horizon}, {c.text_len, robotwin.text_len},
                             {c.video.in_dim, robotwin.video.in_dim}, {c.scheduler.width, robotwin.scheduler.width}})
      EXPECT_EQ(got, want);
    const int64_t C = c.action.hidden_dim, W = c.scheduler.width;
    EXPECT_EQ(ex.weights.at("mixtures.action.action_encoder.weight").shape(), (Shape{C, 7}));
    EXPECT_EQ(ex.weights.at("mixtures.action.head.weight").shape(), (Shape{7, C}));
    EXPECT_EQ(ex.weights.at("mixtures.action.head.bias").shape(), (Shape{7}));
    EXPECT_EQ(ex.weights.at("proprio_encoder.weight").shape(), (Shape{c.video.text_dim, 8}));
    EXPECT_EQ(ex.weights.at("mixtures.video.patch_embedding.weight").shape(), (Shape{c.video.hidden_dim, c.video.in_dim, 1, 2, 2}));
    EXPECT_EQ(ex.scheduler_weights.at("groups.action_velocity.weight").shape(), (Shape{W, 14}));  // 2A
    EXPECT_EQ(ex.scheduler_weights.at("groups.state.weight").shape(), (Shape{W, 8}));
    // The step reads 98 rows of cached video keys per layer.
    const ModelGraphs g = ex.student_graphs();
    const ValueId k = g.step.find("video.0.k");
    ASSERT_GE(k, 0);
    EXPECT_EQ(g.step.value(k).shape, (Shape{98, c.action.num_heads * c.action.head_dim}));
    // Stats in the layout; min/max translated: std + 1e-8 is the half-range, at least 0.5 here.
    EXPECT_EQ(ex.stats.state_mean.size(), 8u);
    EXPECT_EQ(ex.stats.state_std.size(), 8u);
    EXPECT_EQ(ex.stats.action_mean.size(), 7u);
    EXPECT_EQ(ex.stats.action_std.size(), 7u);
    for (double sd : ex.stats.action_std) EXPECT_TRUE(sd >= 0.5 - 1e-8 && sd < 1.5) << sd;
    ASSERT_TRUE(ex.stats.has_gate());
    EXPECT_EQ(ex.stats.gate->arms, (std::vector<std::vector<int>>{{0, 1, 2, 3, 4, 5}}));
    // The arms are written out: A != 14 has no default.
    const json stats = json::parse(read_bytes(dir / "stats.json"));
    EXPECT_EQ(stats.at("gate").at("arms"), json::parse("[[0, 1, 2, 3, 4, 5]]"));
    const json config = json::parse(read_bytes(dir / "config.json"));
    EXPECT_EQ(config.at("synth").at("task"), "libero");
    EXPECT_EQ(config.at("synth").at("preset"), preset);
  }
}

// robotwin is the default task; it records itself, and the two tasks share every weight whose shape the
// layout does not touch (one generator stream per tensor name).
TEST_F(ExportTest, SynthTasksShareWhatTheLayoutDoesNotChange) {
  SynthOptions robotwin;
  robotwin.task = "robotwin";
  const auto explicit_robotwin = tree_of(synth("robotwin", robotwin));
  const auto by_default = tree_of(tiny());
  EXPECT_EQ(keys_of(explicit_robotwin), keys_of(by_default));
  for (const auto& [file, bytes] : by_default) EXPECT_TRUE(explicit_robotwin.at(file) == bytes) << file;
  EXPECT_EQ(json::parse(by_default.at("config.json")).at("synth").at("task"), "robotwin");
  EXPECT_EQ(json::parse(by_default.at("stats.json")).at("gate").at("arms"), json::parse("[[0, 1, 2, 3, 4, 5], [7, 8, 9, 10, 11, 12]]"));

  SynthOptions libero;
  libero.task = "libero";
  const Export a = load_export(tiny()), b = load_export(synth("libero", libero));
  EXPECT_EQ(keys_of(a.weights), keys_of(b.weights));
  std::set<std::string> reshaped;
  for (const auto& [name, t] : a.weights) {
    const Tensor& u = b.weights.at(name);
    if (t.shape() != u.shape()) reshaped.insert(name);
    else EXPECT_TRUE(bytes_of(t) == bytes_of(u)) << name;
  }
  EXPECT_EQ(reshaped, (std::set<std::string>{"mixtures.action.action_encoder.weight", "mixtures.action.head.weight",
                                             "mixtures.action.head.bias", "proprio_encoder.weight"}));
}

// Every preset takes the LIBERO layout and keeps everything else: the 14 x 28 latent divides into 98 patches.
TEST(SynthPresets, EveryPresetHasBothTaskLayouts) {
  for (const std::string& preset : synth_presets()) {
    SCOPED_TRACE(preset);
    const ModelConfig robotwin = preset_config(preset, "robotwin"), libero = preset_config(preset, "libero");
    EXPECT_EQ(robotwin.action.action_dim, 14);
    EXPECT_EQ(robotwin.proprio_dim, 14);
    EXPECT_EQ(libero.action.action_dim, 7);
    EXPECT_EQ(libero.proprio_dim, 8);
    EXPECT_EQ(libero.latent_h % libero.video.patch_size[1], 0);
    EXPECT_EQ(libero.latent_w % libero.video.patch_size[2], 0);
    EXPECT_EQ(libero.video_tokens(), 98);
    // Apart from the layout, the same config (config_to_json of both, with the layout's fields set equal).
    ModelConfig same = libero;
    same.action.action_dim = robotwin.action.action_dim, same.proprio_dim = robotwin.proprio_dim;
    same.latent_h = robotwin.latent_h, same.latent_w = robotwin.latent_w, same.canvas = robotwin.canvas;
    EXPECT_EQ(config_to_json(same), config_to_json(robotwin));
  }
  EXPECT_EQ(preset_config("base", "robotwin").video_tokens(), 120);  // FastWAM's RoboTwin 24 x 20
  EXPECT_EQ(task_gate_arms("robotwin"), robotwin_gate_arms());
  EXPECT_EQ(task_gate_arms("libero"), (std::vector<std::vector<int>>{{0, 1, 2, 3, 4, 5}}));
}

TEST_F(ExportTest, SynthRefusesAnUnknownTask) {
  SynthOptions o;
  o.task = "mujoco";
  try {
    synthesize_export(tmp_ / "bad-task", o);
    ADD_FAILURE() << "synthesize_export accepted task 'mujoco'";
  } catch (const Error& e) {
    EXPECT_THAT(std::string(e.what()), AllOf(HasSubstr("'mujoco'"), HasSubstr("robotwin or libero")));
  }
  EXPECT_FALSE(fs::exists(tmp_ / "bad-task"));
  EXPECT_THROW(preset_config("tiny", "mujoco"), Error);
  EXPECT_EQ(synth_tasks(), (std::vector<std::string>{"robotwin", "libero"}));
}

// --- the motus family ------------------------------------------------------------------------------------

class MotusExportTest : public ExportTest {
 protected:
  const fs::path& motus() {
    if (motus_.empty()) {
      SynthOptions o;
      o.family = "motus";
      motus_ = synth("motus", o);
    }
    return motus_;
  }
  fs::path motus_model() { return motus() / "model.safetensors"; }
  std::string motus_error() { return load_error(motus()); }
  fs::path motus_;
};

TEST_F(MotusExportTest, LoadsTheTinyExport) {
  const Export ex = load_export(motus());
  EXPECT_EQ(ex.config.family, "motus");
  EXPECT_EQ(ex.weight_naming, "motus");
  EXPECT_TRUE(ex.ignored.empty());
  EXPECT_TRUE(ex.config.teacher_only());
  EXPECT_TRUE(ex.scheduler_weights.empty());
  const ModelGraphs g = ex.student_graphs();
  EXPECT_EQ(keys_of(ex.weights), weight_names({&g.prologue, &g.step}));
  for (const char* prefix : {"video_model.wan_model.", "action_expert.", "und_expert."})
    EXPECT_TRUE(std::any_of(ex.weights.begin(), ex.weights.end(), [&](const auto& w) { return w.first.rfind(prefix, 0) == 0; })) << prefix;
  EXPECT_EQ(ex.stats.mode, Normalization::min_max);
  ASSERT_EQ(ex.stats.min.size(), 14u);
  for (size_t i = 0; i < 14; ++i) EXPECT_LT(ex.stats.min[i], ex.stats.max[i]);
}

// Motus's state_dict() as upstream saves it: every expert again under its modules' handles, the VLM (with a
// non-float buffer), and the fork's pipeline embeddings. The model is the same; what was left out is reported.
TEST_F(MotusExportTest, UpstreamsAliasesAndVlmAreRecognisedAndReported) {
  const Export before = load_export(motus());
  int64_t aliased = 0, elements = 0;
  rewrite(motus_model(), [&](Tensors& t) {
    const Tensors canonical = t;
    for (const auto& [name, tensor] : canonical) {
      if (name.rfind("video_model.", 0) == 0) {
        t.emplace_back("video_module." + name, tensor);
        t.emplace_back("action_module." + name, tensor);
        aliased += 2, elements += 2 * tensor.numel();
      } else if (name.rfind("action_expert.", 0) == 0) {
        t.emplace_back("action_module." + name, tensor);
        ++aliased, elements += tensor.numel();
      } else {
        t.emplace_back("und_module." + name, tensor);
        ++aliased, elements += tensor.numel();
      }
    }
    t.emplace_back("vlm_model.model.language_model.layers.0.mlp.up_proj.weight", Tensor::zeros(DType::BF16, {6, 4}));
    t.emplace_back("und_module.vlm_model.model.language_model.embed_tokens.weight", Tensor::zeros(DType::BF16, {10, 4}));
    t.emplace_back("vlm_model.model.visual.rotary_pos_ids", Tensor::zeros(DType::I64, {3}));
    t.emplace_back("pipeline_chunk_embedding.weight", Tensor::zeros(DType::F32, {3, 24}));
  });
  const Export ex = load_export(motus());
  expect_same_tensors(ex.weights, before.weights);
  std::map<std::string, std::pair<int64_t, int64_t>> by_kind;  // "alias" / "vlm" / "pipeline" -> tensors, elements
  for (const IgnoredTensors& g : ex.ignored) {
    const std::string kind = g.rule.find("handle") != std::string::npos ? "alias" : g.rule.find("VLM") != std::string::npos ? "vlm" : "pipeline";
    by_kind[kind].first += g.tensors, by_kind[kind].second += g.elements;
    EXPECT_FALSE(g.example.empty());
  }
  EXPECT_EQ(by_kind["alias"], std::make_pair(aliased, elements));
  EXPECT_EQ(by_kind["vlm"], std::make_pair(int64_t(3), int64_t(24 + 40 + 3)));
  EXPECT_EQ(by_kind["pipeline"], std::make_pair(int64_t(1), int64_t(72)));
  EXPECT_EQ(ex.ignored.size(), 4u + 2u + 1u);  // one group per rule that matched: four handles, two VLM prefixes, one embedding
}

// A checkpoint with the experts under their modules' handles alone imports as the same model.
TEST_F(MotusExportTest, AnAliasStandsForAnExpertTheFilesLack) {
  const Export before = load_export(motus());
  rewrite(motus_model(), [&](Tensors& t) {
    for (auto& [name, tensor] : t)
      name = name.rfind("video_model.", 0) == 0 ? "video_module." + name
           : name.rfind("und_expert.", 0) == 0 ? "und_module." + name : name;
  });
  const Export ex = load_export(motus());
  expect_same_tensors(ex.weights, before.weights);
  EXPECT_TRUE(ex.ignored.empty());
}

TEST_F(MotusExportTest, AnAliasThatDiffersFromItsTensorIsRejected) {
  rewrite(motus_model(), [&](Tensors& t) {
    t.emplace_back("action_module.action_expert.registers", Tensor::zeros(DType::F32, {1, 3, 24}));
  });
  EXPECT_THAT(motus_error(), AllOf(HasSubstr("tensor 'action_module.action_expert.registers'"), HasSubstr("repeats 'action_expert.registers'"),
                                   HasSubstr("but is F32 [1, 3, 24] where that is F32 [1, 2, 24]")));
}

TEST_F(MotusExportTest, AMissingExpertIsNamed) {
  rewrite(motus_model(), [&](Tensors& t) { std::erase_if(t, [](const auto& x) { return x.first.rfind("und_expert.", 0) == 0; }); });
  EXPECT_THAT(motus_error(), AllOf(HasSubstr("model.safetensors: no tensor of the und expert (und_expert.*): a motus model needs "
                                             "its three experts, video, action and und")));
}

TEST_F(MotusExportTest, LayerCountsThatDoNotMatchAreNamed) {
  // More blocks in the file than the config says.
  rewrite(motus_model(), [&](Tensors& t) {
    const Tensors all = t;
    for (const auto& [name, tensor] : all)
      if (name.rfind("action_expert.blocks.1.", 0) == 0) t.emplace_back("action_expert.blocks.2." + name.substr(23), tensor);
  });
  EXPECT_THAT(motus_error(), HasSubstr("the action expert has blocks action_expert.blocks.0 to 2 (3 layers), but config.json's "
                                       "action.num_layers is 2"));
  // Fewer: a config of three layers over a two-layer checkpoint.
  rewrite(motus_model(), [&](Tensors& t) { std::erase_if(t, [](const auto& x) { return x.first.rfind("action_expert.blocks.2.", 0) == 0; }); });
  json config = json::parse(read_bytes(motus() / "config.json"));
  for (const char* e : {"video", "action", "und"}) config[e]["num_layers"] = 3;
  write_text(motus() / "config.json", config.dump());
  EXPECT_THAT(motus_error(), HasSubstr("the video expert has blocks video_model.wan_model.blocks.0 to 1 (2 layers), but config.json's "
                                       "video.num_layers is 3"));
  // And a config whose experts disagree never gets that far.
  config["und"]["num_layers"] = 2;
  write_text(motus() / "config.json", config.dump());
  EXPECT_THAT(motus_error(), HasSubstr("und.num_layers: must equal video.num_layers (3)"));
}

TEST_F(MotusExportTest, MissingMisshapenAndUnknownTensorsAreListed) {
  rewrite(motus_model(), [&](Tensors& t) {
    drop(t, "und_expert.blocks.1.wan_und_o.weight");
    find(t, "action_expert.blocks.0.wan_action_qkv") = Tensor::zeros(DType::F32, {3, 2, 24, 8});
    t.emplace_back("mystery.weight", Tensor::zeros(DType::F32, {2}));
  });
  EXPECT_THAT(motus_error(), AllOf(HasSubstr("missing (1):\n    und_expert.blocks.1.wan_und_o.weight [16, 32]"),
                                   HasSubstr("action_expert.blocks.0.wan_action_qkv in "), HasSubstr("[3, 2, 24, 8], expected [3, 2, 24, 16]"),
                                   HasSubstr("unused (1):\n    mystery.weight [2]")));
}

TEST_F(MotusExportTest, AnAdapterIsRefusedForNow) {
  fs::create_directories(motus() / "adapter");
  EXPECT_THAT(motus_error(), HasSubstr("adapter: LoRA adapters are not built for family motus yet (issue 22"));
}

TEST_F(MotusExportTest, SynthIsDeterministicAndRefusesWhatMotusHasNot) {
  SynthOptions o;
  o.family = "motus";
  const fs::path a = synth("a", o), b = synth("b", o);
  EXPECT_EQ(tree_of(a), tree_of(b));
  o.seed = 1;
  EXPECT_NE(tree_of(synth("c", o))["model.safetensors"], tree_of(a)["model.safetensors"]);
  o.seed = 0;
  o.preset = "base";
  EXPECT_TRUE(testing::throws_with([&] { synth("d", o); }, {"unknown motus preset 'base' (expected tiny, small or full)"}));
  o.preset = "tiny";
  o.task = "libero";
  EXPECT_TRUE(testing::throws_with([&] { synth("e", o); }, {"--task: motus's presets have RoboTwin's layout only"}));
  o.task = "robotwin";
  o.lora_rank = 4;
  EXPECT_TRUE(testing::throws_with([&] { synth("f", o); }, {"--lora-rank: a motus export has no adapter yet"}));
  // Shards and bf16 import as the same model.
  o.lora_rank = -1;
  o.shards = 3;
  expect_same_tensors(load_export(synth("g", o)).weights, load_export(a).weights);
  o.shards = 1;
  o.dtype = DType::BF16;
  const Export bf16 = load_export(synth("h", o));
  EXPECT_EQ(bf16.weights.at("und_expert.blocks.0.wan_und_qkv").dtype(), DType::BF16);
}

// stats.json for motus: none, or one min / max for state and action.
TEST(MotusStats, ParsesBothModes) {
  EXPECT_EQ(parse_motus_stats(R"({"normalization": "none"})", "stats.json", 3, 2).mode, Normalization::none);
  const NormStats s = parse_motus_stats(R"({"normalization": "min_max", "min": [-1, 0, 2], "max": [1, 0.5, 3]})", "stats.json", 3, 3);
  EXPECT_EQ(s.mode, Normalization::min_max);
  EXPECT_EQ(s.min, (std::vector<double>{-1, 0, 2}));
  EXPECT_EQ(s.max, (std::vector<double>{1, 0.5, 3}));
}

TEST(MotusStats, RejectsWhatIsNotOneOfThem) {
  auto error = [](const std::string& text, int64_t p = 3, int64_t a = 3) {
    try {
      parse_motus_stats(text, "stats.json", p, a);
    } catch (const Error& e) {
      return std::string(e.what());
    }
    return std::string("accepted");
  };
  EXPECT_EQ(error(R"({"normalization": "z_score"})"), R"(stats.json: normalization: expected "none" or "min_max", got "z_score")");
  EXPECT_EQ(error(R"({})"), R"(stats.json: normalization: missing ("none" or "min_max"))");
  EXPECT_EQ(error(R"({"normalization": "none", "min": [0, 0, 0]})"), R"(stats.json: min: given with normalization "none")");
  EXPECT_EQ(error(R"({"normalization": "min_max", "max": [1, 1, 1]})"), "stats.json: min: missing");
  EXPECT_EQ(error(R"({"normalization": "min_max", "min": [0, 0], "max": [1, 1, 1]})"), "stats.json: min: expected 3 numbers, got 2");
  EXPECT_EQ(error(R"({"normalization": "min_max", "min": [0, 1, 0], "max": [1, 1, 1]})"),
            "stats.json: max[1]: 1 is not above min[1] = 1 (state_n = (state - min) / (max - min))");
  EXPECT_EQ(error(R"({"normalization": "min_max", "min": [0, 0, 0], "max": [1, 1, 1]})", 3, 2),
            "stats.json: normalization: one min / max serves state and action, so context.proprio_dim (3) must equal "
            "action.action_dim (2)");
  EXPECT_EQ(error(R"({"normalization": "none", "state": {}})"), "stats.json: state: unknown field (expected normalization, min, max)");
  EXPECT_EQ(error(R"([])"), R"(stats.json: expected an object {"normalization": "none" | "min_max", ...})");
}

}  // namespace
}  // namespace wam
