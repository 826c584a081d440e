#!/usr/bin/python3
"""Tests of scripts/embed-instructions up to where it needs the model.

    /usr/bin/python3 tests/scripts/embed_instructions_test.py [unittest options]

The encoding itself needs transformers, a FastWAM checkout and umt5-xxl's files, none of which this project's
machines have, so it is NOT tested here (the script says so too). What is: the prompts it would embed, their
sha256 and entry names (`--dry-run`, against hashlib and upstream's naming), every refusal before the model
loads, and that the missing pieces are named, each one, in a single error line.
"""

import hashlib
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import unittest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
SCRIPT = os.path.join(ROOT, "scripts", "embed-instructions")
UPSTREAM_PROMPT = "A video recorded from a robot's point of view executing the following instruction: {task}"


def run(*args):
    r = subprocess.run([SCRIPT, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return r.returncode, r.stdout, r.stderr


def entry(prompt, text_len=128):
    return f"{hashlib.sha256(prompt.encode('utf-8')).hexdigest()}.t5_len{text_len}.wan22ti2v5b.safetensors"


class EmbedInstructionsTest(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.mkdtemp(prefix="embed_instructions_test.")
        self.into = os.path.join(self.tmp, "cache")

    def tearDown(self):
        shutil.rmtree(self.tmp, ignore_errors=True)

    def dry_run(self, *args):
        rc, out, err = run("--into", self.into, "--dry-run", *args)
        self.assertEqual(rc, 0, err)
        return [json.loads(line) for line in out.splitlines()]

    def refused(self, *args, fragments=()):
        rc, out, err = run(*args)
        self.assertEqual(rc, 1, f"expected a refusal:\n{out}\n{err}")
        lines = [l for l in err.splitlines() if l.strip()]
        self.assertEqual(len(lines), 1, f"expected one line:\n{err}")
        self.assertTrue(lines[0].startswith("embed-instructions: error: "), lines[0])
        self.assertNotIn("Traceback", err)
        for f in fragments:
            self.assertIn(f, lines[0])
        return lines[0]

    def test_prompts_hashes_and_names(self):
        got = self.dry_run("--instruction", "put the red block in the basket", "--prompt", "a whole prompt",
                           "--instruction", "put the red block in the basket")  # a repeat is embedded once
        want = [UPSTREAM_PROMPT.format(task="put the red block in the basket"), "a whole prompt"]
        self.assertEqual([g["prompt"] for g in got], want)
        for g, p in zip(got, want):
            self.assertEqual(g["prompt_sha256"], hashlib.sha256(p.encode("utf-8")).hexdigest())
            self.assertEqual(g["entry"], entry(p))
            self.assertFalse(g["exists"])
        self.assertEqual(got[0]["entry"],  # independent of hashlib: the C++ test's vector (tests/runtime)
                         "0fe47dedbe7415e1a8c348441824555f22ceef8ea915d5e360c2f19adb76df61.t5_len128.wan22ti2v5b.safetensors")
        self.assertFalse(os.path.exists(self.into), "a dry run writes nothing")

    def test_instruction_files_templates_and_models(self):
        listing = os.path.join(self.tmp, "tasks.txt")
        with open(listing, "w", encoding="utf-8") as f:
            f.write("open the drawer\n\n  \nstapeln Sie die Schüsseln\r\n")
        got = self.dry_run("--instructions", listing, "--template", "{{robot}} {task}.")
        self.assertEqual([g["prompt"] for g in got], ["{robot} open the drawer.", "{robot} stapeln Sie die Schüsseln."])
        # --model: the export's own template and text_len name the entries.
        export = os.path.join(self.tmp, "export")
        os.makedirs(export)
        with open(os.path.join(export, "config.json"), "w") as f:
            json.dump({"context": {"text_len": 16, "proprio_dim": 14, "prompt_template": "do {task}"}}, f)
        got = self.dry_run("--instruction", "x", "--model", export)
        self.assertEqual((got[0]["prompt"], got[0]["entry"]), ("do x", entry("do x", 16)))
        got = self.dry_run("--instruction", "x", "--model", os.path.join(export, "config.json"), "--text-len", "64")
        self.assertEqual(got[0]["entry"], entry("do x", 64))
        with open(os.path.join(export, "config.json"), "w") as f:
            json.dump({"context": {"text_len": 16, "proprio_dim": 14}}, f)
        self.refused("--into", self.into, "--instruction", "x", "--model", export,
                     fragments=["--model", "no context.prompt_template"])

    def test_refusals_before_the_model(self):
        cases = (
            ((), ["nothing to embed"]),
            (("--instruction", ""), ["--instruction: empty"]),
            (("--prompt", ""), ["--prompt: empty"]),
            (("--instruction", "x", "--template", "no field"), ["--template 'no field'", "no {task} field"]),
            (("--instruction", "x", "--template", "{task} {where}"), ["field {where} is not {task}"]),
            (("--instruction", "x", "--template", "{task!r}"), ["field {task!r} is not {task}"]),
            (("--instruction", "x", "--template", "{task} }"), ["Single '}'"]),
            (("--instructions", os.path.join(self.tmp, "none.txt")), ["--instructions", "cannot read"]),
            (("--instruction", "x", "--force", "--skip-existing"), ["not allowed with argument"]),
        )
        for args, fragments in cases:
            with self.subTest(args=args):
                self.refused("--into", self.into, *args, fragments=fragments)
        self.refused("--into", os.path.join(self.tmp, "no", "cache"), "--instruction", "x",
                     fragments=["the parent directory", "does not exist"])
        afile = os.path.join(self.tmp, "afile")
        open(afile, "w").close()
        self.refused("--into", afile, "--instruction", "x", fragments=["exists and is not a directory"])
        self.assertFalse(os.path.exists(self.into))

    def test_existing_entries_are_never_overwritten_without_force(self):
        os.makedirs(self.into)
        prompt = UPSTREAM_PROMPT.format(task="x")
        path = os.path.join(self.into, entry(prompt))
        with open(path, "wb") as f:
            f.write(b"kept")
        self.assertTrue(self.dry_run("--instruction", "x")[0]["exists"])
        self.refused("--into", self.into, "--instruction", "x", fragments=[entry(prompt), "already exists", "--force"])
        rc, _, err = run("--into", self.into, "--instruction", "x", "--skip-existing")  # nothing left to compute
        self.assertEqual(rc, 0, err)
        self.assertIn("kept (--skip-existing)", err)
        with open(path, "rb") as f:
            self.assertEqual(f.read(), b"kept")

    def test_missing_pieces_are_each_named(self):
        needed = ["torch", "transformers", "safetensors", "einops"]
        absent = [m for m in needed if importlib.util.find_spec(m) is None]
        line = self.refused("--into", self.into, "--instruction", "x", "--fastwam-src", self.tmp,
                            "--encoder", os.path.join(self.tmp, "enc.safetensors"),
                            fragments=["cannot encode here, missing: "])
        for m in absent:
            self.assertIn(f"the Python module {m!r}", line)
        for m in set(needed) - set(absent):
            self.assertNotIn(f"the Python module {m!r}", line)
        self.assertIn(f"--fastwam-src {self.tmp} has no fastwam/ package", line)
        self.assertIn(f"--encoder {os.path.join(self.tmp, 'enc.safetensors')} (no such file)", line)
        self.assertIn("tokenizer directory (--tokenizer DIR)", line)
        self.assertFalse(os.path.exists(self.into), "nothing is made before the model runs")
        # Without --fastwam-src, an installed fastwam is looked for (this project installs none).
        if importlib.util.find_spec("fastwam") is None:
            line = self.refused("--into", self.into, "--instruction", "x", fragments=["upstream's fastwam package"])

    def test_help_says_it_is_untested_here(self):
        rc, out, _ = run("--help")
        self.assertEqual(rc, 0)
        self.assertIn("Untested here", out)
        with open(SCRIPT, encoding="utf-8") as f:
            self.assertIn("UNTESTED HERE", f.read())


if __name__ == "__main__":
    unittest.main(verbosity=2)
