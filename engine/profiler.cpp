#include "engine/profiler.h"

#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <cstdio>
#include <map>
#include <new>
#include <sstream>
#include <string>
#include <utility>
#include <vector>

#include "base/atomic_file.h"
#include "base/error.h"
#include "engine/thread_pool.h"

namespace wam {

namespace {

std::atomic<uint64_t> g_serial{0};  // one per profiler and clear(), so a thread's cached track is never stale

struct TrackCache {
  uint64_t serial = 0;
  uint16_t track = 0;
};
thread_local TrackCache t_track;

// "worker 12" without snprintf (recording must not allocate, and printf-family calls may).
void name_thread(char (&out)[24], int worker) {
  const char* base = worker == 0 ? "caller" : "worker ";
  size_t n = 0;
  while (base[n]) out[n] = base[n], ++n;
  out[n] = '\0';
  if (worker == 0) return;
  char digits[12];
  int d = 0;
  for (unsigned v = unsigned(worker); v; v /= 10) digits[d++] = char('0' + v % 10);
  while (d > 0 && n + 1 < sizeof out) out[n++] = digits[--d];
  out[n] = '\0';
}

double gflops(int64_t flops, double ms) { return ms > 0 ? double(flops) / (ms * 1e6) : 0.0; }
double ms_of(const ProfileEvent& e) { return double(e.end_ns - e.begin_ns) / 1e6; }
const char* or_unnamed(const char* s) { return s ? s : "(unnamed)"; }

// FLOPs of each event with those of the ops nested in it (same track, inside its time span): an op's own,
// a step's or call's the sum of its ops'. Nesting is recovered per track by sorting on (begin, longest first).
std::vector<int64_t> nested_flops(std::span<const ProfileEvent> events) {
  std::vector<int64_t> total(events.size(), 0);
  std::vector<size_t> order(events.size());
  for (size_t i = 0; i < order.size(); ++i) order[i] = i;
  std::sort(order.begin(), order.end(), [&](size_t a, size_t b) {
    const ProfileEvent &x = events[a], &y = events[b];
    if (x.thread != y.thread) return x.thread < y.thread;
    if (x.begin_ns != y.begin_ns) return x.begin_ns < y.begin_ns;
    if (x.end_ns != y.end_ns) return x.end_ns > y.end_ns;
    return x.kind < y.kind;  // call > step > op > chunk when the clock cannot tell them apart
  });
  std::vector<size_t> open;
  for (size_t k = 0; k < order.size(); ++k) {
    const ProfileEvent& e = events[order[k]];
    if (k > 0 && events[order[k - 1]].thread != e.thread) open.clear();
    while (!open.empty() && events[open.back()].end_ns < e.end_ns) open.pop_back();
    if (e.kind == ProfileKind::op) {
      total[order[k]] += e.flops;
      for (size_t parent : open)
        if (events[parent].kind == ProfileKind::step || events[parent].kind == ProfileKind::call) total[parent] += e.flops;
    }
    open.push_back(order[k]);
  }
  return total;
}

struct Totals {
  int64_t count = 0, flops = 0;
  double ms = 0, min_ms = 0, max_ms = 0;
  void add(double event_ms, int64_t event_flops) {
    min_ms = count == 0 ? event_ms : std::min(min_ms, event_ms);
    max_ms = count == 0 ? event_ms : std::max(max_ms, event_ms);
    ++count, ms += event_ms, flops += event_flops;
  }
};

// Microseconds with nanosecond digits, as the Trace Event Format wants them ("12.345").
void put_us(std::ostream& out, int64_t ns) {
  char text[32];
  std::snprintf(text, sizeof text, "%lld.%03lld", static_cast<long long>(ns / 1000), static_cast<long long>(ns % 1000));
  out << text;
}

std::string json_string(const char* s) {
  return nlohmann::json(std::string(or_unnamed(s))).dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);
}

}  // namespace

std::string_view profile_kind_name(ProfileKind kind) {
  switch (kind) {
    case ProfileKind::call: return "call";
    case ProfileKind::step: return "step";
    case ProfileKind::op: return "op";
    case ProfileKind::chunk: return "chunk";
  }
  return "?";
}

Profiler::Profiler(size_t capacity) : capacity_(capacity) {
  if (capacity == 0) fail("profiler: the event capacity must be positive");
  try {
    events_ = std::make_unique<ProfileEvent[]>(capacity);  // value-initialized: the pages are touched now
    threads_ = std::make_unique<Thread[]>(kMaxThreads);
  } catch (const std::bad_alloc&) {
    fail("profiler: cannot allocate ", capacity, " events (", capacity * sizeof(ProfileEvent), " bytes)");
  }
  clear();
}

