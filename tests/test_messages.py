"""The wire contract: codec round trips and strictness, golden bytes, keys, sequence numbers."""

from __future__ import annotations

import dataclasses
import math
import struct
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from messages import keys
from messages.codec import DecodeError, array_ext_payload, decode, encode, to_json_model
from messages.examples import EXAMPLES
from messages.sequence import Arrival, SequenceTracker, Stamper
from messages.types import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    Control,
    ErrorReply,
    Fix,
    GravitySample,
    InsSolution,
    MapInfo,
    Message,
    PointReply,
    TileReply,
    TileRequest,
)

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "messages"
HEADER = dict(run_id="r1", publisher="p1", seq=0, stamp_ns=1)


def fixture(name: str) -> bytes:
    return (FIXTURES / f"{name}.msgpack").read_bytes()


def raw(name: str) -> dict:
    """The fixture as a plain msgpack map (arrays left as ExtType)."""
    return msgpack.unpackb(fixture(name), raw=False)


def pack(doc) -> bytes:
    return msgpack.packb(doc, use_bin_type=True)


def ext(dtype: str, shape: list, data: bytes) -> msgpack.ExtType:
    return msgpack.ExtType(1, pack([dtype, shape, data]))


def f8(*values) -> msgpack.ExtType:
    a = np.array(values, dtype="<f8")
    return ext("<f8", list(a.shape), a.tobytes())


# --- golden bytes -----------------------------------------------------------------


def test_fixture_directory_holds_exactly_the_examples():
    assert sorted(p.stem for p in FIXTURES.glob("*.msgpack")) == sorted(EXAMPLES)
    assert {m.KIND for m in EXAMPLES.values()} == {c.KIND for c in MESSAGE_TYPES}


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_examples_encode_to_the_golden_bytes(name):
    assert encode(EXAMPLES[name]) == fixture(name)


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_golden_bytes_decode_to_the_examples(name):
    msg = decode(fixture(name))
    assert type(msg) is type(EXAMPLES[name])
    assert msg == EXAMPLES[name]
    assert encode(msg) == fixture(name)


def test_golden_gravity_bytes_spelled_out():
    # kind, v, header in order, then t_ns (uint64) and the anomaly as float 64
    expected = (
        b"\x88\xa4kind\xa7gravity\xa1v\x04\xa6run_id\xa8run-0001\xa9publisher\xabsimulator-1"
        b"\xa3seq\x07\xa8stamp_ns\xcf" + (1_700_000_000_123_456_789 + 7).to_bytes(8, "big")
        + b"\xa4t_ns\xcf" + (7_000_000_000).to_bytes(8, "big")
        + b"\xacanomaly_mgal\xcb" + struct.pack(">d", -12.375)
    )
    assert fixture("gravity") == expected


def test_wire_md_array_example_bytes():
    payload = array_ext_payload(np.array([1.5, -0.125]))
    assert payload.hex(" ") == "93 a3 3c 66 38 91 02 c4 10 00 00 00 00 00 00 f8 3f 00 00 00 00 00 00 c0 bf"
    assert pack(msgpack.ExtType(1, payload))[:3] == b"\xc7\x19\x01"


@pytest.mark.parametrize(
    "array",
    [
        np.zeros((0,)),
        np.zeros((0, 2)),
        np.arange(31, dtype=float),  # 248 bytes: bin 8
        np.arange(32, dtype=float),  # 256 bytes: bin 16
        np.zeros((128, 1)),  # shape entry 128: uint 8
        np.zeros((300, 2)),  # shape entry 300: uint 16, 4800 bytes
        np.zeros((8193,)),  # 65544 bytes: bin 32
        np.zeros((70000, 0)),  # shape entry 70000: uint 32
        np.arange(6, dtype=np.int32).reshape(2, 3),
        np.arange(6, dtype=">f8").reshape(3, 2),  # big-endian in, little-endian out
        np.arange(12, dtype=float).reshape(3, 4)[:, ::2],  # not contiguous
    ],
)
def test_hand_written_ext_payload_is_what_msgpack_writes(array):
    little = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    assert array_ext_payload(array) == pack([little.dtype.str, list(little.shape), little.tobytes()])


