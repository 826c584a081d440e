#!/usr/bin/python3
"""Exports one action step u(x, t, r; context) of an export to ONNX for the ONNX Runtime peer (ort_peer.mjs).

    /usr/bin/python3 bench/peers/onnx_export.py EXPORT_DIR --inputs S0.safetensors -o OUT_DIR

The step is tests/reference/fastwam_reference.py's u() in float32 with LoRA merged, traced by torch.onnx.export
at opset 16 (torch 1.13 writes an empty LayerNorm scale at opset 17). Its inputs are x [H, A], t and r (0-dim:
the time and interval embeddings are computed in the graph, as an ONNX deployment would), context_mask (bool
[L+1]) and the prologue's per-layer tensors video.N.k, video.N.v, action.N.cross_k, action.N.cross_v; outputs
velocity [H, A] and hidden [H, C]. RoPE is real arithmetic on (2j, 2j+1) pairs and attention is matmul + masked
softmax + matmul, so every op is a standard one. Models over 2 GB get their weights as external data files.

OUT_DIR/step-check.safetensors holds the context of the first input's call, two cases (the preview (1, 0) on the
noise, and the K = 4 schedule's second interval on another x) as case.I.{x, t, r} with PyTorch's float32
case.I.velocity and case.I.hidden: ort_peer.mjs must reproduce them before it times anything.
"""

import argparse
import os
import sys
import time

import numpy as np
import torch
import torch.nn as nn

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from torch_peer import Peer, read_inputs  # noqa: E402
import safetensors_io  # noqa: E402  (tests/reference, on the path through torch_peer)

KINDS = ("video.{n}.k", "video.{n}.v", "action.{n}.cross_k", "action.{n}.cross_v")


class Step(nn.Module):
    """u(x, t, r; context) with flat tensor inputs; the action expert and interval embedding are submodules so
    that their weights become the graph's initializers."""

    def __init__(self, ref):
        super().__init__()
        self.action = ref.model.mixtures["action"]
        self.interval_embedding = ref.interval_embedding
        self.ref = ref  # not a Module: only its u() is used
        self.layers = len(self.action.blocks)

    def forward(self, x, t, r, context_mask, *context):
        pro = {"context_mask": context_mask}
        for n in range(self.layers):
            for j, kind in enumerate(KINDS):
                pro[kind.format(n=n)] = context[len(KINDS) * n + j]
        return self.ref.u(x, t, r, pro)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("export_dir")
    ap.add_argument("--inputs", required=True, help="a `wam run` output file (its inputs give the context)")
    ap.add_argument("-o", "--out", required=True, help="output directory (step.onnx, step-check.safetensors)")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)

    start = time.perf_counter()
    peer = Peer(args.export_dir, "fp32")
    ref = peer.ref
    inp = read_inputs(args.inputs)
    length = inp["text"].shape[0]
    text_mask = inp.get("text_mask", np.ones(length, np.float32))
    context_mask = np.concatenate([(text_mask != 0).astype(np.uint8), np.ones(1, np.uint8)])
    pro = ref.prologue(inp["text"], context_mask, ref.normalize_state(inp["state"]), inp["obs_latent"])
    del ref.model.mixtures["video"]  # the step never reads it: 4 GB less at base dims while exporting
    step = Step(ref).eval()
    names = [kind.format(n=n) for n in range(step.layers) for kind in KINDS]
    context = [pro[k].float().contiguous() for k in names]
    mask = pro["context_mask"]

    sig = ref.sigmas(4)
    rng = np.random.default_rng(1)
    cases = [(inp["noise"], 1.0, 0.0),
             (rng.standard_normal(inp["noise"].shape).astype(np.float32), float(sig[1]), float(sig[2]))]
    tensors = [("context_mask", mask.numpy().astype(np.uint8))] + [(k, c.numpy()) for k, c in zip(names, context)]
    for i, (x, t, r) in enumerate(cases):
        vel, hid = ref.u(x, t, r, pro)
        tensors += [(f"case.{i}.x", np.asarray(x, np.float32)), (f"case.{i}.t", np.float32([t])),
                    (f"case.{i}.r", np.float32([r])), (f"case.{i}.velocity", vel.numpy()),
                    (f"case.{i}.hidden", hid.numpy())]
    safetensors_io.write(os.path.join(args.out, "step-check.safetensors"), tensors)

    x0 = torch.as_tensor(cases[1][0])
    example = (x0, torch.tensor(cases[1][1], dtype=torch.float32), torch.tensor(cases[1][2], dtype=torch.float32),
               mask, *context)
    path = os.path.join(args.out, "step.onnx")
    with torch.no_grad():
        torch.onnx.export(step, example, path, opset_version=16, do_constant_folding=True,
                          input_names=["x", "t", "r", "context_mask"] + names, output_names=["velocity", "hidden"])
    size = sum(os.path.getsize(os.path.join(args.out, f)) for f in os.listdir(args.out))
    print(f"onnx_export: {path}: opset 16, {size / 1e9:.2f} GB with its data files, {time.perf_counter() - start:.0f} s",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
