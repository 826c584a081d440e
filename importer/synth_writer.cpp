#include "importer/synth_writer.h"

#include <cmath>
#include <cstdio>
#include <cstring>
#include <nlohmann/json.hpp>

#include "base/atomic_file.h"
#include "base/error.h"
#include "base/random.h"
#include "importer/safetensors.h"

namespace wam::synth {
namespace {

namespace fs = std::filesystem;

uint64_t bytes_of(const std::vector<Spec>& specs, size_t end, DType dtype) {
  uint64_t bytes = 0;
  for (size_t i = 0; i < end; ++i) bytes += uint64_t(numel(specs[i].shape)) * dtype_size(dtype);
  return bytes;
}

void fill_tensor(const Spec& spec, DType dtype, uint64_t seed, std::vector<std::byte>& out) {
  const uint64_t key = stream_key(seed, spec.key);
  const int64_t count = numel(spec.shape);
  if (!spec.values.empty() && int64_t(spec.values.size()) != count)
    fail("synth: ", spec.name, ": ", spec.values.size(), " values for ", shape_str(spec.shape));
  for (int64_t i = 0; i < count; ++i) {
    const float v = spec.values.empty() ? spec.init.offset + spec.init.spread * uniform_at(key, uint64_t(i)) : spec.values[size_t(i)];
    if (dtype == DType::BF16) {
      const uint16_t b = f32_to_bf16(v);
      std::memcpy(out.data() + 2 * i, &b, 2);
    } else {
      std::memcpy(out.data() + 4 * i, &v, 4);
    }
  }
}

}  // namespace

Init with_std(double std) {
  const float sqrt3 = std::sqrt(3.0f);  // a float, as the first synthesized exports had it: their values stay
  return Init{0.0f, float(std * sqrt3)};
}

void write_specs(const fs::path& path, const std::vector<Spec>& specs, DType dtype, uint64_t seed, const Progress& progress) {
  std::vector<TensorSpec> header;
  for (const Spec& s : specs) header.push_back({s.name, dtype, s.shape});
  const uint64_t total = bytes_of(specs, specs.size(), dtype);
  uint64_t done = 0;
  int reported = 0;
  write_safetensors_streamed(path, header, {{"format", "pt"}}, [&](size_t i, std::vector<std::byte>& bytes) {
    fill_tensor(specs[i], dtype, seed, bytes);
    done += bytes.size();
    const int percent = total ? int(100 * done / total) : 100;
    if (progress && total > (64u << 20) && percent / 10 > reported / 10) {
      reported = percent;
      progress(cat("  ", path.filename().string(), ": ", percent, "% of ", total >> 20, " MiB"));
    }
  });
}

void write_base_weights(const fs::path& dir, const std::vector<Spec>& specs, DType dtype, uint64_t seed, int shards,
                        const Progress& progress) {
  auto say = [&](const std::string& line) { if (progress) progress(line); };
  if (shards == 1) {
    write_specs(dir / "model.safetensors", specs, dtype, seed, progress);
    say(cat("model.safetensors: ", specs.size(), " tensors"));
    return;
  }
  // Contiguous groups of roughly equal bytes, as HF's save_pretrained does; never an empty shard.
  if (size_t(shards) > specs.size()) fail("--shards: ", shards, " shards for ", specs.size(), " tensors would leave some empty");
  const uint64_t total = bytes_of(specs, specs.size(), dtype);
  nlohmann::json weight_map = nlohmann::json::object();
  size_t next = 0;
  for (int shard = 0; shard < shards; ++shard) {
    char file[64];
    std::snprintf(file, sizeof file, "model-%05d-of-%05d.safetensors", shard + 1, shards);
    std::vector<Spec> part;
    const uint64_t limit = total * uint64_t(shard + 1) / uint64_t(shards);
    uint64_t bytes = bytes_of(specs, next, dtype);
    // Each shard takes at least one tensor and leaves at least one for every shard after it.
    while (next < specs.size() &&
           (part.empty() || ((bytes < limit || shard == shards - 1) && specs.size() - next > size_t(shards - 1 - shard)))) {
      bytes += uint64_t(numel(specs[next].shape)) * dtype_size(dtype);
      weight_map[specs[next].name] = file;
      part.push_back(specs[next++]);
    }
    write_specs(dir / file, part, dtype, seed, progress);
    say(cat(file, ": ", part.size(), " tensors"));
  }
  write_file_atomically(dir / "model.safetensors.index.json",
                        nlohmann::json{{"metadata", {{"total_size", total}}}, {"weight_map", weight_map}}.dump(2) + "\n");
}

std::vector<double> random_vector(uint64_t seed, const std::string& name, size_t size, double offset, double spread) {
  const uint64_t key = stream_key(seed, name);
  std::vector<double> v(size);
  for (size_t i = 0; i < size; ++i) v[i] = offset + spread * double(uniform_at(key, i));
  return v;
}

}  // namespace wam::synth