void Profiler::clear() {
  next_.store(0, std::memory_order_relaxed);
  thread_count_.store(0, std::memory_order_relaxed);
  dropped_threads_.store(0, std::memory_order_relaxed);
  serial_ = g_serial.fetch_add(1, std::memory_order_relaxed) + 1;
  epoch_ = Clock::now();
}

uint16_t Profiler::track() noexcept {
  if (t_track.serial == serial_) return t_track.track;
  const size_t index = thread_count_.fetch_add(1, std::memory_order_relaxed);
  uint16_t id = kNoTrack;
  if (index < kMaxThreads) {
    Thread& t = threads_[index];
    t.os_tid = static_cast<int64_t>(::syscall(SYS_gettid));
    t.worker = ThreadPool::worker_index();
    name_thread(t.name, t.worker);
    id = static_cast<uint16_t>(index);
  }
  t_track = {serial_, id};
  return id;
}

void Profiler::record(const ProfileEvent& event) noexcept {
  const uint16_t thread = track();
  if (thread == kNoTrack) {
    dropped_threads_.fetch_add(1, std::memory_order_relaxed);
    return;
  }
  const size_t i = next_.fetch_add(1, std::memory_order_relaxed);
  if (i >= capacity_) return;  // dropped: next_ keeps counting past the capacity
  events_[i] = event;
  events_[i].thread = thread;
}

size_t Profiler::recorded() const { return std::min(next_.load(std::memory_order_relaxed), capacity_); }

size_t Profiler::dropped() const {
  const size_t next = next_.load(std::memory_order_relaxed);
  return (next > capacity_ ? next - capacity_ : 0) + dropped_threads_.load(std::memory_order_relaxed);
}

std::span<const Profiler::Thread> Profiler::threads() const {
  return {threads_.get(), std::min(thread_count_.load(std::memory_order_relaxed), kMaxThreads)};
}

nlohmann::json Profiler::summary() const {
  const std::span<const ProfileEvent> all = events();
  const std::vector<int64_t> flops = nested_flops(all);
  std::map<std::string, Totals> ops, steps, calls;
  std::map<std::pair<std::string, std::string>, std::pair<std::string, Totals>> plan_steps;  // (plan, node) -> (op, totals)
  std::vector<Totals> chunks(threads().size());
  std::vector<int64_t> per_thread(threads().size(), 0);
  for (size_t i = 0; i < all.size(); ++i) {
    const ProfileEvent& e = all[i];
    const double ms = ms_of(e);
    ++per_thread[e.thread];
    switch (e.kind) {
      case ProfileKind::call: calls[or_unnamed(e.name)].add(ms, flops[i]); break;
      case ProfileKind::step: steps[or_unnamed(e.name)].add(ms, flops[i]); break;
      case ProfileKind::op: {
        ops[or_unnamed(e.detail)].add(ms, e.flops);
        auto& [op, totals] = plan_steps[{or_unnamed(e.plan), or_unnamed(e.name)}];
        op = or_unnamed(e.detail);
        totals.add(ms, e.flops);
        break;
      }
      case ProfileKind::chunk: chunks[e.thread].add(ms, 0); break;
    }
  }

  nlohmann::json out;
  out["events"] = all.size();
  out["capacity"] = capacity_;
  out["dropped"] = dropped();
  if (dropped() > 0)
    out["warning"] = cat("dropped ", dropped(), " events: the buffer of ", capacity_, " events was full",
                         dropped_threads_.load() ? cat(" or more than ", kMaxThreads, " threads recorded") : std::string(),
                         "; the totals cover the recorded events only (construct the Profiler with a larger capacity)");
  nlohmann::json& o = out["ops"] = nlohmann::json::object();
  for (const auto& [kind, t] : ops) o[kind] = {{"count", t.count}, {"total_ms", t.ms}, {"flops", t.flops}, {"gflops", gflops(t.flops, t.ms)}};

  std::vector<std::pair<const std::pair<std::string, std::string>*, const std::pair<std::string, Totals>*>> ranked;
  for (const auto& entry : plan_steps) ranked.emplace_back(&entry.first, &entry.second);
  std::stable_sort(ranked.begin(), ranked.end(), [](const auto& a, const auto& b) { return a.second->second.ms > b.second->second.ms; });
  nlohmann::json& ps = out["plan_steps"] = nlohmann::json::array();
  for (const auto& [key, value] : ranked) {
    const Totals& t = value->second;
    ps.push_back({{"plan", key->first}, {"name", key->second}, {"op", value->first}, {"count", t.count}, {"total_ms", t.ms},
                  {"mean_us", t.ms * 1e3 / double(t.count)}, {"flops", t.flops}, {"gflops", gflops(t.flops, t.ms)}});
  }

  nlohmann::json& s = out["steps"] = nlohmann::json::object();
  for (const auto& [label, t] : steps)
    s[label] = {{"count", t.count}, {"total_ms", t.ms}, {"mean_ms", t.ms / double(t.count)}, {"flops", t.flops}, {"gflops", gflops(t.flops, t.ms)}};
  nlohmann::json& c = out["calls"] = nlohmann::json::object();
  for (const auto& [name, t] : calls)
    c[name] = {{"count", t.count}, {"total_ms", t.ms}, {"mean_ms", t.ms / double(t.count)}, {"min_ms", t.min_ms},
               {"max_ms", t.max_ms}, {"flops", t.flops}, {"gflops", gflops(t.flops, t.ms)}};
  nlohmann::json& th = out["threads"] = nlohmann::json::array();
  for (size_t i = 0; i < threads().size(); ++i)
    th.push_back({{"tid", threads()[i].os_tid}, {"name", threads()[i].name}, {"events", per_thread[i]},
                  {"chunks", chunks[i].count}, {"chunk_ms", chunks[i].ms}});
  return out;
}

