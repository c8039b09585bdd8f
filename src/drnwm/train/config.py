"""Training config: YAML -> nested dataclasses, `key=value` dotted overrides, validation.

Everything is checked before any work starts: unknown keys, wrong types, out-of-range values, and
the files the run will read (dataset, init checkpoint, latent cache, mask cache). A problem is a
`ConfigError` naming the key and what was expected.

    cfg = load_config("configs/synthetic-tiny-cdit.yaml", ["train.steps=100", "optim.lr=1e-4"])
    validate_paths(cfg)   # files exist (separate so that tests can build configs without data)
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from drnwm.errors import ConfigError, ConfigFieldError
from drnwm.masks.epipolar import MaskConfig
from drnwm.models.acdit import ACDiTConfig
from drnwm.models.cdit import SCALE_FIELDS, CDiTConfig, scale_problem
from drnwm.utils.config import check_fields

RECIPES = ("cdit", "acdit")


@dataclass
class DataConfig:
    root: str = ""                    # dataset folder in the GNM layout (see docs/architecture.md)
    name: str | None = None           # dataset settings preset (recon, scand, ...); None = camera.json
    splits_dir: str | None = None     # NWM-style split folders; None = <root>/splits
    split: str = "train"
    context_size: int = 4             # N past frames
    image_size: int | None = None     # None = the dataset preset's / camera.json's size
    latent_cache: str | None = None   # folder written by `drnwm data encode`; None = encode on the fly
    num_workers: int = 0              # DataLoader workers (0 = in the training process)
    diag_split: str = "val"           # split of the held-out samples for train.diag_every (never test)


def _section(name: str, owners, *, own=(), skip=(), unset=(), doc: str = ""):
    """A config section (a dataclass) made of the fields of the `owners` dataclasses, with their
    names, types and defaults (one owner per field: the model's / the masks' own config), after the
    section's `own` fields ((name, type, default) triples). Fields in `skip` come from elsewhere in
    the run (the data, the tokenizer, another section); fields in `unset` default to None there
    ("the preset's value" / "derived")."""
    fields, seen = [(n, tp, field(default=d)) for n, tp, d in own], {n for n, _, _ in own}
    for owner in owners:
        hints = typing.get_type_hints(owner)
        for f in dataclasses.fields(owner):
            if f.name in skip or f.name in seen:
                continue
            seen.add(f.name)
            if f.name in unset:
                fields.append((f.name, hints[f.name] | None, field(default=None)))
            else:
                fields.append((f.name, hints[f.name], field(default=f.default)))
    cls = dataclasses.make_dataclass(name, fields)
    cls.__module__, cls.__doc__ = __name__, doc
    return cls


# model: the arch preset, then CDiTConfig's fields (depth, hidden_size, num_heads, patch_size,
# mlp_ratio: None = the preset's; learn_sigma: None = True for eps prediction (NWM), False for x0 /
# v; concat_context, rel_t_scale, action_scale as in CDiTConfig, where they are documented), then
# ACDiTConfig's switches (use_future / use_mask / use_chunk_attn: the ablations;
# init_new_from_pretrained; concat_future, future_bias_key, gate_fut_init: acdit recipe only). The
# latent size and channels come from the tokenizer, context_size from data.context_size,
# grad_checkpointing from train.grad_checkpointing, chunk_size from recipe.chunk_size; with
# ray_embedding, ray_camera and ray_spacing from the dataset (its camera.json and
# metric_waypoint_spacing).
CDIT_PRESET_FIELDS = ("depth", "hidden_size", "num_heads", "patch_size", "mlp_ratio")
CDIT_RUN_FIELDS = ("input_size", "in_channels", "context_size", "grad_checkpointing", "ray_camera", "ray_spacing")
ACDIT_SWITCHES = ("use_future", "use_mask", "use_chunk_attn", "init_new_from_pretrained", "concat_future",
                  "future_bias_key", "gate_fut_init")
ModelConfig = _section(
    "ModelConfig", (CDiTConfig, ACDiTConfig), own=[("arch", str, "CDiT-XL/2")],
    skip=CDIT_RUN_FIELDS + ("cdit", "chunk_size"), unset=CDIT_PRESET_FIELDS + ("learn_sigma",),
    doc="The `model` section: a preset of drnwm.models.CDIT_CONFIGS, overrides of CDiTConfig's fields, "
        "and ACDiTConfig's switches (acdit recipe).")


@dataclass
class TokenizerConfig:
    name: str = "pixel"               # pixel | sd-vae | autoencoder
    path: str | None = None           # sd-vae / autoencoder: local diffusers AutoencoderKL folder
    space_to_depth: int = 1           # pixel: fold s x s pixels into channels
    sample: bool = True               # encode with latent_dist.sample() (NWM) rather than the mean


@dataclass
class DiffusionConfig:
    num_timesteps: int = 1000
    prediction: str = "eps"           # eps (NWM) | x0 | v  (drnwm.diffusion.gaussian)
    loss_weighting: str = "none"      # x0 / v: none | min_snr


@dataclass
class OptimConfig:
    lr: float = 8e-5
    weight_decay: float = 0.0
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-8
    warmup_steps: int = 0             # linear warm-up from 0 to lr, then constant
    decay_steps: int = 0              # > 0: linear decay to lr x min_lr_ratio over the last decay_steps of train.steps
    min_lr_ratio: float = 0.0         # the lr at train.steps, as a fraction of lr (with decay_steps > 0)
    grad_clip: float = 0.0            # max global grad norm; 0 = off
    ema_decay: float = 0.9999
    new_params_lr_mult: float = 1.0   # acdit: lr multiplier of the new AC-DiT modules (1 = the paper)
    new_params_decay: bool = True     # acdit: False keeps the new modules' lr constant through the decay phase


@dataclass
class TrainConfig:
    out_dir: str = "runs/default"
    seed: int = 0
    steps: int = 1000                 # optimiser steps in total (a resumed run stops at the same step)
    batch_size: int = 16              # GLOBAL samples per optimiser step (all ranks, all micro-steps)
    grad_accum: int = 1               # micro-steps per optimiser step
    ckpt_every: int = 500             # also written at the end
    log_every: int = 10
    preview_every: int = 0            # preview PNG every N steps; 0 = off
    device: str = "auto"              # auto | cpu | cuda
    bf16: bool = True                 # bf16 autocast (GPU only; ignored on CPU)
    cpu_bf16: bool = False            # bf16 autocast on CPU too (matrix units; benchmarks/bench_train.py)
    diag_every: int = 0               # conditioning diagnostics on held-out samples every N steps; 0 = off
    diag_samples: int = 64            # held-out samples for the diagnostics (from data.diag_split)
    compile: bool = False             # torch.compile the model
    grad_checkpointing: bool = False
    threads: int = 0                  # torch intra-op threads; 0 = leave torch's default
    tensorboard: bool = True


INIT_SCRATCH = "scratch"  # recipe.init value: train the AC-DiT from random weights
# poses: F from the poses, x_p <-> x_f from the matcher; exact: the same F with the synthetic world's
# exact correspondences (PRIVILEGED: an upper bound); cache: read masks.cache; none: no masks
MASK_SOURCES = ("poses", "exact", "cache", "none")
# masks: where the masks come from (source: poses = computed on the fly, cache = read masks.cache,
# none), then MaskConfig's fields (the paper's n_min, n_sat, tau_rel, alpha, tau_temp, variant; the
# matcher and match_upscale; RANSAC settings), documented there. The frame size and token grid come
# from the data and the model, the seed from train.seed (mask_config_for).
MASK_RUN_FIELDS = ("image_size", "grid", "seed")
MaskSection = _section(
    "MaskSection", (MaskConfig,), own=[("source", str, "poses"), ("cache", str | None, None)], skip=MASK_RUN_FIELDS,
    doc="The `masks` section: source and cache, then drnwm.masks.epipolar.MaskConfig's fields.")
MaskSection.renamed_fields = {"threshold": "tau_temp"}  # older configs' spelling: the error names the new one


@dataclass
class RecipeConfig:
    name: str = "cdit"                # cdit | acdit
    goals_per_sample: int = 4         # cdit: one-shot goals per sample (NWM)
    goal_range: int = 64              # cdit: goal offsets in [-goal_range, goal_range] frames
    # cdit: "uniform" (NWM: every goal uniform in the range) or "mixed": each goal is a short
    # offset in [1, short_goal_max] with prob. short_goal_share, a multiple of anchor_interval up
    # to 4 intervals with prob. anchor_goal_share, else uniform in the range (what rollouts ask).
    goal_offsets: str = "uniform"
    short_goal_max: int = 4
    short_goal_share: float = 0.4
    anchor_goal_share: float = 0.35
    end_margin: int | None = None     # cdit: frames needed after the current time (None = goal_range)
    init: str | None = None           # acdit: NWM .pth.tar, a from_pretrained dir, our training ckpt, or
    #                                   "scratch" (a fresh CDiT of the configured architecture: the AC-DiT
    #                                   trained from random weights, every module at the base lr)
    init_which: str = "ema"           # which weights of the init checkpoint: ema | model
    chunk_size: int = 3               # K goal frames per chunk sample (the longest, with chunk_sizes)
    # chunk lengths trained, each drawn with equal probability (e.g. [3, 2, 1]: the paper scores
    # intervals 3, 2 and 1); the future anchor sits K + 1 frames ahead. None = [chunk_size].
    chunk_sizes: list[int] | None = None
    chunk_fraction: float = 0.5       # share of chunk samples in the mixture (rest: anchor samples)
    max_jump: int = 64                # anchor samples: the target k in [1, max_jump] frames ahead
    anchor_interval: int = 4          # chunk samples: the future anchor sits K + 1 frames ahead


@dataclass
class Config:
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    masks: MaskSection = field(default_factory=MaskSection)
    recipe: RecipeConfig = field(default_factory=RecipeConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ---------------------------------------------------------------------------------------------
# dict -> dataclass with type checks

def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp)).replace("NoneType", "null")


def _coerce(value: Any, tp, where: str) -> Any:
    """Check `value` against the annotation `tp` (int, float, bool, str, X | None, nested dataclass)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as e:
                errors.append(e)
        raise ConfigError(f"{where}: expected {' or '.join(_type_name(a) for a in args)}, got {value!r}")
    if typing.get_origin(tp) is list:
        if not isinstance(value, list) or not value:
            raise ConfigError(f"{where}: expected a non-empty list, got {value!r}")
        (item,) = typing.get_args(tp)
        return [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    if dataclasses.is_dataclass(tp):
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping of {tp.__name__} fields, got {value!r}")
        return _from_dict(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            # YAML 1.1 reads "8e-6" (no dot) as a string: accept numeric strings.
            number = None
            if isinstance(value, str):
                try:
                    number = float(value)
                except ValueError:
                    pass
            if number is None:
                raise ConfigError(f"{where}: expected a number, got {value!r}")
            value = number
        try:
            value = float(value)
        except OverflowError:  # an int like 10**400
            raise ConfigError(f"{where}: {value!r} is too large for a number") from None
        if not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config annotation {tp} at {where}")  # a bug in this file


def _from_dict(cls, d: dict, where: str):
    hints = typing.get_type_hints(cls)
    check_fields(cls, d, where or "config")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in d.items()}
    return cls(**kwargs)


def config_from_dict(d: dict) -> Config:
    cfg = _from_dict(Config, d or {}, "")
    check_values(cfg)
    return cfg


# ---------------------------------------------------------------------------------------------
# overrides

def _set_dotted(d: dict, key: str, value: Any) -> None:
    parts = key.split(".")
    node = d
    for p in parts[:-1]:
        child = node.get(p)
        if child is None:
            child = node[p] = {}
        if not isinstance(child, dict):
            raise ConfigError(f"override {key}: {p} is not a section")
        node = child
    node[parts[-1]] = value


def apply_overrides(d: dict, overrides: list[str]) -> dict:
    """`["train.steps=100", "data.root=/x"]` -> d updated in place; values are parsed as YAML."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form section.key=value")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not key or len(key.split(".")) != 2:
            raise ConfigError(f"override {item!r}: the key must be section.key, e.g. train.steps=100")
        try:
            value = load_yaml_text(raw) if raw.strip() else None
        except yaml.YAMLError as e:
            raise ConfigError(f"override {item!r}: cannot parse the value ({e})") from None
        _set_dotted(d, key, value)
    return d


MAX_CONFIG_BASES = 16  # a chain of `base:` files deeper than this is a mistake, not a recipe


class _PlainYamlLoader(yaml.SafeLoader):
    """safe_load without aliases or duplicate keys: a config names each value once. A few bytes of
    nested aliases would otherwise expand into gigabytes, and a repeated key silently wins."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise ConfigError(f"YAML alias *{event.anchor} at line {event.start_mark.line + 1}: configs do not use "
                              "anchors and aliases; write the value out")
        return super().compose_node(parent, index)

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if isinstance(key, str) and key in seen:
                raise ConfigError(f"key {key!r} appears twice in one mapping (line {key_node.start_mark.line + 1})")
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def load_yaml_text(text: str):
    return yaml.load(text, Loader=_PlainYamlLoader)


