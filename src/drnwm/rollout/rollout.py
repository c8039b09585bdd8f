"""Execute a `Schedule` with a `WorldModel`, for one case or many cases batched together.

`rollout_batch` merges the same schedule call across cases into one world-model call (split
into pieces of at most `world_model.max_batch` targets), so a batch of cases costs as many
sequential calls as one case. Actions are always composed with SE(2): the pose of a target in
the frame of the frame it is conditioned on (context[-1]), and in the frame of its future anchor
(fixing NWM's start-frame bug, where every step's action stayed in the start frame).
"""

from __future__ import annotations

import time
import zlib
from typing import Sequence

import torch
from tqdm.auto import tqdm

from drnwm.errors import ConfigError
from drnwm.geometry.se2 import relative_pose
from drnwm.rollout.api import GenerationRequest, RolloutCase, RolloutResult, WorldModel
from drnwm.rollout.schedule import RequestSpec, Schedule, anchor_schedule, ar_schedule


def build_schedule(mode: str, horizon: int, num_context: int = 4, *, step: int = 1, interval: int = 4,
                   chunk_context: str = "rolling") -> Schedule:
    if mode == "ar":
        return ar_schedule(horizon, num_context, step)
    if mode == "anchor":
        return anchor_schedule(horizon, num_context, interval, chunk_context)
    raise ConfigError(f"mode must be 'ar' or 'anchor', got {mode!r}")


def request_seed(seed: int, case: RolloutCase, spec: RequestSpec) -> int:
    """A noise seed that depends on the rollout seed, the case and the targets only."""
    key = f"{seed}|{case.traj}|{case.time}|{case.case_id}|{spec.targets}".encode()
    return zlib.crc32(key)


def make_request(case: RolloutCase, frames: dict[int, torch.Tensor], spec: RequestSpec,
                 seed: int | None = None) -> GenerationRequest:
    """Turn a RequestSpec into a GenerationRequest from the frames produced so far."""
    context = torch.stack([frames[i] for i in spec.context])
    context_poses = torch.stack([case.pose_at(i) for i in spec.context])
    target_poses = torch.stack([case.pose_at(t) for t in spec.targets])
    start = context_poses[-1]
    rel = relative_pose(start.expand_as(target_poses), target_poses)
    rel_t = torch.tensor([t - spec.context[-1] for t in spec.targets], dtype=torch.long)
    req = GenerationRequest(context=context, rel_poses=rel, rel_t=rel_t, context_poses=context_poses,
                            target_poses=target_poses, seed=seed,
                            meta={"case": case.case_id, "targets": list(spec.targets), "future": spec.future})
    if spec.future is not None:
        fpose = case.pose_at(spec.future)
        req.future = frames[spec.future]
        req.future_pose = fpose
        req.rel_poses_inv = relative_pose(fpose.expand_as(target_poses), target_poses)
        req.rel_t_future = torch.tensor([t - spec.future for t in spec.targets], dtype=torch.long)
    return req


def _split(requests: list, max_batch: int | None) -> list[list]:
    """Pieces of at most max_batch targets (a request is never split)."""
    if not max_batch:
        return [requests]
    pieces, cur, n = [], [], 0
    for r in requests:
        k = r.num_targets
        if cur and n + k > max_batch:
            pieces.append(cur)
            cur, n = [], 0
        cur.append(r)
        n += k
    if cur:
        pieces.append(cur)
    return pieces


def check_frame_size(world_model, frames: torch.Tensor) -> None:
    """ConfigError when frames of this size cannot go through the world model: the tokenizer's
    latent of an (H, W) frame must be the model's input (a checkpoint trained at 64 px given 8 px
    frames would fail deep inside the model with a shape error). World models without a
    tokenizer + model config (the oracle) are not checked."""
    tok = getattr(world_model, "tokenizer", None)
    cfg = getattr(getattr(world_model, "model", None), "cfg", None)
    if tok is None or cfg is None or not hasattr(tok, "latent_shape") or not hasattr(cfg, "input_size"):
        return
    h, w = int(frames.shape[-2]), int(frames.shape[-1])
    try:
        got = tuple(int(v) for v in tok.latent_shape((h, w)))
    except (NotImplementedError, ValueError, TypeError):
        return
    want = (int(cfg.in_channels), int(cfg.input_size), int(cfg.input_size))
    if got != want:
        raise ConfigError(
            f"the checkpoint's model takes {want[0]} x {want[1]} x {want[2]} latents, but the dataset's {h} x {w} "
            f"frames give {got[0]} x {got[1]} x {got[2]} through its {getattr(tok, 'name', 'tokenizer')} tokenizer: the "
            "checkpoint was trained at another image size (see its config.json dataset.image_size); use frames "
            "of that size")


def rollout_batch(world_model: WorldModel, cases: Sequence[RolloutCase], schedule: Schedule, *, seed: int = 0,
                  progress: bool = False, generator: torch.Generator | None = None) -> list[RolloutResult]:
    """Run `schedule` for every case; the same call across cases is one world-model call."""
    if not cases:
        return []
    for c in cases:
        if c.num_context < schedule.num_context:
            raise ConfigError(f"case {c.case_id} has {c.num_context} context frames, schedule needs {schedule.num_context}")
        if c.horizon < schedule.horizon:
            raise ConfigError(f"case {c.case_id} commands {c.horizon} frames, schedule needs {schedule.horizon}")
    check_frame_size(world_model, cases[0].context)
    check = getattr(world_model, "check_schedule", None)
    if check is not None:  # before any model call: a long anchor call must not run for nothing
        check(schedule)
    stores: list[dict[int, torch.Tensor]] = []
    for c in cases:
        n = c.num_context
        stores.append({i - n + 1: c.context[i] for i in range(n)})
    wall = 0.0
    bar = tqdm(schedule.calls, desc=f"rollout {schedule.mode}", disable=not progress, unit="call")
    for call in bar:
        reqs, owners = [], []
        for ci, case in enumerate(cases):
            for spec in call.requests:
                reqs.append(make_request(case, stores[ci], spec, request_seed(seed, case, spec)))
                owners.append((ci, spec))
        out_all = []
        t0 = time.perf_counter()
        for piece in _split(reqs, world_model.max_batch):
            out_all.extend(world_model.generate(piece, generator=generator))
        wall += time.perf_counter() - t0
        for (ci, spec), out in zip(owners, out_all):
            if out.shape[0] != len(spec.targets):
                raise ConfigError(f"world model returned {out.shape[0]} frames for {len(spec.targets)} targets")
            for t, img in zip(spec.targets, out):
                stores[ci][t] = img
    results = []
    targets = sorted(schedule.targets())
    for case, store in zip(cases, stores):
        frames = torch.stack([store[t] for t in targets])
        poses = torch.stack([case.pose_at(t) for t in targets])
        results.append(RolloutResult(frames=frames, indices=targets, schedule=schedule, poses=poses,
                                     wall_s=wall, case=case))
    return results


def rollout(world_model: WorldModel, case: RolloutCase, mode: str = "ar", horizon: int | None = None, *,
            step: int = 1, interval: int = 4, chunk_context: str = "rolling", seed: int = 0,
            progress: bool = False) -> RolloutResult:
    """One case: build the schedule for `mode` and run it."""
    sched = build_schedule(mode, horizon or case.horizon, case.num_context, step=step, interval=interval,
                           chunk_context=chunk_context)
    return rollout_batch(world_model, [case], sched, seed=seed, progress=progress)[0]

