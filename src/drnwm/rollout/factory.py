"""The one world-model factory: every command (`rollout`, `plan`, `eval`, `ablate`, the Python
API `drnwm.load`) names its world model the same way and gets it from `load_world_model`.

    spec = a checkpoint folder (model.safetensors + config.json, `drnwm.models.save_pretrained`),
           "oracle"    (the synthetic world rendered at the commanded pose: the upper bound), or
           "copy-last" (every prediction is the last conditioning frame: the no-motion baseline).

The AC-DiT component switches of the paper's Table 6 (future anchor / epipolar masks / chunk
attention) are arguments here and are applied by `ModelWorldModel` itself. The CLI's shared option
texts live here too, so that every command explains the same option with the same words.
"""

from __future__ import annotations

import difflib
import os
from pathlib import Path
from typing import Sequence

import torch

from drnwm.data.gnm import GNMDataset
from drnwm.diffusion.samplers import check_steps
from drnwm.errors import ConfigError
from drnwm.rollout.api import GenerationRequest, WorldModel
from drnwm.rollout.composite import AnchorSplitWorldModel
from drnwm.rollout.interactive import InteractiveMixin
from drnwm.rollout.model import (DEFAULT_DEVICE, DEFAULT_SAMPLER, DEFAULT_STEPS, ModelWorldModel,
                                 check_spacing_override)
from drnwm.rollout.oracle import OracleWorldModel
from drnwm.utils.images import to_uint8

ORACLE, COPY_LAST = "oracle", "copy-last"
SPECIAL = (ORACLE, COPY_LAST)

# One default rollout mode for every command. `ar` is NWM's protocol (a sliding window of the
# most recent frames, one jump per step): every checkpoint supports it (a CDiT, a converted NWM
# model, an AC-DiT), and its numbers are comparable with NWM's. `anchor` (DR-NWM's anchor-guided
# rollout) is opt-in: it needs an AC-DiT to use its future anchors.
DEFAULT_MODE = "ar"
MODES = ("ar", "anchor")
MASK_CORRESPONDENCES = ("matcher", "exact")

CHECKPOINT_HELP = ("world model: a checkpoint folder (model.safetensors + config.json), 'oracle' (renders the "
                   "true frame at the commanded pose; synthetic-world datasets) or 'copy-last' (repeats the last "
                   "observed frame: the no-motion baseline)")
MODE_HELP = ("ar (NWM's autoregressive rollout; the default everywhere because every checkpoint supports it and "
             "its numbers compare with NWM's) | anchor (DR-NWM's anchor-guided rollout; needs an AC-DiT to use "
             "the anchors)")
CHUNK_CONTEXT_HELP = ("anchor mode: rolling (the paper: a chunk's past context is the frames ending at the previous "
                      "anchor; one call per chunk) | anchors (observations + earlier anchors; all chunks in one call)")
FAST_HELP = ("fast inference path (drnwm.fastpath) in the fastest dtype the hardware has: bf16 on CUDA and on "
             "CPUs with bf16 units (2-3x faster CDiT-S/2 steps), fp32 elsewhere; the run's notes say which")
COMPILE_HELP = "fast path + torch.compile (first call compiles for ~20-60 s; pays off on long runs)"
VAE_HELP = ("local SD-VAE folder (diffusers AutoencoderKL: config.json + weights) for a checkpoint whose "
            "tokenizer is sd-vae; overrides the path recorded in its config.json")
SPACING_HELP = ("waypoint spacing (m) for the model's actions when the dataset's differs from the one the "
                "checkpoint was trained with (otherwise that is an error)")
SAMPLER_HELP = "ddim (deterministic, eta 0) | ddpm (ancestral, NWM's evaluation sampler)"
STEPS_HELP = "sampler steps (NWM evaluates with 250 DDPM steps)"
SEED_HELP = "sampling seed (noise per request is derived from it, the case and the targets)"
DEVICE_HELP = "torch device for the model: cpu, cuda, cuda:1, ..."
SPLIT_HELP = "dataset split whose test index / trajectories are used (splits/<split>/)"
CASE_HELP = "case number: its position in the split's index (0 = the first case)"
CASES_HELP = "how many cases: the first N of the index (default: all)"


def parse_names(text: str | None, n: int) -> list[str] | None:
    """A `--names "a b,c"` option: n comma-separated names (inner spaces kept), or None when not given."""
    if not text:
        return None
    names = [part.strip() for part in text.split(",") if part.strip()]
    if len(names) != n:
        raise ConfigError(f"--names has {len(names)} names for {n} runs")
    return names


