"""Restricted unpickler for untrusted dataset files (traj_data.pkl, NWM's test index files).

`pickle.load` runs arbitrary code through `__reduce__`; these files come from the internet. This
loader can only produce plain data: None, bools, numbers, strings, bytes, lists, tuples, dicts,
sets and numpy arrays / scalars of a numeric dtype (bool, int, uint, float, complex). Before anything
is built, a pre-scan (`_prescan`) walks the opcodes and refuses what the C unpickler would turn into
a resource attack from a few bytes: memo indices beyond the file's opcode count (the memo table is
allocated to the index), dict keys / set elements whose hash an attacker can choose (anything but
str, bytes, None, bools and ints / floats below 2**61: colliding keys make every insertion
quadratic), extension / buffer / persistent-id opcodes, and more dict / set insertions than
MAX_BUILT_ELEMENTS. Nothing the file names ever reaches numpy or Python's constructors directly:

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
import math
import os
import pickle
import stat
import struct
from pathlib import Path
from typing import Any

import numpy as np

from drnwm.errors import DataError, UnsafePickleError
from drnwm.utils.text import printable

MAX_PICKLE_BYTES = 512 * 2**20  # traj_data.pkl / index files are kB to MB; refuse before reading more
MAX_NDIM = 32  # numpy's own limit
# Budgets for one load, over everything the allowed callables build: a memo reference costs 2 bytes
# of file, so `set(<memoised big list>)` repeated k times would otherwise build k sets from a few
# bytes each. Elements: set / frozenset / OrderedDict entries and every dict / set insertion the
# pre-scan counts; bytes:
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


# CPython hashes an int as itself modulo this prime (and a float by its exact value, the same way),
# so `k * (2**61 - 1)` for k = 1, 2, ... all hash to 0; tuples, complex numbers and frozensets hash
# their items with fixed, public formulas (and numpy scalars hash as the number they hold), so their
# hashes can be chosen too. A dict or set of n keys of one hash costs n**2 / 2 comparisons to build
# (16,000 keys in 200 kB: 5.6 s). Only keys whose hash an attacker cannot steer are accepted: str and
# bytes (SipHash, keyed per process), None, bools, and ints / floats below 2**61 (their hash is their
# value, or for a fraction one of at most a few dozen floats).
_HASH_MODULUS = 2**61 - 1
_BIG_FLOAT = 2.0**61
_KEY_HELP = ("is not a string, bytes, None, a bool or a number below 2**61: tuples, complex numbers, numpy scalars "
             "and big numbers can be given colliding hashes, which makes building the dict / set quadratic; not "
             "pose or index data")


def _check_key(v, what: str) -> None:
    t = type(v)
    if t is str or t is bytes or t is bool or v is None:
        return
    if t is int and -_HASH_MODULUS < v < _HASH_MODULUS:
        return
    if t is float and not (math.isfinite(v) and abs(v) >= _BIG_FLOAT):
        return
    raise UnsafePickleError(f"a {what} in pickle that is a {printable(t.__name__)} {_KEY_HELP}")


_TEXT_KEY_TYPES = frozenset({str, bytes, bool, type(None)})


def _check_keys(values, what: str) -> None:
    """`_check_key` for every element of a container, with C-speed paths for the usual cases."""
    types = set(map(type, values))
    if types <= _TEXT_KEY_TYPES:
        return
    if types == {int} and -_HASH_MODULUS < min(values) and max(values) < _HASH_MODULUS:
        return
    for v in values:
        _check_key(v, what)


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


def _sized_constructor(name: str, build, check_items):
    """`build(*args)` as pickle calls it: at most one argument, a sized container whose length is
    charged to the budget and whose items `check_items` accepts (or raises on) before `build` runs."""

    def construct(*args):
        if len(args) > 1:
            raise UnsafePickleError(f"{name}(...) with several arguments in pickle")
        _charge(elements=_sized(args[0], name) if args else 0, what=name)
        if args:
            check_items(args[0])
        return build(*args)

    return construct


def _check_set_elements(items) -> None:
    _check_keys(items, "set element")


def _check_dict_items(items) -> None:
    """A dict's keys, or (key, value) pairs only: any other 2-item iterable (an array, a set)
    names keys unchecked."""
    if type(items) in (dict, collections.OrderedDict):
        _check_keys(items, "dict key")
        return
    if type(items) not in (list, tuple) or not all(type(p) in (tuple, list) and len(p) == 2 for p in items):
        raise UnsafePickleError("OrderedDict(...) of something other than a dict or (key, value) pairs in pickle")
    _check_keys([p[0] for p in items], "dict key")


_set = _sized_constructor("set", set, _check_set_elements)
_frozenset = _sized_constructor("frozenset", frozenset, _check_set_elements)
_ordered_dict = _sized_constructor("OrderedDict", collections.OrderedDict, _check_dict_items)


def _complex(*args):
    if not all(type(a) in (int, float) for a in args):
        raise UnsafePickleError("complex(...) of non-numbers in pickle")
    return complex(*args)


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
    ("builtins", "bytearray"): _Callable("bytearray", _bytearray),
    ("collections", "OrderedDict"): _Callable("OrderedDict", _ordered_dict),
    ("_codecs", "encode"): _Callable("_codecs.encode", _encode),  # protocol-2 pickles store bytes through it
}

_SCALARS = (type(None), bool, int, float, complex, str, bytes, bytearray)


def _to_plain(obj, seen: dict, depth: int = 0):
    """The loaded object with every spec swapped for what it stands for; any other type refused."""
    t = type(obj)
    if t in _SCALARS:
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


def _map_global(module: str, name: str) -> tuple[str, str]:
    """Python 2 names -> Python 3 names, as pickle (and find_class below) maps them."""
    if (module, name) in _compat_pickle.NAME_MAPPING:
        return _compat_pickle.NAME_MAPPING[(module, name)]
    return _compat_pickle.IMPORT_MAPPING.get(module, module), name


# Pre-scan opcode tables (pickletools documents every opcode). Stack "kinds" in the pre-scan:
# 0 = not a safe dict key / set element; 1 = a safe one (None, a bool, an int or float below 2**61,
# bytes); a negative int = a string, -1 - the position of its opcode (STACK_GLOBAL reads it back);
# a tuple = the global (module, name) a GLOBAL / STACK_GLOBAL pushed.
# op -> (argument bytes, items it needs above the mark, items it pops, kind it pushes or None)
_FIXED_OPS = {
    ord("N"): (0, 0, 0, 1), 0x88: (0, 0, 0, 1), 0x89: (0, 0, 0, 1),  # None, True, False
    ord("K"): (1, 0, 0, 1), ord("M"): (2, 0, 0, 1), ord("J"): (4, 0, 0, 1),  # BININT1/2/4: below 2**31
    ord("]"): (0, 0, 0, 0), ord("}"): (0, 0, 0, 0), ord(")"): (0, 0, 0, 0), 0x8F: (0, 0, 0, 0),  # empty containers
    0x85: (0, 1, 1, 0), 0x86: (0, 2, 2, 0), 0x87: (0, 3, 3, 0),  # TUPLE1/2/3
    ord("a"): (0, 2, 1, None), ord("b"): (0, 2, 1, None),  # APPEND, BUILD
    0x81: (0, 2, 2, 0), 0x92: (0, 3, 3, 0),  # NEWOBJ, NEWOBJ_EX
    0x80: (1, 0, 0, None), 0x95: (8, 0, 0, None),  # PROTO, FRAME
}
# op -> (size of the length field, its struct format, kind pushed); the data follows the length
_COUNTED_OPS = {
    ord("C"): (1, "<B", 1), ord("B"): (4, "<I", 1), 0x8E: (8, "<Q", 1),  # bytes
    ord("U"): (1, "<B", None), ord("T"): (4, "<i", None), ord("X"): (4, "<I", None),  # strings (kind: position)
    0x8C: (1, "<B", None), 0x8D: (8, "<Q", None),
    0x96: (8, "<Q", 0),  # BYTEARRAY8
}
_MEMO_OPS = {ord("q"): (1, "<B"), ord("r"): (4, "<I"), ord("h"): (1, "<B"), ord("j"): (4, "<I")}
# POP_MARK, APPENDS, SETITEMS, DICT, LIST, TUPLE, OBJ, INST, ADDITEMS, FROZENSET: take the items since the mark
_MARK_OPS = frozenset(b"1eudltoi\x90\x91")
_REFUSED_OPS = {ord("P"): "PERSID", ord("Q"): "BINPERSID", 0x82: "EXT1", 0x83: "EXT2", 0x84: "EXT4",
                0x97: "NEXT_BUFFER", 0x98: "READONLY_BUFFER"}
_BYTES_GLOBALS = frozenset({("_codecs", "encode"), ("builtins", "bytes")})  # what protocol <= 2 writes bytes with


def _number_kind(v) -> int:
    if type(v) is int:
        return 1 if -_HASH_MODULUS < v < _HASH_MODULUS else 0
    return 0 if math.isfinite(v) and abs(v) >= _BIG_FLOAT else 1


def _prescan_string(data: bytes, p: int) -> str | None:
    """The str a unicode opcode at `p` pushes (for STACK_GLOBAL), None for the other string opcodes."""
    op = data[p]
    width = {0x8C: 1, ord("X"): 4, 0x8D: 8}.get(op)
    if width is None:
        return None
    n = int.from_bytes(data[p + 1:p + 1 + width], "little")
    try:
        return data[p + 1 + width:p + 1 + width + n].decode("utf-8", "surrogatepass")
    except UnicodeDecodeError:
        return None


def _prescan_global(module: str, name: str) -> tuple[str, str]:
    """A global's kind; one that find_class would refuse is refused here already, by name."""
    mapped = _map_global(module, name)
    if mapped not in ALLOWED_GLOBALS:
        raise UnsafePickleError(
            f"refusing to unpickle global {printable(repr(f'{mapped[0]}.{mapped[1]}'))} "
            "(only plain containers, numbers, strings and numeric numpy arrays are allowed)")
    return mapped


