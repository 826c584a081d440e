// What the kernel benchmarks share: the problem data, the engine side ("ours"), the peer interface, a spot
// check of every implementation's output against a double-precision dot product, and the clock/FMA probes.
//
// Benchmark names are label paths that scripts/bench-kernels parses:
//   gemm/m:32/k:1024/n:3072/dtype:f32/threads:2/impl:ours
//   gemm_cold/m:32/k:1024/n:3072/dtype:bf16/threads:1/impl:ours
//   attention/tq:32/tk:152/heads:24/d:128/threads:1/impl:ours
//   attention_cold/tq:32/tk:152/heads:24/d:128/threads:1/impl:ours
//   probe/clock , probe/fma_f32 , probe/dpbf16
#pragma once

#include <benchmark/benchmark.h>

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "engine/thread_pool.h"
#include "kernels/kernels.h"

namespace wam::bench {

enum class Dtype { f32, bf16 };
inline const char* dtype_name(Dtype d) { return d == Dtype::f32 ? "f32" : "bf16"; }

// A GEMM problem C[m, n] = A[m, k] . W^T with W [n, k] row-major (the PyTorch Linear layout), random data.
// For bf16, A and W are what the implementation is given in fp32; it rounds them (ours rounds A itself).
struct Problem {
  int64_t m = 0, k = 0, n = 0;
  std::vector<float> a;  // [m, k]
  const std::vector<float>* w = nullptr;  // [n, k], shared between problems of the same k x n
};
Problem make_problem(int64_t m, int64_t k, int64_t n);

// Spot check: max over sampled elements of |c - ref| / (sum |a w| + tiny), ref in double from the (bf16-rounded
// when dtype is bf16) inputs. An implementation passes at <= 1e-3 (fp32 accumulation of exact products).
double check_error(const Problem& p, Dtype dtype, const float* c, int64_t ldc);

// One implementation's prepared GEMM. prepare() sets the implementation's threads (called at the start of every
// benchmark run, outside the timed loop); run(copy) computes C, reading weight copy `copy` (0 unless the runner
// was made with copies > 1, for the cold-weights variant).
class Runner {
 public:
  virtual ~Runner() = default;
  virtual void prepare() = 0;
  virtual void run(int copy) = 0;
  virtual const float* c() const = 0;
  virtual std::string info() const = 0;  // the kernel / primitive implementation that runs
  virtual size_t weight_bytes() const = 0;  // bytes of one (packed) weight copy
};

// Ours: kernel_table(chosen ISA) f32_gemm / bf16_gemm, weights packed once, columns split over ThreadPool.
std::unique_ptr<Runner> make_ours(const Problem& p, Dtype dtype, int threads, int copies);
kernels::Isa ours_isa();                   // from --isa=NAME, else WAM_ISA, else the best (choose_isa)
void set_forced_isa(std::optional<kernels::Isa> isa);
ThreadPool& pool(int threads);             // one pool per thread count, created on first use

// Peers: each returns null when this build lacks it or it cannot run `dtype` on this CPU; *why says why.
std::unique_ptr<Runner> make_onednn(const Problem& p, Dtype dtype, int threads, int copies, std::string* why);
std::unique_ptr<Runner> make_openblas(const Problem& p, Dtype dtype, int threads, std::string* why);
std::unique_ptr<Runner> make_eigen(const Problem& p, Dtype dtype, int threads, std::string* why);

// Round to bf16 (nearest even) and back.
void round_bf16(const float* x, uint16_t* out, size_t count);

// Probes (single thread): a dependent chain of integer adds (1 cycle each) gives the core clock; a loop of 16
// independent zmm FMAs (or vdpbf16ps) gives the achieved fp32 FMA (bf16 dot) rate.
double probe_clock_ghz();
double probe_fma_gflops();
double probe_dpbf16_gflops();  // 0 if the CPU has no AVX512_BF16

// Strips --isa=NAME from argv (the benchmark library rejects unknown flags); throws on an unknown name.
void parse_isa_flag(int* argc, char** argv);

}  // namespace wam::bench
