#include "engine/arena.h"

#include <algorithm>
#include <cstring>
#include <new>
#include <vector>

#include "base/error.h"

namespace wam {

void Arena::reserve(size_t bytes, size_t scratch_floats) {
  auto allocate = [](size_t size) {
    const size_t rounded = (std::max<size_t>(size, 1) + 63) / 64 * 64;
    void* p = std::aligned_alloc(64, rounded);
    if (!p) throw std::bad_alloc();
    // Touched now, at reservation (a session's creation), so that its first run does not page-fault the arena.
    std::memset(p, 0, rounded);
    return p;
  };
  if (bytes > bytes_ || !data_) {
    data_.reset(static_cast<std::byte*>(allocate(bytes)));
    bytes_ = bytes;
  }
  if (scratch_floats > scratch_floats_ || !scratch_) {
    scratch_.reset(static_cast<float*>(allocate(scratch_floats * sizeof(float))));
    scratch_floats_ = scratch_floats;
  }
}

TensorMap run_plan(const Plan& plan, const TensorMap& inputs, Arena& arena, ThreadPool& pool) {
  arena.reserve(plan.arena_bytes(), plan.scratch_floats_per_thread() * size_t(pool.threads()));
  for (const auto& [name, slot] : plan.inputs()) {
    auto it = inputs.find(name);
    if (it == inputs.end()) fail("plan ", plan.name(), ": input '", name, "' is not given");
    const Tensor& t = it->second;
    if (t.shape() != slot.shape || t.dtype() != slot.dtype)
      fail("plan ", plan.name(), ": input '", name, "' is ", dtype_name(t.dtype()), shape_str(t.shape()), ", expected ",
           dtype_name(slot.dtype), shape_str(slot.shape));
    std::memcpy(arena.data() + slot.offset, t.data(), slot.bytes());
  }
  std::vector<const void*> externals;
  for (const std::string& name : plan.external_inputs()) {
    auto it = inputs.find(name);
    if (it == inputs.end()) fail("plan ", plan.name(), ": external input '", name, "' is not given");
    externals.push_back(it->second.data());
  }
  plan.run(arena.data(), arena.scratch(), pool, externals.data());
  TensorMap out;
  for (const auto& [name, slot] : plan.outputs()) {
    Tensor t = Tensor::zeros(slot.dtype, slot.shape);
    std::memcpy(t.mutable_data(), arena.data() + slot.offset, slot.bytes());
    out[name] = t;
  }
  return out;
}

}  // namespace wam
