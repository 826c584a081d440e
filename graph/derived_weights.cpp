#include "graph/derived_weights.h"

#include <algorithm>

#include "base/error.h"

namespace wam {

void DerivedWeights::add(const std::string& name, Recipe recipe) {
  if (recipe.shape.empty()) fail("derived weight '", name, "': a recipe needs a shape of rank 1 or more");
  if (!recipes_.emplace(name, std::move(recipe)).second) fail("derived weight '", name, "' has a recipe already");
}

const DerivedWeights::Recipe& DerivedWeights::recipe(const std::string& name) const {
  auto it = recipes_.find(name);
  if (it == recipes_.end()) fail("no derived weight '", name, "'");
  return it->second;
}

Tensor DerivedWeights::resolve(const std::string& name, const TensorMap& base) const {
  if (auto it = recipes_.find(name); it != recipes_.end()) return resolve_rows(name, base, 0, it->second.shape[0]);
  auto b = base.find(name);
  if (b == base.end()) fail("weight '", name, "' is neither given nor derived");
  return b->second;
}

Tensor DerivedWeights::resolve_rows(const std::string& name, const TensorMap& base, int64_t begin, int64_t end) const {
  auto it = recipes_.find(name);
  const Tensor* given = nullptr;
  if (it == recipes_.end()) {
    auto b = base.find(name);
    if (b == base.end()) fail("weight '", name, "' is neither given nor derived");
    given = &b->second;
  }
  const Shape& whole = given ? given->shape() : it->second.shape;
  if (whole.empty() || begin < 0 || begin > end || end > whole[0])
    fail("weight '", name, "' ", shape_str(whole), ": no rows [", begin, ", ", end, ")");
  Shape shape = whole;
  shape[0] = end - begin;
  if (given) {  // a view of the given tensor's rows, which it keeps alive
    const Tensor& t = *given;
    if (begin == 0 && end == whole[0]) return t;
    const size_t row_bytes = t.nbytes() / size_t(whole[0]);
    auto owner = std::make_shared<Tensor>(t);
    return Tensor::borrow(t.dtype(), shape, static_cast<const std::byte*>(t.data()) + size_t(begin) * row_bytes, owner);
  }
  const Recipe& r = it->second;
  Tensor t = r.compute(
      [&](const std::string& read, int64_t b, int64_t e) {
        if (std::find(r.reads.begin(), r.reads.end(), read) == r.reads.end())
          fail("derived weight '", name, "' reads '", read, "', which its recipe does not name");
        return resolve_rows(read, base, b, e);
      },
      begin, end);
  if (t.shape() != shape)
    fail("derived weight '", name, "': rows [", begin, ", ", end, ") came out ", shape_str(t.shape()), ", expected ", shape_str(shape));
  // The count lives in the bytes' owner: it drops when the last copy of the returned tensor goes.
  struct Counted {
    Counted(Tensor t, std::shared_ptr<Counter> c) : tensor(std::move(t)), counter(std::move(c)) {
      const int64_t live = ++counter->live;
      for (int64_t peak = counter->peak; live > peak && !counter->peak.compare_exchange_weak(peak, live);) {
      }
    }
    Counted(const Counted&) = delete;
    Counted& operator=(const Counted&) = delete;
    ~Counted() { --counter->live; }
    Tensor tensor;
    std::shared_ptr<Counter> counter;
  };
  auto owner = std::make_shared<Counted>(std::move(t), counter_);
  const Tensor& held = owner->tensor;
  return Tensor::borrow(held.dtype(), held.shape(), held.data(), std::shared_ptr<const void>(owner, held.data()));
}

TensorMap DerivedWeights::resolve_all(const std::set<std::string>& names, const TensorMap& base) const {
  TensorMap out;
  for (const std::string& name : names) out[name] = resolve(name, base);
  return out;
}

DerivedWeights DerivedWeights::needed_by(const std::set<std::string>& names, std::set<std::string>& base_names) const {
  DerivedWeights out;
  out.counter_ = counter_;
  std::vector<std::string> todo(names.begin(), names.end());
  while (!todo.empty()) {
    const std::string name = std::move(todo.back());
    todo.pop_back();
    auto it = recipes_.find(name);
    if (it == recipes_.end()) {
      base_names.insert(name);
      continue;
    }
    if (!out.recipes_.emplace(name, it->second).second) continue;
    todo.insert(todo.end(), it->second.reads.begin(), it->second.reads.end());
  }
  return out;
}

}  // namespace wam
