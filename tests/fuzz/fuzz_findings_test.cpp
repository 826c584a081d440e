// What the fuzz targets found (docs/reliability.md), each pinned to the clear error it gets now. The inputs
// are committed under tests/data/fuzz/<target>/ (fuzz/replay.cmake also replays them through the targets);
// inputs too large to commit (JSON nested 200,000 deep) are built here. Findings of the bundle target are
// in tests/runtime/bundle_damage_test.cpp.
#include <gtest/gtest.h>

#include <fstream>
#include <iterator>
#include <nlohmann/json.hpp>
#include <string>

#include "fuzz/fuzz_util.h"
#include "importer/config.h"
#include "importer/export.h"
#include "importer/lora.h"
#include "importer/safetensors.h"
#include "tests/test_util.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using testing::throws_with;

const fs::path kFindings = fs::path(WAM_TEST_DATA_DIR) / "fuzz";
const fs::path kCorpus = fs::path(WAM_TEST_DATA_DIR) / ".." / ".." / "fuzz" / "corpus";

std::string read_bytes(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  EXPECT_TRUE(in) << path;
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

std::string safetensors_with_header(const std::string& header) {
  std::string out(8, '\0');
  for (int i = 0; i < 8; ++i) out[size_t(i)] = char(uint64_t(header.size()) >> (8 * i));
  return out + header;
}

class FuzzFindings : public ::testing::Test {
 protected:
  // The export target's input unpacked into a directory, as the target does.
  fs::path unpack(const std::string& input) {
    const fs::path dir = tmp / "export";
    fs::create_directories(dir);
    for (const auto& [name, body] : fuzz::split_files(input)) {
      fs::create_directories((dir / name).parent_path());
      std::ofstream(dir / name, std::ios::binary) << body;
    }
    return dir;
  }
  fs::path file(const std::string& bytes) {
    const fs::path path = tmp / "input.safetensors";
    std::ofstream(path, std::ios::binary) << bytes;
    return path;
  }
  testing::TempDir tmp;
};

// config.json sizes the graphs before any weight is read: a few bytes demanded an int64 overflow (UBSan),
// a 2^31 x 2^31 RoPE table (std::length_error escaping as a crash), or 100,000 layers (a timeout).
TEST_F(FuzzFindings, ConfigDimensionsAreCappedBeforeTheGraphsAreBuilt) {
  const std::vector<std::pair<std::string, std::string>> cases = {
      {"config-hidden-dim-overflow", "action.hidden_dim: expected at most 65536, got 4611686018427387904"},
      {"config-horizon-overflow", "action.horizon: expected at most 65536, got 4611686018427387904"},
      {"config-scheduler-width-overflow", "scheduler.width: expected at most 65536, got 4611686018427387904"},
      {"config-latent-too-large", "observation.latent_h: expected at most 65536, got 2147483648"},
      {"config-layers-too-many", "video.num_layers: expected at most 128, got 100000"},
  };
  for (const auto& [name, message] : cases) {
    const fs::path dir = unpack(read_bytes(kFindings / "export" / name));
    EXPECT_TRUE(throws_with([&] { load_export(dir); }, {(dir / "config.json").string(), message})) << name;
    fs::remove_all(dir);
  }
}

// Within the per-field caps, the products that size a RoPE table or an attention width are capped too.
TEST_F(FuzzFindings, ConfigProductsAreCapped) {
  const json seed = json::parse(fuzz::split_files(read_bytes(kCorpus / "export" / "f32")).front().second);
  auto error_of = [&](const std::function<void(json&)>& edit) {
    json j = seed;
    edit(j);
    try {
      parse_config(j.dump(), "config.json");
    } catch (const Error& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  EXPECT_EQ(error_of([](json&) {}), "no error");
  EXPECT_EQ(error_of([](json& j) {
              j["observation"]["latent_h"] = 1024, j["observation"]["latent_w"] = 1024;
            }),
            "config.json: observation: 262144 video tokens of head_dim 6 exceed 65536 tokens or 4194304 RoPE table elements");
  EXPECT_EQ(error_of([](json& j) {
              j["action"]["horizon"] = 65536, j["action"]["head_dim"] = j["video"]["head_dim"] = 128;
            }),
            "config.json: action.horizon: horizon x head_dim = 8388608 exceeds 4194304 (the action RoPE table)");
  EXPECT_EQ(error_of([](json& j) {
              j["action"]["num_heads"] = j["video"]["num_heads"] = 1024, j["action"]["head_dim"] = j["video"]["head_dim"] = 128;
            }),
            "config.json: action.num_heads: num_heads x head_dim = 131072 exceeds 65536");
}

// A safetensors header nested 200,000 deep overflowed the stack (nlohmann's recursive dump() in an error
// message) or, as nested objects, took quadratic memory for the key paths (out of memory at 2 GB).
TEST_F(FuzzFindings, JsonNestingIsCappedAt64Levels) {
  const std::string deep(200000, '[');
  const std::string undeep(200000, ']');
  std::string objects, close;
  for (int i = 0; i < 100000; ++i) objects += "{\"a\":", close += "}";
  const std::vector<std::pair<std::string, std::string>> headers = {
      {"shape", R"({"x":{"dtype":"F32","shape":)" + deep + undeep + R"(,"data_offsets":[0,0]}})"},
      {"metadata", R"({"__metadata__":)" + deep + undeep + "}"},
      {"objects", R"({"x":)" + objects + "1" + close + "}"},
  };
  for (const auto& [label, header] : headers) {
    const fs::path path = file(safetensors_with_header(header));
    EXPECT_TRUE(throws_with([&] { SafetensorsFile::open(path); }, {path.string() + ": header: nested deeper than 64 levels"})) << label;
  }
  for (const char* name : {"shape-nested-65-deep", "entry-nested-65-deep"}) {
    const fs::path path = file(read_bytes(kFindings / "safetensors" / name));
    EXPECT_TRUE(throws_with([&] { SafetensorsFile::open(path); }, {"nested deeper than 64 levels"})) << name;
  }
  // 64 levels are still read (and rejected for what they are, not for their depth).
  const fs::path shallow = file(safetensors_with_header(R"({"x":{"dtype":"F32","shape":)" + std::string(62, '[') + std::string(62, ']') +
                                                        R"(,"data_offsets":[0,0]}})"));
  EXPECT_TRUE(throws_with([&] { SafetensorsFile::open(shallow); }, {"shape[0] must be a non-negative integer"}));
}

// adapter_config.json's target_modules regex: "(.*)*z" backtracked exponentially over each module path (a
// timeout), a pattern nested 20,000 deep overflowed the stack in libstdc++'s recursive regex compiler.
TEST_F(FuzzFindings, TargetModulesRegexesAreBoundedAndMatchedWithoutBacktracking) {
  // The committed input: the seed export with target_modules "(.*)*z", which matches no module path. It is
  // now refused at once for what it is, an adapter whose keys the pattern does not cover.
  const fs::path dir = unpack(read_bytes(kFindings / "export" / "adapter-regex-backtracking"));
  EXPECT_TRUE(throws_with([&] { load_export(dir); }, {"adapter_model.safetensors", "is not covered by target_modules [\"(.*)*z\"]"}));

  json seed;
  for (const auto& [name, body] : fuzz::split_files(read_bytes(kCorpus / "export" / "f32")))
    if (name == "adapter/adapter_config.json") seed = json::parse(body);
  ASSERT_TRUE(seed.contains("target_modules"));
  auto error_of = [&](const std::string& pattern) {
    json j = seed;
    j["target_modules"] = pattern;
    try {
      parse_adapter_config(j.dump(), "adapter_config.json");
    } catch (const Error& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  const std::string nested = std::string(20000, '(') + std::string(20000, ')');
  EXPECT_EQ(error_of(nested), "adapter_config.json: target_modules: the regular expression has 40000 characters, more than 1024");
  EXPECT_EQ(error_of("(a{1000})"), "adapter_config.json: target_modules: the repetition count 1000 exceeds 64");
  EXPECT_EQ(error_of("a{2,65}"), "adapter_config.json: target_modules: the repetition count 65 exceeds 64");
  EXPECT_EQ(error_of("a\\{1000}"), "no error");  // an escaped brace is a literal, not a repetition
  EXPECT_EQ(error_of("(.*)*z"), "no error");
  EXPECT_NE(error_of("(a)\\1").find("invalid regular expression"), std::string::npos) << "back-references need backtracking";
  // Exactly PEFT's full-match semantics still, on the polynomial executor.
  json with_q = seed;
  with_q["target_modules"] = "(.*)*q";
  const AdapterConfig c = parse_adapter_config(with_q.dump(), "adapter_config.json");
  EXPECT_TRUE(adapter_targets_module(c, "mixtures.action.blocks.0.self_attn.q"));
  EXPECT_FALSE(adapter_targets_module(c, "mixtures.action.blocks.0.self_attn.k"));
  // A regex config that parse_adapter_config did not make has no compiled regex: an error, not a crash.
  AdapterConfig by_hand;
  by_hand.target_modules_is_regex = true;
  by_hand.target_modules = {"(.*)*q"};
  EXPECT_THROW(adapter_targets_module(by_hand, "mixtures.action.blocks.0.self_attn.q"), Error);
}

}  // namespace
}  // namespace wam
