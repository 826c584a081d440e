// Weights the compiler derives from others (a LoRA-fused projection W + s·B·A, a merged q/k/v projection),
// kept as recipes and computed only when something reads them. At real size their fp32 copies would be
// several times the memory of the model (`full`: 6 B parameters), so nothing holds them all: the bundle
// writer resolves one, a block of rows at a time, packs it and drops it. A recipe names the weights it reads
// (the given ones or other derived ones) and computes any block of its rows (along the first axis) from
// those reads' rows, through a resolver; `resolve` computes a derived weight afresh at every call (nothing is
// cached), so what is alive is exactly what callers hold.
#pragma once

#include <atomic>
#include <functional>
#include <map>
#include <memory>
#include <set>
#include <string>
#include <vector>

#include "base/tensor.h"

namespace wam {

class DerivedWeights {
 public:
  // Rows [begin, end) of weight `name` (along its first axis).
  using Resolver = std::function<Tensor(const std::string& name, int64_t begin, int64_t end)>;
  struct Recipe {
    Shape shape;                     // of the whole tensor (rank 1 or more)
    std::vector<std::string> reads;  // the weights `compute` resolves
    // Rows [begin, end) of the tensor: row i must be the same whatever block it is computed in.
    std::function<Tensor(const Resolver& get, int64_t begin, int64_t end)> compute;
  };

  // Registers `name`'s recipe; a name is derived once (a second recipe for it is an error).
  void add(const std::string& name, Recipe recipe);
  bool contains(const std::string& name) const { return recipes_.count(name) != 0; }
  const Recipe& recipe(const std::string& name) const;
  const std::map<std::string, Recipe>& recipes() const { return recipes_; }

  // `name`'s tensor: `base`'s own, or computed by its recipe (its reads resolved the same way, recursively).
  Tensor resolve(const std::string& name, const TensorMap& base) const;
  // Its rows [begin, end): a view of a given weight's, or computed from the recipe's reads' rows.
  Tensor resolve_rows(const std::string& name, const TensorMap& base, int64_t begin, int64_t end) const;
  // `names` resolved now, the export's and the derived ones alike: for tests and small models only.
  TensorMap resolve_all(const std::set<std::string>& names, const TensorMap& base) const;

  // The recipes that resolving `names` needs (their own and, recursively, those of the derived weights they
  // read); the other names reached (the export's weights) are added to `base_names`.
  DerivedWeights needed_by(const std::set<std::string>& names, std::set<std::string>& base_names) const;

  // Derived tensors `resolve` returned that are still alive (each holds its count through its bytes'
  // owner), and the most alive at once so far. Shared with the stores made by `needed_by`.
  int64_t live_tensors() const { return counter_->live; }
  int64_t peak_live_tensors() const { return counter_->peak; }

 private:
  struct Counter {
    std::atomic<int64_t> live{0}, peak{0};
  };
  std::map<std::string, Recipe> recipes_;
  std::shared_ptr<Counter> counter_ = std::make_shared<Counter>();
};

}  // namespace wam