def world_model_spec(checkpoint: str | os.PathLike | None) -> str:
    """The world model a command names with `--checkpoint`."""
    if not checkpoint:
        raise ConfigError("give the world model: --checkpoint CKPT_DIR, --checkpoint oracle or --checkpoint copy-last")
    return str(checkpoint)


def check_mode(mode: str, extra: Sequence[str] = ()) -> str:
    if mode not in (*MODES, *extra):
        raise ConfigError(f"--mode must be {' or '.join((*MODES, *extra))}, got {mode!r}")
    return mode


class CopyLastWorldModel(InteractiveMixin, WorldModel):
    """Trivial baseline: every predicted frame is the last conditioning frame (no motion at all).
    A learned model that scores worse than this has not learned to predict yet."""

    supports_future = False
    max_batch = None

    def __init__(self, image_size=None):
        self.image_size = tuple(image_size) if image_size is not None else None
        self.notes = ["copy-last: every prediction = the last conditioning frame"]

    def generate(self, requests: Sequence[GenerationRequest], generator=None) -> list[torch.Tensor]:
        return [r.context[-1:].expand(r.num_targets, *r.context.shape[1:]).clone() for r in requests]


def load_world_model(spec: str | os.PathLike, dataset=None, *, sampler: str = DEFAULT_SAMPLER,
                     steps: int = DEFAULT_STEPS, device: str | torch.device = DEFAULT_DEVICE, fast: bool = False, compile: bool = False,
                     spacing_override: float | None = None, vae_path: str | os.PathLike | None = None,
                     max_batch: int | None = None, use_future: bool | None = None, use_mask: bool | None = None,
                     use_chunk_attn: bool | None = None, mask_correspondences: str = "matcher",
                     anchor_spec: str | os.PathLike | None = None) -> WorldModel:
    """The world model named by `spec` (module docstring), checked against `dataset` (a
    `drnwm.data.gnm.GNMDataset`, or None): its image size, camera and waypoint spacing.

    use_future / use_mask / use_chunk_attn: AC-DiT switches at inference (None = as trained; a
    switch can only turn a trained component off). A world model without them notes that they
    were ignored.
    mask_correspondences: where the epipolar masks' p-f correspondences come from: "matcher" (the
    checkpoint's matcher on the frames, paper-like) or "exact" (the synthetic world's depth,
    `drnwm.synthetic.geometry.ExactCorrespondences`: privileged, an upper bound).
    anchor_spec: another world model that makes the anchors (the requests without a future anchor)
    while `spec` fills the chunks (`drnwm.rollout.composite.AnchorSplitWorldModel`; the switches
    apply to `spec` only); None = `spec` does both.
    """
    spec = resolve_checkpoint(spec)
    check_spacing_override(spacing_override)  # also where no model uses it: a bad value is never ignored
    check_steps(steps)  # likewise (the sampler checks it against the diffusion's timesteps again)
    if mask_correspondences not in MASK_CORRESPONDENCES:
        raise ConfigError(f"--mask-correspondences must be matcher or exact, got {mask_correspondences!r}")
    switches = (use_future, use_mask, use_chunk_attn)
    if spec == COPY_LAST:
        wm: WorldModel = CopyLastWorldModel(
            (dataset.image_size, dataset.image_size) if dataset is not None else None)
    elif spec == ORACLE:
        if dataset is None:
            raise ConfigError("the oracle renders a synthetic-world dataset: give its folder (data=)")
        wm = OracleWorldModel.from_dir(dataset.root, dataset.image_size)
    else:
        wm = ModelWorldModel.from_pretrained(
            spec, sampler=sampler, steps=steps, device=device,
            spacing=dataset.config.metric_waypoint_spacing if dataset is not None else None,
            camera=dataset.camera if dataset is not None else None,
            image_size=dataset.image_size if dataset is not None else None,
            max_batch=max_batch, fast=fast, compile=compile, spacing_override=spacing_override,
            vae_path=vae_path, use_future=use_future, use_mask=use_mask, use_chunk_attn=use_chunk_attn)
    if spec in SPECIAL and any(v is not None for v in switches):
        wm.notes.append(f"component switches ignored: {spec} is not an AC-DiT")
    if mask_correspondences == "exact":
        _use_exact_correspondences(wm, spec, dataset)
    if not anchor_spec:
        return wm
    anchors = load_world_model(anchor_spec, dataset, sampler=sampler, steps=steps, device=device, fast=fast,
                               compile=compile, spacing_override=spacing_override, vae_path=vae_path,
                               max_batch=max_batch)
    return AnchorSplitWorldModel(anchors, wm, anchor_name=Path(anchor_spec).name, chunk_name=Path(spec).name)


