"""The state behind `drnwm serve`: the world models of the page (`ServeModels`, shared by every
user) and one user's drive (`Session`), with no web code, so every piece runs in a plain test.

A drive starts from N context frames (a start case of the synthetic world, or uploaded frames),
then each button press adds `FRAMES_PER_MOVE` frames of commanded motion (one second of the
world's 4 fps data). Each pane extends its rollout to the new horizon through the notebook API,
`drnwm.rollout.interactive.rollout_actions` (the code every command runs):

- oracle: the true view rendered at each commanded pose (mode "ar"; it ignores its conditioning).
- NWM: `rollout_actions(mode="ar", step=s)` over all actions so far, s = 4 (1 fps: one new frame
  per press) or s = 1 (4 fps: four). Its frames are those of one rollout of the whole drive.
- DR-NWM (the interactive anchor schedule): the drive is cut into segments of L frames, L = the
  largest multiple of FRAMES_PER_MOVE within the jumps the model was trained on (its recipe's
  `max_jump`; `goal_range` for a CDiT). Segment j (frames jL+1 .. (j+1)L) is
  `rollout_actions(mode="anchor", interval=I, seed=seed + j)` from the N latest frames of the
  drive at frame jL (the observations for j = 0, else the pane's own frames ending at its last
  anchor): anchors every I frames, each one jump of at most L frames from that segment's start,
  the chunks between them filled with the past context and the future anchor (the paper's rolling
  chunks). I = the AC-DiT's trained chunk K + 1 (its anchor sat K + 1 frames ahead in training).
  So the model is never asked for a longer jump than it was trained on, and the first L frames are
  exactly the API's one-shot anchor rollout of those actions.

Pressing on re-runs each pane's rollout over the longer action list; `MemoWorldModel` answers the
requests that were generated before from memory, so a press costs only its new frames. Every
world model is loaded with max_batch = 1 (one request per model call): CPU kernels round the last
bit differently at other batch sizes, and a frame must not depend on how presses grouped the work.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from drnwm.errors import ConfigError, DataError, DrnwmError
from drnwm.geometry.se2 import se2_compose
from drnwm.masks import MaskConfig
from drnwm.masks.chunk import chunk_masks, matcher_for
from drnwm.models.checkpoint import config_value
from drnwm.rollout.api import GenerationRequest, WorldModel
from drnwm.rollout.interactive import rollout_actions
from drnwm.rollout.rollout import build_schedule

# The demo pair (drnwm.demo owns it): the base CDiT rolled out autoregressively (NWM) and the
# AC-DiT fine-tuned from the same start at equal compute, rolled out with anchors (DR-NWM).
from drnwm.demo import BASELINE as DEFAULT_BASELINE
from drnwm.demo import OURS as DEFAULT_CHECKPOINT

PANES = ("oracle", "nwm", "drnwm")
PANE_NAMES = {"oracle": "Oracle", "nwm": "NWM", "drnwm": "DR-NWM"}
PANE_TITLES = {"oracle": "Oracle: true view", "nwm": "NWM: autoregressive", "drnwm": "DR-NWM: anchor-guided"}
FRAMES_PER_MOVE = 4  # one press = one second of motion at the synthetic world's 4 fps
NWM_STEPS = {"1 fps": 4, "4 fps": 1}  # NWM's AR step in frames: its 1 fps and 4 fps protocols
TURN_RATE = 0.15  # rad per frame (0.6 rad/s): within the yaw rates of the "arcs" training drives
# per-frame motion of each button, in the robot's current frame: (metres forward as a multiple of
# the waypoint spacing, yaw in rad); stop = stand still for the second
MOVES = {"forward": (1.0, 0.0), "left": (1.0, TURN_RATE), "right": (1.0, -TURN_RATE), "stop": (0.0, 0.0)}
START_CASES = 4
HELD_OUT_SEED = 1000  # trajectory seed of the start cases: new drives in the models' training world


def move_actions(kind: str, spacing: float) -> np.ndarray:
    """(FRAMES_PER_MOVE, 3) metric per-frame motion (dx m, dy m, dyaw rad) of one button press."""
    if kind not in MOVES:
        raise ConfigError(f"unknown move {kind!r}: use one of {', '.join(MOVES)}")
    speed, yaw = MOVES[kind]
    return np.tile(np.array([speed * spacing, 0.0, yaw]), (FRAMES_PER_MOVE, 1))


class MemoWorldModel(WorldModel):
    """A world model that remembers what it generated, keyed by everything a request is generated
    from (conditioning pixels, poses, offsets, future anchor, noise seed), so a rollout re-run over
    a longer action list generates its new frames only. Other attributes are the wrapped model's."""

    def __init__(self, inner: WorldModel):
        self.inner = inner
        self._frames: dict[str, torch.Tensor] = {}
        self.generated = 0  # requests actually sent to the wrapped model

    def __getattr__(self, name):  # tokenizer, model, spacing, num_context, camera, ...
        inner = self.__dict__.get("inner")
        if inner is None:
            raise AttributeError(name)
        return getattr(inner, name)

    image_size = property(lambda self: self.inner.image_size)
    supports_future = property(lambda self: self.inner.supports_future)
    max_batch = property(lambda self: self.inner.max_batch)
    notes = property(lambda self: self.inner.notes)

    def check_schedule(self, schedule) -> None:
        self.inner.check_schedule(schedule)

    @staticmethod
    def request_key(r: GenerationRequest) -> str:
        h = hashlib.sha1()
        for t in (r.context, r.rel_poses, r.rel_t, r.future, r.rel_poses_inv, r.rel_t_future, r.context_poses,
                  r.target_poses, r.future_pose):
            h.update(b"-" if t is None else repr((t.dtype, tuple(t.shape))).encode() + t.contiguous().numpy().tobytes())
        h.update(repr(r.seed).encode())
        return h.hexdigest()

    def generate(self, requests: Sequence[GenerationRequest], generator=None) -> list[torch.Tensor]:
        keys = [self.request_key(r) for r in requests]
        todo = [i for i, k in enumerate(keys) if k not in self._frames]
        if todo:
            for i, out in zip(todo, self.inner.generate([requests[i] for i in todo], generator=generator)):
                self._frames[keys[i]] = out
            self.generated += len(todo)
        return [self._frames[k] for k in keys]


