// AnyStep+Gate, the paper's training-free gating baseline (appendix "Training-free gating baseline"): from the
// one-step probe action and the last three camera frames, a budget N for the rerun. The policy loop (probe,
// this, rerun with N steps from the same noise) lives with the other policies; this file is the metrics only.
//
// Action coordination, from the probe action q [H, A] in robot units (row t = q_t), for each arm (joint list):
//   p_{t,j} = |q_{t+1,j} - q_{t,j}| / (sum_{k in arm} |q_{t+1,k} - q_{t,k}| + eps)     t = 0 .. H-2
//   c_t     = sum_{j in arm} |p_{t+1,j} - p_{t,j}|                                  t = 0 .. H-3
//   C_raw   = max over arms of Q_0.9(c)                                             (needs H >= 3)
// Visual irregularity, from frames [3, h, w, 3] U8 (oldest first: I_{t-2}, I_{t-1}, I_t; h, w >= 4):
//   D(a, b) = Q_0.9 of the 16 per-patch mean absolute differences (over pixels and the 3 channels) on a 4 x 4
//             grid; patch row i covers rows [floor(i h / 4), floor((i+1) h / 4)), columns likewise
//   V_raw   = |D(I_{t-1}, I_t) - D(I_{t-2}, I_{t-1})| / (0.5 (D(I_{t-1}, I_t) + D(I_{t-2}, I_{t-1})) + eps)
// Budget, through the frozen ECDFs F(x) = #{samples <= x} / n of GateStats (stats.json's "gate"):
//   C = F_C(C_raw), V = 1 - F_V(V_raw), S_CV = (C + V) / 2, u = F_CV(S_CV), N = min(K, floor(K u^gamma) + 1).
// eps = 1e-6 in both metrics; Q_q is numpy's default quantile (linear interpolation between order statistics:
// position q (n - 1) in the sorted values). Differences are taken in double from the float / U8 inputs.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <vector>

#include "importer/export.h"

namespace wam {

constexpr double kGateEpsilon = 1e-6;
constexpr double kGateQuantile = 0.9;
constexpr int kGateGrid = 4;  // patches per side

struct GateDecision {
  double coordination_raw = 0;  // C_raw
  double visual_raw = 0;        // V_raw
  double coordination = 0;      // C = F_C(C_raw)
  double visual = 0;            // V = 1 - F_V(V_raw)
  double combined = 0;          // S_CV = (C + V) / 2
  double u = 0;                 // F_CV(S_CV)
  int budget = 1;               // N
};

// Q_q of `values[0..count)` with linear interpolation (numpy's default); sorts the values in place.
double quantile_linear(double* values, size_t count, double q);
// F(x) = #{samples <= x} / n over non-empty `samples` (any order).
double ecdf(const std::vector<double>& samples, double x);
// N = min(K, floor(K u^gamma) + 1) for u in [0, 1]: 1 at u = 0, K at u = 1.
int gate_budget(double u, int max_budget, double gamma);
// The ECDF stage: C, V, S_CV, u and N from the two raw metrics.
GateDecision gate_decide(double coordination_raw, double visual_raw, const GateStats& stats);

// The metrics with their scratch: after the first call, calls with the same horizon, arms and frame size do
// not touch the heap. Caller memory is wrapped, never copied. Not thread-safe: one per session.
class GateMetric {
 public:
  GateMetric();
  ~GateMetric();
  GateMetric(GateMetric&&) noexcept;
  GateMetric& operator=(GateMetric&&) noexcept;

  // Q_0.9(c) of one arm of the probe action [horizon, action_dim] (row-major).
  double arm_coordination(const float* probe_action, int64_t horizon, int64_t action_dim, const std::vector<int>& arm);
  // C_raw: the largest arm_coordination over `arms`.
  double coordination_raw(const float* probe_action, int64_t horizon, int64_t action_dim,
                          const std::vector<std::vector<int>>& arms);
  // The 16 patch means of |a - b| for two [height, width, 3] U8 images, row-major over the grid (i * 4 + j).
  std::array<double, kGateGrid * kGateGrid> patch_mean_differences(const uint8_t* a, const uint8_t* b, int64_t height,
                                                                    int64_t width);
  // D(a, b) = Q_0.9 of patch_mean_differences(a, b).
  double patch_difference(const uint8_t* a, const uint8_t* b, int64_t height, int64_t width);
  // V_raw of frames [3, height, width, 3] U8, oldest first.
  double visual_raw(const uint8_t* frames, int64_t height, int64_t width);

  // The whole gate: both metrics, then gate_decide. Checks `stats` against action_dim first (check_gate_stats).
  GateDecision evaluate(const float* probe_action, int64_t horizon, int64_t action_dim, const uint8_t* frames,
                        int64_t height, int64_t width, const GateStats& stats);

 private:
  struct Scratch;  // OpenCV's matrices stay out of this header
  std::unique_ptr<Scratch> scratch_;
};

}  // namespace wam
