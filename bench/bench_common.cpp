#include "bench/bench_common.h"


#include <ctime>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <map>
#include <mutex>
#include <random>
#include <stdexcept>
#include <string_view>
#include <tuple>

#include "base/dtype.h"
#include "base/error.h"

namespace wam::bench {

namespace {

// Uniform in [-scale, scale) from a splitmix64 stream: fast (each benchmark process makes ~100 MB of inputs).
std::vector<float> random_vector(size_t count, float scale, uint64_t seed) {
  std::vector<float> v(count);
  uint64_t state = seed * 0x9e3779b97f4a7c15ull + 1;
  for (auto& x : v) {
    uint64_t z = (state += 0x9e3779b97f4a7c15ull);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
    z ^= z >> 31;
    x = scale * (float(z >> 40) * 0x1p-23f - 1.0f);
  }
  return v;
}

std::optional<kernels::Isa> g_forced_isa;

}  // namespace

Problem make_problem(int64_t m, int64_t k, int64_t n) {
  static std::map<std::pair<int64_t, int64_t>, std::unique_ptr<std::vector<float>>> weights;
  static std::mutex mutex;
  std::lock_guard<std::mutex> lock(mutex);
  auto& w = weights[{k, n}];
  if (!w)
    w = std::make_unique<std::vector<float>>(random_vector(size_t(n * k), 1.0f / std::sqrt(float(k)), uint64_t(k * 7 + n)));
  Problem p;
  p.m = m;
  p.k = k;
  p.n = n;
  p.a = random_vector(size_t(m * k), 1.0f, uint64_t(m * 13 + k));
  p.w = w.get();
  return p;
}

void round_bf16(const float* x, uint16_t* out, size_t count) {
  for (size_t i = 0; i < count; ++i) out[i] = f32_to_bf16(x[i]);
}

double check_error(const Problem& p, Dtype dtype, const float* c, int64_t ldc) {
  auto value = [&](float x) { return dtype == Dtype::bf16 ? double(bf16_to_f32(f32_to_bf16(x))) : double(x); };
  std::mt19937 rng(12345);
  double worst = 0;
  for (int s = 0; s < 256; ++s) {
    const int64_t i = int64_t(rng() % uint64_t(p.m)), j = int64_t(rng() % uint64_t(p.n));
    double ref = 0, mag = 0;
    for (int64_t kk = 0; kk < p.k; ++kk) {
      const double t = value(p.a[size_t(i * p.k + kk)]) * value((*p.w)[size_t(j * p.k + kk)]);
      ref += t;
      mag += std::fabs(t);
    }
    const double got = c[i * ldc + j];
    const double err = std::isfinite(got) ? std::fabs(got - ref) / (mag + 1e-30) : 1e30;
    worst = std::max(worst, err);
  }
  return worst;
}

// ---- ours -----------------------------------------------------------------------------------------------------

void set_forced_isa(std::optional<kernels::Isa> isa) { g_forced_isa = isa; }

kernels::Isa ours_isa() { return kernels::choose_isa(g_forced_isa); }

ThreadPool& pool(int threads) {
  static std::map<int, std::unique_ptr<ThreadPool>> pools;
  static std::mutex mutex;
  std::lock_guard<std::mutex> lock(mutex);
  auto& p = pools[threads];
  if (!p) p = std::make_unique<ThreadPool>(threads);
  return *p;
}

namespace {

// Packed weights, shared between the runners of one k x n (and dtype): packing is convert-time work.
const std::vector<char>& packed_weight(const Problem& p, Dtype dtype) {
  static std::map<std::tuple<int64_t, int64_t, Dtype>, std::vector<char>> cache;
  static std::mutex mutex;
  std::lock_guard<std::mutex> lock(mutex);
  auto& bytes = cache[{p.k, p.n, dtype}];
  if (bytes.empty()) {
    if (dtype == Dtype::f32) {
      bytes.resize(kernels::packed_f32_elements(p.n, p.k) * sizeof(float));
      kernels::pack_f32(p.w->data(), p.n, p.k, reinterpret_cast<float*>(bytes.data()));
    } else {
      bytes.resize(kernels::packed_bf16_elements(p.n, p.k) * sizeof(uint16_t));
      kernels::pack_bf16(p.w->data(), p.n, p.k, reinterpret_cast<uint16_t*>(bytes.data()));
    }
  }
  return bytes;
}

// `copies` page-aligned copies of one packed weight (~512 MiB in all for the cold variant), so that no two share
// a cache line or page and each call streams its copy from DRAM. Shared by the runners of both thread counts.
struct ColdCopies {
  struct Free {
    void operator()(char* p) const { std::free(p); }
  };
  std::unique_ptr<char, Free> storage;
  size_t stride = 0;
  const char* data() const { return storage.get(); }
};

std::shared_ptr<ColdCopies> cold_copies(const std::vector<char>& packed, int64_t k, int64_t n, Dtype dtype, int copies) {
  static std::map<std::tuple<int64_t, int64_t, Dtype, int>, std::shared_ptr<ColdCopies>> cache;
  static std::mutex mutex;
  std::lock_guard<std::mutex> lock(mutex);
  auto& c = cache[{k, n, dtype, copies}];
  if (!c) {
    constexpr size_t kAlign = 4096;
    c = std::make_shared<ColdCopies>();
    c->stride = (packed.size() + kAlign - 1) / kAlign * kAlign;
    c->storage.reset(static_cast<char*>(std::aligned_alloc(kAlign, c->stride * size_t(copies))));
    if (!c->storage) fail("out of memory for ", copies, " weight copies");
    for (int i = 0; i < copies; ++i) std::memcpy(c->storage.get() + c->stride * size_t(i), packed.data(), packed.size());
  }
  return c;
}

class OursRunner final : public Runner {
 public:
  OursRunner(const Problem& p, Dtype dtype, int threads, int copies)
      : p_(p), dtype_(dtype), threads_(threads), table_(kernels::kernel_table(ours_isa())), c_(size_t(p.m * p.n)) {
    const std::vector<char>& packed = packed_weight(p, dtype);
    bytes_ = packed.size();
    if (copies <= 1) {
      weights_.push_back(packed.data());
    } else {
      cold_ = cold_copies(packed, p.k, p.n, dtype, copies);
      for (int i = 0; i < copies; ++i) weights_.push_back(cold_->data() + cold_->stride * size_t(i));
    }
  }
  void prepare() override { (void)pool(threads_); }
  void run(int copy) override {
    kernels::GemmArgs args;
    args.m = p_.m;
    args.n = p_.n;
    args.k = p_.k;
    args.a = p_.a.data();
    args.lda = p_.k;
    args.w = weights_[size_t(copy)];
    args.c = c_.data();
    args.ldc = p_.n;
    auto* gemm = dtype_ == Dtype::f32 ? table_.f32_gemm : table_.bf16_gemm;
    auto body = [&](int64_t begin, int64_t end, int) {
      kernels::GemmArgs chunk = args;
      chunk.n_begin = begin;
      chunk.n_end = end;
      gemm(chunk);
    };
    pool(threads_).parallel_for_aligned(p_.n, kernels::kPanel, body);
  }
  const float* c() const override { return c_.data(); }
  std::string info() const override {
    return std::string(dtype_ == Dtype::f32 ? table_.f32_gemm_name : table_.bf16_gemm_name);
  }
  size_t weight_bytes() const override { return bytes_; }

