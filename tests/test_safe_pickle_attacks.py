"""The restricted unpickler, attacked: payloads that try to make it hand out anything but plain data.

Each payload is written opcode by opcode (pickle protocol 2), the way a hostile traj_data.pkl would
be. Every one must be refused with UnsafePickleError / DataError, and nothing it names may run.
"""

from __future__ import annotations

import collections
import os
import pickle
import struct

import numpy as np
import pytest

from drnwm.data import safe_pickle
from drnwm.errors import DataError, UnsafePickleError


def _g(module: str, name: str) -> bytes:
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"


def _s(text: str) -> bytes:
    raw = text.encode()
    return b"X" + struct.pack("<I", len(raw)) + raw


def _b(raw: bytes) -> bytes:
    return b"C" + bytes([len(raw)]) + raw if len(raw) < 256 else b"B" + struct.pack("<I", len(raw)) + raw


def _i(v: int) -> bytes:
    return b"J" + struct.pack("<i", v)


def _dtype(code: str, state: bytes | None = None) -> bytes:
    """numpy.dtype(code, False, True) [BUILD state]."""
    out = _g("numpy", "dtype") + b"(" + _s(code) + b"\x89\x88tR"
    return out + (state + b"b" if state is not None else b"")


def _dtype_state(byteorder="<", subarray=b"N", names=b"N", fields=b"N", elsize=-1, alignment=-1, flags=0) -> bytes:
    return (b"(K\x03" + _s(byteorder) + subarray + names + fields + _i(elsize) + _i(alignment) + _i(flags) + b"t")


def _array(dtype: bytes, shape: tuple, data: bytes, core="numpy.core") -> bytes:
    shape_b = b"(" + b"".join(_i(d) for d in shape) + b"t"
    return (_g(f"{core}.multiarray", "_reconstruct") + b"(" + _g("numpy", "ndarray") + b"K\x00\x85" + _b(b"b") + b"tR"
            + b"(K\x01" + shape_b + dtype + b"\x89" + data + b"tb")


P = b"\x80\x02"
ADDR = struct.pack("<Q", id(os.system))  # a live object's address: what an object dtype would dereference
U8_AS_OBJECT = _dtype("u8", _dtype_state(flags=63))  # S7: a uint64 dtype whose BUILD state sets the object flags

