"""What a training loop saves to resume bit-exactly, and how it is written and read back.

Every training loop (the world model's `train.trainer`, the autoencoder's `tokenizers.train`, its
decoder fine-tune `tokenizers.decoder_finetune`) names its parts in a `ResumeState`: modules,
optimisers, lr schedulers (their state dicts) and torch Generators (their states), each under the
key the loop saves it with, beside the step and the loop's own plain values. The saved object is a
plain dict of tensors and Python types (`torch.load(weights_only=True)` reads it), written
atomically, and never with weights holding NaN or infinity (a resume would go on from them).
`capture_rng` / `restore_rng` hold the process-global RNGs (torch, CUDA, NumPy, Python) of a loop
that draws from them.
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from drnwm.errors import CheckpointError, TrainingError
from drnwm.utils.io import atomic_torch_save
from drnwm.utils.torch_load import load_weights_only


def capture_rng() -> dict:
    """This process's RNG states as tensors / plain types (weights_only-loadable)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached": float(cached)},
        "python": {"version": int(version), "internal": torch.tensor(internal, dtype=torch.int64),
                   "gauss": gauss},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def restore_rng(state: dict) -> None:
    """Restore capture_rng's states; a malformed state is a CheckpointError (nothing half-restored
    matters: training stops)."""
    try:
        torch.set_rng_state(state["torch"])
        n = state["numpy"]
        np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
        p = state["python"]
        random.setstate((p["version"], tuple(int(v) for v in p["internal"].tolist()), p["gauss"]))
        if "cuda" in state and torch.cuda.is_available():
            torch.cuda.set_rng_state(state["cuda"])
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, RuntimeError) as e:
        raise CheckpointError(f"the checkpoint's random-number states are malformed ({type(e).__name__}: {e})") from None


def nonfinite_tensors(state_dict: dict) -> list[str]:
    """Names of the floating-point tensors of `state_dict` holding a NaN or an infinity."""
    return [k for k, v in state_dict.items()
            if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v).all())]


def read_state(path: str | Path, what: str = "training state") -> dict | None:
    """The state saved at `path`, None when there is no file there; an unreadable file (or one
    holding anything but a dict) is a CheckpointError."""
    path = Path(path)
    if not path.is_file():
        return None
    state = load_weights_only(path, CheckpointError, what)
    if not isinstance(state, dict):
        raise CheckpointError(f"{path} is not a {what} (a {type(state).__name__}, not a dict)")
    return state


class ResumeState:
    """A training loop's resumable parts, each under the key it is saved with.

    modules, optimizers, schedulers: saved as their state dicts; generators (torch.Generator): as
    their states. Everything else a loop needs back (its config, loss history, RNGs of other
    processes) goes in `extra` as plain values.
    """

    def __init__(self, *, modules: dict, optimizers: dict | None = None, schedulers: dict | None = None,
                 generators: dict | None = None):
        self.modules, self.optimizers = dict(modules), dict(optimizers or {})
        self.schedulers, self.generators = dict(schedulers or {}), dict(generators or {})
        keys = [*self.modules, *self.optimizers, *self.schedulers, *self.generators]
        if len(set(keys)) != len(keys) or "step" in keys:
            raise ValueError(f"the parts of a resume state need distinct keys other than 'step', got {keys}")

    def state_dict(self, step: int, **extra) -> dict:
        """{key: each part's state, "step": step, **extra}."""
        clash = sorted(set(extra) & {*self.modules, *self.optimizers, *self.schedulers, *self.generators, "step"})
        if clash:
            raise ValueError(f"extra values {clash} would replace parts of the resume state")
        return {**{k: m.state_dict() for k, m in self.modules.items()},
                **{k: o.state_dict() for k, o in self.optimizers.items()},
                **{k: s.state_dict() for k, s in self.schedulers.items()},
                **{k: g.get_state() for k, g in self.generators.items()},
                "step": int(step), **extra}

    def refuse_nonfinite(self, step: int, where: str | Path, hint: str = "") -> None:
        """A TrainingError when any module's weights hold NaN or infinity, so that no state with them
        is written to `where` (the last one there, if any, is kept)."""
        bad = [f"{key}.{name}" if len(self.modules) > 1 else name
               for key, m in self.modules.items() for name in nonfinite_tensors(m.state_dict())]
        if bad:
            raise TrainingError(f"step {step}: non-finite weights ({', '.join(bad[:5])}); no state was written to "
                                f"{where} (the last one, if any, is kept){hint}")

    def save(self, path: str | Path, step: int, hint: str = "", **extra) -> None:
        """Write state_dict(step, **extra) to `path` atomically; never with non-finite weights."""
        self.refuse_nonfinite(step, path, hint)
        atomic_torch_save(path, self.state_dict(step, **extra))

    def load_state_dict(self, state: dict, source: str | Path) -> int:
        """Restore every part from `state` (as `state_dict` wrote it) and return its step. A part
        missing from `state`, or one that does not fit (another architecture, other parameter
        groups), is a CheckpointError naming it and `source`."""
        missing = [k for k in [*self.modules, *self.optimizers, *self.schedulers, *self.generators, "step"]
                   if k not in state]
        if missing:
            raise CheckpointError(f"{source} is not a complete training state: {', '.join(map(repr, missing))} missing")
        for key, module in self.modules.items():
            try:
                module.load_state_dict(state[key])
            except (RuntimeError, TypeError, AttributeError) as e:
                raise CheckpointError(f"{source}: its {key!r} does not match the configured model: {e}") from None
        for key, part in [*self.optimizers.items(), *self.schedulers.items()]:
            try:
                part.load_state_dict(state[key])
            except (ValueError, KeyError, TypeError, IndexError, AttributeError) as e:
                raise CheckpointError(f"{source}: its {key!r} state does not fit the configured model's parameter "
                                      f"groups ({type(e).__name__}: {e})") from None
        for key, gen in self.generators.items():
            try:
                gen.set_state(state[key])
            except (RuntimeError, TypeError) as e:
                raise CheckpointError(f"{source}: its {key!r} random-number state is malformed ({e})") from None
        return int(state["step"])
