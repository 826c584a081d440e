// Counts heap allocations by replacing the global operator new / delete (every form). Include it in exactly one
// source file of a test binary: the replacement is program-wide. Sanitizer runtimes bring their own allocator,
// so under them nothing is replaced, WAM_SANITIZER_BUILD is defined, and allocation tests skip saying why.
#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <new>

#if defined(__has_feature)
#if __has_feature(thread_sanitizer) || __has_feature(address_sanitizer)
#define WAM_SANITIZER_BUILD 1
#endif
#endif
#if defined(__SANITIZE_THREAD__) || defined(__SANITIZE_ADDRESS__)
#define WAM_SANITIZER_BUILD 1
#endif

namespace wam::testing {
inline std::atomic<int64_t> allocation_counter{0};
// Calls of any operator new so far in this process.
inline int64_t allocation_count() { return allocation_counter.load(); }
// Set by a test: the call of operator new whose count reaches this value fails (a throwing form throws
// std::bad_alloc, a nothrow form returns nullptr); -1, the default, never. Not under a sanitizer.
inline std::atomic<int64_t> fail_allocation_at{-1};
}  // namespace wam::testing

#ifndef WAM_SANITIZER_BUILD
namespace wam::testing::detail {
// Counts the call; false if it is the one a test asked to fail.
inline bool count_allocation() {
  return allocation_counter.fetch_add(1, std::memory_order_relaxed) + 1 != fail_allocation_at.load(std::memory_order_relaxed);
}
inline void* counted_alloc(std::size_t size) {
  if (!count_allocation()) return nullptr;
  return std::malloc(size == 0 ? 1 : size);
}
inline void* counted_aligned_alloc(std::size_t size, std::align_val_t align) {
  if (!count_allocation()) return nullptr;
  void* p = nullptr;
  if (posix_memalign(&p, std::max(static_cast<std::size_t>(align), sizeof(void*)), size == 0 ? 1 : size) != 0) return nullptr;
  return p;
}
// Out of line, so that GCC does not pair an inlined `new` with free() (-Wmismatched-new-delete).
[[gnu::noinline]] inline void counted_free(void* p) noexcept { std::free(p); }
}  // namespace wam::testing::detail

void* operator new(std::size_t size) {
  if (void* p = wam::testing::detail::counted_alloc(size)) return p;
  throw std::bad_alloc();
}
void* operator new[](std::size_t size) {
  if (void* p = wam::testing::detail::counted_alloc(size)) return p;
  throw std::bad_alloc();
}
void* operator new(std::size_t size, const std::nothrow_t&) noexcept { return wam::testing::detail::counted_alloc(size); }
void* operator new[](std::size_t size, const std::nothrow_t&) noexcept { return wam::testing::detail::counted_alloc(size); }
void* operator new(std::size_t size, std::align_val_t align) {
  if (void* p = wam::testing::detail::counted_aligned_alloc(size, align)) return p;
  throw std::bad_alloc();
}
void* operator new[](std::size_t size, std::align_val_t align) {
  if (void* p = wam::testing::detail::counted_aligned_alloc(size, align)) return p;
  throw std::bad_alloc();
}
void* operator new(std::size_t size, std::align_val_t align, const std::nothrow_t&) noexcept {
  return wam::testing::detail::counted_aligned_alloc(size, align);
}
void* operator new[](std::size_t size, std::align_val_t align, const std::nothrow_t&) noexcept {
  return wam::testing::detail::counted_aligned_alloc(size, align);
}
void operator delete(void* p) noexcept { wam::testing::detail::counted_free(p); }
void operator delete[](void* p) noexcept { wam::testing::detail::counted_free(p); }
void operator delete(void* p, std::size_t) noexcept { wam::testing::detail::counted_free(p); }
void operator delete[](void* p, std::size_t) noexcept { wam::testing::detail::counted_free(p); }
void operator delete(void* p, const std::nothrow_t&) noexcept { wam::testing::detail::counted_free(p); }
void operator delete[](void* p, const std::nothrow_t&) noexcept { wam::testing::detail::counted_free(p); }
void operator delete(void* p, std::align_val_t) noexcept { wam::testing::detail::counted_free(p); }
void operator delete[](void* p, std::align_val_t) noexcept { wam::testing::detail::counted_free(p); }
void operator delete(void* p, std::size_t, std::align_val_t) noexcept { wam::testing::detail::counted_free(p); }
void operator delete[](void* p, std::size_t, std::align_val_t) noexcept { wam::testing::detail::counted_free(p); }
void operator delete(void* p, std::align_val_t, const std::nothrow_t&) noexcept { wam::testing::detail::counted_free(p); }
void operator delete[](void* p, std::align_val_t, const std::nothrow_t&) noexcept { wam::testing::detail::counted_free(p); }
#endif  // WAM_SANITIZER_BUILD
