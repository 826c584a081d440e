// The C ABI (wam/wam.h): each failure has its status and a message naming the file or tensor, NULL pointers are
// errors and not crashes, the last error is per thread, a successful call equals the C++ API bit for bit and,
// after the first, allocates nothing (tests/allocation_counter.h counts: it replaces operator new in this binary).
#include "wam/wam.h"

#include <gmock/gmock.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <fstream>
#include <memory>
#include <thread>

#include <linux/capability.h>
#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

#include "base/random.h"
#include "importer/synth.h"
#include "runtime/bundle.h"
#include "tests/allocation_counter.h"
#include "tests/test_util.h"
#include "wam/wam.hpp"

namespace wam {
namespace {

using ::testing::HasSubstr;

// Caller-side buffers sized from wam_model_info, with seeded inputs, and the C structs over them.
struct Call {
  std::vector<float> noise, text, state, obs_latent;
  std::vector<uint8_t> text_mask, frames;  // frames: only for the gate policy (with_frames)
  std::vector<float> action, action_normalized, preview, risk, benefit;
  wam_inputs in{};
  wam_outputs out{};

  Call(const wam_model_info& info, uint64_t seed) {
    noise = normal_stream(seed, "noise", info.horizon * info.action_dim);
    text = normal_stream(seed, "text", info.text_len * info.text_dim);
    state = normal_stream(seed, "state", info.proprio_dim);
    obs_latent = normal_stream(seed, "obs_latent", info.latent_channels * info.latent_h * info.latent_w);
    text_mask.assign(size_t(info.text_len), 1);
    text_mask.back() = 0;  // one padded token, so the mask matters
    action.resize(noise.size());
    action_normalized.resize(noise.size());
    preview.resize(noise.size());
    risk.resize(info.modality_count);
    benefit.resize(info.budget_count * info.modality_count);
    point();
  }
  void point() {
    in = wam_inputs{};
    in.noise = noise.data(), in.noise_count = noise.size();
    in.text = text.data(), in.text_count = text.size();
    in.text_mask = text_mask.data(), in.text_mask_count = text_mask.size();
    in.state = state.data(), in.state_count = state.size();
    in.obs_latent = obs_latent.data(), in.obs_latent_count = obs_latent.size();
    out = wam_outputs{};
    out.action = action.data(), out.action_count = action.size();
    out.action_normalized = action_normalized.data(), out.action_normalized_count = action_normalized.size();
    out.preview = preview.data(), out.preview_count = preview.size();
    out.risk = risk.data(), out.risk_count = risk.size();
    out.benefit = benefit.data(), out.benefit_count = benefit.size();
  }
  void with_frames(int64_t height, int64_t width) {
    frames.resize(size_t(3 * height * width * 3));
    const std::vector<float> u = normal_stream(11, "frames", int64_t(frames.size()));
    for (size_t i = 0; i < frames.size(); ++i) frames[i] = uint8_t(std::clamp(128.0f + 40.0f * u[i], 0.0f, 255.0f));
    in.frames = frames.data(), in.frames_count = frames.size();
    in.frame_height = height, in.frame_width = width;
  }
  // The same call through the C++ API.
  Inputs cpp_inputs() const {
    Inputs v;
    v.noise = noise, v.text = text, v.text_mask = text_mask, v.state = state, v.obs_latent = obs_latent;
    v.frames = frames, v.frame_height = in.frame_height, v.frame_width = in.frame_width;
    return v;
  }
};

bool same_bits(const std::vector<float>& a, const std::vector<float>& b) {
  return a.size() == b.size() && std::memcmp(a.data(), b.data(), a.size() * sizeof(float)) == 0;
}

class CApiTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new testing::TempDir();
    SynthOptions o;
    o.preset = "tiny";
    synthesize_export(*dir_ / "export", o);
    convert_export(*dir_ / "export", bundle(), {});
  }
  static void TearDownTestSuite() {
    delete dir_;
    dir_ = nullptr;
  }
  static std::string bundle() { return (*dir_ / "model.wamb").string(); }

