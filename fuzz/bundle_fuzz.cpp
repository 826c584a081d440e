// libFuzzer target: the .wamb bundle loader, as `wam run MODEL.wamb` loads it (runtime/engine_runner.h
// EngineModel::load: Bundle::open, then one plan per graph bound to the portable kernels), and, for a bundle
// that loads, one adaptive policy call on generated inputs, as `wam run` makes next.
//
// The manifest carries a checksum, so almost every mutation of it would stop at the checksum check. When the
// fuzzed bytes hold a readable safetensors header with a wam.manifest, the harness writes the manifest's
// correct checksum into it first, so the fuzzer reaches the manifest, graph and weight-index parsers behind
// the check. (A wrong checksum is rejected by tests/runtime/bundle_test.cpp.)
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <nlohmann/json.hpp>
#include <string>

#include "base/random.h"
#include "fuzz/fuzz_util.h"
#include "runtime/engine_runner.h"

namespace {

std::string with_manifest_checksum(const std::string& bytes) {
  if (bytes.size() < 8) return bytes;
  uint64_t n = 0;
  for (int i = 7; i >= 0; --i) n = (n << 8) | uint8_t(bytes[size_t(i)]);
  if (n > bytes.size() - 8) return bytes;
  // dump() recurses: a header nested deeper than the reader accepts is left for the reader to reject.
  bool deep = false;
  const nlohmann::ordered_json::parser_callback_t depth = [&](int level, nlohmann::ordered_json::parse_event_t, nlohmann::ordered_json&) {
    deep = deep || level > 64;
    return true;
  };
  nlohmann::ordered_json header = nlohmann::ordered_json::parse(bytes.substr(8, n), depth, false);
  if (deep || header.is_discarded() || !header.is_object() || !header.contains("__metadata__")) return bytes;
  auto& meta = header["__metadata__"];
  if (!meta.is_object() || !meta.contains("wam.manifest") || !meta["wam.manifest"].is_string()) return bytes;
  char hex[17];
  std::snprintf(hex, sizeof hex, "%016llx",
                static_cast<unsigned long long>(wam::fnv1a(meta["wam.manifest"].get<std::string>())));
  meta["wam.manifest_fnv1a"] = std::string(hex);
  std::string text;
  try {
    text = header.dump();
  } catch (const nlohmann::json::exception&) {
    return bytes;  // not UTF-8: left for the reader to reject
  }
  text.append((8 - text.size() % 8) % 8, ' ');
  std::string out(8, '\0');
  for (int i = 0; i < 8; ++i) out[size_t(i)] = char(uint64_t(text.size()) >> (8 * i));
  return out + text + bytes.substr(8 + n);
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace wam;
  const std::string bytes = with_manifest_checksum(std::string(reinterpret_cast<const char*>(data), size));
  return fuzz::run_one([&] {
    const auto path = fuzz::write_scratch("model.wamb", bytes);
    const auto model = EngineModel::load(path, EngineOptions{kernels::Isa::portable, 1});
    TensorMap generated;
    const CallInputs in = complete_inputs(model->config(), {}, 0, generated);
    CallOutputs out(model->config());
    EngineSession(model).run(input_views(in), out.view, RunOptions{});
  });
}