ATTACKS = {
    # S7 and its variants: object dtypes, by name or through the dtype's BUILD state
    "u8_dtype_with_object_flags_over_an_address": P + _array(U8_AS_OBJECT, (1,), _b(ADDR)) + b".",
    "u8_dtype_with_object_flags_numpy2_names": P + _array(U8_AS_OBJECT, (1,), _b(ADDR), core="numpy._core") + b".",
    "object_flags_dtype_alone": P + U8_AS_OBJECT + b".",
    "object_dtype_by_name": P + _array(_dtype("O8", _dtype_state("|", flags=63)), (1,), _b(ADDR)) + b".",
    "object_dtype_name_no_state": P + _dtype("O") + b".",
    "object_array_with_list_data": P + _array(_dtype("u8", _dtype_state()), (1,), b"]" + _i(1) + b"a") + b".",
    "dtype_fields_smuggled": P + _dtype("V8", _dtype_state("|", names=b"(" + _s("a") + b"t",
                                                             fields=b"}" + _s("a") + b"(" + U8_AS_OBJECT + _i(0)
                                                             + b"ts", elsize=8, alignment=1, flags=63)) + b".",
    "dtype_subarray_smuggled": P + _dtype("u8", _dtype_state(subarray=b"(" + U8_AS_OBJECT + b"K\x01\x85t")) + b".",
    "dtype_elsize_changed": P + _array(_dtype("u1", _dtype_state("|", elsize=64)), (1,), _b(bytes(64))) + b".",
    "dtype_state_twice": P + _dtype("u8", _dtype_state()) + _dtype_state(flags=63) + b"b.",
    "dtype_metadata": P + _dtype("f8", b"(K\x04" + _s("<") + b"NNN" + _i(-1) + _i(-1) + _i(0) + b"}t") + b".",
    "datetime_dtype": P + _dtype("M8") + b".",
    "unicode_dtype": P + _array(_dtype("U1", _dtype_state(elsize=4, alignment=4, flags=8)), (1,), _b(b"a\0\0\0")) + b".",
    "void_dtype": P + _dtype("V8") + b".",
    "scalar_of_object_dtype": P + _g("numpy.core.multiarray", "scalar") + b"(" + _dtype("O8", _dtype_state("|", flags=63))
                              + _g("os", "system") + b"tR.",
    "scalar_of_flagged_dtype": P + _g("numpy.core.multiarray", "scalar") + b"(" + U8_AS_OBJECT + _b(ADDR) + b"tR.",
    "frombuffer_object_dtype": P + _g("numpy.core.numeric", "_frombuffer") + b"(" + _b(ADDR) + U8_AS_OBJECT
                               + b"(K\x01t" + _s("C") + b"tR.",
    # arrays whose state lies about its size, or that numpy would allocate from the header
    "array_shape_larger_than_data": P + _array(_dtype("f8", _dtype_state()), (10**9,), _b(bytes(8))) + b".",
    "array_negative_shape": P + _array(_dtype("f8", _dtype_state()), (-1,), _b(b"")) + b".",
    "array_preallocated_shape": P + _g("numpy.core.multiarray", "_reconstruct") + b"(" + _g("numpy", "ndarray")
                                + b"(" + _i(10**9) + b"t" + _b(b"b") + b"tR.",
    "array_state_twice": P + _array(_dtype("f8", _dtype_state()), (1,), _b(bytes(8)))
                         + b"(K\x01(K\x01t" + _dtype("f8", _dtype_state()) + b"\x89" + _b(bytes(8)) + b"tb.",
    "array_without_state": P + _g("numpy.core.multiarray", "_reconstruct") + b"(" + _g("numpy", "ndarray")
                           + b"K\x00\x85" + _b(b"b") + b"tR.",
    "array_as_dict_key": P + b"}" + _g("numpy.core.multiarray", "_reconstruct") + b"(" + _g("numpy", "ndarray")
                         + b"K\x00\x85" + _b(b"b") + b"tR" + _i(1) + b"s.",
    "array_dtype_is_a_string": P + _array(_s("f8"), (1,), _b(bytes(8))) + b".",
    "reconstruct_of_dtype": P + _g("numpy.core.multiarray", "_reconstruct") + b"(" + _g("numpy", "dtype")
                            + b"K\x00\x85" + _b(b"b") + b"tR.",
    "ndarray_called_directly": P + _g("numpy", "ndarray") + b"(" + _i(10**6) + b"\x85tR.",
    # BUILD / setattr on the globals themselves (they are shared by every later load)
    "build_dict_on_global": P + _g("builtins", "set") + b"}" + _s("fn") + _g("os", "system") + b"sb.",
    "build_slots_on_global": P + _g("_codecs", "encode") + b"(N}" + _s("fn") + _i(1) + b"stb.",
    "build_on_ndarray_token": P + _g("numpy", "ndarray") + b"}b.",
    "build_on_ordered_dict": P + _g("collections", "OrderedDict") + b")R}" + _s("x") + _i(1) + b"sb.",
    "build_on_set": P + _g("builtins", "set") + b")R}" + _s("x") + _i(1) + b"sb.",
    # globals that are not data
    "os_system": P + _g("os", "system") + b"(" + _s("true") + b"tR.",
    "builtins_getattr": P + _g("builtins", "getattr") + b".",
    "builtins_eval_py2_name": P + _g("__builtin__", "eval") + b".",
    "copyreg_reconstructor": P + _g("copyreg", "_reconstructor") + b".",
    "numpy_load": P + _g("numpy", "load") + b".",
    "numpy_frompyfunc": P + _g("numpy", "frompyfunc") + b".",
    "numpy_core_multiarray_other": P + _g("numpy.core.multiarray", "array") + b".",
    "persistent_id": P + _s("x") + b"Q.",
    "newobj_on_a_global": P + _g("builtins", "set") + b")\x81.",
    "inst_opcode": b"(ios\nsystem\n" + b"S'true'\n" + b".",
    "encode_with_other_codec": P + _g("_codecs", "encode") + b"(" + _s("x") + _s("rot13") + b"tR.",
    "encode_of_bytes": P + _g("_codecs", "encode") + b"(" + _b(b"x") + _s("latin1") + b"tR.",
    "bytearray_of_int": P + _g("builtins", "bytearray") + b"(" + _i(10**8) + b"tR.",
    "slice_of_objects": P + _g("builtins", "slice") + b"(" + _s("a") + b"tR.",
    "range_of_strings": P + _g("builtins", "range") + b"(" + _s("a") + b"tR.",
}


