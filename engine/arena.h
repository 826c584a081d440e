// Memory a session runs plans in: one 64-byte aligned block for the activations (sized by the largest plan it
// runs) and per-thread kernel scratch. Allocated once; runs never allocate.
#pragma once

#include <cstddef>
#include <cstdlib>
#include <memory>

#include "base/tensor.h"
#include "engine/plan.h"

namespace wam {

class Arena {
 public:
  Arena() = default;
  Arena(size_t bytes, size_t scratch_floats) { reserve(bytes, scratch_floats); }
  // Grows to at least `bytes` and `scratch_floats` (an allocation only when it grows). New memory is touched
  // (zeroed) here, so a run never page-faults the arena.
  void reserve(size_t bytes, size_t scratch_floats);
  std::byte* data() { return data_.get(); }
  float* scratch() { return scratch_.get(); }
  size_t bytes() const { return bytes_; }

 private:
  struct Free {
    void operator()(void* p) const { std::free(p); }
  };
  std::unique_ptr<std::byte, Free> data_;
  std::unique_ptr<float, Free> scratch_;
  size_t bytes_ = 0, scratch_floats_ = 0;
};

// Convenience for tools and tests (allocates its outputs; the control loop uses the slots directly):
// copies `inputs` into the plan's input slots (external inputs are read in place from `inputs`), runs it,
// and returns its outputs.
TensorMap run_plan(const Plan& plan, const TensorMap& inputs, Arena& arena, ThreadPool& pool);

}  // namespace wam
