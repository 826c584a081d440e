// Internal to kernels/amx/: tiles.h's interface on the AMX instructions. Only for translation units compiled
// with the amx flags, run after dispatch has confirmed AMX and the kernel's XTILEDATA permission.
#pragma once

#include <immintrin.h>

#include <cstdint>

#include "kernels/amx/tiles.h"

namespace wam::kernels::amx {

struct HardwareTiles {
  static void configure(const TileConfig& config) { _tile_loadconfig(&config); }
  static void release() { _tile_release(); }

  template <int R, int P>
  static void zero_c() {
    if constexpr (c_tile(R, P) == 0) _tile_zero(0);
    else if constexpr (c_tile(R, P) == 1) _tile_zero(1);
    else if constexpr (c_tile(R, P) == 2) _tile_zero(2);
    else _tile_zero(3);
  }
  template <int R, int P>
  static void store_c(float* c, int64_t stride_bytes) {
    if constexpr (c_tile(R, P) == 0) _tile_stored(0, c, stride_bytes);
    else if constexpr (c_tile(R, P) == 1) _tile_stored(1, c, stride_bytes);
    else if constexpr (c_tile(R, P) == 2) _tile_stored(2, c, stride_bytes);
    else _tile_stored(3, c, stride_bytes);
  }
  template <int R>
  static void load_a(const void* a, int64_t stride_bytes) {
    if constexpr (R == 0) _tile_loadd(4, a, stride_bytes);
    else _tile_loadd(5, a, stride_bytes);
  }
  template <int P>
  static void load_b(const void* b, int64_t stride_bytes) {
    if constexpr (P == 0) _tile_loadd(6, b, stride_bytes);
    else _tile_loadd(7, b, stride_bytes);
  }
  template <int R, int P>  // C[R][P] += A[R] . B[P]
  static void dot() {
    if constexpr (c_tile(R, P) == 0) _tile_dpbf16ps(0, 4, 6);
    else if constexpr (c_tile(R, P) == 1) _tile_dpbf16ps(1, 4, 7);
    else if constexpr (c_tile(R, P) == 2) _tile_dpbf16ps(2, 5, 6);
    else _tile_dpbf16ps(3, 5, 7);
  }
};

}  // namespace wam::kernels::amx
