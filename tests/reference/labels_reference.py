"""The scheduler's offline labels in float64 PyTorch, written from the paper (Sec. "Self-Aware Risk-Benefit
Prediction": eq:teacher_risk_statistics, eq:budget_benefit) and docs/labels.md, on FastWAMReference. It does
not use the engine.

label_sample(ref, inputs, n_steps, eps) -> {"features.<group>", "kappa_dir", "kappa_rel", "benefit" [B, 1]}:
- the teacher (no adapters, no interval branch, its own prologue) from x_1 by Euler on the model's N-step
  schedule; its trajectory between grid points is the Euler path's own straight segments;
- kappa_dir / kappa_rel over the N - 1 consecutive velocity pairs, over the whole action chunk;
- per budget K: the deployment path (the preview, x_{t1} = t1 x_1 + (1 - t1) x0_hat, K - 1 student updates),
  the teacher restarted from x_{t1} on t1 and the grid points below it, and S_K = sum_i w_i psi(exec_i, rec_i)
  with w_i = 2^-i / sum_j 2^-j; rec_0 = (x_1 - X(t1)) / (1 - t1) on the original trajectory (K = 1: t1 = 0),
  rec_i = (x_{t_i} - Y(t_{i+1})) / (t_i - t_{i+1}) on the restarted one;
- the scheduler's features: [mean ; RMS] over tokens of the preview's last hidden state and of its velocity,
  the normalized state, the mean of the valid text rows.
"""
import math

import torch

import fastwam_reference as fr

SAME_TIME = 1e-12


def rms(p):
    return torch.sqrt(torch.mean(p * p))


def cosine(p, q, eps):
    c = torch.sum(p * q) / max(float(torch.linalg.norm(p) * torch.linalg.norm(q)), eps)
    return min(max(float(c), -1.0), 1.0)


def psi(p, q, eps):
    return (1.0 + cosine(p, q, eps)) / 4.0 + 0.5 * math.exp(-2.0 * float(rms(p - q)) / max(float(rms(p) + rms(q)), eps))


def euler(velocity, x, times):
    """Euler over `times` (descending): states [len(times)] and velocities [len(times) - 1]."""
    xs, vs = [x], []
    for j in range(len(times) - 1):
        v = velocity(xs[-1], times[j])
        vs.append(v)
        xs.append(xs[-1] - (times[j] - times[j + 1]) * v)
    return xs, vs


def state_at(times, xs, vs, t):
    """The Euler path at t: a grid state, or the straight segment through the step that holds t."""
    for k, s in enumerate(times):
        if abs(s - t) <= SAME_TIME:
            return xs[k]
    for j in range(len(times) - 1):
        if times[j] > t > times[j + 1]:
            return xs[j] - (times[j] - t) * vs[j]
    raise ValueError(f"time {t} outside the solver's run")


def risk_statistics(vs, eps):
    pairs = len(vs) - 1
    kdir = sum(1.0 - cosine(vs[j + 1], vs[j], eps) for j in range(pairs)) / pairs
    krel = sum(float(rms(vs[j + 1] - vs[j])) / max(float(rms(vs[j])), eps) for j in range(pairs)) / pairs
    return kdir, krel


def features(hidden, u_pre, state_n, text, text_mask):
    keep = torch.as_tensor(text_mask) != 0
    text = torch.as_tensor(text, dtype=fr.DT)
    instruction = text[keep].mean(0) if bool(keep.any()) else torch.zeros(text.shape[1], dtype=fr.DT)
    summary = lambda x: torch.cat([x.mean(0), torch.sqrt((x * x).mean(0))])  # noqa: E731
    return {"features.action_hidden": summary(hidden), "features.action_velocity": summary(u_pre),
            "features.state": torch.as_tensor(state_n, dtype=fr.DT), "features.instruction": instruction}


@torch.no_grad()
def label_sample(ref, noise, text, text_mask, state, obs_latent, n_steps, eps=1e-8):
    """noise [H, A], text [L, D], text_mask [L] (nonzero valid), state [P] in robot units, obs_latent."""
    mask = (torch.as_tensor(text_mask) != 0).to(torch.uint8)
    context_mask = torch.cat([mask, torch.ones(1, dtype=torch.uint8)])
    state_n = ref.normalize_state(state)
    pro = ref.prologue(text, context_mask, state_n, obs_latent)
    pro_teacher = ref.prologue(text, context_mask, state_n, obs_latent, teacher=True)
    x1 = torch.as_tensor(noise, dtype=fr.DT)

    def student(x, t, r):
        return ref.u(x, t, r, pro)[0]

    def teacher(x, t):
        return ref.u(x, t, t, pro_teacher, teacher=True)[0]

    u_pre, hidden = ref.u(x1, 1.0, 0.0, pro)
    out = features(hidden, u_pre, state_n, text, mask)
    x0_hat = x1 - u_pre

    grid = [float(s) for s in fr.sigmas(n_steps, ref.shift)]
    xs, vs = euler(teacher, x1, grid)
    out["kappa_dir"], out["kappa_rel"] = risk_statistics(vs, eps)

    benefit = []
    for k in ref.budgets:
        t = [float(s) for s in fr.sigmas(k, ref.shift)]
        w = [2.0 ** -i for i in range(k)]
        w = [x / sum(w) for x in w]
        s_k = w[0] * psi(u_pre, (x1 - state_at(grid, xs, vs, t[1])) / (1.0 - t[1]), eps)
        if k > 1:
            x = t[1] * x1 + (1.0 - t[1]) * x0_hat
            restart = [t[1]] + [g for g in grid if g < t[1] - SAME_TIME]
            ys, ws = euler(teacher, x, restart)
            for i in range(1, k):
                u = student(x, t[i], t[i + 1])
                s_k += w[i] * psi(u, (x - state_at(restart, ys, ws, t[i + 1])) / (t[i] - t[i + 1]), eps)
                x = x - (t[i] - t[i + 1]) * u
        benefit.append(s_k)
    out["benefit"] = torch.tensor(benefit, dtype=fr.DT)[:, None]
    out["kappa_dir"] = torch.tensor([out["kappa_dir"]], dtype=fr.DT)
    out["kappa_rel"] = torch.tensor([out["kappa_rel"]], dtype=fr.DT)
    return out
