"""The wire codec: arrays, limits, refusals, and the compiled schemas against jsonschema."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from jsonschema import Draft202012Validator

from rfm_server.protocol import codec
from rfm_server.frames import errors


@pytest.mark.parametrize("dtype", ["<f8", "<f4"])
@pytest.mark.parametrize("shape", [(3,), (6,), (1, 3), (7, 6), (0, 6), (5, 9)])
def test_array_round_trip(dtype, shape):
    a = np.random.default_rng(0).normal(size=shape).astype(dtype)
    msg = {"v": 1, "target": "a", "source": "b", "t": 1.5, "states": a}
    out = codec.decode(codec.encode(msg), "transform_request")
    assert out["states"].dtype == np.dtype(dtype) and out["states"].shape == shape
    np.testing.assert_array_equal(out["states"], a)


def test_non_contiguous_and_big_endian_arrays_are_sent_little_endian():
    a = np.arange(12.0).reshape(3, 4)[:, :3].astype(">f8")
    w = codec.array_to_wire(a)
    assert w["dtype"] == "<f8"
    np.testing.assert_array_equal(codec.array_from_wire(w), a)


@pytest.mark.parametrize("bad, field", [
    ({"t": math.nan}, "t"),
    ({"t": math.inf}, "t"),
    ({"states": np.array([[0.0, -math.inf, 0.0]])}, "states"),
])
def test_non_finite_refused_naming_field(bad, field):
    msg = {"v": 1, "target": "a", "source": "b", "t": 0.0, **bad}
    with pytest.raises(errors.InvalidMessageError) as ei:
        codec.decode(codec.encode(msg), "transform_request")
    assert ei.value.field == field


def test_nan_deep_in_a_definition_refused():
    msg = {"v": 1, "op": "define", "client_id": "c", "frame": {
        "name": "x", "parent": "y", "motion": {"kind": "fixed", "position": [0.0, math.nan, 0.0]}}}
    with pytest.raises(errors.InvalidMessageError) as ei:
        codec.decode(codec.encode(msg), "define_request")
    assert ei.value.field == "frame.motion.position[1]"


@pytest.mark.parametrize("arr, field", [
    ({"dtype": "<i4", "shape": [1, 3], "data": b"\0" * 12}, "states.dtype"),
    ({"dtype": ">f8", "shape": [1, 3], "data": b"\0" * 24}, "states.dtype"),
    ({"dtype": "<f8", "shape": [1, 3], "data": b"\0" * 23}, "states.data"),
    ({"dtype": "<f8", "shape": [1, 3], "data": "text"}, "states.data"),
    ({"dtype": "<f8", "shape": [1, -3], "data": b""}, "states.shape[1]"),
    ({"dtype": "<f8", "shape": [1, 3, 1], "data": b"\0" * 24}, "states.shape"),
])
def test_bad_arrays_refused(arr, field):
    msg = {"v": 1, "target": "a", "source": "b", "t": 0.0, "states": arr}
    with pytest.raises(errors.InvalidMessageError) as ei:
        codec.decode(codec.encode(msg), "transform_request")
    assert ei.value.field == field


def test_oversize_batch_is_limit_exceeded():
    lim = codec.Limits(max_batch=10)
    msg = {"v": 1, "target": "a", "source": "b", "t": 0.0, "states": np.zeros((11, 3))}
    with pytest.raises(errors.LimitExceededError) as ei:
        codec.decode(codec.encode(msg), "transform_request", lim)
    assert ei.value.field == "states" and "10" in ei.value.message
    with pytest.raises(errors.LimitExceededError):
        codec.decode(b"\x90" * 100, "status_request", codec.Limits(max_message_bytes=50))


@pytest.mark.parametrize("raw", [b"\xc1", b"\x92\x01", b"\x81\x01\x02", b"\xd9\x05ab", codec.encode({"v": 1}) + b"\x00"])
def test_malformed_msgpack(raw):
    with pytest.raises(errors.InvalidMessageError) as ei:
        codec.decode(raw, "status_request")
    assert ei.value.field in ("<payload>", "<message>")


def test_empty_payload_is_a_bare_request():
    assert codec.decode(b"", "status_request") == {"v": 1}
    with pytest.raises(errors.InvalidMessageError):
        codec.decode(b"", "transform_request")


def test_errors_round_trip_every_code():
    for code, cls in errors.CODES.items():
        exc = cls(f"message {code}", field="x.y")
        wire = codec.error_to_wire(exc)
        codec.schemas().check("error_reply", wire)
        back = codec.error_from_wire(codec.encode(wire))
        assert type(back) is cls and back.message == exc.message and back.field == "x.y"
    # zenoh's own timeout payload is a transport failure, not a statement about the frames
    assert type(codec.error_from_wire(b"Timeout")) is errors.RequestTimeoutError
    internal = codec.error_to_wire(RuntimeError("boom"))
    assert internal["code"] == errors.InternalError.code and "boom" in internal["message"]


# ------------------------------------------------------ compiled schemas == jsonschema

SCHEMAS = codec.schemas()
REGISTRY = SCHEMAS.registry()
VALIDATORS = {n: Draft202012Validator(d, registry=REGISTRY) for n, d in SCHEMAS.by_name.items() if n != "common"}

names = st.sampled_from(["earth", "a/b", "x*", "", "a//b", " ", "mars", "é", "m" * 201])
numbers = st.one_of(st.floats(allow_nan=False, allow_infinity=False), st.integers(-5, 5), st.booleans())
leaf = st.one_of(st.none(), numbers, names, st.binary(max_size=8))
json_like = st.recursive(leaf, lambda ch: st.one_of(st.lists(ch, max_size=5),
                                                    st.dictionaries(st.sampled_from(
                                                        ["v", "kind", "position", "name", "parent", "motion", "t",
                                                         "op", "client_id", "frame", "states", "x"]), ch, max_size=6)),
                         max_leaves=25)

TEMPLATES = {
    "transform_request": {"v": 1, "target": "earth", "source": "moon", "t": 0.0,
                          "states": {"dtype": "<f8", "shape": [1, 3], "data": b"\0" * 24}},
    "define_request": {"v": 1, "op": "define", "client_id": "c", "frame": {
        "name": "x", "parent": "earth", "motion": {"kind": "uniform", "position": [1, 2, 3], "velocity": [0, 0, 1]},
        "length_unit": "km"}},
    "frame_update": {"v": 1, "name": "x", "client_id": "c", "samples": {"t": [0.0], "position": [[0, 0, 0]]}},
    "list_request": {"v": 1, "root": "earth"},
    "path_request": {"v": 1, "target": "a", "source": "b"},
    "status_reply": {"v": 1, "server_id": "s", "frame_count": 1, "clients_alive": [], "requests_served": {},
                     "errors": {}, "latency_us": {"transform": {"p50": 1.0}}},
}


def _mutate(draw, obj):
    """A message near a valid one: replace, delete or add one field somewhere."""
    if isinstance(obj, dict) and obj:
        key = draw(st.sampled_from(sorted(obj)))
        action = draw(st.sampled_from(["replace", "delete", "recurse", "add"]))
        out = dict(obj)
        if action == "delete":
            del out[key]
        elif action == "replace":
            out[key] = draw(json_like)
        elif action == "add":
            out[draw(st.sampled_from(["extra", "v", "kind", "op"]))] = draw(json_like)
        else:
            out[key] = _mutate(draw, obj[key])
        return out
    if isinstance(obj, list) and obj:
        i = draw(st.integers(0, len(obj) - 1))
        out = list(obj)
        if draw(st.booleans()):
            out[i] = draw(json_like)
        else:
            del out[i]
        return out
    return draw(json_like)


@st.composite
def near_valid(draw):
    name = draw(st.sampled_from(sorted(TEMPLATES)))
    msg = TEMPLATES[name]
    for _ in range(draw(st.integers(0, 3))):
        msg = _mutate(draw, msg)
    return name, msg


def _two_tiers(strategy_args, default_examples, slow_examples, pinned=()):
    """One property check as two tests: ``default_examples`` in the default tier and
    ``slow_examples`` (the thorough count) in the slow tier, which CI runs too; the pinned
    ``@example`` regressions run in both."""

    def wrap(check):
        def build(n):
            test = given(*strategy_args)(check)
            for case in pinned:
                test = example(case)(test)
            return settings(max_examples=n, deadline=None)(test)

        return build(default_examples), pytest.mark.slow(build(slow_examples))

    return wrap


def _compiled_validator_agrees_with_jsonschema(case):
    name, msg = case
    expected = VALIDATORS[name].is_valid(msg)
    assert SCHEMAS.is_valid(name, msg) == expected
    if name in SCHEMAS.fast_valid:  # the specialised fast path of the hot messages, too
        assert SCHEMAS.fast_valid[name](msg) == expected


test_compiled_validator_agrees_with_jsonschema, test_compiled_validator_agrees_with_jsonschema_thorough = (
    _two_tiers((near_valid(),), 200, 800, pinned=[
        ("transform_request", {"v": 1.0, "target": "earth", "source": "moon", "t": 0}),
        ("transform_request", {"v": True, "target": "earth", "source": "moon", "t": 0}),
    ])(_compiled_validator_agrees_with_jsonschema))


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(VALIDATORS)), json_like)
def test_compiled_validator_agrees_on_arbitrary_values(name, msg):
    expected = VALIDATORS[name].is_valid(msg)
    assert SCHEMAS.is_valid(name, msg) == expected
    if name in SCHEMAS.fast_valid:
        assert SCHEMAS.fast_valid[name](msg) == expected


def test_fast_path_is_installed_for_the_shipped_schemas():
    # a schema change (other than annotations) disables it until _FAST_FINGERPRINT is updated
    # with the fast path's checks reviewed against the new schema
    assert sorted(SCHEMAS.fast_valid) == ["transform_reply", "transform_request"]
    # the sample messages' fast decoders (tests/test_flow.py checks them against the general path)
    assert sorted(SCHEMAS.fast) == ["frame_definition", "frame_update", "frame_update_batch", "transform_reply",
                                   "transform_request"]


_REPLY_ARR = {"dtype": "<f8", "shape": [1, 6], "data": b"\0" * 48}
FAST_TEMPLATES = {
    "transform_request": {"v": 1, "target": "earth", "source": "moon", "t": 0.5, "order": 2, "want_matrix": True,
                          "keep_dtype": False, "states": {"dtype": "<f4", "shape": [2, 3], "data": b"\0" * 24}},
    "transform_reply": {"v": 1, "target": "earth", "source": "moon", "t": 0.0, "path": ["moon", "earth"],
                        "stale": ["moon"], "topology_version": 3, "states": _REPLY_ARR,
                        "matrix": {"dtype": "<f8", "shape": [6, 6], "data": b"\0" * 288},
                        "offset": {"dtype": "<f8", "shape": [6], "data": b"\0" * 48}},
}
_arr_like = st.fixed_dictionaries({"dtype": st.sampled_from(["<f8", "<f4", "<i4", 1]),
                                   "shape": st.lists(st.one_of(st.integers(-1, 3), st.floats(-1, 3), st.booleans()),
                                                     max_size=3),
                                   "data": st.one_of(st.binary(max_size=72), st.text(max_size=3), st.none())})
fast_values = st.one_of(json_like, _arr_like, st.lists(names, max_size=3), st.sampled_from(
    [1, 1.0, 2, 3.0, 0, -1, True, False, 4, 2.5, math.nan, math.inf, -0.0, 3]))


GENERAL = codec.SchemaSet()
GENERAL.fast.clear()  # the general path only


@st.composite
def near_valid_fast(draw):
    name = draw(st.sampled_from(sorted(FAST_TEMPLATES)))
    msg = dict(FAST_TEMPLATES[name])
    for _ in range(draw(st.integers(0, 3))):
        key = draw(st.sampled_from(sorted(msg) + ["extra", "order", "v"]))
        action = draw(st.sampled_from(["replace", "delete", "mutate"]))
        if action == "delete":
            msg.pop(key, None)
        elif action == "replace" or key not in msg:
            msg[key] = draw(fast_values)
        else:
            msg[key] = _mutate(draw, msg[key])
    return name, msg


def _fast_path_agrees_with_jsonschema_and_the_general_decoder(case):
    """The fast validator == jsonschema; the fast decode == the general decode (result or error)."""
    name, msg = case
    expected = VALIDATORS[name].is_valid(msg)
    assert SCHEMAS.fast_valid[name](msg) == expected == SCHEMAS.is_valid(name, msg)
    try:
        raw = codec.encode(msg)
    except (TypeError, ValueError, OverflowError):
        return
    general = GENERAL

    def run(ss):
        try:
            return "ok", codec.decode(raw, name, schema_set=ss)
        except errors.FrameError as exc:
            return type(exc), exc.message, getattr(exc, "field", None)

    a, b = run(SCHEMAS), run(general)
    if a[0] == "ok" and b[0] == "ok":
        assert a[1].keys() == b[1].keys() and list(a[1]) == list(b[1])
        for k in a[1]:
            if isinstance(b[1][k], np.ndarray):
                assert a[1][k].dtype == b[1][k].dtype and a[1][k].shape == b[1][k].shape
                assert a[1][k].tobytes() == b[1][k].tobytes()
            else:
                assert type(a[1][k]) is type(b[1][k]) and a[1][k] == b[1][k]
    else:
        assert a == b


(test_fast_path_agrees_with_jsonschema_and_the_general_decoder,
 test_fast_path_agrees_with_jsonschema_and_the_general_decoder_thorough) = _two_tiers(
    (near_valid_fast(),), 300, 1500, pinned=[
        ("transform_request", {"v": 1, "target": "a\n", "source": "b", "t": 0}),
        ("transform_request", {"v": 1, "target": "a", "source": "b", "t": 0, "order": 2.0}),
        ("transform_request", {"v": 1, "target": "a", "source": "b", "t": 0, "order": True}),
        ("transform_reply", {"v": 1, "target": "a", "source": "b", "t": 0, "path": [], "stale": [],
                             "topology_version": 2.0}),
    ])(_fast_path_agrees_with_jsonschema_and_the_general_decoder)


def test_templates_are_valid():
    for name, msg in TEMPLATES.items():
        assert SCHEMAS.is_valid(name, msg) and VALIDATORS[name].is_valid(msg), name


def test_unknown_schema_keyword_is_refused(tmp_path):
    import json
    import shutil

    for p in codec.schema_dir().glob("*.json"):
        shutil.copy(p, tmp_path / p.name)
    doc = json.loads((tmp_path / "status_request.json").read_text())
    doc["properties"]["x"] = {"uniqueItems": True}
    (tmp_path / "status_request.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="uniqueItems"):
        codec.SchemaSet(tmp_path)


@pytest.mark.parametrize("dtype", ["<f8", "<f4"])
@pytest.mark.parametrize("rows", [1, 10, 11, 1000])  # 6 x 10 = 60 values: memoryview check; above: numpy
def test_non_finite_refused_in_small_and_large_arrays(dtype, rows):
    for bad in (math.nan, math.inf, -math.inf):
        x = np.zeros((rows, 6), dtype=dtype)
        x[rows - 1, 5] = bad
        with pytest.raises(errors.InvalidMessageError, match=r"non-finite value at index \[%d, 5\]" % (rows - 1)):
            codec.decode(codec.encode({"v": 1, "target": "a", "source": "b", "t": 0.0, "states": x}), "transform_request")
    ok = codec.decode(codec.encode({"v": 1, "target": "a", "source": "b", "t": 0.0,
                                    "states": np.ones((rows, 6), dtype=dtype)}), "transform_request")
    assert ok["states"].dtype == np.dtype(dtype) and ok["states"].shape == (rows, 6)
