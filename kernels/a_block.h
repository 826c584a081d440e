// Internal to the GEMM kernels: the row blocks of A they work in. rows_per_block() sizes a block so that its
// buffered A stays within about half of L2 beside the weights of a panel pair; RowBlocks splits M into such
// blocks of whole tiles; scratch_buffer() is the per-thread buffer that a block of A is rounded into (the
// bf16-weight kernels) or that accumulators are parked in between k chunks (the AVX-512 fp32 and AVX512_BF16
// kernels).
//
// In an unnamed namespace, as kernels/avx512/epilogue.h: each kernel translation unit keeps its own copy,
// compiled with its own ISA flags, so the linker cannot hand an AVX2 kernel an AVX-512 build of these.
#pragma once

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <vector>

#include "kernels/kernels.h"

namespace wam::kernels {
namespace {

// Rows per row block for A rows of `row_bytes` buffered bytes: 128 (gemm_scratch_bytes' bound) up to 4 KiB a
// row, 64 past it (the bf16-weight kernels past k = 1024 or 2048; the f32 kernel at k > 1024 only up to 64 rows,
// which is one block).
inline int64_t rows_per_block(int64_t row_bytes) { return row_bytes > 4096 ? 64 : 128; }

// M rows in as few blocks of at most mc rows as it takes, each as even as whole tiles of mr rows allow: every
// block but the last holds ceil(M / blocks) rows rounded up to a multiple of mr (mc is one). M = 120 at mc = 64
// runs 64 + 56, eight and seven full 8-row tiles, where an even 60 + 60 needed 16 tiles of 7 or 8 rows: 6% fewer
// tile passes over the weights, for the first frame's 120 tokens in every prologue GEMM. Within a block the
// kernels still split rows evenly over its tiles. Results do not depend on the split (every kernel's output
// element is one chain over k whatever its rows).
struct RowBlocks {
  int64_t m = 0, rows = 0;  // rows of every block but the last (at most mc; the most any block has)
  RowBlocks(int64_t m_, int64_t mc, int64_t mr) : m(m_) {
    const int64_t count = std::max<int64_t>(1, (m + mc - 1) / mc);
    rows = std::min(mc, ((m + count - 1) / count + mr - 1) / mr * mr);
  }
  int64_t size(int64_t m0) const { return std::min(rows, m - m0); }  // rows of the block that starts at m0
};

// The calling thread's buffer of at least `count` elements: the caller's per-thread scratch when it is large
// enough (the engine always passes it: no allocation), else a thread_local buffer that only grows.
template <class T>
T* scratch_buffer(const GemmArgs& g, size_t count) {
  if (g.scratch && g.scratch_bytes >= count * sizeof(T)) return static_cast<T*>(g.scratch);
  thread_local std::vector<T> buffer;
  if (buffer.size() < count) buffer.resize(count);
  return buffer.data();
}

}  // namespace
}  // namespace wam::kernels
