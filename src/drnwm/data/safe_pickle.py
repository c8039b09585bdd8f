"""Restricted unpickler for untrusted dataset files (traj_data.pkl, NWM's test index files).

`pickle.load` runs arbitrary code through `__reduce__`; these files come from the internet. This
loader can only produce plain data: None, bools, numbers, strings, bytes, lists, tuples, dicts,
sets, `range`, `slice` and numpy arrays / scalars of a numeric dtype (bool, int, uint, float,
complex). Nothing the file names ever reaches numpy or Python's constructors directly:

- every global the file may name resolves to a stand-in of this module (`_Callable`) that checks
  its arguments and refuses a BUILD on itself;
- `numpy.dtype(...)` builds a `_DtypeSpec` (a type code and a byte order, nothing else); its BUILD
  state is checked field by field (no fields, no sub-array, no flags: the flags are how an object
  dtype is smuggled in), and only then turned into a real numeric `numpy.dtype`;
- `numpy ... _reconstruct` builds an `_ArraySpec`; its BUILD state (shape, dtype spec, order, raw
  bytes) is checked (non-negative shape, byte count = product of the shape x item size) and the
  array is made from a copy of those bytes with `numpy.frombuffer`;
- a final pass swaps the specs for the arrays and dtypes they stand for and rejects any object of
  any other type anywhere in the result.

Anything else raises `UnsafePickleError` naming the global and the file, before it is called.
Written by hand because neither the standard library nor numpy offers a pickle reader restricted
to data (`numpy.load(allow_pickle=False)` refuses pickles altogether, and GNM's format is one).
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
from drnwm.utils.text import printable

MAX_PICKLE_BYTES = 512 * 2**20  # traj_data.pkl / index files are kB to MB; refuse before reading more
MAX_RANGE = 10**7  # range() is allowed, but set(range(10**11)) must not be built while unpickling
MAX_NDIM = 32  # numpy's own limit
# Budgets for one load, over everything the allowed callables build: a memo reference costs 2 bytes
# of file, so `set(<memoised range(10**7)>)` repeated k times would otherwise build k sets from a
# few dozen bytes (67 bytes -> 2.5 GB). Elements: set / frozenset / OrderedDict entries; bytes:
# numpy array data, bytearray and _codecs.encode results, at most BUILT_BYTES_PER_INPUT_BYTE times
# the pickle's size plus MIN_BUILT_BYTES.
MAX_BUILT_ELEMENTS = 2 * 10**6
BUILT_BYTES_PER_INPUT_BYTE = 8
MIN_BUILT_BYTES = 64 * 2**20

# numpy type codes (as numpy.dtype.__reduce__ writes them) that may be built: numeric only.
NUMERIC_TYPE_CODES = frozenset(
    ["b1"] + [f"{k}{n}" for k in "iu" for n in (1, 2, 4, 8)] + ["f2", "f4", "f8", "f16", "c8", "c16", "c32"]
)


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


def _int(v, what: str) -> int:
    if type(v) is not int and not isinstance(v, np.integer):
        raise UnsafePickleError(f"{what} must be an integer, not {type(v).__name__}")
    return int(v)


def _buffer(data, what: str) -> bytes:
    if type(data) not in (bytes, bytearray):
        raise UnsafePickleError(f"{what} must be bytes, not {type(data).__name__} (object arrays are refused)")
    return bytes(data)


class _DtypeSpec:
    """What `numpy.dtype(code, align, copy)` builds here: a numeric type code and a byte order."""

    __slots__ = ("code", "byteorder", "built")
    __hash__ = None  # never a set element or a dict key before it is turned into a real dtype

    def __init__(self, code: str, byteorder: str | None = None):
        self.code, self.byteorder, self.built = code, byteorder, False

    def __setstate__(self, state) -> None:
        # numpy writes (version, byteorder, subarray, names, fields, elsize, alignment, flags[, metadata])
        if self.built or type(state) is not tuple or len(state) not in (8, 9):
            raise UnsafePickleError("malformed numpy dtype state in pickle")
        version, byteorder, subarray, names, fields, elsize, alignment, flags = state[:8]
        if (version not in (3, 4) or byteorder not in ("<", ">", "|", "=") or subarray is not None
                or names is not None or fields is not None or elsize != -1 or alignment != -1 or flags != 0
                or (len(state) == 9 and state[8] is not None)):
            raise UnsafePickleError(
                f"numpy dtype {self.code!r} with a non-numeric state in pickle (fields, sub-arrays, flags or "
                "metadata; only plain numeric dtypes are allowed)")
        self.byteorder, self.built = byteorder, True

    def dtype(self) -> np.dtype:
        dt = np.dtype(self.code)
        return dt.newbyteorder(self.byteorder) if self.byteorder not in (None, "|", "=") else dt


def _make_dtype(code, align=False, copy=True):
    if type(code) is not str or code not in NUMERIC_TYPE_CODES:
        raise UnsafePickleError(
            f"numpy dtype {printable(repr(code))} in pickle (only bool, int, uint, float and complex dtypes)")
    return _DtypeSpec(code)


def _real_dtype(spec, what: str) -> np.dtype:
    if type(spec) is not _DtypeSpec:
        raise UnsafePickleError(f"{what}: the dtype must be a numpy dtype, not {type(spec).__name__}")
    return spec.dtype()


def _array_from(data, dtype: np.dtype, shape, fortran: bool, what: str) -> np.ndarray:
    if type(shape) not in (tuple, list) or len(shape) > MAX_NDIM:
        raise UnsafePickleError(f"{what}: malformed shape in pickle")
    dims = tuple(_int(v, f"{what} shape") for v in shape)
    if any(d < 0 for d in dims):
        raise UnsafePickleError(f"{what}: negative shape {dims} in pickle")
    n = int(np.prod(dims, dtype=object)) if dims else 1
    raw = data if type(data) is bytes else _buffer(data, f"{what} data")
    if len(raw) != n * dtype.itemsize:
        raise UnsafePickleError(f"numpy array in pickle claims shape {dims} of {dtype} "
                                f"({n * dtype.itemsize} bytes) but holds {len(raw)} bytes")
    _charge(nbytes=len(raw), what=f"numpy array {dims}")
    return np.frombuffer(raw, dtype=dtype, count=n).reshape(dims, order="F" if fortran else "C").copy(order="K")


class _ArraySpec:
    """What numpy's `_reconstruct(ndarray, (0,), b'b')` builds here; BUILD gives it its data."""

    __slots__ = ("array",)
    __hash__ = None

    def __init__(self):
        self.array = None

    def __setstate__(self, state) -> None:
        if self.array is not None or type(state) is not tuple or len(state) not in (4, 5):
            raise UnsafePickleError("malformed numpy array state in pickle")
        shape, spec, fortran, data = state[1:] if len(state) == 5 else state
        if len(state) == 5 and state[0] != 1:
            raise UnsafePickleError(f"numpy array state version {printable(repr(state[0]))} in pickle")
        if type(fortran) not in (bool, int) or fortran not in (0, 1):
            raise UnsafePickleError("malformed numpy array state in pickle (order flag)")
        self.array = _array_from(data, _real_dtype(spec, "numpy array"), shape, bool(fortran), "numpy array")


