"""Restricted unpickler for untrusted dataset files (traj_data.pkl, NWM's test index files).

`pickle.load` runs arbitrary code through `__reduce__`; these files come from the internet, so we
only resolve the handful of globals that plain containers, numbers, strings and numpy arrays need.
Anything else raises `UnsafePickleError` naming the global and the file, before it is called.
"""

from __future__ import annotations

import _codecs
import _compat_pickle
import collections
import contextvars
import io
import os
import pickle
import stat
from pathlib import Path
from typing import Any

import numpy as np

from drnwm.errors import DataError, UnsafePickleError

MAX_PICKLE_BYTES = 512 * 2**20  # traj_data.pkl / index files are kB to MB; refuse before reading more
MAX_RANGE = 10**7  # range() is allowed, but set(range(10**11)) must not be built while unpickling
# Budgets for one load, over everything the allowed callables build: a memo reference costs 2 bytes
# of file, so `set(<memoised range(10**7)>)` repeated k times would otherwise build k sets from a
# few dozen bytes (67 bytes -> 2.5 GB). Elements: set / frozenset / OrderedDict entries; bytes:
# numpy array data, bytearray and _codecs.encode results, at most BUILT_BYTES_PER_INPUT_BYTE times
# the pickle's size (an object array of memoised numbers costs ~2 file bytes per 8-byte slot) plus
# MIN_BUILT_BYTES.
MAX_BUILT_ELEMENTS = 2 * 10**6
BUILT_BYTES_PER_INPUT_BYTE = 8
MIN_BUILT_BYTES = 64 * 2**20

from drnwm.utils.text import printable  # noqa: E402


class _Budget:
    def __init__(self, input_bytes: int):
        self.elements = 0
        self.bytes = 0
        self.max_bytes = MIN_BUILT_BYTES + BUILT_BYTES_PER_INPUT_BYTE * input_bytes

    def charge(self, elements: int = 0, nbytes: int = 0, what: str = "") -> None:
        self.elements += elements
        self.bytes += nbytes
        if self.elements > MAX_BUILT_ELEMENTS:
            raise UnsafePickleError(f"the pickle builds more than {MAX_BUILT_ELEMENTS} set/dict elements ({what}; "
                                    "a few bytes can name a shared object many times); refused before building them")
        if self.bytes > self.max_bytes:
            raise UnsafePickleError(f"the pickle builds more than {self.max_bytes} bytes of arrays / byte strings "
                                    f"({what}; shared references repeated); refused before building them")


_BUDGET: contextvars.ContextVar[_Budget | None] = contextvars.ContextVar("drnwm_pickle_budget", default=None)


def _charge(elements: int = 0, nbytes: int = 0, what: str = "") -> None:
    budget = _BUDGET.get()
    if budget is not None:
        budget.charge(elements, nbytes, what)


def _sized(obj, what: str) -> int:
    try:
        return len(obj)
    except TypeError:
        raise UnsafePickleError(f"{what} of a {type(obj).__name__} in pickle (only sized containers)") from None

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


class _CheckedArray(np.ndarray):
    """What numpy's `_reconstruct` builds here: checks the claimed shape against the data it is given
    before numpy allocates it (an object array of a claimed 10**10 elements would otherwise be
    allocated and filled first). Turned back into plain ndarrays after loading."""

    def __setstate__(self, state):
        try:
            shape, dtype, data = (state[1], state[2], state[4]) if len(state) == 5 else (state[0], state[1], state[3])
            n = int(np.prod([int(v) for v in shape], dtype=object))
            dtype = np.dtype(dtype)
        except Exception as e:
            raise UnsafePickleError(f"malformed numpy array state in pickle ({type(e).__name__}: {e})") from None
        have = len(data) if dtype.hasobject else len(memoryview(data).cast("B")) // max(dtype.itemsize, 1)
        if n < 0 or have != n:
            raise UnsafePickleError(f"numpy array in pickle claims shape {tuple(shape)} but holds {have} elements")
        _charge(nbytes=n * max(dtype.itemsize, 1), what=f"numpy array {tuple(shape)}")
        super().__setstate__(state)


class _NdarrayToken:
    """Stands for numpy.ndarray, which pickles only pass to `_reconstruct`: calling ndarray(shape)
    directly would allocate any shape the file names."""


_NDARRAY = _NdarrayToken()


def _safe_reconstruct(subtype, shape, dtype):
    if subtype is not _NDARRAY:
        raise UnsafePickleError("numpy _reconstruct of something other than numpy.ndarray")
    if int(np.prod([int(v) for v in shape], dtype=object)) > 1:  # numpy itself always writes (0,)
        raise UnsafePickleError(f"numpy _reconstruct with a pre-allocated shape {tuple(shape)}")
    return _CheckedArray.__new__(_CheckedArray, (0,), dtype=np.uint8)


def _safe_bytearray(*args):
    if args and not isinstance(args[0], (bytes, bytearray, str)):
        raise UnsafePickleError(f"bytearray({type(args[0]).__name__}) in pickle (only bytearray(bytes) is allowed)")
    _charge(nbytes=len(args[0]) if args else 0, what="bytearray")
    return bytearray(*args)