@dataclass
class Pane:
    """One column of the page: its world model, or why it has none (shown on the page instead)."""

    name: str
    label: str
    world_model: WorldModel | None = None
    error: str | None = None


def trained_jump(config: dict) -> tuple[int, str] | None:
    """(longest jump in frames a checkpoint was trained to predict, where it is recorded), or None:
    an AC-DiT's anchor samples jumped 1..recipe.max_jump frames, a CDiT's goals 1..recipe.goal_range."""
    recipe = config_value(config, "training.config.recipe") or {}
    if not isinstance(recipe, dict):
        return None
    key = "max_jump" if recipe.get("name") == "acdit" else "goal_range"
    value = recipe.get(key)
    return (int(value), f"config.json training.config.recipe.{key}") if type(value) is int and value >= 1 else None


@dataclass
class ServeModels:
    """The three panes' world models and the start cases, shared by every user of the page.

    data: a synthetic-world dataset folder (its trajectories' first N frames are the start cases);
    steps, seed: DDIM steps and the rollout seed; interval / segment: the DR-NWM schedule's anchor
    spacing I and segment length L (module docstring), with `schedule_note` saying where they come from.
    """

    data: Path
    panes: dict[str, Pane]
    cases: list[str]
    num_context: int
    image_size: tuple[int, int]
    spacing: float
    camera: object
    steps: int
    seed: int
    interval: int = FRAMES_PER_MOVE
    segment: int = FRAMES_PER_MOVE
    schedule_note: str = ""
    mask_config: MaskConfig | None = None

    @classmethod
    def load(cls, checkpoint: str = DEFAULT_CHECKPOINT, baseline: str = DEFAULT_BASELINE, *, data=None,
             steps: int = 8, seed: int = 0, cases: int = START_CASES) -> "ServeModels":
        """Load the panes' world models on the synthetic world. `checkpoint` drives the DR-NWM pane,
        `baseline` the NWM pane (shipped names or folders). Without `data`, a held-out split of the
        world `checkpoint` was trained on is rendered into a temporary folder. A checkpoint that does
        not fit the world (image size, camera, spacing) leaves its pane with the error as its text."""
        import drnwm
        from drnwm.rollout.factory import shipped_checkpoints

        if data is None:
            data = make_start_world(_checkpoint_dir(checkpoint, shipped_checkpoints()), cases)
        data = Path(data)
        oracle = drnwm.load("oracle", data=data)
        panes = {"oracle": Pane("oracle", "oracle (the synthetic world rendered at the commanded pose)", oracle)}
        for name, spec in (("nwm", baseline), ("drnwm", checkpoint)):
            pane = Pane(name, str(spec))
            try:
                pane.world_model = drnwm.load(spec, data=data, steps=steps, max_batch=1)
            except (DrnwmError, OSError) as e:
                pane.error = f"{spec} cannot run on this world: {e}"
            panes[name] = pane
        from drnwm.data.gnm import GNMDataset

        ds = GNMDataset(data)
        n = ds.config.context_size
        for pane in panes.values():  # a checkpoint's network takes exactly its trained context size
            own = getattr(pane.world_model, "num_context", None)
            if pane.name != "oracle" and own is not None:
                n = int(own)
        trajs = [t for t in ds.trajectories() if ds.num_frames(t) >= n]
        if not trajs:
            raise DataError(f"{data}: no trajectory has the {n} frames a start case needs")
        models = cls(data=data, panes=panes, cases=trajs[:cases], num_context=n,
                     image_size=(ds.image_size, ds.image_size), spacing=float(ds.config.metric_waypoint_spacing),
                     camera=oracle.camera, steps=steps, seed=seed)
        models._plan_anchor_schedule()
        return models

    def _plan_anchor_schedule(self) -> None:
        """The DR-NWM pane's interval I and segment L (module docstring); a model they cannot be
        built for gets the reason as its pane error."""
        pane = self.panes["drnwm"]
        wm = pane.world_model
        if wm is None:
            return
        chunk = getattr(wm, "trained_chunk", None)
        if chunk is not None and getattr(wm, "supports_future", False):
            self.interval, where = chunk[0] + 1, f"chunks of K = {chunk[0]} frames ({chunk[1]}) + the anchor"
        else:
            self.interval, where = FRAMES_PER_MOVE, "one press (the model uses no future anchor)"
        config = _read_config(getattr(wm, "source", None))  # a checkpoint folder's config.json
        jump = trained_jump(config) if config else None
        if jump is None:
            jump = (self.interval, "not recorded: each anchor jumps one interval")
        self.segment = jump[0] // FRAMES_PER_MOVE * FRAMES_PER_MOVE
        if FRAMES_PER_MOVE % self.interval or self.segment < FRAMES_PER_MOVE:
            pane.error = (f"{pane.label}: its anchor interval is {self.interval} frames ({where}) and its longest "
                          f"trained jump {jump[0]} frames ({jump[1]}); the page moves {FRAMES_PER_MOVE} frames per "
                          f"press, so it needs an interval dividing {FRAMES_PER_MOVE} and jumps of at least "
                          f"{FRAMES_PER_MOVE} frames")
            pane.world_model = None
            return
        self.schedule_note = (f"anchors every {self.interval} frames ({where}), each at most {self.segment} frames "
                              f"from its segment's start (longest trained jump {jump[0]}: {jump[1]}); a new segment "
                              f"starts from the latest {self.num_context} frames every {self.segment} frames")
        base = getattr(wm, "mask_config", None) or MaskConfig()
        model_cfg = getattr(getattr(wm, "model", None), "cfg", None)
        grid = model_cfg.input_size // model_cfg.patch_size if model_cfg is not None else 8
        self.mask_config = dataclasses.replace(base, image_size=self.image_size, grid=(grid, grid))

    def start_case(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(uint8 (N, H, W, 3) frames, (N, 3) world poses) of start case `index`."""
        import drnwm

        if not 0 <= index < len(self.cases):
            raise ConfigError(f"start case {index} does not exist: choose 0..{len(self.cases) - 1}")
        return drnwm.frames(self.data, self.cases[index], list(range(self.num_context)))


def _read_config(source) -> dict | None:
    try:
        return json.loads((Path(source) / "config.json").read_text())
    except (TypeError, OSError, ValueError):
        return None


def _checkpoint_dir(spec: str, shipped: dict[str, str]) -> Path | None:
    if Path(spec).is_dir():
        return Path(spec)
    return Path(shipped[spec]) if spec in shipped else None


def make_start_world(checkpoint_dir: Path | None, cases: int = START_CASES, out=None) -> Path:
    """Render `cases` short held-out drives of the world a checkpoint was trained on (its config's
    world seed, motion profile and image size; the defaults without one) into `out` (default: a new
    temporary folder). Their first frames are the page's start cases; the oracle renders the rest."""
    from drnwm.synthetic import generate_dataset

    config = _read_config(checkpoint_dir) or {}
    size = config_value(config, "image_size", 64)
    size = int(size[0] if isinstance(size, (list, tuple)) else size)
    world_seed = int(config_value(config, "world.world_seed", 0))
    profile = config_value(config, "world.motion_profile", "arcs")
    out = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="drnwm-serve-")) / "world"
    context = int(config_value(config, "dataset.context_size", 4))
    generate_dataset(out, trajectories=cases, frames=context, size=size, seed=world_seed + HELD_OUT_SEED,
                     world_seed=world_seed, profile=profile, test_fraction=0.0, progress=False)
    return out


