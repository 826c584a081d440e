#include "base/random.h"

#include <cmath>

namespace wam {

uint64_t splitmix64(uint64_t x) {
  x += 0x9e3779b97f4a7c15ull;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ull;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebull;
  return x ^ (x >> 31);
}

uint64_t fnv1a(const std::string& text) {
  uint64_t h = 0xcbf29ce484222325ull;
  for (unsigned char ch : text) h = (h ^ ch) * 0x100000001b3ull;
  return h;
}

float uniform_at(uint64_t key, uint64_t i) {
  const uint64_t bits = splitmix64(key ^ splitmix64(i));
  return float(int64_t(bits >> 40) - (int64_t(1) << 23)) * (1.0f / float(1 << 23));
}

std::vector<float> normal_stream(uint64_t seed, const std::string& name, int64_t count) {
  const uint64_t key = stream_key(seed, name);
  std::vector<float> out(static_cast<size_t>(count));
  for (int64_t i = 0; i < count; i += 2) {
    // u1 in (0, 1], u2 in [0, 1) from 53-bit draws.
    const double u1 = (double(splitmix64(key ^ splitmix64(uint64_t(2 * i))) >> 11) + 1.0) * 0x1.0p-53;
    const double u2 = double(splitmix64(key ^ splitmix64(uint64_t(2 * i + 1))) >> 11) * 0x1.0p-53;
    const double radius = std::sqrt(-2.0 * std::log(u1));
    out[i] = float(radius * std::cos(2.0 * M_PI * u2));
    if (i + 1 < count) out[i + 1] = float(radius * std::sin(2.0 * M_PI * u2));
  }
  return out;
}

}  // namespace wam