# --- round trips --------------------------------------------------------------------


def finite_or_not(*, nan: bool = True, inf: bool = True):
    return st.floats(allow_nan=nan, allow_infinity=inf, width=64)


def arrays(shape, *, nan: bool = True, inf: bool = True):
    n = math.prod(shape)
    return st.lists(finite_or_not(nan=nan, inf=inf), min_size=n, max_size=n).map(
        lambda v: np.array(v, dtype=float).reshape(shape))


def assert_exact_round_trip(msg):
    data = encode(msg)
    back = decode(data)
    assert type(back) is type(msg) and back == msg
    assert encode(back) == data
    for f in dataclasses.fields(msg):
        a, b = getattr(msg, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert a.tobytes() == b.tobytes()  # NaN payloads and signed zeros kept
        elif isinstance(a, float):
            assert struct.pack("<d", a) == struct.pack("<d", b)


@settings(max_examples=60, deadline=None)
@given(
    t=st.integers(-(2**63), 2**63 - 1),
    seq=st.integers(0, 2**63 - 1),
    p=arrays((2,), nan=False, inf=False),
    v=arrays((2,), nan=False, inf=False),
    c=arrays((2, 2), nan=False, inf=False),
)
def test_ins_round_trip_is_bit_exact(t, seq, p, v, c):
    msg = InsSolution(run_id="r", publisher="sim", seq=seq, stamp_ns=seq, t_ns=t, position=p, velocity=v, covariance=c)
    assert_exact_round_trip(msg)


@settings(max_examples=60, deadline=None)
@given(a=finite_or_not(inf=False))
def test_gravity_round_trip_keeps_every_float(a):
    assert_exact_round_trip(GravitySample(**HEADER, t_ns=0, anomaly_mgal=a))


@settings(max_examples=40, deadline=None)
@given(
    ny=st.integers(0, 6),
    nx=st.integers(0, 6),
    data=st.data(),
)
def test_tile_reply_round_trip(ny, nx, data):
    values = data.draw(arrays((ny, nx), inf=False))
    suit = data.draw(arrays((ny, nx), inf=False))
    msg = TileReply(**HEADER, map_name="m", scale=0, x0=-1.0, y0=2.0, dx=3.0, dy=4.0, values=values, suitability=suit)
    assert_exact_round_trip(msg)


scalars = st.one_of(st.booleans(), st.integers(-(2**63), 2**63 - 1), finite_or_not(), st.text(max_size=8))


@settings(max_examples=40, deadline=None)
@given(diag=st.dictionaries(st.text(max_size=8), scalars, max_size=6), cov=st.booleans(), n=st.integers(0, 5))
def test_fix_and_point_reply_round_trip(diag, cov, n):
    fix = Fix(
        **HEADER,
        matcher="m",
        k=1,
        t_ns=5,
        position=[1.0, 2.0],
        covariance=np.eye(2) if cov else None,
        matched=cov,
        diagnostics=diag,
        compute_ms=0.5,
    )
    assert_exact_round_trip(fix)
    back = decode(encode(fix))
    assert [type(v) for v in back.diagnostics.values()] == [type(v) for v in diag.values()]
    reply = PointReply(**HEADER, values=np.full(n, np.nan), gradients=np.ones((n, 2)))
    assert_exact_round_trip(reply)


def test_decoded_arrays_are_read_only_float64():
    msg = decode(fixture("ins"))
    for a in (msg.position, msg.velocity, msg.covariance):
        assert a.dtype == np.float64 and not a.flags.writeable and a.flags.c_contiguous
    with pytest.raises(ValueError):
        msg.position[0] = 0.0


def test_decode_accepts_bytearray_and_memoryview():
    data = fixture("fix")
    assert decode(bytearray(data)) == decode(memoryview(data)) == EXAMPLES["fix"]


def test_decode_with_expected_types():
    assert decode(fixture("error"), expected=(TileReply, ErrorReply)) == EXAMPLES["error"]
    assert decode(fixture("tile_reply"), expected=TileReply) == EXAMPLES["tile_reply"]
    with pytest.raises(DecodeError, match="expected a tile_reply or error message"):
        decode(fixture("point_reply"), expected=(TileReply, ErrorReply))


def test_sensible_leniency_int_for_float_and_float32():
    doc = raw("gravity")
    doc["anomaly_mgal"] = -12
    msg = decode(pack(doc))
    assert msg.anomaly_mgal == -12.0 and type(msg.anomaly_mgal) is float
    as_f32 = msgpack.packb(raw("gravity"), use_single_float=True)
    assert as_f32 != fixture("gravity") and decode(as_f32) == EXAMPLES["gravity"]  # -12.375 is exact in float32
    reordered = dict(reversed(list(raw("ins").items())))  # any key order is fine
    assert pack(reordered) != fixture("ins") and decode(pack(reordered)) == EXAMPLES["ins"]


# --- strictness -------------------------------------------------------------------


def mutated(name: str, drop=(), **changes) -> bytes:
    doc = raw(name)
    for k in drop:
        del doc[k]
    doc.update(changes)
    return pack(doc)


BAD_PAYLOADS = {
    "empty": b"",
    "not msgpack (reserved byte)": b"\xc1",
    "trailing byte": fixture("gravity") + b"\x00",
    "two documents": fixture("gravity") * 2,
    "an array, not a map": pack([1, 2, 3]),
    "an int, not a map": pack(7),
    "no kind": mutated("gravity", drop=["kind"]),
    "unknown kind": mutated("gravity", kind="gravity2"),
    "kind is an int": mutated("gravity", kind=3),
    "kind is bin": mutated("gravity", kind=b"gravity"),
    "schema version 99": mutated("gravity", v=99),
    "schema version 0": mutated("gravity", v=0),
    "schema version missing": mutated("gravity", drop=["v"]),
    "schema version as str": mutated("gravity", v="1"),
    "schema version as bool": mutated("gravity", v=True),
    "schema version as float": mutated("gravity", v=1.0),
    "missing payload field": mutated("gravity", drop=["t_ns"]),
    "missing header field": mutated("ins", drop=["publisher"]),
    "extra field": mutated("gravity", quality=1.0),
    "str where int": mutated("ins", seq="41"),
    "float where int": mutated("ins", t_ns=41.0),
    "bool where int": mutated("ins", seq=True),
    "negative seq": mutated("ins", seq=-1),
    "uint64 beyond the int64 range": mutated("ins", stamp_ns=2**64 - 1),
    "bool where float": mutated("gravity", anomaly_mgal=True),
    "str where float": mutated("gravity", anomaly_mgal="1.0"),
    "nil where float": mutated("gravity", anomaly_mgal=None),
    "int where str": mutated("ins", run_id=5),
    "bin where str": mutated("ins", publisher=b"sim"),
    "int where bool": mutated("fix", matched=1),
    "list instead of ext array": mutated("ins", position=[1234.5, -678.25]),
    "nil where array": mutated("ins", position=None),
    "array wrong shape (3,)": mutated("ins", position=f8(1.0, 2.0, 3.0)),
    "array wrong rank": mutated("ins", covariance=f8(1.0, 2.0, 3.0, 4.0)),
    "array dtype <f4": mutated("ins", position=ext("<f4", [2], np.zeros(2, "<f4").tobytes())),
    "array dtype <i8": mutated("ins", position=ext("<i8", [2], np.zeros(2, "<i8").tobytes())),
    "array dtype big-endian": mutated("ins", position=ext(">f8", [2], np.zeros(2, ">f8").tobytes())),
    "array dtype nonsense": mutated("ins", position=ext("float64", [2], bytes(16))),
    "array data too short": mutated("ins", position=ext("<f8", [2], bytes(15))),
    "array data too long": mutated("ins", position=ext("<f8", [2], bytes(24))),
    "array data as str": mutated("ins", position=msgpack.ExtType(1, pack(["<f8", [2], "x" * 16]))),
    "array negative dim": mutated("ins", position=ext("<f8", [-2], b"")),
    "array float dim": mutated("ins", position=ext("<f8", [2.0], bytes(16))),
    "array shape not a list": mutated("ins", position=ext("<f8", 2, bytes(16))),
    "array ext payload of 2 items": mutated("ins", position=msgpack.ExtType(1, pack(["<f8", [2]]))),
    "array ext payload garbage": mutated("ins", position=msgpack.ExtType(1, b"\xc1\xc1")),
    "array ext payload truncated": mutated("ins", position=msgpack.ExtType(1, pack(["<f8", [2], bytes(16)])[:-3])),
    "unknown ext type": mutated("ins", position=msgpack.ExtType(2, pack(["<f8", [2], bytes(16)]))),
    "array where float": mutated("gravity", anomaly_mgal=f8(1.0)),
    "optional array wrong shape": mutated("fix", covariance=f8(1.0, 2.0)),
    "grid of rank 1": mutated("tile_reply", values=f8(*range(12)), suitability=f8(*range(12))),
    "suitability shape differs": mutated("tile_reply", suitability=ext("<f8", [4, 3], bytes(96))),
    "point reply rows differ": mutated("point_reply", gradients=ext("<f8", [2, 2], bytes(32))),
    "enum violation": mutated("control", command="pause"),
    "status state violation": mutated("status", state="sleeping"),
    "error code violation": mutated("error", code="oops"),
    "dx zero": mutated("tile_reply", dx=0.0),
    "dx NaN": mutated("map_info", dx=float("nan")),
    "sigmas per scale mismatch": mutated("map_info", sigmas_cells=[4.0, 0.0]),
    "shape of 3 entries": mutated("map_info", shape=[1, 2, 3]),
    "shape entry negative": mutated("map_info", shape=[-1, 2]),
    "sequence as a map": mutated("run_info", matchers={"a": "b"}),
    "sequence item wrong type": mutated("run_info", matchers=["a", 1]),
    "diagnostics value a list": mutated("fix", diagnostics={"a": [1]}),
    "diagnostics value nil": mutated("fix", diagnostics={"a": None}),
    "diagnostics value an array": mutated("fix", diagnostics={"a": f8(1.0)}),
    "diagnostics not a map": mutated("fix", diagnostics=[1]),
    "tile box inverted": mutated("tile_request", x_min=5.0, x_max=-5.0),
    # crafted bytes: {"kind": "gravity", "kind": "gravity", ...} duplicate key
    "duplicate key": b"\x89\xa4kind\xa7gravity" + fixture("gravity")[1:],
    "int map key": pack({**raw("gravity"), 1: 2}),
    "invalid utf-8 in a str": fixture("gravity").replace(b"\xa8run-0001", b"\xa8run-\xff\xfe01"),
}


@pytest.mark.parametrize("case", sorted(BAD_PAYLOADS))
def test_bad_payloads_raise_decode_error(case):
    with pytest.raises(DecodeError):
        decode(BAD_PAYLOADS[case])


def test_every_prefix_of_a_message_is_rejected():
    data = fixture("fix")
    for n in range(len(data)):
        with pytest.raises(DecodeError):
            decode(data[:n])


def test_decode_error_is_a_value_error_and_names_the_problem():
    assert issubclass(DecodeError, ValueError)
    with pytest.raises(DecodeError, match="unsupported schema version 99"):
        decode(BAD_PAYLOADS["schema version 99"])
    with pytest.raises(DecodeError, match=r"missing fields \['t_ns'\]"):
        decode(BAD_PAYLOADS["missing payload field"])
    with pytest.raises(DecodeError, match=r"unknown fields \['quality'\]"):
        decode(BAD_PAYLOADS["extra field"])
    with pytest.raises(DecodeError, match="position must be an array"):
        decode(BAD_PAYLOADS["list instead of ext array"])
    with pytest.raises(DecodeError, match=r"position must have shape \(2,\)"):
        decode(BAD_PAYLOADS["array wrong shape (3,)"])
    with pytest.raises(DecodeError, match="seq must be an int"):
        decode(BAD_PAYLOADS["str where int"])


def test_decode_rejects_non_bytes_input():
    with pytest.raises(DecodeError):
        decode("not bytes")  # type: ignore[arg-type]
    with pytest.raises(DecodeError):
        decode(None)  # type: ignore[arg-type]


# --- the Python types -------------------------------------------------------------


def test_constructor_normalizes_and_copies():
    pos = np.array([1.0, 2.0])
    msg = InsSolution(
        run_id="r", publisher="p", seq=np.int64(3), stamp_ns=5, t_ns=np.int32(-7),
        position=pos, velocity=[0, 1], covariance=((1, 0), (0, 1)),
    )
    assert type(msg.seq) is int and msg.seq == 3 and type(msg.t_ns) is int
    assert msg.position is not pos and not msg.position.flags.writeable
    pos[0] = 99.0
    assert msg.position[0] == 1.0  # the message does not alias the caller's buffer
    assert msg.velocity.dtype == np.float64
    assert msg.schema_version == SCHEMA_VERSION
    info = dataclasses.replace(EXAMPLES["map_info"], shape=[3, 4], sigmas_cells=np.array([1.0, 0.5, 0.0]))
    assert info.shape == (3, 4) and info.sigmas_cells == (1.0, 0.5, 0.0)
    ctl = Control(**HEADER, command="start", detail={"n": np.int64(4), "ok": np.bool_(True), "x": np.float32(0.5)})
    assert [type(v) for v in ctl.detail.values()] == [int, bool, float]


@pytest.mark.parametrize(
    "change, error, text",
    [
        ({"seq": True}, TypeError, "seq must be an int"),
        ({"seq": 1.0}, TypeError, "seq must be an int"),
        ({"seq": -1}, ValueError, "seq must be >= 0"),
        ({"stamp_ns": 2**63}, ValueError, "stamp_ns must fit"),
        ({"run_id": None}, TypeError, "run_id must be a str"),
        ({"position": [1.0, 2.0, 3.0]}, ValueError, r"position must have shape \(2,\)"),
        ({"position": [True, False]}, TypeError, "position must be a numeric array"),
        ({"position": ["1", "2"]}, TypeError, "position must be a numeric array"),
        ({"covariance": np.eye(3)}, ValueError, r"covariance must have shape \(2, 2\)"),
        ({"schema_version": 1}, ValueError, "schema_version"),  # version 1 is no longer read
    ],
)
def test_constructor_rejects_bad_values_naming_the_field(change, error, text):
    base = dict(run_id="r", publisher="p", seq=0, stamp_ns=0, t_ns=0, position=[0, 0], velocity=[0, 0], covariance=np.eye(2))
    with pytest.raises(error, match=text):
        InsSolution(**{**base, **change})


def test_float_fields_reject_bool_and_accept_nan():
    with pytest.raises(TypeError, match="anomaly_mgal must be a float"):
        GravitySample(**HEADER, t_ns=0, anomaly_mgal=True)
    assert math.isnan(GravitySample(**HEADER, t_ns=0, anomaly_mgal=float("nan")).anomaly_mgal)
    with pytest.raises(ValueError, match="compute_ms must be >= 0"):
        dataclasses.replace(EXAMPLES["fix"], compute_ms=-1.0)


@pytest.mark.parametrize("kind, field, value", [
    ("ins", "position", [math.nan, 0.0]), ("ins", "velocity", [0.0, math.inf]), ("ins", "covariance", [[-math.inf, 0], [0, 1]]),
    ("truth", "position", [0.0, math.nan]), ("fix", "position", [math.nan, math.nan]), ("fix", "compute_ms", math.inf),
    ("fix", "covariance", [[1.0, math.nan], [0.0, 1.0]]), ("gravity", "anomaly_mgal", math.inf),
    ("gravity", "anomaly_mgal", -math.inf), ("map_info", "x0", math.nan), ("tile_request", "x_max", math.inf),
    ("point_request", "points", [[0.0, math.nan]]), ("tile_reply", "values", [[0.0, math.inf]]),
    ("metrics", "rmse_m", math.nan),
])
def test_a_value_that_must_be_finite_is_refused_by_the_constructor(kind, field, value):
    from messages.fields import NonFiniteError

    with pytest.raises(NonFiniteError, match=f"{field} must be finite"):
        dataclasses.replace(EXAMPLES[kind], **{field: value})


def test_nan_stays_a_missing_value_where_the_contract_says_so():
    assert math.isnan(dataclasses.replace(EXAMPLES["gravity"], anomaly_mgal=math.nan).anomaly_mgal)
    tile = EXAMPLES["tile_reply"]
    assert np.isnan(dataclasses.replace(tile, values=np.full(tile.values.shape, np.nan)).values).all()
    assert np.isnan(dataclasses.replace(EXAMPLES["point_reply"], values=[math.nan, 1.0, 2.0]).values[0])
    assert math.isnan(dataclasses.replace(EXAMPLES["fix"], diagnostics={"residual": math.nan}).diagnostics["residual"])


def test_equality_is_by_content_with_nan_equal():
    a = EXAMPLES["point_reply"]
    b = PointReply(**{f.name: getattr(a, f.name) for f in dataclasses.fields(a)})
    assert a == b and a is not b
    assert a != dataclasses.replace(a, values=[3.5, -1.25, 0.0])
    assert a != dataclasses.replace(a, seq=a.seq + 1)
    assert EXAMPLES["fix"] != dataclasses.replace(EXAMPLES["fix"], diagnostics={**EXAMPLES["fix"].diagnostics, "converged": 1})
    assert EXAMPLES["gravity"] != EXAMPLES["ins"]
    with pytest.raises(TypeError):
        hash(a)


def test_messages_are_frozen_and_the_base_is_abstract():
    with pytest.raises(dataclasses.FrozenInstanceError):
        EXAMPLES["gravity"].seq = 3  # type: ignore[misc]
    with pytest.raises(TypeError, match="not a registered message type"):
        Message(**HEADER)
    with pytest.raises(TypeError):
        encode(object())  # type: ignore[arg-type]

    @dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
    class Unregistered(GravitySample):
        KIND = "gravity2"
        extra: int = 0

    with pytest.raises(TypeError, match="not a registered message type"):
        Unregistered(**HEADER, t_ns=0, anomaly_mgal=1.0)
    with pytest.raises(TypeError):
        GravitySample(**HEADER, t_ns=0)  # missing field  # type: ignore[call-arg]


def test_tile_request_box_and_map_info_scales_checked():
    with pytest.raises(ValueError, match="y_min must be <= y_max"):
        TileRequest(**HEADER, map_name="m", scale=0, x_min=0.0, x_max=1.0, y_min=2.0, y_max=1.0)
    with pytest.raises(ValueError, match="sigmas_cells must have n_scales=3"):
        dataclasses.replace(EXAMPLES["map_info"], sigmas_cells=(0.0,))
    with pytest.raises(ValueError, match="shape must have 2 items"):
        dataclasses.replace(EXAMPLES["map_info"], shape=(3,))
    assert isinstance(EXAMPLES["map_info-local"], MapInfo) and EXAMPLES["map_info-local"].lon0 is None


def test_json_model_of_an_array_field():
    model = to_json_model(fixture("ins"))
    assert model["position"] == {"dtype": "<f8", "shape": [2], "data": "AAAAAABKk0AAAAAAADKFwA=="}
    assert list(model)[:6] == ["kind", "v", "run_id", "publisher", "seq", "stamp_ns"]
    with pytest.raises(DecodeError):
        to_json_model(b"\xc1")


# --- key expressions ----------------------------------------------------------------


def test_key_expressions_follow_the_layout():
    assert keys.sensor_ins("r1") == "gravnav/r1/sensor/ins"
    assert keys.sensor_gravity("r1") == "gravnav/r1/sensor/gravity"
    assert keys.sensor_all("r1") == "gravnav/r1/sensor/*"
    assert keys.truth("r1") == "gravnav/r1/truth"
    assert keys.fix("r1", "pc-mapf-gm") == "gravnav/r1/fix/pc-mapf-gm"
    assert keys.fix_all("r1") == "gravnav/r1/fix/*"
    assert keys.metrics("r1") == "gravnav/r1/metrics"
    assert keys.control("r1") == "gravnav/r1/control"
    assert keys.status("r1", "matcher") == "gravnav/r1/status/matcher"
    assert keys.status_all("r1") == "gravnav/r1/status/*"
    assert keys.run_info("r1") == "gravnav/r1/run_info"
    assert keys.everything("r1") == "gravnav/r1/**"
    assert [keys.map_queryable("emag2", w) for w in keys.MAP_QUERYABLES] == [
        "gravnav/map/emag2/info",
        "gravnav/map/emag2/tile",
        "gravnav/map/emag2/point",
    ]
    assert keys.alive("matcher", "pf-1234") == "gravnav/alive/matcher/pf-1234"
    assert keys.alive_all() == "gravnav/alive/**"
    assert keys.parse_alive(keys.alive("map", "m.7:1")) == ("map", "m.7:1")
    assert keys.parse_fix(keys.fix("2024-05-01T12:00", "tercom")) == ("2024-05-01T12:00", "tercom")


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "**", "$x", "a?", "#1", "a b", "tab\t", "new\nline", "@admin", None, 3])
def test_bad_key_chunks_raise_value_error(bad):
    with pytest.raises(ValueError):
        keys.fix("r1", bad)
    with pytest.raises(ValueError):
        keys.truth(bad)
    with pytest.raises(ValueError):
        keys.alive(bad, "1")
    with pytest.raises(ValueError):
        keys.map_queryable(bad, "tile")