def _read_config_file(path: Path, chain: tuple[Path, ...] = ()) -> dict:
    """One YAML config as a dict, its `base:` (a path relative to the file) read first and merged
    under it section by section: a section's keys in this file replace the base's, the rest of the
    base's stay. A chain of bases is followed; a cycle or a missing base is a ConfigError naming it."""
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist" + (f" (the base of {chain[-1]})" if chain else ""))
    if path.resolve() in chain:
        raise ConfigError(f"config file {path}: its bases form a cycle: {' -> '.join(map(str, chain + (path,)))}")
    if len(chain) >= MAX_CONFIG_BASES:
        raise ConfigError(f"config file {path}: more than {MAX_CONFIG_BASES} levels of base: files")
    try:
        d = load_yaml_text(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {path} is not valid YAML: {e}") from None
    if not isinstance(d, dict):
        raise ConfigError(f"config file {path}: the top level must be a mapping of sections")
    base = d.pop("base", None)
    # A section whose keys are all commented out reads as null: it changes nothing (it would
    # otherwise replace the base's section by the defaults). Any other non-mapping is no section.
    # (Unknown names are left to the field check, which lists the valid ones.)
    for section, value in list(d.items()):
        if section not in {f.name for f in dataclasses.fields(Config)}:
            continue
        if value is None:
            del d[section]
        elif not isinstance(value, dict):
            raise ConfigError(f"config file {path}: section {section!r} must be a mapping of keys, "
                              f"got {type(value).__name__} {str(value)[:60]!r}")
    if base is None:
        return d
    if not isinstance(base, str):
        raise ConfigError(f"config file {path}: base must be a path to another config file, got {base!r}")
    merged = _read_config_file(path.parent / base, chain + (path.resolve(),))
    for section, value in d.items():
        if isinstance(value, dict) and isinstance(merged.get(section), dict):
            merged[section] = {**merged[section], **value}
        else:
            merged[section] = value
    return merged


def load_config(path: str | Path | None, overrides: list[str] = ()) -> Config:
    """The run's Config: the YAML file (with its `base:` chain, `_read_config_file`), then the
    command-line overrides, then the checks. What a run saves is this resolved config."""
    d = {} if path is None else _read_config_file(Path(path))
    apply_overrides(d, list(overrides))
    return config_from_dict(d)


# ---------------------------------------------------------------------------------------------
# value checks (no file system) and path checks

def _need(ok: bool, msg: str) -> None:
    if not ok:
        raise ConfigError(msg)


def check_values(cfg: Config) -> None:
    r, t, o, m, d = cfg.recipe, cfg.train, cfg.optim, cfg.masks, cfg.data
    # train.steps first: the checks below compare other counts with it
    _need(t.steps >= 1, f"train.steps must be >= 1, got {t.steps}")
    _need(r.name in RECIPES, f"recipe.name must be one of {list(RECIPES)}, got {r.name!r}")
    _need(r.goals_per_sample >= 1, f"recipe.goals_per_sample must be >= 1, got {r.goals_per_sample}")
    _need(1 <= r.goal_range <= 1024, f"recipe.goal_range must be in [1, 1024], got {r.goal_range}")
    _need(r.chunk_size >= 1, f"recipe.chunk_size must be >= 1, got {r.chunk_size}")
    if r.chunk_sizes is not None:  # exactly the lengths trained; chunk_size (the model's K) is the longest
        _need(len(r.chunk_sizes) >= 1 and all(1 <= k <= r.chunk_size for k in r.chunk_sizes)
              and len(set(r.chunk_sizes)) == len(r.chunk_sizes),
              f"recipe.chunk_sizes {r.chunk_sizes} must be distinct lengths in [1, recipe.chunk_size = {r.chunk_size}]")
        _need(max(r.chunk_sizes) == r.chunk_size,
              f"recipe.chunk_sizes {r.chunk_sizes} are the lengths trained: recipe.chunk_size must be their maximum "
              f"{max(r.chunk_sizes)}, got {r.chunk_size}")
    _need(0.0 <= r.chunk_fraction <= 1.0, f"recipe.chunk_fraction must be in [0, 1], got {r.chunk_fraction}")
    _need(r.max_jump >= 1, f"recipe.max_jump must be >= 1, got {r.max_jump}")
    _need(r.anchor_interval >= 2, f"recipe.anchor_interval must be >= 2, got {r.anchor_interval}")
    _need(r.init_which in ("ema", "model"), f"recipe.init_which must be ema or model, got {r.init_which!r}")
    _need(not cfg.model.concat_future or r.name == "acdit",
          "model.concat_future adds the future anchor: only the acdit recipe has one")
    _need((cfg.model.future_bias_key and cfg.model.gate_fut_init == 0) or r.name == "acdit",
          "model.future_bias_key / model.gate_fut_init shape the future cross-attention: only the acdit recipe has one")
    _need(d.context_size >= 1, f"data.context_size must be >= 1, got {d.context_size}")
    _need(d.image_size is None or d.image_size >= 8, f"data.image_size must be >= 8, got {d.image_size}")
    _need(d.num_workers >= 0, f"data.num_workers must be >= 0, got {d.num_workers}")
    _need(0 < o.lr <= 1, f"optim.lr must be > 0 and <= 1, got {o.lr}")
    _need(o.weight_decay >= 0, f"optim.weight_decay must be >= 0, got {o.weight_decay}")
    _need(0 <= o.beta1 < 1 and 0 <= o.beta2 < 1, "optim.beta1 and optim.beta2 must be in [0, 1)")
    _need(o.eps > 0, f"optim.eps must be > 0, got {o.eps}")
    _need(o.warmup_steps >= 0, f"optim.warmup_steps must be >= 0, got {o.warmup_steps}")
    _need(o.decay_steps >= 0, f"optim.decay_steps must be >= 0 (0 = no decay), got {o.decay_steps}")
    _need(o.decay_steps <= t.steps, f"optim.decay_steps ({o.decay_steps}) must be <= train.steps ({t.steps}): "
          "the decay ends at train.steps")
    _need(0.0 <= o.min_lr_ratio <= 1.0, f"optim.min_lr_ratio must be in [0, 1], got {o.min_lr_ratio}")
    _need(o.grad_clip >= 0, f"optim.grad_clip must be >= 0 (0 = off), got {o.grad_clip}")
    _need(0.0 <= o.ema_decay < 1.0, f"optim.ema_decay must be in [0, 1), got {o.ema_decay}")
    _need(o.new_params_lr_mult > 0, f"optim.new_params_lr_mult must be > 0, got {o.new_params_lr_mult}")
    _need(0 <= t.seed < 2**63, f"train.seed must be >= 0 (and < 2**63), got {t.seed}")
    _need(t.batch_size >= 1, f"train.batch_size must be >= 1, got {t.batch_size}")
    _need(t.grad_accum >= 1, f"train.grad_accum must be >= 1, got {t.grad_accum}")
    _need(t.batch_size % t.grad_accum == 0,
          f"train.batch_size ({t.batch_size}) must be divisible by train.grad_accum ({t.grad_accum})")
    _need(t.ckpt_every >= 1, f"train.ckpt_every must be >= 1, got {t.ckpt_every}")
    _need(t.log_every >= 1, f"train.log_every must be >= 1, got {t.log_every}")
    _need(t.preview_every >= 0, f"train.preview_every must be >= 0, got {t.preview_every}")
    _need(t.diag_every >= 0, f"train.diag_every must be >= 0 (0 = off), got {t.diag_every}")
    _need(t.diag_samples >= 1, f"train.diag_samples must be >= 1, got {t.diag_samples}")
    _need(t.device in ("auto", "cpu", "cuda"), f"train.device must be auto, cpu or cuda, got {t.device!r}")
    _need(t.threads >= 0, f"train.threads must be >= 0, got {t.threads}")
    _need(bool(t.out_dir), "train.out_dir must not be empty")
    _need(cfg.diffusion.num_timesteps >= 2, "diffusion.num_timesteps must be >= 2")
    _need(cfg.tokenizer.name in ("pixel", "sd-vae", "autoencoder"),
          f"tokenizer.name must be pixel, sd-vae or autoencoder, got {cfg.tokenizer.name!r}")
    _need(cfg.tokenizer.space_to_depth >= 1, "tokenizer.space_to_depth must be >= 1")
    _need(cfg.diffusion.prediction in ("eps", "x0", "v"),
          f"diffusion.prediction must be eps, x0 or v, got {cfg.diffusion.prediction!r}")
    _need(cfg.diffusion.loss_weighting in ("none", "min_snr"),
          f"diffusion.loss_weighting must be none or min_snr, got {cfg.diffusion.loss_weighting!r}")
    _need(r.goal_offsets in ("uniform", "mixed"), f"recipe.goal_offsets must be uniform or mixed, got {r.goal_offsets!r}")
    _need(r.short_goal_max >= 1, f"recipe.short_goal_max must be >= 1, got {r.short_goal_max}")
    _need(r.end_margin is None or r.end_margin >= 0,
          f"recipe.end_margin must be >= 0 frames (null = recipe.goal_range), got {r.end_margin}")
    _need(0 <= r.short_goal_share and 0 <= r.anchor_goal_share and r.short_goal_share + r.anchor_goal_share <= 1,
          f"recipe.short_goal_share + anchor_goal_share must be shares summing to <= 1, got "
          f"{r.short_goal_share}, {r.anchor_goal_share}")
    for k in SCALE_FIELDS:  # CDiTConfig's own check, named by this config's key
        problem = scale_problem(k, getattr(cfg.model, k))
        _need(problem is None, f"model.{problem}")
    _need(r.init != INIT_SCRATCH or r.name == "acdit",
          f"recipe.init={INIT_SCRATCH} is for the acdit recipe (a fresh CDiT under the AC-DiT); the cdit recipe "
          "trains from random weights when recipe.init is null")
    _need(m.source in MASK_SOURCES, f"masks.source must be one of {', '.join(MASK_SOURCES)}, got {m.source!r}")
    try:  # the mask values are MaskConfig's fields: its own checks, named by this config's key
        MaskConfig(**{f.name: getattr(m, f.name) for f in dataclasses.fields(MaskConfig) if f.name not in MASK_RUN_FIELDS})
    except ConfigFieldError as e:
        raise e.relabeled("masks") from None
    for k in ("depth", "hidden_size", "num_heads", "patch_size"):
        v = getattr(cfg.model, k)
        _need(v is None or v >= 1, f"model.{k} must be >= 1, got {v}")
    _need(cfg.model.mlp_ratio is None or cfg.model.mlp_ratio > 0, f"model.mlp_ratio must be > 0, got {cfg.model.mlp_ratio}")


def validate_paths(cfg: Config) -> None:
    """Every file the run reads exists (dataset, init checkpoint, caches, VAE), else ConfigError."""
    d = cfg.data
    _need(bool(d.root), "data.root is not set: give the dataset folder (data.root=DIR)")
    _need(Path(d.root).is_dir(), f"data.root {d.root} is not a folder (generate one with `drnwm world generate`)")
    if d.splits_dir is not None:
        _need(Path(d.splits_dir).is_dir(), f"data.splits_dir {d.splits_dir} is not a folder")
    if d.latent_cache is not None:
        _need(Path(d.latent_cache).exists(),
              f"data.latent_cache {d.latent_cache} does not exist (write it with `drnwm data encode`, "
              "or set data.latent_cache=null to encode on the fly)")
    if cfg.tokenizer.name == "sd-vae":
        _need(cfg.tokenizer.path is not None and Path(cfg.tokenizer.path).is_dir(),
              f"tokenizer.path {cfg.tokenizer.path} is not a folder: download stabilityai/sd-vae-ft-ema "
              "(diffusers format) on a machine with network access and set tokenizer.path=DIR")
    if cfg.tokenizer.name == "autoencoder":
        _need(cfg.tokenizer.path is not None and (Path(cfg.tokenizer.path) / "config.json").is_file(),
              f"tokenizer.path {cfg.tokenizer.path} holds no autoencoder (config.json): train one with "
              "`drnwm tokenizer train --data DIR --out FOLDER` and set tokenizer.path=FOLDER")
    if cfg.recipe.name == "acdit":
        _need(cfg.recipe.init is not None,
              "recipe.init is not set: AC-DiT fine-tunes a CDiT (an NWM .pth.tar, a from_pretrained folder "
              "or a drnwm training checkpoint)")
    if cfg.recipe.init is not None and cfg.recipe.init != INIT_SCRATCH:
        _need(Path(cfg.recipe.init).exists(), f"recipe.init {cfg.recipe.init} does not exist")
    if cfg.recipe.name == "acdit" and cfg.model.use_mask and cfg.masks.source == "cache":
        _need(cfg.masks.cache is not None and Path(cfg.masks.cache).exists(),
              f"masks.cache {cfg.masks.cache} does not exist (build it with `drnwm masks build`, or use "
              "masks.source=poses when the dataset has poses and a camera)")
