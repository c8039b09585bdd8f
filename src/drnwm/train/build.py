"""The recipe builders: from a Config to the `Recipe` the trainer runs (model, loss module, samples,
collate, preview, diagnostics, and what export writes beside the weights). `train.recipes` names
them; `docs/training.md` describes the recipes.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
import torch.nn as nn
from torch.utils.data import Dataset

from drnwm.data.config import get_dataset_config
from drnwm.data.gnm import GNMDataset
from drnwm.data.latent_cache import LatentCache
from drnwm.data.mixture import MixtureSamples, collate_mixture, mask_gating_stats
from drnwm.data.samples import AnchorSamples, ChunkSamples, OneShotSamples, collate_dicts
from drnwm.diffusion import GaussianDiffusion
from drnwm.errors import CheckpointError, ConfigError
from drnwm.masks.cache import MaskCache
from drnwm.masks.epipolar import MaskConfig
from drnwm.masks.samples import MaskedChunks
from drnwm.models import from_pretrained, load_nwm_checkpoint
from drnwm.models.acdit import ACDiT
from drnwm.models.cdit import CDiT, CDiTConfig, cdit_config
from drnwm.tokenizers import build_tokenizer, tokenizer_fingerprint
from drnwm.train import checkpoint as ckpt_io
from drnwm.train.config import (ACDIT_SWITCHES, CDIT_PRESET_FIELDS, CDIT_RUN_FIELDS, INIT_SCRATCH, MASK_RUN_FIELDS,
                                Config)
from drnwm.train.diagnostics import HELD_OUT_SEED, LOW_T_RANGE, AnchorProbe, ConditioningProbe
from drnwm.train.losses import ACDiTStep, CDiTStep

# key of export_meta (so of every checkpoint's dataset_meta and export's config.json): the content
# fingerprint of the tokenizer's files, compared by --resume and by export (absent for pixel)
TOKENIZER_FINGERPRINT = "tokenizer_fingerprint"


@dataclass
class Recipe:
    """What a recipe gives the trainer: the bare model (what EMA, checkpoints and export see), a
    `step` module whose forward(batch) -> scalar loss wraps the model (DDP wraps this, so one DDP
    forward per backward even when a micro-batch mixes anchor and chunk samples), the sample
    dataset, its collate function, a preview function and the settings export writes beside the
    weights (`export_meta`, also every checkpoint's dataset_meta)."""

    model: nn.Module
    step: nn.Module
    dataset: Dataset
    collate: Callable
    preview: Callable | None
    export_meta: dict = field(default_factory=dict)
    find_unused_parameters: bool = False
    diagnostics: Callable | None = None   # diagnostics(model) -> dict of floats (held-out probes)
    # batch_stats(batch) -> {name: (numerator, denominator)}; the trainer sums both over each log
    # interval and logs name = numerator / denominator (e.g. the share of gated mask triplets)
    batch_stats: Callable | None = None


# ---------------------------------------------------------------------------------------------
# shared pieces

def build_tokenizer_from(cfg: Config):
    t = cfg.tokenizer
    spec = {"name": t.name}
    if t.name == "pixel":
        spec["space_to_depth"] = t.space_to_depth
    else:
        spec["path"] = t.path
    return build_tokenizer(spec)


def open_dataset(cfg: Config):
    d = cfg.data
    ds_cfg = get_dataset_config(d.name, root=d.root) if d.name else None
    return GNMDataset(d.root, config=ds_cfg, splits_dir=d.splits_dir, image_size=d.image_size)


def open_latents(cfg: Config, tokenizer, dataset):
    if cfg.data.latent_cache is None:
        return None
    cache = LatentCache(cfg.data.latent_cache)
    if cache.tokenizer_config != tokenizer.config():
        raise ConfigError(f"data.latent_cache {cfg.data.latent_cache} was encoded with tokenizer "
                          f"{cache.tokenizer_config}, but the config uses {tokenizer.config()}")
    cache.check_compatible(dataset)
    return cache


def dataset_meta(cfg: Config, dataset, tokenizer) -> dict:
    """What a rollout needs to use the exported model: tokenizer, image transform, camera, spacing."""
    c = dataset.config
    cam = dataset.camera
    fingerprint = tokenizer_fingerprint(tokenizer.config())
    return {
        **({TOKENIZER_FINGERPRINT: fingerprint} if fingerprint else {}),
        "tokenizer": tokenizer.config(),
        "dataset": {"name": c.name, "image_size": int(c.image_size), "crop_aspect": c.crop_aspect,
                    "metric_waypoint_spacing": float(c.metric_waypoint_spacing), "fps": int(c.fps),
                    "context_size": int(cfg.data.context_size), "camera": cam.to_dict() if cam else None},
        "diffusion": {"num_timesteps": cfg.diffusion.num_timesteps, "prediction": cfg.diffusion.prediction,
                      "loss_weighting": cfg.diffusion.loss_weighting},
        "recipe": cfg.recipe.name,
        "world": _world_settings(Path(cfg.data.root)),
    }


def _world_settings(root: Path) -> dict | None:
    """A synthetic world's seed and motion profile (world.json / camera.json), so that new
    trajectories can be rendered in a model's training world (`drnwm world generate --world-seed`)."""
    try:
        world = json.loads((root / "world.json").read_text())
        camera = json.loads((root / "camera.json").read_text())
    except (OSError, ValueError):
        return None
    return {"world_seed": world.get("seed"), "motion_profile": camera.get("motion_profile", "classic")}


def cdit_config_for(cfg: Config, tokenizer, dataset):
    C, h, w = tokenizer.latent_shape(dataset.image_size)
    if h != w:
        raise ConfigError(f"the tokenizer gives a non-square latent {C}x{h}x{w}")
    m = cfg.model
    over = {k: getattr(m, k) for k in CDIT_PRESET_FIELDS if getattr(m, k) is not None}
    learn_sigma = m.learn_sigma if m.learn_sigma is not None else cfg.diffusion.prediction == "eps"
    if learn_sigma and cfg.diffusion.prediction != "eps":
        raise ConfigError(f"model.learn_sigma needs diffusion.prediction=eps (got {cfg.diffusion.prediction!r})")
    passed = {f.name: getattr(m, f.name) for f in dataclasses.fields(CDiTConfig)
              if f.name not in CDIT_PRESET_FIELDS + CDIT_RUN_FIELDS + ("learn_sigma",)}
    if m.ray_embedding:
        if dataset.camera is None:
            raise ConfigError(f"model.ray_embedding needs the dataset's camera: {cfg.data.root} has no camera.json")
        passed.update(ray_camera=dataset.camera.to_dict(),
                      ray_spacing=float(dataset.config.metric_waypoint_spacing))
    return cdit_config(m.arch, input_size=h, in_channels=C, context_size=cfg.data.context_size,
                       grad_checkpointing=cfg.train.grad_checkpointing, learn_sigma=learn_sigma, **passed, **over)


def open_data(cfg: Config, device):
    """The tokenizer (on `device`), the dataset and its latent cache (None without one)."""
    tok = build_tokenizer_from(cfg)
    if hasattr(tok, "to"):
        tok = tok.to(device)
    ds = open_dataset(cfg)
    return tok, ds, open_latents(cfg, tok, ds)


def build_diffusion(cfg: Config):
    d = cfg.diffusion
    return GaussianDiffusion(num_timesteps=d.num_timesteps, prediction=d.prediction, loss_weighting=d.loss_weighting)


# ---------------------------------------------------------------------------------------------
# cdit

def oneshot_samples(cfg: Config, ds, split: str, latents, seed: int):
    """The cdit recipe's samples of `split` (training, and the held-out diagnostics)."""
    r = cfg.recipe
    return OneShotSamples(ds, split=split, context_size=cfg.data.context_size, seed=seed, latents=latents,
                          num_goals=r.goals_per_sample, max_offset=r.goal_range,
                          end_margin=r.goal_range if r.end_margin is None else r.end_margin,
                          goal_offsets=r.goal_offsets, short_goal_max=r.short_goal_max,
                          short_goal_share=r.short_goal_share, anchor_interval=r.anchor_interval,
                          anchor_goal_share=r.anchor_goal_share, rel_t_scale=cfg.model.rel_t_scale)


def build_cdit(cfg: Config, device) -> Recipe:
    tok, ds, latents = open_data(cfg, device)
    r = cfg.recipe
    samples = oneshot_samples(cfg, ds, cfg.data.split, latents, cfg.train.seed)
    _need_samples(samples, cfg)
    model = CDiT(cdit_config_for(cfg, tok, ds))
    if r.init is not None:
        model.load_state_dict(load_init_model(cfg, expect=model.cfg).state_dict())
    diffusion = build_diffusion(cfg)
    step = CDiTStep(model, diffusion, tok, cfg.train.seed, cfg.tokenizer.sample, latents is not None)
    meta = {**dataset_meta(cfg, ds, tok), "model": {"class": "CDiT", "config": model.cfg.to_dict()}}
    diag = None
    if cfg.train.diag_every:
        # the same source as training (the latent cache when there is one: step.flatten encodes
        # images only when the run reads images)
        held_out = oneshot_samples(cfg, ds, cfg.data.diag_split, latents, seed=HELD_OUT_SEED)
        diag = ConditioningProbe(held_out, cfg.train.diag_samples, diffusion, lambda b: step.flatten(b)[1:3],
                                 device=device, low_t_range=LOW_T_RANGE)
    return Recipe(model, step, samples, collate_dicts, step.preview, meta, diagnostics=diag)


# ---------------------------------------------------------------------------------------------
# initial weights (recipe.init)

def load_init_model(cfg: Config, expect=None):
    """The model that `recipe.init` points at: a drnwm training checkpoint's CDiT (its EMA or model),
    a from_pretrained folder (a CDiT, or an AC-DiT for the acdit recipe to continue), or an NWM
    .pth.tar (via models.load_nwm_checkpoint). Its CDiT config (an AC-DiT's backbone's) must equal
    `expect` when given."""
    path = Path(cfg.recipe.init)
    which = cfg.recipe.init_which
    if path.is_dir():
        model, _ = from_pretrained(path)
    elif ckpt_io.is_training_checkpoint(path):
        ck = ckpt_io.load_checkpoint(path)
        mcfg = ck.get("dataset_meta", {}).get("model", {})
        if mcfg.get("class") != "CDiT":
            raise CheckpointError(f"recipe.init {path}: a {mcfg.get('class')} training checkpoint, expected a CDiT")
        model = CDiT(CDiTConfig.from_dict(mcfg["config"]))
        model.load_state_dict(ck[which])
    else:
        model = load_nwm_checkpoint(path, which=which, arch=expect)  # shapes checked against `expect`
    if expect is not None:
        ignored = {"grad_checkpointing"}
        adding_rays = expect.ray_embedding and not model.cfg.ray_embedding  # see with_rays
        if adding_rays:
            ignored |= {"ray_embedding", "ray_camera", "ray_spacing"}
        got = {k: v for k, v in model.cfg.to_dict().items() if k not in ignored}
        want = {k: v for k, v in expect.to_dict().items() if k not in ignored}
        if got != want:
            diff = {k: (got.get(k), want.get(k)) for k in want if got.get(k) != want.get(k)}
            raise CheckpointError(f"recipe.init {path}: its CDiT config differs from the configured one "
                                  f"(checkpoint, config): {diff}")
        if adding_rays:
            model = with_rays(model, expect)
    return model


def with_rays(model: CDiT, cfg: CDiTConfig) -> CDiT:
    """`model` (a CDiT without ray embedding) as a CDiT of `cfg` (the same with ray_embedding): every
    weight copied, the ray embedder at its zero-output init, so the result computes what `model` did."""
    if type(model) is not CDiT:
        raise CheckpointError(f"ray embedding can only be added to a plain CDiT (got {type(model).__name__}): "
                              "train its CDiT with model.ray_embedding first")
    new = CDiT(cfg)
    missing, unexpected = new.load_state_dict(model.state_dict(), strict=False)
    bad = [k for k in missing if not k.startswith("ray_embedder.")]
    if bad or unexpected:
        raise CheckpointError(f"adding the ray embedding: missing {bad}, unexpected {unexpected}")
    return new


def continue_acdit(old: ACDiT, path, **switches) -> ACDiT:
    """`old`'s weights in an AC-DiT built with this config's switches. Only the switches may differ
    (use_mask / use_future / use_chunk_attn change no parameter; a continuation with masks on is
    the use); chunk_size, concat_future and future_bias_key must match, else a CheckpointError names
    what differs (the CDiT config was checked by load_init_model; gate_fut_init is an init only)."""
    diff = {k: (getattr(old.ac_cfg, k), switches[k]) for k in ("chunk_size", "concat_future", "future_bias_key")
            if getattr(old.ac_cfg, k) != switches[k]}
    if diff:
        raise CheckpointError(f"recipe.init {path}: its AC-DiT differs from the configured one (checkpoint, config): "
                              f"{diff}")
    model = ACDiT(dataclasses.replace(old.ac_cfg, use_future=switches["use_future"], use_mask=switches["use_mask"],
                                      use_chunk_attn=switches["use_chunk_attn"]))
    model.load_state_dict(old.state_dict())
    return model


# ---------------------------------------------------------------------------------------------
# acdit

def build_acdit(cfg: Config, device) -> Recipe:
    tok, ds, latents = open_data(cfg, device)
    r, m = cfg.recipe, cfg.model
    common = dict(split=cfg.data.split, context_size=cfg.data.context_size, seed=cfg.train.seed, latents=latents,
                  rel_t_scale=m.rel_t_scale)
    anchors = AnchorSamples(ds, max_jump=r.max_jump, **common)
    lengths = sorted(set(r.chunk_sizes), reverse=True) if r.chunk_sizes else [r.chunk_size]  # the longest first
    chunk_parts = [ChunkSamples(ds, chunk_size=k, **common) for k in lengths]
    chunks = chunk_parts[0]
    _need_samples(anchors, cfg)
    for part in chunk_parts:
        _need_samples(part, cfg)
    mcfg = cdit_config_for(cfg, tok, ds)
    switches = dict(chunk_size=r.chunk_size, **{k: getattr(m, k) for k in ACDIT_SWITCHES})
    if cfg.recipe.init == INIT_SCRATCH:
        torch.manual_seed(cfg.train.seed)  # the same random start for every arm of an experiment
        init = CDiT(mcfg)
    else:
        init = load_init_model(cfg, expect=mcfg)
    if isinstance(init, ACDiT):  # continue an AC-DiT (e.g. with its masks switched on)
        model = continue_acdit(init, cfg.recipe.init, **switches)
    else:
        model = ACDiT.from_cdit(init, **switches)
    if cfg.train.grad_checkpointing:
        model.cfg = dataclasses.replace(model.cfg, grad_checkpointing=True)
    use_mask = m.use_mask and cfg.masks.source != "none"
    if use_mask:
        cache = open_mask_cache(cfg)
        if cache is not None and tuple(cache.mask_config.grid) != (mcfg.grid_size, mcfg.grid_size):
            raise ConfigError(f"masks.cache {cfg.masks.cache} has a {cache.mask_config.grid} token grid, the model "
                              f"{mcfg.grid_size} x {mcfg.grid_size}: rebuild it with the model's grid")
        if cache is not None:  # chunk K, stride, context, and the data the masks were built from
            cache.check_compatible(ds, chunk_size=chunks.chunk_size, strides=chunks.strides,
                                   context_size=cfg.data.context_size, split=cfg.data.split)
        if cache is not None and len(chunk_parts) > 1:
            raise ConfigError("recipe.chunk_sizes with a mask cache: build the masks on the fly (masks.source=poses "
                              "or exact); a cache holds one chunk length")
        chunk_parts = [MaskedChunks(part, mask_config_for(cfg, ds.image_size, mcfg.grid_size), cfg.masks.source,
                                    cache=cache, smooth=(cfg.masks.alpha, cfg.masks.tau_temp)) for part in chunk_parts]
    samples = MixtureSamples(anchors, chunk_parts, r.chunk_fraction, cfg.train.seed)
    diffusion = build_diffusion(cfg)
    step = ACDiTStep(model, diffusion, tok, cfg.train.seed, cfg.tokenizer.sample, latents is not None,
                     m.use_future, use_mask)
    meta = {**dataset_meta(cfg, ds, tok), "model": {"class": "ACDiT", "config": model.ac_cfg.to_dict()},
            "masks": {"source": cfg.masks.source, **(mask_config_for(cfg, ds.image_size, mcfg.grid_size).to_dict())}}
    diag = None
    if cfg.train.diag_every and m.use_future:
        held_out = ChunkSamples(ds, chunk_size=r.chunk_size,
                                **{**common, "split": cfg.data.diag_split, "seed": HELD_OUT_SEED})
        if use_mask and cfg.masks.source in ("poses", "exact"):
            held_out = MaskedChunks(held_out, mask_config_for(cfg, ds.image_size, mcfg.grid_size), cfg.masks.source,
                                    smooth=(cfg.masks.alpha, cfg.masks.tau_temp))
        diag = AnchorProbe(held_out, cfg.train.diag_samples, diffusion, step.chunk_inputs, device=device)
    return Recipe(model, step, samples, collate_mixture, step.preview, meta, find_unused_parameters=True,
                  diagnostics=diag, batch_stats=mask_gating_stats if use_mask else None)


def mask_config_for(cfg: Config, image_size: int, grid: int):
    fields = {f.name: getattr(cfg.masks, f.name) for f in dataclasses.fields(MaskConfig)
              if f.name not in MASK_RUN_FIELDS}
    return MaskConfig(image_size=(image_size, image_size), grid=(grid, grid), seed=cfg.train.seed, **fields)


def open_mask_cache(cfg: Config):
    if cfg.masks.source != "cache":
        return None
    return MaskCache(cfg.masks.cache)


def _need_samples(samples, cfg: Config) -> None:
    if len(samples) < cfg.train.batch_size:
        raise ConfigError(f"{type(samples).__name__} over {cfg.data.root} (split {cfg.data.split}) has "
                          f"{len(samples)} samples, fewer than train.batch_size {cfg.train.batch_size}: the "
                          "trajectories are too short for the recipe's offsets, or the split is small")
