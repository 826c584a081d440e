#include "engine/thread_pool.h"

#include <algorithm>
#include <chrono>
#include <exception>

#include "base/error.h"

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#endif

namespace wam {

namespace {

// True while this thread runs inside a parallel region of any pool (a worker always, a caller during its call).
// A parallel_for issued from such a thread runs inline, so nested calls never wait on busy workers.
thread_local bool t_in_parallel_region = false;
thread_local int t_worker_index = 0;  // see worker_index()

class RegionGuard {
 public:
  RegionGuard() : previous_(t_in_parallel_region) { t_in_parallel_region = true; }
  ~RegionGuard() { t_in_parallel_region = previous_; }
  RegionGuard(const RegionGuard&) = delete;
  RegionGuard& operator=(const RegionGuard&) = delete;

 private:
  bool previous_;
};

inline void cpu_relax() {
#if defined(__x86_64__) || defined(__i386__)
  _mm_pause();
#elif defined(__aarch64__)
  asm volatile("yield" ::: "memory");
#else
  std::atomic_signal_fence(std::memory_order_seq_cst);
#endif
}

// Bounded spin: polls `done` with pause instructions for at most kSpinTime (checked every kSpinCheck polls) and
// at most kSpinMaxPolls polls, whichever comes first. Returns whether `done` became true; after it the waiter
// blocks. The budget is the gap between two parallel ops (or the skew between two chunks) that a waiter rides
// out awake: a worker that blocks costs the next op a futex wake, tens of microseconds on a VM, and the caller
// then often runs that worker's chunk itself. With 4 us, two-thread GEMMs of 100-300 us (the action tokens')
// ran 3-26% slower than with 50 us (bench/gemm_bench, 3 interleaved rounds, bf16 and fp32, M = 16 and 32);
// 500 us gained nothing more. Bounded, so a spinner never holds a core for longer than that from a thread it waits for.
constexpr auto kSpinTime = std::chrono::microseconds(50);
constexpr int kSpinCheck = 16;
constexpr int kSpinMaxPolls = 1 << 16;

template <class Pred>
bool spin_until(Pred done) {
  const auto start = std::chrono::steady_clock::now();
  for (int poll = 1; poll <= kSpinMaxPolls; ++poll) {
    if (done()) return true;
    cpu_relax();
    if (poll % kSpinCheck == 0 && std::chrono::steady_clock::now() - start >= kSpinTime) break;
  }
  return done();
}

int64_t units_of(int64_t count, int64_t grain) { return count / grain + (count % grain != 0 ? 1 : 0); }

}  // namespace

// One worker's mailbox, on its own cache line(s). `ticket` holds 2 * epoch for a job offered to this worker and
// 2 * epoch + 1 once its chunk has been taken, by the worker (it then runs it) or by the caller (it stole it). The
// worker wakes on any change of `ticket`. `sleeping` tells the caller whether it must lock and notify.
struct alignas(64) ThreadPool::Worker {
  std::atomic<uint64_t> ticket{0};
  std::atomic<bool> sleeping{false};
  std::mutex mutex;
  std::condition_variable cv;
  std::thread thread;
};

ThreadPool::ThreadPool(int threads) : threads_(threads) {
  if (threads < 1) fail("ThreadPool: threads must be >= 1 (got ", threads, ")");
  workers_ = std::make_unique<Worker[]>(static_cast<size_t>(threads));
  try {
    for (int i = 1; i < threads; ++i) {
      workers_[i].thread = std::thread([this, i] { worker_main(i); });
      started_ = i;
    }
  } catch (const std::exception& e) {  // std::system_error from the OS, std::bad_alloc for the thread's state
    const int failed = started_ + 1;       // shutdown() joins the started ones and resets started_
    shutdown();
    fail("ThreadPool: cannot start worker thread ", failed, " of ", threads - 1, ": ", e.what());
  }
}

ThreadPool::~ThreadPool() { shutdown(); }

void ThreadPool::shutdown() noexcept {
  stop_.store(true, std::memory_order_seq_cst);
  for (int i = 1; i <= started_; ++i) {
    Worker& w = workers_[i];
    w.ticket.fetch_add(2, std::memory_order_seq_cst);  // any change of ticket wakes the worker, which sees stop_
    {
      std::lock_guard<std::mutex> lock(w.mutex);
    }
    w.cv.notify_one();
  }
  for (int i = 1; i <= started_; ++i) {
    if (workers_[i].thread.joinable()) workers_[i].thread.join();
  }
  started_ = 0;
}

int ThreadPool::worker_index() { return t_worker_index; }

int ThreadPool::default_threads() {
  const unsigned n = std::thread::hardware_concurrency();
  return n == 0 ? 1 : static_cast<int>(std::min<unsigned>(n, 1u << 16));
}

ThreadPool::Range ThreadPool::chunk_range(int64_t count, int threads, int index) {
  const int64_t q = count / threads;
  const int64_t r = count % threads;
  const auto begin_of = [&](int64_t t) { return t * q + std::min(t, r); };
  return {begin_of(index), begin_of(index + 1)};
}

ThreadPool::Range ThreadPool::aligned_chunk_range(int64_t count, int64_t grain, int threads, int index) {
  const int64_t units = units_of(count, grain);
  const Range u = chunk_range(units, threads, index);
  // unit < units implies unit * grain < count, so the product cannot overflow.
  const auto item_of = [&](int64_t unit) { return unit >= units ? count : unit * grain; };
  return {item_of(u.begin), item_of(u.end)};
}

void ThreadPool::run(int64_t count, int64_t grain, ChunkFn body) {
  if (count < 0) fail("ThreadPool::parallel_for: count must be >= 0 (got ", count, ")");
  if (grain < 1) fail("ThreadPool::parallel_for_aligned: grain must be >= 1 (got ", grain, ")");
  if (count == 0) return;

  const int64_t units = units_of(count, grain);
  const int chunks = static_cast<int>(std::min<int64_t>(threads_, units));  // non-empty chunks: 0..chunks-1
  if (chunks == 1 || t_in_parallel_region) return run_inline(count, grain, chunks, body);
  std::unique_lock<std::mutex> busy(busy_, std::try_to_lock);
  if (!busy.owns_lock()) return run_inline(count, grain, chunks, body);
  RegionGuard region;

  job_count_ = count;
  job_grain_ = grain;
  job_body_ = &body;
  job_error_ = nullptr;
  job_failed_.store(false, std::memory_order_relaxed);
  pending_.store(chunks - 1, std::memory_order_relaxed);
  const uint64_t offer = 2 * ++epoch_;
  // Offer the chunks. The seq_cst store followed by the seq_cst load of `sleeping` pairs with the worker's
  // store of `sleeping` followed by its load of `ticket`: at least one side sees the other, so either the worker
  // does not block or we take its mutex and notify it (no lost wake-up).
  for (int i = 1; i < chunks; ++i) {
    Worker& w = workers_[i];
    w.ticket.store(offer, std::memory_order_seq_cst);
    if (w.sleeping.load(std::memory_order_seq_cst)) {
      {
        std::lock_guard<std::mutex> lock(w.mutex);
      }
      w.cv.notify_one();
    }
  }

  run_chunk(0);
  // A worker that has not taken its chunk yet (asleep, or descheduled on a busy host) would make us wait for
  // the scheduler; take such chunks and run them here. Same boundaries and the same `thread` index, so the
  // result does not depend on who ran them.
  for (int i = 1; i < chunks; ++i) {
    uint64_t expected = offer;
    if (workers_[i].ticket.compare_exchange_strong(expected, offer | 1, std::memory_order_relaxed)) {
      run_chunk(i);
      pending_.fetch_sub(1, std::memory_order_relaxed);
    }
  }
  wait_for_workers();
  job_body_ = nullptr;
  if (job_failed_.load(std::memory_order_relaxed)) {  // ordered by the acquire in wait_for_workers
    std::exception_ptr error = std::move(job_error_);
    job_error_ = nullptr;
    std::rethrow_exception(error);
  }
}

void ThreadPool::run_inline(int64_t count, int64_t grain, int chunks, ChunkFn body) {
  RegionGuard region;
  for (int t = 0; t < chunks; ++t) {
    const Range r = grain == 1 ? chunk_range(count, threads_, t) : aligned_chunk_range(count, grain, threads_, t);
    body(r.begin, r.end, t);
  }
}

void ThreadPool::run_chunk(int index) noexcept {
  const Range r = job_grain_ == 1 ? chunk_range(job_count_, threads_, index)
                                  : aligned_chunk_range(job_count_, job_grain_, threads_, index);
  try {
    (*job_body_)(r.begin, r.end, index);
  } catch (...) {
    if (!job_failed_.exchange(true, std::memory_order_relaxed)) job_error_ = std::current_exception();
  }
}

void ThreadPool::worker_main(int index) {
  t_in_parallel_region = true;
  t_worker_index = index;
  Worker& w = workers_[index];
  uint64_t seen = 0;
  for (;;) {
    const auto has_ticket = [&] { return w.ticket.load(std::memory_order_acquire) != seen; };
    if (!spin_until(has_ticket)) {
      w.sleeping.store(true, std::memory_order_seq_cst);
      if (w.ticket.load(std::memory_order_seq_cst) == seen) {
        std::unique_lock<std::mutex> lock(w.mutex);
        w.cv.wait(lock, has_ticket);
      }
      w.sleeping.store(false, std::memory_order_relaxed);
    }
    uint64_t ticket = w.ticket.load(std::memory_order_acquire);
    if (stop_.load(std::memory_order_seq_cst)) return;
    if (ticket & 1) {  // the caller took this chunk already
      seen = ticket;
      continue;
    }
    // Take the chunk; the acquire pairs with the caller's store of the offer, publishing the job fields.
    // If the ticket moved on meantime (the caller stole the chunk, and may since have offered the next job or
    // shut down), look at it afresh: `seen` stays behind it, so the next pass does not wait. Marking the new
    // value seen here would skip that offer, or sleep through the shutdown.
    if (!w.ticket.compare_exchange_strong(ticket, ticket | 1, std::memory_order_acquire)) continue;
    seen = ticket | 1;
    run_chunk(index);
    finish_chunk();
  }
}

void ThreadPool::finish_chunk() noexcept {
  // The release half publishes this chunk's writes (and job_error_) to the caller; after the decrement the
  // worker touches no job field, only pool members that outlive the job.
  if (pending_.fetch_sub(1, std::memory_order_seq_cst) == 1 && caller_sleeping_.load(std::memory_order_seq_cst)) {
    std::lock_guard<std::mutex> lock(done_mutex_);
    done_cv_.notify_one();
  }
}

void ThreadPool::wait_for_workers() noexcept {
  const auto done = [&] { return pending_.load(std::memory_order_acquire) == 0; };
  if (spin_until(done)) return;
  caller_sleeping_.store(true, std::memory_order_seq_cst);
  if (pending_.load(std::memory_order_seq_cst) != 0) {
    std::unique_lock<std::mutex> lock(done_mutex_);
    done_cv_.wait(lock, done);
  }
  caller_sleeping_.store(false, std::memory_order_relaxed);
}

}  // namespace wam
