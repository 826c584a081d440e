"""The `text` subcommand: upstream's training text cache into the engine's `text` input (spec 1.4, mismatch 8),
and the engine's text-cache entries (runtime/text_cache.h), which scripts/embed-instructions writes too.

upstream scripts/precompute_text_embeds.py writes one file per prompt, <sha256(prompt)>.t5_len128.wan22ti2v5b.pt
= {"context": bf16 [128, 4096] (umt5-xxl), "mask": bool [128] (the tokenizer's attention mask)}, its padded
rows NOT zeroed. What the model sees (RobotVideoDataset._get in training, FastWAM.encode_prompt at inference)
is the context with the rows where mask is false set to 0, and an all-ones mask: zeroed rows still give keys and
values (text_embedding's biases), and upstream attends to all of them.

`-o TEXT.safetensors` writes that as a call's input (docs/run-io.md):
    text       F32 [L, D]  the context upcast exactly, rows with mask false zeroed
    text_mask  F32 [L]     all ones
`--into DIR` writes a cache entry, DIR/<sha256>.t5_len<L>.wan22ti2v5b.safetensors, which `wam run --instruction`
reads and feeds the same way:
    text       BF16 [L, D] (F32 for a float32 or float16 cache)  the context, rows with mask false zeroed
    text_mask  U8 [L]      the tokenizer's mask
    __metadata__: prompt_sha256, prompt (when known), and where it came from
"""

import hashlib
import os
import re
import string

from .architecture import PROMPT_TEMPLATE as DEFAULT_TEMPLATE
from .common import Refusal

# torch is imported where tensors are handled: scripts/embed-instructions formats, hashes and names prompts, and
# reports a missing torch with everything else it lacks, before it needs any of it.

# The encoder of every entry: upstream names cache files after the model it loads umt5-xxl from, Wan-AI/Wan2.2-TI2V-5B,
# reduced to lowercase letters and digits (precompute_text_embeds.py _model_id_to_enc_id).
ENCODER_ID = "wan22ti2v5b"
UPSTREAM_NAME = re.compile(r"^([0-9a-f]{64})\.t5_len([0-9]+)\.([a-z0-9]+)\.pt$")


def sha256_text(text):
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def entry_name(prompt_hash, text_len):
    """The engine's entry name: upstream's cache file name with .safetensors."""
    return f"{prompt_hash}.t5_len{text_len}.{ENCODER_ID}.safetensors"


def check_template(template, flag="--template"):
    """Python's str.format restricted to the one field upstream fills, as importer/prompt_template.h: {task} at
    least once, {{ and }} literal braces, nothing else."""
    try:
        fields = list(string.Formatter().parse(template))
    except ValueError as e:  # a single '{' or '}'
        raise Refusal(f"{flag} {template!r}: {e} (write '{{{{' and '}}}}' for literal braces)") from None
    has_task = False
    for _, field, spec, conversion in fields:
        if field is None:
            continue
        shown = "{" + field + ("!" + conversion if conversion else "") + (":" + spec if spec else "") + "}"
        if field != "task" or spec or conversion:
            raise Refusal(f"{flag} {template!r}: field {shown} is not {{task}}, the only field (the instruction)")
        has_task = True
    if not has_task:
        raise Refusal(f"{flag} {template!r}: no {{task}} field, so the instruction would not be in the prompt")


def format_prompt(template, instruction, flag="--template"):
    check_template(template, flag)
    if instruction == "":
        raise Refusal("--instruction: empty (the task in words, e.g. \"put the red block in the basket\")")
    return template.format(task=instruction)


def load(path, text_len, text_dim):
    """An upstream cache file, checked: -> (context [L, D] float tensor, mask bool [L])."""
    import torch

    from .checkpoint import load_restricted

    float_dtypes = (torch.bfloat16, torch.float16, torch.float32)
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
    if context.dtype not in float_dtypes:
        raise Refusal(f"{path}: context: dtype {context.dtype}, expected a float (the cache is torch.bfloat16)")
    if list(context.shape) != [text_len, text_dim]:
        raise Refusal(f"{path}: context: shape {list(context.shape)}, expected [{text_len}, {text_dim}] "
                      f"(context.text_len x text_dim; --text-len / --text-dim change them)")
    if mask.dtype != torch.bool:
        raise Refusal(f"{path}: mask: dtype {mask.dtype}, expected torch.bool")
    if list(mask.shape) != [text_len]:
        raise Refusal(f"{path}: mask: shape {list(mask.shape)}, expected [{text_len}]")
    real = int(mask.sum())
    # The tokenizer's mask is the real tokens (at least </s>) then padding; the engine refuses anything else.
    if real == 0:
        raise Refusal(f"{path}: mask: no real token (a tokenized prompt has at least its end-of-sequence token)")
    if not bool(mask[:real].all()):
        raise Refusal(f"{path}: mask: not 1s then 0s (mask[{int((~mask[:real]).nonzero()[0])}] is false before a "
                      f"true one), so not a tokenizer's mask")
    bad = (~torch.isfinite(context[mask].to(torch.float32))).nonzero()
    if len(bad):
        row, col = (int(x) for x in bad[0])
        raise Refusal(f"{path}: context[{row}, {col}] = {float(context[row, col])}: not finite (in a real token's "
                      f"row)")
    return context.detach(), mask


def zero_pads(context, mask):
    """The context as the model sees it: rows where mask is false set to 0 (a copy; the dtype kept)."""
    text = context.clone()
    text[~mask] = 0
    return text.contiguous()


def convert(path, text_len, text_dim):
    """-o mode: -> (dict of the two output tensors, number of real (mask true) rows)."""
    import torch

    context, mask = load(path, text_len, text_dim)
    text = zero_pads(context.to(torch.float32), mask)  # bf16 / f16 -> f32 is exact
    out = {"text": text, "text_mask": torch.ones(text_len, dtype=torch.float32)}
    return out, int(mask.sum())


def entry_tensors(context, mask):
    """--into mode (and scripts/embed-instructions): -> (dtype name, dict of the entry's tensors). bf16 stays bf16,
    bit for bit (upstream's cache dtype); float16 and float32 become float32, exactly."""
    import torch

    dtype = "bf16" if context.dtype == torch.bfloat16 else "f32"
    text = zero_pads(context if dtype == "bf16" else context.to(torch.float32), mask)
    return dtype, {"text": text, "text_mask": mask.to(torch.uint8).contiguous()}


def parse_upstream_name(path):
    """-> (prompt hash, text_len, encoder id) from upstream's cache file name, or None when it is not one."""
    m = UPSTREAM_NAME.match(os.path.basename(path))
    return (m.group(1), int(m.group(2)), m.group(3)) if m else None
