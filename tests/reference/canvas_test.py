#!/usr/bin/python3
"""The camera canvas (runtime/canvas.h, runtime/pil_resize.h, runtime/image_file.h) against Debian's Pillow,
byte for byte.

    /usr/bin/python3 tests/reference/canvas_test.py --wam PATH --probe PATH [unittest options]

--wam is the `wam` binary (`wam canvas`), --probe the test helper pil_resize_probe (tests/runtime/), which
decodes an image file, resizes it with the engine's Pillow-exact resize and writes a PNG. ctest passes both.

- ResizeTest: random and structured RGB images of odd and even sizes, up- and downscaled on one or both axes,
  against `Image.resize((w, h), Image.BILINEAR)`.
- DecodeTest: gray (1, 2, 4 and 8 bits), gray + alpha, palette (4 and 8 bits) and RGBA PNGs against
  `Image.open(p).convert("RGB")`; 16-bit PNGs, other formats, damaged PNGs and truncated JPEGs refused, naming
  the file; JPEG accepted.
- CanvasTest: `wam canvas` on both tasks' deployment canvases (the observation.canvas that scripts/import-fastwam
  writes for --task) against upstream's deployment code restated (upstream_canvas.py): the u8 canvas and the
  float32 pixels `x * (2/255) - 1` bit for bit; the synthetic presets' canvases (`wam synth --task`) against a
  Pillow canvas built from their config; a bundle's canvas equal to its export's; the errors.
"""

import argparse
import json
import os
import struct
import subprocess
import sys
import tempfile
import unittest
import zlib

import numpy as np
from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(ROOT, "scripts"))

import safetensors_io  # noqa: E402
import upstream_canvas  # noqa: E402
from fastwam_import import architecture, canvas as converter_canvas  # noqa: E402

WAM = PROBE = None  # set in __main__