def test_reserved_run_ids_and_bad_queryables():
    for run in keys.RESERVED_RUN_IDS:
        with pytest.raises(ValueError, match="reserved"):
            keys.everything(run)
    with pytest.raises(ValueError, match="what must be one of"):
        keys.map_queryable("m", "tiles")
    for bad in ["gravnav/alive/matcher", "gravnav/alive/a/b/c", "other/alive/a/b", "gravnav/alive/a/*"]:
        with pytest.raises(ValueError):
            keys.parse_alive(bad)
    for bad in ["gravnav/r1/fix", "gravnav/r1/fixes/m", "gravnav/map/fix/m"]:
        with pytest.raises(ValueError):
            keys.parse_fix(bad)


# --- sequence numbers ---------------------------------------------------------------


def test_tracker_in_order_gap_late_duplicate():
    tr = SequenceTracker()
    got = [tr.observe("ins", "sim", s) for s in [0, 1, 4, 2, 2, 5]]
    assert got == [Arrival.FIRST, Arrival.IN_ORDER, Arrival.GAP, Arrival.LATE, Arrival.DUPLICATE, Arrival.IN_ORDER]
    s = tr.stats("ins", "sim")
    assert (s.received, s.gaps, s.late, s.duplicates, s.next_expected) == (6, 1, 1, 1, 6)  # 3 still missing
    assert tr.observe("ins", "sim", 3) is Arrival.LATE
    assert tr.gaps == 0 and tr.late == 2 and tr.duplicates == 1 and tr.received == 7


