// libFuzzer target: the safetensors reader (importer/safetensors.h) on one file made of the fuzzed bytes.
// Every tensor of a file that opens is read in full and widened to double when it is a float, so a range that
// passes validation but reaches past the mapping, or a conversion that misreads a dtype, is caught here.
#include <cstddef>
#include <cstdint>

#include "fuzz/fuzz_util.h"
#include "importer/safetensors.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace wam;
  return fuzz::run_one([&] {
    const auto path = fuzz::write_scratch("input.safetensors", {reinterpret_cast<const char*>(data), size});
    const SafetensorsFile file = SafetensorsFile::open(path);
    uint64_t sum = file.metadata().size();
    for (const SafetensorsEntry& e : file.entries()) {
      const Tensor t = file.tensor(e.name);
      const auto* bytes = static_cast<const unsigned char*>(t.data());
      for (size_t i = 0; i < t.nbytes(); ++i) sum += bytes[i];
      if (dtype_is_float(t.dtype())) sum += t.to_f64().size();
    }
    // Kept observable so the reads are not optimized away.
    if (sum == 0xdeadbeefcafeULL) fail("unreachable");
  });
}
