// Deterministic, counter-based random numbers keyed by (seed, name): the same values on every machine and
// library, independent of the order in which tensors are generated.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace wam {

uint64_t splitmix64(uint64_t x);
uint64_t fnv1a(const std::string& text);
// The key of the stream named `name` under `seed`.
inline uint64_t stream_key(uint64_t seed, const std::string& name) { return splitmix64(seed ^ fnv1a(name)); }
// Element i of stream `key`: uniform in [-1, 1) with 24 exact bits, no libm involved (bit-identical anywhere).
float uniform_at(uint64_t key, uint64_t i);
// `count` standard normals of stream (seed, name), by Box-Muller.
std::vector<float> normal_stream(uint64_t seed, const std::string& name, int64_t count);

}  // namespace wam
