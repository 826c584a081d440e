// oneDNN peer: a matmul primitive with weights in format_tag::any (the layout oneDNN prefers for this shape
// and thread count), the weights reordered into it once, outside the timed loop ("prepacked"). fp32: src, weights
// and dst fp32. bf16: src and weights bf16, dst fp32; converting A to bf16 is done once, outside the loop (ours
// converts A inside its call). Threads: oneDNN's OpenMP runtime, omp_set_num_threads.
#include <omp.h>

#include <oneapi/dnnl/dnnl.hpp>
#include <cstring>
#include <unordered_map>

#include "bench/bench_common.h"

namespace wam::bench {
namespace {

using dnnl::memory;
using tag = memory::format_tag;
using dt = memory::data_type;

class OnednnRunner final : public Runner {
 public:
  OnednnRunner(const Problem& p, Dtype dtype, int threads, int copies)
      : threads_(threads), engine_(dnnl::engine::kind::cpu, 0), stream_(engine_) {
    omp_set_num_threads(threads);
    const dt wdt = dtype == Dtype::f32 ? dt::f32 : dt::bf16;
    const memory::desc src_md({p.m, p.k}, wdt, tag::ab);
    const memory::desc wei_md({p.k, p.n}, wdt, tag::any);
    const memory::desc dst_md({p.m, p.n}, dt::f32, tag::ab);
    pd_ = dnnl::matmul::primitive_desc(dnnl::matmul::desc(src_md, wei_md, dst_md), engine_);
    prim_ = dnnl::matmul(pd_);

    // W [n, k] row-major is the [k, n] weights matrix in format ba; the reorder also converts to bf16.
    memory user_w({{p.k, p.n}, dt::f32, tag::ba}, engine_, const_cast<float*>(p.w->data()));
    memory user_a({{p.m, p.k}, dt::f32, tag::ab}, engine_, const_cast<float*>(p.a.data()));
    src_ = memory(pd_.src_desc(), engine_);
    dnnl::reorder(user_a, src_).execute(stream_, user_a, src_);
    weights_ = reordered_weights(p, dtype, copies, user_w);
    dst_ = memory(pd_.dst_desc(), engine_);
    for (auto& w : *weights_) args_.push_back({{DNNL_ARG_SRC, src_}, {DNNL_ARG_WEIGHTS, w}, {DNNL_ARG_DST, dst_}});
  }
  void prepare() override { omp_set_num_threads(threads_); }
  void run(int copy) override {
    prim_.execute(stream_, args_[size_t(copy)]);
    stream_.wait();
  }
  const float* c() const override { return static_cast<const float*>(dst_.get_data_handle()); }
  std::string info() const override { return pd_.impl_info_str(); }
  size_t weight_bytes() const override { return pd_.weights_desc().get_size(); }

 private:
  // The weight reordered into the primitive's layout, and for the cold variant further copies of it (copied,
  // not reordered again: the same bytes). Shared between runners whose primitives chose the same layout.
  std::shared_ptr<std::vector<memory>> reordered_weights(const Problem& p, Dtype dtype, int copies, memory& user_w) {
    struct Entry {
      int64_t k, n;
      Dtype dtype;
      int copies;
      memory::desc desc;
      std::shared_ptr<std::vector<memory>> weights;
    };
    static std::vector<Entry> cache;
    for (const Entry& e : cache)
      if (e.k == p.k && e.n == p.n && e.dtype == dtype && e.copies == copies && e.desc == pd_.weights_desc())
        return e.weights;
    auto weights = std::make_shared<std::vector<memory>>();
    weights->emplace_back(pd_.weights_desc(), engine_);
    dnnl::reorder(user_w, weights->back()).execute(stream_, user_w, weights->back());
    stream_.wait();
    const size_t bytes = pd_.weights_desc().get_size();
    for (int i = 1; i < copies; ++i) {
      weights->emplace_back(pd_.weights_desc(), engine_);
      std::memcpy(weights->back().get_data_handle(), weights->front().get_data_handle(), bytes);
    }
    cache.push_back({p.k, p.n, dtype, copies, pd_.weights_desc(), weights});
    return weights;
  }

  int threads_;
  dnnl::engine engine_;
  dnnl::stream stream_;
  dnnl::matmul::primitive_desc pd_;
  dnnl::matmul prim_;
  memory src_, dst_;
  std::shared_ptr<std::vector<memory>> weights_;
  std::vector<std::unordered_map<int, memory>> args_;
};

}  // namespace

std::unique_ptr<Runner> make_onednn(const Problem& p, Dtype dtype, int threads, int copies, std::string* why) {
  try {
    auto r = std::make_unique<OnednnRunner>(p, dtype, threads, copies);
    if (dtype == Dtype::bf16 && r->info().rfind("ref", 0) == 0) {
      *why = "oneDNN has only its reference bf16 matmul on this CPU (" + r->info() + ")";
      return nullptr;
    }
    return r;
  } catch (const dnnl::error& e) {
    *why = std::string("oneDNN: ") + e.what();
    return nullptr;
  }
}

}  // namespace wam::bench
