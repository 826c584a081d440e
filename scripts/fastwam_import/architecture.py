"""The model a checkpoint must be: from --task (the released architecture) and/or a run's config.yaml, then
cross-checked against every dimension the tensors imply, and the exact expected tensor set.

An architecture is a dict: config.json field path ("video.hidden_dim", ..., plus "stats.mode") -> Value, where
a Value remembers which source said it, so that a contradiction names both sides:
    action.action_dim: --task libero says 7, the checkpoint's mixtures.action.action_encoder.weight implies 14
"""

import math

from .common import Refusal, listed

UPSTREAM = "FastWAM 45d8e14"  # the upstream commit these facts were read at (spec, first lines)
# The prompt every instruction is formatted into, in training, deployment and the text cache alike (upstream's
# DEFAULT_PROMPT, src/fastwam/datasets/lerobot/robot_video_dataset.py; not a training-config option): the export's
# context.prompt_template, which `wam run --instruction` formats (docs/export-format.md).
PROMPT_TEMPLATE = "A video recorded from a robot's point of view executing the following instruction: {task}"


class Value:
    def __init__(self, value, source):
        self.value = value
        self.source = source  # "--task robotwin" or "RUN/config.yaml's model.video_dit_config.hidden_dim"

    def __repr__(self):
        return f"Value({self.value!r}, {self.source!r})"


# ---- The released architecture (spec section 2; upstream configs/model/fastwam.yaml and configs/data/*.yaml) ----

# Both tasks: the Wan2.2-TI2V-5B video expert and the 1024-wide ActionDiT, 30 layers each.
_VIDEO = {"hidden_dim": 3072, "ffn_dim": 14336, "num_heads": 24, "head_dim": 128, "num_layers": 30,
          "text_dim": 4096, "freq_dim": 256, "eps": 1e-6, "in_dim": 48, "out_dim": 48, "patch_size": [1, 2, 2]}
_ACTION = {"hidden_dim": 1024, "ffn_dim": 4096, "num_heads": 24, "head_dim": 128, "num_layers": 30,
           "text_dim": 4096, "freq_dim": 256, "eps": 1e-6}
_COMMON = {"action.horizon": 32,        # data.train.num_frames 33 - 1
           "context.text_len": 128,     # model.tokenizer_max_len
           "schedule.shift": 5.0}       # model.action_scheduler.infer_shift (sigma_shift null)
# Per task: A, P, the latent (video_size / 16) and the stats mode (processor.norm_default_mode).
_TASKS = {
    # robotwin_uncond_3cam_384_1e-4: configs/data/robotwin.yaml, video_size [384, 320]
    "robotwin": {"action.action_dim": 14, "context.proprio_dim": 14, "observation.latent_h": 24,
                 "observation.latent_w": 20, "stats.mode": "z-score"},
    # libero_uncond_2cam224_1e-4: configs/data/libero_2cam.yaml, video_size [224, 448]
    "libero": {"action.action_dim": 7, "context.proprio_dim": 8, "observation.latent_h": 14,
               "observation.latent_w": 28, "stats.mode": "min/max"},
}
TASKS = tuple(_TASKS)
BUDGETS = list(range(1, 11))  # eval_num_inference_steps 10; the engine's default budgets 1..10

# Every field an architecture must have (config.json paths, plus the stats mode).
EXPERT_FIELDS = ("hidden_dim", "ffn_dim", "num_heads", "head_dim", "num_layers", "text_dim", "freq_dim", "eps")
FIELDS = ([f"video.{k}" for k in EXPERT_FIELDS] + ["video.in_dim", "video.out_dim", "video.patch_size"] +
          [f"action.{k}" for k in EXPERT_FIELDS] + ["action.action_dim", "action.horizon", "context.text_len",
          "context.proprio_dim", "observation.latent_h", "observation.latent_w", "schedule.shift", "stats.mode"])


