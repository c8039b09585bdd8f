"""Rollout schedules: the ordered list of model calls, built before anything is generated.

A `Schedule` is plain data: each `ModelCall` holds `RequestSpec`s, each naming its target frame
indices, the frame indices it is conditioned on (past context, oldest first) and the index of
its future anchor (or None). Observations are indices <= 0, predictions 1..horizon. A call only
uses frames produced by earlier calls (checked by `Schedule.validate`), so calls run in order
and everything inside one call can be batched.

    ar (step 1, N = 4):     call s: [s-4 .. s-1] -> s            (horizon calls)
    anchor (I = 4, N = 4):  call 0: [-3..0] -> 4, 8, 12, ...     (all anchors, one call)
      rolling:              call m: [k_{m-1}-3 .. k_{m-1}] + future k_m -> k_{m-1}+1 .. k_m-1
      anchors:              call 1: chunk m uses the N latest of {obs -3..0, anchors < k_m}
                                    + future k_m, all chunks in one call

      index:  -3 -2 -1  0 | 1  2  3 [4] 5  6  7 [8] ...
      anchors (call 0):     o  o  o  o ------------> A4 ---------> A8
      chunk 1 (rolling):    o  o  o  o  c  c  c  A4
      chunk 2 (rolling):                c  c  c  A4 c  c  c  A8
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

from drnwm.errors import ConfigError
from drnwm.utils.io import atomic_write_json


@dataclass
class RequestSpec:
    targets: list[int]
    context: list[int]
    future: int | None = None


@dataclass
class ModelCall:
    kind: str  # "ar" | "anchor" | "chunk"
    requests: list[RequestSpec] = field(default_factory=list)

    @property
    def targets(self) -> list[int]:
        return [t for r in self.requests for t in r.targets]


@dataclass
class Schedule:
    mode: str  # "ar" | "anchor"
    horizon: int
    num_context: int
    calls: list[ModelCall]
    chunk_context: str | None = None
    step: int | None = None
    interval: int | None = None

    # --- queries -------------------------------------------------------------------------
    def targets(self) -> list[int]:
        return [t for c in self.calls for t in c.targets]

    def conditioning(self) -> dict[int, tuple[list[int], int | None]]:
        """target index -> (context indices, future index)."""
        return {t: (r.context, r.future) for c in self.calls for r in c.requests for t in r.targets}

    def chunks(self) -> list[RequestSpec]:
        """The requests with a future anchor (anchor mode's chunks), in call order."""
        return [r for c in self.calls for r in c.requests if r.future is not None]

    def call_of(self) -> dict[int, int]:
        return {t: i for i, c in enumerate(self.calls) for t in c.targets}

    def validate(self) -> None:
        """Every conditioning frame is an observation or was produced by an earlier call."""
        available = set(range(-self.num_context + 1, 1))
        seen: set[int] = set()
        for i, call in enumerate(self.calls):
            for r in call.requests:
                for idx in [*r.context, *([r.future] if r.future is not None else [])]:
                    if idx not in available:
                        raise ConfigError(f"schedule call {i} ({call.kind}) uses frame {idx} before it exists")
                dup = seen.intersection(r.targets)
                if dup:
                    raise ConfigError(f"schedule call {i} generates frames {sorted(dup)} twice")
                seen.update(r.targets)
            available.update(call.targets)

    def pruned(self, needed) -> "Schedule":
        """Only the requests that the frames `needed` depend on (themselves, their context and
        future anchors, transitively), in the same order. A planner that scores the last frame only
        keeps, in anchor mode, the one anchor call for it: the chunk frames would change nothing.
        Each kept request keeps its targets, so its noise seed (`request_seed`) and frames are the
        full schedule's."""
        need = set(needed)
        kept = []
        for call in reversed(self.calls):
            reqs = [r for r in call.requests if need.intersection(r.targets)]
            for r in reqs:
                need.update(r.context)
                if r.future is not None:
                    need.add(r.future)
            if reqs:
                kept.append(ModelCall(call.kind, reqs))
        out = Schedule(self.mode, self.horizon, self.num_context, kept[::-1], self.chunk_context, self.step,
                       self.interval)
        out.validate()
        return out

    # --- serialisation -------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        # Per target, for readers that want the conditioning frame by frame.
        for call in d["calls"]:
            call["conditioning"] = {
                str(t): {"context": r["context"], "future": r["future"]} for r in call["requests"] for t in r["targets"]
            }
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Schedule":
        calls = [ModelCall(c["kind"], [RequestSpec(list(r["targets"]), list(r["context"]), r.get("future"))
                                       for r in c["requests"]]) for c in d["calls"]]
        return cls(d["mode"], d["horizon"], d["num_context"], calls, d.get("chunk_context"), d.get("step"),
                   d.get("interval"))

    def save(self, path: str | Path) -> None:
        atomic_write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> "Schedule":
        return cls.from_dict(json.loads(Path(path).read_text()))


def ar_schedule(horizon: int, num_context: int = 4, step: int = 1) -> Schedule:
    """NWM's autoregressive rollout: each target conditioned on the N most recent frames.

    With step s the targets are s, 2s, ... (<= horizon); the window slides over the frames that
    exist (observations -N+1..0, then predictions), so with s = 4 (NWM's 1 fps eval) target 4 is
    conditioned on [-2, -1, 0] + ... i.e. the N latest existing frames.
    """
    if horizon < 1 or step < 1 or num_context < 1:
        raise ConfigError("horizon, step and num_context must be >= 1")
    if step > horizon:
        raise ConfigError(f"--step {step} is longer than the horizon of {horizon} frame(s): the AR rollout would "
                          "generate no frame; use a step <= the horizon")
    frames = list(range(-num_context + 1, 1))
    calls = []
    for target in range(step, horizon + 1, step):
        calls.append(ModelCall("ar", [RequestSpec([target], frames[-num_context:], None)]))
        frames.append(target)
    sched = Schedule("ar", horizon, num_context, calls, step=step)
    sched.validate()
    return sched


def anchor_steps(horizon: int, interval: int) -> list[int]:
    """k_1 < ... < k_M: every `interval` frames, plus the horizon when it is not a multiple."""
    steps = list(range(interval, horizon + 1, interval))
    if not steps or steps[-1] != horizon:
        steps.append(horizon)
    return steps


def anchor_schedule(horizon: int, num_context: int = 4, interval: int = 4,
                    chunk_context: str = "rolling") -> Schedule:
    """Anchor-guided rollout (design.md): one call with every anchor, then the chunks.

    - anchors: conditioned on the N observations only (target k_m, rel_t = k_m).
    - `rolling` chunks (the paper): chunk m = frames k_{m-1}+1 .. k_m-1, past context = the N
      frames ending at k_{m-1} (observations for m = 1, else the previous chunk's frames and its
      closing anchor), future = k_m. One call per chunk, in order.
    - `anchors` chunks: past context = the N latest frames among the observations and the anchors
      k_1..k_{m-1} (so it still ends at k_{m-1}), future = k_m. No chunk uses another chunk's
      frames, so all chunks share one call.
    """
    if chunk_context not in ("rolling", "anchors"):
        raise ConfigError(f"chunk_context must be 'rolling' or 'anchors', got {chunk_context!r}")
    if interval < 1:
        raise ConfigError("interval must be >= 1")
    ks = anchor_steps(horizon, interval)
    obs = list(range(-num_context + 1, 1))
    calls = [ModelCall("anchor", [RequestSpec([k], list(obs), None) for k in ks])]
    chunk_specs = []
    prev = 0
    for m, k in enumerate(ks):
        targets = list(range(prev + 1, k))
        if targets:
            if chunk_context == "rolling":
                context = list(range(prev - num_context + 1, prev + 1))
            else:
                context = (obs + ks[:m])[-num_context:]
            chunk_specs.append(RequestSpec(targets, context, k))
        prev = k
    if chunk_context == "rolling":
        calls += [ModelCall("chunk", [spec]) for spec in chunk_specs]
    elif chunk_specs:
        calls.append(ModelCall("chunk", chunk_specs))
    sched = Schedule("anchor", horizon, num_context, calls, chunk_context=chunk_context, interval=interval)
    sched.validate()
    return sched


def parse_horizon(text: str | int, fps: int = 4) -> int:
    """'16s' -> 64 frames, '8' or 8 -> 8 frames, '2.5s' -> 10. A horizon below one frame is a ConfigError."""
    if isinstance(text, int):
        frames = text
    else:
        t = str(text).strip().lower()
        try:
            if t.endswith("s"):
                f = float(t[:-1]) * fps
                if not math.isfinite(f) or abs(f - round(f)) > 1e-9:
                    raise ConfigError(f"horizon {text!r} is not a whole number of frames at {fps} fps")
                frames = int(round(f))
            else:
                frames = int(t)
        except ValueError as e:
            raise ConfigError(f"cannot read horizon {text!r}: use frames (64) or seconds (16s)") from e
    if frames < 1:
        raise ConfigError(f"--horizon must be at least one frame, got {text!r} ({frames} frames)")
    return frames