def test_tracker_streams_are_per_kind_and_publisher():
    tr = SequenceTracker(start=0)
    for seq in range(3):
        tr.observe("ins", "sim-a", seq)
        tr.observe("gravity", "sim-a", seq * 2)  # 0, 2, 4: misses 1 and 3
    tr.observe("ins", "sim-b", 2)  # joined late with start=0: 0 and 1 missing
    assert tr.stats("ins", "sim-a").gaps == 0
    assert tr.stats("gravity", "sim-a").gaps == 2
    assert tr.stats("ins", "sim-b").gaps == 2
    assert tr.gaps == 4 and set(tr.streams()) == {("ins", "sim-a"), ("gravity", "sim-a"), ("ins", "sim-b")}
    assert tr.stats("truth", "nobody").received == 0


def test_tracker_baseline_is_the_first_number_by_default():
    tr = SequenceTracker()
    assert tr.observe("fix", "m", 100) is Arrival.FIRST
    assert tr.observe("fix", "m", 99) is Arrival.DUPLICATE  # before the baseline: not a hole
    assert tr.gaps == 0


def test_tracker_end_of_stream_counts_a_lost_tail():
    tr = SequenceTracker(start=0)
    for seq in range(6):
        tr.observe("ins", "sim", seq)
    assert tr.end_of_stream("ins", "sim", 9) == 4
    assert tr.end_of_stream("ins", "sim", 9) == 0
    assert tr.end_of_stream("ins", "sim", 3) == 0
    assert tr.end_of_stream("gravity", "sim", 4) == 5  # nothing received at all
    assert tr.gaps == 9
    assert tr.observe("ins", "sim", 8) is Arrival.LATE and tr.gaps == 8


