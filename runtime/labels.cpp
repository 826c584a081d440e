#include "runtime/labels.h"

#include <algorithm>
#include <cmath>

#include "base/error.h"
#include "engine/reference_executor.h"
#include "graph/schedule.h"
#include "runtime/policy.h"
#include "runtime/reference_runner.h"

namespace wam {
namespace {

// Two schedule times closer than this are the same time (a budget's t_i on the reference grid: equal
// rationals give equal doubles, but a margin costs nothing).
constexpr double kSameTime = 1e-12;

std::vector<double> widen(const float* x, size_t n) { return std::vector<double>(x, x + n); }

// A solver run: times s[0] > ... > s[n], states x[k] at s[k], velocities v[k] at (x[k], s[k]) for k < n.
struct EulerPath {
  std::vector<double> s;
  std::vector<std::vector<float>> x, v;

  // The solver's piecewise-linear trajectory at t in [s[n], s[0]]: a grid state, or x[j] - (s[j] - t) v[j]
  // on the step (s[j], s[j+1]) that holds t.
  std::vector<double> at(double t) const {
    for (size_t k = 0; k < s.size(); ++k)
      if (std::fabs(s[k] - t) <= kSameTime) return widen(x[k].data(), x[k].size());
    for (size_t j = 0; j + 1 < s.size(); ++j)
      if (s[j] > t && t > s[j + 1]) {
        std::vector<double> out(x[j].size());
        for (size_t c = 0; c < out.size(); ++c) out[c] = double(x[j][c]) - (s[j] - t) * double(v[j][c]);
        return out;
      }
    fail("labels: time ", t, " is outside the solver's run (", s.front(), " to ", s.back(), ")");
  }
};

// The teacher from `start` over `times` (descending), one Euler step per interval (runtime/policy.h's update).
EulerPath integrate_teacher(Teacher& teacher, const std::vector<float>& start, std::vector<double> times, int64_t& evaluations) {
  EulerPath path;
  path.s = std::move(times);
  path.x.push_back(start);
  for (size_t j = 0; j + 1 < path.s.size(); ++j) {
    std::vector<float> v(start.size());
    teacher.velocity(path.x[j].data(), path.s[j], v.data());
    ++evaluations;
    std::vector<float> next = path.x[j];
    flow_map_update(path.s[j], path.s[j + 1], v.data(), next.size(), next.data());
    path.v.push_back(std::move(v));
    path.x.push_back(std::move(next));
  }
  return path;
}

// (a - b) / dt, in double.
std::vector<double> average_velocity(const std::vector<double>& a, const std::vector<double>& b, double dt) {
  std::vector<double> out(a.size());
  for (size_t c = 0; c < a.size(); ++c) out[c] = (a[c] - b[c]) / dt;
  return out;
}

// The teacher plans of the student's session (they share its pool, its work arena and its context mask).
class EngineTeacher final : public Teacher {
 public:
  explicit EngineTeacher(EngineSession& session) : session_(session) {}
  void prologue(const CallInputs& inputs) override { session_.run_teacher_prologue(inputs); }
  void velocity(const float* x, double t, float* v) override {
    const ModelConfig& c = session_.config();
    const std::vector<float> out = session_.teacher_velocity(std::vector<float>(x, x + c.action.horizon * c.action.action_dim), t);
    std::copy(out.begin(), out.end(), v);
  }

 private:
  EngineSession& session_;
};

class ReferenceTeacher final : public Teacher {
 public:
  explicit ReferenceTeacher(const Export& model) : model_(model), runner_(model, true) {}
  void prologue(const CallInputs& inputs) override { context_ = runner_.prologue(inputs); }
  void velocity(const float* x, double t, float* v) override {
    const ModelConfig& c = model_.config;
    const std::vector<float> out = runner_.velocity(context_, std::vector<float>(x, x + c.action.horizon * c.action.action_dim), t, t);
    std::copy(out.begin(), out.end(), v);
  }

