#!/usr/bin/python3
"""The scheduler acceptance experiment (issue 24, docs/labels.md "A planted difficulty signal"): on a synthetic
export whose inputs carry a planted difficulty signal, does a scheduler trained and calibrated by this pipeline
lower the mean K* against fixed budgets at equal fidelity, on held-out samples?

    bench/scheduler/experiment.py --wam WAM --out DIR [--preset tiny] [--train 320] [--test 96]
                                  [--reference-steps 30] [--iterations 4000] [--hard-scale 0.1] [--easy-scale 64]
                                  [--teacher-only] [--threads 2]
                                  [--figure PNG] [--json FILE]

1. `wam synth` a student (its scheduler random; --teacher-only: a plain teacher) and `wam convert --keep-lora`.
2. Train and test samples (disjoint seeds) of two classes: text embeddings scaled by --hard-scale (odd samples)
   or --easy-scale (even ones). In the synthetic models the text's scale sets how much the context dominates
   the action expert, and so how much the teacher's trajectory curves (kappa) and how far the budgets'
   benefits rise; the experiment prints kappa and S_K of both classes, so the signal is measured, not assumed.
3. `wam label` the training set in two shards and `wam label merge` them; label the test set.
4. `scripts/train-scheduler` on the training labels; `wam calibrate --scheduler` (the paper's percentiles) into a
   copy of the export; `wam convert`; `wam run --policy adaptive` on every test sample gives its K*.
   Baseline: the synthetic (random) scheduler with thresholds calibrated on the same labels.
5. Fidelity is the test labels' S_{K*} of each sample's chosen budget. For fixed budgets, the mean S_K over the
   test set; "equal fidelity" is the smallest fixed K whose mean S_K is at or above the policy's mean S_{K*}.
   The oracle curve picks, per sample, the smallest K whose true S_K reaches a common threshold (swept): what
   any selection by a threshold could reach on these samples.

Writes the figure (--figure; default DIR/scheduler-experiment.png) and a JSON summary, and prints a table.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(ROOT, "tests", "reference"))
import safetensors_io  # noqa: E402


def run(cmd):
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)}: exit {r.returncode}\n{r.stdout}{r.stderr}")
    return r


def write_samples(config, directory, count, seed, hard_scale, easy_scale):
    """`count` samples, the odd ones hard; returns their classes (1 hard) in file-name order."""
    a, c = config["action"], config
    shapes = {"noise": (a["horizon"], a["action_dim"]), "text": (c["context"]["text_len"], a["text_dim"]),
              "state": (c["context"]["proprio_dim"],),
              "obs_latent": (c["video"]["in_dim"], 1, c["observation"]["latent_h"], c["observation"]["latent_w"])}
    rng = np.random.default_rng(seed)
    os.makedirs(directory)
    hard = []
    for i in range(count):
        t = {k: rng.standard_normal(s).astype(np.float32) for k, s in shapes.items()}
        t["text"] *= hard_scale if i % 2 else easy_scale
        safetensors_io.write(os.path.join(directory, f"s{i:05d}.safetensors"), t)
        hard.append(i % 2)
    return np.array(hard)


def budgets_of(bundle, directory, names, threads):
    out = os.path.join(directory, "run.safetensors")
    k = []
    for name in names:
        run([WAM, "run", bundle, "--policy", "adaptive", "--threads", str(threads), "--inputs", os.path.join(DATA_TEST, name),
             "-o", out])
        t, _ = safetensors_io.read(out)
        k.append(int(t["budget"][0]))
    return np.array(k)


def main():
    global WAM, DATA_TEST
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--wam", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--train", type=int, default=320)
    p.add_argument("--test", type=int, default=96)
    p.add_argument("--reference-steps", type=int, default=30)
    p.add_argument("--iterations", type=int, default=4000)
    p.add_argument("--hard-scale", type=float, default=0.1)
    p.add_argument("--easy-scale", type=float, default=64.0)
    p.add_argument("--teacher-only", action="store_true")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--figure")
    p.add_argument("--json")
    a = p.parse_args()
    WAM = a.wam
    if os.path.exists(a.out):
        raise SystemExit(f"{a.out}: exists; give a new directory")
    os.makedirs(a.out)
    export, keep = os.path.join(a.out, "export"), os.path.join(a.out, "keep.wamb")
    run([WAM, "synth", "--preset", a.preset, "-o", export] + (["--teacher-only"] if a.teacher_only else []))
    run([WAM, "convert", export, "--keep-lora", "-o", keep])
    with open(os.path.join(export, "config.json")) as f:
        config = json.load(f)
    budgets = config["budgets"]
    train_dir, DATA_TEST = os.path.join(a.out, "train"), os.path.join(a.out, "test")
    write_samples(config, train_dir, a.train, 1, a.hard_scale, a.easy_scale)
    hard_test = write_samples(config, DATA_TEST, a.test, 2, a.hard_scale, a.easy_scale)

    steps = ["--reference-steps", str(a.reference_steps), "--threads", str(a.threads)]
    shards = [os.path.join(a.out, f"train-{i}.safetensors") for i in range(2)]
    for i, shard in enumerate(shards):
        print(run([WAM, "label", keep, "--data", train_dir, "-o", shard, "--shard", f"{i}/2"] + steps).stdout.strip())
    train_labels, test_labels = os.path.join(a.out, "train.safetensors"), os.path.join(a.out, "test.safetensors")
    run([WAM, "label", "merge"] + shards + ["-o", train_labels])
    print(run([WAM, "label", keep, "--data", DATA_TEST, "-o", test_labels] + steps).stdout.strip())
    test, meta = safetensors_io.read(test_labels)
    names = json.loads(meta["samples"])
    s = test["benefit"][:, :, 0].astype(np.float64)  # [N, B]
    for cls, label in ((0, "easy"), (1, "hard")):
        m = hard_test == cls
        print(f"test {label}: kappa_dir {test['kappa_dir'][m].mean():.4f}, kappa_rel {test['kappa_rel'][m].mean():.4f}, "
              f"S_1 {s[m, 0].mean():.4f}, S_{budgets[-1]} {s[m, -1].mean():.4f}")

    trained = os.path.join(a.out, "scheduler.safetensors")
    dims = []
    if a.teacher_only:  # no scheduler section: the preset's student scheduler's dimensions, not train-scheduler's default
        student = os.path.join(a.out, "student-config")
        run([WAM, "synth", "--preset", a.preset, "-o", student])
        with open(os.path.join(student, "config.json")) as f:
            section = json.load(f)["scheduler"]
        for d in ("width", "layers", "heads", "ffn"):
            dims += [f"--{d}", str(section[d])]
    r = run([sys.executable, os.path.join(ROOT, "scripts", "train-scheduler"), train_labels, "-o", trained, "--iterations",
             str(a.iterations), "--threads", str(a.threads), "--json"] + dims)
    training = json.loads(r.stdout)
    policies = {}
    variants = (("trained", ["--scheduler", trained]),) + (() if a.teacher_only else (("random", []),))
    for name, extra in variants:
        e = os.path.join(a.out, f"export-{name}")
        shutil.copytree(export, e)
        cal = json.loads(run([WAM, "calibrate", e, "--labels", train_labels, "--json"] + extra).stdout)
        bundle = os.path.join(a.out, f"{name}.wamb")
        run([WAM, "convert", e, "-o", bundle])
        k = budgets_of(bundle, a.out, names, a.threads)
        idx = np.array([budgets.index(x) for x in k])
        fidelity = s[np.arange(len(k)), idx]
        policies[name] = {"thresholds": cal["thresholds"]["action"], "mean_budget": float(k.mean()),
                          "mean_fidelity": float(fidelity.mean()),
                          "mean_budget_easy": float(k[hard_test == 0].mean()), "mean_budget_hard": float(k[hard_test == 1].mean()),
                          "histogram": {str(b): int((k == b).sum()) for b in budgets}, "budgets": k.tolist()}
    fixed = {str(b): float(s[:, i].mean()) for i, b in enumerate(budgets)}
    oracle = []
    for tau in np.linspace(float(s.min()), float(s.max()), 200):
        meets = s >= tau
        pick = np.where(meets.any(1), meets.argmax(1), s.shape[1] - 1)
        oracle.append((float(np.mean(np.array(budgets)[pick])), float(s[np.arange(len(pick)), pick].mean())))
    for name, pol in policies.items():
        equal = [b for b in budgets if fixed[str(b)] >= pol["mean_fidelity"]]
        pol["equal_fidelity_fixed_budget"] = equal[0] if equal else None
    summary = {"preset": a.preset, "train": a.train, "test": a.test, "reference_steps": a.reference_steps,
               "hard_scale": a.hard_scale, "easy_scale": a.easy_scale, "teacher_only": a.teacher_only,
               "iterations": a.iterations, "oracle": oracle, "training": training, "fixed_mean_fidelity": fixed,
               "policies": policies,
               "classes": {c: {"kappa_dir": float(test["kappa_dir"][hard_test == i].mean()),
                               "kappa_rel": float(test["kappa_rel"][hard_test == i].mean()),
                               "S": [float(x) for x in s[hard_test == i].mean(0)]} for i, c in enumerate(("easy", "hard"))}}
    with open(a.json or os.path.join(a.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)

    print("| policy | mean K* | mean K* easy / hard | mean S_K* | fixed K at equal fidelity |")
    print("|---|---|---|---|---|")
    for name, pol in policies.items():
        print(f"| {name} scheduler | {pol['mean_budget']:.2f} | {pol['mean_budget_easy']:.2f} / {pol['mean_budget_hard']:.2f} | "
              f"{pol['mean_fidelity']:.4f} | {pol['equal_fidelity_fixed_budget']} |")
    print("fixed K: " + ", ".join(f"{b}: {fixed[str(b)]:.4f}" for b in budgets))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4), dpi=120)
    ax.plot(budgets, [fixed[str(b)] for b in budgets], "o-", color="gray", label="fixed K")
    ax.plot([o[0] for o in oracle], [o[1] for o in oracle], "-", color="black", alpha=0.4, label="oracle threshold on true S_K")
    for name, color in (("trained", "tab:blue"), ("random", "tab:red")):
        if name not in policies:
            continue
        pol = policies[name]
        ax.plot([pol["mean_budget"]], [pol["mean_fidelity"]], "*", markersize=14, color=color, label=f"adaptive, {name} scheduler")
    ax.set_xlabel("mean denoising evaluations K")
    ax.set_ylabel("mean S_K on held-out samples")
    ax.set_title(f"{a.preset}{' teacher-only' if a.teacher_only else ''}: {a.test} held-out samples", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    k = np.array(policies["trained"]["budgets"])
    width = 0.4
    for cls, (label, color) in enumerate((("easy", "tab:green"), ("hard", "tab:purple"))):
        counts = [int(((k == b) & (hard_test == cls)).sum()) for b in budgets]
        bx.bar(np.array(budgets) + (cls - 0.5) * width, counts, width, color=color, label=f"{label} samples")
    bx.set_xlabel("K* chosen by the trained scheduler")
    bx.set_ylabel("samples")
    bx.set_xticks(budgets)
    bx.legend(fontsize=8)
    fig.tight_layout()
    figure = a.figure or os.path.join(a.out, "scheduler-experiment.png")
    fig.savefig(figure)
    print(f"wrote {figure}")


if __name__ == "__main__":
    main()
