#include "graph/derived_weights.h"

#include <gtest/gtest.h>

#include "base/error.h"
#include "graph/passes/lora_fusion.h"

namespace wam {
namespace {

// The sum of two [2] weights, counting its computations.
DerivedWeights::Recipe sum(const std::string& a, const std::string& b, int* computed) {
  return {{2}, {a, b}, [a, b, computed](const DerivedWeights::Resolver& get, int64_t begin, int64_t end) {
            ++*computed;
            const std::vector<float> x = get(a, begin, end).to_f32(), y = get(b, begin, end).to_f32();
            std::vector<float> out(x.size());
            for (size_t i = 0; i < x.size(); ++i) out[i] = x[i] + y[i];
            return Tensor::from_f32({end - begin}, out);
          }};
}

Tensor fuse_rows(const Tensor& w, const Tensor& a, const Tensor& b) { return fuse_lora_weight(w, a, b, 0.75); }

TEST(DerivedWeights, ResolvesRecursivelyAndAfreshEachTime) {
  const TensorMap base = {{"a", Tensor::from_f32({2}, {1, 2})}, {"b", Tensor::from_f32({2}, {10, 20})}};
  DerivedWeights d;
  int ab = 0, abb = 0;
  d.add("ab", sum("a", "b", &ab));
  d.add("abb", sum("ab", "b", &abb));  // reads a derived weight
  EXPECT_EQ(d.resolve("abb", base).to_f32(), (std::vector<float>{21, 42}));
  EXPECT_EQ(d.resolve("abb", base).to_f32(), (std::vector<float>{21, 42}));
  EXPECT_EQ(ab, 2);  // nothing cached
  EXPECT_EQ(abb, 2);
  EXPECT_EQ(d.resolve("a", base).data(), base.at("a").data()) << "a given weight is the given tensor";
  EXPECT_THROW(d.resolve("missing", base), Error);
  EXPECT_THROW(d.add("ab", sum("a", "a", &ab)), Error);
}

TEST(DerivedWeights, CountsTheResolvedTensorsAlive) {
  const TensorMap base = {{"a", Tensor::from_f32({2}, {1, 2})}, {"b", Tensor::from_f32({2}, {10, 20})}};
  DerivedWeights d;
  int n = 0;
  d.add("ab", sum("a", "b", &n));
  d.add("abb", sum("ab", "b", &n));
  {
    const Tensor x = d.resolve("abb", base);  // "ab" was alive inside, and is gone
    EXPECT_EQ(d.live_tensors(), 1);
    EXPECT_EQ(d.peak_live_tensors(), 1);
    Tensor copy = x;  // a copy shares the bytes and the count
    EXPECT_EQ(d.live_tensors(), 1);
    const Tensor y = d.resolve("ab", base);
    EXPECT_EQ(d.live_tensors(), 2);
  }
  EXPECT_EQ(d.live_tensors(), 0);
  EXPECT_EQ(d.peak_live_tensors(), 2);
  const TensorMap all = d.resolve_all({"ab", "abb"}, base);
  EXPECT_EQ(d.live_tensors(), 2);
}

TEST(DerivedWeights, NeededByFollowsTheReads) {
  DerivedWeights d;
  int n = 0;
  d.add("ab", sum("a", "b", &n));
  d.add("abb", sum("ab", "b", &n));
  d.add("cd", sum("c", "d", &n));
  std::set<std::string> base;
  const DerivedWeights needed = d.needed_by({"abb", "e"}, base);
  EXPECT_EQ(needed.recipes().size(), 2u);
  EXPECT_TRUE(needed.contains("ab") && needed.contains("abb"));
  EXPECT_EQ(base, (std::set<std::string>{"a", "b", "e"}));
}

TEST(DerivedWeights, RefusesAReadItsRecipeDoesNotName) {
  const TensorMap base = {{"a", Tensor::from_f32({2}, {1, 2})}, {"b", Tensor::from_f32({2}, {10, 20})}};
  DerivedWeights d;
  d.add("x", {{2}, {"a"}, [](const DerivedWeights::Resolver& get, int64_t b, int64_t e) { return get("b", b, e); }});
  EXPECT_THROW(d.resolve("x", base), Error);
  d.add("y", {{3}, {"a"}, [](const DerivedWeights::Resolver& get, int64_t, int64_t) { return get("a", 0, 2); }});
  EXPECT_THROW(d.resolve("y", base), Error) << "the recipe's shape is checked";
  EXPECT_THROW(d.resolve_rows("a", base, 1, 3), Error);
  EXPECT_THROW(d.resolve_rows("x", base, 2, 1), Error);
}

// Rows of a merge of LoRA-fused parts are those rows of the whole, bit for bit, and a given weight's rows are
// a view of its bytes.
TEST(DerivedWeights, ResolvesAnyBlockOfRowsAsTheWholeHasThem) {
  std::vector<float> w(5 * 3), a(2 * 3), b(5 * 2), v(4 * 3);
  for (size_t i = 0; i < w.size(); ++i) w[i] = 0.1f * float(i) - 0.7f;
  for (size_t i = 0; i < a.size(); ++i) a[i] = 0.3f * float(i) + 0.05f;
  for (size_t i = 0; i < b.size(); ++i) b[i] = -0.2f * float(i) + 0.4f;
  for (size_t i = 0; i < v.size(); ++i) v[i] = 1.5f - 0.25f * float(i);
  const TensorMap base = {{"w", Tensor::from_f32({5, 3}, w)}, {"a", Tensor::from_f32({2, 3}, a)},
                          {"b", Tensor::from_f32({5, 2}, b)}, {"v", Tensor::from_f32({4, 3}, v)}};
  DerivedWeights d;
  d.add("w:fused", {{5, 3}, {"w", "a", "b"}, [](const DerivedWeights::Resolver& get, int64_t begin, int64_t end) {
                      return fuse_rows(get("w", begin, end), get("a", 0, 2), get("b", begin, end));
                    }});
  d.add("merged", {{9, 3}, {"w:fused", "v"}, [](const DerivedWeights::Resolver& get, int64_t begin, int64_t end) {
                     std::vector<float> out;
                     for (int64_t r = begin; r < end; ++r) {
                       const std::vector<float> row = r < 5 ? get("w:fused", r, r + 1).to_f32() : get("v", r - 5, r - 4).to_f32();
                       out.insert(out.end(), row.begin(), row.end());
                     }
                     return Tensor::from_f32({end - begin, 3}, out);
                   }});
  const std::vector<float> whole = d.resolve("merged", base).to_f32();
  for (int64_t begin = 0; begin <= 9; ++begin)
    for (int64_t end = begin; end <= 9; ++end) {
      const Tensor rows = d.resolve_rows("merged", base, begin, end);
      EXPECT_EQ(rows.shape(), (Shape{end - begin, 3}));
      EXPECT_EQ(rows.to_f32(), std::vector<float>(whole.begin() + begin * 3, whole.begin() + end * 3)) << begin << " " << end;
    }
  EXPECT_EQ(d.resolve_rows("v", base, 1, 3).data(), base.at("v").data_as<float>() + 3);
}

}  // namespace
}  // namespace wam