def test_tracker_forgets_old_holes_beyond_its_budget():
    tr = SequenceTracker(start=0, max_holes=2)
    tr.observe("ins", "s", 0)
    tr.observe("ins", "s", 10)  # 1..9 missing, only 8 and 9 remembered
    assert tr.gaps == 9
    assert tr.observe("ins", "s", 1) is Arrival.DUPLICATE and tr.gaps == 9
    assert tr.observe("ins", "s", 9) is Arrival.LATE and tr.gaps == 8
    tr.observe("ins", "s", 13)  # 11, 12 missing; 8 forgotten
    assert tr.observe("ins", "s", 8) is Arrival.DUPLICATE and tr.gaps == 10
    with pytest.raises(ValueError, match="max_holes"):
        SequenceTracker(max_holes=-1)
    with pytest.raises(ValueError, match="start"):
        SequenceTracker(start=-1)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 40), max_size=80))
def test_tracker_counts_match_set_arithmetic(observed):
    tr = SequenceTracker(start=0)
    for seq in observed:
        tr.observe("gravity", "sim", seq)
    tr.end_of_stream("gravity", "sim", 40)
    seen = set(observed)
    assert tr.gaps == 41 - len(seen)
    assert tr.duplicates == len(observed) - len(seen)
    assert tr.received == len(observed)


