// libFuzzer target: the export importer (importer/export.h load_export) on a directory assembled from the
// fuzzed bytes (fuzz_util.h split_files: config.json, the base weights or an HF index with two shards, the
// adapter, the scheduler, stats.json). An export that imports also has its student and teacher graphs built,
// as `wam convert` does next.
#include <cstddef>
#include <cstdint>

#include "fuzz/fuzz_util.h"
#include "importer/export.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace wam;
  return fuzz::run_one([&] {
    fuzz::clear_scratch();
    for (const auto& [name, body] : fuzz::split_files({reinterpret_cast<const char*>(data), size}))
      fuzz::write_scratch(name, body);
    const Export ex = load_export(fuzz::scratch_dir());
    (void)ex.student_graphs();
    (void)ex.teacher_graphs();
  });
}
