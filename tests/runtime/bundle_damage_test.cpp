// A .wamb bundle damaged on disk or written by a hostile hand is refused at load with a message naming the
// file, never a crash. Damage: truncation anywhere, bytes appended, the manifest or its checksum edited
// (the checksum is FNV-1a of the manifest text; tensor bytes are not checksummed). Hostile: a manifest
// edited with its checksum recomputed, as anyone can; each case here was a crash or undefined behaviour
// found by fuzz/bundle_fuzz.cpp (or, for the interface, by reading how a session copies its inputs).
#include <gtest/gtest.h>

#include <cstdio>
#include <fstream>
#include <functional>
#include <iterator>
#include <nlohmann/json.hpp>

#include "base/random.h"
#include "importer/safetensors.h"
#include "importer/synth.h"
#include "runtime/bundle.h"
#include "runtime/engine_runner.h"
#include "tests/test_util.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using testing::throws_with;

std::string read_bytes(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

void write_bytes(const fs::path& path, const std::string& bytes) { std::ofstream(path, std::ios::binary) << bytes; }

std::string hex(uint64_t v) {
  char text[17];
  std::snprintf(text, sizeof text, "%016llx", static_cast<unsigned long long>(v));
  return text;
}

class BundleDamage : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new testing::TempDir;
    synthesize_export(*dir_ / "export", SynthOptions{});
    ConvertOptions options;
    options.budgets = {1, 2};
    convert_export(*dir_ / "export", *dir_ / "model.wamb", options);
  }
  static void TearDownTestSuite() {
    delete dir_;
    dir_ = nullptr;
  }
  static std::string original() { return read_bytes(*dir_ / "model.wamb"); }

  // The bundle with its header's bytes split into the 8-byte length, the header text and the data.
  struct Parts {
    std::string header, data;
  };
  static Parts split(const std::string& bytes) {
    uint64_t n = 0;
    for (int i = 7; i >= 0; --i) n = (n << 8) | uint8_t(bytes[size_t(i)]);
    return {bytes.substr(8, n), bytes.substr(8 + n)};
  }
  static std::string join(const std::string& header, const std::string& data) {
    std::string padded = header;
    padded.append((8 - padded.size() % 8) % 8, ' ');
    std::string out(8, '\0');
    for (int i = 0; i < 8; ++i) out[size_t(i)] = char(uint64_t(padded.size()) >> (8 * i));
    return out + padded + data;
  }

  fs::path write(const std::string& name, const std::string& bytes) {
    const fs::path path = tmp / name;
    write_bytes(path, bytes);
    return path;
  }
  // The bundle with `edit` applied to its manifest and the checksum recomputed.
  fs::path hostile(const std::string& name, const std::function<void(json&)>& edit) {
    const Parts parts = split(original());
    json header = json::parse(parts.header);
    json manifest = json::parse(header["__metadata__"]["wam.manifest"].get<std::string>());
    edit(manifest);
    const std::string text = manifest.dump();
    header["__metadata__"]["wam.manifest"] = text;
    header["__metadata__"]["wam.manifest_fnv1a"] = hex(fnv1a(text));
    return write(name, join(header.dump(), parts.data));
  }
  // Loads as `wam run` does: the bundle, then a plan per graph.
  static void load(const fs::path& path) { EngineModel::load(path, EngineOptions{kernels::Isa::portable, 1}); }

  testing::TempDir tmp;
  static testing::TempDir* dir_;
};

testing::TempDir* BundleDamage::dir_ = nullptr;

TEST_F(BundleDamage, TheUndamagedBundleLoads) {
  EXPECT_NO_THROW(load(write("ok.wamb", original())));
  EXPECT_NO_THROW(load(hostile("same.wamb", [](json&) {})));
}

TEST_F(BundleDamage, TruncationAnywhereIsDetected) {
  const std::string bytes = original();
  const size_t header_end = 8 + split(bytes).header.size();
  const std::vector<std::pair<size_t, std::string>> cuts = {
      {0, "shorter than the 8-byte header length"},
      {5, "shorter than the 8-byte header length"},
      {8, "exceeds the 0 bytes that follow the length field (file truncated?)"},
      {header_end / 2, "(file truncated?)"},
      {header_end, "truncated data"},
      {(header_end + bytes.size()) / 2, "truncated data"},
      {bytes.size() - 1, "truncated data"},
  };
  for (const auto& [size, message] : cuts) {
    const fs::path path = write("cut.wamb", bytes.substr(0, size));
    EXPECT_TRUE(throws_with([&] { load(path); }, {path.string() + ": ", message})) << "cut at " << size;
  }
}

TEST_F(BundleDamage, AppendedBytesAreDetected) {
  const fs::path path = write("long.wamb", original() + std::string(3, '\0'));
  EXPECT_TRUE(throws_with([&] { load(path); }, {path.string() + ": ", "3 trailing bytes after the tensor data"}));
}