  void SetUp() override {
    ASSERT_EQ(wam_model_load(bundle().c_str(), nullptr, 2, &model_), WAM_OK) << wam_last_error();
    ASSERT_EQ(wam_model_get_info(model_, &info_), WAM_OK) << wam_last_error();
    ASSERT_EQ(wam_session_create(model_, &session_), WAM_OK) << wam_last_error();
  }
  void TearDown() override {
    wam_session_free(session_);
    wam_model_free(model_);
  }

  // Runs `call` and expects `status` with every one of `parts` in the message.
  void expect_failure(Call& call, const wam_run_options* options, wam_status status, const std::vector<std::string>& parts) {
    EXPECT_EQ(wam_session_run(session_, &call.in, &call.out, options), status) << wam_last_error();
    for (const std::string& p : parts) EXPECT_THAT(wam_last_error(), HasSubstr(p));
  }

  static testing::TempDir* dir_;
  wam_model* model_ = nullptr;
  wam_session* session_ = nullptr;
  wam_model_info info_{};
};

testing::TempDir* CApiTest::dir_ = nullptr;

TEST_F(CApiTest, MissingOrUnreadablePathIsIoAndNamesThePath) {
  wam_model* m = reinterpret_cast<wam_model*>(this);  // a non-NULL value the failure must reset
  const std::string missing = (*dir_ / "no-such.wamb").string();
  EXPECT_EQ(wam_model_load(missing.c_str(), nullptr, 1, &m), WAM_ERROR_IO);
  EXPECT_EQ(m, nullptr);
  EXPECT_THAT(wam_last_error(), HasSubstr(missing));
  EXPECT_EQ(wam_model_load(dir_->path().c_str(), nullptr, 1, &m), WAM_ERROR_IO);  // a directory
  EXPECT_THAT(wam_last_error(), HasSubstr("not a regular file"));
}

TEST_F(CApiTest, CorruptFileIsFormat) {
  const std::string garbage = (*dir_ / "garbage.wamb").string();
  std::ofstream(garbage) << "this is not a safetensors file at all";
  wam_model* m = nullptr;
  EXPECT_EQ(wam_model_load(garbage.c_str(), nullptr, 1, &m), WAM_ERROR_FORMAT);
  EXPECT_EQ(m, nullptr);
  EXPECT_THAT(wam_last_error(), HasSubstr(garbage));

  // A real bundle cut short.
  const std::string truncated = (*dir_ / "truncated.wamb").string();
  std::filesystem::copy_file(bundle(), truncated, std::filesystem::copy_options::overwrite_existing);
  std::filesystem::resize_file(truncated, std::filesystem::file_size(truncated) / 2);
  EXPECT_EQ(wam_model_load(truncated.c_str(), nullptr, 1, &m), WAM_ERROR_FORMAT);
  EXPECT_THAT(wam_last_error(), HasSubstr("truncated"));
}

