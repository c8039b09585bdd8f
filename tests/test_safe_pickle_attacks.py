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
        "plain": [None, True, 1, 2.5, 1j, "s", b"b", bytearray(b"ba"), (1, 2), {3}, frozenset({4})],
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


# ---- the hostile pass's resource attacks (S1-S4): each refused before anything large is built
def _long1(v: int) -> bytes:
    raw = v.to_bytes((v.bit_length() + 8) // 8, "little", signed=True)
    return b"\x8a" + bytes([len(raw)]) + raw


def _maxrss_kb() -> int:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _doubling(reps: int) -> bytes:
    """S1: {'position': L, 'yaw': L} where SETITEM(L, slice(0, 0), L) doubles L `reps` times (5 bytes each)."""
    return (P + b"}(" + _s("position") + b"]q\x00K\x07a" + _g("builtins", "slice") + b"(K\x00K\x00tRq\x010"
            + b"h\x01h\x00s" * reps + _s("yaw") + b"h\x00u.")


S1_ATTACKS = {
    "slice_setitem_doubles_a_list": _doubling(18),  # 2**18 elements from 145 bytes; 22 reps: 4M
    "slice_setitem_doubles_a_bytearray": P + _g("builtins", "bytearray") + b"(" + _b(b"x") + b"tRq\x00"
                                         + _g("builtins", "slice") + b"(K\x00K\x00tRq\x010" + b"h\x00h\x01h\x00s0" * 18
                                         + b"h\x00.",
    "slice_setitem_with_a_range": P + b"]q\x00" + _g("builtins", "slice") + b"(K\x00K\x00tR"
                                  + _g("builtins", "range") + b"(" + _i(10**6) + b"tRs.",
    "range_global": P + _g("builtins", "range") + b"(K\x03tR.",
    "xrange_py2_name": P + _g("__builtin__", "xrange") + b"(K\x03tR.",
    "slice_global": P + _g("builtins", "slice") + b"(K\x01K\x02tR.",
}


@pytest.mark.parametrize("name", sorted(S1_ATTACKS))
def test_s1_slice_and_range_are_not_allowed_globals(name):
    # (a slice as SETITEM's key is also refused by the pre-scan: it is not a safe dict key)
    with pytest.raises(UnsafePickleError, match="range|slice|dict key"):
        got = safe_pickle.loads(S1_ATTACKS[name])
        pytest.fail(f"{name} loaded as {type(got).__name__} of {len(got)}")


@pytest.mark.parametrize("protocol", range(0, pickle.HIGHEST_PROTOCOL + 1))
def test_s1_range_and_slice_objects_are_refused_at_every_protocol(protocol):
    for obj in (range(3), slice(1, 2), {"position": [range(2)] * 4, "yaw": [0.0] * 4}):
        with pytest.raises(UnsafePickleError, match="range|slice"):
            safe_pickle.loads(pickle.dumps(obj, protocol=protocol))


@pytest.mark.timeout(60)
@pytest.mark.parametrize("op", [b"r" + struct.pack("<I", 10**7), b"p10000000\n", b"r" + struct.pack("<I", 2**32 - 1)])
def test_s2_a_huge_memo_index_is_refused_before_the_memo_is_allocated(op):
    """S2: `N` + LONG_BINPUT 10**8 (9 bytes) made the unpickler allocate a 1.46 GB memo table."""
    rss0 = _maxrss_kb()
    with pytest.raises(UnsafePickleError, match="memo"):
        safe_pickle.loads(P + b"N" + op + b".")
    assert _maxrss_kb() - rss0 < 50 * 1024  # kB


@pytest.mark.parametrize("payload", [P + b"\x82\x01.", P + b"\x83\x01\x00.", P + b"\x84\x01\x00\x00\x00.",
                                     b"\x80\x05\x97.", b"\x80\x05" + _b(b"x") + b"\x98.", b"Pabc\n.", P + b"N" + b"Q."])
def test_s2_ext_buffer_and_persistent_opcodes_are_refused_by_the_prescan(payload):
    with pytest.raises(UnsafePickleError, match="opcode"):
        safe_pickle.loads(payload)


@pytest.mark.parametrize("payload", [b"", b"\x00", P + b"N", P + b"h\x05.", P + b"0.", P + b"X\xff\xff\x00\x00ab.",
                                     P + b"\x8b\xff\xff\xff\xff.", b"p-1\nN.", b"Iabc\n."])
def test_s2_malformed_streams_are_data_errors(payload):
    with pytest.raises(DataError, match="cannot unpickle"):
        safe_pickle.loads(payload)


@pytest.mark.parametrize("protocol", range(0, pickle.HIGHEST_PROTOCOL + 1))
def test_s2_many_memoised_objects_still_load(protocol):
    rows = [(f"traj_{i}", i, -i, 2**40 + i, i / 7) for i in range(3000)]
    data = {"rows": rows, "again": rows[::-1], "keys": {f"k{i}": i for i in range(500)},
            "ints": {i: -i for i in range(500)}, "set": {1, 2.5, "a", b"b", None, True, -(2**61 - 2)}}
    assert safe_pickle.loads(pickle.dumps(data, protocol=protocol)) == data


_M61 = 2**61 - 1


def _colliding_tuples(n: int) -> list[tuple[int, int]]:
    """(a, b) pairs of ints below 2**61 that all have the same hash (CPython's xxHash-style tuple hash)."""
    X, P1, P2, P5 = 2**64, 11400714785074694791, 14029467366897019727, 2870177450012600261
    rotl = lambda x, r: ((x << r) | (x >> (64 - r))) % X  # noqa: E731
    rotr = lambda x, r: ((x >> r) | (x << (64 - r))) % X  # noqa: E731
    target = (hash((0, 0)) - (2 ^ (P5 ^ 3527539))) % X
    acc2, inv = rotr(target * pow(P1, -1, X) % X, 31), pow(P2, -1, X)
    out, a = [], 0
    while len(out) < n:
        a += 1
        lane = (acc2 - rotl((P5 + a * P2) % X, 31) * P1) * inv % X
        lane -= X if lane >= 2**63 else 0
        if abs(lane) < _M61 and lane != -1:
            out.append((a, lane))
    return out


def _s3_payloads(n: int) -> dict[str, bytes]:
    big = [_long1(k * _M61) for k in range(1, n + 1)]
    tuples = [_long1(a) + _long1(b) + b"\x86" for a, b in _colliding_tuples(n)]
    complexes = [_g("builtins", "complex") + b"(" + _long1(1000003 * k) + _long1(-k) + b"tR" for k in range(1, n + 1)]
    return {
        "big_int_set_additems": b"\x80\x04\x8f(" + b"".join(big) + b"\x90.",
        "big_int_dict_setitems": P + b"}(" + b"".join(k + b"N" for k in big) + b"u.",
        "big_int_dict_setitem": P + b"}" + b"".join(k + b"Ns" for k in big) + b".",
        "big_int_dict_protocol0": b"(" + b"".join(b"L%d\nN" % (k * _M61) for k in range(1, n + 1)) + b"d.",
        "big_int_frozenset": b"\x80\x04(" + b"".join(big) + b"\x91.",
        "big_int_set_via_reduce": P + _g("builtins", "set") + b"(](" + b"".join(big) + b"et" + b"R.",
        "big_int_ordered_dict_via_reduce": P + _g("collections", "OrderedDict") + b"(](" + b"".join(
            b"(" + k + b"Nt" for k in big) + b"et" + b"R.",
        "big_float_keys": P + b"}(" + b"".join(b"G" + struct.pack(">d", float(k * 2**61)) + b"N"
                                               for k in range(1, n + 1)) + b"u.",
        "colliding_tuple_keys": P + b"}(" + b"".join(t + b"N" for t in tuples) + b"u.",
        "colliding_complex_keys": P + b"}(" + b"".join(c + b"N" for c in complexes) + b"u.",
        "colliding_complex_set_via_reduce": P + _g("builtins", "set") + b"(](" + b"".join(complexes) + b"etR.",
        "numpy_complex_keys": P + b"}(" + b"".join(
            _g("numpy.core.multiarray", "scalar") + b"(" + _dtype("c16", _dtype_state())
            + _b(struct.pack("<dd", 1000003 * k, -k)) + b"tRN" for k in range(1, n + 1)) + b"u.",
        "memoised_tuple_key": P + b"}(K\x01K\x02\x86q\x00N" + b"h\x00N" * 3 + b"u.",
        "ordered_dict_of_complex_array_pairs": P + _g("collections", "OrderedDict") + b"(](" + b"".join(
            _g("numpy.core.numeric", "_frombuffer") + b"(" + _b(struct.pack("<dddd", 1000003 * k, -k, 0, 0))
            + _dtype("c16", _dtype_state()) + b"K\x02\x85" + _s("C") + b"tR" for k in range(1, n + 1)) + b"etR.",
    }


@pytest.mark.parametrize("name", sorted(_s3_payloads(1)))
def test_s3_keys_with_attacker_chosen_hashes_are_refused(name):
    """S3: dict keys / set elements whose hashes collide (k * (2**61 - 1), crafted tuples, complex
    numbers, numpy scalars) make every insertion compare against all earlier ones: quadratic time."""
    with pytest.raises(UnsafePickleError, match="dict key|set element|OrderedDict"):
        got = safe_pickle.loads(_s3_payloads(2000)[name])
        pytest.fail(f"{name} loaded as {type(got).__name__} of {len(got)}")


@pytest.mark.timeout(60)
def test_s3_the_hostile_16000_key_dict_is_refused_quickly():
    import time

    raw = P + b"}(" + b"".join(_long1(k * _M61) + b"N" for k in range(1, 16001)) + b"u."  # 5.6 s before
    assert len(raw) < 250_000
    t0 = time.perf_counter()
    with pytest.raises(UnsafePickleError, match="dict key"):
        safe_pickle.loads(raw)
    assert time.perf_counter() - t0 < 1.0


def test_s3_large_numbers_as_values_and_small_keys_still_load():
    data = {"big": [2**64, -(2**100), 1e300, -1e300, float("inf")], "nan": float("nan"), 2**61 - 2: 1, -1: -2, 0.5: 3,
            1e18: 4, None: 5, b"k": 6, True: 7}
    got = safe_pickle.loads(pickle.dumps(data, protocol=4))
    assert got["big"] == data["big"] and got[2**61 - 2] == 1 and got[0.5] == 3 and got[b"k"] == 6 and len(got) == 9
    for big_key in (2**61 - 1, -(2**61 - 1), 2.0**61, -(2.0**62)):
        with pytest.raises(UnsafePickleError, match="dict key"):
            safe_pickle.loads(pickle.dumps({big_key: 1}, protocol=4))


def test_s3_dict_and_set_insertions_count_against_the_element_budget(monkeypatch):
    monkeypatch.setattr(safe_pickle, "MAX_BUILT_ELEMENTS", 1000)
    assert len(safe_pickle.loads(pickle.dumps({i: i for i in range(900)}, protocol=4))) == 900
    for obj in ({i: i for i in range(1001)}, set(range(1001)), frozenset(range(1001)),
                [{i: i for i in range(501)}, {-i: i for i in range(1, 502)}]):
        with pytest.raises(UnsafePickleError, match="elements"):
            safe_pickle.loads(pickle.dumps(obj, protocol=4))


@pytest.mark.parametrize("rows", ["range", "bytearray", "bytes", "zero_d_array", "string", "bool", "complex",
                                  "nested_array", "set", "none"])
def test_s4_pose_rows_must_be_sequences_of_numbers(rows):
    """S4: `position = [range(10**7)] * 100` (457 bytes) made np.asarray ask for 8 GB: only list /
    tuple / 1-d numeric ndarray rows of real numbers are accepted, and counted before np.asarray."""
    from drnwm.data.layout import parse_traj_data

    row = {"range": range(2), "bytearray": bytearray(b"\x01\x02"), "bytes": b"\x01\x02", "zero_d_array": np.array(1.0),
           "string": "12", "bool": [True, False], "complex": [1j, 2.0], "nested_array": np.zeros((2, 1)),
           "set": {1.0, 2.0}, "none": None}[rows]
    with pytest.raises(DataError, match="src.pkl.*position"):
        parse_traj_data({"position": [row] * 4, "yaw": [0.0] * 4}, "src.pkl")


def test_s4_the_hostile_range_rows_are_refused_without_allocating():
    from drnwm.data.layout import parse_traj_data

    rss0 = _maxrss_kb()
    with pytest.raises(DataError, match="position"):
        parse_traj_data({"position": [range(10**7)] * 100, "yaw": [0] * 100}, "src.pkl")  # was: 8 GB
    assert _maxrss_kb() - rss0 < 50 * 1024  # kB


@pytest.mark.parametrize("form", ["lists", "tuples", "arrays", "ints", "yaw_rows"])
def test_s4_plain_pose_lists_still_parse(form):
    from drnwm.data.layout import parse_traj_data

    pos = np.arange(12.0).reshape(6, 2)
    position = {"lists": pos.tolist(), "tuples": [tuple(r) for r in pos.tolist()], "arrays": list(pos),
                "ints": pos.astype(int).tolist(), "yaw_rows": pos.tolist()}[form]
    yaw = [[0.5]] * 6 if form == "yaw_rows" else [np.float32(0.5)] * 5 + [1]
    got = parse_traj_data({"position": position, "yaw": yaw}, "src.pkl")
    assert got.shape == (6, 3) and np.allclose(got[:, :2], pos) and np.allclose(got[:5, 2], 0.5)


def test_s3_memo_slots_are_tracked_as_the_unpickler_fills_them():
    """MEMOIZE stores at the count of filled memo slots; after a PUT to slot 1 it overwrites slot 1,
    so GET 1 then returns the tuple memoised last (a pre-scan counting MEMOIZEs would see None)."""
    raw = b"\x80\x04K\x01q\x010N\x940K\x01K\x02\x86\x940}h\x01Ns."
    assert pickle.loads(raw) == {(1, 2): None}
    with pytest.raises(UnsafePickleError, match="dict key"):
        safe_pickle.loads(raw)


def test_s1_refused_globals_are_named_by_the_prescan():
    with pytest.raises(UnsafePickleError, match="'builtins.slice'"):
        safe_pickle.loads(_doubling(22))  # refused by name before its SETITEM key is looked at
    with pytest.raises(UnsafePickleError, match="'os.system'"):
        safe_pickle.loads(b"\x80\x04\x8c\x02os\x8c\x06system\x93.")


@pytest.mark.parametrize("raw", [
    b"(lp0\n(S'traj_0'\np1\nI10\nI0\nI16\ntp2\na(g1\nI11\nI-3\nL16L\ntp3\na.",  # Python 2 protocol 0, text memo
    b"(dp0\nS'yaw'\np1\n(lp2\nF0.5\naF-1.25\nasVposition\np3\n(lp4\n(lp5\nI01\naI00\naas.",
    b"\x80\x02]q\x00(U\x06traj_0q\x01K\nK\x00K\x10\x87q\x02h\x01K\x0bK\x00K\x10\x87q\x03e.",  # Python 2 protocol 2
])
def test_s2_text_and_python2_style_pickles_still_load(raw):
    assert safe_pickle.loads(raw) == pickle.loads(raw)


def test_s2_optimized_pickles_still_load():
    import pickletools

    data = [("traj_0", 1, 0, 16), ("traj_0", 2, 0, 16), {"a": [1.5, None]}]
    for protocol in range(pickle.HIGHEST_PROTOCOL + 1):
        assert safe_pickle.loads(pickletools.optimize(pickle.dumps(data, protocol=protocol))) == data