def _use_exact_correspondences(wm: WorldModel, spec: str, dataset) -> None:
    """Switch a masked AC-DiT's epipolar masks to the synthetic world's exact correspondences."""
    if not hasattr(wm, "use_exact_correspondences"):
        raise ConfigError(f"--mask-correspondences exact needs a trained AC-DiT with masks, not {spec}")
    if dataset is None or not (Path(dataset.root) / "world.json").is_file():
        raise ConfigError("--mask-correspondences exact needs a synthetic-world dataset (world.json): it reads "
                          "the world's depth")
    from drnwm.synthetic.geometry import ExactCorrespondences  # the synthetic world only

    wm.use_exact_correspondences(ExactCorrespondences(dataset.root, camera=dataset.camera))


def context_frames(world_model, dataset) -> int:
    """How many context frames a command feeds `world_model` on `dataset`: the world model's own
    (`num_context`: a checkpoint's network takes exactly its trained context size), else (the
    oracle, copy-last: any number) the dataset's context size (camera.json)."""
    n = getattr(world_model, "num_context", None)
    return int(dataset.config.context_size) if n is None else int(n)


def shipped_checkpoints() -> dict[str, str]:
    """{name: folder} of the checkpoints shipped inside the package (src/drnwm/assets/checkpoints)."""
    root = os.path.join(os.path.dirname(os.path.dirname(__file__)), "assets", "checkpoints")
    if not os.path.isdir(root):
        return {}
    return {n: os.path.join(root, n) for n in sorted(os.listdir(root))
            if os.path.isfile(os.path.join(root, n, "config.json"))}


def resolve_checkpoint(spec: str | os.PathLike) -> str:
    """What `--checkpoint` / `drnwm.load` name: "oracle", "copy-last", a folder on disk, or the name
    of a shipped checkpoint (its folder inside the package); ConfigError naming the shipped names
    (and the closest one) for anything else."""
    spec = str(spec)
    if spec in SPECIAL or os.path.exists(spec):
        return spec
    shipped = shipped_checkpoints()
    if spec in shipped:
        return shipped[spec]
    close = difflib.get_close_matches(spec, [*shipped, *SPECIAL], n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise ConfigError(f"--checkpoint {spec!r}: no such folder, and no shipped checkpoint of that name{hint}; shipped: "
                      f"{', '.join(shipped) or 'none'}; or {' / '.join(SPECIAL)}")


def load(spec: str | os.PathLike, data: str | os.PathLike | None = None, *, sampler: str = DEFAULT_SAMPLER,
         steps: int = DEFAULT_STEPS, device: str = DEFAULT_DEVICE, **kwargs) -> WorldModel:
    """`drnwm.load`: a world model for notebooks. `spec` = a checkpoint folder, the name of a shipped
    checkpoint (e.g. "synthetic-base-cdit"), "oracle" or "copy-last"; `data` = a dataset folder
    (GNM layout) to check the model against (image size, camera, spacing) and, for the oracle, the
    synthetic world to render. kwargs: those of `load_world_model` (vae_path, fast, compile,
    spacing_override, use_future, use_mask, use_chunk_attn, max_batch).

    The result has `predict(context, action, offset)` and `rollout(context, actions, mode)`
    (`drnwm.rollout.interactive.InteractiveMixin`), taking frames as uint8 arrays / PIL images / [-1, 1] tensors
    and returning uint8 frames; `spacing` is the waypoint spacing its NWM actions use."""
    spec = resolve_checkpoint(spec)
    dataset = None
    if data is not None:
        dataset = GNMDataset(data)
    wm = load_world_model(spec, dataset, sampler=sampler, steps=steps, device=device, **kwargs)
    if not hasattr(wm, "spacing"):  # oracle / copy-last: the dataset's spacing converts NWM actions
        wm.spacing = float(dataset.config.metric_waypoint_spacing) if dataset is not None else 0.25
    return wm


def dataset_frames(data: str | os.PathLike, traj: str, indices):
    """Frames and world poses of one trajectory: (uint8 (N, H, W, 3), float64 (N, 3) numpy)."""
    ds = GNMDataset(data)
    idx = list(indices)
    return to_uint8(ds.frames(traj, idx)), ds.poses(traj)[idx].numpy()
