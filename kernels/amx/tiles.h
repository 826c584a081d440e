// Internal to kernels/amx/: the tile registers of bf16_gemm_32x32__amx and their configuration, behind an
// interface (configure, release, zero_c, load_a, load_b, dot, store_c) that two backends implement:
// HardwareTiles (hardware_tiles.h) issues the AMX instructions; EmulatedTiles (emulated_tiles.h) carries them out in
// software with the semantics and faults of Intel's description, so that the kernel's blocking, layout and edge
// handling are tested on hosts without AMX (this project's test host has none).
//
// Tile roles (fixed, because the AMX intrinsics take the tile number as a literal): tmm(2r + p) accumulates
// C[row tile r][panel p] (r, p in {0, 1}: 32 rows x 32 columns of fp32), tmm(4 + r) holds row tile r of A
// (up to 16 rows x 16 bf16 pairs), tmm(6 + p) holds 16 k pairs of weight panel p (16 pairs x 16 columns x 2,
// the packed VNNI layout as it is).
#pragma once

#include <cstdint>

namespace wam::kernels::amx {

// The 64-byte operand of ldtilecfg (palette 1): per tile, rows and bytes per row; unused tiles stay 0.
struct alignas(64) TileConfig {
  uint8_t palette = 1;
  uint8_t start_row = 0;
  uint8_t reserved[14] = {};
  uint16_t colsb[16] = {};
  uint8_t rows[16] = {};
};
static_assert(sizeof(TileConfig) == 64);

constexpr int c_tile(int r, int p) { return 2 * r + p; }
constexpr int a_tile(int r) { return 4 + r; }
constexpr int b_tile(int p) { return 6 + p; }

}  // namespace wam::kernels::amx
