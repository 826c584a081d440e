// The engine's profiler: wall time of policy calls, plan runs ("steps": a denoising step, the prologue, the
// scheduler), plan steps ("ops": one node each) and the work chunks pool workers ran for an op, with the FLOPs
// of every op (node_flops) and so GFLOP/s. Off unless a Profiler is passed (Plan::run's default is none).
//
// Recording never allocates: events go into a buffer preallocated at construction; once it is full further
// events are counted as dropped (summary() says so) and the buffer is never grown. Every name an event holds
// is a pointer read again by summary() and write_chrome_trace(), so it must outlive the last of those calls:
// string literals, the node names owned by a Plan, labels owned by the model. Recording is lock-free and safe
// from any thread; the readers (events(), summary(), write_chrome_trace(), clear()) must not run while
// another thread records.
//
// Each recording thread gets its own track (registered on its first event, named "caller" or "worker N" after
// ThreadPool::worker_index()); the Chrome trace (Trace Event Format, opened by Perfetto and chrome://tracing)
// has one track per thread: calls > steps > ops nested on the caller's, on a worker's the chunks it ran.
#pragma once

#include <atomic>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <filesystem>
#include <memory>
#include <nlohmann/json.hpp>
#include <span>
#include <string_view>

namespace wam {

enum class ProfileKind : uint8_t { call, step, op, chunk };
std::string_view profile_kind_name(ProfileKind kind);  // "call", "step", "op", "chunk"

// One finished scope. Times are nanoseconds since the profiler's epoch (steady_clock).
struct ProfileEvent {
  const char* name = nullptr;    // call: its name; step: its label ("preview", "K4.i2"); op, chunk: the node name
  const char* detail = nullptr;  // op, chunk: the op kind ("Linear"); step: the plan's name; may be null
  const char* plan = nullptr;    // op, chunk: the plan's name
  int64_t begin_ns = 0, end_ns = 0;
  int64_t flops = 0;             // op: node_flops of its node; 0 otherwise
  int32_t chunk = -1;            // chunk: its index in the parallel_for (worker N runs chunk N)
  uint16_t thread = 0;           // the track: index into threads(), set by record()
  ProfileKind kind = ProfileKind::op;
};

class Profiler {
 public:
  using Clock = std::chrono::steady_clock;
  static constexpr size_t kDefaultCapacity = size_t(1) << 18;  // 262,144 events, 14 MB
  static constexpr size_t kMaxThreads = 256;                     // tracks; events of further threads are dropped

  struct Thread {
    int64_t os_tid = 0;       // gettid(), the trace's tid
    int worker = 0;           // ThreadPool::worker_index() of the thread
    char name[24] = {};       // "caller" or "worker N"
  };

  // Preallocates (and touches) `capacity` events; throws wam::Error if capacity is 0.
  explicit Profiler(size_t capacity = kDefaultCapacity);
  Profiler(const Profiler&) = delete;
  Profiler& operator=(const Profiler&) = delete;

  // Nanoseconds since the epoch (construction or the last clear()).
  int64_t now() const noexcept { return std::chrono::duration_cast<std::chrono::nanoseconds>(Clock::now() - epoch_).count(); }

  // Stores `event` (its `thread` is set to the calling thread's track). Lock-free, never allocates; when the
  // buffer is full the event is dropped and counted.
  void record(const ProfileEvent& event) noexcept;

  size_t capacity() const { return capacity_; }
  size_t recorded() const;  // events stored, <= capacity()
  size_t dropped() const;   // events lost to a full buffer or to more than kMaxThreads tracks
  std::span<const ProfileEvent> events() const { return {events_.get(), recorded()}; }  // in order of completion
  std::span<const Thread> threads() const;

  // Forgets every event and track and restarts the epoch; keeps the buffer.
  void clear();

  // Aggregates, times in ms, gflops = flops / time:
  //   "ops":        {kind: {count, total_ms, flops, gflops}}          per op kind
  //   "plan_steps": [{plan, name, op, count, total_ms, mean_us, flops, gflops}], slowest first
  //   "steps":      {label: {count, total_ms, mean_ms, flops, gflops}} flops of the ops nested inside
  //   "calls":      {name: {count, total_ms, mean_ms, min_ms, max_ms, flops, gflops}}
  //   "threads":    [{tid, name, events, chunks, chunk_ms}]
  //   "events", "capacity", "dropped" and, when events were dropped, "warning".
  nlohmann::json summary() const;

  // Chrome Trace Event Format: {"traceEvents": [...]} with one "X" event per scope (ts, dur in microseconds,
  // pid, tid, name, cat = kind, args: flops and gflops for ops, steps and calls) and thread_name metadata.
  // Written to a temporary file beside `path` and renamed over it; throws wam::Error naming `path`.
  void write_chrome_trace(const std::filesystem::path& path) const;

 private:
  uint16_t track() noexcept;  // the calling thread's track, registering it; kNoTrack if the table is full
  static constexpr uint16_t kNoTrack = 0xFFFF;

  size_t capacity_;
  std::unique_ptr<ProfileEvent[]> events_;
  std::unique_ptr<Thread[]> threads_;
  Clock::time_point epoch_;
  uint64_t serial_;  // identifies this profiler (and its clear() generation) to the threads' track caches
  std::atomic<size_t> next_{0};
  std::atomic<size_t> thread_count_{0};
  std::atomic<size_t> dropped_threads_{0};
};

// Records one scope from construction to destruction; does nothing with a null profiler.
//   ProfileScope call(profiler, ProfileKind::call, "run_fixed");
//   { ProfileScope step(profiler, ProfileKind::step, "preview", plan.name().c_str()); plan.run(..., profiler); }
class ProfileScope {
 public:
  ProfileScope(Profiler* profiler, ProfileKind kind, const char* name, const char* detail = nullptr) noexcept
      : profiler_(profiler) {
    if (!profiler_) return;
    event_.kind = kind, event_.name = name, event_.detail = detail;
    event_.begin_ns = profiler_->now();
  }
  ~ProfileScope() {
    if (!profiler_) return;
    event_.end_ns = profiler_->now();
    profiler_->record(event_);
  }
  ProfileScope(const ProfileScope&) = delete;
  ProfileScope& operator=(const ProfileScope&) = delete;

 private:
  Profiler* profiler_;
  ProfileEvent event_;
};

}  // namespace wam
