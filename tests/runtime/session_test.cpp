// The embedding API (wam/wam.hpp) on a real bundle: sessions over one shared model on several threads give
// bitwise the results of serial runs, and a session's policy calls allocate nothing after the first (this
// binary replaces the global operator new to count).
#include <gtest/gtest.h>

#include <atomic>
#include <cstdlib>
#include <new>
#include <thread>

#include "importer/synth.h"
#include "runtime/bundle.h"
#include "runtime/engine_runner.h"
#include "runtime/call_io.h"
#include "tests/test_util.h"
#include "wam/wam.hpp"

#include "tests/allocation_counter.h"

namespace wam {
namespace {

class SessionTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new testing::TempDir();
    SynthOptions o;
    o.preset = "tiny";
    synthesize_export(dir_->path() / "export", o, {});
    convert_export(dir_->path() / "export", dir_->path() / "m.wamb", {});
  }
  static void TearDownTestSuite() { delete dir_; }
  static std::string bundle() { return (dir_->path() / "m.wamb").string(); }
  static testing::TempDir* dir_;
};
testing::TempDir* SessionTest::dir_ = nullptr;

// Inputs of call `seed` (seeded like `wam run`) and the outputs' memory, owned together.
struct Call {
  CallInputs tensors;
  std::vector<float> action, normalized, preview, risk, benefit;
  Outputs out;
  Call(const ModelInfo& info, uint64_t seed, const ModelConfig& config) {
    TensorMap generated;
    tensors = complete_inputs(config, {}, seed, generated, true);
    const size_t chunk = size_t(info.horizon * info.action_dim), m = info.modalities.size();
    action.resize(chunk), normalized.resize(chunk), preview.resize(chunk), risk.resize(m), benefit.resize(info.budgets.size() * m);
    out.action = action, out.action_normalized = normalized, out.preview = preview, out.risk = risk, out.benefit = benefit;
    out.step_ms.reserve(32);
  }
};

TEST_F(SessionTest, ConcurrentSessionsOnOneModelMatchSerialRunsBitwise) {
  const auto model = Model::load(bundle(), ModelOptions{"", 1});
  const ModelConfig& config = model->engine().config();
  const std::vector<std::string> policies = {"adaptive", "fixed:3", "gate", "fixed:1"};
  constexpr int kThreads = 4, kCalls = 6;
  auto run_all = [&](int thread, Session& session, std::vector<std::vector<float>>& actions) {
    for (int i = 0; i < kCalls; ++i) {
      Call call(model->info(), uint64_t(thread * 100 + i), config);
      RunOptions o;
      o.policy = Policy::parse(policies[size_t(i) % policies.size()]);
      session.run(input_views(call.tensors), call.out, o);
      actions.push_back(call.action);
    }
  };
  std::vector<std::vector<std::vector<float>>> serial(kThreads), parallel(kThreads);
  {
    Session session(model);
    for (int t = 0; t < kThreads; ++t) run_all(t, session, serial[size_t(t)]);
  }
  std::vector<std::thread> threads;
  std::vector<std::string> errors(kThreads);
  for (int t = 0; t < kThreads; ++t)
    threads.emplace_back([&, t] {
      try {
        Session session(model);
        run_all(t, session, parallel[size_t(t)]);
      } catch (const std::exception& e) {
        errors[size_t(t)] = e.what();
      }
    });
  for (auto& th : threads) th.join();
  for (int t = 0; t < kThreads; ++t) {
    EXPECT_EQ(errors[size_t(t)], "") << t;
    ASSERT_EQ(parallel[size_t(t)].size(), size_t(kCalls)) << t;
    for (int i = 0; i < kCalls; ++i) EXPECT_EQ(parallel[size_t(t)][size_t(i)], serial[size_t(t)][size_t(i)]) << "thread " << t << " call " << i;
  }
}

TEST_F(SessionTest, RunAllocatesNothingAfterTheFirstCall) {
#ifdef WAM_SANITIZER_BUILD
  GTEST_SKIP() << "a sanitizer build keeps its own operator new: allocations are counted in the plain build";
#endif
  const auto model = Model::load(bundle(), ModelOptions{"", 2});
  const ModelConfig& config = model->engine().config();
  for (const char* policy : {"adaptive", "fixed:4", "fixed:1", "gate"}) {
    Session session(model);
    RunOptions o;
    o.policy = Policy::parse(policy);
    std::vector<Call> calls;
    for (uint64_t seed = 0; seed < 6; ++seed) calls.emplace_back(model->info(), seed, config);
    session.run(input_views(calls[0].tensors), calls[0].out, o);  // the first call may size what it needs
    std::vector<Inputs> views;
    for (const Call& c : calls) views.push_back(input_views(c.tensors));
    const long before = testing::allocation_count();
    for (size_t i = 1; i < calls.size(); ++i) session.run(views[i], calls[i].out, o);
    EXPECT_EQ(testing::allocation_count() - before, 0) << policy;
    o.deadline_ms = 1e6;  // the deadline's bookkeeping too
    const long with_deadline = testing::allocation_count();
    session.run(views[1], calls[1].out, o);
    EXPECT_EQ(testing::allocation_count() - with_deadline, 0) << policy << " with a deadline";
  }
}

TEST_F(SessionTest, BadInputsAndOptionsAreErrorsNamingTheTensor) {
  const auto model = Model::load(bundle());
  Session session(model);
  Call call(model->info(), 0, model->engine().config());
  Inputs in = input_views(call.tensors);
  in.state = in.state.first(in.state.size() - 1);
  EXPECT_TRUE(testing::throws_with([&] { session.run(in, call.out); }, {"state", "expected"}));
  EXPECT_TRUE(testing::throws_with([] { Model::load("/nonexistent/m.wamb"); }, {"/nonexistent/m.wamb"}));
  EXPECT_TRUE(testing::throws_with([&] { Model::load(bundle(), ModelOptions{"sse9", 0}); }, {"isa", "sse9"}));
}

}  // namespace
}  // namespace wam
