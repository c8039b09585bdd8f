"""`torch.load(weights_only=True)` with torch's failure message reduced to its cause.

torch's message for a refused or corrupt file advises re-running with `weights_only=False`, which
runs whatever code the file holds: the package never passes that advice on to a user.
"""

from __future__ import annotations

import re
from pathlib import Path

from drnwm.errors import CheckpointError, DrnwmError
from drnwm.utils.text import printable

# Sentences of torch's load errors that are advice, not the cause (several torch versions' wordings).
_ADVICE = re.compile(r"weights.only|re-?run|trusted source|file an issue|check the documentation|"
                     r"arbitrary code|pytorch\.org|if you are seeing this error|likelihood", re.IGNORECASE)


def load_error_reason(error: BaseException) -> str:
    """The first sentence of a torch.load error that says what is wrong with the file, without
    torch's advice (None of it mentions `weights_only`)."""
    text = str(error)
    sentences = [s.strip() for s in re.split(r"\n+|(?<=\.)\s+", text) if s.strip()]
    kept = [s for s in sentences if not _ADVICE.search(s) and not s.endswith(":")]
    if not kept:
        return "the file is empty or truncated" if isinstance(error, EOFError) else type(error).__name__
    return printable(kept[0], keep_newlines=False)


def load_weights_only(path: str | Path, error: type[DrnwmError] = CheckpointError, what: str = "checkpoint",
                      **kwargs):
    """torch.load(path, map_location="cpu", weights_only=True); any failure is `error`
    ("cannot read <what> <path>: <cause>")."""
    import torch  # lazy: importing this module must not import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True, **kwargs)
    except Exception as e:  # noqa: BLE001 - UnpicklingError, RuntimeError (zip), EOFError...: a bad file
        raise error(f"cannot read {what} {path}: {load_error_reason(e)}") from None
