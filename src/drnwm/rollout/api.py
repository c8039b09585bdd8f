"""The world-model interface shared by trained models and the synthetic world's oracle, and the
rollout data types.

A world model is called once per *model call* with a batch of `GenerationRequest`s. A request is
one group of K >= 1 target frames that share their conditioning (K = 1 for an autoregressive step
or an anchor; K = chunk length for an AC-DiT chunk). Every request carries both
- the relative quantities a trained model uses: the conditioning frames, the pose of each target
  in the frame of the last conditioning frame (metres / radians, SE(2), composed with
  `drnwm.geometry.se2`), the offsets in frames, and optionally a future anchor with the targets'
  poses in the anchor's frame; and
- the absolute world poses the oracle needs (and that mask building at inference uses).
Actions are kept metric here; the model-backed world model converts them to NWM's normalised
action with the dataset's waypoint spacing (`drnwm.data.actions.nwm_action`).

Frame indices follow docs/conventions.md: observations are <= 0 (0 = current frame), predicted
frames 1..horizon.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Sequence

import torch

from drnwm.errors import ConfigError

#: Largest float32: a model's inputs are float32, so a finite float64 motion beyond it reaches the
#: model as inf (and comes out as black frames).
FLOAT32_MAX = float(torch.finfo(torch.float32).max)


def _finite(t: torch.Tensor | None) -> bool:
    return t is None or bool(torch.isfinite(t).all())


@dataclass
class GenerationRequest:
    """K target frames that share one conditioning.

    context:        (N, 3, H, W) conditioning frames, oldest first, images in [-1, 1].
    rel_poses:      (K, 3) pose of each target in the frame of context[-1] (x fwd, y left, yaw).
    rel_t:          (K,) long, target offset in frames from context[-1] (NWM divides by 128).
    future:         (3, H, W) future anchor image or None (no future conditioning).
    rel_poses_inv:  (K, 3) pose of each target in the frame of the future anchor, or None.
    rel_t_future:   (K,) long, target offset minus the anchor's offset (<= 0), or None.
    context_poses:  (N, 3) world poses of the context frames, or None.
    target_poses:   (K, 3) world poses of the targets (required by the oracle), or None.
    future_pose:    (3,) world pose of the future anchor, or None.
    seed:           noise seed for this request (a model draws its noise from it, so results do
                    not depend on how requests are batched); None = use the call's generator.
    meta:           ids (case, target indices, the future anchor's frame index) for logging and
                    for the masks' per-anchor gating counts.
    """

    context: torch.Tensor
    rel_poses: torch.Tensor
    rel_t: torch.Tensor
    future: torch.Tensor | None = None
    rel_poses_inv: torch.Tensor | None = None
    rel_t_future: torch.Tensor | None = None
    context_poses: torch.Tensor | None = None
    target_poses: torch.Tensor | None = None
    future_pose: torch.Tensor | None = None
    seed: int | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def num_targets(self) -> int:
        return int(self.rel_poses.shape[0])

    def validate(self) -> None:
        if self.context.ndim != 4 or self.context.shape[1] != 3:
            raise ConfigError(f"request context must be (N, 3, H, W), got {tuple(self.context.shape)}")
        k = self.num_targets
        if self.rel_poses.shape != (k, 3) or self.rel_t.shape != (k,):
            raise ConfigError("request rel_poses must be (K, 3) and rel_t (K,)")
        if self.future is not None and (self.rel_poses_inv is None or self.rel_t_future is None):
            raise ConfigError("a request with a future anchor needs rel_poses_inv and rel_t_future")
        # NaN / inf conditioning gives NaN frames, which end up as black uint8 frames
        for name in ("context", "future", "rel_poses", "rel_poses_inv"):
            if not _finite(getattr(self, name)):
                raise ConfigError(f"request for frame(s) {self.meta.get('targets', '?')} of case "
                                  f"{self.meta.get('case', '?')}: its {name} holds NaN/inf values")


class WorldModel(ABC):
    """Anything that turns conditioning + commanded motion into predicted frames.

    Implementations: `drnwm.rollout.oracle.OracleWorldModel` (renders the true frame at the
    target's world pose) and `drnwm.rollout.model.ModelWorldModel` (CDiT / AC-DiT + tokenizer +
    sampler).
    """

    #: (H, W) of the frames it consumes and produces.
    image_size: tuple[int, int]
    #: True when it uses a future anchor (AC-DiT); False = chunk frames are generated one-shot
    #: from the past context only (CDiT, oracle ignores conditioning anyway).
    supports_future: bool = False
    #: Most requests (counting each target) it should receive in one call; the rollout splits
    #: larger calls. None = no limit.
    max_batch: int | None = None
    #: Notes about what it could not do (e.g. "no epipolar masks: no camera"), for reports.
    notes: list[str]

    @abstractmethod
    def generate(self, requests: Sequence[GenerationRequest],
                 generator: torch.Generator | None = None) -> list[torch.Tensor]:
        """One batched model call. Returns, per request, (K, 3, H, W) images in [-1, 1]."""

    def check_schedule(self, schedule) -> None:
        """ConfigError when `schedule` asks for what this world model was not trained to do (called
        by the executor before the first model call). Default: anything goes."""


@dataclass
class RolloutCase:
    """One rollout: N observed frames and the commanded motion after them.

    context:      (N, 3, H, W) observed frames at indices -N+1..0, images in [-1, 1].
    context_poses:(N, 3) world poses of the observations.
    future_poses: (horizon, 3) commanded world poses of frames 1..horizon (the motion to follow;
                  in evaluation this is the recorded trajectory).
    gt_frames:    (horizon, 3, H, W) true frames 1..horizon, or None.
    traj, time:   ids (trajectory name, index of frame 0 in it); case_id: position in the index.
    """

    context: torch.Tensor
    context_poses: torch.Tensor
    future_poses: torch.Tensor
    gt_frames: torch.Tensor | None = None
    traj: str = ""
    time: int = 0
    case_id: int = 0

    @property
    def horizon(self) -> int:
        return int(self.future_poses.shape[0])

    @property
    def num_context(self) -> int:
        return int(self.context.shape[0])

    def nonfinite_motion(self, spacing: float) -> list[int]:
        """Frames 1..horizon whose commanded motion, from the previous frame or from frame 0, is not
        finite as a model's float32 action (NWM's normalised action at waypoint `spacing`). Empty =
        every action this case can produce is usable."""
        from drnwm.data.actions import nwm_action
        from drnwm.geometry.se2 import relative_pose

        poses = torch.cat([self.context_poses[-1:], self.future_poses]).double()
        ok = torch.ones(len(poses) - 1, dtype=torch.bool)
        for ref in (poses[:-1], poses[:1].expand(len(poses) - 1, 3)):
            a = nwm_action(relative_pose(ref, poses[1:]), float(spacing))
            ok &= (torch.isfinite(a) & (a.abs() <= FLOAT32_MAX)).all(-1)
        return [i + 1 for i in torch.nonzero(~ok).flatten().tolist()]

    def pose_at(self, index: int) -> torch.Tensor:
        """World pose (3,) of frame `index` (observation if <= 0, commanded if >= 1)."""
        if index <= 0:
            return self.context_poses[self.num_context - 1 + index]
        return self.future_poses[index - 1]


@dataclass
class RolloutResult:
    """frames[i] is the predicted frame at indices[i] (1..horizon; every index with step 1, every
    s-th with an AR step s).

    frames: (T, 3, H, W) in [-1, 1]; indices: list of T ints; schedule: the executed
    `drnwm.rollout.schedule.Schedule`; poses: (T, 3) commanded world poses of those frames;
    wall_s: seconds spent in world-model calls; case: the case it came from.
    """

    frames: torch.Tensor
    indices: list[int]
    schedule: Any
    poses: torch.Tensor | None = None
    wall_s: float = 0.0
    case: RolloutCase | None = None

    def frame(self, index: int) -> torch.Tensor:
        return self.frames[self.indices.index(index)]
