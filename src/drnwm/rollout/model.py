"""The model-backed world model: a CDiT or AC-DiT + tokenizer + sampler behind `WorldModel`.

- CDiT: every request is split into single targets and generated one-shot from its past context
  (anchors, AR steps, and - in anchor mode - chunk frames without a future anchor; this is the
  ablation "AR vs anchor inference, same model").
- AC-DiT: requests without a future anchor go through it with `future=None` (it is then a CDiT);
  requests with one are generated as a chunk of K frames jointly, with forward / inverse actions
  and, when the model uses masks and a camera is known, bidirectional epipolar masks built at
  inference from the commanded poses (`drnwm.masks`, source "poses"): F from the commanded motion
  and the camera, correspondences from matching the past frame with the generated anchor.

Batched across requests; noise is drawn per request from `request.seed`, so with a deterministic
sampler (DDIM, eta 0) a rollout gives the same frames however its requests are batched.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import os
from collections import defaultdict
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from drnwm.data.actions import REL_T_SCALE, model_inputs
from drnwm.diffusion import make_sampler
from drnwm.errors import CheckpointError, ConfigError
from drnwm.fastpath import FastModel
from drnwm.geometry.camera import Camera
from drnwm.masks import MaskConfig
from drnwm.models import from_pretrained
from drnwm.models.acdit import ACDiT
from drnwm.models.checkpoint import config_value
from drnwm.rollout import inference_masks
from drnwm.rollout.api import GenerationRequest, WorldModel
from drnwm.rollout.interactive import InteractiveMixin
from drnwm.tokenizers import build_tokenizer

# How a world model samples unless told otherwise: DDIM at 50 steps for speed (NWM evaluates with
# 250 DDPM steps); every loader and every command takes its defaults from here.
DEFAULT_SAMPLER = "ddim"
DEFAULT_STEPS = 50
DEFAULT_DEVICE = "cpu"


class ModelWorldModel(InteractiveMixin, WorldModel):
    def __init__(self, model: torch.nn.Module, tokenizer, sampler, *, spacing: float, image_size: tuple[int, int],
                 camera=None, device: str | torch.device = "cpu", max_batch: int | None = None,
                 use_masks: bool | None = None, matcher=None, dtype: torch.dtype = torch.float32,
                 fast: bool = False, compile: bool = False, mask_config=None, use_future: bool | None = None,
                 use_chunk_attn: bool | None = None, source: str = "the model",
                 trained_chunk: tuple[int, str] | None = None):
        """use_future / use_masks / use_chunk_attn: the AC-DiT component switches at inference (the
        paper's Table 6): None = as trained; a switch only turns a trained component off.
        source: how errors name the model (its folder). trained_chunk: (K, where it is recorded),
        the chunk length of the AC-DiT's training samples (default: its config's chunk_size)."""
        self.source = str(source)
        self.model = model.to(device).eval()
        self.tokenizer = tokenizer
        self.sampler = sampler
        self.spacing = float(spacing)
        self.image_size = tuple(image_size)
        self.camera = camera
        self.device = torch.device(device)
        self.max_batch = max_batch
        self.dtype = dtype
        self.notes: list[str] = []
        self.is_acdit = isinstance(model, ACDiT)
        if self.is_acdit and trained_chunk is None:
            trained_chunk = (int(model.ac_cfg.chunk_size), "its config's model.chunk_size")
        self.trained_chunk = trained_chunk
        self.rel_t_scale = float(getattr(getattr(model, "cfg", None), "rel_t_scale", REL_T_SCALE))
        if fast or compile:  # opt-in fast path (drnwm.fastpath) in the fastest dtype this device has
            self.model = FastModel(self.model, dtype="auto", compile=compile)
            self.notes.append(f"fast inference path: {self.model.dtype_choice}, step-invariant work cached"
                              + (", torch.compile" if compile else ""))
        switched = any(v is not None for v in (use_future, use_masks, use_chunk_attn))
        trained = None
        if self.is_acdit:
            ac = trained = self.model.ac_cfg  # FastModel keeps its own copy: switch the one that runs
            ac = dataclasses.replace(
                ac, use_future=ac.use_future and (use_future is not False),
                use_mask=ac.use_mask and (use_masks is not False),
                use_chunk_attn=ac.use_chunk_attn and (use_chunk_attn is not False))
            self.model.ac_cfg = ac
        elif switched and any(v is not None for v in (use_future, use_chunk_attn)):
            self.notes.append("component switches ignored: the model is a CDiT")
        self.supports_future = bool(self.is_acdit and self.model.ac_cfg.use_future)
        self.use_masks = bool(self.supports_future and self.model.ac_cfg.use_mask)
        self.matcher = matcher
        self.mask_config = mask_config  # a drnwm.masks.MaskConfig (the training run's), or None = defaults
        self.exact_correspondences = None  # see use_exact_correspondences
        if not self.is_acdit:
            self.notes.append("CDiT: chunk frames are generated one-shot from the past context (no future anchor)")
        if self.use_masks and camera is None:
            self.use_masks = False
            self.notes.append("no epipolar masks at inference: no camera for this dataset")
        if self.is_acdit:
            ac = self.model.ac_cfg
            for name, label in (("use_future", "future anchor"), ("use_mask", "epipolar masks"),
                                ("use_chunk_attn", "chunk attention")):
                if not getattr(trained, name):  # not a switch: the model has never used it
                    self.notes.append(f"{label}: not in this model (trained without)")
                elif not getattr(ac, name):
                    self.notes.append(f"ablation: {label} switched off at inference")
            self.notes.append(f"AC-DiT at inference: future={ac.use_future}, masks={self.use_masks}, "
                              f"chunk={ac.use_chunk_attn}")

    def use_exact_correspondences(self, correspondences) -> None:
        """Build the masks from exact correspondences (`drnwm.synthetic.geometry.ExactCorrespondences`,
        the true poses and the world's depth) instead of matching p with the generated anchor: the
        masks' upper bound, PRIVILEGED 3-D information (labelled in the notes; never a paper-like row)."""
        if not self.use_masks:
            raise ConfigError("exact mask correspondences need a model that uses its epipolar masks at inference "
                              f"(this one does not: {'; '.join(self.notes) or 'no masks'})")
        self.exact_correspondences = correspondences
        self.notes.append("masks from EXACT p-f correspondences of the world's depth (privileged 3-D information: "
                          "an upper bound, not a paper-like row)")

    # ------------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, sampler: str = DEFAULT_SAMPLER, steps: int = DEFAULT_STEPS,
                        device: str | torch.device = DEFAULT_DEVICE, *, spacing: float | None = None, camera=None,
                        tokenizer=None, image_size: int | None = None, max_batch: int | None = None,
                        use_masks: bool | None = None, fast: bool = False, compile: bool = False,
                        spacing_override: float | None = None, vae_path: str | os.PathLike | None = None,
                        use_future: bool | None = None, use_mask: bool | None = None,
                        use_chunk_attn: bool | None = None, check_camera: bool = True) -> "ModelWorldModel":
        """A folder written by `drnwm.models.save_pretrained` (model.safetensors + config.json).

        The tokenizer comes from config["tokenizer"] (default: pixel); the image size from
        `image_size` or the config. Waypoint spacing (actions = metres / spacing): the one the model
        was trained with (config "metric_waypoint_spacing"). `spacing` is the dataset's: when the
        checkpoint has a spacing and the dataset's differs, that is a ConfigError (the actions would
        reach the model at another scale than in training) unless `spacing_override` says which
        spacing to use. Without a spacing in the checkpoint: `spacing`, else 0.25 (a note says so).

        Checked against the dataset (`image_size`, `camera`: the dataset's), each mismatch a
        ConfigError naming both values: the image size the model was trained at, the tokenizer's
        latent (channels x size) against the model's input, and the camera recorded in config.json
        (`check_camera=False` skips the last). `vae_path`: a local SD-VAE / autoencoder folder that
        replaces the tokenizer path recorded in config.json (or names the SD-VAE of a converted NWM
        checkpoint that records none). use_future / use_mask (or use_masks) / use_chunk_attn: the
        AC-DiT switches (`__init__`).
        """
        spacing_override = check_spacing_override(spacing_override)  # before loading anything
        path = Path(path)
        if not path.is_dir():
            raise CheckpointError(f"{path}: not a checkpoint folder (expected model.safetensors + config.json)")
        model, config = from_pretrained(path)
        config = config or {}
        notes = []
        if tokenizer is None and vae_path is not None:
            tokenizer = _vae_tokenizer(path, config, vae_path)
        if tokenizer is None:
            tokenizer = checkpoint_tokenizer(path, config)
        refuse_nonfinite_tokenizer(tokenizer, path)
        trained = config_value(config, "metric_waypoint_spacing")
        if spacing_override is not None:
            spacing = spacing_override
            notes.append(f"waypoint spacing overridden: {spacing:g} m (trained with {trained} m)")
        elif trained is not None:
            if spacing is not None and abs(float(spacing) - float(trained)) > 1e-6 * float(trained):
                raise ConfigError(
                    f"{path} was trained with metric_waypoint_spacing {float(trained):g} m, but the dataset's is "
                    f"{float(spacing):g} m: its actions would reach the model at {float(trained) / float(spacing):.2f}x "
                    "their training scale. Use a dataset made like the training data (`drnwm world generate` "
                    "with the checkpoint README's settings), or override explicitly (`drnwm rollout --spacing-override`, "
                    "ModelWorldModel.from_pretrained(spacing_override=)).")
            spacing = float(trained)
        elif spacing is None:
            spacing = 0.25
            notes.append("waypoint spacing not in the checkpoint config: using 0.25 m")
        if image_size is None:
            image_size = config_value(config, "image_size")
            if isinstance(image_size, (list, tuple)):
                image_size = image_size[0]
        if image_size is None:
            raise ConfigError(f"{path}: config.json has no image_size; pass image_size= (or convert with "
                              "`drnwm convert-nwm --image-size N`)")
        check_fit(path, config, model, tokenizer, int(image_size), camera if check_camera else None)
        if not check_camera and getattr(getattr(model, "cfg", None), "ray_embedding", False):
            notes.append("camera not checked: this model embeds the rays of the camera it was trained with")
        recorded = (config.get("dataset") or {}).get("camera") if isinstance(config.get("dataset"), dict) else None
        if camera is None and isinstance(recorded, dict):  # no dataset given: the training camera
            camera = Camera.from_dict(recorded)
            notes.append("camera: the one recorded in config.json (the training data's)")
        bound = getattr(tokenizer, "latent_bound", None)
        prediction = (config.get("diffusion") or {}).get("prediction", "eps")
        smp = make_sampler(sampler, steps, clip_x0=bound, prediction=prediction)
        if bound:
            notes.append(f"x0 estimate clipped to [-{bound:g}, {bound:g}] at every step (bounded {tokenizer.name} latents)")
        mask_cfg = checkpoint_mask_config(config.get("masks"), notes)
        wm = cls(model, tokenizer, smp, spacing=float(spacing), image_size=(int(image_size), int(image_size)),
                 camera=camera, device=device, max_batch=max_batch,
                 use_masks=use_mask if use_masks is None else use_masks, fast=fast, compile=compile,
                 mask_config=mask_cfg, use_future=use_future, use_chunk_attn=use_chunk_attn, source=str(path),
                 trained_chunk=trained_chunk_size(config, model) if isinstance(model, ACDiT) else None)
        wm.notes = notes + wm.notes
        wm.notes.append(f"sampler {sampler}, {steps} steps")
        return wm

    # ------------------------------------------------------------------------------------------
    def _encode(self, images: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.tokenizer.encode(images.to(self.device, self.dtype))

    def _noise(self, req: GenerationRequest, shape, generator, part: int = 0) -> torch.Tensor:
        g = generator
        if req.seed is not None:
            g = torch.Generator().manual_seed(int(req.seed) * 1000003 + part)
        return torch.randn(shape, generator=g).to(self.device, self.dtype)

    @staticmethod
    def _step_generators(items, generator):
        """DDPM's step noise per sample: one generator per (request, part), seeded from the request's
        seed (apart from its initial noise's), so a frame depends on its own seed only, not on the
        batch it is drawn in nor on how many processes share the cases; the call's shared generator
        when a request has no seed."""
        if any(r.seed is None for r, _ in items):
            return generator
        seeds = [np.random.SeedSequence([int(r.seed) & (2 ** 64 - 1), int(part), 1]).generate_state(1, np.uint64)[0]
                 for r, part in items]
        return [torch.Generator().manual_seed(int(s)) for s in seeds]

    def _sample(self, model_fn, noise: torch.Tensor, generator, what: str):
        """x0 from `noise`; CheckpointError when the network's output is non-finite at any step (a
        clipped x0 would hide an inf output as a saturated frame, a NaN would decode to black)."""
        kwargs = {}
        if "generator" in inspect.signature(self.sampler.sample).parameters:
            kwargs["generator"] = generator
        finite = torch.ones((), dtype=torch.bool, device=self.device)

        def checked(x, t):
            nonlocal finite
            out = model_fn(x, t)
            finite = finite & torch.isfinite(out).all()  # stays on the device: one sync at the end
            return out

        with torch.no_grad():
            x0 = self.sampler.sample(checked, noise, **kwargs)
        if not bool(finite & torch.isfinite(x0).all()):
            raise CheckpointError(f"{self.source}: the model's prediction of {what} is not finite (NaN/inf) from "
                                  "finite inputs: its weights (or actions far outside any training range) overflow; "
                                  "no frame is returned")
        return x0

    def _decode(self, x0: torch.Tensor, what: str) -> torch.Tensor:
        with torch.no_grad():
            imgs = self.tokenizer.decode(x0).float().cpu()
        if not bool(torch.isfinite(imgs).all()):
            name = getattr(self.tokenizer, "name", "")
            raise CheckpointError(f"{self.source}: the {name} tokenizer decoded {what} to non-finite (NaN/inf) pixels: "
                                  "its weights overflow; no frame is returned")
        return imgs

    def _check_inputs(self, what: str, *tensors: torch.Tensor) -> None:
        # finite float64 motion can still overflow the float32 the model takes
        if not all(bool(torch.isfinite(z).all()) for z in tensors):
            raise ConfigError(f"the actions of {what} are not finite as the model's float32 inputs (NaN/inf, or a "
                              "motion beyond 3.4e38 action units)")

    def check_schedule(self, schedule) -> None:
        """ConfigError before the first model call when an anchor schedule's chunks are longer than
        the AC-DiT's training chunks, or their future anchor further ahead (see `_check_chunk`)."""
        if not self.supports_future:
            return  # chunks go one-shot through the backbone: no chunk length to respect
        for spec in schedule.chunks():
            self._check_chunk(len(spec.targets), spec.future - spec.context[-1], schedule.interval)

    def _check_chunk(self, k: int, jump: int, interval: int | None = None) -> None:
        """An AC-DiT's chunk samples were K frames with the anchor K + 1 frames ahead (stride 1): a
        shorter chunk (an anchor interval <= K + 1, the paper's interval ablation) stays within what it
        saw; a longer one exceeds its chunk position embedding, or, with chunk attention off, runs
        on relations it has never seen."""
        K, where = self.trained_chunk
        if k > K or jump > K + 1:
            asked = f"anchor interval {interval}" if interval else "this request"
            raise ConfigError(f"{self.source} was trained on chunks of {K} frames with the future anchor {K + 1} "
                              f"frames ahead ({where} = {K}), but {asked} asks for chunks of {k} frames with the "
                              f"anchor {jump} frames ahead: use an anchor interval of at most {K + 1} (--interval, "
                              "interval=)")

    def generate(self, requests: Sequence[GenerationRequest], generator=None) -> list[torch.Tensor]:
        out: list[torch.Tensor | None] = [None] * len(requests)
        singles, chunks = [], defaultdict(list)
        for i, r in enumerate(requests):
            r.validate()
            if r.future is not None and self.supports_future:
                self._check_chunk(r.num_targets, int(r.rel_t[0] - r.rel_t_future[0]))
                chunks[(r.num_targets, r.context.shape[0])].append(i)
            else:
                for j in range(r.num_targets):
                    singles.append((i, j))
        if singles:
            self._generate_singles(requests, singles, out, generator)
        for (_, _), idx in chunks.items():
            frames = self._generate_chunks([requests[i] for i in idx], generator)
            for i, f in zip(idx, frames):
                out[i] = f
        return out  # type: ignore[return-value]

    def _generate_singles(self, requests, singles, out, generator):
        """One-shot frames (anchors, AR steps, CDiT chunk frames): one target per batch row."""
        by_n = defaultdict(list)
        for i, j in singles:
            by_n[requests[i].context.shape[0]].append((i, j))
        parts: dict[int, list] = defaultdict(list)
        for _, items in by_n.items():
            ctx = torch.stack([requests[i].context for i, _ in items])  # (B, N, 3, H, W)
            B, N = ctx.shape[:2]
            lat_ctx = self._encode(ctx.flatten(0, 1))
            lat_ctx = lat_ctx.view(B, N, *lat_ctx.shape[1:])
            y, rel_t = model_inputs(torch.stack([requests[i].rel_poses[j] for i, j in items]),
                                    torch.stack([requests[i].rel_t[j] for i, j in items]), self.spacing,
                                    self.rel_t_scale)
            what = _describe([requests[i] for i, _ in items], [j for _, j in items])
            self._check_inputs(what, y, rel_t)
            y, rel_t = y.to(self.device, self.dtype), rel_t.to(self.device, self.dtype)
            shape = lat_ctx.shape[2:]
            noise = torch.stack([self._noise(requests[i], shape, generator, j) for i, j in items])
            if self.is_acdit:
                def model_fn(x, t):
                    o = self.model(x[:, None], t, y[:, None], rel_t[:, None], lat_ctx, future=None)
                    return o[:, 0]
            else:
                def model_fn(x, t):
                    return self.model(x, t, y, lat_ctx, rel_t)
            gens = self._step_generators([(requests[i], j) for i, j in items], generator)
            imgs = self._decode(self._sample(model_fn, noise, gens, what), what)
            for (i, j), img in zip(items, imgs):
                parts[i].append((j, img))
        for i, lst in parts.items():
            lst.sort(key=lambda p: p[0])
            out[i] = torch.stack([img for _, img in lst])

    def _generate_chunks(self, reqs: list[GenerationRequest], generator) -> list[torch.Tensor]:
        """AC-DiT chunks: K frames jointly, conditioned on past context + future anchor."""
        B, K, N = len(reqs), reqs[0].num_targets, reqs[0].context.shape[0]
        ctx = torch.stack([r.context for r in reqs])
        lat_ctx = self._encode(ctx.flatten(0, 1))
        lat_ctx = lat_ctx.view(B, N, *lat_ctx.shape[1:])
        lat_fut = self._encode(torch.stack([r.future for r in reqs]))
        d = dict(device=self.device, dtype=self.dtype)
        acts, rel_t = model_inputs(torch.stack([r.rel_poses for r in reqs]), torch.stack([r.rel_t for r in reqs]),
                                   self.spacing, self.rel_t_scale)
        acts_inv, rel_t_f = model_inputs(torch.stack([r.rel_poses_inv for r in reqs]),
                                         torch.stack([r.rel_t_future for r in reqs]), self.spacing, self.rel_t_scale)
        what = _describe(reqs)
        self._check_inputs(what, acts, rel_t, acts_inv, rel_t_f)
        acts, rel_t, acts_inv, rel_t_f = (z.to(**d) for z in (acts, rel_t, acts_inv, rel_t_f))
        noise = torch.stack([self._noise(r, (K, *lat_ctx.shape[2:]), generator) for r in reqs])
        masks = self._masks(reqs) if self.use_masks else None
        mask_past, mask_fut = (masks if masks is not None else (None, None))

        def model_fn(x, t):
            return self.model(x, t, acts, rel_t, lat_ctx, future=lat_fut, actions_inv=acts_inv,
                              rel_t_future=rel_t_f, mask_past=mask_past, mask_future=mask_fut)

        x0 = self._sample(model_fn, noise, self._step_generators([(r, 0) for r in reqs], generator), what)
        imgs = self._decode(x0.flatten(0, 1), what)
        return list(imgs.view(B, K, *imgs.shape[1:]))

    def _masks(self, reqs: list[GenerationRequest]):
        """(mask_past, mask_future) (B, K, L, L) bool from the commanded poses, or None."""
        try:
            return inference_masks.chunk_masks_from_poses(self, reqs)
        except NotImplementedError as e:
            if str(e) not in self.notes:
                self.notes.append(str(e))
            self.use_masks = False
            return None


def check_spacing_override(value) -> float | None:
    """`--spacing-override` / `spacing_override=` as a float: None stays None; anything but a
    positive finite number of metres (in float32, where actions are computed) is a ConfigError:
    actions are metres / spacing, so 0 gives infinite actions, a negative spacing mirrors them,
    NaN poisons every frame."""
    if value is None:
        return None
    try:
        spacing = float(value)
    except (TypeError, ValueError):
        spacing = float("nan")
    f32 = torch.finfo(torch.float32)
    if isinstance(value, bool) or not math.isfinite(spacing) or not f32.tiny <= spacing <= f32.max:
        raise ConfigError(f"--spacing-override must be a positive finite waypoint spacing in metres, got {value!r}")
    return spacing


def _describe(reqs, parts=None) -> str:
    """'frame(s) [..] of case(s) [..]' of requests (only target parts[n] of reqs[n] when given)."""
    targets, cases = set(), set()
    for n, r in enumerate(reqs):
        ts = list(r.meta.get("targets") or [])
        targets.update(ts if parts is None else ts[parts[n]:parts[n] + 1])
        cases.add(r.meta.get("case", 0))

    def show(xs):
        xs = sorted(xs)
        return str(xs[:8])[:-1] + ", ...]" if len(xs) > 8 else str(xs)

    return f"frame(s) {show(targets)} of case(s) {show(cases)}"


def trained_chunk_size(config: dict, model) -> tuple[int, str]:
    """(K, where it is recorded): the chunk length of an AC-DiT's training samples. A training export
    records its recipe (config.json training.config.recipe.chunk_size); otherwise the model's chunk
    position embedding (model.chunk_size) is the bound."""
    own = int(model.ac_cfg.chunk_size)
    training = config.get("training") if isinstance(config.get("training"), dict) else {}
    run = training.get("config") if isinstance(training.get("config"), dict) else {}
    recipe = run.get("recipe") if isinstance(run.get("recipe"), dict) else {}
    k = recipe.get("chunk_size")
    if type(k) is int and k >= 1 and recipe.get("name", "acdit") == "acdit":
        return min(k, own), "config.json training.config.recipe.chunk_size"
    return own, "config.json model.chunk_size"


def refuse_nonfinite_tokenizer(tokenizer, path) -> None:
    """CheckpointError when the tokenizer's network holds NaN/inf weights (they decode every frame to
    NaN, which becomes black uint8 frames); the model's own weights are checked when read."""
    net = getattr(tokenizer, "vae", None)
    if not isinstance(net, torch.nn.Module):
        return
    bad = [n for n, t in [*net.named_parameters(), *net.named_buffers()]
           if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        where = getattr(tokenizer, "path", None) or path
        name = getattr(tokenizer, "name", "")
        raise CheckpointError(f"{where}: the {name} tokenizer has non-finite (NaN/inf) weights "
                              f"({', '.join(bad[:5])}{' ...' if len(bad) > 5 else ''}); refusing these weights")


def checkpoint_tokenizer(path: Path, config: dict):
    """The tokenizer a checkpoint folder's config.json names (default: pixel); a relative path is
    the folder's own copy (an export carries its autoencoder in `tokenizer/`)."""
    tok_cfg = config_value(config, "tokenizer") or {"name": "pixel"}
    if isinstance(tok_cfg, dict):
        tok_cfg = {k: v for k, v in tok_cfg.items() if k in ("name", "path", "space_to_depth")}
        if tok_cfg.get("path") and not Path(tok_cfg["path"]).is_absolute() and (Path(path) / tok_cfg["path"]).is_dir():
            tok_cfg["path"] = str(Path(path) / tok_cfg["path"])
    return build_tokenizer(tok_cfg)


def _vae_tokenizer(path: Path, config: dict, vae_path):
    """The checkpoint's VAE tokenizer loaded from `vae_path` (its recorded settings kept), or an
    SD-VAE when config.json names no tokenizer (a converted NWM checkpoint)."""
    tok_cfg = config.get("tokenizer") if isinstance(config.get("tokenizer"), dict) else {"name": "sd-vae"}
    if tok_cfg.get("name") == "pixel":
        raise ConfigError(f"{path} uses the pixel tokenizer (config.json tokenizer.name = pixel): --vae-path "
                          f"{vae_path} does not apply to it")
    return build_tokenizer({**{k: v for k, v in tok_cfg.items() if k not in ("scale",)}, "path": str(vae_path)})


def _trained_image_size(config: dict):
    for section in (config.get("dataset"), config):
        if isinstance(section, dict) and section.get("image_size") is not None:
            v = section["image_size"]
            return int(v[0] if isinstance(v, (list, tuple)) else v)
    return None


def check_fit(path, config: dict, model, tokenizer, image_size: int, camera=None) -> None:
    """ConfigError (naming both values) when frames of `image_size` px or `camera` do not fit the
    checkpoint: its training image size, its model's latent input vs the tokenizer's latent of such
    a frame, and the camera it was trained with (config.json dataset.camera)."""
    trained = _trained_image_size(config)
    cdit_cfg = getattr(model, "cfg", None)
    if trained is not None and trained != int(image_size):
        latents = (f" (its model takes {cdit_cfg.in_channels} x {cdit_cfg.input_size} x {cdit_cfg.input_size} latents)"
                   if cdit_cfg is not None else "")
        raise ConfigError(f"{path} was trained on {trained} x {trained} frames, but the frames given are "
                          f"{image_size} x {image_size}{latents}: use a dataset of image size {trained} px")
    if cdit_cfg is not None and hasattr(tokenizer, "latent_shape"):
        try:
            got = tuple(int(v) for v in tokenizer.latent_shape((int(image_size), int(image_size))))
        except (NotImplementedError, ValueError, TypeError):
            got = None
        want = (int(cdit_cfg.in_channels), int(cdit_cfg.input_size), int(cdit_cfg.input_size))
        if got is not None and got != want:
            hint = (" (config.json names no tokenizer: give the SD-VAE folder with --vae-path)"
                    if not isinstance(config.get("tokenizer"), dict) else "")
            raise ConfigError(f"{path}: its model takes {want[0]}-channel {want[1]} x {want[2]} latents, but "
                              f"{image_size} x {image_size} frames through the {getattr(tokenizer, 'name', 'tokenizer')} "
                              f"tokenizer give {got[0]}-channel {got[1]} x {got[2]} latents{hint}")
    recorded = (config.get("dataset") or {}).get("camera") if isinstance(config.get("dataset"), dict) else None
    if camera is not None and isinstance(recorded, dict):
        ours = camera.to_dict() if hasattr(camera, "to_dict") else dict(camera)
        diff = [k for k in ("width", "height", "fx", "fy", "cx", "cy", "mount_height", "mount_forward", "pitch")
                if k in recorded and k in ours
                and abs(float(recorded[k]) - float(ours[k])) > 1e-4 * max(1.0, abs(float(recorded[k])))]
        if diff:
            show = lambda d: ", ".join(f"{k} {float(d[k]):.4g}" for k in diff)  # noqa: E731
            raise ConfigError(f"{path} was trained with another camera: checkpoint {show(recorded)}; dataset "
                              f"{show(ours)}. Use a dataset made with the checkpoint's camera "
                              "(ModelWorldModel.from_pretrained(check_camera=False) to run it anyway)")


def checkpoint_mask_config(section, notes: list):
    """The training run's mask settings (checkpoint config["masks"]: MaskConfig fields + "source"), so
    that inference builds its masks as training did (variant, gating thresholds, smoothing); None
    (defaults) when the checkpoint has none or they do not parse (a note says so)."""
    if not isinstance(section, dict):
        return None
    fields = {k: v for k, v in section.items() if k != "source"}
    try:
        return MaskConfig.from_dict(fields)
    except (ConfigError, TypeError, ValueError) as e:
        notes.append(f"checkpoint mask settings not used ({e}); inference masks use the defaults")
        return None
