// What `wam synth` writes whatever the family (importer/synth.h): tensors from the counter-based generator keyed by
// (seed, canonical name) (base/random.h), or given tables, into one safetensors file or HF shards with their index.
// Values are bit-identical on any machine and independent of file order and sharding (docs/synth.md).
#pragma once

#include <filesystem>
#include <functional>
#include <string>
#include <vector>

#include "base/dtype.h"
#include "base/tensor.h"

namespace wam::synth {

// Element i is offset + spread * u_i, u_i uniform in [-1, 1) from the stream (seed, key).
struct Init {
  float offset = 0, spread = 0;
};
Init with_std(double std);  // offset 0, spread sqrt(3) std

struct Spec {
  std::string name;           // written to the file
  std::string key;            // the canonical name: the generator key, so values do not depend on the file
  Shape shape;
  Init init;
  std::vector<float> values;  // exact values (a table the model defines), used instead of the generator if not empty
};

using Progress = std::function<void(const std::string&)>;

// One safetensors file of `specs` in `dtype` (F32 or BF16; BF16 rounds to nearest even).
void write_specs(const std::filesystem::path& path, const std::vector<Spec>& specs, DType dtype, uint64_t seed,
                 const Progress& progress);
// model.safetensors (shards == 1), or `shards` files model-0000i-of-0000n.safetensors of contiguous groups of about
// equal bytes, never empty, with model.safetensors.index.json.
void write_base_weights(const std::filesystem::path& dir, const std::vector<Spec>& specs, DType dtype, uint64_t seed,
                        int shards, const Progress& progress);
// `size` values offset + spread * u of the stream (seed, name): synthesized statistics.
std::vector<double> random_vector(uint64_t seed, const std::string& name, size_t size, double offset, double spread);

}  // namespace wam::synth
