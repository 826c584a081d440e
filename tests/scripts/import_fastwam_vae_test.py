#!/usr/bin/python3
"""Tests of `scripts/import-fastwam vae Wan2.2_VAE.pth -o VAE.safetensors` (docs/import-fastwam.md, "vae").

    /usr/bin/python3 tests/scripts/import_fastwam_vae_test.py [--wam PATH] [unittest options]

`wam` (the converter's final `wam inspect`, and `wam convert --vae` of the result) comes from --wam, else $WAM,
else build/tools/wam; without one the conversions run with --no-inspect and EngineTest is skipped (ctest passes it).

The expected names, shapes and order come from tests/reference/upstream_wan_vae.py (upstream's module tree
restated, independent of the converter's own list), the bits from the state dict written, the hashes from hashlib.
The state dicts are written as upstream's files are: torch.save of an OrderedDict (Wan2.2_VAE.pth), optionally
under 'model_state' and with FastWAM's `model.` prefix (upstream helpers/state_dict_converters.py).
"""

import collections
import hashlib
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
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(ROOT, "tests", "reference"))
sys.path.insert(0, os.path.join(ROOT, "scripts"))

import import_fastwam_test as base  # noqa: E402  (run, find_wam, leftovers: the converter's test helpers)
import safetensors_io  # noqa: E402
import upstream_wan_vae as uv  # noqa: E402


