// Eigen peer (fp32 only): row-major Eigen::Matrix, C.noalias() = A * W^T, with W [n, k] row-major as stored.
// This translation unit is compiled with -march=native (Eigen's kernels are templates instantiated here) and
// OpenMP; threads: Eigen::setNbThreads.
#include <Eigen/Core>

#include "bench/bench_common.h"

namespace wam::bench {
namespace {

using RowMatrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

class EigenRunner final : public Runner {
 public:
  EigenRunner(const Problem& p, int threads)
      : threads_(threads),
        a_(Eigen::Map<const RowMatrix>(p.a.data(), p.m, p.k)),
        w_(Eigen::Map<const RowMatrix>(p.w->data(), p.n, p.k)),
        c_(p.m, p.n) {}
  void prepare() override { Eigen::setNbThreads(threads_); }
  void run(int) override { c_.noalias() = a_ * w_.transpose(); }
  const float* c() const override { return c_.data(); }
  std::string info() const override { return std::string("Eigen ") + Eigen::SimdInstructionSetsInUse(); }
  size_t weight_bytes() const override { return size_t(w_.size()) * 4; }

 private:
  int threads_;
  RowMatrix a_, w_, c_;
};

}  // namespace

std::unique_ptr<Runner> make_eigen(const Problem& p, Dtype dtype, int threads, std::string* why) {
  if (dtype != Dtype::f32) {
    *why = "Eigen: fp32 only";
    return nullptr;
  }
  return std::make_unique<EigenRunner>(p, threads);
}

}  // namespace wam::bench
