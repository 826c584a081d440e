// A plan: one compiled graph bound for execution. Every node becomes a step bound at build time to a kernel
// of the chosen ISA and to arena offsets from the memory planner; weights are packed once into the layout
// the GEMM kernels read. Running a plan touches only its arena and preallocated scratch: no heap allocation.
// Two exceptions to a step per node, copies that are not made (stats().steps counts the steps that run):
// - a Linear that only Slices of its columns at 16-column boundaries read (the compiler's merged projections)
//   stores each slice's columns into that slice's output: those Slices run no step, the product has no buffer;
// - an Attention whose k and v are Concats of two parts along the token axis, read by nothing else and
//   meeting at the same row (the action tokens' joint attention), reads the parts in place: no Concat runs.
#pragma once

#include <cstddef>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "base/tensor.h"
#include "engine/thread_pool.h"
#include "graph/ir.h"
#include "kernels/kernels.h"

namespace wam {

class Profiler;

struct PlanOptions {
  DType gemm_dtype = DType::F32;                 // F32 or BF16 weights for the GEMMs
  kernels::Isa isa = kernels::Isa::portable;
  int threads = 1;                               // the pool the plan will run on (for per-thread scratch)
  // Inputs read in place from memory the caller binds at run time (a step reads the prologue's K/V where
  // the prologue wrote them), instead of being copied into the arena.
  std::vector<std::string> external_inputs;
};

struct PlanStats {
  size_t arena_bytes = 0, lower_bound_bytes = 0, naive_bytes = 0;
  int64_t flops = 0;
  size_t steps = 0;
  size_t weight_bytes = 0;  // what one run reads of weights (packed GEMM weights + the rest)
};

// FLOPs of one node (2 per multiply-add for GEMMs and attention; one per element for the rest).
int64_t node_flops(const Graph& graph, const Node& node);
int64_t graph_flops(const Graph& graph);

// Packed weights shared by every plan of a model (one copy, whatever the number of plans and sessions).
class WeightStorePacked {
 public:
  // `prepacked` (a bundle's): GEMM weights already packed in `gemm_dtype`, used as they are.
  WeightStorePacked(const TensorMap& weights, DType gemm_dtype, const TensorMap* prepacked = nullptr)
      : weights_(weights), dtype_(gemm_dtype), prepacked_(prepacked) {}
  // The packed GEMM weight of `name` ([N, K...] flattened), packed on first use.
  const Tensor& packed(const std::string& name);
  const Tensor& plain(const std::string& name);  // as F32
  DType gemm_dtype() const { return dtype_; }

 private:
  const TensorMap& weights_;
  DType dtype_;
  const TensorMap* prepacked_;
  std::map<std::string, Tensor> packed_, plain_;
};

class Plan {
 public:
  // Throws wam::Error for an op or shape the engine cannot run.
  static std::unique_ptr<Plan> build(const Graph& graph, WeightStorePacked& weights, const PlanOptions& options);

  const std::string& name() const { return name_; }
  const PlanStats& stats() const { return stats_; }
  size_t arena_bytes() const { return stats_.arena_bytes; }
  size_t scratch_floats_per_thread() const { return scratch_floats_; }
  const kernels::KernelTable& kernels() const { return *table_; }

  // Where a graph input or output lives in the arena (byte offset), and its shape and dtype.
  struct Slot {
    size_t offset = 0;
    Shape shape;
    DType dtype = DType::F32;
    size_t bytes() const { return size_t(numel(shape)) * dtype_size(dtype); }
  };
  const Slot& input(const std::string& name) const;   // throws naming the plan and the input
  const Slot& output(const std::string& name) const;
  const std::map<std::string, Slot>& inputs() const { return inputs_; }
  const std::map<std::string, Slot>& outputs() const { return outputs_; }

  // The external inputs, in the order run() takes their addresses.
  const std::vector<std::string>& external_inputs() const { return external_names_; }

  // Runs every step. `arena` has arena_bytes() (64-byte aligned), `scratch` pool.threads() blocks of
  // scratch_floats_per_thread() floats. Inputs must have been written to their slots; `externals[i]` is the
  // address of external_inputs()[i]. With a `profiler`, each step is recorded as an op event (the node's name,
  // op kind and FLOPs) and the chunks pool workers ran of a split step on their tracks; without one the run
  // pays a predictable branch per step.
  void run(std::byte* arena, float* scratch, ThreadPool& pool, const void* const* externals = nullptr,
           Profiler* profiler = nullptr) const;

  struct Step;
  ~Plan();

 private:
  Plan() = default;
  std::string name_;
  PlanStats stats_;
  size_t scratch_floats_ = 0;
  const kernels::KernelTable* table_ = nullptr;
  std::vector<Step> steps_;
  std::map<std::string, Slot> inputs_, outputs_;
  std::vector<std::string> external_names_;
};

}  // namespace wam