def _prescan(data: bytes) -> None:
    """Walk the opcodes of `data` up to STOP without building anything, simulating the unpickler's
    stack with kinds, and refuse (UnsafePickleError) what would turn a few bytes into a resource
    attack: a memo index beyond the opcodes so far (the C unpickler allocates the memo table to the
    index: 9 bytes -> 1.46 GB), a dict key / set element whose hash can be chosen (`_check_key`),
    extension, buffer and persistent-id opcodes, and more dict / set insertions than the element
    budget. A malformed stream raises pickle.UnpicklingError (loads: DataError "cannot unpickle")."""
    stack: list = []
    marks: list[int] = []
    memo: list = []
    memo_len = 0
    inserts = 0
    nops = 0
    pos, end = 0, len(data)
    bad = pickle.UnpicklingError
    unpack_from = struct.unpack_from

    def need(k: int) -> None:
        if len(stack) - (marks[-1] if marks else 0) < k:
            raise bad(f"unpickling stack underflow at byte {pos}")

    def pop_mark() -> int:
        if not marks:
            raise bad(f"opcode at byte {pos} needs a MARK and there is none")
        return marks.pop()

    def check_keys(kinds, what: str) -> None:
        for k in kinds:
            if k.__class__ is not int or k == 0:
                raise UnsafePickleError(f"a {what} in pickle (byte {pos}) {_KEY_HELP}")

    def line(start: int) -> tuple[bytes, int]:
        nl = data.find(b"\n", start)
        if nl < 0:
            raise bad("pickle data was truncated (a text argument without its newline)")
        return data[start:nl], nl + 1

    def memo_access(get: bool, idx: int, at: int) -> None:
        """GET pushes memo[idx]; PUT / BINPUT / LONG_BINPUT store the top of the stack there (an index
        beyond the opcodes seen so far would make the unpickler allocate a memo table that large)."""
        nonlocal memo_len
        if get:
            if idx >= len(memo) or memo[idx] is None:
                raise bad(f"memo value {idx} not found (byte {at})")
            stack.append(memo[idx])
            return
        need(1)
        if idx > nops:
            raise UnsafePickleError(f"memo index {idx} in pickle (byte {at}) beyond its {nops} opcodes so far "
                                    "(the unpickler would allocate a memo table that large)")
        if idx >= len(memo):
            memo.extend([None] * (idx + 1 - len(memo)))
        memo_len += memo[idx] is None
        memo[idx] = stack[-1]

    while pos < end:
        op = data[pos]
        nops += 1
        at = pos
        pos += 1
        fixed = _FIXED_OPS.get(op)
        if fixed is not None:
            nbytes, k, npop, push = fixed
            pos += nbytes
            if k:
                need(k)
                del stack[len(stack) - npop:]
            if push is not None:
                stack.append(push)
            continue
        memo_op = _MEMO_OPS.get(op)
        if memo_op is not None:
            width, fmt = memo_op
            if pos + width > end:
                raise bad("pickle data was truncated")
            idx = unpack_from(fmt, data, pos)[0]
            pos += width
            memo_access(op in (0x68, 0x6A), idx, at)  # BINGET, LONG_BINGET read; the rest write
            continue
        counted = _COUNTED_OPS.get(op)
        if counted is not None:
            width, fmt, push = counted
            if pos + width > end:
                raise bad("pickle data was truncated")
            n = unpack_from(fmt, data, pos)[0]
            if n < 0:
                raise bad(f"negative byte count at byte {at}")
            pos += width + n
            if pos > end:
                raise bad("pickle data was truncated")
            stack.append(-1 - at if push is None else push)
            continue
        if op == 0x94:  # MEMOIZE: at the count of filled memo slots, as the C unpickler does
            need(1)
            if memo_len >= len(memo):
                memo.extend([None] * (memo_len + 1 - len(memo)))
            idx = memo_len
            memo_len += memo[idx] is None
            memo[idx] = stack[-1]
        elif op == 0x28:  # MARK
            marks.append(len(stack))
        elif op in _MARK_OPS:
            if op == 0x69:  # INST: module and name lines, then the arguments since the mark
                module, pos = line(pos)
                name, pos = line(pos)
                try:
                    _prescan_global(module.decode("utf-8"), name.decode("utf-8"))
                except UnicodeDecodeError:
                    pass  # the unpickler refuses it
            m = pop_mark()
            items = stack[m:]
            del stack[m:]
            if op in (0x75, 0x64):  # SETITEMS, DICT
                if len(items) % 2:
                    raise bad(f"odd number of items for {'SETITEMS' if op == 0x75 else 'DICT'} at byte {at}")
                check_keys(items[::2], "dict key")
                inserts += len(items) // 2
            elif op in (0x90, 0x91):  # ADDITEMS, FROZENSET
                check_keys(items, "set element")
                inserts += len(items)
            elif op == 0x6F and not items:  # OBJ: the class comes first
                raise bad(f"OBJ without a class at byte {at}")
            if op in (0x65, 0x75, 0x90):  # APPENDS, SETITEMS, ADDITEMS change the object below the mark
                need(1)
            elif op != 0x31:  # POP_MARK pushes nothing; DICT, LIST, TUPLE, OBJ, INST, FROZENSET push a container
                stack.append(0)
        elif op == 0x73:  # SETITEM
            need(3)
            check_keys(stack[-2:-1], "dict key")
            del stack[-2:]
            inserts += 1
        elif op == 0x52:  # REDUCE: bytes made by _codecs.encode / bytes() are safe keys
            need(2)
            fn = stack[-2]
            del stack[-2:]
            stack.append(1 if fn.__class__ is tuple and fn in _BYTES_GLOBALS else 0)
        elif op == 0x8A or op == 0x8B:  # LONG1, LONG4
            width = 1 if op == 0x8A else 4
            if pos + width > end:
                raise bad("pickle data was truncated")
            n = data[pos] if width == 1 else unpack_from("<i", data, pos)[0]
            if n < 0:
                raise bad(f"negative byte count at byte {at}")
            pos += width
            if pos + n > end:
                raise bad("pickle data was truncated")
            stack.append(1 if n <= 7 else 0 if n > 16 else
                         _number_kind(int.from_bytes(data[pos:pos + n], "little", signed=True)))
            pos += n
        elif op == 0x47:  # BINFLOAT
            if pos + 8 > end:
                raise bad("pickle data was truncated")
            stack.append(_number_kind(unpack_from(">d", data, pos)[0]))
            pos += 8
        elif op in (0x49, 0x4C, 0x46):  # INT, LONG, FLOAT: text
            text, pos = line(pos)
            text = text.strip().decode("ascii")
            if op == 0x46:
                v = float(text)
            elif op == 0x49 and text in ("00", "01"):
                v = 0
            else:
                text = text[:-1] if op == 0x4C and text.endswith("L") else text
                try:
                    v = int(text, 0)
                except ValueError:
                    v = int(text)
            stack.append(_number_kind(v))
        elif op in (0x53, 0x56):  # STRING, UNICODE: text
            pos = line(pos)[1]
            stack.append(-1 - at)
        elif op in (0x70, 0x67):  # PUT, GET: text
            text, pos = line(pos)
            idx = int(text)
            if idx < 0:
                raise bad(f"negative memo index at byte {at}")
            memo_access(op == 0x67, idx, at)
        elif op == 0x63:  # GLOBAL: module and name lines
            module, pos = line(pos)
            name, pos = line(pos)
            try:
                stack.append(_prescan_global(module.decode("utf-8"), name.decode("utf-8")))
            except UnicodeDecodeError:
                stack.append(("", ""))
        elif op == 0x93:  # STACK_GLOBAL
            need(2)
            mod_kind, name_kind = stack[-2:]
            del stack[-2:]
            names = [_prescan_string(data, -1 - k) if k.__class__ is int and k < 0 else None
                     for k in (mod_kind, name_kind)]
            stack.append(_prescan_global(*names) if None not in names else ("", ""))
        elif op == 0x30:  # POP: the object on top, or the mark on top
            if marks and marks[-1] == len(stack):
                marks.pop()
            else:
                need(1)
                stack.pop()
        elif op == 0x32:  # DUP
            need(1)
            stack.append(stack[-1])
        elif op == 0x2E:  # STOP
            if inserts:
                _charge(elements=inserts, what=f"{inserts} dict / set insertions")
            return
        elif op in _REFUSED_OPS:
            raise UnsafePickleError(f"refusing the {_REFUSED_OPS[op]} opcode in pickle (byte {at}; "
                                    "extension registry, out-of-band buffers and persistent ids are not data)")
        else:
            raise bad(f"invalid load key {bytes([op])!r} at byte {at}")
    raise bad("pickle data was truncated (no STOP opcode)")


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source: str):
        super().__init__(file)
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        # Protocol <= 2 pickles use Python 2 names (__builtin__.set); map them as pickle does
        # (Python 2 names cannot occur otherwise, so mapping unconditionally is safe).
        module, name = _map_global(module, name)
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
        _prescan(data)  # before the C unpickler allocates or builds anything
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