def _safe_set(*args):
    _charge(elements=_sized(args[0], "set") if args else 0, what="set")
    return set(*args)


def _safe_frozenset(*args):
    _charge(elements=_sized(args[0], "frozenset") if args else 0, what="frozenset")
    return frozenset(*args)


def _safe_ordered_dict(*args, **kwargs):
    _charge(elements=(_sized(args[0], "OrderedDict") if args else 0) + len(kwargs), what="OrderedDict")
    return collections.OrderedDict(*args, **kwargs)


def _safe_range(*args):
    r = range(*args)
    if len(r) > MAX_RANGE:
        raise UnsafePickleError(f"range of {len(r)} elements in pickle (more than {MAX_RANGE})")
    return r


def _safe_encode(obj, encoding="utf-8", errors="strict"):
    if not isinstance(obj, str) or encoding.lower().replace("-", "_") not in ("latin1", "latin_1", "utf_8", "utf8", "ascii"):
        raise UnsafePickleError(f"_codecs.encode with {type(obj).__name__} / {encoding!r} in pickle")
    _charge(nbytes=len(obj), what="_codecs.encode")
    return _codecs.encode(obj, encoding, errors)


# Globals resolved to a checked stand-in instead of the real callable.
_SUBSTITUTES = {
    ("numpy", "ndarray"): _NDARRAY,
    ("builtins", "bytearray"): _safe_bytearray,
    ("builtins", "range"): _safe_range,
    ("builtins", "set"): _safe_set,
    ("builtins", "frozenset"): _safe_frozenset,
    ("collections", "OrderedDict"): _safe_ordered_dict,
    ("_codecs", "encode"): _safe_encode,
    **{(f"{core}.multiarray", "_reconstruct"): _safe_reconstruct for core in ("numpy.core", "numpy._core")},
}


def _plain(obj, seen: dict):
    """Replace _CheckedArray by plain ndarrays in place, visiting each shared container once."""
    if isinstance(obj, _CheckedArray):
        return obj.view(np.ndarray)
    if isinstance(obj, (list, dict, tuple)):
        if id(obj) in seen:
            return seen[id(obj)]
        seen[id(obj)] = obj
        if isinstance(obj, list):
            for i, v in enumerate(obj):
                obj[i] = _plain(v, seen)
        elif isinstance(obj, dict):
            for k, v in obj.items():
                obj[k] = _plain(v, seen)
        else:
            new = tuple(_plain(v, seen) for v in obj)
            if any(a is not b for a, b in zip(new, obj)):
                seen[id(obj)] = new
                return new
    return obj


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
            if (module, name) in _SUBSTITUTES:
                return _SUBSTITUTES[(module, name)]
            return super().find_class(module, name)
        raise UnsafePickleError(
            f"{self._source}: refusing to unpickle global {printable(repr(f'{module}.{name}'))} "
            "(only plain containers, numbers, strings and numpy arrays are allowed)"
        )

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"{self._source}: refusing persistent id {pid!r} in pickle")


def loads(data: bytes, source: str = "<bytes>") -> Any:
    """Unpickle `data` with the restricted unpickler. Raises UnsafePickleError / DataError."""
    if len(data) > MAX_PICKLE_BYTES:
        raise DataError(f"{source}: {len(data)} bytes is larger than any pickle drnwm reads ({MAX_PICKLE_BYTES})")
    token = _BUDGET.set(_Budget(len(data)))
    try:
        return _plain(_RestrictedUnpickler(io.BytesIO(data), source).load(), {})
    except UnsafePickleError as e:
        if str(e).startswith(source):
            raise
        raise UnsafePickleError(f"{source}: {e}") from None
    except RecursionError:
        raise DataError(f"{source}: cannot unpickle (nested too deeply)") from None
    except MemoryError:
        raise DataError(f"{source}: cannot unpickle (out of memory)") from None
    except Exception as e:  # truncated / corrupt pickles raise many different types
        raise DataError(f"{source}: cannot unpickle ({type(e).__name__}: {printable(e)})") from e
    finally:
        _BUDGET.reset(token)


def load(path_or_bytes: str | os.PathLike | bytes) -> Any:
    """Load a pickle from a path or from bytes with the restricted unpickler."""
    if isinstance(path_or_bytes, (bytes, bytearray, memoryview)):
        return loads(bytes(path_or_bytes))
    path = Path(path_or_bytes)
    try:  # opened non-blocking and checked to be a regular file: a FIFO must not hang the reader
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
        with os.fdopen(fd, "rb") as f:
            st = os.fstat(f.fileno())
            if not stat.S_ISREG(st.st_mode):
                raise DataError(f"{path}: not a regular file (a FIFO, device or folder); it was not read")
            if st.st_size > MAX_PICKLE_BYTES:
                raise DataError(f"{path}: {st.st_size} bytes is larger than any pickle drnwm reads "
                                f"({MAX_PICKLE_BYTES})")
            os.set_blocking(f.fileno(), True)
            data = f.read(MAX_PICKLE_BYTES + 1)
    except OSError as e:
        raise DataError(f"{path}: cannot read ({e.strerror or e})") from e
    return loads(data, source=str(path))
