// The offline labels of the risk-benefit scheduler (paper Sec. "Self-Aware Risk-Benefit Prediction",
// eq:teacher_risk_statistics and eq:budget_benefit; docs/labels.md). For one sample (a call's inputs and its
// initial noise x_1):
//   1. the preview u_pre = u(x_1, 1, 0) and its hidden state, and from them the scheduler's input features,
//      computed by the builder's features graph (graph/builders/fastwam.h): the ops of the scheduler graph's
//      front, which both executors run with the same loops, so they are the runtime's features bit for bit;
//   2. the teacher integrated from x_1 by the reference solver: N Euler steps on the model's schedule
//      (s_j = sigma of u_j = 1 - j/N), v_j = v(X_j, s_j), X_{j+1} = X_j - (s_j - s_{j+1}) v_j. Its trajectory
//      between grid points is the solver's own piecewise-linear path X(t) = X_j - (s_j - t) v_j;
//   3. kappa_dir = mean_j [1 - cos(v_{j+1}, v_j)], kappa_rel = mean_j RMS(v_{j+1} - v_j) / max(RMS(v_j), eps)
//      over the N - 1 consecutive pairs, per modality over its valid coordinates;
//   4. for each budget K of the config, with t_i its schedule: the deployment path (runtime/policy.h: the
//      preview, the recycled state x~_{t1} = t1 x_1 + (1 - t1) x0_hat, then K - 1 flow-map updates), the teacher
//      restarted once from x~_{t1} (the same solver on t1 and the grid points below it), and
//        S_K = sum_i w_i psi(v_exec_i, v_rec_i),  w_i = 2^-i / sum_{j<K} 2^-j,
//      with v_exec_0 = u_pre, v_rec_0 = (x_1 - X(t1)) / (1 - t1) on the original trajectory (K = 1: t1 = 0, the
//      teacher's endpoint), and for i >= 1 v_exec_i = u(x~_{t_i}, t_i, t_{i+1}), v_rec_i = (x~_{t_i} -
//      Y(t_{i+1})) / (t_i - t_{i+1}) on the restarted trajectory Y;
//      psi(p, q) = (1 + cos(p, q)) / 4 + exp(-2 RMS(p - q) / max(RMS(p) + RMS(q), eps)) / 2.
// Statistics are accumulated in double; cos(p, q) = p.q / max(|p| |q|, eps), clamped to [-1, 1].
#pragma once

#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <vector>

#include "graph/builders/fastwam.h"
#include "importer/export.h"
#include "runtime/call_io.h"
#include "runtime/denoiser.h"
#include "runtime/engine_runner.h"

namespace wam {

struct LabelOptions {
  int reference_steps = 50;  // N, the reference solver's Euler steps from 1 to 0 (at least 2)
  double epsilon = 1e-8;     // the safeguard of the ratios and cosines
};

// The teacher of a labelling run: the base model's instantaneous velocity v(x, t) [H, A], on the context of
// the inputs of its last prologue(). The student is the model's own Denoiser (runtime/denoiser.h), the one a
// policy call runs.
class Teacher {
 public:
  virtual ~Teacher() = default;
  virtual void prologue(const CallInputs& inputs) = 0;
  virtual void velocity(const float* x, double t, float* v) = 0;
};

// The two halves a labelling run needs, and what owns them.
struct LabelModel {
  std::unique_ptr<Denoiser> student;
  std::unique_ptr<Teacher> teacher;
};

// A bundle on the engine: an EngineSession (its step plans) and its teacher plans (throws wam::Error naming
// --keep-lora for a bundle without them). On a teacher-only bundle both are the base model, and budget K's
// path is the teacher's own K-step Euler call.
LabelModel engine_label_model(std::shared_ptr<const EngineModel> model);
// An export on the reference executor: its student graphs and its teacher graphs.
LabelModel reference_label_model(const Export& model);

// One sample's labels. M = the modalities (fastwam_modalities()), B = the config's budgets.
struct SampleLabels {
  std::vector<std::vector<float>> features;  // per feature group (fastwam_feature_groups' order)
  std::vector<double> kappa_dir, kappa_rel;  // [M]
  std::vector<double> benefit;               // [B, M]
  int64_t student_evaluations = 0, teacher_evaluations = 0;
};

class Labeller {
 public:
  // Checks that the model can be labelled: fastwam's modalities, every budget's path compiled, N >= 2.
  Labeller(Denoiser& student, Teacher& teacher, const LabelOptions& options);
  SampleLabels label(const CallInputs& inputs);

  const std::vector<std::pair<std::string, int64_t>>& feature_groups() const { return groups_; }
  const std::vector<std::string>& modalities() const { return modalities_; }
  const std::vector<double>& reference_grid() const { return grid_; }  // s_0 = 1 > ... > s_N = 0

 private:
  Denoiser& student_;
  Teacher& teacher_;
  LabelOptions options_;
  std::vector<std::pair<std::string, int64_t>> groups_;
  std::vector<std::string> modalities_;
  std::vector<double> grid_;
  Graph features_{"features"};
};

// The formulas, in double. `eps` guards the denominators.
double label_cosine(std::span<const double> p, std::span<const double> q, double eps);
double label_rms(std::span<const double> p);
double label_psi(std::span<const double> p, std::span<const double> q, double eps);
// eq:teacher_risk_statistics over velocities v_1..v_N (each of one modality's coordinates): {dir, rel}.
std::pair<double, double> risk_statistics(const std::vector<std::vector<double>>& velocities, double eps);
// w_i = 2^-i / sum_{j<K} 2^-j, i = 0..K-1.
std::vector<double> benefit_weights(int budget);

}  // namespace wam
