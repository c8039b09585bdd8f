"""The learning-rate schedule of every training loop: warm-up, constant, decay.

The world model's trainer (`optim.warmup_steps`, `optim.decay_steps`, `optim.min_lr_ratio`: a
linear decay, WSD) and the tokenizer loops (a cosine decay over the whole run to 10 %) both read
their lr multiplier here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

DECAY_SHAPES = ("linear", "cosine")


@dataclass(frozen=True)
class LRSchedule:
    """The lr multiplier of optimiser step `step` (0-based) of a `total_steps` run.

    Linear warm-up over `warmup_steps` (step s at (s + 1) / warmup_steps), then constant; with
    `decay_steps` > 0 the last `decay_steps` of `total_steps` decay towards `min_ratio`:
    - "linear": each decay step at the end of its share, so the last step runs at `min_ratio`. A
      constant-lr run resumed with a decay set keeps every step before the decay unchanged.
    - "cosine": half a cosine, each decay step at the start of its share (the first at the full lr,
      the last just above `min_ratio`).
    """

    total_steps: int
    warmup_steps: int = 0
    decay_steps: int = 0
    min_ratio: float = 0.0
    decay: str = "linear"

    def __post_init__(self):
        if self.decay not in DECAY_SHAPES:
            raise ValueError(f"decay must be one of {list(DECAY_SHAPES)}, got {self.decay!r}")
        if self.warmup_steps < 0 or not 0 <= self.decay_steps <= self.total_steps:
            raise ValueError(f"need warmup_steps >= 0 and 0 <= decay_steps <= total_steps, got {self.warmup_steps}, "
                             f"{self.decay_steps} and {self.total_steps}")
        if not 0.0 <= self.min_ratio <= 1.0:
            raise ValueError(f"min_ratio must be in [0, 1], got {self.min_ratio}")

    def factor(self, step: int) -> float:
        f = min(1.0, (step + 1) / self.warmup_steps) if self.warmup_steps else 1.0
        start = self.total_steps - self.decay_steps
        if self.decay_steps and step >= start:
            if self.decay == "linear":
                frac = min(1.0, (step - start + 1) / self.decay_steps)
                f *= 1.0 - (1.0 - self.min_ratio) * frac
            else:
                f *= self.min_ratio + (1.0 - self.min_ratio) * 0.5 * (
                    1 + math.cos(math.pi * (step - start) / self.decay_steps))
        return f

    def set_lr(self, optimizer, base_lr: float, step: int) -> None:
        """Give every parameter group of `optimizer` the lr of `step`: base_lr x factor(step)."""
        lr = base_lr * self.factor(step)
        for group in optimizer.param_groups:
            group["lr"] = lr


def cosine_to_tenth(total_steps: int) -> LRSchedule:
    """The tokenizer loops' schedule: no warm-up, a cosine decay over the whole run to 10 % of the
    lr, so the last steps refine instead of undoing the reconstruction."""
    return LRSchedule(total_steps, decay_steps=total_steps, min_ratio=0.1, decay="cosine")
