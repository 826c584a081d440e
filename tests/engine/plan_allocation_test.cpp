// Executing a plan never touches the heap once its session memory exists: every step is bound at build time,
// work is split over the pool without allocation, kernels use preallocated scratch. Proved by counting calls
// of the global operator new around steady-state runs (this binary replaces it).
#include <gtest/gtest.h>

#include <atomic>
#include <cstdlib>
#include <new>

#include "engine/arena.h"
#include "engine/plan.h"
#include "graph/pipeline.h"
#include "tests/graph/passes/pass_test_util.h"

#include "tests/allocation_counter.h"

namespace wam {
namespace {

TEST(PlanAllocation, SteadyStateRunsAllocateNothing) {
#ifdef WAM_SANITIZER_BUILD
  GTEST_SKIP() << "a sanitizer build keeps its own operator new: allocations are counted in the plain build";
#endif
  testing::PassFixture f("small");
  const CompiledModel m = compile_model(f.model->config, f.model->student_graphs(), f.model->all_weights(), {false, {1, 4}}, f.ctx.evaluate);
  const TensorMap resolved = m.resolve_weights();
  for (DType dtype : {DType::F32, DType::BF16}) {
    WeightStorePacked weights(resolved, dtype);
    ThreadPool pool(2);
    PlanOptions options{dtype, kernels::best_isa(), pool.threads(), {}};
    auto prologue = Plan::build(m.prologue, weights, options);
    for (const auto& [name, slot] : prologue->outputs()) options.external_inputs.push_back(name);
    std::vector<std::unique_ptr<Plan>> steps;
    for (const Graph& g : m.steps) steps.push_back(Plan::build(g, weights, options));

    size_t bytes = 0, scratch = prologue->scratch_floats_per_thread();
    for (const auto& s : steps) bytes = std::max(bytes, s->arena_bytes()), scratch = std::max(scratch, s->scratch_floats_per_thread());
    Arena context(prologue->arena_bytes(), scratch * 2), work(bytes, scratch * 2);
    std::vector<const void*> externals;
    for (const std::string& name : steps[0]->external_inputs()) externals.push_back(context.data() + prologue->output(name).offset);
    std::memset(context.data(), 0, prologue->arena_bytes());
    std::memset(work.data(), 0, bytes);

    auto call = [&] {
      prologue->run(context.data(), context.scratch(), pool);
      for (const auto& s : steps) s->run(work.data(), work.scratch(), pool, externals.data());
    };
    call();  // the first call may warm thread-local state
    const long before = testing::allocation_count();
    for (int i = 0; i < 20; ++i) call();
    EXPECT_EQ(testing::allocation_count() - before, 0) << dtype_name(dtype);
  }
}

}  // namespace
}  // namespace wam