@pytest.mark.parametrize("name", sorted(ATTACKS))
def test_hostile_pickle_is_refused(name):
    with pytest.raises((UnsafePickleError, DataError)):
        got = safe_pickle.loads(ATTACKS[name])
        pytest.fail(f"{name} loaded as {type(got).__name__}: {got!r}")


def test_the_object_dtype_exploit_cannot_hand_out_a_live_object():
    """S7: the payload that once returned os.system from raw file bytes."""
    with pytest.raises(UnsafePickleError, match="dtype"):
        safe_pickle.loads(ATTACKS["u8_dtype_with_object_flags_over_an_address"])


def test_refused_builds_do_not_change_the_loader():
    for name in ("build_dict_on_global", "build_slots_on_global", "build_on_ndarray_token"):
        with pytest.raises((UnsafePickleError, DataError)):
            safe_pickle.loads(ATTACKS[name])
    assert safe_pickle.loads(pickle.dumps({1, 2}, protocol=2)) == {1, 2}
    assert safe_pickle.loads(pickle.dumps(b"\xff", protocol=2)) == b"\xff"


_NUMERIC = ["?", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "f4", "f8", "c8", "c16", ">f8", ">i4"]


@pytest.mark.parametrize("protocol", range(0, pickle.HIGHEST_PROTOCOL + 1))
def test_numeric_data_loads_exactly_at_every_protocol(protocol):
    rng = np.random.default_rng(0)
    arrays = {code: (rng.normal(size=(3, 4)) * 100).astype(code) for code in _NUMERIC}
    data = {
        "arrays": arrays,
        "fortran": np.asfortranarray(rng.normal(size=(3, 5))),
        "empty": np.zeros((0, 2)),
        "scalars": [np.float32(1.5), np.int64(-3), np.bool_(True), np.complex128(1 + 2j)],
        "dtype": np.dtype("f4"),
        "plain": [None, True, 1, 2.5, 1j, "s", b"b", bytearray(b"ba"), (1, 2), {3}, frozenset({4}), range(3),
                  slice(1, 2)],
        "ordered": collections.OrderedDict(a=1),
    }
    got = safe_pickle.loads(pickle.dumps(data, protocol=protocol))
    for code, a in arrays.items():
        b = got["arrays"][code]
        assert type(b) is np.ndarray and b.dtype == a.dtype and b.shape == a.shape and np.array_equal(a, b)
        assert b.flags.writeable
    assert np.array_equal(got["fortran"], data["fortran"]) and got["empty"].shape == (0, 2)
    assert [type(v) for v in got["scalars"]] == [type(v) for v in data["scalars"]]
    assert got["scalars"] == data["scalars"] and got["dtype"] == np.dtype("f4")
    assert got["plain"] == data["plain"] and got["ordered"] == data["ordered"]


def test_a_gnm_traj_data_pickle_loads():
    pos, yaw = np.cumsum(np.ones((6, 2)), 0), np.linspace(0, 1, 6)
    got = safe_pickle.loads(pickle.dumps({"position": pos, "yaw": yaw}, protocol=4))
    assert np.array_equal(got["position"], pos) and np.array_equal(got["yaw"], yaw)
