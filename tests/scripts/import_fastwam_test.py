#!/usr/bin/python3
"""Tests of scripts/import-fastwam on tiny checkpoints in upstream's exact layout
(tests/reference/make_release_fixture.py).

    /usr/bin/python3 tests/scripts/import_fastwam_test.py [--wam PATH] [unittest options]

`wam` (for the final `wam inspect` and the engine run) comes from --wam, else $WAM, else build/tools/wam. Without
one, the conversions run with --no-inspect and the tests that need the engine are skipped (ctest always passes it).

Everything checked here is computed independently of the converter: the expected names and shapes come from the
fixture's own module tree, the bits from the checkpoint, the hashes from hashlib, and the stats are checked both
against the formulas of the spec (4.3) and against upstream's float32 normalizer (spec 1.3) evaluated on sample
values.
"""

import collections
import contextlib
import copy
import hashlib
import importlib.machinery
import importlib.util
import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import unittest

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
SCRIPT = os.path.join(ROOT, "scripts", "import-fastwam")
sys.path.insert(0, os.path.join(ROOT, "tests", "reference"))
sys.path.insert(0, os.path.join(ROOT, "scripts"))

import make_release_fixture as fixture  # noqa: E402
import safetensors_io  # noqa: E402
import upstream_wan_vae  # noqa: E402

WAM = None  # set in __main__


def find_wam():
    for candidate in (WAM, os.environ.get("WAM"), os.path.join(ROOT, "build", "tools", "wam")):
        if candidate and os.path.isfile(candidate) and os.access(candidate, os.X_OK):
            return candidate
    return None


_CLI = None


def _cli():
    """The converter's `cli(argv) -> exit code`, loaded from scripts/import-fastwam (a file without .py)."""
    global _CLI
    if _CLI is None:
        loader = importlib.machinery.SourceFileLoader("import_fastwam_cli", SCRIPT)
        spec = importlib.util.spec_from_loader(loader.name, loader)
        _CLI = importlib.util.module_from_spec(spec)
        loader.exec_module(_CLI)
    return _CLI