def sha256(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def state_dict(dim=16, z=48, seed=0, dtype=torch.float32, decoder=True):
    """upstream's VideoVAE38_ state dict in its order (encoder, conv1, then conv2 and some decoder tensors)."""
    sd = uv.make_state_dict(dim, z, seed, unused=decoder)
    return collections.OrderedDict((k, v.to(dtype)) for k, v in sd.items())


class Base(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.mkdtemp(prefix="import_fastwam_vae_test.")

    @classmethod
    def tearDownClass(cls):
        shutil.rmtree(cls.tmp, ignore_errors=True)

    def save(self, payload, name="Wan2.2_VAE.pth"):
        path = os.path.join(tempfile.mkdtemp(dir=self.tmp, prefix="in."), name)
        torch.save(payload, path)
        return path

    def out_path(self):
        return os.path.join(tempfile.mkdtemp(dir=self.tmp, prefix="out."), "vae.safetensors")

    def convert_ok(self, args, real=False):
        rc, out, err = base.run(["vae"] + list(args), real)
        self.assertEqual(rc, 0, f"converter failed:\n{err}")
        self.assertNotIn("Traceback", err)
        return out, err

    def assertRefused(self, args, *fragments, out=None, real=False):
        rc, _, err = base.run(["vae"] + list(args), real)
        self.assertEqual(rc, 1, f"expected a refusal, got exit {rc}:\n{err}")
        self.assertNotIn("Traceback", err)
        self.assertNotIn("internal error", err)
        errors = [l for l in err.splitlines() if l.startswith("import-fastwam: error: ")]
        self.assertEqual(len(errors), 1, f"expected exactly one error line:\n{err}")
        for f in fragments:
            self.assertIn(f, errors[0])
        if out is not None:
            self.assertFalse(os.path.exists(out), f"{out} must not be created by a refused conversion")
            self.assertEqual(base.leftovers(os.path.dirname(out)), [], "a temporary was left behind")
        return errors[0]


class ShapesTest(unittest.TestCase):
    def test_converter_list_is_upstreams(self):
        """The converter's own tensor list equals the restated module tree's, names, shapes and order, at the
        real size and at others (pixels.md 1.3: 86 tensors, 149.6 M parameters)."""
        from fastwam_import import vae
        for dim, z in ((160, 48), (16, 48), (8, 8), (24, 5)):
            want = uv.expected_shapes(dim, z)
            got = vae.encoder_shapes(dim, z)
            self.assertEqual(list(got), list(want), (dim, z))
            self.assertEqual({k: tuple(v) for k, v in got.items()}, dict(want), (dim, z))
        self.assertEqual(len(vae.encoder_shapes(160, 48)), 86)
        self.assertEqual(sum(int(np.prod(s)) for s in vae.encoder_shapes(160, 48).values()), 149_637_088)


class ConversionTest(Base):
    def check_output(self, out, src, sd, dtype_name):
        header, metadata, start = safetensors_io.read_header(out)
        self.assertEqual(start % 8, 0)
        want = uv.expected_shapes(int(sd["encoder.conv1.weight"].shape[0]), int(sd["encoder.head.2.weight"].shape[0]) // 2)
        order = sorted(header, key=lambda k: header[k]["data_offsets"][0])
        self.assertEqual(order, list(want), "the encoder + conv1 tensors in upstream's order, unprefixed, nothing else")
        tensors, _ = safetensors_io.read(out, bf16="bits")
        for name, shape in want.items():
            self.assertEqual(header[name]["dtype"], dtype_name, name)
            self.assertEqual(tuple(header[name]["shape"]), shape, name)
            t = sd[name]
            if dtype_name == "BF16":
                bits = t.contiguous().view(torch.int16).numpy().view(np.uint16)
            else:
                bits = t.to(torch.float32).numpy()  # exact (f32 kept, bf16 / f16 widened)
            self.assertTrue(np.array_equal(tensors[name], bits), f"{name}: values changed")
        self.assertEqual(metadata["converter"], "scripts/import-fastwam vae")
        self.assertEqual(metadata["source"], os.path.basename(src))
        self.assertEqual(metadata["source_sha256"], sha256(src))
        self.assertEqual((metadata["dim"], metadata["z_dim"]), (str(want["encoder.conv1.weight"][0]),
                                                                str(want["encoder.head.2.weight"][0] // 2)))
        self.assertEqual(base.leftovers(os.path.dirname(out)), [])

    def test_layouts(self):
        """F32 and BF16; plain, `model.`-prefixed, under 'model_state', both; with or without decoder / conv2."""
        for dtype, name in ((torch.float32, "F32"), (torch.bfloat16, "BF16")):
            for prefix in ("", "model."):
                for nested in (False, True):
                    for decoder in (True, False):
                        with self.subTest(dtype=name, prefix=prefix, nested=nested, decoder=decoder):
                            sd = state_dict(dtype=dtype, decoder=decoder, seed=len(prefix) + nested)
                            payload = collections.OrderedDict((prefix + k, v) for k, v in sd.items())
                            if nested:
                                payload = {"model_state": payload}
                            src = self.save(payload)
                            out = self.out_path()
                            real = dtype == torch.bfloat16 and prefix and nested and decoder  # once as a user runs it
                            stdout, err = self.convert_ok([src, "-o", out] + base.inspect_args(), real)
                            self.check_output(out, src, sd, name)
                            self.assertIn("validated 86 encoder tensors", err)
                            self.assertIn("width 16, z 48", err)
                            if decoder:
                                self.assertIn("left out 7 decoder / conv2 tensors", err)
                            if prefix:
                                self.assertIn("dropped the model. prefix from", err)
                            if base.find_wam():
                                self.assertIn("86 tensors", stdout)

    def test_real_size(self):
        """dim 160, z 48: the Wan2.2 VAE's own shapes (an f32 file of 600 MB)."""
        sd = state_dict(dim=160, z=48, decoder=False)
        src = self.save(sd)
        out = self.out_path()
        _, err = self.convert_ok([src, "-o", out, "--no-inspect"])
        self.assertIn("149,637,088 parameters, f32): width 160, z 48 (the Wan2.2 VAE)", err)
        self.check_output(out, src, sd, "F32")
        os.unlink(src)
        os.unlink(out)

    def test_float16_and_mixed_widen_to_f32(self):
        for label, convert in (("f16", lambda k, v: v.to(torch.float16)),
                               ("mixed", lambda k, v: v.to(torch.bfloat16) if "residual" in k else v)):
            with self.subTest(label):
                sd = collections.OrderedDict((k, convert(k, v)) for k, v in state_dict(decoder=False).items())
                src = self.save(sd)
                out = self.out_path()
                _, err = self.convert_ok([src, "-o", out, "--no-inspect"])
                self.assertIn("written as F32 (an exact widening)", err)
                self.check_output(out, src, sd, "F32")

    def test_other_top_level_keys_with_model_state(self):
        src = self.save({"model_state": state_dict(), "epoch": 3})
        _, err = self.convert_ok([src, "-o", self.out_path(), "--no-inspect"])
        self.assertIn("warning", err)
        self.assertIn("ignoring 1 other top-level key 'epoch'", err)

    def test_force(self):
        src = self.save(state_dict(decoder=False))
        out = self.out_path()
        self.convert_ok([src, "-o", out, "--no-inspect"])
        self.assertRefused([src, "-o", out, "--no-inspect"], f"-o {out}: already exists (pass --force")
        other = self.save(state_dict(seed=5, decoder=False))
        self.convert_ok([other, "-o", out, "--no-inspect", "--force"])
        self.assertEqual(safetensors_io.read_header(out)[1]["source_sha256"], sha256(other))
        self.assertRefused([src, "-o", src, "--no-inspect", "--force"], "refusing to overwrite an input")

    def test_failed_validation_leaves_nothing(self):
        src = self.save(state_dict(decoder=False))
        out = self.out_path()
        fake = os.path.join(self.tmp, "fake-wam")
        with open(fake, "w") as f:
            f.write("#!/bin/sh\necho 'wam: error: refused for the test' >&2\nexit 1\n")
        os.chmod(fake, 0o755)
        self.assertRefused([src, "-o", out, "--wam", fake], "wam inspect refused the converted result",
                           "refused for the test", out=out)


class RefusalTest(Base):
    def variant(self, mutate, prefix=""):
        sd = state_dict(decoder=True)
        mutate(sd)
        return self.save(collections.OrderedDict((prefix + k, v) for k, v in sd.items()))

    def test_tensor_set(self):
        cases = (
            (lambda sd: sd.pop("encoder.middle.1.proj.weight"), "1 missing: encoder.middle.1.proj.weight [64, 64, 1, 1]"),
            (lambda sd: sd.__setitem__("encoder.middle.1.extra.weight", torch.zeros(3)),
             "1 unexpected: PFXencoder.middle.1.extra.weight [3]"),
            (lambda sd: sd.__setitem__("encoder.downsamples.1.downsamples.0.shortcut.weight", torch.zeros(32, 17, 1, 1, 1)),
             "1 misshapen: PFXencoder.downsamples.1.downsamples.0.shortcut.weight [32, 17, 1, 1, 1] (expected "
             "[32, 16, 1, 1, 1])"),
            (lambda sd: sd.pop("encoder.downsamples.2.downsamples.2.time_conv.bias"),
             "missing: encoder.downsamples.2.downsamples.2.time_conv.bias [64]"),
            (lambda sd: sd.pop("conv1.bias"), "missing: conv1.bias [96]"),
            (lambda sd: sd.pop("encoder.conv1.weight"), "no tensor encoder.conv1.weight (it gives the VAE's width)"),
            (lambda sd: sd.__setitem__("encoder.head.2.weight", torch.zeros(95, 64, 3, 3, 3)),
             "encoder.head.2.weight has 95 output channels: expected 2 z"),
            (lambda sd: sd.__setitem__("encoder.head.2.weight", torch.zeros(96, 64)),
             "encoder.head.2.weight: shape [96, 64], expected 5 dimensions"),
            (lambda sd: sd.__setitem__("quant.weight", torch.zeros(2)),
             "1 tensor outside the VAE's encoder, conv1, conv2 and decoder (not a Wan2.2 VAE state dict?): PFXquant.weight"),
            (lambda sd: sd.__setitem__("encoder.conv1.bias", torch.zeros(16, dtype=torch.int64)),
             "PFXencoder.conv1.bias: dtype torch.int64 is not a floating-point weight"),
            (lambda sd: sd.__setitem__("encoder.conv1.bias", torch.zeros(16, dtype=torch.float64)),
             "1 tensor in float64 (PFXencoder.conv1.bias): the engine reads F32 or BF16"),
            (lambda sd: sd["encoder.head.0.gamma"].__setitem__((3, 0, 0, 0), float("nan")),
             "PFXencoder.head.0.gamma[3, 0, 0, 0]: nan is not finite"),
            (lambda sd: sd.__setitem__("encoder.conv1.bias", "zeros"), "PFXencoder.conv1.bias: expected a tensor, got str"),
        )
        for prefix in ("", "model."):
            for mutate, fragment in cases:
                with self.subTest(prefix=prefix, fragment=fragment):
                    src = self.variant(mutate, prefix)
                    out = self.out_path()
                    self.assertRefused([src, "-o", out, "--no-inspect"], src, fragment.replace("PFX", prefix), out=out)

    def test_same_tensor_twice(self):
        sd = state_dict(decoder=False)
        sd["model.encoder.conv1.bias"] = sd["encoder.conv1.bias"]
        src = self.save(sd)
        self.assertRefused([src, "-o", self.out_path(), "--no-inspect"],
                           "'encoder.conv1.bias' and 'model.encoder.conv1.bias' are the same tensor")

    def test_not_a_state_dict(self):
        cases = (
            ([1, 2], "the top level is a list, not a state dict"),
            ({"model_state": [1]}, "model_state: expected a dict of tensors (a state dict), got list"),
            ({3: torch.zeros(1)}, "key 3 is not a string"),
        )
        for payload, fragment in cases:
            with self.subTest(fragment=fragment):
                src = self.save(payload)
                self.assertRefused([src, "-o", self.out_path(), "--no-inspect"], src, fragment)
        text = os.path.join(self.tmp, "notes.pth")
        with open(text, "w") as f:
            f.write("not a checkpoint\n")
        self.assertRefused([text, "-o", self.out_path(), "--no-inspect"], "not a torch zip archive")
        pickled = self.save({"args": collections.Counter(a=1)})
        self.assertRefused([pickled, "-o", self.out_path(), "--no-inspect"],
                           "cannot be loaded with torch.load(weights_only=True)")
        self.assertRefused([os.path.join(self.tmp, "absent.pth"), "-o", self.out_path(), "--no-inspect"],
                           "absent.pth: no such file")
        self.assertRefused(["-o", self.out_path()], "the following arguments are required", real=True)


class EngineTest(Base):
    """The result is what `wam convert --vae` reads (needs the engine's VAE importer)."""

    def setUp(self):
        if not base.find_wam():
            self.skipTest("no wam binary (pass --wam PATH or set WAM)")

    def test_wam_convert_reads_it(self):
        wam = base.find_wam()
        export = os.path.join(tempfile.mkdtemp(dir=self.tmp), "export")
        r = subprocess.run([wam, "synth", "--family", "fastwam", "--preset", "tiny", "-o", export],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.assertEqual(r.returncode, 0, r.stderr)
        with open(os.path.join(export, "config.json")) as f:
            z = json.load(f)["video"]["in_dim"]
        for dtype in (torch.float32, torch.bfloat16):
            with self.subTest(dtype=dtype):
                sd = state_dict(dim=8, z=z, dtype=dtype)
                src = self.save({"model_state": collections.OrderedDict(("model." + k, v) for k, v in sd.items())})
                out = self.out_path()
                self.convert_ok([src, "-o", out, "--wam", wam])
                bundle = os.path.join(os.path.dirname(out), "m.wamb")
                r = subprocess.run([wam, "convert", export, "--vae", out, "-o", bundle], stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True)
                self.assertEqual(r.returncode, 0, r.stderr)


if __name__ == "__main__":
    argv = sys.argv[:1]
    rest = sys.argv[1:]
    while rest:
        arg = rest.pop(0)
        if arg == "--wam" and rest:
            base.WAM = rest.pop(0)
        elif arg.startswith("--wam="):
            base.WAM = arg.split("=", 1)[1]
        else:
            argv.append(arg)
    if base.WAM and not (os.path.isfile(base.WAM) and os.access(base.WAM, os.X_OK)):
        sys.exit(f"import_fastwam_vae_test.py: --wam {base.WAM}: not an executable file")
    unittest.main(argv=argv, verbosity=2)
