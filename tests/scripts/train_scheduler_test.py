#!/usr/bin/python3
"""Tests of scripts/train-scheduler (docs/labels.md) on labels of the tiny preset, ctest `train_scheduler`.

    /usr/bin/python3 tests/scripts/train_scheduler_test.py --wam WAM [unittest options]

The labels come from `wam label` on a tiny student (and a tiny teacher-only model). Checked: the training
lowers its losses and reports them (progress lines, a PNG plot); the output has exactly the tensor names and
shapes of the export's own scheduler.safetensors; installed with `wam calibrate --scheduler`, converted and run
with `--policy adaptive`, the engine's risk and benefit equal the PyTorch module's prediction on the label
file's features (within 1e-5 + 1e-4 |b|), so names, the folded standardization and the math agree; the same
seed gives the same bytes; a teacher-only export gets a scheduler and runs adaptive; the refusals.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import unittest

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
SCRIPT = os.path.join(ROOT, "scripts", "train-scheduler")
sys.path.insert(0, os.path.join(ROOT, "tests", "reference"))
sys.path.insert(0, os.path.join(ROOT, "scripts"))

import safetensors_io  # noqa: E402
from scheduler_training import network  # noqa: E402

WAM = None  # set in __main__
SAMPLES = 24


def run(cmd, expect=0):
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != expect:
        raise AssertionError(f"{' '.join(cmd)}: exit {r.returncode}, expected {expect}\n{r.stdout}{r.stderr}")
    return r


def write_samples(export, directory, count, seed):
    with open(os.path.join(export, "config.json")) as f:
        c = json.load(f)
    a = c["action"]
    shapes = {"noise": (a["horizon"], a["action_dim"]), "text": (c["context"]["text_len"], a["text_dim"]),
              "state": (c["context"]["proprio_dim"],),
              "obs_latent": (c["video"]["in_dim"], 1, c["observation"]["latent_h"], c["observation"]["latent_w"])}
    rng = np.random.default_rng(seed)
    os.makedirs(directory)
    for i in range(count):
        scale = 0.3 + 2.0 * rng.random()  # samples of varied difficulty
        t = {k: (rng.standard_normal(s) * (scale if k != "noise" else 1.0)).astype(np.float32) for k, s in shapes.items()}
        safetensors_io.write(os.path.join(directory, f"s{i:03d}.safetensors"), t)


class TrainScheduler(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.mkdtemp(prefix="train-scheduler-test-")
        cls.export = os.path.join(cls.tmp, "export")
        run([WAM, "synth", "--preset", "tiny", "-o", cls.export])
        cls.bundle = os.path.join(cls.tmp, "keep.wamb")
        run([WAM, "convert", cls.export, "--keep-lora", "-o", cls.bundle])
        cls.data = os.path.join(cls.tmp, "data")
        write_samples(cls.export, cls.data, SAMPLES, 11)
        cls.labels = os.path.join(cls.tmp, "labels.safetensors")
        run([WAM, "label", cls.bundle, "--data", cls.data, "-o", cls.labels, "--reference-steps", "10"])
        cls.trained = os.path.join(cls.tmp, "scheduler.safetensors")
        cls.result = run([sys.executable, SCRIPT, cls.labels, "-o", cls.trained, "--iterations", "300", "--log-every", "50",
                          "--threads", "1", "--json"])

    @classmethod
    def tearDownClass(cls):
        shutil.rmtree(cls.tmp, ignore_errors=True)

    def test_progress_losses_and_plot(self):
        lines = [l for l in self.result.stderr.splitlines() if l.startswith("train-scheduler: iteration")]
        self.assertEqual(len(lines), 6, self.result.stderr)
        self.assertIn("held-out", lines[0])
        first = float(lines[0].split("train ")[1].split(" ")[0])
        last = float(lines[-1].split("train ")[1].split(" ")[0])
        self.assertLess(last, first, "training did not lower the loss")
        summary = json.loads(self.result.stdout)
        self.assertEqual(summary["train_samples"] + summary["held_out_samples"], SAMPLES)
        self.assertEqual(summary["held_out_samples"], 2)  # round(0.1 x 24)
        plot = os.path.join(self.tmp, "scheduler.losses.png")
        self.assertEqual(summary["plot"], plot)
        with open(plot, "rb") as f:
            self.assertEqual(f.read(8), b"\x89PNG\r\n\x1a\n")
        self.assertGreater(os.path.getsize(plot), 5000)

    def test_names_and_shapes_are_the_engines(self):
        mine, meta = safetensors_io.read(self.trained)
        theirs, _ = safetensors_io.read(os.path.join(self.export, "scheduler.safetensors"))
        self.assertEqual({k: v.shape for k, v in mine.items()}, {k: v.shape for k, v in theirs.items()})
        self.assertEqual({k: v.dtype for k, v in mine.items()}, {k: np.dtype("float32") for k in theirs})
        with open(os.path.join(self.export, "config.json")) as f:
            self.assertEqual(json.loads(meta["scheduler"]), json.load(f)["scheduler"])

    def test_the_engine_predicts_what_pytorch_does(self):
        export = os.path.join(self.tmp, "installed")
        shutil.copytree(self.export, export)
        cal = run([WAM, "calibrate", export, "--labels", self.labels, "--scheduler", self.trained, "--json"])
        thresholds = json.loads(cal.stdout)["thresholds"]["action"]
        self.assertLessEqual(thresholds["easy"], thresholds["hard"])
        bundle = os.path.join(self.tmp, "installed.wamb")
        run([WAM, "convert", export, "-o", bundle])
        labels, meta = safetensors_io.read(self.labels)
        names = json.loads(meta["samples"])
        state, smeta = safetensors_io.read(self.trained)
        dims = json.loads(smeta["scheduler"])
        groups = [(g, d) for g, d in json.loads(meta["labels"])["feature_groups"]]
        model = network.Scheduler(groups, labels["benefit"].shape[1], 1, dims["width"], dims["layers"], dims["heads"], dims["ffn"])
        model.load_state_dict({k: torch.tensor(v) for k, v in state.items()}, strict=True)
        model.eval()
        for row in (0, 7, SAMPLES - 1):
            out = os.path.join(self.tmp, f"run{row}.safetensors")
            run([WAM, "run", bundle, "--policy", "adaptive", "--inputs", os.path.join(self.data, names[row]), "-o", out])
            got, _ = safetensors_io.read(out)
            feats = {g: torch.tensor(labels[f"features.{g}"][row:row + 1]) for g, _ in groups}
            with torch.no_grad():
                risk, benefit = model(feats)
            for name, want in (("risk", risk[0].numpy()), ("benefit", benefit[0].numpy())):
                err = np.abs(got[name] - want) / (1e-5 + 1e-4 * np.abs(want))
                self.assertLessEqual(float(err.max()), 1.0, f"sample {row} {name}: engine {got[name].ravel()} vs PyTorch {want.ravel()}")

    def test_same_seed_same_bytes(self):
        again = os.path.join(self.tmp, "again.safetensors")
        run([sys.executable, SCRIPT, self.labels, "-o", again, "--iterations", "300", "--log-every", "50", "--threads", "1"])
        with open(again, "rb") as a, open(self.trained, "rb") as b:
            self.assertEqual(a.read(), b.read())

    def test_a_teacher_only_model_gets_a_scheduler(self):
        teacher = os.path.join(self.tmp, "teacher")
        run([WAM, "synth", "--preset", "tiny", "--teacher-only", "-o", teacher])
        bundle = os.path.join(self.tmp, "teacher-keep.wamb")
        run([WAM, "convert", teacher, "--keep-lora", "-o", bundle])
        labels = os.path.join(self.tmp, "teacher-labels.safetensors")
        run([WAM, "label", bundle, "--data", self.data, "-o", labels, "--reference-steps", "10"])
        trained = os.path.join(self.tmp, "teacher-scheduler.safetensors")
        r = run([sys.executable, SCRIPT, labels, "-o", trained, "--iterations", "50", "--width", "16", "--heads", "2", "--ffn", "32",
                 "--log-every", "25"])
        self.assertIn('"scheduler": {"width": 16, "layers": 4, "heads": 2, "ffn": 32, "modalities": ["action"]}', r.stdout)
        run([WAM, "calibrate", teacher, "--labels", labels, "--scheduler", trained])
        inspect = run([WAM, "inspect", teacher, "--json"])
        self.assertGreater(json.loads(inspect.stdout)["parameters"]["scheduler"], 0)
        out = os.path.join(self.tmp, "teacher-adaptive.safetensors")
        run([WAM, "convert", teacher, "-o", os.path.join(self.tmp, "teacher-adaptive.wamb")])
        r = run([WAM, "run", os.path.join(self.tmp, "teacher-adaptive.wamb"), "--inputs", os.path.join(self.data, "s000.safetensors"),
                 "-o", out, "--json"])
        self.assertEqual(json.loads(r.stdout)["policy"], "adaptive")

    def test_refusals(self):
        def refused(args, *parts):
            r = run([sys.executable, SCRIPT] + args, expect=1)
            self.assertTrue(r.stderr.startswith("train-scheduler: error: "), r.stderr)
            self.assertEqual(r.stderr.count("\n"), 1, r.stderr)
            for p in parts:
                self.assertIn(p, r.stderr)
        refused([self.labels, "-o", self.trained], self.trained, "already exists", "--force")
        refused([self.labels], "-o")
        refused([self.labels, "-o", os.path.join(self.tmp, "x.safetensors"), "--held-out", "1.5"], "--held-out", "1.5")
        refused([os.path.join(self.export, "scheduler.safetensors"), "-o", os.path.join(self.tmp, "y.safetensors")], "not a label file")
        shard = os.path.join(self.tmp, "shard.safetensors")
        run([WAM, "label", self.bundle, "--data", self.data, "-o", shard, "--reference-steps", "2", "--shard", "1/8"])
        refused([shard, "-o", os.path.join(self.tmp, "z.safetensors")], "shard 1/8", "wam label merge")
        refused([self.labels, "-o", os.path.join(self.tmp, "w.safetensors"), "--width", "30", "--heads", "4"], "not divisible")


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--wam", required=True)
    args, rest = p.parse_known_args()
    WAM = args.wam
    unittest.main(argv=[sys.argv[0]] + rest)
