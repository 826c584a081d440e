"""Training of the scheduler on a label file (the paper's appendix, "Adaptive scheduler data and training",
Table tab:scheduler_hyperparameters): AdamW, learning rate 1e-4, weight decay 0.01, cosine decay, batch 256,
4000 iterations, Smooth L1 on the risk and on the benefit heads with weight 1 each. A held-out split (by
sample, drawn from the seed) is scored as training goes."""
import math
import time

import numpy as np
import torch
from torch import nn

from . import labels as label_file
from .network import Scheduler


def split(count, held_out, seed):
    """(training rows, held-out rows): a seeded permutation, at least one row in each."""
    perm = np.random.default_rng(seed).permutation(count)
    n_val = min(count - 1, max(1, int(round(count * held_out))))
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def standardization(labels, rows):
    """Per group: the training rows' mean and standard deviation (1 where a feature does not vary)."""
    mean, std = {}, {}
    for g, _ in labels.groups:
        f = labels.features[g][rows]
        mean[g] = torch.tensor(f.mean(0), dtype=torch.float64)
        s = f.std(0)
        std[g] = torch.tensor(np.where(s > 1e-6 * (1.0 + np.abs(f.mean(0))), s, 1.0), dtype=torch.float64)
    return mean, std


class Data:
    """Standardized features and targets of some rows, as float32 tensors."""

    def __init__(self, labels, rows, train_rows, mean, std):
        self.features = {g: ((torch.tensor(labels.features[g][rows]) - mean[g]) / std[g]).float() for g, _ in labels.groups}
        self.risk = torch.tensor(label_file.risk_targets(labels, train_rows, rows)).float()
        self.benefit = torch.tensor(labels.benefit[rows]).float()
        self.count = len(rows)

    def batch(self, index):
        return {g: f[index] for g, f in self.features.items()}, self.risk[index], self.benefit[index]


def losses(model, features, risk, benefit):
    """(risk loss, benefit loss): Smooth L1 of each head against its targets."""
    r, b = model(features)
    return nn.functional.smooth_l1_loss(r, risk), nn.functional.smooth_l1_loss(b, benefit)


def train(labels, dims, iterations=4000, batch_size=256, lr=1e-4, weight_decay=0.01, held_out=0.1, seed=0, dropout=0.0,
          log_every=100, log=print):
    """-> (model, mean, std, history [(iteration, train risk, train benefit, held-out risk, held-out benefit)],
    the rows of each split)."""
    torch.manual_seed(seed)
    train_rows, val_rows = split(labels.count, held_out, seed)
    mean, std = standardization(labels, train_rows)
    train_data = Data(labels, train_rows, train_rows, mean, std)
    val_data = Data(labels, val_rows, train_rows, mean, std)
    model = Scheduler(labels.groups, len(labels.budgets), len(labels.modalities), dropout=dropout, **dims)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    cosine = torch.optim.lr_scheduler.LambdaLR(opt, lambda it: 0.5 * (1.0 + math.cos(math.pi * it / iterations)))
    generator = torch.Generator().manual_seed(seed)
    history, running, start = [], [], time.monotonic()
    for it in range(1, iterations + 1):
        model.train()
        index = torch.randint(train_data.count, (batch_size,), generator=generator)
        risk_loss, benefit_loss = losses(model, *train_data.batch(index))
        opt.zero_grad()
        (1.0 * risk_loss + 1.0 * benefit_loss).backward()
        opt.step()
        cosine.step()
        running.append((float(risk_loss), float(benefit_loss)))
        if it % log_every == 0 or it == iterations:
            model.eval()
            with torch.no_grad():
                vr, vb = losses(model, *val_data.batch(torch.arange(val_data.count)))
            tr, tb = (float(np.mean([x[k] for x in running])) for k in (0, 1))
            running = []
            history.append((it, tr, tb, float(vr), float(vb)))
            elapsed = time.monotonic() - start
            log(f"iteration {it}/{iterations}: train {tr + tb:.5f} (risk {tr:.5f}, benefit {tb:.5f}), held-out "
                f"{float(vr) + float(vb):.5f} (risk {float(vr):.5f}, benefit {float(vb):.5f}), lr {opt.param_groups[0]['lr']:.2e}, "
                f"{elapsed:.0f} s, {elapsed / it * (iterations - it):.0f} s left")
    model.eval()
    return model, mean, std, history, (train_rows, val_rows)