class _NdarrayToken:
    """Stands for numpy.ndarray, which pickles only pass to `_reconstruct`."""

    __slots__ = ()

    def __setstate__(self, state):
        raise UnsafePickleError("BUILD on numpy.ndarray itself in pickle")


_NDARRAY = _NdarrayToken()


class _Callable:
    """A global the file may call: a checked function, and nothing BUILD can change."""

    __slots__ = ("name", "fn")

    def __init__(self, name: str, fn):
        self.name, self.fn = name, fn

    def __call__(self, *args, **kwargs):
        return self.fn(*args, **kwargs)

    def __setstate__(self, state):
        raise UnsafePickleError(f"BUILD on the global {self.name} in pickle")

    def __reduce__(self):
        raise TypeError("not picklable")


def _reconstruct(subtype, shape, typecode):
    if subtype is not _NDARRAY:
        raise UnsafePickleError("numpy _reconstruct of something other than numpy.ndarray")
    if type(shape) is not tuple or int(np.prod([_int(v, "_reconstruct shape") for v in shape], dtype=object)) > 1:
        raise UnsafePickleError(f"numpy _reconstruct with a pre-allocated shape {printable(repr(shape))}")
    return _ArraySpec()


def _scalar(spec, data=None):
    dtype = _real_dtype(spec, "numpy scalar")
    return _array_from(_buffer(data, "numpy scalar data"), dtype, (), False, "numpy scalar")[()]