def task_preset(task):
    """The released architecture of a task (spec section 2), as {field: value}."""
    out = {f"video.{k}": v for k, v in _VIDEO.items()}
    out.update({f"action.{k}": v for k, v in _ACTION.items()})
    out.update(_COMMON)
    out.update(_TASKS[task])
    return {k: (list(v) if isinstance(v, list) else v) for k, v in out.items()}


# ---- A training run's config.yaml (spec 4.2 step 3) ----
# upstream src/fastwam/runtime.py run_training saves OmegaConf.to_container(cfg, resolve=True) as
# RUN/config.yaml: top-level groups `model` (configs/model/fastwam.yaml) and `data` (configs/data/*.yaml), every
# interpolation (${data.train.processor.action_output_dim}, ...) already resolved.

def _lookup(root, path):
    node = root
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            return _MISSING
        node = node[part]
    return node


_MISSING = object()


class _Config:
    def __init__(self, path, root):
        self.path = path
        self.root = root

    def get(self, key):
        return _lookup(self.root, key)

    def where(self, key):
        return f"{self.path}'s {key}"

    def fail(self, key, message):
        raise Refusal(f"{self.path}: {key}: {message}")

    def positive_int(self, key):
        v = self.get(key)
        if v is _MISSING:
            return _MISSING
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            self.fail(key, f"expected a positive integer, got {v!r}")
        return v

    def positive_number(self, key):
        v = self.get(key)
        if v is _MISSING:
            return _MISSING
        # PyYAML reads YAML 1.1, where `1e-6` (no dot) is a string; OmegaConf, which wrote the file, reads it as
        # a float. Accept a numeric string so the converter reads what upstream read.
        if isinstance(v, str):
            try:
                v = float(v)
            except ValueError:
                self.fail(key, f"expected a number, got {v!r}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            self.fail(key, f"expected a positive number, got {v!r}")
        return float(v)

    def int_list(self, key, n):
        v = self.get(key)
        if v is _MISSING:
            return _MISSING
        if (not isinstance(v, list) or len(v) != n or
                any(isinstance(x, bool) or not isinstance(x, int) or x <= 0 for x in v)):
            self.fail(key, f"expected {n} positive integers, got {v!r}")
        return list(v)


def read_run_config(path):
    """A run's config.yaml -> {field: Value} for the fields it gives, plus the stats-mode facts
    ("stats.stepwise", "stats.exception")."""
    try:
        import yaml
    except ImportError:
        raise Refusal("--config needs PyYAML (Debian: apt-get install python3-yaml; scripts/deps --with-torch "
                      "installs it)") from None
    try:
        with open(path, "r", encoding="utf-8") as f:
            root = yaml.safe_load(f)
    except OSError as e:
        raise Refusal(f"{path}: cannot read: {e.strerror or e}") from None
    except yaml.YAMLError as e:
        first = (str(e).strip().splitlines() or ["invalid YAML"])[0]
        raise Refusal(f"{path}: not valid YAML: {first}") from None
    if not isinstance(root, dict):
        raise Refusal(f"{path}: expected a mapping (a training run's config.yaml), got {type(root).__name__}")
    c = _Config(path, root)
    out = {}

    def put(field, key, value):
        if value is not _MISSING:
            out[field] = Value(value, c.where(key))

    target = c.get("model._target_")
    if target is not _MISSING and target != "fastwam.runtime.create_fastwam":
        c.fail("model._target_", f"{target!r} is not the plain FastWAM model (fastwam.runtime.create_fastwam); "
                                 f"the IDM and joint variants are not supported")
    for flag in ("action_conditioned", "has_image_input"):
        key = f"model.video_dit_config.{flag}"
        if c.get(key) not in (_MISSING, False, None):
            c.fail(key, f"{c.get(key)!r}: the engine's video expert has no such input (FastWAM's releases: false)")

    # The experts (model.video_dit_config, model.action_dit_config); upstream's `attn_head_dim` is our head_dim.
    for expert, group in (("video", "model.video_dit_config"), ("action", "model.action_dit_config")):
        for field in ("hidden_dim", "ffn_dim", "num_heads", "num_layers", "text_dim", "freq_dim"):
            put(f"{expert}.{field}", f"{group}.{field}", c.positive_int(f"{group}.{field}"))
        put(f"{expert}.head_dim", f"{group}.attn_head_dim", c.positive_int(f"{group}.attn_head_dim"))
        put(f"{expert}.eps", f"{group}.eps", c.positive_number(f"{group}.eps"))
    for field in ("in_dim", "out_dim"):
        put(f"video.{field}", f"model.video_dit_config.{field}", c.positive_int(f"model.video_dit_config.{field}"))
    put("video.patch_size", "model.video_dit_config.patch_size", c.int_list("model.video_dit_config.patch_size", 3))

    # A and P: the processor's output dims; the model's copies are interpolations of them and must agree.
    for field, key, alias in (("action.action_dim", "data.train.processor.action_output_dim",
                               "model.action_dit_config.action_dim"),
                              ("context.proprio_dim", "data.train.processor.proprio_output_dim", "model.proprio_dim")):
        value, other = c.positive_int(key), c.positive_int(alias)
        if value is _MISSING:
            key, value = alias, other
        elif other is not _MISSING and other != value:
            c.fail(alias, f"{other} differs from {key} ({value})")
        put(field, key, value)

    frames = c.positive_int("data.train.num_frames")
    if frames is not _MISSING:
        if frames < 2:
            c.fail("data.train.num_frames", f"expected at least 2 (the horizon is num_frames - 1), got {frames}")
        put("action.horizon", "data.train.num_frames", frames - 1)
    text_len, context_len = c.positive_int("model.tokenizer_max_len"), c.positive_int("data.train.context_len")
    if text_len is not _MISSING and context_len is not _MISSING and text_len != context_len:
        c.fail("data.train.context_len", f"{context_len} differs from model.tokenizer_max_len ({text_len})")
    put("context.text_len", "model.tokenizer_max_len", text_len)

    # The first-frame latent: the Wan2.2 VAE is 16x per side (2x2 patchify, then 8x; spec 1.5).
    size = c.int_list("data.train.video_size", 2)
    if size is not _MISSING:
        if size[0] % 16 or size[1] % 16:
            c.fail("data.train.video_size", f"{size} is not a multiple of 16 (the VAE's downsampling)")
        put("observation.latent_h", "data.train.video_size", size[0] // 16)
        put("observation.latent_w", "data.train.video_size", size[1] // 16)
    put("schedule.shift", "model.action_scheduler.infer_shift", c.positive_number("model.action_scheduler.infer_shift"))

    # The normalization (spec 1.3): the mode is not in the stats file but here; stepwise norm and per-key
    # exception modes have no equivalent in the engine's one mean/std per dimension (spec 3, mismatch 6).
    key = "data.train.processor.norm_default_mode"
    mode = c.get(key)
    if mode is not _MISSING:
        if not isinstance(mode, str):
            c.fail(key, f"expected a mode name string, got {mode!r}")
        put("stats.mode", key, mode)
    key = "data.train.processor.use_stepwise_action_norm"
    stepwise = c.get(key)
    if stepwise not in (_MISSING, None, False):
        c.fail(key, f"{stepwise!r}: stepwise action normalization (one mean/std per chunk position, the [32, A] "
                    f"stepwise_* arrays) cannot be expressed in the engine's stats.json, which has one per dimension")
    key = "data.train.processor.norm_exception_mode"
    exception = c.get(key)
    if exception not in (_MISSING, None) and exception != {}:
        shown = exception
        if isinstance(exception, dict):
            shown = ", ".join(f"{g}.{k}: {m}" for g, per in exception.items()
                              for k, m in (per.items() if isinstance(per, dict) else [("?", per)]))
        c.fail(key, f"per-key exception modes ({shown}) cannot be expressed: the engine normalizes the whole state "
                    f"and action with one mode")
    return out


def resolve(task, config_path):
    """The architecture from --task and/or --config (config values override the task's)."""
    arch = {}
    if task is not None:
        arch = {k: Value(v, f"--task {task}") for k, v in task_preset(task).items()}
    if config_path is not None:
        arch.update(read_run_config(config_path))
    missing = [f for f in FIELDS if f not in arch]
    if missing:
        raise Refusal(f"{config_path}: does not give {listed(missing)} (a training run's config.yaml has them; "
                      f"or pass --task to take the released values)")
    check_engine_rules(arch)
    return arch


def check_engine_rules(arch):
    """What the engine requires of any config.json (importer/config.cpp), checked here so that no export that
    `wam inspect` would refuse is written even with --no-inspect."""
    v = {k: x.value for k, x in arch.items()}

    def fail(field, message):
        raise Refusal(f"{field}: {arch[field].source} says {arch[field].value!r}: {message}")

    # Joint attention concatenates both experts' q/k/v per layer (upstream from_wan22_pretrained checks the
    # same): heads, head size and depth agree; both experts read the same context, so text_dim too.
    for k in ("num_heads", "head_dim", "num_layers", "text_dim"):
        if v[f"video.{k}"] != v[f"action.{k}"]:
            fail(f"action.{k}", f"must equal video.{k} ({v[f'video.{k}']}, {arch[f'video.{k}'].source}) for the "
                                f"joint attention")
    for e in ("video", "action"):
        if v[f"{e}.head_dim"] % 2:
            fail(f"{e}.head_dim", "must be even (RoPE)")
        if v[f"{e}.freq_dim"] % 2:
            fail(f"{e}.freq_dim", "must be even (the sinusoid is cos and sin halves)")
    if v["video.head_dim"] < 6:
        fail("video.head_dim", "must be at least 6 (3D RoPE)")
    if (v["video.head_dim"] // 3) % 2:
        # Upstream's 3D RoPE (wan_video_dit.py) splits a head into d - 2(d//3), d//3, d//3 dims of complex pairs;
        # an odd d//3 leaves a part with half a pair, and upstream's own model fails on it (spec section 3, item 15).
        fail("video.head_dim", f"upstream's 3D RoPE needs head_dim // 3 even, got {v['video.head_dim'] // 3}: "
                               f"no upstream FastWAM can have this head size")
    if v["video.patch_size"][0] != 1:
        fail("video.patch_size", "the first-frame prefix needs a temporal patch of 1")
    for axis, i in (("latent_h", 1), ("latent_w", 2)):
        if v[f"observation.{axis}"] % v["video.patch_size"][i]:
            fail(f"observation.{axis}", f"not divisible by the patch size {v['video.patch_size'][i]}")


# ---- The tensors (spec 1.2; docs/export-format.md "Base weights") ----

def expected_tensors(arch):
    """name -> shape of every tensor of the model, in upstream's state-dict order (a module's own parameters
    before its children's): 15 + 27 L video tensors, 14 + 27 L action tensors, then the proprio encoder's 2."""
    v = {k: x.value for k, x in arch.items()}
    out = {}

    def linear(name, n_out, n_in):
        out[f"{name}.weight"] = [n_out, n_in]
        out[f"{name}.bias"] = [n_out]

    def embeddings(p, c, e):
        linear(f"{p}.text_embedding.0", c, v[f"{e}.text_dim"])
        linear(f"{p}.text_embedding.2", c, c)
        linear(f"{p}.time_embedding.0", c, v[f"{e}.freq_dim"])
        linear(f"{p}.time_embedding.2", c, c)
        linear(f"{p}.time_projection.1", 6 * c, c)

    def blocks(p, c, e):
        f, ai = v[f"{e}.ffn_dim"], v[f"{e}.num_heads"] * v[f"{e}.head_dim"]
        for n in range(v[f"{e}.num_layers"]):
            b = f"{p}.blocks.{n}"
            out[f"{b}.modulation"] = [1, 6, c]
            for attn in ("self_attn", "cross_attn"):
                for proj in ("q", "k", "v"):
                    linear(f"{b}.{attn}.{proj}", ai, c)
                linear(f"{b}.{attn}.o", c, ai)
                out[f"{b}.{attn}.norm_q.weight"] = [ai]
                out[f"{b}.{attn}.norm_k.weight"] = [ai]
            out[f"{b}.norm3.weight"] = [c]
            out[f"{b}.norm3.bias"] = [c]
            linear(f"{b}.ffn.0", f, c)
            linear(f"{b}.ffn.2", c, f)

    c, patch = v["video.hidden_dim"], v["video.patch_size"]
    out["mixtures.video.patch_embedding.weight"] = [c, v["video.in_dim"]] + list(patch)
    out["mixtures.video.patch_embedding.bias"] = [c]
    embeddings("mixtures.video", c, "video")
    blocks("mixtures.video", c, "video")
    out["mixtures.video.head.modulation"] = [1, 2, c]
    linear("mixtures.video.head.head", v["video.out_dim"] * math.prod(patch), c)

    c, a = v["action.hidden_dim"], v["action.action_dim"]
    linear("mixtures.action.action_encoder", c, a)
    embeddings("mixtures.action", c, "action")
    blocks("mixtures.action", c, "action")
    linear("mixtures.action.head", a, c)  # a plain Linear (spec 1.2)

    # nn.Linear(proprio_dim, text_dim), text_dim being the video expert's (upstream FastWAM.__init__).
    linear("proprio_encoder", v["video.text_dim"], v["context.proprio_dim"])
    return out


def _shape(tensors, name, rank):
    t = tensors.get(name)
    if t is None or t.dim() != rank:
        return None
    return list(t.shape)


def implied(tensors):
    """What the tensors say about the architecture: [(field, implied value, tensor name)], from the first
    tensor of each kind; a tensor that is absent or of the wrong rank implies nothing (the tensor-set check
    reports it)."""
    out = []
    for e in ("video", "action"):
        p = f"mixtures.{e}"
        first = f"{p}.patch_embedding.weight" if e == "video" else f"{p}.action_encoder.weight"
        s = _shape(tensors, first, 5 if e == "video" else 2)
        if s:
            out.append((f"{e}.hidden_dim", s[0], first))
            if e == "video":
                out.append(("video.in_dim", s[1], first))
                out.append(("video.patch_size", s[2:], first))
            else:
                out.append(("action.action_dim", s[1], first))
        # (field, tensor, its rank, the dimension that gives the field)
        for field, tensor, rank, dim in ((f"{e}.ffn_dim", "blocks.0.ffn.0.weight", 2, 0),
                                         (f"{e}.text_dim", "text_embedding.0.weight", 2, 1),
                                         (f"{e}.freq_dim", "time_embedding.0.weight", 2, 1),
                                         (f"{e}.num_heads x {e}.head_dim", "blocks.0.self_attn.norm_q.weight", 1, 0)):
            s = _shape(tensors, f"{p}.{tensor}", rank)
            if s:
                out.append((field, s[dim], f"{p}.{tensor}"))
        indices = set()
        for name in tensors:
            if name.startswith(f"{p}.blocks."):
                n = name[len(f"{p}.blocks."):].split(".", 1)[0]
                if n.isdigit():
                    indices.add(int(n))
        if indices:
            out.append((f"{e}.num_layers", max(indices) + 1, f"{p}.blocks.{max(indices)}.*"))
    s = _shape(tensors, "mixtures.video.head.head.weight", 2)
    patch = _shape(tensors, "mixtures.video.patch_embedding.weight", 5)
    if s and patch:
        cells = math.prod(patch[2:])
        out_dim = s[0] // cells if s[0] % cells == 0 else f"{s[0]} / {cells} (not a whole number)"
        out.append(("video.out_dim", out_dim, "mixtures.video.head.head.weight"))
    s = _shape(tensors, "mixtures.action.head.weight", 2)
    if s:
        out.append(("action.action_dim", s[0], "mixtures.action.head.weight"))
    s = _shape(tensors, "proprio_encoder.weight", 2)
    if s:
        out.append(("context.proprio_dim", s[1], "proprio_encoder.weight"))
        out.append(("video.text_dim", s[0], "proprio_encoder.weight"))
    return out


def cross_check(arch, tensors, checkpoint_path):
    """Refuses every contradiction between the architecture and what the tensors imply (all listed, '; '-joined),
    then any missing, unexpected or misshapen tensor. Upstream loads `mot` with strict=False, so a truncated
    or renamed checkpoint would run on random weights there (spec 3, mismatch 14): here it is an error."""
    problems = []
    reported = set()  # one contradiction per field (action_dim is implied by two tensors)
    for field, value, tensor in implied(tensors):
        if field in reported:
            continue
        if " x " in field:  # "<e>.num_heads x <e>.head_dim": only the product is in the tensors
            heads, dim = (arch[f] for f in field.split(" x "))
            said = heads.value * dim.value
            source = f"{heads.source} says" if heads.source == dim.source else f"{heads.source} and {dim.source} say"
            shown = f"{heads.value} x {dim.value} = {said}"
        else:
            said, source, shown = arch[field].value, f"{arch[field].source} says", arch[field].value
        if said != value:
            reported.add(field)
            problems.append(f"{field}: {source} {shown}, the checkpoint's {tensor} implies {value}")
    if problems:
        raise Refusal(f"{checkpoint_path}: the checkpoint contradicts the architecture: {'; '.join(problems)}")

    expected = expected_tensors(arch)
    missing = [f"{n} {s}" for n, s in expected.items() if n not in tensors]
    unexpected = [f"{n} {list(t.shape)}" for n, t in tensors.items() if n not in expected]
    misshapen = [f"{n} {list(tensors[n].shape)} (expected {s})" for n, s in expected.items()
                 if n in tensors and list(tensors[n].shape) != s]
    if missing or unexpected or misshapen:
        parts = []
        for label, items in (("missing", missing), ("unexpected", unexpected), ("misshapen", misshapen)):
            if items:
                parts.append(f"{len(items)} {label}: {listed(items)}")
        raise Refusal(f"{checkpoint_path}: the tensors do not match the architecture ({len(expected)} expected, "
                      f"{len(tensors)} in the file): {'; '.join(parts)}")
    return expected


def config_sections(arch):
    """config.json's model sections (docs/export-format.md), teacher-only: no interval, scheduler, thresholds."""
    v = {k: x.value for k, x in arch.items()}
    expert = lambda e: {k: v[f"{e}.{k}"] for k in EXPERT_FIELDS}
    video = expert("video")
    video.update({"in_dim": v["video.in_dim"], "out_dim": v["video.out_dim"], "patch_size": v["video.patch_size"]})
    action = expert("action")
    action.update({"action_dim": v["action.action_dim"], "horizon": v["action.horizon"]})
    return {
        "format": "anystep-wam-export",
        "format_version": 1,
        "family": "fastwam",
        "video": video,
        "action": action,
        "context": {"text_len": v["context.text_len"], "proprio_dim": v["context.proprio_dim"],
                    "prompt_template": PROMPT_TEMPLATE},
        "observation": {"latent_h": v["observation.latent_h"], "latent_w": v["observation.latent_w"]},
        "schedule": {"shift": v["schedule.shift"]},
        "budgets": list(BUDGETS),
    }