 private:
  const Problem& p_;
  Dtype dtype_;
  int threads_;
  const kernels::KernelTable& table_;
  std::vector<float> c_;
  size_t bytes_ = 0;
  std::shared_ptr<ColdCopies> cold_;
  std::vector<const void*> weights_;
};

}  // namespace

std::unique_ptr<Runner> make_ours(const Problem& p, Dtype dtype, int threads, int copies) {
  return std::make_unique<OursRunner>(p, dtype, threads, copies);
}

// ---- probes ---------------------------------------------------------------------------------------------------

namespace {

// Thread CPU time, not wall time: on a shared host the probe is descheduled often, and what it measures is the
// rate while it runs (a hypervisor's steal time would still count; best-of-N keeps the clean tries).
template <class F>
double seconds_of(F&& f) {
  timespec t0{}, t1{};
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t0);
  f();
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t1);
  return double(t1.tv_sec - t0.tv_sec) + 1e-9 * double(t1.tv_nsec - t0.tv_nsec);
}

// Best of a few tries: noise from other tenants only ever makes a probe slower.
template <class F>
double best_seconds(F&& f, int tries = 7) {
  double best = 1e30;
  for (int i = 0; i < tries; ++i) best = std::min(best, seconds_of(f));
  return best;
}

// 16 independent accumulators (zmm0-15) over a 4-cycle FMA latency: enough for two FMA pipes. Inline asm, so
// the compiler can neither spill the accumulators nor fold the loop.
#define WAM_BENCH_16(op, src)                                                                              \
  op " " src ", %%zmm0\n\t" op " " src ", %%zmm1\n\t" op " " src ", %%zmm2\n\t" op " " src ", %%zmm3\n\t"     \
  op " " src ", %%zmm4\n\t" op " " src ", %%zmm5\n\t" op " " src ", %%zmm6\n\t" op " " src ", %%zmm7\n\t"   \
  op " " src ", %%zmm8\n\t" op " " src ", %%zmm9\n\t" op " " src ", %%zmm10\n\t" op " " src ", %%zmm11\n\t" \
  op " " src ", %%zmm12\n\t" op " " src ", %%zmm13\n\t" op " " src ", %%zmm14\n\t" op " " src ", %%zmm15\n\t"