TEST_F(BundleDamage, AnEditedManifestOrChecksumIsDetected) {
  const std::string bytes = original();
  // One letter of the manifest changed inside the header: still valid JSON, but no longer the checksummed text.
  std::string edited = bytes;
  const size_t at = edited.find("gemm_dtype");
  ASSERT_NE(at, std::string::npos);
  edited[at] = 'G';
  const fs::path manifest = write("manifest.wamb", edited);
  EXPECT_TRUE(throws_with([&] { load(manifest); }, {manifest.string() + ": the manifest does not match its checksum"}));

  std::string checksum = bytes;
  const size_t field = checksum.find("wam.manifest_fnv1a");
  ASSERT_NE(field, std::string::npos);
  const size_t digit = checksum.find_first_of("0123456789abcdef", checksum.find(':', field) + 2);
  checksum[digit] = checksum[digit] == '0' ? '1' : '0';
  const fs::path sum = write("checksum.wamb", checksum);
  EXPECT_TRUE(throws_with([&] { load(sum); }, {sum.string() + ": the manifest does not match its checksum"}));
}

// The first packed GEMM weight of the manifest's index.
std::string first_packed(const json& m) {
  for (const auto& [name, w] : m.at("weights").items())
    if (w.at("kind") == "packed") return name;
  return "";
}

TEST_F(BundleDamage, HostilePackedWeightShapes) {
  // [0, 5] divided by zero (SIGFPE); [] threw std::out_of_range past the loader; [2^40, 2^40] overflowed.
  const std::vector<std::pair<json, std::string>> cases = {
      {json::array({0, 5}), "is not a GEMM weight [N, K] with N, K > 0"},
      {json::array(), "is not a GEMM weight [N, K] with N, K > 0"},
      {json::array({int64_t(1) << 40, int64_t(1) << 40}), "overflows 64 bits"},
  };
  for (const auto& c : cases) {
    const json& shape = c.first;  // not a structured binding: clang 14 cannot capture one
    const std::string& message = c.second;
    std::string name;
    const fs::path path = hostile("packed.wamb", [&](json& m) {
      name = first_packed(m);
      m["weights"][name]["shape"] = shape;
    });
    EXPECT_TRUE(throws_with([&] { load(path); }, {path.string() + ": ", "weight '" + name + "'", message})) << shape.dump();
  }
}

TEST_F(BundleDamage, HostileGraphNumbers) {
  // Each was undefined behaviour in the IR's shape rules or the planner (a signed overflow, a double cast to
  // int64 out of range) or a wild read (an output naming a value that does not exist).
  auto first_node = [](json& m, const char* graph, const char* op) -> json& {
    for (json& n : m["graphs"][graph]["nodes"])
      if (n["op"] == op) return n;
    throw std::runtime_error(cat("no ", op, " node in ", graph));
  };
  const std::vector<std::pair<std::function<void(json&)>, std::string>> cases = {
      {[](json& m) { m["graphs"]["step"]["outputs"][0][1] = 1000000; }, "output 'hidden' names value 1000000, which does not exist"},
      {[](json& m) { m["graphs"]["prologue"]["values"][0]["shape"] = {int64_t(1) << 62, 4}; },
       "graph 'prologue': the shape of value 0 holds 4611686018427387904 (expected integers of magnitude at most 2^31)"},
      {[&](json& m) { first_node(m, "step", "Attention")["scalars"]["heads"] = 1099511627776.0; },
       "attribute 'heads' is 1099511627776.0 (expected a number of magnitude at most 2^31)"},
      {[&](json& m) { first_node(m, "prologue", "Reshape")["lists"]["shape"] = {int64_t(1) << 31, int64_t(1) << 31}; },
       "attribute 'shape' spans more than 2^31 elements"},
      {[&](json& m) { first_node(m, "prologue", "Slice")["scalars"]["start"] = 1e300; }, "attribute 'start' is 1e+300"},
  };
  for (const auto& [edit, message] : cases) {
    const fs::path path = hostile("graph.wamb", edit);
    EXPECT_TRUE(throws_with([&] { load(path); }, {path.string() + ": ", message})) << message;
  }
}

TEST_F(BundleDamage, GraphsMustHaveTheInterfaceTheirConfigImplies) {
  // A session sizes its buffers by the manifest's config and copies them into slots the graphs size: a
  // config that says 9 text tokens over graphs of 8 wrote the 10-byte context mask into a 9-byte slot.
  const fs::path text = hostile("text.wamb", [](json& m) { m["config"]["context"]["text_len"] = 9; });
  EXPECT_TRUE(throws_with([&] { load(text); }, {"graph 'instruction': ", "input 'text' is F32[8, 32], this config needs F32[9, 32]"}));
  const fs::path unknown = hostile("unknown.wamb", [](json& m) {
    for (json& v : m["graphs"]["scheduler"]["values"])
      if (!v.is_null() && v["name"] == "state") v["name"] = "stat";
  });
  EXPECT_TRUE(throws_with([&] { load(unknown); }, {"graph 'scheduler': input 'stat' is not an input of this config's graph"}));
  const fs::path output = hostile("output.wamb", [](json& m) { m["graphs"]["step"]["outputs"][0][0] = "hiddn"; });
  EXPECT_TRUE(throws_with([&] { load(output); }, {"no output 'hidden'"}));
}

}  // namespace
}  // namespace wam
