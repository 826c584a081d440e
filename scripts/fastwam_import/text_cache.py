"""The `text` subcommand: upstream's training text cache into the engine's `text` input (spec 1.4, mismatch 8).

upstream scripts/precompute_text_embeds.py writes one file per prompt, <sha256(prompt)>.t5_len128.wan22ti2v5b.pt
= {"context": bf16 [128, 4096] (umt5-xxl), "mask": bool [128] (the tokenizer's attention mask)}, its padded
rows NOT zeroed. What the model sees (RobotVideoDataset._get in training, FastWAM.encode_prompt at inference)
is the context with the rows where mask is false set to 0, and an all-ones mask: zeroed rows still give keys and
values (text_embedding's biases), and upstream attends to all of them. So we write
    text       F32 [L, D]  the context upcast exactly, rows with mask false zeroed
    text_mask  F32 [L]     all ones
(docs/run-io.md: `text` F32 [L, text_dim], `text_mask` F32 or U8 [L]).
"""

import torch

from .checkpoint import load_restricted
from .common import Refusal

FLOAT_DTYPES = (torch.bfloat16, torch.float16, torch.float32)


def convert(path, text_len, text_dim):
    """-> (OrderedDict of the two output tensors, number of real (mask true) rows)."""
    payload = load_restricted(path, "text-embedding cache")
    if not isinstance(payload, dict):
        raise Refusal(f"{path}: the top level is a {type(payload).__name__}, not the dict {{\"context\", \"mask\"}} "
                      f"of a text cache")
    keys = list(payload)
    unknown = [k for k in keys if k not in ("context", "mask")]
    if unknown:
        raise Refusal(f"{path}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} "
                      f"(a text cache has exactly 'context' and 'mask')")
    for k in ("context", "mask"):
        if k not in payload:
            raise Refusal(f"{path}: missing key {k!r} (a text cache has exactly 'context' and 'mask')")
        if not isinstance(payload[k], torch.Tensor):
            raise Refusal(f"{path}: {k}: expected a tensor, got {type(payload[k]).__name__}")
    context, mask = payload["context"], payload["mask"]
    if context.dtype not in FLOAT_DTYPES:
        raise Refusal(f"{path}: context: dtype {context.dtype}, expected a float (the cache is torch.bfloat16)")
    if list(context.shape) != [text_len, text_dim]:
        raise Refusal(f"{path}: context: shape {list(context.shape)}, expected [{text_len}, {text_dim}] "
                      f"(context.text_len x text_dim; --text-len / --text-dim change them)")
    if mask.dtype != torch.bool:
        raise Refusal(f"{path}: mask: dtype {mask.dtype}, expected torch.bool")
    if list(mask.shape) != [text_len]:
        raise Refusal(f"{path}: mask: shape {list(mask.shape)}, expected [{text_len}]")

    text = context.detach().to(torch.float32).clone()  # bf16 / f16 -> f32 is exact
    text[~mask] = 0.0
    bad = (~torch.isfinite(text)).nonzero()
    if len(bad):
        row, col = (int(x) for x in bad[0])
        raise Refusal(f"{path}: context[{row}, {col}] = {float(context[row, col])}: not finite (in a real token's "
                      f"row)")
    out = {"text": text.contiguous(), "text_mask": torch.ones(text_len, dtype=torch.float32)}
    return out, int(mask.sum())
