"""Restricted unpickler for untrusted dataset files (traj_data.pkl, NWM's test index files).

`pickle.load` runs arbitrary code through `__reduce__`; these files come from the internet, so we
only resolve the handful of globals that plain containers, numbers, strings and numpy arrays need.
Anything else raises `UnsafePickleError` naming the global and the file, before it is called.
"""

from __future__ import annotations

import _compat_pickle
import io
import os
import pickle
from pathlib import Path
from typing import Any

from drnwm.errors import DataError, UnsafePickleError

# (module, name) pairs that may be resolved. Listed explicitly, no wildcards.
_NUMPY_GLOBALS = [
    ("multiarray", "_reconstruct"),  # ndarray.__reduce__
    ("multiarray", "scalar"),  # numpy scalar (np.float64(1.0)) pickles
    ("numeric", "_frombuffer"),  # protocol-5 out-of-band-friendly arrays
]
ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    [(f"{core}.{sub}", name) for core in ("numpy.core", "numpy._core") for sub, name in _NUMPY_GLOBALS]
    + [
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "complex"),
        ("builtins", "slice"),
        ("builtins", "range"),
        ("builtins", "bytearray"),
        ("collections", "OrderedDict"),
        ("_codecs", "encode"),  # numpy arrays pickled with protocol 2 store bytes through it
    ]
)


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source: str):
        super().__init__(file)
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        # Protocol <= 2 pickles use Python 2 names (__builtin__.set); map them as pickle does
        # (Python 2 names cannot occur otherwise, so mapping unconditionally is safe).
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        else:
            module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if (module, name) in ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise UnsafePickleError(
            f"{self._source}: refusing to unpickle global '{module}.{name}' "
            "(only plain containers, numbers, strings and numpy arrays are allowed)"
        )

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"{self._source}: refusing persistent id {pid!r} in pickle")


def loads(data: bytes, source: str = "<bytes>") -> Any:
    """Unpickle `data` with the restricted unpickler. Raises UnsafePickleError / DataError."""
    try:
        return _RestrictedUnpickler(io.BytesIO(data), source).load()
    except UnsafePickleError:
        raise
    except Exception as e:  # truncated / corrupt pickles raise many different types
        raise DataError(f"{source}: cannot unpickle ({type(e).__name__}: {e})") from e


def load(path_or_bytes: str | os.PathLike | bytes) -> Any:
    """Load a pickle from a path or from bytes with the restricted unpickler."""
    if isinstance(path_or_bytes, (bytes, bytearray, memoryview)):
        return loads(bytes(path_or_bytes))
    path = Path(path_or_bytes)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise DataError(f"{path}: cannot read ({e.strerror or e})") from e
    return loads(data, source=str(path))
