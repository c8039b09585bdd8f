"""One strict dict -> dataclass check for every config and metadata dataclass (`from_dict`).

An unknown key is an error naming it, the valid key closest to it in spelling and all the valid
ones, never silently dropped: a misspelt setting would otherwise run with its default. The error
type is the caller's: ConfigError for configs and checkpoint configs, DataError for files of a
dataset (world.json), ValueError where the callers catch that (camera.json's Camera).
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Any, Mapping

from drnwm.errors import ConfigError


def check_fields(cls, d: Mapping[str, Any], what: str | None = None, error: type[Exception] = ConfigError) -> None:
    """Raise `error` when `d` has a key that is not a field of the dataclass `cls`; the message
    names, for each unknown key, the closest field by spelling (difflib), when one is close."""
    if not isinstance(d, Mapping):
        raise error(f"{what or cls.__name__}: expected a mapping of fields, got {type(d).__name__}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(d) - set(names))
    if unknown:
        renamed = getattr(cls, "renamed_fields", {})  # old spellings: named in the error, never read
        closest = [f"{key!r} -> {renamed.get(key) or match[0]!r}" for key in unknown
                   if key in renamed or (match := difflib.get_close_matches(str(key), names, n=1))]
        hint = f" (closest valid key: {', '.join(closest)})" if closest else ""
        raise error(f"{what or cls.__name__}: unknown key(s) {unknown}{hint}; valid keys: {names}")


def strict_from_dict(cls, d: Mapping[str, Any], what: str | None = None, error: type[Exception] = ConfigError):
    """`cls(**d)` after `check_fields`."""
    check_fields(cls, d, what, error)
    return cls(**d)
