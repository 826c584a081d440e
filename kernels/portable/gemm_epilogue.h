// Internal to kernels/portable/: the end of a portable GEMM tile. Both GEMMs accumulate a tile of rows x 16
// columns in fp32 (k in increasing order from zero, so a column's result does not depend on the range it was
// computed in) and hand it here to add the bias, apply the epilogue of kernels.h and store the valid columns.
#pragma once

#include <algorithm>
#include <cstdint>

#include "kernels/portable/portable.h"

namespace wam::kernels::portable {

// acc[r][j] is column col + j of row row + r; only columns below args.n_end are stored. Epilogue::none stores
// A . W^T alone (its bias, if any, is not added: kernels.h lists the bias only from Epilogue::bias on).
template <int Rows>
inline void store_tile(const GemmArgs& args, const float (&acc)[Rows][kPanel], int64_t row, int64_t col) {
  const int64_t cols = std::min<int64_t>(kPanel, args.n_end - col);
  const float* bias = args.epilogue == Epilogue::none ? nullptr : args.bias;
  for (int r = 0; r < Rows; ++r) {
    float* c = args.c + (row + r) * args.ldc + col;
    for (int64_t j = 0; j < cols; ++j) {
      const float v = bias ? acc[r][j] + bias[col + j] : acc[r][j];
      switch (args.epilogue) {
        case Epilogue::none:
        case Epilogue::bias: c[j] = v; break;
        case Epilogue::gelu_tanh: c[j] = gelu_tanh_scalar(v); break;
        case Epilogue::silu: c[j] = silu_scalar(v); break;
        case Epilogue::gated_residual:
          c[j] = args.residual[(row + r) * args.ldc + col + j] + args.gate[col + j] * v;
          break;
        case Epilogue::residual: c[j] = args.residual[(row + r) * args.ldc + col + j] + v; break;
      }
    }
  }
}

// Runs tile<Rows>(args, row, panel, acc) over every panel of [n_begin, n_end) and every row, 4 rows at a time
// then the 1-3 left over; panels outermost, so one panel's weights stay in cache while all rows pass over it.
template <template <int> class Tile>
inline void gemm_panels(const GemmArgs& args) {
  for (int64_t col = args.n_begin; col < args.n_end; col += kPanel) {
    const int64_t panel = col / kPanel;
    int64_t row = 0;
    for (; row + 4 <= args.m; row += 4) {
      float acc[4][kPanel];
      Tile<4>::run(args, row, panel, acc);
      store_tile<4>(args, acc, row, col);
    }
    switch (args.m - row) {
      case 3: {
        float acc[3][kPanel];
        Tile<3>::run(args, row, panel, acc);
        store_tile<3>(args, acc, row, col);
        break;
      }
      case 2: {
        float acc[2][kPanel];
        Tile<2>::run(args, row, panel, acc);
        store_tile<2>(args, acc, row, col);
        break;
      }
      case 1: {
        float acc[1][kPanel];
        Tile<1>::run(args, row, panel, acc);
        store_tile<1>(args, acc, row, col);
        break;
      }
      default: break;
    }
  }
}

}  // namespace wam::kernels::portable
