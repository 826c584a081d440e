#include "graph/passes/memory_plan.h"

#include <algorithm>
#include <cstdio>
#include <functional>
#include <limits>
#include <numeric>
#include <optional>
#include <sstream>
#include <utility>

#include "base/error.h"

namespace wam {
namespace {

constexpr const char* kWho = "memory plan: ";

size_t align_up(size_t bytes) {
  constexpr size_t a = MemoryPlanner::kAlignment;
  if (bytes > std::numeric_limits<size_t>::max() - (a - 1)) fail(kWho, "buffer of ", bytes, " bytes is too large");
  return (bytes + a - 1) / a * a;
}

std::string human_bytes(size_t bytes) {
  const char* units[] = {"B", "KiB", "MiB", "GiB", "TiB"};
  double value = static_cast<double>(bytes);
  int unit = 0;
  while (value >= 1024 && unit < 4) {
    value /= 1024;
    ++unit;
  }
  char text[32];
  std::snprintf(text, sizeof text, unit == 0 ? "%.0f %s" : "%.2f %s", value, units[unit]);
  return text;
}

std::string describe(size_t id, size_t offset, size_t bytes, int first_use, int last_use) {
  return cat("buffer ", id, " (steps ", first_use, "..", last_use, ", bytes [", offset, ", ", offset + bytes, "))");
}

}  // namespace

MemoryPlanner::~MemoryPlanner() = default;

size_t MemoryPlanner::add_buffer(size_t bytes, int first_use, int last_use) {
  const size_t id = buffers_.size();
  if (first_use < 0) fail(kWho, "buffer ", id, ": first_use ", first_use, " is negative");
  if (last_use < first_use)
    fail(kWho, "buffer ", id, ": last_use ", last_use, " is before first_use ", first_use);
  Buffer b;
  b.bytes = align_up(bytes);
  b.first_use = first_use;
  b.last_use = last_use;
  buffers_.push_back(b);
  planned_ = false;
  return id;
}

const MemoryPlanner::Buffer& MemoryPlanner::buffer(size_t id, const char* what) const {
  if (id >= buffers_.size())
    fail(kWho, what, ": unknown buffer id ", id, " (", buffers_.size(), " buffers added)");
  return buffers_[id];
}

void MemoryPlanner::allow_in_place(size_t buffer_id, size_t input_id) {
  const std::string what = cat("allow_in_place(", buffer_id, ", ", input_id, ")");
  const Buffer& out = buffer(buffer_id, what.c_str());
  const Buffer& in = buffer(input_id, what.c_str());
  if (buffer_id == input_id) fail(kWho, what, ": a buffer cannot be written over itself");
  if (in.last_use != out.first_use)
    fail(kWho, what, ": input ", input_id, " is last used at step ", in.last_use, " but buffer ", buffer_id,
         " is first used at step ", out.first_use, "; in place needs the two to hand off at one step");
  if (out.in_place_input == input_id) return;  // the same pair again
  if (out.in_place_input)
    fail(kWho, what, ": buffer ", buffer_id, " is already written over buffer ", *out.in_place_input);
  if (in.in_place_output)
    fail(kWho, what, ": input ", input_id, " is already overwritten by buffer ", *in.in_place_output);
  // Only possible when every buffer involved is live at the handoff step alone; reject rather than loop.
  for (std::optional<size_t> up = input_id; up; up = buffers_[*up].in_place_input)
    if (*up == buffer_id) fail(kWho, what, ": the in-place pairs would form a cycle");
  buffers_[buffer_id].in_place_input = input_id;
  buffers_[input_id].in_place_output = buffer_id;
  planned_ = false;
}

std::vector<MemoryPlanner::Chain> MemoryPlanner::chains() const {
  std::vector<Chain> result;
  for (size_t head = 0; head < buffers_.size(); ++head) {
    if (buffers_[head].in_place_input) continue;
    Chain chain;
    chain.first_use = buffers_[head].first_use;
    chain.last_use = buffers_[head].last_use;
    chain.lowest_id = head;
    for (std::optional<size_t> id = head; id; id = buffers_[*id].in_place_output) {
      const Buffer& b = buffers_[*id];
      chain.members.push_back(*id);
      chain.bytes = std::max(chain.bytes, b.bytes);
      chain.first_use = std::min(chain.first_use, b.first_use);
      chain.last_use = std::max(chain.last_use, b.last_use);
      chain.lowest_id = std::min(chain.lowest_id, *id);
    }
    result.push_back(std::move(chain));
  }
  return result;
}

void MemoryPlanner::plan() {
  std::vector<size_t> offsets = place();
  if (offsets.size() != buffers_.size())
    fail(kWho, "the planner returned ", offsets.size(), " offsets for ", buffers_.size(), " buffers");
  arena_bytes_ = 0;
  for (size_t i = 0; i < buffers_.size(); ++i)
    if (buffers_[i].bytes > 0) arena_bytes_ = std::max(arena_bytes_, offsets[i] + buffers_[i].bytes);
  offsets_ = std::move(offsets);
  planned_ = true;
}

size_t MemoryPlanner::offset(size_t buffer_id) const {
  buffer(buffer_id, "offset()");
  if (!planned_) fail(kWho, "offset(", buffer_id, "): plan() has not run since the last change");
  return offsets_[buffer_id];
}

size_t MemoryPlanner::arena_bytes() const {
  if (!planned_) fail(kWho, "arena_bytes(): plan() has not run since the last change");
  return arena_bytes_;
}

size_t MemoryPlanner::naive_bytes() const {
  size_t total = 0;
  for (const Buffer& b : buffers_) total += b.bytes;
  return total;
}

size_t MemoryPlanner::lower_bound_bytes() const {
  // Live bytes only rise at some buffer's first use, so the peak is at one of those steps ("points").
  std::vector<int> points;
  for (const Buffer& b : buffers_) points.push_back(b.first_use);
  std::sort(points.begin(), points.end());
  points.erase(std::unique(points.begin(), points.end()), points.end());
  const auto first_point = [&](const Buffer& b) {
    return static_cast<size_t>(std::lower_bound(points.begin(), points.end(), b.first_use) - points.begin());
  };
  const auto last_point = [&](const Buffer& b) {  // >= first_point(b): b.first_use is itself a point
    return static_cast<size_t>(std::upper_bound(points.begin(), points.end(), b.last_use) - points.begin()) - 1;
  };

  // Sum of the sizes live at each point, from +size at its first point and -size after its last.
  std::vector<size_t> starts(points.size() + 1, 0), ends(points.size() + 1, 0), shared(points.size(), 0);
  for (const Buffer& b : buffers_) {
    starts[first_point(b)] += b.bytes;
    ends[last_point(b) + 1] += b.bytes;
  }
  // Members of one chain live at one point (its handoff) count as their largest, not their sum.
  for (const Chain& chain : chains()) {
    if (chain.members.size() < 2) continue;
    std::vector<size_t> done;
    for (size_t k = 1; k < chain.members.size(); ++k) {
      const size_t p = first_point(buffers_[chain.members[k]]);
      if (std::find(done.begin(), done.end(), p) != done.end()) continue;
      done.push_back(p);
      size_t sum = 0, largest = 0;
      for (size_t m : chain.members) {
        const Buffer& b = buffers_[m];
        if (first_point(b) <= p && p <= last_point(b)) {
          sum += b.bytes;
          largest = std::max(largest, b.bytes);
        }
      }
      shared[p] += sum - largest;
    }
  }
  size_t live = 0, peak = 0;
  for (size_t p = 0; p < points.size(); ++p) {
    live = live + starts[p] - ends[p];
    peak = std::max(peak, live - shared[p]);
  }
  return peak;
}

bool MemoryPlanner::check_no_overlap(std::string* why) const {
  const auto report = [&](std::string reason) {
    if (why) *why = std::move(reason);
    return false;
  };
  if (!planned_) return report("plan() has not run since the last change");
  std::vector<size_t> chain_of(buffers_.size());
  const std::vector<Chain> all_chains = chains();
  for (size_t c = 0; c < all_chains.size(); ++c)
    for (size_t m : all_chains[c].members) chain_of[m] = c;

  for (size_t i = 0; i < buffers_.size(); ++i)
    if (offsets_[i] % kAlignment != 0)
      return report(cat("buffer ", i, " has offset ", offsets_[i], ", not a multiple of ", kAlignment));

  // Sweep in order of first use: only buffers that start before `i` ends can share a step with it.
  std::vector<size_t> order(buffers_.size());
  std::iota(order.begin(), order.end(), size_t{0});
  std::sort(order.begin(), order.end(), [&](size_t a, size_t b) {
    return std::pair(buffers_[a].first_use, a) < std::pair(buffers_[b].first_use, b);
  });
  for (size_t x = 0; x < order.size(); ++x) {
    const size_t i = order[x];
    const Buffer& a = buffers_[i];
    if (a.bytes == 0) continue;
    for (size_t y = x + 1; y < order.size() && buffers_[order[y]].first_use <= a.last_use; ++y) {
      const size_t j = order[y];
      const Buffer& b = buffers_[j];
      if (b.bytes == 0) continue;
      // Members of one chain share a step only at a handoff, where sharing bytes is what in place means.
      if (chain_of[i] == chain_of[j]) continue;
      const bool disjoint = offsets_[i] + a.bytes <= offsets_[j] || offsets_[j] + b.bytes <= offsets_[i];
      if (!disjoint)
        return report(cat(describe(i, offsets_[i], a.bytes, a.first_use, a.last_use), " and ",
                          describe(j, offsets_[j], b.bytes, b.first_use, b.last_use),
                          " are both live at step ", std::max(a.first_use, b.first_use), " and overlap"));
    }
  }
  return true;
}

std::string MemoryPlanner::dump() const {
  std::ostringstream out;
  int first = buffers_.empty() ? 0 : buffers_[0].first_use, last = first - 1;
  for (const Buffer& b : buffers_) {
    first = std::min(first, b.first_use);
    last = std::max(last, b.last_use);
  }
  const int span = last - first + 1;
  constexpr int kMaxColumns = 100;
  const int per_column = std::max(1, (span + kMaxColumns - 1) / kMaxColumns);
  const int columns = (span + per_column - 1) / per_column;

  out << "memory plan: " << buffers_.size() << " buffers over steps " << first << ".." << last << "; arena "
      << (planned_ ? human_bytes(arena_bytes_) : std::string("(not planned)")) << ", lower bound "
      << human_bytes(lower_bound_bytes()) << ", naive " << human_bytes(naive_bytes()) << "\n";
  char row[128];
  std::snprintf(row, sizeof row, "%6s %12s %13s %12s %8s  ", "id", "bytes", "steps", "offset", "in-place");
  out << row << "timeline (one column = " << per_column << (per_column == 1 ? " step)\n" : " steps)\n");
  for (size_t i = 0; i < buffers_.size(); ++i) {
    const Buffer& b = buffers_[i];
    const std::string steps = cat(b.first_use, "..", b.last_use);
    const std::string offset = planned_ ? cat(offsets_[i]) : "-";
    const std::string over = b.in_place_input ? cat("over ", *b.in_place_input) : "-";
    std::snprintf(row, sizeof row, "%6zu %12zu %13s %12s %8s  ", i, b.bytes, steps.c_str(), offset.c_str(),
                  over.c_str());
    std::string timeline(columns, '.');
    for (int s = b.first_use; s <= b.last_use; s += per_column) timeline[(s - first) / per_column] = '#';
    timeline[(b.last_use - first) / per_column] = '#';
    out << row << timeline << "\n";
  }
  return out.str();
}

std::vector<size_t> LinearPlanner::place() const {
  std::vector<size_t> offsets;
  size_t next = 0;
  for (const Buffer& b : buffers()) {
    offsets.push_back(next);
    next += b.bytes;
  }
  return offsets;
}

namespace {

// Steps 3 and 4 of GreedyPlanner for chains in `order`: the offsets, and the arena they need.
template <class Buffer, class Chain>
std::pair<std::vector<size_t>, size_t> place_best_fit(const std::vector<Buffer>& bufs, const std::vector<const Chain*>& order) {
  std::vector<size_t> offsets(bufs.size(), 0);
  std::vector<size_t> placed;  // buffer ids, 0-byte ones left out
  std::vector<std::pair<size_t, size_t>> blocked;
  size_t arena = 0;
  for (const Chain* chain : order) {
    // Offsets X in [lo, hi) at which some member would overlap a placed buffer live at one of its steps.
    blocked.clear();
    for (size_t m : chain->members) {
      const Buffer& mine = bufs[m];
      if (mine.bytes == 0) continue;
      for (size_t p : placed) {
        const Buffer& other = bufs[p];
        if (!(mine.first_use <= other.last_use && other.first_use <= mine.last_use)) continue;
        const size_t lo = offsets[p] + 1 > mine.bytes ? offsets[p] + 1 - mine.bytes : 0;
        blocked.emplace_back(lo, offsets[p] + other.bytes);
      }
    }
    std::sort(blocked.begin(), blocked.end());

    // The gaps between blocked ranges are the feasible offsets [start, end]; take the narrowest (best fit).
    size_t cursor = 0;
    std::optional<size_t> best_start;
    size_t best_slack = 0;
    for (const auto& [lo, hi] : blocked) {
      if (lo > cursor) {
        const size_t slack = lo - 1 - cursor;
        if (!best_start || slack < best_slack) {
          best_start = cursor;
          best_slack = slack;
        }
      }
      cursor = std::max(cursor, hi);
    }
    const size_t at = best_start ? *best_start : cursor;  // else the unbounded gap above everything
    for (size_t m : chain->members) {
      offsets[m] = at;
      if (bufs[m].bytes > 0) {
        placed.push_back(m);
        arena = std::max(arena, at + bufs[m].bytes);
      }
    }
  }
  return {std::move(offsets), arena};
}

}  // namespace

std::vector<size_t> GreedyPlanner::place() const {
  const std::vector<Buffer>& bufs = buffers();
  const std::vector<Chain> all = chains();
  std::vector<const Chain*> by_size;
  for (const Chain& c : all) by_size.push_back(&c);
  std::sort(by_size.begin(), by_size.end(), [](const Chain* a, const Chain* b) {
    if (a->bytes != b->bytes) return a->bytes > b->bytes;
    const int a_life = a->last_use - a->first_use, b_life = b->last_use - b->first_use;
    if (a_life != b_life) return a_life > b_life;
    return a->lowest_id < b->lowest_id;
  });
  auto [offsets, arena] = place_best_fit(bufs, by_size);

  // The lifetimes chains have, longest first; the shortest would put every chain in the long tier.
  auto life = [](const Chain* c) { return int64_t(c->last_use) - c->first_use + 1; };
  std::vector<int64_t> lifetimes;
  for (const Chain* c : by_size) lifetimes.push_back(life(c));
  std::sort(lifetimes.begin(), lifetimes.end(), std::greater<>());
  lifetimes.erase(std::unique(lifetimes.begin(), lifetimes.end()), lifetimes.end());
  if (!lifetimes.empty()) lifetimes.pop_back();
  const size_t tiers = std::min(lifetimes.size(), kMaxTiers);
  const size_t bound = lower_bound_bytes();
  std::vector<const Chain*> order;
  for (size_t t = 0; t < tiers && arena > bound; ++t) {
    const int64_t threshold = lifetimes[t * lifetimes.size() / tiers];
    order.clear();
    for (const Chain* c : by_size)
      if (life(c) >= threshold) order.push_back(c);
    for (const Chain* c : by_size)
      if (life(c) < threshold) order.push_back(c);
    auto [tiered, tiered_arena] = place_best_fit(bufs, order);
    if (tiered_arena < arena) offsets = std::move(tiered), arena = tiered_arena;
  }
  return offsets;
}

}  // namespace wam