def _frombuffer(buf, spec, shape, order):
    if order not in ("C", "F"):
        raise UnsafePickleError("malformed numpy buffer order in pickle")
    return _array_from(_buffer(buf, "numpy buffer"), _real_dtype(spec, "numpy buffer"), shape, order == "F",
                       "numpy buffer")


def _bytearray(*args):
    if len(args) > 1 or (args and type(args[0]) not in (bytes, bytearray)):
        raise UnsafePickleError("bytearray(...) in pickle: only bytearray(bytes) is allowed")
    _charge(nbytes=len(args[0]) if args else 0, what="bytearray")
    return bytearray(*args)


def _bytes(*args):
    if args:  # pickle writes bytes() for b"" at protocols <= 2; bytes(n) would allocate n bytes
        raise UnsafePickleError("bytes(...) with arguments in pickle")
    return b""


def _set(*args):
    if len(args) > 1:
        raise UnsafePickleError("set(...) with several arguments in pickle")
    _charge(elements=_sized(args[0], "set") if args else 0, what="set")
    return set(*args)


def _frozenset(*args):
    if len(args) > 1:
        raise UnsafePickleError("frozenset(...) with several arguments in pickle")
    _charge(elements=_sized(args[0], "frozenset") if args else 0, what="frozenset")
    return frozenset(*args)


def _ordered_dict(*args):
    if len(args) > 1:
        raise UnsafePickleError("OrderedDict(...) with several arguments in pickle")
    _charge(elements=_sized(args[0], "OrderedDict") if args else 0, what="OrderedDict")
    return collections.OrderedDict(*args)


def _range(*args):
    r = range(*(_int(a, "range argument") for a in args))
    if len(r) > MAX_RANGE:
        raise UnsafePickleError(f"range of {len(r)} elements in pickle (more than {MAX_RANGE})")
    return r


def _complex(*args):
    if not all(type(a) in (int, float) for a in args):
        raise UnsafePickleError("complex(...) of non-numbers in pickle")
    return complex(*args)


def _slice(*args):
    if not all(a is None or type(a) is int for a in args):
        raise UnsafePickleError("slice(...) of non-integers in pickle")
    return slice(*args)


def _encode(obj, encoding="utf-8", errors="strict"):
    if (type(obj) is not str or type(encoding) is not str or errors != "strict"
            or encoding.lower().replace("-", "_") not in ("latin1", "latin_1", "utf_8", "utf8", "ascii")):
        raise UnsafePickleError(f"_codecs.encode with {type(obj).__name__} / {printable(repr(encoding))} in pickle")
    _charge(nbytes=len(obj), what="_codecs.encode")
    return _codecs.encode(obj, encoding, errors)


_NUMPY_CALLABLES = {"multiarray._reconstruct": _reconstruct, "multiarray.scalar": _scalar,
                    "numeric._frombuffer": _frombuffer}
# (module, name) -> what the file gets for it. Listed explicitly, no wildcards.
ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {
    **{(f"{core}.{path.rsplit('.', 1)[0]}", path.rsplit(".", 1)[1]): _Callable(path, fn)
       for core in ("numpy.core", "numpy._core") for path, fn in _NUMPY_CALLABLES.items()},
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _Callable("numpy.dtype", _make_dtype),
    ("builtins", "bytes"): _Callable("bytes", _bytes),
    ("builtins", "set"): _Callable("set", _set),
    ("builtins", "frozenset"): _Callable("frozenset", _frozenset),
    ("builtins", "complex"): _Callable("complex", _complex),
    ("builtins", "slice"): _Callable("slice", _slice),
    ("builtins", "range"): _Callable("range", _range),
    ("builtins", "bytearray"): _Callable("bytearray", _bytearray),
    ("collections", "OrderedDict"): _Callable("OrderedDict", _ordered_dict),
    ("_codecs", "encode"): _Callable("_codecs.encode", _encode),  # protocol-2 pickles store bytes through it
}

