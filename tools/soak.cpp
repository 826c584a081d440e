// `wam-soak`: a long-running control loop on the embedding API (wam/wam.hpp), measuring that memory does not
// drift. One model, one session, CALLS policy calls over a ring of pre-made inputs (fresh noise and
// observations per slot), VmRSS read from /proc/self/status every EVERY calls without allocating. After the
// warm-up (which runs every slot once, so each budget the policy picks has been run), RSS must not grow by
// more than --max-growth-kb; the exit status says whether it did (docs/reliability.md).
//
//   wam-soak MODEL.wamb [--calls 10000] [--warmup 200] [--every 100] [--policy adaptive] [--threads 1]
//                       [--max-growth-kb 256]
#include <fcntl.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <random>
#include <string>
#include <vector>

#include "wam/wam.hpp"

namespace {

// Resident set size in KB, read into a stack buffer (no allocation, so sampling cannot cause the growth).
long vm_rss_kb() {
  char text[8192];
  const int fd = ::open("/proc/self/status", O_RDONLY | O_CLOEXEC);
  if (fd < 0) return -1;
  const ssize_t n = ::read(fd, text, sizeof text - 1);
  ::close(fd);
  if (n <= 0) return -1;
  text[n] = '\0';
  const char* line = std::strstr(text, "VmRSS:");
  return line ? std::strtol(line + 6, nullptr, 10) : -1;
}

struct Slot {
  std::vector<float> noise, text, state, obs_latent;
};

struct Args {
  std::string model, policy = "adaptive";
  long calls = 10000, warmup = 200, every = 100, threads = 1, max_growth_kb = 256, slots = 16;
};

long number(const char* flag, const char* value) {
  char* end = nullptr;
  const long v = std::strtol(value, &end, 10);
  if (!*value || *end || v < 0) throw wam::Error(std::string(flag) + ": expected a non-negative integer, got '" + value + "'");
  return v;
}

Args parse(int argc, char** argv) {
  Args a;
  for (int i = 1; i < argc; ++i) {
    const std::string flag = argv[i];
    if (flag.rfind("--", 0) != 0) {
      if (!a.model.empty()) throw wam::Error("one bundle expected, got '" + a.model + "' and '" + flag + "'");
      a.model = flag;
      continue;
    }
    if (i + 1 >= argc) throw wam::Error(flag + ": missing value");
    const char* value = argv[++i];
    if (flag == "--calls") a.calls = number("--calls", value);
    else if (flag == "--warmup") a.warmup = number("--warmup", value);
    else if (flag == "--every") a.every = std::max(1L, number("--every", value));
    else if (flag == "--threads") a.threads = number("--threads", value);
    else if (flag == "--max-growth-kb") a.max_growth_kb = number("--max-growth-kb", value);
    else if (flag == "--policy") a.policy = value;
    else throw wam::Error("unknown option " + flag);
  }
  if (a.model.empty()) throw wam::Error("usage: wam-soak MODEL.wamb [--calls N] [--warmup W] [--every E] [--policy P] [--threads T] [--max-growth-kb KB]");
  return a;
}

int soak(const Args& a) {
  wam::ModelOptions mo;
  mo.threads = int(a.threads);
  const auto model = wam::Model::load(a.model, mo);
  const wam::ModelInfo& info = model->info();
  wam::Session session(model);
  wam::RunOptions options;
  options.policy = wam::Policy::parse(a.policy);

  // Everything the loop touches is allocated here, before the warm-up.
  std::mt19937 rng(1234);
  std::normal_distribution<float> normal;
  auto fill = [&](std::vector<float>& v, int64_t n) {
    v.resize(size_t(n));
    for (float& x : v) x = normal(rng);
  };
  std::vector<Slot> slots(size_t(a.slots));
  for (Slot& s : slots) {
    fill(s.noise, info.horizon * info.action_dim);
    fill(s.text, info.text_len * info.text_dim);
    fill(s.state, info.proprio_dim);
    fill(s.obs_latent, info.latent_channels * info.latent_h * info.latent_w);
  }
  std::vector<float> action(size_t(info.horizon * info.action_dim));
  wam::Outputs out;
  out.action = action;
  std::vector<long> samples;
  samples.reserve(size_t(a.calls / a.every + 2));
  std::vector<int> budgets(65, 0);

  long call = 0;
  auto run = [&] {
    const Slot& s = slots[size_t(call++ % a.slots)];
    wam::Inputs in;
    in.noise = s.noise, in.text = s.text, in.state = s.state, in.obs_latent = s.obs_latent;
    session.run(in, out, options);
  };
  const long warmup = std::max(a.warmup, a.slots);
  for (long i = 0; i < warmup; ++i) run();
  const long start_kb = vm_rss_kb();
  const auto start = std::chrono::steady_clock::now();
  for (long i = 0; i < a.calls; ++i) {
    run();
    ++budgets[size_t(std::clamp(out.budget, 0, 64))];
    if ((i + 1) % a.every == 0) samples.push_back(vm_rss_kb());
  }
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  const long end_kb = vm_rss_kb();

  long low = start_kb, high = start_kb;
  for (long kb : samples) low = std::min(low, kb), high = std::max(high, kb);
  std::printf("wam-soak: %s, policy %s, %ld calls after %ld warm-up calls, %ld thread(s), %.1f s (%.3f ms per call)\n",
              a.model.c_str(), a.policy.c_str(), a.calls, warmup, a.threads, seconds, 1e3 * seconds / double(std::max(1L, a.calls)));
  std::printf("budgets run:");
  for (size_t k = 0; k < budgets.size(); ++k)
    if (budgets[k]) std::printf(" K=%zu x%d", k, budgets[k]);
  std::printf("\nVmRSS every %ld calls (KB):", std::max(1L, long(samples.size() / 10)) * a.every);
  for (size_t i = 0; i < samples.size(); i += std::max<size_t>(1, samples.size() / 10)) std::printf(" %ld", samples[i]);
  const long growth = std::max(end_kb, high) - start_kb;
  std::printf("\nVmRSS (KB): after warm-up %ld, min %ld, max %ld, final %ld; growth %ld KB (limit %ld KB)\n", start_kb, low, high,
              end_kb, growth, a.max_growth_kb);
  if (start_kb < 0) {
    std::fprintf(stderr, "wam-soak: error: cannot read VmRSS from /proc/self/status\n");
    return 1;
  }
  if (growth > a.max_growth_kb) {
    std::fprintf(stderr, "wam-soak: error: RSS grew by %ld KB after warm-up (limit %ld KB)\n", growth, a.max_growth_kb);
    return 1;
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    return soak(parse(argc, argv));
  } catch (const std::exception& e) {
    std::fprintf(stderr, "wam-soak: error: %s\n", e.what());
    return 1;
  }
}