 private:
  const Export& model_;
  ReferenceRunner runner_;
  TensorMap context_;
};

}  // namespace

LabelModel engine_label_model(std::shared_ptr<const EngineModel> model) {
  model->teacher_step();  // names --keep-lora when the bundle has no teacher
  LabelModel m;
  auto session = std::make_unique<EngineSession>(std::move(model));
  m.teacher = std::make_unique<EngineTeacher>(*session);
  m.student = std::move(session);
  return m;
}

LabelModel reference_label_model(const Export& model) {
  return {std::make_unique<ReferenceRunner>(model, false), std::make_unique<ReferenceTeacher>(model)};
}

double label_rms(std::span<const double> p) {
  double sum = 0;
  for (double v : p) sum += v * v;
  return p.empty() ? 0.0 : std::sqrt(sum / double(p.size()));
}

double label_cosine(std::span<const double> p, std::span<const double> q, double eps) {
  double dot = 0, pp = 0, qq = 0;
  for (size_t c = 0; c < p.size(); ++c) dot += p[c] * q[c], pp += p[c] * p[c], qq += q[c] * q[c];
  return std::clamp(dot / std::max(std::sqrt(pp) * std::sqrt(qq), eps), -1.0, 1.0);
}

double label_psi(std::span<const double> p, std::span<const double> q, double eps) {
  std::vector<double> d(p.size());
  for (size_t c = 0; c < p.size(); ++c) d[c] = p[c] - q[c];
  return (1.0 + label_cosine(p, q, eps)) / 4.0 + 0.5 * std::exp(-2.0 * label_rms(d) / std::max(label_rms(p) + label_rms(q), eps));
}

std::pair<double, double> risk_statistics(const std::vector<std::vector<double>>& v, double eps) {
  if (v.size() < 2) fail("risk statistics: need at least 2 reference velocities, got ", v.size());
  double dir = 0, rel = 0;
  for (size_t j = 0; j + 1 < v.size(); ++j) {
    std::vector<double> d(v[j].size());
    for (size_t c = 0; c < d.size(); ++c) d[c] = v[j + 1][c] - v[j][c];
    dir += 1.0 - label_cosine(v[j + 1], v[j], eps);
    rel += label_rms(d) / std::max(label_rms(v[j]), eps);
  }
  const double pairs = double(v.size() - 1);
  return {dir / pairs, rel / pairs};
}

std::vector<double> benefit_weights(int budget) {
  if (budget < 1) fail("benefit weights: budget ", budget, " < 1");
  std::vector<double> w(static_cast<size_t>(budget), 0.0);
  double sum = 0;
  for (int i = 0; i < budget; ++i) sum += w[size_t(i)] = std::ldexp(1.0, -i);
  for (double& x : w) x /= sum;
  return w;
}

Labeller::Labeller(Denoiser& student, Teacher& teacher, const LabelOptions& options)
    : student_(student), teacher_(teacher), options_(options), groups_(fastwam_feature_groups(student.config())),
      modalities_(fastwam_modalities()) {
  const ModelConfig& c = student.config();
  if (options.reference_steps < 2) fail("--reference-steps: expected at least 2 (the risk statistics compare consecutive velocities), got ", options.reference_steps);
  if (!(options.epsilon > 0)) fail("labels: epsilon must be positive, got ", options.epsilon);
  if (c.has_scheduler && c.scheduler.modalities != modalities_)
    fail("config.json: scheduler.modalities: a fastwam model is labelled on its actions alone ([\"action\"]); its scheduler predicts ",
         c.scheduler.modalities.size(), " modalities");
  for (int budget : c.budgets) {
    const std::vector<double> s = schedule_sigmas(budget, c.shift);
    for (int i = 0; i < budget; ++i) {
      const double t = i == 0 ? 1.0 : s[size_t(i)], r = i == 0 ? 0.0 : s[size_t(i) + 1];  // the preview, then the updates
      if (!student.has_interval(t, r))
        fail("budget ", budget, ": its interval (", t, ", ", r, ") is not compiled in the model; labels need every budget of ",
             "config.json's (convert without --budgets)");
    }
  }
  grid_ = schedule_sigmas(options.reference_steps, c.shift);
  features_ = build_fastwam_features(c);
}

SampleLabels Labeller::label(const CallInputs& in) {
  const ModelConfig& c = student_.config();
  const size_t n = size_t(c.action.horizon * c.action.action_dim);
  const double eps = options_.epsilon;
  SampleLabels out;
  // The prologues as a policy call makes them (the state normalized first), the student's and the teacher's.
  const std::vector<float> state = normalize_state(in.state.to_f32(), student_.stats().state_mean, student_.stats().state_std);
  student_.prologue(input_views(in), state.data(), true);
  teacher_.prologue(in);

  // 1. The preview and the scheduler's features from it, on the normalized state, the text and its mask.
  const std::vector<float> x1 = in.noise.to_f32();
  std::vector<float> u_pre(n), hidden(size_t(c.action.horizon * c.action.hidden_dim)), x0_hat(n);
  student_.velocity(x1.data(), 1.0, 0.0, u_pre.data(), hidden.data());
  ++out.student_evaluations;
  preview_state(x1.data(), u_pre.data(), n, x0_hat.data());
  {
    Tensor mask = Tensor::zeros(DType::U8, {c.text_len});
    fill_context_mask(input_views(in), c.text_len, false, mask.mutable_data_as<uint8_t>());
    const TensorMap features = run_reference(features_, {},
                                             {{"action_hidden", Tensor::from_f32({c.action.horizon, c.action.hidden_dim}, hidden)},
                                              {"action_velocity", Tensor::from_f32({c.action.horizon, c.action.action_dim}, u_pre)},
                                              {"state", Tensor::from_f32({c.proprio_dim}, state)},
                                              {"text", in.text},
                                              {"text_mask", mask}});
    for (const auto& [group, dim] : groups_) out.features.push_back(features.at("features." + group).to_f32());
  }

  // 2, 3. The teacher from x_1 on the reference grid, and its risk statistics.
  const EulerPath teacher = integrate_teacher(teacher_, x1, grid_, out.teacher_evaluations);
  std::vector<std::vector<double>> velocities;
  for (const std::vector<float>& v : teacher.v) velocities.push_back(widen(v.data(), v.size()));
  const auto [dir, rel] = risk_statistics(velocities, eps);
  out.kappa_dir = {dir};
  out.kappa_rel = {rel};

  // 4. Every budget's deployment path against the teacher.
  const std::vector<double> x1d = widen(x1.data(), n), u_pre_d = widen(u_pre.data(), n);
  for (int budget : c.budgets) {
    const std::vector<double> t = schedule_sigmas(budget, c.shift);
    const std::vector<double> w = benefit_weights(budget);
    double s = w[0] * label_psi(u_pre_d, average_velocity(x1d, teacher.at(t[1]), 1.0 - t[1]), eps);
    if (budget > 1) {
      std::vector<float> x(n), u(n);
      recycle_preview(t[1], x1.data(), x0_hat.data(), n, x.data());
      std::vector<double> restart_times = {t[1]};
      for (double g : grid_)
        if (g < t[1] - kSameTime) restart_times.push_back(g);
      const EulerPath restarted = integrate_teacher(teacher_, x, restart_times, out.teacher_evaluations);
      for (int i = 1; i < budget; ++i) {
        const double ti = t[size_t(i)], tr = t[size_t(i) + 1];
        student_.velocity(x.data(), ti, tr, u.data(), nullptr);
        ++out.student_evaluations;
        s += w[size_t(i)] * label_psi(widen(u.data(), n), average_velocity(widen(x.data(), n), restarted.at(tr), ti - tr), eps);
        flow_map_update(ti, tr, u.data(), n, x.data());
      }
    }
    out.benefit.push_back(s);
  }
  return out;
}

}  // namespace wam
