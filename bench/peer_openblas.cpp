// OpenBLAS peer: cblas_sgemm (fp32) and, where this OpenBLAS has it, cblas_sbgemm (bf16 inputs, fp32 output),
// both as C = A . W^T with W [n, k] row-major (NoTrans, Trans: how a Linear layer calls it). OpenBLAS packs
// its operands inside every call; the bf16 operands are converted once, outside the loop. Threads:
// openblas_set_num_threads. OpenBLAS picks its kernel from the CPU or from OPENBLAS_CORETYPE (info() says which).
#include <cblas.h>

#include "bench/bench_common.h"

extern "C" char* openblas_get_corename(void);
extern "C" char* openblas_get_config(void);

namespace wam::bench {
namespace {

class OpenblasRunner final : public Runner {
 public:
  OpenblasRunner(const Problem& p, Dtype dtype, int threads) : p_(p), dtype_(dtype), threads_(threads), c_(size_t(p.m * p.n)) {
    if (dtype == Dtype::bf16) {
      a16_.resize(p.a.size());
      w16_.resize(p.w->size());
      round_bf16(p.a.data(), a16_.data(), a16_.size());
      round_bf16(p.w->data(), w16_.data(), w16_.size());
    }
  }
  void prepare() override { openblas_set_num_threads(threads_); }
  void run(int) override {
    const blasint m = blasint(p_.m), n = blasint(p_.n), k = blasint(p_.k);
    if (dtype_ == Dtype::f32) {
      cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, m, n, k, 1.0f, p_.a.data(), k, p_.w->data(), k, 0.0f,
                  c_.data(), n);
    } else {
#ifdef WAM_BENCH_OPENBLAS_SBGEMM
      cblas_sbgemm(CblasRowMajor, CblasNoTrans, CblasTrans, m, n, k, 1.0f, a16_.data(), k, w16_.data(), k, 0.0f,
                   c_.data(), n);
#endif
    }
  }
  const float* c() const override { return c_.data(); }
  std::string info() const override {
    return std::string(dtype_ == Dtype::f32 ? "cblas_sgemm " : "cblas_sbgemm ") + openblas_get_corename();
  }
  size_t weight_bytes() const override { return p_.w->size() * (dtype_ == Dtype::f32 ? 4 : 2); }

 private:
  const Problem& p_;
  Dtype dtype_;
  int threads_;
  std::vector<float> c_;
  std::vector<uint16_t> a16_, w16_;
};

}  // namespace

std::unique_ptr<Runner> make_openblas(const Problem& p, Dtype dtype, int threads, std::string* why) {
#ifndef WAM_BENCH_OPENBLAS_SBGEMM
  if (dtype == Dtype::bf16) {
    *why = "this OpenBLAS has no cblas_sbgemm";
    return nullptr;
  }
#endif
  (void)why;
  return std::make_unique<OpenblasRunner>(p, dtype, threads);
}

}  // namespace wam::bench