@dataclass
class Session:
    """One user's drive: the start frames, the commanded motion so far and every pane's frames.

    context: uint8 (N, H, W, 3), oldest first; context_poses: (N, 3) world poses, or None for
    uploaded frames (no place in the synthetic world: no oracle, the last frame at the origin);
    actions: (T, 3) metric per-frame motion; frames[pane]: {frame index: uint8 (H, W, 3)}, index 0
    = the last context frame; seconds[pane]: wall seconds of each press; nwm_step: 4 or 1.
    """

    models: ServeModels
    context: np.ndarray
    context_poses: np.ndarray | None
    nwm_step: int = 1
    source: str = ""
    actions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    frames: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)
    memo: dict = field(default_factory=dict)
    errors: dict = field(default_factory=dict)
    token: int = 27  # the mask overlay's goal token: row 3, column 3 of the 8 x 8 grid (a click picks another)

    def __post_init__(self):
        for name in PANES:
            self.frames[name] = {0: self.context[-1]}
            self.seconds[name] = []
            pane = self.models.panes[name]
            self.errors[name] = pane.error
            if name == "oracle" and self.context_poses is None:
                self.errors[name] = "no true view: uploaded frames have no pose in the synthetic world"
            if pane.world_model is not None:
                self.memo[name] = MemoWorldModel(pane.world_model)

    @property
    def horizon(self) -> int:
        return int(len(self.actions))

    @property
    def moves(self) -> int:
        return self.horizon // FRAMES_PER_MOVE

    def active(self, pane: str) -> bool:
        return self.errors[pane] is None

    def push(self, kind: str) -> None:
        """Command one more press of motion (the panes catch up in `advance`)."""
        self.actions = np.concatenate([self.actions, move_actions(kind, self.models.spacing)])

    def poses(self) -> np.ndarray:
        """(N + T, 3) world poses of frames -N+1..T (commanded after 0; uploads: frame 0 at the origin)."""
        ctx = self.context_poses if self.context_poses is not None else np.zeros((len(self.context), 3))
        out, p = [torch.as_tensor(ctx, dtype=torch.float64)], torch.as_tensor(ctx[-1], dtype=torch.float64)
        for d in torch.as_tensor(self.actions, dtype=torch.float64):
            p = se2_compose(p, d)
            out.append(p[None])
        return torch.cat(out).numpy()

    def pose_of(self, index: int) -> np.ndarray:
        return self.poses()[index + len(self.context) - 1]

    def advance(self, pane: str) -> float:
        """Extend `pane`'s rollout to the current horizon -> seconds it took (also in self.seconds)."""
        if not self.active(pane) or self.horizon == 0:
            return 0.0
        t0 = time.perf_counter()
        try:
            if pane == "drnwm":
                self._advance_anchor()
            else:
                step = self.nwm_step if pane == "nwm" else 1
                frames, indices = rollout_actions(self.memo[pane], self.context, self.actions, mode="ar", step=step,
                                                  units="metric", poses=self.context_poses, seed=self.models.seed,
                                                  return_indices=True)
                self.frames[pane].update(zip(indices, frames))
        except DrnwmError as e:  # e.g. frames that do not fit the checkpoint: the pane says why
            self.errors[pane] = str(e)
            return 0.0
        seconds = time.perf_counter() - t0
        self.seconds[pane].append(seconds)
        return seconds

    def segments(self) -> list[tuple[int, int]]:
        """DR-NWM's segments as (start frame b, frames in it) up to the current horizon."""
        L = self.models.segment
        return [(b, min(L, self.horizon - b)) for b in range(0, self.horizon, L)]

    def _advance_anchor(self) -> None:
        own = self.frames["drnwm"]
        n = len(self.context)
        poses = self.poses()
        for j, (b, length) in enumerate(self.segments()):
            if b == 0:
                ctx, ctx_poses = self.context, self.context_poses
            else:  # the pane's own latest frames at b (observations where the drive is younger than N)
                ctx = np.stack([own[i] if i >= 1 else self.context[n - 1 + i] for i in range(b - n + 1, b + 1)])
                ctx_poses = poses[b:b + n]
            frames = rollout_actions(self.memo["drnwm"], ctx, self.actions[b:b + length], mode="anchor",
                                     interval=self.models.interval, units="metric", poses=ctx_poses,
                                     seed=self.models.seed + j)
            own.update({b + 1 + i: f for i, f in enumerate(frames)})

    def latest(self, pane: str) -> np.ndarray | None:
        """The pane's frame at the current horizon (None while it has none there, e.g. an error)."""
        return self.frames[pane].get(self.horizon) if self.active(pane) else None

    # --- what the page shows besides the panes ------------------------------------------------
    def timing_text(self) -> str:
        parts = []
        for name in PANES:
            if not self.active(name):
                parts.append(f"{PANE_NAMES[name]}: off")
            elif self.seconds[name]:
                parts.append(f"{PANE_NAMES[name]} {self.seconds[name][-1]:.2f} s")
        return f"move {self.moves} done ({self.horizon} frames): " + " | ".join(parts) + " per step"

    def timeline(self, thumb: int = 32) -> np.ndarray:
        """uint8 (3 * thumb + 2 gaps, columns, 3): one row per pane, one column per frame 0..T
        (grey where a pane has no frame: NWM at 1 fps, a pane that is off)."""
        idx = list(range(0, self.horizon + 1))
        H, W = self.models.image_size
        sy, sx = max(1, H // thumb), max(1, W // thumb)
        th, tw = len(range(0, H, sy)), len(range(0, W, sx))
        gap = 2
        out = np.full((3 * th + 2 * gap, len(idx) * (tw + gap) - gap, 3), 255, np.uint8)
        for r, name in enumerate(PANES):
            for c, i in enumerate(idx):
                f = self.frames[name].get(i) if (self.active(name) or i == 0) else None
                tile = f[::sy, ::sx] if f is not None else np.full((th, tw, 3), 160, np.uint8)
                out[r * (th + gap):r * (th + gap) + th, c * (tw + gap):c * (tw + gap) + tw] = tile
        return out

    def gif_bytes(self, duration_ms: int = 250) -> bytes:
        """The drive as an animated GIF: oracle | NWM | DR-NWM side by side, frames 0..T at 4 fps
        (a pane without that frame holds its previous one: NWM at 1 fps)."""
        from PIL import Image

        H, W = self.models.image_size
        shown = {name: self.context[-1] for name in PANES}
        pages = []
        for i in range(self.horizon + 1):
            row = []
            for name in PANES:
                f = self.frames[name].get(i) if self.active(name) or i == 0 else None
                shown[name] = f if f is not None else shown[name]
                row.append(shown[name] if self.active(name) or i == 0 else np.full((H, W, 3), 160, np.uint8))
            pages.append(Image.fromarray(np.concatenate(row, axis=1)))
        buf = io.BytesIO()
        pages[0].save(buf, format="GIF", save_all=True, append_images=pages[1:], duration=duration_ms, loop=0)
        return buf.getvalue()

    def schedule_dict(self) -> dict:
        """The drive as JSON: the start, the actions, the commanded poses, and per pane the exact
        `rollout_actions` calls that made its frames with each call's schedule (frame indices of that
        call: observations <= 0, add `start_frame` for the drive's), and the seconds per press."""
        n = len(self.context)
        calls: dict[str, list] = {}
        if self.horizon:
            calls["oracle"] = [self._call("ar", 0, self.horizon, seed=self.models.seed, step=1)]
            calls["nwm"] = [self._call("ar", 0, self.horizon, seed=self.models.seed, step=self.nwm_step)]
            calls["drnwm"] = [self._call("anchor", b, length, seed=self.models.seed + j, interval=self.models.interval)
                              for j, (b, length) in enumerate(self.segments())]
        panes = {}
        for name in PANES:
            pane = self.models.panes[name]
            panes[name] = {"world_model": pane.label, "error": self.errors[name],
                           "frames": sorted(i for i in self.frames[name] if i >= 1) if self.active(name) else [],
                           "seconds_per_step": [round(s, 4) for s in self.seconds[name]],
                           "calls": calls.get(name, []) if self.active(name) else []}
        return {"start": self.source, "num_context": n, "frames_per_move": FRAMES_PER_MOVE,
                "fps": 4, "units": "metric (dx m, dy m, dyaw rad) per frame, in the robot's current frame",
                "seed": self.models.seed, "ddim_steps": self.models.steps, "nwm_step": self.nwm_step,
                "anchor_interval": self.models.interval, "segment_frames": self.models.segment,
                "anchor_schedule": self.models.schedule_note,
                "actions": np.round(self.actions, 6).tolist(), "poses": np.round(self.poses(), 6).tolist(),
                "panes": panes}

    def _call(self, mode: str, start: int, length: int, *, seed: int, step: int = 1, interval: int = 4) -> dict:
        sched = build_schedule(mode, length, len(self.context), step=step, interval=interval)
        return {"api": "drnwm.rollout.interactive.rollout_actions", "mode": mode, "start_frame": start,
                "actions": [start, start + length], "seed": seed,
                **({"step": step} if mode == "ar" else {"interval": interval}), "schedule": sched.to_dict()}

    # --- the epipolar mask overlay ------------------------------------------------------------
    def mask_triplet(self, frames: str = "drnwm"):
        """(past, goal, future uint8 frames, their indices, ChunkMasks) of DR-NWM's latest chunk:
        p = the frame before it, g = its last frame, f = its anchor, taken from the `frames` pane
        ("drnwm": what the model made, as at inference; "oracle": the true views at the same poses);
        None before the first press."""
        if not self.active("drnwm") or self.horizon < self.models.interval or self.models.mask_config is None:
            return None
        if frames not in ("drnwm", "oracle"):
            raise ConfigError(f"the mask overlay draws on 'drnwm' or 'oracle' frames, got {frames!r}")
        if not self.active(frames):
            raise ConfigError(f"no {PANE_TITLES[frames]} frames to draw the masks on: {self.errors[frames]}")
        own = self.frames[frames]
        f_idx = self.horizon // self.models.interval * self.models.interval
        p_idx = f_idx - self.models.interval
        goals = list(range(p_idx + 1, f_idx))
        if not goals:
            return None
        past = own[p_idx] if p_idx >= 1 else self.context[len(self.context) - 1 + p_idx]
        cm = chunk_masks(past, own[f_idx], self.models.camera, torch.as_tensor(self.pose_of(p_idx)),
                         torch.as_tensor(np.stack([self.pose_of(g) for g in goals])),
                         torch.as_tensor(self.pose_of(f_idx)), self.models.mask_config,
                         matcher_for(self.models.mask_config))
        return past, own[goals[-1]], own[f_idx], (p_idx, goals[-1], f_idx), cm


def mask_overlay(session: Session, token: int, scale: int = 4, frames: str = "drnwm"):
    """The three overlay images (past, goal, future), uint8 (scale*H, scale*W, 3), and a caption,
    for goal token `token` of DR-NWM's latest chunk (its last goal). On the goal: that token
    (yellow box). On the past and the future (rows = their tokens, `drnwm.masks.epipolar`): the
    tokens whose correspondence lands in that goal token (bright, green box: the ones it attends
    to through the mask), the tokens whose correspondence lands elsewhere (dark: masked off for it)
    and the tokens without a correspondence (half dimmed: full attention). None before the first press."""
    found = session.mask_triplet(frames)
    if found is None:
        return None
    past, goal, future, (ip, ig, jf), cm = found
    gh, gw = session.models.mask_config.grid
    if not 0 <= token < gh * gw:
        raise ConfigError(f"token {token} is outside the {gh} x {gw} token grid")
    k = len(cm) - 1  # the chunk's last goal

    def classes(mask):
        restricted = ~mask.all(1)  # rows with a correspondence: open to one goal token only
        into = (mask[:, token] & restricted).reshape(gh, gw).numpy()
        blocked = (restricted & ~mask[:, token]).reshape(gh, gw).numpy()
        return into, blocked

    def draw(img, into=None, blocked=None, box=None):
        big = np.kron(img, np.ones((scale, scale, 1), np.uint8)).astype(np.float32)
        H, W = big.shape[:2]
        th, tw = H // gh, W // gw
        boxes = []
        if into is not None:
            shade = np.where(into, 1.0, np.where(blocked, 0.2, 0.55))
            big *= np.kron(shade, np.ones((th, tw)))[..., None]
            boxes = [(r, c, (60, 220, 60)) for r, c in zip(*np.nonzero(into))]
        if box is not None:
            boxes.append((*divmod(box, gw), (255, 230, 0)))
        out = big.astype(np.uint8)
        for r, c, color in boxes:
            y0, x0 = r * th, c * tw
            out[y0:y0 + th, [x0, x0 + tw - 1]] = color
            out[[y0, y0 + th - 1], x0:x0 + tw] = color
        return out

    into_p, blocked_p = classes(cm.mask_past[k])
    into_f, blocked_f = classes(cm.mask_future[k])
    caption = (f"{PANE_NAMES[frames]} frames, token {token} of goal frame {ig} "
               f"(chunk {ip + 1}..{jf - 1}, past frame {ip}, anchor {jf}): r_triplet = {float(cm.reliability[k]):.2f}")
    if bool(cm.gated[k]):
        caption += f" < tau_rel {session.models.mask_config.tau_rel:g}: GATED, full attention everywhere"
    else:
        caption += (f"; past: {int(into_p.sum())} tokens land in it, {int(blocked_p.sum())} masked off; "
                    f"future: {int(into_f.sum())} land in it, {int(blocked_f.sum())} masked off")
    note = [n for n in session.models.panes["drnwm"].world_model.notes if n.startswith("epipolar masks")]
    if note:
        caption += f" ({note[0]}: the masks the builder gives this chunk)"
    return draw(past, into_p, blocked_p), draw(goal, box=token), draw(future, into_f, blocked_f), caption


def token_at(session: Session, x: float, y: float, width: int, height: int) -> int:
    """The token under pixel (x, y) of an image `width` x `height` showing a frame."""
    gh, gw = (session.models.mask_config or MaskConfig(grid=(8, 8))).grid
    c = min(gw - 1, max(0, int(math.floor(x * gw / width))))
    r = min(gh - 1, max(0, int(math.floor(y * gh / height))))
    return r * gw + c


def read_uploads(paths: Sequence, models: ServeModels) -> np.ndarray:
    """Uploaded context frames (oldest first) -> uint8 (N, H, W, 3); ConfigError naming the file for
    anything that is not an image of the world models' size, or the wrong number of frames."""
    from PIL import Image, UnidentifiedImageError

    paths = [str(getattr(p, "name", p)) for p in (paths or [])]
    n, (H, W) = models.num_context, models.image_size
    if len(paths) != n:
        raise ConfigError(f"upload {n} context frames (the world models take {n}, oldest first); got {len(paths)}")
    frames = []
    for p in paths:
        name = Path(p).name
        try:
            with Image.open(p) as im:
                im.load()
                rgb = im.convert("RGB")
        except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError):
            raise ConfigError(f"{name} is not an image (PNG, JPEG, ...): upload {n} frames of {W} x {H} px") from None
        if rgb.size != (W, H):
            raise ConfigError(f"{name} is {rgb.size[0]} x {rgb.size[1]} px, but the world models take {W} x {H} px "
                              "frames (they were trained at that size)")
        frames.append(np.asarray(rgb, dtype=np.uint8))
    return np.stack(frames)


def time_presses(models: ServeModels, presses: int, case: int = 0, nwm_fps: str = "4 fps") -> list[str]:
    """Drive `presses` forward presses from start case `case` without a page -> report lines: the
    seconds of each press per pane, then the mean over the presses after the first."""
    frames, poses = models.start_case(case)
    session = Session(models, frames, poses, nwm_step=NWM_STEPS[nwm_fps], source=f"start case {case}")
    lines = [f"DDIM {models.steps} steps, NWM at {nwm_fps}, torch threads {torch.get_num_threads()}"]
    for _ in range(presses):
        session.push("forward")
        for name in PANES:
            session.advance(name)
        lines.append(session.timing_text())
    for name in PANES:
        s = session.seconds[name][1:] or session.seconds[name]
        if s:
            lines.append(f"{PANE_TITLES[name]}: {np.mean(s):.2f} s per step (mean of {len(s)})")
        elif session.errors[name]:
            lines.append(f"{PANE_TITLES[name]}: off ({session.errors[name]})")
    return lines
