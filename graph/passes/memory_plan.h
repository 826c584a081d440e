// The arena planner of the graph compiler: given each intermediate buffer's size and lifetime (inclusive step
// indices in the scheduled order), it gives every buffer an offset in one arena so that no two buffers live at the
// same step share a byte. It keeps invariant: every offset and size is a multiple of kAlignment, and the only
// buffers that may share bytes while both live are an in-place pair at its handoff step (allow_in_place).
//
// Modeled on TFLM's memory planner: one small interface, a trivial LinearPlanner beside the real GreedyPlanner as
// a cross-check, and check_no_overlap(), which every planner test calls.
//
// Usage: add_buffer() for each buffer, allow_in_place() where an op may overwrite its input, plan(), then offset()
// and arena_bytes(). Invalid input throws wam::Error. add_buffer() or allow_in_place() after plan() drops the plan
// until plan() runs again.
#pragma once

#include <cstddef>
#include <optional>
#include <string>
#include <vector>

namespace wam {

class MemoryPlanner {
 public:
  static constexpr size_t kAlignment = 64;  // every offset and size is rounded up to this

  virtual ~MemoryPlanner();

  // Returns the new buffer's id (0, 1, 2, ...). Uses are inclusive step indices, 0 <= first_use <= last_use.
  // A 0-byte buffer is allowed; it never overlaps anything.
  size_t add_buffer(size_t bytes, int first_use, int last_use);

  // The op at `buffer`'s first use may write `buffer` over `input` (an elementwise Add, a Gelu): this requires
  // input's last use == buffer's first use. The planner may then give both the same offset. A buffer is written
  // over at most one input and an input is overwritten by at most one buffer, so the pairs form chains.
  void allow_in_place(size_t buffer, size_t input);

  // Computes every offset (through the subclass's place()).
  void plan();

  size_t buffer_count() const { return buffers_.size(); }
  size_t offset(size_t buffer) const;  // needs plan()
  size_t arena_bytes() const;          // max over buffers of offset + size; needs plan()

  // The largest total of simultaneously-live bytes over all steps; no plan can use a smaller arena. An in-place
  // pair is counted once at its handoff step (the larger of the two).
  size_t lower_bound_bytes() const;
  size_t naive_bytes() const;  // the sum of all (aligned) sizes: the arena without any reuse

  // Proves the plan sound: every offset is aligned and no two buffers live at a common step overlap in
  // [offset, offset + size), except an in-place pair at its handoff. On failure returns false and, if `why` is
  // given, the first violation in words.
  bool check_no_overlap(std::string* why = nullptr) const;

  // A table of id, size, lifetime, offset and in-place input per buffer, and an ASCII timeline of each lifetime.
  std::string dump() const;

 protected:
  struct Buffer {
    size_t bytes = 0;  // aligned
    int first_use = 0, last_use = 0;
    std::optional<size_t> in_place_input;   // this buffer may be written over that one
    std::optional<size_t> in_place_output;  // that buffer may be written over this one
  };
  // Buffers linked by allow_in_place, in handoff order; a buffer without partners is a chain of one.
  struct Chain {
    std::vector<size_t> members;
    size_t bytes = 0;  // the largest member
    int first_use = 0, last_use = 0;
    size_t lowest_id = 0;
  };

  const std::vector<Buffer>& buffers() const { return buffers_; }
  std::vector<Chain> chains() const;
  static bool live_together(const Buffer& a, const Buffer& b) {
    return a.first_use <= b.last_use && b.first_use <= a.last_use;
  }

 private:
  // Returns one offset per buffer; plan() stores them. Soundness is check_no_overlap()'s job, not place()'s.
  virtual std::vector<size_t> place() const = 0;

  const Buffer& buffer(size_t id, const char* what) const;

  std::vector<Buffer> buffers_;
  std::vector<size_t> offsets_;
  size_t arena_bytes_ = 0;
  bool planned_ = false;
};

// No reuse: offset = the running sum of the sizes in id order, so arena_bytes() == naive_bytes(). The cross-check.
class LinearPlanner : public MemoryPlanner {
 private:
  std::vector<size_t> place() const override;
};

// Best fit by decreasing size:
//   1. Merge in-place pairs into chains; a chain is placed as one unit, all its members at one offset.
//   2. Sort the chains by size (largest member) descending; ties: longer lifetime first, then lower id.
//   3. For each chain, find the offsets at which no member would overlap an already-placed buffer live at one
//      of that member's steps (members are checked at their own sizes and steps, not the chain's hull); those
//      offsets form bounded gaps and one unbounded gap above everything.
//   4. Place the chain at the start of the narrowest bounded gap (best fit; ties: the lowest), or at the start
//      of the unbounded gap if there is none.
// Then the same with the long-lived chains first: for each lifetime L that some chain has (at most kMaxTiers of
// them, evenly picked, when there are more), the chains living at least L steps in the order of step 2, then the
// others in that order. Placed last, a small buffer that lives across many steps can find every offset below
// the top taken at one of its steps (LIBERO's small prologue: 5.5% over the lower bound by size alone, exactly
// at it with its cross-attention K/V and outputs first). The first order with the smallest arena wins, so a plan
// at the lower bound by size alone is unchanged; the search stops at the lower bound.
class GreedyPlanner : public MemoryPlanner {
 public:
  static constexpr size_t kMaxTiers = 64;

 private:
  std::vector<size_t> place() const override;
};

}  // namespace wam
