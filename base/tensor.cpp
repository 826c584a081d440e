#include "base/tensor.h"

#include <cstring>
#include <limits>

#include "base/error.h"

namespace wam {

int64_t checked_numel(const Shape& shape, const std::string& what) {
  int64_t count = 1;
  for (int64_t d : shape) {
    if (d < 0) fail(what, ": negative dimension in shape ", shape_str(shape));
    if (d != 0 && count > std::numeric_limits<int64_t>::max() / d)
      fail(what, ": element count of shape ", shape_str(shape), " overflows 64 bits");
    count *= d;
  }
  return count;
}

int64_t numel(const Shape& shape) {
  int64_t count = 1;
  for (int64_t d : shape) count *= d;
  return count;
}

std::string shape_str(const Shape& shape) {
  std::string text = "[";
  for (size_t i = 0; i < shape.size(); ++i) text += (i ? ", " : "") + std::to_string(shape[i]);
  return text + "]";
}

Tensor Tensor::zeros(DType dtype, Shape shape) {
  Tensor t;
  t.dtype_ = dtype;
  t.shape_ = std::move(shape);
  const size_t bytes = static_cast<size_t>(checked_numel(t.shape_, "tensor")) * dtype_size(dtype);
  // One extra byte keeps data() non-null for zero-size tensors, so defined() stays true.
  auto storage = std::shared_ptr<std::byte[]>(new std::byte[bytes + 1]());
  t.data_ = storage.get();
  t.owner_ = std::shared_ptr<const void>(storage, storage.get());
  t.writable_ = true;
  return t;
}

Tensor Tensor::borrow(DType dtype, Shape shape, const void* data, std::shared_ptr<const void> owner) {
  Tensor t;
  t.dtype_ = dtype;
  t.shape_ = std::move(shape);
  t.data_ = data;
  t.owner_ = std::move(owner);
  t.writable_ = false;
  return t;
}

Tensor Tensor::from_f32(Shape shape, const std::vector<float>& values) {
  Tensor t = zeros(DType::F32, std::move(shape));
  if (static_cast<size_t>(t.numel()) != values.size())
    fail("tensor of shape ", shape_str(t.shape_), " given ", values.size(), " values");
  if (!values.empty()) std::memcpy(t.mutable_data(), values.data(), values.size() * sizeof(float));  // an empty vector's data() may be null
  return t;
}

void* Tensor::mutable_data() {
  if (!writable_) fail("tensor is read-only (borrowed from a mapped file)");
  return const_cast<void*>(data_);
}

Tensor Tensor::clone() const {
  Tensor t = zeros(dtype_, shape_);
  if (nbytes()) std::memcpy(t.mutable_data(), data_, nbytes());
  return t;
}

template <class Out>
static std::vector<Out> widen(const Tensor& t) {
  const int64_t count = t.numel();
  std::vector<Out> out(static_cast<size_t>(count));
  switch (t.dtype()) {
    case DType::F32: {
      const float* p = t.data_as<float>();
      for (int64_t i = 0; i < count; ++i) out[i] = static_cast<Out>(p[i]);
      break;
    }
    case DType::F64: {
      const double* p = t.data_as<double>();
      for (int64_t i = 0; i < count; ++i) out[i] = static_cast<Out>(p[i]);
      break;
    }
    case DType::BF16: {
      const uint16_t* p = t.data_as<uint16_t>();
      for (int64_t i = 0; i < count; ++i) out[i] = static_cast<Out>(bf16_to_f32(p[i]));
      break;
    }
    case DType::F16: {
      const uint16_t* p = t.data_as<uint16_t>();
      for (int64_t i = 0; i < count; ++i) out[i] = static_cast<Out>(f16_to_f32(p[i]));
      break;
    }
    default:
      fail("expected a floating-point tensor, got ", dtype_name(t.dtype()));
  }
  return out;
}

std::vector<float> Tensor::to_f32() const { return widen<float>(*this); }
std::vector<double> Tensor::to_f64() const { return widen<double>(*this); }

Tensor Tensor::reshaped(Shape shape) const {
  if (wam::numel(shape) != numel())
    fail("cannot reshape ", shape_str(shape_), " to ", shape_str(shape));
  Tensor t = *this;
  t.shape_ = std::move(shape);
  return t;
}

}  // namespace wam
