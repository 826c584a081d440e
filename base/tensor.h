// The engine's one tensor type: a dtype, a shape and bytes that are either owned by the tensor or borrowed
// from something kept alive alongside it (a read-only memory map of a safetensors file). Copying a Tensor
// shares the bytes; nothing here copies tensor data unless asked (clone, to_f32).
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "base/dtype.h"

namespace wam {

using Shape = std::vector<int64_t>;

// Element count with overflow and negative-dimension checks; throws wam::Error naming `what`.
int64_t checked_numel(const Shape& shape, const std::string& what);
int64_t numel(const Shape& shape);  // for shapes already validated
std::string shape_str(const Shape& shape);  // "[32, 14]"

class Tensor {
 public:
  Tensor() = default;

  // A new zero-filled tensor that owns its bytes.
  static Tensor zeros(DType dtype, Shape shape);
  // A read-only view of `data`, valid while `owner` lives (e.g. a memory map).
  static Tensor borrow(DType dtype, Shape shape, const void* data, std::shared_ptr<const void> owner);
  // An owned F32 tensor holding `values` (numel(shape) of them).
  static Tensor from_f32(Shape shape, const std::vector<float>& values);

  DType dtype() const { return dtype_; }
  const Shape& shape() const { return shape_; }
  int rank() const { return static_cast<int>(shape_.size()); }
  int64_t dim(int axis) const { return shape_.at(static_cast<size_t>(axis)); }
  int64_t numel() const { return wam::numel(shape_); }
  size_t nbytes() const { return static_cast<size_t>(numel()) * dtype_size(dtype_); }
  bool defined() const { return data_ != nullptr || (owner_ != nullptr); }
  bool writable() const { return writable_; }

  const void* data() const { return data_; }
  void* mutable_data();  // throws wam::Error on a borrowed (read-only) tensor
  template <class T>
  const T* data_as() const { return static_cast<const T*>(data_); }
  template <class T>
  T* mutable_data_as() { return static_cast<T*>(mutable_data()); }

  Tensor clone() const;                   // an owned copy
  std::vector<float> to_f32() const;      // any float dtype widened to float (throws for integer dtypes)
  std::vector<double> to_f64() const;     // likewise, widened to double
  Tensor reshaped(Shape shape) const;     // same bytes, new shape of equal numel

 private:
  DType dtype_ = DType::F32;
  Shape shape_;
  const void* data_ = nullptr;
  std::shared_ptr<const void> owner_;
  bool writable_ = false;
};

using TensorMap = std::map<std::string, Tensor>;

}  // namespace wam
