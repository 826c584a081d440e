// The software tiles that the AMX kernel's tests run on (kernels/amx/emulated_tiles.h) keep the rules of the
// hardware they stand in for: TDPBF16PS's arithmetic (pairs, denormal inputs as zero, denormal results
// flushed), zeros past a tile's configured bytes, and a fault (here wam::Error) wherever an AMX machine would
// raise #UD. Without these, the AMX GEMM could pass its emulated tests and still fault or differ on hardware.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <vector>

#include "base/dtype.h"
#include "base/error.h"
#include "kernels/amx/emulated_tiles.h"

namespace wam {
namespace {

using kernels::amx::EmulatedTiles;
using kernels::amx::TileConfig;

// C tile 0 with `rows` rows of 16 floats, A tile 4 with `rows` rows of `pairs` pairs, B tile 6 of `pairs` rows.
TileConfig config(int rows, int pairs) {
  TileConfig c;
  c.rows[0] = uint8_t(rows), c.colsb[0] = 64;
  c.rows[4] = uint8_t(rows), c.colsb[4] = uint16_t(4 * pairs);
  c.rows[6] = uint8_t(pairs), c.colsb[6] = 64;
  return c;
}

// C[0][0] of one tdpbf16ps of A = one pair (a0, a1) by B = one row whose column 0 holds (b0, b1).
float dot_pair(uint16_t a0, uint16_t a1, uint16_t b0, uint16_t b1) {
  EmulatedTiles::configure(config(1, 1));
  const uint16_t a[2] = {a0, a1};
  uint16_t b[32] = {};
  b[0] = b0, b[1] = b1;
  float c[16] = {};
  EmulatedTiles::load_a<0>(a, 4);
  EmulatedTiles::load_b<0>(b, 64);
  EmulatedTiles::zero_c<0, 0>();
  EmulatedTiles::dot<0, 0>();
  EmulatedTiles::store_c<0, 0>(c, 64);
  EmulatedTiles::release();
  return c[0];
}

TEST(AmxEmulatedTiles, DotProductOfPairsAccumulatesInFp32) {
  const uint16_t two = f32_to_bf16(2.0f), three = f32_to_bf16(3.0f), half = f32_to_bf16(0.5f), minus = f32_to_bf16(-4.0f);
  EXPECT_EQ(dot_pair(two, three, half, minus), 2.0f * 0.5f + 3.0f * -4.0f);

  // 16 rows x 16 pairs against 16 columns: every element is the sum over the pairs, in order.
  TileConfig c = config(16, 16);
  EmulatedTiles::configure(c);
  std::vector<uint16_t> a(16 * 32), b(16 * 32);
  for (size_t i = 0; i < a.size(); ++i) a[i] = f32_to_bf16(float(int(i % 7) - 3) * 0.25f);
  for (size_t i = 0; i < b.size(); ++i) b[i] = f32_to_bf16(float(int(i % 5) - 2) * 0.5f);
  std::vector<float> out(16 * 16);
  EmulatedTiles::load_a<0>(a.data(), 64);
  EmulatedTiles::load_b<0>(b.data(), 64);
  EmulatedTiles::zero_c<0, 0>();
  EmulatedTiles::dot<0, 0>();
  EmulatedTiles::dot<0, 0>();  // twice: accumulates
  EmulatedTiles::store_c<0, 0>(out.data(), 64);
  EmulatedTiles::release();
  for (int m = 0; m < 16; ++m)
    for (int n = 0; n < 16; ++n) {
      float expected = 0;
      for (int k = 0; k < 32; ++k) expected += bf16_to_f32(a[m * 32 + k]) * bf16_to_f32(b[(k / 2) * 32 + 2 * n + k % 2]);
      EXPECT_EQ(out[m * 16 + n], 2 * expected) << m << ", " << n;  // small integers times powers of 2: exact
    }
}

TEST(AmxEmulatedTiles, DenormalInputsCountAsZeroAndDenormalResultsFlush) {
  const uint16_t denormal = 0x0001, huge = f32_to_bf16(std::ldexp(1.0f, 120)), one = f32_to_bf16(1.0f);
  // Without DAZ, 2^-133 x 2^120 = 2^-13.
  EXPECT_EQ(dot_pair(denormal, 0, huge, 0), 0.0f);
  EXPECT_EQ(dot_pair(one, 0, denormal, 0), 0.0f);
  // 2^-100 x 2^-30 = 2^-130 is a denormal fp32 result: flushed.
  EXPECT_EQ(dot_pair(f32_to_bf16(std::ldexp(1.0f, -100)), 0, f32_to_bf16(std::ldexp(1.0f, -30)), 0), 0.0f);
  // NaN and Inf are not denormals.
  EXPECT_TRUE(std::isnan(dot_pair(f32_to_bf16(NAN), 0, one, 0)));
  EXPECT_TRUE(std::isinf(dot_pair(f32_to_bf16(INFINITY), 0, one, 0)));
}

TEST(AmxEmulatedTiles, LoadsZeroWhatLiesPastTheConfiguredShape) {
  EmulatedTiles::configure(config(2, 3));  // A: 2 rows of 3 pairs (12 bytes)
  std::vector<uint16_t> a(2 * 32, f32_to_bf16(1.0f)), b(16 * 32, f32_to_bf16(1.0f));
  float out[2 * 16];
  EmulatedTiles::load_a<0>(a.data(), 64);
  EmulatedTiles::load_b<0>(b.data(), 64);  // 3 rows are read, the other 13 of memory are not part of the tile
  EmulatedTiles::zero_c<0, 0>();
  EmulatedTiles::dot<0, 0>();
  EmulatedTiles::store_c<0, 0>(out, 64);
  EmulatedTiles::release();
  for (float v : out) EXPECT_EQ(v, 6.0f);  // 3 pairs of 1 x 1 + 1 x 1
}

TEST(AmxEmulatedTiles, FaultsWhereTheHardwareWould) {
  EmulatedTiles::release();
  float c[16 * 16];
  EXPECT_THROW((EmulatedTiles::zero_c<0, 0>()), Error);  // before any ldtilecfg

  TileConfig bad_palette = config(1, 1);
  bad_palette.palette = 0;
  EXPECT_THROW(EmulatedTiles::configure(bad_palette), Error);
  TileConfig too_wide = config(1, 1);
  too_wide.colsb[4] = 68;
  EXPECT_THROW(EmulatedTiles::configure(too_wide), Error);
  TileConfig too_tall = config(1, 1);
  too_tall.rows[0] = 17;
  EXPECT_THROW(EmulatedTiles::configure(too_tall), Error);

  EmulatedTiles::configure(config(1, 1));
  EXPECT_THROW((EmulatedTiles::store_c<1, 0>(c, 64)), Error);  // tmm2 is not configured
  EXPECT_THROW((EmulatedTiles::dot<0, 1>()), Error);          // nor tmm1 / tmm7

  TileConfig unchained = config(2, 4);
  unchained.rows[6] = 3;  // A has 4 pairs a row, B 3 rows
  EmulatedTiles::configure(unchained);
  EXPECT_THROW((EmulatedTiles::dot<0, 0>()), Error);
  TileConfig rows_differ = config(2, 4);
  rows_differ.rows[0] = 1;  // C 1 row, A 2
  EmulatedTiles::configure(rows_differ);
  EXPECT_THROW((EmulatedTiles::dot<0, 0>()), Error);

  EmulatedTiles::release();
  EXPECT_THROW(EmulatedTiles::load_a<0>(c, 64), Error);  // release unconfigures every tile
}

}  // namespace
}  // namespace wam