_SCALARS = (type(None), bool, int, float, complex, str, bytes, range, slice, bytearray)


def _to_plain(obj, seen: dict, depth: int = 0):
    """The loaded object with every spec swapped for what it stands for; any other type refused."""
    t = type(obj)
    if t in _SCALARS:
        if t is slice and not all(v is None or type(v) is int for v in (obj.start, obj.stop, obj.step)):
            raise UnsafePickleError("slice of non-integers in pickle")
        return obj
    if t is _ArraySpec:
        if obj.array is None:
            raise UnsafePickleError("numpy array without its data in pickle")
        return obj.array
    if t is _DtypeSpec:
        return obj.dtype()
    if t is np.ndarray or isinstance(obj, (np.generic, np.dtype)):  # built here: numeric by construction
        return obj
    if id(obj) in seen:
        return seen[id(obj)]
    if t is list:
        seen[id(obj)] = obj
        for i, v in enumerate(obj):
            obj[i] = _to_plain(v, seen, depth + 1)
        return obj
    if t in (dict, collections.OrderedDict):
        if t is collections.OrderedDict and vars(obj):
            raise UnsafePickleError("OrderedDict with attributes in pickle")
        seen[id(obj)] = obj
        for k in obj:
            _to_plain(k, seen, depth + 1)  # keys are hashable, so no spec can be one: checked only
            obj[k] = _to_plain(obj[k], seen, depth + 1)
        return obj
    if t is tuple:
        seen[id(obj)] = obj  # a cycle through a tuple meets the original; _check_plain catches a spec left in it
        new = tuple(_to_plain(v, seen, depth + 1) for v in obj)
        out = obj if all(a is b for a, b in zip(new, obj)) else new
        seen[id(obj)] = out
        return out
    if t in (set, frozenset):
        seen[id(obj)] = obj
        for v in obj:
            _to_plain(v, seen, depth + 1)
        return obj
    raise UnsafePickleError(f"a {printable(t.__name__)} object in pickle (only plain data and numeric arrays)")


def _check_plain(obj, seen: set) -> None:
    """Iteratively verify that nothing but plain data remains (a spec caught in a cycle, for instance)."""
    stack = [obj]
    while stack:
        o = stack.pop()
        t = type(o)
        if t in _SCALARS or t is np.ndarray or isinstance(o, (np.generic, np.dtype)):
            if t not in _SCALARS and (o if isinstance(o, np.dtype) else o.dtype).hasobject:
                raise UnsafePickleError("object array in pickle")
            continue
        if id(o) in seen:
            continue
        seen.add(id(o))
        if t in (list, tuple, set, frozenset):
            stack.extend(o)
        elif t in (dict, collections.OrderedDict):
            stack.extend(o.keys())
            stack.extend(o.values())
        else:
            raise UnsafePickleError(f"a {printable(t.__name__)} object in pickle (only plain data and numeric arrays)")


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
            return ALLOWED_GLOBALS[(module, name)]
        raise UnsafePickleError(
            f"{self._source}: refusing to unpickle global {printable(repr(f'{module}.{name}'))} "
            "(only plain containers, numbers, strings and numeric numpy arrays are allowed)"
        )

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"{self._source}: refusing persistent id {printable(repr(pid))} in pickle")


def loads(data: bytes, source: str = "<bytes>") -> Any:
    """Unpickle `data` with the restricted unpickler. Raises UnsafePickleError / DataError."""
    if len(data) > MAX_PICKLE_BYTES:
        raise DataError(f"{source}: {len(data)} bytes is larger than any pickle drnwm reads ({MAX_PICKLE_BYTES})")
    token = _BUDGET.set(_Budget(len(data)))
    try:
        out = _to_plain(_RestrictedUnpickler(io.BytesIO(data), source).load(), {})
        _check_plain(out, set())
        return out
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