def run(args):
    r = subprocess.run([str(a) for a in args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return r.returncode, r.stdout, r.stderr


def images(rng, h, w):
    """Named RGB u8 images of h x w: noise, and structures where resampling errors show (edges, impulses,
    saturated stripes, gradients)."""
    y, x = np.mgrid[0:h, 0:w]
    out = {"noise": rng.integers(0, 256, (h, w, 3), dtype=np.uint8)}
    checker = ((y // 3 + x // 2) % 2 * 255).astype(np.uint8)
    out["checker"] = np.stack([checker, 255 - checker, checker // 2], axis=-1)
    impulses = np.zeros((h, w, 3), np.uint8)
    impulses[::7, ::5] = (255, 128, 1)
    out["impulses"] = impulses
    stripes = np.where((x % 4 < 2)[..., None], np.uint8(255), np.uint8(0)).repeat(3, axis=-1)
    out["stripes"] = stripes
    out["gradient"] = np.stack([(x * 255 // max(w - 1, 1)), (y * 255 // max(h - 1, 1)),
                                ((x + y) * 255 // max(h + w - 2, 1))], axis=-1).astype(np.uint8)
    return out


def write_gray_png(path, values, bits):
    """A gray PNG of 1, 2 or 4 bits per pixel, written by hand (Pillow writes only 1 and 8)."""
    rows = []
    for row in values:
        packed, acc, n = bytearray(), 0, 0
        for v in row:
            acc, n = (acc << bits) | int(v), n + bits
            if n == 8:
                packed.append(acc)
                acc, n = 0, 0
        if n:
            packed.append(acc << (8 - n))
        rows.append(b"\0" + bytes(packed))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    h, w = values.shape
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, bits, 0, 0, 0, 0)) +
                chunk(b"IDAT", zlib.compress(b"".join(rows))) + chunk(b"IEND", b""))


def pil_resize(image, h, w):
    return np.asarray(Image.fromarray(image, mode="RGB").resize((w, h), resample=Image.BILINEAR))


def read_png(path):
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


class Base(unittest.TestCase):
    def setUp(self):
        self.tmp_dir = tempfile.TemporaryDirectory(prefix="canvas-test-")
        self.tmp = self.tmp_dir.name

    def tearDown(self):
        self.tmp_dir.cleanup()

    def path(self, name):
        return os.path.join(self.tmp, name)

    def save(self, name, array_or_image):
        image = array_or_image if isinstance(array_or_image, Image.Image) else Image.fromarray(array_or_image)
        path = self.path(name)
        image.save(path)
        return path

    def probe(self, jobs):
        """jobs: [(input path, out_h, out_w, output path)]: the engine's decode + resize of each."""
        args = [PROBE]
        for job in jobs:
            args += list(job)
        rc, _, err = run(args)
        self.assertEqual(rc, 0, err)

    def assertRefused(self, args, *fragments):
        rc, out, err = run(args)
        self.assertEqual(rc, 1, f"expected a refusal, got exit {rc}:\n{out}{err}")
        lines = err.strip().splitlines()
        self.assertEqual(len(lines), 1, err)
        for fragment in fragments:
            self.assertIn(fragment, lines[0])


class ResizeTest(Base):
    # (in_h, in_w, out_h, out_w): the canvases' own (RoboTwin 480 x 640 and 240 x 320 cameras, 320 -> 160),
    # one axis only, odd sizes both ways, extreme ratios, 1 x 1 in and out, and the same size (a copy).
    CASES = [(480, 640, 256, 320), (240, 320, 256, 320), (240, 320, 128, 160), (480, 640, 240, 320),
             (240, 320, 240, 160), (240, 320, 120, 320), (1, 1, 224, 224), (1, 1, 1, 1), (3, 7, 224, 224),
             (511, 513, 224, 224), (513, 511, 224, 224), (256, 256, 224, 224), (257, 255, 225, 223),
             (5, 3, 17, 9), (100, 1, 37, 1), (1, 100, 1, 37), (33, 999, 7, 5), (2, 2, 3, 3), (1000, 3, 1, 1),
             (224, 299, 224, 299), (299, 224, 224, 224), (7, 11, 13, 5), (64, 64, 63, 65)]

    def test_bit_exact_with_pillow(self):
        rng = np.random.default_rng(0)
        jobs, expected = [], []
        for in_h, in_w, out_h, out_w in self.CASES:
            for kind, image in images(rng, in_h, in_w).items():
                name = f"{kind}-{in_h}x{in_w}-{out_h}x{out_w}"
                jobs.append((self.save(name + ".in.png", image), out_h, out_w, self.path(name + ".out.png")))
                expected.append((name, pil_resize(image, out_h, out_w)))
        self.probe(jobs)
        mismatched = []
        for (name, want), job in zip(expected, jobs):
            got = read_png(job[3])
            if got.shape != want.shape or not np.array_equal(got, want):
                diff = "shape " + str(got.shape) if got.shape != want.shape else \
                    f"{int((got != want).sum())} bytes differ, at most by {int(np.abs(got.astype(int) - want).max())}"
                mismatched.append(f"{name}: {diff}")
        self.assertEqual(mismatched, [], "resizes that differ from Pillow")
        print(f"resize: {len(jobs)} images ({len(self.CASES)} size pairs) equal to Pillow {Image.__version__}",
              file=sys.stderr)

    def test_size_limits(self):
        src = self.save("one.png", np.zeros((1, 1, 3), np.uint8))
        rc, _, err = run([PROBE, src, 0, 5, self.path("x.png")])
        self.assertEqual(rc, 1)
        self.assertIn("output size 0 x 5", err)


class DecodeTest(Base):
    def test_modes_convert_to_rgb_as_pillow(self):
        rng = np.random.default_rng(1)
        rgba = rng.integers(0, 256, (13, 17, 4), dtype=np.uint8)
        base = Image.fromarray(rgba[..., :3])
        made = {
            "rgb": base,
            "gray": Image.fromarray(rgba[..., 0]),
            "gray-alpha": Image.fromarray(rgba[..., :2], mode="LA"),
            "rgba": Image.fromarray(rgba, mode="RGBA"),
            "bilevel": Image.fromarray(rgba[..., 0] > 127),
            "palette": base.quantize(colors=37),
        }
        palette_alpha = base.quantize(colors=12)
        palette_alpha.info["transparency"] = 3
        made["palette-transparency"] = palette_alpha
        jobs, want = [], {}
        # Gray of 2 and 4 bits (Pillow does not write them), and a 4-bit palette.
        for bits in (2, 4):
            path = self.path(f"gray{bits}.png")
            write_gray_png(path, rng.integers(0, 1 << bits, (13, 17)), bits)
            made[f"gray{bits}"] = None
        base.quantize(colors=12).save(self.path("palette4.png"), bits=4)
        made["palette4"] = None
        for name, image in made.items():
            path = self.save(name + ".png", image) if image is not None else self.path(name + ".png")
            jobs.append((path, 13, 17, self.path(name + ".out.png")))
            with Image.open(path) as again:
                want[name] = np.asarray(again.convert("RGB"))
        self.probe(jobs)
        for (name, _), job in zip(made.items(), jobs):
            self.assertTrue(np.array_equal(read_png(job[3]), want[name]), f"{name}: differs from convert('RGB')")

    def test_refusals_name_the_file(self):
        wide = self.save("deep.png", Image.fromarray(np.full((4, 5), 40000, np.uint16)))
        with Image.open(wide) as im:
            self.assertIn(im.mode, ("I;16", "I"))  # a 16-bit PNG
        self.assertRefused([PROBE, wide, 4, 5, self.path("o.png")], "deep.png", "16-bit")
        text = self.path("notes.png")
        with open(text, "w") as f:
            f.write("not an image\n")
        self.assertRefused([PROBE, text, 4, 5, self.path("o.png")], "notes.png", "not a PNG or JPEG")
        good = self.save("good.png", np.zeros((20, 30, 3), np.uint8))
        with open(good, "rb") as f:
            head = f.read(40)
        damaged = self.path("damaged.png")
        with open(damaged, "wb") as f:
            f.write(head)
        self.assertRefused([PROBE, damaged, 4, 5, self.path("o.png")], "damaged.png", "damaged or truncated PNG")
        with open(good, "rb") as f:
            flipped = bytearray(f.read())
        flipped[flipped.find(b"IDAT") + 6] ^= 1
        with open(damaged, "wb") as f:
            f.write(flipped)
        self.assertRefused([PROBE, damaged, 4, 5, self.path("o.png")], "damaged.png", "'IDAT', fails its CRC")
        self.assertRefused([PROBE, self.path("absent.png"), 4, 5, self.path("o.png")], "absent.png", "no such file")
        bmp = self.path("image.bmp")
        Image.fromarray(np.zeros((4, 5, 3), np.uint8)).save(bmp)
        self.assertRefused([PROBE, bmp, 4, 5, self.path("o.png")], "image.bmp", "not a PNG or JPEG")

    def test_jpeg(self):
        """Accepted; equal to Pillow's decode only if both use the same JPEG decoder, so only reported."""
        rng = np.random.default_rng(2)
        image = np.asarray(Image.fromarray(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)).resize((64, 48)))
        path = self.path("frame.jpg")
        Image.fromarray(image).save(path, quality=90)
        self.probe([(path, 48, 64, self.path("frame.out.png"))])
        got = read_png(self.path("frame.out.png"))
        with Image.open(path) as im:
            want = np.asarray(im.convert("RGB"))
        self.assertEqual(got.shape, want.shape)
        self.assertLessEqual(np.abs(got.astype(int) - want).mean(), 2.0)
        print(f"jpeg: OpenCV's decode {'equals' if np.array_equal(got, want) else 'differs from'} Pillow's",
              file=sys.stderr)
        # Cut short: Pillow refuses it ("image file is truncated"), and so does the engine, which libjpeg alone
        # would not (it fills the rest with gray).
        with open(path, "rb") as f:
            data = f.read()
        short = self.path("short.jpg")
        with open(short, "wb") as f:
            f.write(data[:len(data) // 2])
        with Image.open(short) as im:
            self.assertRaises(OSError, im.load)
        self.assertRefused([PROBE, short, 48, 64, self.path("o.png")], "short.jpg", "a truncated JPEG")


class CanvasTest(Base):
    def release_config(self, task):
        """A config.json with the observation.canvas scripts/import-fastwam writes for the released model."""
        arch = architecture.resolve(task, None)
        config = architecture.config_sections(arch)
        obs = config["observation"]
        section, why_not = converter_canvas.canvas_section(task, obs["latent_h"], obs["latent_w"])
        self.assertIsNone(why_not)
        obs["canvas"] = section
        path = self.path(f"{task}-config.json")
        with open(path, "w") as f:
            json.dump(config, f)
        return path, section

    def wam_canvas(self, model, frames, tag):
        paths = [self.save(f"{tag}-{i}.png", frame) for i, frame in enumerate(frames)]
        out = self.path(f"{tag}.safetensors")
        rc, stdout, err = run([WAM, "canvas", model, "--images", ",".join(paths), "-o", out])
        self.assertEqual(rc, 0, err)
        self.assertIn("wrote " + out, stdout)
        tensors, metadata = safetensors_io.read(out)
        header = safetensors_io.read_header(out)[0]
        return tensors, metadata, header

    def check(self, model, frames, want, tag):
        tensors, _, header = self.wam_canvas(model, frames, tag)
        h, w = want.shape[:2]
        self.assertEqual({k: (v["dtype"], v["shape"]) for k, v in header.items()},
                         {"canvas": ("U8", [h, w, 3]), "pixels": ("F32", [3, h, w])})
        got = tensors["canvas"]
        self.assertTrue(np.array_equal(got, want),
                        f"{tag}: {int((got != want).sum())} of {want.size} canvas bytes differ from upstream's")
        pixels = upstream_canvas.pixels(want)
        self.assertTrue(np.array_equal(tensors["pixels"].view(np.uint32), pixels.view(np.uint32)),
                        f"{tag}: pixels differ from upstream's float32 x * (2/255) - 1")

    def test_robotwin_deployment_canvas(self):
        config, section = self.release_config("robotwin")
        self.assertEqual((section["height"], section["width"]), (384, 320))
        rng = np.random.default_rng(3)
        # (head, wrist) sizes: the sim D435 (320 x 240, W x H), a real 640 x 480, odd sizes, the tiles' own, 1 x 1.
        for head, wrist in [((240, 320), (240, 320)), ((480, 640), (480, 640)), ((251, 333), (97, 131)),
                            ((256, 320), (128, 160)), ((1, 1), (3, 2))]:
            frames = [images(rng, *head)["noise"], images(rng, *wrist)["checker"], images(rng, *wrist)["noise"]]
            want = upstream_canvas.robotwin_canvas(*frames)
            self.check(config, frames, want, f"robotwin-{head[0]}x{head[1]}")
            self.assertTrue(np.array_equal(upstream_canvas.config_canvas(section, frames), want))

    def test_libero_deployment_canvas(self):
        config, section = self.release_config("libero")
        self.assertEqual((section["height"], section["width"]), (224, 448))
        rng = np.random.default_rng(4)
        # robosuite's 256 x 256, the dataset's 512 x 512, wide and tall (cropped across either axis), the tile's
        # own size, odd sizes whose cover sizes round half to even or not.
        for agent, wrist in [((256, 256), (256, 256)), ((512, 512), (512, 512)), ((200, 300), (300, 200)),
                             ((224, 224), (255, 257)), ((1, 3), (333, 111)), ((448, 224), (225, 450))]:
            frames = [images(rng, *agent)["noise"], images(rng, *wrist)["gradient"]]
            want = upstream_canvas.libero_canvas(*frames)
            self.check(config, frames, want, f"libero-{agent[0]}x{agent[1]}-{wrist[0]}x{wrist[1]}")
            self.assertTrue(np.array_equal(upstream_canvas.config_canvas(section, frames), want))

    def test_synth_canvases_and_bundle(self):
        rng = np.random.default_rng(5)
        for task in ("robotwin", "libero"):
            export = self.path(f"synth-{task}")
            rc, _, err = run([WAM, "synth", "--preset", "tiny", "--task", task, "-o", export])
            self.assertEqual(rc, 0, err)
            with open(os.path.join(export, "config.json")) as f:
                section = json.load(f)["observation"]["canvas"]
            if task == "libero":  # the release's latent at every preset: the converter's very section
                self.assertEqual(section, converter_canvas.CANVASES["libero"])
            frames = [images(rng, 240, 320)["noise"] for _ in section["cameras"]]
            want = upstream_canvas.config_canvas(section, frames)
            self.check(export, frames, want, f"synth-{task}")
        # The canvas survives `wam convert`: the bundle's manifest keeps the section.
        bundle = self.path("libero.wamb")
        rc, _, err = run([WAM, "convert", export, "-o", bundle])
        self.assertEqual(rc, 0, err)
        self.check(bundle, frames, want, "bundle")
        rc, out, err = run([WAM, "inspect", bundle, "--json"])
        self.assertEqual(rc, 0, err)
        self.assertEqual(json.loads(out)["model"]["canvas"], section)
        rc, out, err = run([WAM, "inspect", export])
        self.assertIn("canvas: 224 x 448 (pil-bilinear), images in order: agentview 224x224 at [0,0] cover rotated 180;",
                      out)

    def test_png_output_and_errors(self):
        config, section = self.release_config("libero")
        frames = [self.save(f"f{i}.png", np.full((256, 256, 3), 30 * i, np.uint8)) for i in range(3)]
        out = self.path("canvas.png")
        rc, stdout, err = run([WAM, "canvas", config, "--images", frames[0], "--images", frames[1], "-o", out])
        self.assertEqual(rc, 0, err)
        self.assertIn("agentview: " + frames[0] + " 256 x 256, rotated 180, cover (resized to 224 x 224, cropped)",
                      stdout)
        self.assertTrue(np.array_equal(read_png(out), upstream_canvas.libero_canvas(read_png(frames[0]),
                                                                                    read_png(frames[1]))))
        self.assertRefused([WAM, "canvas", config, "--images", frames[0], "-o", out],
                           "--images: expected 2 images, one per camera in this order: agentview, wrist; got 1",
                           'no image for camera "wrist"')
        self.assertRefused([WAM, "canvas", config, "--images", ",".join(frames), "-o", out], "got 3 (1 more")
        self.assertRefused([WAM, "canvas", config, "--images", frames[0] + "," + self.path("absent.png"), "-o", out],
                           "absent.png: no such file")
        self.assertRefused([WAM, "canvas", config, "--images", ",".join(frames[:2]), "-o", self.path("c.jpg")],
                           "expected a .png or .safetensors file name")
        with open(config) as f:
            plain = json.load(f)
        del plain["observation"]["canvas"]
        bare = self.path("bare.json")
        with open(bare, "w") as f:
            json.dump(plain, f)
        self.assertRefused([WAM, "canvas", bare, "--images", ",".join(frames[:2]), "-o", out],
                           "has no observation.canvas")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--wam", required=True)
    parser.add_argument("--probe", required=True)
    args, rest = parser.parse_known_args()
    WAM, PROBE = args.wam, args.probe
    unittest.main(argv=[sys.argv[0]] + rest)