__attribute__((target("avx512f"))) void fma_loop(int64_t iterations) {
  __asm__ volatile(
      "vpxord %%zmm0, %%zmm0, %%zmm0\n\t"
      "vmovaps %%zmm0, %%zmm1\n\tvmovaps %%zmm0, %%zmm2\n\tvmovaps %%zmm0, %%zmm3\n\tvmovaps %%zmm0, %%zmm4\n\t"
      "vmovaps %%zmm0, %%zmm5\n\tvmovaps %%zmm0, %%zmm6\n\tvmovaps %%zmm0, %%zmm7\n\tvmovaps %%zmm0, %%zmm8\n\t"
      "vmovaps %%zmm0, %%zmm9\n\tvmovaps %%zmm0, %%zmm10\n\tvmovaps %%zmm0, %%zmm11\n\tvmovaps %%zmm0, %%zmm12\n\t"
      "vmovaps %%zmm0, %%zmm13\n\tvmovaps %%zmm0, %%zmm14\n\tvmovaps %%zmm0, %%zmm15\n\t"
      "vmovaps %%zmm0, %%zmm16\n\tvmovaps %%zmm0, %%zmm17\n\t"
      "1:\n\t" WAM_BENCH_16("vfmadd231ps", "%%zmm16, %%zmm17")
      "dec %0\n\tjnz 1b\n\t"
      "vzeroupper"
      : "+r"(iterations)
      :
      : "xmm0", "xmm1", "xmm2", "xmm3", "xmm4", "xmm5", "xmm6", "xmm7", "xmm8", "xmm9", "xmm10", "xmm11", "xmm12",
        "xmm13", "xmm14", "xmm15", "xmm16", "xmm17", "cc");
}

__attribute__((target("avx512f"))) void dpbf16_loop(int64_t iterations) {
  __asm__ volatile(
      "vpxord %%zmm0, %%zmm0, %%zmm0\n\t"
      "vmovaps %%zmm0, %%zmm1\n\tvmovaps %%zmm0, %%zmm2\n\tvmovaps %%zmm0, %%zmm3\n\tvmovaps %%zmm0, %%zmm4\n\t"
      "vmovaps %%zmm0, %%zmm5\n\tvmovaps %%zmm0, %%zmm6\n\tvmovaps %%zmm0, %%zmm7\n\tvmovaps %%zmm0, %%zmm8\n\t"
      "vmovaps %%zmm0, %%zmm9\n\tvmovaps %%zmm0, %%zmm10\n\tvmovaps %%zmm0, %%zmm11\n\tvmovaps %%zmm0, %%zmm12\n\t"
      "vmovaps %%zmm0, %%zmm13\n\tvmovaps %%zmm0, %%zmm14\n\tvmovaps %%zmm0, %%zmm15\n\t"
      "vmovaps %%zmm0, %%zmm16\n\tvmovaps %%zmm0, %%zmm17\n\t"
      "1:\n\t" WAM_BENCH_16("vdpbf16ps", "%%zmm16, %%zmm17")
      "dec %0\n\tjnz 1b\n\t"
      "vzeroupper"
      : "+r"(iterations)
      :
      : "xmm0", "xmm1", "xmm2", "xmm3", "xmm4", "xmm5", "xmm6", "xmm7", "xmm8", "xmm9", "xmm10", "xmm11", "xmm12",
        "xmm13", "xmm14", "xmm15", "xmm16", "xmm17", "cc");
}
#undef WAM_BENCH_16

}  // namespace

double probe_clock_ghz() {
  constexpr int64_t kIters = 20'000'000;  // 8 dependent adds each: 160 M cycles
  const double s = best_seconds([] {
    uint64_t x = 0;
    for (int64_t i = 0; i < kIters; ++i)
      __asm__ volatile(
          "add $1, %0\n\tadd $1, %0\n\tadd $1, %0\n\tadd $1, %0\n\t"
          "add $1, %0\n\tadd $1, %0\n\tadd $1, %0\n\tadd $1, %0"
          : "+r"(x));
    benchmark::DoNotOptimize(x);
  });
  return double(kIters) * 8 / s / 1e9;
}

double probe_fma_gflops() {
  if (!kernels::detect_cpu().avx512) return 0;
  constexpr int64_t kIters = 10'000'000;  // 16 FMAs x 16 lanes x 2 flops each
  const double s = best_seconds([&] { fma_loop(kIters); });
  return double(kIters) * 16 * 16 * 2 / s / 1e9;
}

double probe_dpbf16_gflops() {
  if (!kernels::detect_cpu().avx512_bf16) return 0;
  constexpr int64_t kIters = 10'000'000;  // 16 vdpbf16ps x 16 lanes x 2 pairs x 2 flops each
  const double s = best_seconds([&] { dpbf16_loop(kIters); });
  return double(kIters) * 16 * 16 * 4 / s / 1e9;
}

void parse_isa_flag(int* argc, char** argv) {
  int out = 1;
  for (int i = 1; i < *argc; ++i) {
    const std::string_view arg = argv[i];
    if (arg.rfind("--isa=", 0) == 0) {
      const auto isa = kernels::isa_from_name(arg.substr(6));
      if (!isa) fail("--isa: unknown ISA '", arg.substr(6), "' (portable, avx2, avx512, avx512bf16, amx)");
      set_forced_isa(isa);
    } else {
      argv[out++] = argv[i];
    }
  }
  *argc = out;
  argv[out] = nullptr;
}

}  // namespace wam::bench