def run(args, real=False):
    """Runs the converter; returns (exit code, stdout, stderr). In this process by default (each fresh Python
    pays about 2 s of `import torch`); real=True, or IMPORT_FASTWAM_TEST_SUBPROCESS=1 for every call, runs the
    executable script as a user would."""
    args = [str(a) for a in args]
    if real or os.environ.get("IMPORT_FASTWAM_TEST_SUBPROCESS"):
        r = subprocess.run([SCRIPT] + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        return r.returncode, r.stdout, r.stderr
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = _cli().cli(args, signals=False)
    return rc, out.getvalue(), err.getvalue()


def inspect_args():
    wam = find_wam()
    return ["--wam", wam] if wam else ["--no-inspect"]


def leftovers(directory):
    return [n for n in os.listdir(directory) if ".import-fastwam-" in n]


def sha256(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def upstream_normalizer(stats_group, mode):
    """scale, offset as upstream's SingleFieldLinearNormalizer computes them (spec 1.3), in float32."""
    g = {k.removeprefix("global_"): torch.tensor(v, dtype=torch.float64).to(torch.float32)
         for k, v in stats_group.items() if k.startswith("global_")}
    if mode == "z-score":
        scale = 1.0 / (g["std"] + 1e-8)
        return scale, -g["mean"] / (g["std"] + 1e-8)
    lo, hi = (g["min"], g["max"]) if mode == "min/max" else (g["q01"], g["q99"])
    rng = hi - lo
    ignore = rng < 1e-4
    rng[ignore] = 2.0
    scale = 2.0 / rng
    offset = -1.0 - scale * lo
    offset[ignore] = 0.0 - lo[ignore]
    return scale, offset


class Fixture:
    """One task's fixture files in a temporary directory."""

    def __init__(self, root, task, seed=0):
        self.task = task
        self.dir = os.path.join(root, task)
        self.paths = fixture.write_fixture(self.dir, task, seed=seed)
        self.ckpt, self.stats, self.config = self.paths["checkpoint"], self.paths["stats"], self.paths["config"]
        self.payload = torch.load(self.ckpt, map_location="cpu", weights_only=True)
        with open(self.stats) as f:
            self.stats_data = json.load(f)

    def args(self, out, *extra, task=True, config=True):
        a = [self.ckpt, "--stats", self.stats, "-o", out]
        if task:
            a += ["--task", self.task]
        if config:
            a += ["--config", self.config]
        return a + list(extra)


class Base(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.mkdtemp(prefix="import_fastwam_test.")
        cls.fx = {task: Fixture(cls.tmp, task) for task in ("robotwin", "libero")}

    @classmethod
    def tearDownClass(cls):
        shutil.rmtree(cls.tmp, ignore_errors=True)

    def out_dir(self):
        """A fresh parent directory; returns the -o path inside it (not yet existing)."""
        parent = tempfile.mkdtemp(dir=self.tmp, prefix="out.")
        return os.path.join(parent, "export")

    def convert_ok(self, args, real=False):
        rc, out, err = run(args, real)
        self.assertEqual(rc, 0, f"converter failed:\n{err}")
        self.assertNotIn("Traceback", err)
        return out, err

    def assertRefused(self, args, *fragments, out=None, real=False):
        rc, _, err = run(args, real)
        self.assertEqual(rc, 1, f"expected a refusal, got exit {rc}:\n{err}")
        self.assertNotIn("Traceback", err)
        self.assertNotIn("internal error", err)
        errors = [l for l in err.splitlines() if l.startswith("import-fastwam: error: ")]
        self.assertEqual(len(errors), 1, f"expected exactly one error line:\n{err}")
        self.assertEqual(err.rstrip("\n").splitlines()[-1], errors[0], "the error line must be the last line")
        for f in fragments:
            self.assertIn(f, errors[0])
        if out is not None:
            self.assertFalse(os.path.exists(out), f"{out} must not be created by a refused conversion")
            self.assertEqual(leftovers(os.path.dirname(out)), [], "a temporary was left behind")
        return errors[0]

    def write_checkpoint(self, payload, name="variant.pt"):
        path = os.path.join(tempfile.mkdtemp(dir=self.tmp, prefix="ckpt."), name)
        torch.save(payload, path)
        return path

    def write_config(self, task, mutate):
        import yaml
        cfg = fixture.make_config(task)
        mutate(cfg)
        path = os.path.join(tempfile.mkdtemp(dir=self.tmp, prefix="cfg."), "config.yaml")
        with open(path, "w") as f:
            yaml.safe_dump(cfg, f, sort_keys=False)
        return path

    def write_stats(self, data):
        path = os.path.join(tempfile.mkdtemp(dir=self.tmp, prefix="stats."), "variant_dataset_stats.json")
        with open(path, "w") as f:
            json.dump(data, f, indent=2)
        return path


class ConversionTest(Base):
    """Both tasks, bf16 and f32, single file and sharded."""

    def check_export(self, fx, out, dtype, sharded, stdout):
        # Files: teacher-only (no adapter/, no scheduler.safetensors).
        files = sorted(os.listdir(out))
        if sharded:
            shards = [f for f in files if f.startswith("model-")]
            self.assertGreater(len(shards), 1, "--shard-gb should have cut several shards")
            n = len(shards)
            self.assertEqual(shards, [f"model-{i:05d}-of-{n:05d}.safetensors" for i in range(1, n + 1)])
            self.assertEqual(files, sorted(["config.json", "stats.json", "model.safetensors.index.json"] + shards))
        else:
            self.assertEqual(files, ["config.json", "model.safetensors", "stats.json"])
        self.assertEqual(oct(os.stat(out).st_mode & 0o777), oct(0o777 & ~_umask()))

        # Weights: exactly the checkpoint's tensors, mot names kept, proprio_encoder.* added, in upstream order.
        mot, proprio = fx.payload["mot"], fx.payload["proprio_encoder"]
        expected = collections.OrderedDict(list(mot.items()) +
                                           [("proprio_encoder." + k, v) for k, v in proprio.items()])
        self.assertEqual(len(expected), 137 + 2)  # spec 1.2: 137 mot tensors at 2 layers, + 2 proprio
        read = {}
        order = []
        headers = {}
        weight_files = shards if sharded else ["model.safetensors"]
        for name in weight_files:
            path = os.path.join(out, name)
            header, metadata, start = safetensors_io.read_header(path)
            self.assertEqual(start % 8, 0, "the data section must start at a multiple of 8")
            tensors, _ = safetensors_io.read(path, bf16="bits")
            for k in tensors:
                self.assertNotIn(k, read, f"{k} in two files")
            read.update(tensors)
            order += sorted(header, key=lambda k: header[k]["data_offsets"][0])
            headers.update(header)
            self.assertEqual(metadata["checkpoint"], os.path.basename(fx.ckpt))
            self.assertEqual(metadata["checkpoint_sha256"], sha256(fx.ckpt))
            self.assertEqual(metadata["step"], "12345")
            self.assertEqual(metadata["torch_dtype"], "torch.bfloat16")
            self.assertEqual(metadata["upstream"], "FastWAM 45d8e14")
            self.assertTrue(all(isinstance(v, str) for v in metadata.values()))
        self.assertEqual(order, list(expected), "tensors must be written in upstream's state-dict order")
        for name, t in expected.items():
            info = headers[name]
            self.assertEqual(info["shape"], list(t.shape), name)
            if dtype == "bf16":
                self.assertEqual(info["dtype"], "BF16", name)
                bits = t.contiguous().view(torch.int16).numpy().view(np.uint16)
                self.assertTrue(np.array_equal(read[name], bits), f"{name}: bf16 bits changed")
            else:
                self.assertEqual(info["dtype"], "F32", name)
                self.assertTrue(np.array_equal(read[name], t.to(torch.float32).numpy()), f"{name}: f32 upcast")
        if sharded:
            with open(os.path.join(out, "model.safetensors.index.json")) as f:
                index = json.load(f)
            self.assertEqual(set(index), {"metadata", "weight_map"})
            size = {"bf16": 2, "f32": 4}[dtype]
            self.assertEqual(index["metadata"]["total_size"], sum(t.numel() for t in expected.values()) * size)
            self.assertEqual(set(index["weight_map"]), set(expected))
            for name, shard in index["weight_map"].items():
                self.assertIn(name, safetensors_io.read_header(os.path.join(out, shard))[0])

        # config.json: teacher-only, the tiny architecture, the provenance.
        with open(os.path.join(out, "config.json")) as f:
            config = json.load(f)
        self.assertEqual(list(config), ["format", "format_version", "family", "video", "action", "context",
                                        "observation", "schedule", "budgets", "source"])
        for absent in ("interval", "scheduler", "thresholds", "synth"):
            self.assertNotIn(absent, config)
        self.assertEqual((config["format"], config["format_version"], config["family"]),
                         ("anystep-wam-export", 1, "fastwam"))
        t = fixture.TASKS[fx.task]
        v, a = fixture.TINY["video"], fixture.TINY["action"]
        self.assertEqual(config["video"], {
            "hidden_dim": v["hidden_dim"], "ffn_dim": v["ffn_dim"], "num_heads": v["num_heads"],
            "head_dim": v["attn_head_dim"], "num_layers": 2, "text_dim": v["text_dim"], "freq_dim": v["freq_dim"],
            "eps": 1e-6, "in_dim": v["in_dim"], "out_dim": v["out_dim"], "patch_size": [1, 2, 2]})
        self.assertEqual(config["action"], {
            "hidden_dim": a["hidden_dim"], "ffn_dim": a["ffn_dim"], "num_heads": a["num_heads"],
            "head_dim": a["attn_head_dim"], "num_layers": 2, "text_dim": a["text_dim"], "freq_dim": a["freq_dim"],
            "eps": 1e-6, "action_dim": t["action_dim"], "horizon": 32})
        self.assertEqual(config["context"], {"text_len": fixture.TINY["text_len"], "proprio_dim": t["proprio_dim"],
                                             "prompt_template": fixture.DEFAULT_PROMPT})
        self.assertEqual(config["observation"], {"latent_h": t["video_size"][0] // 16,
                                                 "latent_w": t["video_size"][1] // 16})
        self.assertEqual(config["schedule"], {"shift": 5.0})
        self.assertEqual(config["budgets"], list(range(1, 11)))
        source = config["source"]
        mode = t["mode"]
        self.assertEqual(source, {
            "converter": "scripts/import-fastwam", "upstream": "FastWAM 45d8e14", "task": fx.task,
            "checkpoint": os.path.basename(fx.ckpt), "checkpoint_sha256": sha256(fx.ckpt), "step": 12345,
            "torch_dtype": "torch.bfloat16", "stats": os.path.basename(fx.stats), "stats_sha256": sha256(fx.stats),
            "stats_mode": mode,
            "stats_keys": ["global_mean", "global_std"] if mode == "z-score" else ["global_min", "global_max"],
            "config": "config.yaml", "config_sha256": sha256(fx.config), "weights_dtype": dtype})
        for key, value in source.items():  # flat: strings, numbers, null, arrays of strings
            ok = value is None or isinstance(value, (str, int, float)) or (
                isinstance(value, list) and all(isinstance(x, str) for x in value))
            self.assertTrue(ok, f"source.{key} = {value!r}")

        self.check_stats(fx, out)
        if find_wam():
            self.assertIn(os.path.basename(out), stdout, "wam inspect's description should name the export")

    def check_stats(self, fx, out):
        with open(os.path.join(out, "stats.json")) as f:
            got = json.load(f)
        self.assertEqual(set(got), {"state", "action"})
        mode = fixture.TASKS[fx.task]["mode"]
        constant = []
        for group, size in (("state", fixture.TASKS[fx.task]["proprio_dim"]),
                            ("action", fixture.TASKS[fx.task]["action_dim"])):
            s = fx.stats_data[group]["default"]
            mean, std = got[group]["mean"], got[group]["std"]
            self.assertEqual((len(mean), len(std)), (size, size))
            # The formulas of spec 4.3, in float64 from the file's (float32) numbers: exactly.
            for i in range(size):
                if mode == "z-score":
                    self.assertEqual(mean[i], s["global_mean"][i])
                    self.assertEqual(std[i], s["global_std"][i])
                else:
                    lo, hi = s["global_min"][i], s["global_max"][i]
                    if hi - lo < 1e-4:
                        constant.append(f"{group}[{i}]")
                        self.assertEqual(mean[i], lo)
                        self.assertEqual(std[i], 1 - 1e-8)
                    else:
                        self.assertEqual(mean[i], (hi + lo) / 2)
                        self.assertEqual(std[i], (hi - lo) / 2 - 1e-8)
            # And the meaning: the engine's (x - mean) / (std + 1e-8) is upstream's float32 x * scale + offset.
            scale, offset = upstream_normalizer(s, mode)
            x = torch.linspace(-3, 3, 13, dtype=torch.float64)[:, None] * torch.ones(size, dtype=torch.float64)
            upstream = (x.to(torch.float32) * scale + offset).to(torch.float64)
            ours = (x - torch.tensor(mean)) / (torch.tensor(std) + 1e-8)
            self.assertLess(float((upstream - ours).abs().max()), 1e-4 * max(1.0, float(ours.abs().max())) + 1e-5)
            back = (ours * (torch.tensor(std) + 1e-8) + torch.tensor(mean))  # denormalization round trip
            self.assertLess(float((back - x).abs().max()), 1e-9)
        if fx.task == "libero":
            # The fixture's near-constant dims (range 0 and 3e-5) took the range < 1e-4 branch; 2e-4 did not.
            self.assertEqual(constant, ["state[6]", "state[7]", "action[5]"])

    def test_matrix(self):
        for task in ("robotwin", "libero"):
            for dtype in ("bf16", "f32"):
                for sharded in (False, True):
                    with self.subTest(task=task, dtype=dtype, sharded=sharded):
                        fx = self.fx[task]
                        out = self.out_dir()
                        extra = ["--dtype", dtype] + (["--shard-gb", "0.0001"] if sharded else [])
                        real = dtype == "bf16" and not sharded  # once per task as a user runs it
                        stdout, err = self.convert_ok(fx.args(out, *extra, *inspect_args()), real)
                        for stage in ("stats:", "loading", "validated 139 tensors", "writing", "done:"):
                            self.assertIn(stage, err)
                        # The fixture's small video_size is not the task's deployment canvas (test_canvas), and its
                        # 16 latent channels are not the Wan2.2 VAE's 48 (test_wan22_latent_fields).
                        self.assertIn("observation.canvas: none (the ", err)
                        self.assertIn("observation.encoder: none (video.in_dim is 16, not the 48 channels", err)
                        self.check_export(fx, out, dtype, sharded, stdout)
                        self.assertEqual(leftovers(os.path.dirname(out)), [])

    def test_default_dtype_is_bf16_bit_exact(self):
        fx = self.fx["libero"]
        out = self.out_dir()
        stdout, _ = self.convert_ok(fx.args(out, *inspect_args()))
        self.check_export(fx, out, "bf16", False, stdout)

    def test_config_alone(self):
        """--config without --task: everything from the run's config.yaml; source.task is null."""
        fx = self.fx["libero"]
        out = self.out_dir()
        self.convert_ok(fx.args(out, "--no-inspect", task=False))
        with open(os.path.join(out, "config.json")) as f:
            config = json.load(f)
        self.assertIsNone(config["source"]["task"])
        self.assertEqual(config["action"]["action_dim"], 7)

    def test_prefixes_stripped(self):
        fx = self.fx["robotwin"]
        payload = copy.copy(fx.payload)
        payload["mot"] = collections.OrderedDict(("module._orig_mod." + k, v) for k, v in fx.payload["mot"].items())
        ckpt = self.write_checkpoint(payload)
        out = self.out_dir()
        self.convert_ok([ckpt, "--stats", fx.stats, "--task", "robotwin", "--config", fx.config, "-o", out,
                         "--no-inspect"])
        header = safetensors_io.read_header(os.path.join(out, "model.safetensors"))[0]
        self.assertEqual(set(header), set(fx.payload["mot"]) | {"proprio_encoder.weight", "proprio_encoder.bias"})

    def test_optimizer_ignored_with_a_warning(self):
        fx = self.fx["robotwin"]
        payload = dict(fx.payload)
        # No float in it: torch 1.13's weights_only unpickler cannot read floats (opcode BINFLOAT).
        payload["optimizer"] = {"state": {0: {"step": torch.tensor(3)}}, "param_groups": [{"params": [0, 1]}]}
        ckpt = self.write_checkpoint(payload)
        out = self.out_dir()
        _, err = self.convert_ok([ckpt, "--stats", fx.stats, "--task", "robotwin", "--config", fx.config,
                                  "-o", out, "--no-inspect"])
        self.assertIn("warning", err)
        self.assertIn("'optimizer'", err)

    def test_float32_checkpoint(self):
        """A checkpoint trained without bf16 (mixed_precision "no"): --dtype f32 keeps it exactly, --dtype bf16
        rounds it to nearest even (torch's rounding) and says so."""
        fx = self.fx["robotwin"]
        gen = torch.Generator().manual_seed(5)
        payload = dict(fx.payload, torch_dtype="torch.float32")
        payload["mot"] = collections.OrderedDict(
            (k, v.to(torch.float32) + 1e-3 * torch.rand(v.shape, generator=gen)) for k, v in fx.payload["mot"].items())
        ckpt = self.write_checkpoint(payload)
        for dtype in ("f32", "bf16"):
            with self.subTest(dtype=dtype):
                out = self.out_dir()
                _, err = self.convert_ok([ckpt, "--stats", fx.stats, "--config", fx.config, "-o", out,
                                          "--dtype", dtype, "--no-inspect"])
                tensors, _ = safetensors_io.read(os.path.join(out, "model.safetensors"), bf16="bits")
                name = "mixtures.action.blocks.1.ffn.0.weight"
                if dtype == "f32":
                    self.assertTrue(np.array_equal(tensors[name], payload["mot"][name].numpy()))
                    self.assertNotIn("rounded", err)
                else:
                    want = payload["mot"][name].to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
                    self.assertTrue(np.array_equal(tensors[name], want))
                    self.assertIn("137 tensors rounded to bf16", err)

    def test_wan22_latent_fields(self):
        """A 48-channel model (the Wan2.2 VAE's latent, as the releases): config.json's observation gains encoder
        "wan2.2-vae" and upstream's 48 latent_mean / latent_std literals (WanVideoVAE38.__init__, restated in
        tests/reference/upstream_wan_vae.py); `wam inspect` must accept them."""
        fx = self.fx["robotwin"]
        payload = copy.copy(fx.payload)
        mot = collections.OrderedDict(fx.payload["mot"])
        gen = torch.Generator().manual_seed(11)
        for name, shape in (("mixtures.video.patch_embedding.weight", (64, 48, 1, 2, 2)),
                            ("mixtures.video.head.head.weight", (48 * 4, 64)),
                            ("mixtures.video.head.head.bias", (48 * 4,))):
            mot[name] = (0.1 * torch.randn(shape, generator=gen)).to(torch.bfloat16)
        payload["mot"] = mot
        ckpt = self.write_checkpoint(payload)

        def wide(c):
            c["model"]["video_dit_config"].update(in_dim=48, out_dim=48)
        cfg = self.write_config("robotwin", wide)
        for inspect in ([], inspect_args()):
            with self.subTest(inspect=inspect or ["--no-inspect"]):
                out = self.out_dir()
                _, err = self.convert_ok([ckpt, "--stats", fx.stats, "--config", cfg, "-o", out] +
                                         (inspect or ["--no-inspect"]))
                self.assertIn("observation.encoder: wan2.2-vae, latent_mean / latent_std of upstream's WanVideoVAE38 "
                              "(48 channels)", err)
                with open(os.path.join(out, "config.json")) as f:
                    config = json.load(f)
                obs = config["observation"]
                self.assertEqual(list(obs), ["latent_h", "latent_w", "encoder", "latent_mean", "latent_std"])
                self.assertEqual(obs["encoder"], "wan2.2-vae")
                self.assertEqual(obs["latent_mean"], upstream_wan_vae.LATENT_MEAN)
                self.assertEqual(obs["latent_std"], upstream_wan_vae.LATENT_STD)
                self.assertEqual(config["video"]["in_dim"], 48)

    def test_step_none(self):
        fx = self.fx["robotwin"]
        payload = dict(fx.payload, step=None)
        ckpt = self.write_checkpoint(payload)
        out = self.out_dir()
        self.convert_ok([ckpt, "--stats", fx.stats, "--task", "robotwin", "--config", fx.config, "-o", out,
                         "--no-inspect"])
        with open(os.path.join(out, "config.json")) as f:
            self.assertIsNone(json.load(f)["source"]["step"])

    def test_q01_q99_and_constant_modes(self):
        fx = self.fx["libero"]
        for mode, expect in (("q01/q99", None), ("-1/1", (0.0, 1 - 1e-8)), ("0/0", (0.0, 1 - 1e-8))):
            with self.subTest(mode=mode):
                cfg = self.write_config("libero", lambda c: c["data"]["train"]["processor"].update(
                    norm_default_mode=mode))
                out = self.out_dir()
                self.convert_ok([fx.ckpt, "--stats", fx.stats, "--config", cfg, "-o", out, "--no-inspect"])
                with open(os.path.join(out, "stats.json")) as f:
                    got = json.load(f)
                s = fx.stats_data["action"]["default"]
                for i in range(7):
                    if expect is None:
                        lo, hi = s["global_q01"][i], s["global_q99"][i]
                        if hi - lo < 1e-4:
                            want = (lo, 1 - 1e-8)
                        else:
                            want = ((hi + lo) / 2, (hi - lo) / 2 - 1e-8)
                    else:
                        want = expect
                    self.assertEqual((got["action"]["mean"][i], got["action"]["std"][i]), want)
                with open(os.path.join(out, "config.json")) as f:
                    self.assertEqual(json.load(f)["source"]["stats_mode"], mode)

    def test_force_replaces_existing_export(self):
        fx = self.fx["robotwin"]
        out = self.out_dir()
        os.makedirs(out)
        with open(os.path.join(out, "old-marker"), "w") as f:
            f.write("old")
        self.assertRefused(fx.args(out, "--no-inspect"), "already exists", "--force")
        self.assertTrue(os.path.exists(os.path.join(out, "old-marker")), "the old export must be untouched")
        self.convert_ok(fx.args(out, "--no-inspect", "--force"))
        self.assertFalse(os.path.exists(os.path.join(out, "old-marker")), "--force must replace the directory")
        self.assertEqual(sorted(os.listdir(out)), ["config.json", "model.safetensors", "stats.json"])
        self.assertEqual(leftovers(os.path.dirname(out)), [])

    def test_failed_validation_leaves_nothing_and_keeps_the_old_export(self):
        """A `wam` that refuses: nothing written, no temporary left, an old export (--force) untouched."""
        fx = self.fx["robotwin"]
        false = shutil.which("false")
        out = self.out_dir()
        self.assertRefused(fx.args(out, "--wam", false), "wam inspect refused", out=out)
        os.makedirs(out)
        with open(os.path.join(out, "old-marker"), "w") as f:
            f.write("old")
        self.assertRefused(fx.args(out, "--wam", false, "--force"), "wam inspect refused")
        self.assertEqual(os.listdir(out), ["old-marker"])
        self.assertEqual(leftovers(os.path.dirname(out)), [])

    def test_interrupt_leaves_nothing(self):
        """SIGINT and SIGTERM while the result is being validated (a slow fake wam): the temporary is removed."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            with self.subTest(signal=sig.name):
                fx = self.fx["robotwin"]
                work = tempfile.mkdtemp(dir=self.tmp, prefix="slow.")
                started = os.path.join(work, "started")
                fake = os.path.join(work, "wam")
                with open(fake, "w") as f:
                    f.write(f"#!/bin/sh\ntouch {started}\nexec sleep 60\n")
                os.chmod(fake, 0o755)
                out = self.out_dir()
                p = subprocess.Popen([SCRIPT] + fx.args(out, "--wam", fake),
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                deadline = time.time() + 60
                while not os.path.exists(started) and time.time() < deadline and p.poll() is None:
                    time.sleep(0.05)
                self.assertTrue(os.path.exists(started), "the fake wam never started")
                self.assertNotEqual(leftovers(os.path.dirname(out)), [], "the temporary should exist mid-run")
                p.send_signal(sig)
                _, err = p.communicate(timeout=60)
                self.assertEqual(p.returncode, 1, err)
                self.assertIn(f"interrupted ({sig.name}); nothing was written", err)
                self.assertNotIn("Traceback", err)
                self.assertFalse(os.path.exists(out))
                self.assertEqual(leftovers(os.path.dirname(out)), [])


class RefusalTest(Base):
    """One test per refusal, each asserting its message; none may leave anything behind."""

    def convert_variant(self, payload, *fragments, task="robotwin"):
        fx = self.fx[task]
        ckpt = self.write_checkpoint(payload)
        out = self.out_dir()
        return self.assertRefused([ckpt, "--stats", fx.stats, "--task", task, "--config", fx.config, "-o", out,
                                   "--no-inspect"], ckpt, *fragments, out=out)

    def test_unknown_top_level_key(self):
        payload = dict(self.fx["robotwin"].payload, ema={"w": torch.zeros(1)})
        self.convert_variant(payload, "unknown top-level key 'ema'")

    def test_legacy_dit_payload(self):
        payload = {"dit": collections.OrderedDict(
            (k[len("mixtures.video."):], v) for k, v in self.fx["robotwin"].payload["mot"].items()
            if k.startswith("mixtures.video."))}
        self.convert_variant(payload, "legacy", '{"dit": ...}', "video expert alone")

    def test_missing_top_level_key(self):
        payload = dict(self.fx["robotwin"].payload)
        del payload["proprio_encoder"]
        self.convert_variant(payload, "missing top-level key 'proprio_encoder'")

    def test_bad_proprio_encoder(self):
        payload = dict(self.fx["robotwin"].payload)
        payload["proprio_encoder"] = dict(payload["proprio_encoder"], extra=torch.zeros(2))
        self.convert_variant(payload, "proprio_encoder: expected exactly the keys 'weight' and 'bias'")

    def test_bad_step_and_dtype_fields(self):
        self.convert_variant(dict(self.fx["robotwin"].payload, step="12"), "step: expected an integer or None")
        self.convert_variant(dict(self.fx["robotwin"].payload, torch_dtype=16), "torch_dtype: expected a string")

    def test_non_tensor_in_mot(self):
        payload = dict(self.fx["robotwin"].payload)
        payload["mot"] = collections.OrderedDict(payload["mot"], **{"mixtures.video.note": "hello"})
        self.convert_variant(payload, "mot['mixtures.video.note']: expected a tensor")

    def test_not_a_torch_zip(self):
        fx = self.fx["robotwin"]
        bad = os.path.join(tempfile.mkdtemp(dir=self.tmp), "garbage.pt")
        with open(bad, "wb") as f:
            f.write(b"not a checkpoint at all" * 10)
        out = self.out_dir()
        self.assertRefused([bad, "--stats", fx.stats, "--config", fx.config, "-o", out, "--no-inspect"],
                           bad, "not a torch zip archive", out=out, real=True)

    def test_weights_only_load_fails(self):
        import argparse
        fx = self.fx["robotwin"]
        bad = self.write_checkpoint({"mot": argparse.Namespace(x=1)})
        out = self.out_dir()
        self.assertRefused([bad, "--stats", fx.stats, "--config", fx.config, "-o", out, "--no-inspect"],
                           bad, "cannot be loaded with torch.load(weights_only=True)", out=out)

    def test_contradicting_dimension_task(self):
        """--task libero on a (tiny) RoboTwin checkpoint: every contradiction named, with both values."""
        fx = self.fx["robotwin"]
        out = self.out_dir()
        line = self.assertRefused([fx.ckpt, "--stats", self.fx["libero"].stats, "--task", "libero", "-o", out,
                                   "--no-inspect"], out=out)
        self.assertIn("action.action_dim: --task libero says 7, the checkpoint's "
                      "mixtures.action.action_encoder.weight implies 14", line)
        self.assertIn("context.proprio_dim: --task libero says 8, the checkpoint's proprio_encoder.weight implies 14",
                      line)
        self.assertIn("video.hidden_dim: --task libero says 3072, the checkpoint's "
                      "mixtures.video.patch_embedding.weight implies 64", line)
        self.assertIn("video.num_layers: --task libero says 30, the checkpoint's mixtures.video.blocks.1.* implies 2",
                      line)
        self.assertIn("action.num_heads x action.head_dim: --task libero says 24 x 128 = 3072", line)

    def test_contradicting_dimension_config(self):
        fx = self.fx["robotwin"]
        out = self.out_dir()
        cfg = self.fx["libero"].config
        line = self.assertRefused([fx.ckpt, "--stats", self.fx["libero"].stats, "--config", cfg, "-o", out,
                                   "--no-inspect"], out=out)
        self.assertIn(f"action.action_dim: {cfg}'s data.train.processor.action_output_dim says 7, the "
                      f"checkpoint's mixtures.action.action_encoder.weight implies 14", line)
        self.assertNotIn("hidden_dim", line)  # the widths agree

    def test_contradicting_ffn_and_heads(self):
        fx = self.fx["robotwin"]
        out = self.out_dir()
        cfg = self.write_config("robotwin", lambda c: (c["model"]["video_dit_config"].update(ffn_dim=96),
                                                       c["model"]["action_dit_config"].update(attn_head_dim=8),
                                                       c["model"]["video_dit_config"].update(attn_head_dim=8)))
        line = self.assertRefused([fx.ckpt, "--stats", fx.stats, "--config", cfg, "-o", out, "--no-inspect"], out=out)
        self.assertIn("video.ffn_dim: " + cfg + "'s model.video_dit_config.ffn_dim says 96, the checkpoint's "
                      "mixtures.video.blocks.0.ffn.0.weight implies 128", line)
        self.assertIn("video.num_heads x video.head_dim: ", line)
        self.assertIn("say 2 x 8 = 16, the checkpoint's mixtures.video.blocks.0.self_attn.norm_q.weight implies 48",
                      line)

    def test_head_size_upstream_cannot_run(self):
        # 3 heads x 16 has the fixture's 48 attention width, but 16 // 3 = 5 is odd: upstream's 3D RoPE fails on it.
        fx = self.fx["robotwin"]
        out = self.out_dir()
        cfg = self.write_config("robotwin", lambda c: [c["model"][k].update(num_heads=3, attn_head_dim=16)
                                                       for k in ("video_dit_config", "action_dit_config")])
        line = self.assertRefused([fx.ckpt, "--stats", fx.stats, "--config", cfg, "-o", out, "--no-inspect"], out=out)
        self.assertIn("video.head_dim: ", line)
        self.assertIn("upstream's 3D RoPE needs head_dim // 3 even, got 5", line)

    def test_missing_mot_tensor(self):
        payload = dict(self.fx["robotwin"].payload)
        mot = collections.OrderedDict(payload["mot"])
        del mot["mixtures.video.blocks.1.ffn.2.bias"]
        del mot["mixtures.action.head.bias"]
        payload["mot"] = mot
        self.convert_variant(payload, "2 missing: mixtures.video.blocks.1.ffn.2.bias [64], "
                                      "mixtures.action.head.bias [14]")

    def test_extra_mot_tensor(self):
        payload = dict(self.fx["robotwin"].payload)
        payload["mot"] = collections.OrderedDict(
            payload["mot"],
            **{"mixtures.action.interval_embedding.0.weight": torch.zeros(32, 16, dtype=torch.bfloat16)})
        self.convert_variant(payload, "1 unexpected: mixtures.action.interval_embedding.0.weight [32, 16]")

    def test_misshapen_mot_tensor(self):
        payload = dict(self.fx["robotwin"].payload)
        mot = collections.OrderedDict(payload["mot"])
        mot["mixtures.action.blocks.1.norm3.weight"] = torch.ones(31, dtype=torch.bfloat16)
        payload["mot"] = mot
        self.convert_variant(payload, "1 misshapen: mixtures.action.blocks.1.norm3.weight [31] (expected [32])")

    def test_unsupported_stats_modes(self):
        fx = self.fx["libero"]
        cases = (
            (lambda p: p.update(norm_default_mode="mean/std"),
             "stats mode 'mean/std' (CFG's data.train.processor.norm_default_mode): not one the engine can "
             "express"),
            (lambda p: p.update(norm_default_mode="quantile"), "stats mode 'quantile'"),
            (lambda p: p.update(use_stepwise_action_norm=True), "use_stepwise_action_norm: True: stepwise action"),
            (lambda p: p.update(norm_exception_mode={"action": {"default": "z-score"}}),
             "norm_exception_mode: per-key exception modes (action.default: z-score)"),
        )
        for mutate, fragment in cases:
            with self.subTest(fragment=fragment):
                cfg = self.write_config("libero", lambda c: mutate(c["data"]["train"]["processor"]))
                out = self.out_dir()
                self.assertRefused([fx.ckpt, "--stats", fx.stats, "--config", cfg, "-o", out, "--no-inspect"],
                                   fragment.replace("CFG", cfg), out=out)

    def test_bad_stats_file(self):
        fx = self.fx["robotwin"]
        good = fx.stats_data

        def variant(mutate):
            data = copy.deepcopy(good)
            mutate(data)
            return self.write_stats(data)

        cases = (
            (lambda d: d["state"]["default"]["global_mean"].pop(), "state.default.global_mean: expected 14 numbers, "
                                                                   "got 13"),
            (lambda d: d["action"]["default"].pop("global_std"), "action.default.global_std: missing"),
            (lambda d: d["action"].update(default2=d["action"].pop("default")), "action.default: missing"),
            (lambda d: d.pop("state"), "state: missing"),
            (lambda d: d["action"]["default"]["global_mean"].__setitem__(3, "x"),
             "action.default.global_mean[3]: expected a finite number, got \"x\""),
            (lambda d: d["state"]["default"]["global_std"].__setitem__(2, -1.0),
             "state.default.global_std[2]: a standard deviation cannot be negative"),
            (lambda d: d["state"].update(other={}), "state: keys other than 'default' ('other')"),
        )
        for mutate, fragment in cases:
            with self.subTest(fragment=fragment):
                stats = variant(mutate)
                out = self.out_dir()
                self.assertRefused([fx.ckpt, "--stats", stats, "--config", fx.config, "-o", out, "--no-inspect"],
                                   stats, fragment, out=out)
        with self.subTest("NaN"):
            stats = self.write_stats(good)
            with open(stats) as f:
                text = f.read()
            with open(stats, "w") as f:
                f.write(text.replace(str(good["state"]["default"]["global_mean"][0]), "NaN", 1))
            out = self.out_dir()
            self.assertRefused([fx.ckpt, "--stats", stats, "--config", fx.config, "-o", out, "--no-inspect"],
                               "state.default.global_mean[0]: expected a finite number, got NaN", out=out)

    def test_bad_config(self):
        fx = self.fx["robotwin"]
        cases = (
            (lambda c: c["model"]["action_dit_config"].pop("hidden_dim"),
             "does not give action.hidden_dim (a training run's config.yaml has them; or pass --task"),
            (lambda c: c["model"].update(proprio_dim=7),
             "model.proprio_dim: 7 differs from data.train.processor.proprio_output_dim (14)"),
            (lambda c: c["model"].update(_target_="fastwam.runtime.create_fastwam_idm"),
             "model._target_: 'fastwam.runtime.create_fastwam_idm' is not the plain FastWAM model"),
            (lambda c: c["model"]["action_dit_config"].update(num_heads=4),
             "action.num_heads: " ),
            (lambda c: c["data"]["train"].update(video_size=[100, 96]), "data.train.video_size: [100, 96] is not a "
                                                                        "multiple of 16"),
            (lambda c: c["model"]["video_dit_config"].update(hidden_dim="wide"),
             "model.video_dit_config.hidden_dim: expected a positive integer, got 'wide'"),
        )
        for mutate, fragment in cases:
            with self.subTest(fragment=fragment):
                cfg = self.write_config("robotwin", mutate)
                out = self.out_dir()
                self.assertRefused([fx.ckpt, "--stats", fx.stats, "--config", cfg, "-o", out, "--no-inspect"],
                                   fragment, out=out)
        with self.subTest("not yaml"):
            cfg = os.path.join(tempfile.mkdtemp(dir=self.tmp), "config.yaml")
            with open(cfg, "w") as f:
                f.write("model: [unclosed\n")
            self.assertRefused([fx.ckpt, "--stats", fx.stats, "--config", cfg, "-o", self.out_dir(),
                                "--no-inspect"], cfg, "not valid YAML")

    def test_existing_output_without_force(self):
        fx = self.fx["robotwin"]
        out = self.out_dir()
        os.makedirs(out)
        self.assertRefused(fx.args(out, "--no-inspect"), f"-o {out}: already exists (pass --force")
        self.assertEqual(os.listdir(out), [])

    def test_never_overwrites_an_input(self):
        fx = self.fx["robotwin"]
        self.assertRefused(fx.args(fx.dir, "--no-inspect", "--force"), "refusing to overwrite an input")
        self.assertRefused(fx.args(fx.stats, "--no-inspect", "--force"), "refusing to overwrite an input")
        self.assertTrue(os.path.isfile(fx.ckpt) and os.path.isfile(fx.stats))

    def test_usage_errors_are_one_line(self):
        fx = self.fx["robotwin"]
        self.assertRefused([fx.ckpt, "-o", self.out_dir()], "--stats", real=True)
        self.assertRefused([fx.ckpt, "--stats", fx.stats, "-o", self.out_dir(), "--no-inspect"],
                           "give --task robotwin|libero")
        self.assertRefused(fx.args(self.out_dir(), "--shard-gb", "0"), "--shard-gb")
        self.assertRefused(fx.args(self.out_dir(), "--wam", "/nonexistent/wam"), "--wam /nonexistent/wam: not an "
                                                                                 "executable file")
        self.assertRefused([os.path.join(self.tmp, "absent.pt"), "--stats", fx.stats, "--task", "robotwin",
                            "-o", self.out_dir()], "absent.pt: no such file")


class TaskPresetTest(unittest.TestCase):
    """The released architecture (spec section 2), which no tiny fixture can exercise end to end."""

    def test_presets(self):
        from fastwam_import import architecture
        video = {"hidden_dim": 3072, "ffn_dim": 14336, "num_heads": 24, "head_dim": 128, "num_layers": 30,
                 "text_dim": 4096, "freq_dim": 256, "eps": 1e-6, "in_dim": 48, "out_dim": 48, "patch_size": [1, 2, 2]}
        action = {"hidden_dim": 1024, "ffn_dim": 4096, "num_heads": 24, "head_dim": 128, "num_layers": 30,
                  "text_dim": 4096, "freq_dim": 256, "eps": 1e-6, "horizon": 32}
        for task, (a, p, h, w, mode) in {"robotwin": (14, 14, 24, 20, "z-score"),
                                         "libero": (7, 8, 14, 28, "min/max")}.items():
            want = {f"video.{k}": v for k, v in video.items()}
            want.update({f"action.{k}": v for k, v in action.items()})
            want.update({"action.action_dim": a, "context.proprio_dim": p, "observation.latent_h": h,
                         "observation.latent_w": w, "stats.mode": mode, "context.text_len": 128,
                         "schedule.shift": 5.0})
            self.assertEqual(architecture.task_preset(task), want, task)
            arch = architecture.resolve(task, None)
            names = architecture.expected_tensors(arch)
            self.assertEqual(len(names), 15 + 27 * 30 + 14 + 27 * 30 + 2)  # 1649 mot tensors + proprio (spec 1.2)
            params = sum(math.prod(s) for s in names.values())
            # spec 1.2: RoboTwin 6,020,749,518 parameters, LIBERO 6,020,710,599
            self.assertEqual(params, {"robotwin": 6_020_749_518, "libero": 6_020_710_599}[task])
            config = architecture.config_sections(arch)
            self.assertNotIn("interval", config)
            self.assertEqual(config["observation"], {"latent_h": h, "latent_w": w})

    def test_encoder_fields(self):
        """observation.encoder / latent_mean / latent_std for the released in_dim 48 (../shared/specs/pixels.md 1.2,
        upstream WanVideoVAE38.__init__ l.1360-1375, restated independently in tests/reference/upstream_wan_vae.py);
        none for another in_dim."""
        from fastwam_import import architecture, vae
        for task in ("robotwin", "libero"):
            in_dim = architecture.config_sections(architecture.resolve(task, None))["video"]["in_dim"]
            fields, why_not = vae.observation_fields(in_dim)
            self.assertIsNone(why_not)
            self.assertEqual(fields, {"encoder": "wan2.2-vae", "latent_mean": upstream_wan_vae.LATENT_MEAN,
                                      "latent_std": upstream_wan_vae.LATENT_STD})
            self.assertEqual((len(fields["latent_mean"]), len(fields["latent_std"])), (48, 48))
            self.assertTrue(all(s > 0 for s in fields["latent_std"]))
        fields, why_not = vae.observation_fields(16)
        self.assertIsNone(fields)
        self.assertIn("feed obs_latent", why_not)

    def test_canvas(self):
        """observation.canvas per task, every number from ../shared/specs/pixels.md section 2 (upstream's
        deploy_policy.py and eval_libero_single.py); none for a latent that is not the release's."""
        from fastwam_import import canvas

        def cam(name, fit, size, at, rotate):
            return {"name": name, "fit": fit, "size": size, "at": at, "rotate180": rotate}
        want = {
            "robotwin": {"height": 384, "width": 320, "resample": "pil-bilinear", "cameras": [
                cam("head", "stretch", [256, 320], [0, 0], False), cam("left", "stretch", [128, 160], [256, 0], False),
                cam("right", "stretch", [128, 160], [256, 160], False)]},
            "libero": {"height": 224, "width": 448, "resample": "pil-bilinear", "cameras": [
                cam("agentview", "cover", [224, 224], [0, 0], True), cam("wrist", "cover", [224, 224], [0, 224], True)]},
        }
        for task, (h, w) in {"robotwin": (24, 20), "libero": (14, 28)}.items():
            self.assertEqual(canvas.canvas_section(task, h, w), (want[task], None), task)
            section, why_not = canvas.canvas_section(task, h // 2, w // 2)
            self.assertIsNone(section)
            self.assertIn("feed obs_latent", why_not)
        self.assertIsNone(canvas.canvas_section(None, 24, 20)[0])


class TextTest(Base):
    def test_fixture_cache(self):
        fx = self.fx["robotwin"]
        cache = fx.paths["text_cache"]
        out = os.path.join(os.path.dirname(self.out_dir()), "text.safetensors")
        L, D = fixture.TINY["text_len"], fixture.TINY["video"]["text_dim"]
        stdout, err = self.convert_ok(["text", cache, "-o", out, "--text-len", L, "--text-dim", D, *inspect_args()])
        tensors, metadata = safetensors_io.read(out)
        header = safetensors_io.read_header(out)[0]
        self.assertEqual({k: (v["dtype"], v["shape"]) for k, v in header.items()},
                         {"text": ("F32", [L, D]), "text_mask": ("F32", [L])})
        payload = torch.load(cache, weights_only=True)
        mask = payload["mask"].numpy()
        context = payload["context"].to(torch.float32).numpy()
        self.assertTrue(np.array_equal(tensors["text"][mask], context[mask]), "real rows must be exact")
        self.assertTrue(np.all(tensors["text"][~mask] == 0), "padded rows must be zeroed")
        self.assertTrue(np.any(context[~mask] != 0), "the fixture's padded rows are not zero (as upstream's cache)")
        self.assertTrue(np.array_equal(tensors["text_mask"], np.ones(L, np.float32)), "text_mask must be all ones")
        self.assertEqual(metadata["cache_sha256"], sha256(cache))
        self.assertEqual(leftovers(os.path.dirname(out)), [])

    def test_release_shape_defaults(self):
        """The default shape is the release's [128, 4096]."""
        payload = fixture.make_text_cache(seed=3, text_len=128, text_dim=4096, real_tokens=17)
        cache = self.write_checkpoint(payload, "abc.t5_len128.wan22ti2v5b.pt")
        out = os.path.join(os.path.dirname(self.out_dir()), "text.safetensors")
        self.convert_ok(["text", cache, "-o", out, "--no-inspect"])
        tensors, _ = safetensors_io.read(out)
        self.assertEqual(tensors["text"].shape, (128, 4096))
        self.assertTrue(np.all(tensors["text"][17:] == 0) and np.any(tensors["text"][:17] != 0))
        self.assertRefused(["text", cache, "-o", out, "--no-inspect"], "already exists")
        self.convert_ok(["text", cache, "-o", out, "--no-inspect", "--force"])

    def test_bad_caches(self):
        good = fixture.make_text_cache(seed=1)
        cases = (
            (dict(good, context=good["context"][:, :8]), "context: shape [16, 8], expected [16, 32]"),
            (dict(good, mask=good["mask"][:4]), "mask: shape [4], expected [16]"),
            (dict(good, mask=good["mask"].to(torch.uint8)), "mask: dtype torch.uint8, expected torch.bool"),
            (dict(good, context=good["context"].to(torch.int32)), "context: dtype torch.int32"),
            ({"context": good["context"]}, "missing key 'mask'"),
            (dict(good, prompt=torch.zeros(1)), "unknown key 'prompt'"),
        )
        for payload, fragment in cases:
            with self.subTest(fragment=fragment):
                cache = self.write_checkpoint(payload, "bad.pt")
                out = os.path.join(os.path.dirname(self.out_dir()), "text.safetensors")
                self.assertRefused(["text", cache, "-o", out, "--text-len", 16, "--text-dim", 32, "--no-inspect"],
                                   cache, fragment, out=out)
        with self.subTest("default shape"):
            cache = self.write_checkpoint(good, "small.pt")
            self.assertRefused(["text", cache, "-o", os.path.join(self.tmp, "t.safetensors"), "--no-inspect"],
                               "context: shape [16, 32], expected [128, 4096]")
        with self.subTest("input as output"):
            cache = self.write_checkpoint(good, "self.pt")
            self.assertRefused(["text", cache, "-o", cache, "--force", "--no-inspect", "--text-len", 16,
                                "--text-dim", 32], "refusing to overwrite an input")


TASK = "put the red block in the basket"  # the fixture's text cache is of DEFAULT_PROMPT.format(task=TASK)


class TextIntoTest(Base):
    """`text --into DIR`: entries of the engine's text cache (runtime/text_cache.h), named by the prompt's hash."""

    L, D = fixture.TINY["text_len"], fixture.TINY["video"]["text_dim"]

    def into(self, caches, *extra, into=None):
        into = into or os.path.join(os.path.dirname(self.out_dir()), "cache")
        args = ["text", *caches, "--into", into, "--text-len", self.L, "--text-dim", self.D, *extra]
        return into, args

    def entry(self, prompt):
        return f"{hashlib.sha256(prompt.encode('utf-8')).hexdigest()}.t5_len{self.L}.wan22ti2v5b.safetensors"

    def test_entry_from_the_fixture_cache(self):
        cache = self.fx["robotwin"].paths["text_cache"]
        prompt = fixture.DEFAULT_PROMPT.format(task=TASK)
        for extra, stored in (([], None), (["--instruction", TASK], prompt), (["--prompt", prompt], prompt)):
            with self.subTest(extra=extra):
                into, args = self.into([cache], *extra, *inspect_args())
                self.convert_ok(args)
                self.assertEqual(os.listdir(into), [self.entry(prompt)], "one entry, named by the prompt's sha256")
                path = os.path.join(into, self.entry(prompt))
                header, metadata, _ = safetensors_io.read_header(path)
                self.assertEqual({k: (v["dtype"], v["shape"]) for k, v in header.items()},
                                 {"text": ("BF16", [self.L, self.D]), "text_mask": ("U8", [self.L])})
                tensors, _ = safetensors_io.read(path, bf16="bits")
                payload = torch.load(cache, weights_only=True)
                mask = payload["mask"].numpy()
                bits = payload["context"].view(torch.int16).numpy().view(np.uint16)
                self.assertTrue(np.array_equal(tensors["text"][mask], bits[mask]), "real rows: the cache's bf16 bits")
                self.assertTrue(np.all(tensors["text"][~mask] == 0), "pad rows zeroed")
                self.assertTrue(np.array_equal(tensors["text_mask"], mask.astype(np.uint8)), "the tokenizer's mask")
                self.assertEqual(metadata["prompt_sha256"], hashlib.sha256(prompt.encode("utf-8")).hexdigest())
                self.assertEqual(metadata.get("prompt"), stored)
                self.assertEqual(metadata["cache_sha256"], sha256(cache))
                self.assertEqual(leftovers(into), [])

    def test_several_files_and_force(self):
        prompts = [fixture.DEFAULT_PROMPT.format(task=t) for t in ("open the drawer", "close the drawer")]
        parent = tempfile.mkdtemp(dir=self.tmp, prefix="many.")
        caches = []
        for i, prompt in enumerate(prompts):
            caches.append(os.path.join(parent, fixture.text_cache_name(prompt, self.L)))
            torch.save(fixture.make_text_cache(seed=10 + i, real_tokens=3 + i), caches[-1])
        into, args = self.into(caches, "--instruction", "close the drawer", "--no-inspect")
        self.convert_ok(args)
        self.assertEqual(sorted(os.listdir(into)), sorted(self.entry(p) for p in prompts))
        _, meta, _ = safetensors_io.read_header(os.path.join(into, self.entry(prompts[1])))
        self.assertEqual(meta["prompt"], prompts[1])
        _, meta, _ = safetensors_io.read_header(os.path.join(into, self.entry(prompts[0])))
        self.assertNotIn("prompt", meta)
        before = sha256(os.path.join(into, self.entry(prompts[0])))
        # Never overwritten without --force, and a refusal writes nothing at all.
        self.assertRefused(args, "--into", self.entry(prompts[0]), "already exists", "--force")
        self.assertEqual(sha256(os.path.join(into, self.entry(prompts[0]))), before)
        self.convert_ok(args + ["--force"])
        self.assertEqual(leftovers(into), [])

    def test_refusals(self):
        cache = self.fx["robotwin"].paths["text_cache"]
        into, _ = self.into([cache])
        wrong = fixture.DEFAULT_PROMPT.format(task="another task")
        renamed = os.path.join(tempfile.mkdtemp(dir=self.tmp, prefix="renamed."), "text.pt")
        shutil.copy(cache, renamed)
        other_encoder = os.path.join(os.path.dirname(renamed), os.path.basename(cache).replace("wan22ti2v5b", "t5xxl"))
        shutil.copy(cache, other_encoder)
        cases = (
            (["--instruction", "another task"], [cache], [f"prompt {wrong!r}", "which no input file is named by"]),
            (["--template", "{task}"], [cache], ["--template: formats --instruction, and none was given"]),
            (["--instruction", TASK, "--template", "{task} {x}"], [cache], ["field {x} is not {task}"]),
            (["--instruction", ""], [cache], ["--instruction: empty"]),
            ([], [renamed], [renamed, "not named as upstream names its cache files", "--prompt"]),
            ([], [other_encoder], ["text encoder 't5xxl', not 'wan22ti2v5b'"]),
            ([], [cache, cache], ["of the same prompt"]),
        )
        for extra, caches, fragments in cases:
            with self.subTest(extra=extra, caches=caches):
                _, args = self.into(caches, *extra, "--no-inspect", into=into)
                self.assertRefused(args, *fragments)
                self.assertFalse(os.path.exists(into), "a refusal must not even make the directory")
        self.assertRefused(["text", cache, "--into", into, "--no-inspect"], "named for t5_len16, but --text-len is 128")
        self.assertRefused(["text", renamed, "--into", into, "--instruction", TASK, "--no-inspect"],
                           "context: shape [16, 32], expected [128, 4096]")
        with self.subTest("renamed file with its prompt"):
            _, args = self.into([renamed], "--instruction", TASK, "--no-inspect", into=into)
            _, _, err = run(args)
            self.assertIn("does not carry its prompt's hash", err)
            self.assertEqual(os.listdir(into), [self.entry(fixture.DEFAULT_PROMPT.format(task=TASK))])
        with self.subTest("-o takes one file and no prompt"):
            out = os.path.join(self.tmp, "t.safetensors")
            self.assertRefused(["text", cache, cache, "-o", out, "--no-inspect"], "-o writes one input file")
            self.assertRefused(["text", cache, "-o", out, "--instruction", TASK, "--no-inspect"], "--instruction: only with --into")
            self.assertRefused(["text", cache, "--no-inspect"], "one of the arguments -o/--output --into is required")


class EngineTest(Base):
    """The engine itself on the converted teacher: `wam inspect` accepts it and the reference executor runs it."""

    def setUp(self):
        if not find_wam():
            self.skipTest("no wam binary (pass --wam PATH or set WAM)")

    def test_wam_runs_the_converted_teacher(self):
        for task in ("robotwin", "libero"):
            with self.subTest(task=task):
                fx = self.fx[task]
                out = self.out_dir()
                self.convert_ok(fx.args(out, "--wam", find_wam()))
                r = subprocess.run([find_wam(), "inspect", out, "--json"], stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True)
                self.assertEqual(r.returncode, 0, r.stderr)
                result = os.path.join(os.path.dirname(out), "run.safetensors")
                r = subprocess.run([find_wam(), "run", out, "--policy", "fixed:4", "-o", result, "--seed", "1"],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                self.assertEqual(r.returncode, 0, r.stderr)
                tensors, _ = safetensors_io.read(result)
                action = tensors["action"]
                self.assertEqual(action.shape, (32, fixture.TASKS[task]["action_dim"]))
                self.assertTrue(np.all(np.isfinite(action)))

    def test_instruction_from_the_cache_equals_the_text_input(self):
        """`wam run --instruction TASK --text-cache DIR` (an entry from --into) is the call `--inputs TEXT` (from -o)
        makes, bit for bit: both feed upstream's zeroed pads and all-ones mask."""
        fx = self.fx["robotwin"]
        export = self.out_dir()
        self.convert_ok(fx.args(export, "--no-inspect"))
        parent = os.path.dirname(export)
        cache, text, into = fx.paths["text_cache"], os.path.join(parent, "text.safetensors"), os.path.join(parent, "c")
        L, D = fixture.TINY["text_len"], fixture.TINY["video"]["text_dim"]
        self.convert_ok(["text", cache, "-o", text, "--text-len", L, "--text-dim", D, "--no-inspect"])
        self.convert_ok(["text", cache, "--into", into, "--text-len", L, "--text-dim", D, "--no-inspect"])
        outs = []
        for name, args in (("a", ["--inputs", text]), ("b", ["--instruction", TASK, "--text-cache", into])):
            outs.append(os.path.join(parent, f"{name}.safetensors"))
            r = subprocess.run([find_wam(), "run", export, "--policy", "fixed:2", "--seed", "4", "-o", outs[-1], *args],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            self.assertEqual(r.returncode, 0, r.stderr)
        a, b = (safetensors_io.read(o)[0] for o in outs)
        for key in ("action", "action_normalized", "preview"):
            self.assertTrue(np.array_equal(a[key], b[key]), f"{key} differs")
        fed = safetensors_io.read(text)[0]
        self.assertTrue(np.array_equal(b["text"], fed["text"]), "the output's text is what -o converts")
        self.assertTrue(np.array_equal(b["text_mask"], np.ones(L, np.uint8)), "fed with upstream's all-ones mask")
        self.assertTrue(np.all(b["text"][5:] == 0) and np.any(b["text"][:5] != 0))  # the fixture's 5 real tokens


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


if __name__ == "__main__":
    argv = sys.argv[:1]
    rest = sys.argv[1:]
    while rest:
        arg = rest.pop(0)
        if arg == "--wam" and rest:
            WAM = rest.pop(0)
        elif arg.startswith("--wam="):
            WAM = arg.split("=", 1)[1]
        else:
            argv.append(arg)
    if WAM and not (os.path.isfile(WAM) and os.access(WAM, os.X_OK)):
        sys.exit(f"import_fastwam_test.py: --wam {WAM}: not an executable file")
    unittest.main(argv=argv, verbosity=2)
