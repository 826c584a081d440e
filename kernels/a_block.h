// Internal to the GEMM kernels: the row blocks of A they work in. rows_per_block() sizes a block so that its
// buffered A stays within about half of L2 beside the weights of a panel pair; scratch_buffer() is the per-thread
// buffer that a block of A is rounded into (the bf16-weight kernels) or that accumulators are parked in between
// k chunks (the AVX-512 fp32 kernel).
//
// In an unnamed namespace, as kernels/avx512/epilogue.h: each kernel translation unit keeps its own copy,
// compiled with its own ISA flags, so the linker cannot hand an AVX2 kernel an AVX-512 build of these.
#pragma once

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