void Profiler::write_chrome_trace(const std::filesystem::path& path) const {
  const std::span<const ProfileEvent> all = events();
  const std::vector<int64_t> flops = nested_flops(all);
  const long pid = static_cast<long>(::getpid());
  write_file_atomically(path, [&](AtomicFileSink& sink) {
    // Formatted in pieces of about 1 MB: a full trace can be hundreds of MB.
    std::ostringstream out;
    auto flush = [&](size_t above) {
      if (size_t(out.tellp()) <= above) return;
      sink.write(out.str());
      out.str("");
    };
    out << "{\"displayTimeUnit\":\"ms\",\"otherData\":{\"recorded_events\":" << all.size() << ",\"dropped_events\":" << dropped()
        << ",\"capacity\":" << capacity_ << "},\"traceEvents\":[\n";
    out << "{\"name\":\"process_name\",\"ph\":\"M\",\"pid\":" << pid << ",\"tid\":0,\"args\":{\"name\":\"wam\"}}";
    for (size_t i = 0; i < threads().size(); ++i) {
      const Thread& t = threads()[i];
      out << ",\n{\"name\":\"thread_name\",\"ph\":\"M\",\"pid\":" << pid << ",\"tid\":" << t.os_tid << ",\"args\":{\"name\":"
          << json_string(t.name) << "}}";
      out << ",\n{\"name\":\"thread_sort_index\",\"ph\":\"M\",\"pid\":" << pid << ",\"tid\":" << t.os_tid
          << ",\"args\":{\"sort_index\":" << i << "}}";
    }
    for (size_t i = 0; i < all.size(); ++i) {
      const ProfileEvent& e = all[i];
      out << ",\n{\"ph\":\"X\",\"name\":" << json_string(e.name) << ",\"cat\":\"" << profile_kind_name(e.kind) << "\",\"pid\":" << pid
          << ",\"tid\":" << threads()[e.thread].os_tid << ",\"ts\":";
      put_us(out, e.begin_ns);
      out << ",\"dur\":";
      put_us(out, e.end_ns - e.begin_ns);
      out << ",\"args\":{";
      if (e.kind == ProfileKind::chunk) {
        out << "\"chunk\":" << e.chunk;
      } else {
        char rate[32];
        std::snprintf(rate, sizeof rate, "%.3f", gflops(flops[i], ms_of(e)));
        out << "\"flops\":" << flops[i] << ",\"gflops\":" << rate;
      }
      if (e.detail) out << (e.kind == ProfileKind::step ? ",\"plan\":" : ",\"op\":") << json_string(e.detail);
      if (e.plan) out << ",\"plan\":" << json_string(e.plan);
      out << "}}";
      flush(1 << 20);
    }
    out << "\n]}\n";
    flush(0);
  });
}

}  // namespace wam