def test_tracker_tracks_messages_and_stamper_numbers_them():
    clock = iter(range(1000, 2000)).__next__
    stamp = Stamper(run_id="r1", publisher="sim-1", clock=clock)
    g0 = stamp.make(GravitySample, t_ns=0, anomaly_mgal=1.0)
    i0 = stamp.make(InsSolution, t_ns=0, position=[0, 0], velocity=[0, 0], covariance=np.eye(2))
    g1 = stamp.make(GravitySample, t_ns=1, anomaly_mgal=2.0)
    assert (g0.seq, i0.seq, g1.seq) == (0, 0, 1)
    assert (g0.stamp_ns, i0.stamp_ns, g1.stamp_ns) == (1000, 1001, 1002)
    assert g1.run_id == "r1" and g1.publisher == "sim-1"
    assert stamp.last_seq() == {"gravity": 1, "ins": 0}
    tr = SequenceTracker(start=0)
    assert [tr.track(decode(encode(m))) for m in (g0, i0, g1)] == [Arrival.FIRST, Arrival.FIRST, Arrival.IN_ORDER]
    with pytest.raises(TypeError):
        stamp.make(GravitySample, t_ns=2)  # missing field: the counter does not advance
    assert stamp.make(GravitySample, t_ns=2, anomaly_mgal=0.0).seq == 2