TEST_F(CApiTest, BadLoadOptionsAreInvalidArguments) {
  wam_model* m = nullptr;
  EXPECT_EQ(wam_model_load(bundle().c_str(), "sse9", 1, &m), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_THAT(wam_last_error(), HasSubstr("sse9"));
  EXPECT_EQ(wam_model_load(bundle().c_str(), nullptr, -1, &m), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_THAT(wam_last_error(), HasSubstr("threads"));
  // An ISA error wins over the file's: the caller learns what to fix first.
  EXPECT_EQ(wam_model_load("/no/such/file", "sse9", 1, &m), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(m, nullptr);
}

TEST_F(CApiTest, InfoIsTheCppModelInfo) {
  const auto cpp = Model::load(bundle(), {"", 2});
  const ModelInfo& want = cpp->info();
  EXPECT_EQ(info_.horizon, want.horizon);
  EXPECT_EQ(info_.action_dim, want.action_dim);
  EXPECT_EQ(info_.text_len, want.text_len);
  EXPECT_EQ(info_.text_dim, want.text_dim);
  EXPECT_EQ(info_.proprio_dim, want.proprio_dim);
  EXPECT_EQ(info_.latent_channels, want.latent_channels);
  EXPECT_EQ(info_.latent_h, want.latent_h);
  EXPECT_EQ(info_.latent_w, want.latent_w);
  EXPECT_EQ(std::vector<int>(info_.budgets, info_.budgets + info_.budget_count), want.budgets);
  EXPECT_EQ(std::vector<int>(info_.compiled_budgets, info_.compiled_budgets + info_.compiled_budget_count), want.compiled_budgets);
  EXPECT_EQ(std::vector<std::string>(info_.modalities, info_.modalities + info_.modality_count), want.modalities);
  EXPECT_EQ(info_.has_gate, want.has_gate ? 1 : 0);
  EXPECT_STREQ(info_.isa, want.isa.c_str());
  EXPECT_EQ(info_.threads, 2);
}

TEST_F(CApiTest, WrongCountsAreShapeErrorsNamingTheTensor) {
  struct Case {
    const char* tensor;
    std::function<void(Call&)> spoil;
  };
  const std::vector<Case> cases = {
      {"noise", [](Call& c) { c.in.noise_count -= 1; }},
      {"text", [](Call& c) { c.in.text_count += 1; }},
      {"text_mask", [](Call& c) { c.in.text_mask_count -= 1; }},
      {"state", [](Call& c) { c.in.state_count = 0; }},
      {"obs_latent", [](Call& c) { c.in.obs_latent_count -= 1; }},
      {"action", [](Call& c) { c.out.action_count -= 1; }},
      {"preview", [](Call& c) { c.out.preview_count += 1; }},
      {"benefit", [](Call& c) { c.out.benefit_count -= 1; }},
      {"noise", [](Call& c) { c.in.noise = nullptr, c.in.noise_count = 0; }},
  };
  for (const Case& k : cases) {
    Call call(info_, 1);
    k.spoil(call);
    SCOPED_TRACE(k.tensor);
    expect_failure(call, nullptr, WAM_ERROR_SHAPE, {cat(k.tensor, ": expected")});
  }
  // The gate policy without frames is a missing buffer too.
  Call call(info_, 1);
  wam_run_options gate{"gate", 0, 0, 0};
  expect_failure(call, &gate, WAM_ERROR_SHAPE, {"frames"});
}

TEST_F(CApiTest, NonFiniteInputIsAValueErrorUnlessAllowed) {
  Call call(info_, 2);
  call.state[1] = NAN;
  expect_failure(call, nullptr, WAM_ERROR_VALUE, {"state", "index 1"});
  call.state[1] = 0;
  call.obs_latent[3] = INFINITY;
  expect_failure(call, nullptr, WAM_ERROR_VALUE, {"obs_latent", "index 3"});
  // A size error is reported before a value error.
  call.in.noise_count -= 1;
  expect_failure(call, nullptr, WAM_ERROR_SHAPE, {"noise"});
  call.in.noise_count += 1;
  call.obs_latent[3] = 0;
  call.noise[0] = NAN;
  wam_run_options allow{"fixed:2", 0, 1, 0};
  EXPECT_EQ(wam_session_run(session_, &call.in, &call.out, &allow), WAM_OK) << wam_last_error();
  EXPECT_TRUE(std::isnan(call.action[0]));
  // Without the allowance the same call fails on its input before running.
  allow.allow_nonfinite = 0;
  expect_failure(call, &allow, WAM_ERROR_VALUE, {"noise", "index 0"});
}

TEST_F(CApiTest, BadOptionsAreInvalidArguments) {
  Call call(info_, 3);
  for (const char* policy : {"fastest", "fixed:0", "fixed:x", "Adaptive", ""}) {
    wam_run_options o{policy, 0, 0, 0};
    SCOPED_TRACE(policy);
    expect_failure(call, &o, WAM_ERROR_INVALID_ARGUMENT, {cat("'", policy, "'")});
  }
  wam_run_options deadline{"adaptive", -1, 0, 0};
  expect_failure(call, &deadline, WAM_ERROR_INVALID_ARGUMENT, {"deadline_ms"});
  deadline.deadline_ms = NAN;
  expect_failure(call, &deadline, WAM_ERROR_INVALID_ARGUMENT, {"deadline_ms"});
  wam_run_options uncompiled{"fixed:11", 0, 0, 0};  // a valid policy this model cannot run
  expect_failure(call, &uncompiled, WAM_ERROR_INVALID_ARGUMENT, {"fixed:11", "not one this model can run"});
}

TEST_F(CApiTest, NullArgumentsAreInvalidArgumentsNotCrashes) {
  Call call(info_, 4);
  wam_model* m = nullptr;
  wam_session* s = nullptr;
  EXPECT_EQ(wam_model_load(nullptr, nullptr, 1, &m), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(wam_model_load(bundle().c_str(), nullptr, 1, nullptr), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(wam_model_get_info(nullptr, &info_), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(wam_model_get_info(model_, nullptr), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(wam_session_create(nullptr, &s), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(s, nullptr);
  EXPECT_EQ(wam_session_create(model_, nullptr), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(wam_session_run(nullptr, &call.in, &call.out, nullptr), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(wam_session_run(session_, nullptr, &call.out, nullptr), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_EQ(wam_session_run(session_, &call.in, nullptr, nullptr), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_THAT(wam_last_error(), HasSubstr("outputs is NULL"));
  call.out.action = nullptr;
  expect_failure(call, nullptr, WAM_ERROR_INVALID_ARGUMENT, {"action", "required"});
  call.point();
  call.in.text = nullptr;  // with its count left non-zero
  expect_failure(call, nullptr, WAM_ERROR_INVALID_ARGUMENT, {"text: NULL data"});
  call.point();
  call.out.risk = nullptr;
  expect_failure(call, nullptr, WAM_ERROR_INVALID_ARGUMENT, {"risk: NULL data"});
  wam_model_free(nullptr);
  wam_session_free(nullptr);
  // NULL optional buffers with no count are simply not written; NULL options are the defaults.
  call.point();
  call.in.text_mask = nullptr, call.in.text_mask_count = 0;
  call.out.preview = nullptr, call.out.preview_count = 0;
  EXPECT_EQ(wam_session_run(session_, &call.in, &call.out, nullptr), WAM_OK) << wam_last_error();
}

TEST_F(CApiTest, ASuccessfulRunEqualsTheCppApiBitForBit) {
  const auto cpp_model = Model::load(bundle(), {"", 2});
  Session cpp(cpp_model);
  ASSERT_EQ(info_.has_gate, 1);
  for (const char* policy : {"fixed:1", "fixed:4", "adaptive", "gate"}) {
    SCOPED_TRACE(policy);
    Call call(info_, 7), want(info_, 7);
    if (std::string(policy) == "gate") call.with_frames(24, 32), want.with_frames(24, 32);
    const wam_run_options options{policy, 0, 0, 0};
    ASSERT_EQ(wam_session_run(session_, &call.in, &call.out, &options), WAM_OK) << wam_last_error();

    Outputs o;
    o.action = want.action, o.action_normalized = want.action_normalized, o.preview = want.preview;
    o.risk = want.risk, o.benefit = want.benefit;
    RunOptions ro;
    ro.policy = Policy::parse(policy);
    cpp.run(want.cpp_inputs(), o, ro);

    EXPECT_TRUE(same_bits(call.action, want.action));
    EXPECT_TRUE(same_bits(call.action_normalized, want.action_normalized));
    EXPECT_TRUE(same_bits(call.preview, want.preview));
    EXPECT_TRUE(same_bits(call.risk, want.risk));
    EXPECT_TRUE(same_bits(call.benefit, want.benefit));
    EXPECT_EQ(call.out.budget, o.budget);
    EXPECT_EQ(call.out.requested_budget, o.requested_budget);
    EXPECT_EQ(call.out.evaluations, o.evaluations);
    EXPECT_EQ(call.out.deadline_lowered, 0);
    EXPECT_GT(call.out.call_ms, 0);
    EXPECT_GE(call.out.call_ms, call.out.prologue_ms);
    // Every call has seed 7's instruction: the sessions compute its stage on their first call only.
    EXPECT_EQ(call.out.instruction_reused, std::string(policy) != "fixed:1");
    EXPECT_EQ(call.out.instruction_reused, int(o.instruction_reused));
    EXPECT_EQ(call.out.instruction_ms > 0, !call.out.instruction_reused);
    EXPECT_GE(call.out.prologue_ms, call.out.instruction_ms);
  }
  // recompute_instruction: computed again, the same bits.
  Call again(info_, 7), first(info_, 7);
  const wam_run_options keep{"fixed:4", 0, 0, 0}, recompute{"fixed:4", 0, 0, 1};
  ASSERT_EQ(wam_session_run(session_, &first.in, &first.out, &keep), WAM_OK) << wam_last_error();
  ASSERT_EQ(wam_session_run(session_, &again.in, &again.out, &recompute), WAM_OK) << wam_last_error();
  EXPECT_EQ(first.out.instruction_reused, 1);
  EXPECT_EQ(again.out.instruction_reused, 0);
  EXPECT_GT(again.out.instruction_ms, 0);
  EXPECT_TRUE(same_bits(first.action, again.action));
}

TEST_F(CApiTest, TheLastErrorIsPerThreadAndKeptBySuccessfulCalls) {
  wam_model* m = nullptr;
  EXPECT_EQ(wam_model_load("/no/such/bundle.wamb", nullptr, 1, &m), WAM_ERROR_IO);
  std::string other_before, other_after;
  std::thread([&] {
    other_before = wam_last_error();  // nothing failed on this thread
    wam_model_load("/another/missing.wamb", nullptr, 1, &m);
    other_after = wam_last_error();
  }).join();
  EXPECT_EQ(other_before, "");
  EXPECT_THAT(other_after, HasSubstr("/another/missing.wamb"));
  EXPECT_THAT(wam_last_error(), HasSubstr("/no/such/bundle.wamb"));  // this thread's own
  Call call(info_, 5);
  EXPECT_EQ(wam_session_run(session_, &call.in, &call.out, nullptr), WAM_OK);
  EXPECT_THAT(wam_last_error(), HasSubstr("/no/such/bundle.wamb"));
}

TEST_F(CApiTest, OneModelServesSessionsOnSeveralThreadsAndOutlivesItsHandle) {
  Call want(info_, 9);
  const wam_run_options options{"fixed:3", 0, 0, 0};
  ASSERT_EQ(wam_session_run(session_, &want.in, &want.out, &options), WAM_OK) << wam_last_error();
  std::vector<std::unique_ptr<Call>> calls;
  std::vector<wam_session*> sessions(3, nullptr);
  for (wam_session*& s : sessions) {
    ASSERT_EQ(wam_session_create(model_, &s), WAM_OK) << wam_last_error();
    calls.push_back(std::make_unique<Call>(info_, 9));
  }
  // The sessions keep the model: its handle may go first.
  wam_model_free(model_);
  model_ = nullptr;
  std::vector<std::thread> threads;
  std::vector<wam_status> status(sessions.size(), WAM_ERROR_INTERNAL);
  for (size_t i = 0; i < sessions.size(); ++i)
    threads.emplace_back([&, i] {
      for (int repeat = 0; repeat < 2; ++repeat)
        status[i] = wam_session_run(sessions[i], &calls[i]->in, &calls[i]->out, &options);
    });
  for (std::thread& t : threads) t.join();
  for (size_t i = 0; i < sessions.size(); ++i) {
    EXPECT_EQ(status[i], WAM_OK) << i;
    EXPECT_TRUE(same_bits(calls[i]->action, want.action)) << i;
    wam_session_free(sessions[i]);
  }
}

TEST_F(CApiTest, RunsAfterTheFirstAllocateNothing) {
#ifdef WAM_SANITIZER_BUILD
  GTEST_SKIP() << "a sanitizer build keeps its own operator new: allocations are counted in the plain build";
#endif
  Call call(info_, 6);
  for (const char* policy : {"fixed:4", "adaptive"}) {
    SCOPED_TRACE(policy);
    const wam_run_options options{policy, 0, 0, 0};
    wam_session* fresh = nullptr;
    ASSERT_EQ(wam_session_create(model_, &fresh), WAM_OK) << wam_last_error();
    int64_t before = testing::allocation_count();
    ASSERT_EQ(wam_session_run(fresh, &call.in, &call.out, &options), WAM_OK) << wam_last_error();
    EXPECT_GT(testing::allocation_count() - before, 0);  // the first call sizes its buffers: the counter sees it
    before = testing::allocation_count();
    for (int i = 0; i < 10; ++i) ASSERT_EQ(wam_session_run(fresh, &call.in, &call.out, &options), WAM_OK);
    EXPECT_EQ(testing::allocation_count() - before, 0);
    wam_session_free(fresh);
  }
}

// The sanitizers' runtimes replace mlock with a no-op that returns 0 (compiler-rt's sanitizer_common), so under
// them a lock is never refused and locks nothing; the plain build, which CI runs first, checks both.
#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
#define WAM_MLOCK_IS_A_NOOP 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer) || __has_feature(thread_sanitizer)
#define WAM_MLOCK_IS_A_NOOP 1
#endif
#endif

// The memory this process has locked, in KiB (VmLck of /proc/self/status).
int64_t locked_kib() {
  std::ifstream status("/proc/self/status");
  for (std::string line; std::getline(status, line);)
    if (line.rfind("VmLck:", 0) == 0) return std::stoll(line.substr(6));
  return -1;
}

// Runs `body` on a thread of its own without CAP_IPC_LOCK in its effective set (capabilities are per thread;
// the thread ends with the drop) and with RLIMIT_MEMLOCK's soft limit at `bytes` (per process: restored after).
// A root process with CAP_IPC_LOCK would otherwise ignore the limit.
[[maybe_unused]] void with_memlock_limit(rlim_t bytes, const std::function<void()>& body) {
  struct rlimit saved {};
  ASSERT_EQ(::getrlimit(RLIMIT_MEMLOCK, &saved), 0);
  std::string failure;
  std::thread([&] {
    __user_cap_header_struct header{_LINUX_CAPABILITY_VERSION_3, 0};
    __user_cap_data_struct caps[2]{};
    if (::syscall(SYS_capget, &header, caps) != 0) return void(failure = "capget failed");
    caps[0].effective &= ~(1u << CAP_IPC_LOCK);
    if (::syscall(SYS_capset, &header, caps) != 0) return void(failure = "capset failed");
    struct rlimit low = saved;
    low.rlim_cur = std::min<rlim_t>(bytes, saved.rlim_max);
    if (::setrlimit(RLIMIT_MEMLOCK, &low) != 0) return void(failure = "setrlimit failed");
    body();
    ::setrlimit(RLIMIT_MEMLOCK, &saved);
  }).join();
  EXPECT_EQ(failure, "");
  struct rlimit now {};
  ASSERT_EQ(::getrlimit(RLIMIT_MEMLOCK, &now), 0);
  EXPECT_EQ(now.rlim_cur, saved.rlim_cur);
}

// wam_model_load_with_options: the options of wam_model_load plus lock_weights, which locks the bundle's pages
// (VmLck grows by its size while the model lives) and, refused by a low RLIMIT_MEMLOCK, is WAM_ERROR_RESOURCE
// with a message naming the file and the limit, not a crash and not a FORMAT error.
TEST_F(CApiTest, LockWeightsLocksTheBundleOrSaysWhichLimitRefusedIt) {
  const uint64_t bundle_kib = std::filesystem::file_size(bundle()) / 1024;
  ASSERT_GT(bundle_kib, 64u);  // larger than the limit set below
  wam_model_options options{};
  options.threads = 2;
  options.lock_weights = 1;
  wam_model* locked = nullptr;
  const int64_t before = locked_kib();
  ASSERT_EQ(wam_model_load_with_options(bundle().c_str(), &options, &locked), WAM_OK) << wam_last_error();
#ifndef WAM_MLOCK_IS_A_NOOP
  EXPECT_GE(locked_kib() - before, int64_t(bundle_kib));
#endif
  // The locked model runs the same call bit for bit.
  wam_session* session = nullptr;
  ASSERT_EQ(wam_session_create(locked, &session), WAM_OK) << wam_last_error();
  Call call(info_, 12), want(info_, 12);
  const wam_run_options run{"fixed:2", 0, 0, 0};
  ASSERT_EQ(wam_session_run(session, &call.in, &call.out, &run), WAM_OK) << wam_last_error();
  ASSERT_EQ(wam_session_run(session_, &want.in, &want.out, &run), WAM_OK) << wam_last_error();
  EXPECT_TRUE(same_bits(call.action, want.action));
  wam_session_free(session);
  wam_model_free(locked);
  EXPECT_EQ(locked_kib(), before);

  // NULL options and a zeroed struct are the defaults; bad options fail as wam_model_load's do, before the file.
  wam_model* m = reinterpret_cast<wam_model*>(this);
  ASSERT_EQ(wam_model_load_with_options(bundle().c_str(), nullptr, &m), WAM_OK) << wam_last_error();
  wam_model_free(m);
  const wam_model_options zero{};
  ASSERT_EQ(wam_model_load_with_options(bundle().c_str(), &zero, &m), WAM_OK) << wam_last_error();
  wam_model_free(m);
  wam_model_options bad = options;
  bad.isa = "sse9";
  EXPECT_EQ(wam_model_load_with_options("/no/such/file", &bad, &m), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_THAT(wam_last_error(), HasSubstr("sse9"));
  bad = options;
  bad.threads = -1;
  EXPECT_EQ(wam_model_load_with_options(bundle().c_str(), &bad, &m), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_THAT(wam_last_error(), HasSubstr("threads"));
  EXPECT_EQ(wam_model_load_with_options(nullptr, &options, &m), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_THAT(wam_last_error(), HasSubstr("wam_model_load_with_options: path is NULL"));
  EXPECT_EQ(wam_model_load_with_options(bundle().c_str(), &options, nullptr), WAM_ERROR_INVALID_ARGUMENT);
  // The file is read before anything is locked: a missing bundle is IO, a damaged one FORMAT.
  const std::string missing = (*dir_ / "no-such.wamb").string();
  EXPECT_EQ(wam_model_load_with_options(missing.c_str(), &options, &m), WAM_ERROR_IO);
  EXPECT_THAT(wam_last_error(), HasSubstr(missing));
  EXPECT_EQ(m, nullptr);

#ifdef WAM_MLOCK_IS_A_NOOP
  GTEST_SKIP() << "the sanitizer runtime's mlock never fails; the refusal is checked in the plain build";
#else
  with_memlock_limit(64 * 1024, [&] {
    wam_model* refused = reinterpret_cast<wam_model*>(this);
    EXPECT_EQ(wam_model_load_with_options(bundle().c_str(), &options, &refused), WAM_ERROR_RESOURCE);
    EXPECT_EQ(refused, nullptr);
    const std::string message = wam_last_error();  // this thread's
    EXPECT_THAT(message, HasSubstr(bundle() + ": cannot lock its "));
    EXPECT_THAT(message, HasSubstr("this process may lock 65536 bytes (RLIMIT_MEMLOCK)"));
    // Without the lock the same limit loads.
    options.lock_weights = 0;
    EXPECT_EQ(wam_model_load_with_options(bundle().c_str(), &options, &refused), WAM_OK) << wam_last_error();
    wam_model_free(refused);
  });
  EXPECT_EQ(locked_kib(), before);
#endif
}

TEST(CApiStatus, EveryStatusHasAName) {
  EXPECT_STREQ(wam_status_name(WAM_OK), "ok");
  EXPECT_STREQ(wam_status_name(WAM_ERROR_SHAPE), "shape");
  EXPECT_STREQ(wam_status_name(WAM_ERROR_INTERNAL), "internal");
  EXPECT_STREQ(wam_status_name(WAM_ERROR_RESOURCE), "resource");
  EXPECT_STREQ(wam_status_name(static_cast<wam_status>(99)), "unknown");
}

}  // namespace
}  // namespace wam
