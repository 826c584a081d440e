// Internal to kernels/amx/: the tile interface of tiles.h carried out in software, per calling thread, after
// Intel's description of LDTILECFG, TILELOADD, TILESTORED, TILEZERO, TDPBF16PS and TILERELEASE: loads zero what
// lies past a tile's configured rows and bytes; TDPBF16PS takes bf16 denormal inputs as zero, rounds every
// accumulation to nearest even and flushes denormal results to zero. Every condition under which the hardware
// raises #UD (an unconfigured tile, shapes that do not chain, limits of palette 1) throws wam::Error instead,
// so a kernel that would fault on an AMX machine fails its tests here. Slow (scalar): for tests only.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

#include "base/dtype.h"
#include "base/error.h"
#include "kernels/amx/tiles.h"

namespace wam::kernels::amx {

class EmulatedTiles {
 public:
  static void configure(const TileConfig& config) {
    if (config.palette != 1) fail("emulated AMX: ldtilecfg with palette ", int(config.palette), " (the kernels use 1)");
    for (int t = 0; t < 8; ++t)
      if (config.rows[t] > 16 || config.colsb[t] > 64 || (config.rows[t] == 0) != (config.colsb[t] == 0))
        fail("emulated AMX: tile ", t, " configured with ", int(config.rows[t]), " rows of ", config.colsb[t], " bytes");
    state() = State{};
    state().configured = true;
    for (int t = 0; t < 8; ++t) state().tile[t].rows = config.rows[t], state().tile[t].colsb = config.colsb[t];
  }
  static void release() { state() = State{}; }

  template <int R, int P>
  static void zero_c() {
    std::memset(used(c_tile(R, P)).bytes, 0, sizeof(Tile::bytes));
  }
  template <int R, int P>
  static void store_c(float* c, int64_t stride_bytes) {
    store(c_tile(R, P), c, stride_bytes);
  }
  template <int R>
  static void load_a(const void* a, int64_t stride_bytes) {
    load(a_tile(R), a, stride_bytes);
  }
  template <int P>
  static void load_b(const void* b, int64_t stride_bytes) {
    load(b_tile(P), b, stride_bytes);
  }
  template <int R, int P>
  static void dot() {
    Tile& c = used(c_tile(R, P));
    const Tile& a = used(a_tile(R));
    const Tile& b = used(b_tile(P));
    if (c.rows != a.rows || c.colsb != b.colsb || a.colsb != 4 * b.rows || c.colsb % 4 != 0 || a.colsb % 4 != 0)
      fail("emulated AMX: tdpbf16ps tmm", c_tile(R, P), ", tmm", a_tile(R), ", tmm", b_tile(P), " on shapes that do not chain (C ",
           int(c.rows), "x", c.colsb, " B, A ", int(a.rows), "x", a.colsb, " B, B ", int(b.rows), "x", b.colsb, " B)");
    for (int m = 0; m < c.rows; ++m)
      for (int k = 0; k < a.colsb / 4; ++k)
        for (int n = 0; n < c.colsb / 4; ++n) {
          float acc = c.f32(m, n);
          acc = flush(std::fma(input(a.bf16(m, 2 * k)), input(b.bf16(k, 2 * n)), acc));
          acc = flush(std::fma(input(a.bf16(m, 2 * k + 1)), input(b.bf16(k, 2 * n + 1)), acc));
          c.set_f32(m, n, acc);
        }
  }

 private:
  struct Tile {
    uint8_t rows = 0;
    uint16_t colsb = 0;
    alignas(64) uint8_t bytes[16 * 64] = {};
    float f32(int m, int n) const { float v; std::memcpy(&v, bytes + m * 64 + 4 * n, 4); return v; }
    void set_f32(int m, int n, float v) { std::memcpy(bytes + m * 64 + 4 * n, &v, 4); }
    uint16_t bf16(int m, int i) const { uint16_t v; std::memcpy(&v, bytes + m * 64 + 2 * i, 2); return v; }
  };
  struct State {
    bool configured = false;
    Tile tile[8];
  };
  static State& state() {
    thread_local State s;
    return s;
  }
  static Tile& used(int t) {
    if (!state().configured) fail("emulated AMX: tmm", t, " used before ldtilecfg");
    Tile& tile = state().tile[t];
    if (tile.rows == 0) fail("emulated AMX: tmm", t, " is not configured");
    return tile;
  }
  static void load(int t, const void* src, int64_t stride_bytes) {
    Tile& tile = used(t);
    std::memset(tile.bytes, 0, sizeof(tile.bytes));
    for (int m = 0; m < tile.rows; ++m)
      std::memcpy(tile.bytes + m * 64, static_cast<const uint8_t*>(src) + m * stride_bytes, tile.colsb);
  }
  static void store(int t, void* dst, int64_t stride_bytes) {
    const Tile& tile = used(t);
    for (int m = 0; m < tile.rows; ++m)
      std::memcpy(static_cast<uint8_t*>(dst) + m * stride_bytes, tile.bytes + m * 64, tile.colsb);
  }
  static float input(uint16_t bits) {  // denormal bf16 inputs count as zero (keeping the sign)
    return (bits & 0x7f80u) == 0 ? bf16_to_f32(static_cast<uint16_t>(bits & 0x8000u)) : bf16_to_f32(bits);
  }
  static float flush(float v) { return std::fpclassify(v) == FP_SUBNORMAL ? std::copysign(0.0f, v) : v; }
};

}  // namespace wam::kernels::amx
