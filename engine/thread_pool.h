// The engine's one thread pool: static, deterministic fork-join over an index range.
//
// parallel_for(count, body) splits [0, count) into threads() contiguous chunks whose boundaries depend only on
// `count` and threads() (never on timing), so a caller that reduces per-chunk partials in chunk order gets
// bitwise-reproducible results. Chunk t of T threads over n items (see chunk_range):
//     q = n / T, r = n % T,   begin(t) = t * q + min(t, r),   end(t) = begin(t + 1)
// i.e. the first r chunks get one extra item. parallel_for_aligned(count, grain, body) applies the same formula to
// u = ceil(n / grain) units of `grain` items and maps unit boundaries back to items, clamped to n: every boundary
// is a multiple of `grain` except the final end == count (see aligned_chunk_range).
//
// body(begin, end, thread) is called once per NON-EMPTY chunk; `thread` is the chunk index in [0, threads()).
// Non-empty chunks always form a prefix 0..k-1 (k = min(T, n) or min(T, u)). Chunk 0 runs on the calling thread,
// chunk t on worker t — unless worker t has not taken it by the time the caller is done with chunk 0 (asleep,
// or descheduled on a busy host), in which case the caller runs it itself. So `thread` identifies the chunk
// of this call, not an OS thread: per-`thread` partials of one call are safe, but a nested call's indices
// restart at 0, so a nested body must not share per-`thread` scratch with the enclosing body.
//
// The call runs serially inline on the calling thread, chunks 0..k-1 in order with the same boundaries and the
// same `thread` values (so the results are the same bits), when: threads() == 1; only one chunk is non-empty;
// the caller is already inside a parallel_for body of any pool (nested call — never deadlocks); or another
// thread is currently running a parallel_for on this pool.
//
// Exceptions thrown by a body are captured; after every chunk has finished, the first one captured is rethrown
// in the caller (inline: the first throw propagates at once and later chunks do not run). The pool stays usable.
//
// Waiting: workers and the caller spin for a bounded 50 microseconds (pause instructions, also capped by an
// iteration count) and then block on a per-thread mutex/condition variable; idle workers sleep. parallel_for does
// not allocate after construction: the body is passed as a non-owning callable reference (ChunkFn).
#pragma once

#include <atomic>
#include <condition_variable>
#include <concepts>
#include <cstdint>
#include <exception>
#include <memory>
#include <mutex>
#include <thread>
#include <type_traits>
#include <utility>

namespace wam {

class ThreadPool {
 public:
  struct Range {
    int64_t begin = 0;
    int64_t end = 0;
    friend bool operator==(const Range&, const Range&) = default;
  };

  // Non-owning reference to a callable void(int64_t begin, int64_t end, int thread); no allocation. The callable
  // must outlive the parallel_for call (it always does when passed directly as the argument).
  class ChunkFn {
   public:
    template <class F>
      requires(!std::same_as<std::remove_cvref_t<F>, ChunkFn> && std::invocable<F&, int64_t, int64_t, int>)
    ChunkFn(F& f) noexcept  // NOLINT(google-explicit-constructor): implicit by design
        : object_(const_cast<void*>(static_cast<const void*>(std::addressof(f)))),
          call_([](void* object, int64_t begin, int64_t end, int thread) {
            (*static_cast<F*>(object))(begin, end, thread);
          }) {}
    void operator()(int64_t begin, int64_t end, int thread) const { call_(object_, begin, end, thread); }

   private:
    void* object_;
    void (*call_)(void*, int64_t, int64_t, int);
  };

  // `threads` counts the calling thread: threads - 1 workers are started. Throws wam::Error if threads < 1 or
  // the workers cannot be started.
  explicit ThreadPool(int threads);
  ~ThreadPool();  // wakes and joins the workers; must not run concurrently with a parallel_for on this pool
  ThreadPool(const ThreadPool&) = delete;
  ThreadPool& operator=(const ThreadPool&) = delete;

  int threads() const { return threads_; }

  // std::thread::hardware_concurrency(), at least 1.
  static int default_threads();

  // On a pool's worker thread its index (1..threads()-1, the chunk it is offered), on any other thread 0.
  // The profiler names its per-thread tracks with it.
  static int worker_index();

  // The chunk boundaries documented above. count >= 0, grain >= 1, threads >= 1, 0 <= index < threads.
  static Range chunk_range(int64_t count, int threads, int index);
  static Range aligned_chunk_range(int64_t count, int64_t grain, int threads, int index);

  // Runs body over [0, count) as documented above; returns when every chunk is done. Throws wam::Error if
  // count < 0 (or grain < 1).
  template <class F>
  void parallel_for(int64_t count, F&& body) {
    parallel_for_aligned(count, 1, std::forward<F>(body));
  }
  template <class F>
  void parallel_for_aligned(int64_t count, int64_t grain, F&& body) {
    if constexpr (std::is_function_v<std::remove_reference_t<F>>) {  // a plain function: refer to its pointer
      auto* function = &body;
      run(count, grain, ChunkFn(function));
    } else {
      run(count, grain, ChunkFn(body));
    }
  }

 private:
  struct Worker;

  void run(int64_t count, int64_t grain, ChunkFn body);
  void run_inline(int64_t count, int64_t grain, int chunks, ChunkFn body);
  void run_chunk(int index) noexcept;  // runs chunk `index` of the current job, capturing its exception
  void worker_main(int index);
  void finish_chunk() noexcept;        // a worker's chunk is done
  void wait_for_workers() noexcept;    // the caller waits until pending_ reaches 0
  void shutdown() noexcept;

  const int threads_;
  std::unique_ptr<Worker[]> workers_;  // index 0 unused (chunk 0 is the caller's)
  int started_ = 0;                    // workers whose std::thread was started

  std::mutex busy_;  // held by the thread running a parallel job on this pool

  // The current job: written by the caller before it hands out tickets, read by the participating workers
  // after they see their ticket, never written again before every participant has decremented pending_.
  int64_t job_count_ = 0;
  int64_t job_grain_ = 1;
  ChunkFn* job_body_ = nullptr;
  std::exception_ptr job_error_;
  std::atomic<bool> job_failed_{false};
  uint64_t epoch_ = 0;  // only touched by the caller holding busy_

  alignas(64) std::atomic<int> pending_{0};  // participating workers not yet done
  std::atomic<bool> caller_sleeping_{false};
  std::mutex done_mutex_;
  std::condition_variable done_cv_;

  std::atomic<bool> stop_{false};
};

}  // namespace wam
