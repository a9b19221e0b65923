"""Nothing lost, nothing silent: refusals that reach their sender, bounds with the option that
raises them, no internal error or non-finite ``ok`` reply for any input the contract allows,
stale-frame expiry and operator removal. In-process (:class:`FrameService` with a fake clock
and memory stores); the daemon-level faults (snapshot files, disk full, signals) are in
``tests/test_faults.py``."""

from __future__ import annotations

import json
import math
import random

import numpy as np
import pytest

from rfm_server.frames import errors
from rfm_server.protocol import codec
from rfm_server.protocol.handlers import REQUEST_KINDS, SCOPED_KINDS, FrameService, MemoryStore
from rfm_server.service import load_frames_file

from tests.test_protocol import FailingStore, FakeClock, call, define, make, refused, small_tree

# ------------------------------------------------------------------------------ refusals reach their sender

GOOD_SAMPLES = {"t": [2.0], "position": [[2.0, 0.0, 0.0]]}


def _sampled_svc() -> FrameService:
    svc = make()
    r = call(svc, "define", {"v": 1, "op": "define", "client_id": "veh", "frame": {
        "name": "track", "parent": "earth", "motion": {"kind": "sampled", "t": [0.0, 1.0],
                                                       "position": [[0.0, 0, 0], [1.0, 0, 0]]}}})
    assert r.ok, r.reply
    return svc


def _map_bytes(*pairs: tuple[str, object]) -> bytes:
    """A msgpack map written entry by entry, in this order (so ``client_id`` may come first)."""
    return bytes([0x80 | len(pairs)]) + b"".join(
        codec.encode(k) + codec.encode(v) for k, v in pairs)


@pytest.mark.parametrize("case", ["nan-time", "extra-field", "v2", "negative-mu", "garbage-after-id",
                                  "truncated-after-id", "bad-array", "schema-type"])
def test_updates_that_do_not_decode_are_refused_to_their_sender(case):
    svc = _sampled_svc()
    base = {"v": 1, "name": "track", "client_id": "veh", "samples": GOOD_SAMPLES}
    payload = {
        "nan-time": codec.encode({**base, "samples": {"t": [float("nan")], "position": [[0.0, 0, 0]]}}),
        "extra-field": codec.encode({**base, "extra": 1}),
        "v2": codec.encode({**base, "v": 2}),
        "negative-mu": codec.encode({"v": 1, "name": "track", "client_id": "veh",
                                     "motion": {"kind": "kepler", "mu": -1.0, "a": 1.0, "e": 0.0}}),
        "garbage-after-id": _map_bytes(("client_id", "veh"), ("v", 1)) + b"\xc1\xc1 garbage",
        "truncated-after-id": _map_bytes(("client_id", "veh"), ("v", 1), ("name", "track"),
                                         ("samples", GOOD_SAMPLES))[:-7],
        "bad-array": codec.encode({**base, "samples": {"t": {"dtype": "<f8", "shape": [0, 2**64 - 1], "data": b""},
                                                       "position": [[0.0, 0, 0]]}}),
        "schema-type": codec.encode({**base, "name": 42}),
    }[case]
    r = svc.update("rfm/update/veh/track", payload)
    assert not r.ok and r.reply["code"] != errors.InternalError.code, r.reply
    codec.schemas().check("error_reply", r.reply)
    assert r.refused_to == "veh", r.reply  # the key's owner
    assert r.reply.get("field"), r.reply  # the refusal says which field
    # on a key without a frame chunk: refused whatever it holds, told to the key's chunk only
    # (never to a client id read from the payload, which anyone could name)
    r = svc.update("rfm/update/track", payload)
    assert r.reply["code"] == errors.AccessDeniedError.code and r.reply["field"] == "key" and r.refused_to == "track"
    assert svc.tree.frame("track").motion.window == (0.0, 1.0)


@pytest.mark.parametrize("payload", [
    b"\xc1", codec.encode([1, 2]), codec.encode({"v": 1, "client_id": "a b"}),
    codec.encode({"v": 1, "client_id": "x/*"}), codec.encode({"v": 1, "client_id": 7}),
    _map_bytes(("v", 1), ("samples", GOOD_SAMPLES))[:-3],  # broken before any client_id
])
def test_a_refusal_goes_to_the_key_never_to_the_payload(payload):
    """A refusal is told to the key's owner chunk whatever the payload names; on ``P/update``
    itself nothing names the sender, and it goes nowhere (the log has it)."""
    r = _sampled_svc().update("rfm/update", payload)
    assert not r.ok and r.refused_to is None
    assert r.reply["code"] == errors.AccessDeniedError.code
    assert _sampled_svc().update("rfm/update/track", payload).refused_to == "track"
    assert _sampled_svc().update("rfm/update/veh/track", payload).refused_to == "veh"


def _hostile_update(rng: random.Random, cid: str) -> bytes:
    """An update from ``cid`` that must be refused, damaged in one of many ways."""
    good = {"v": 1, "name": "track", "client_id": cid, "samples": {"t": [rng.uniform(2, 9)],
                                                                  "position": [[0.0, 0.0, 0.0]]}}
    k = rng.randrange(12)
    m = dict(good)
    if k == 0:
        m["samples"] = {"t": [rng.choice([math.nan, math.inf, -math.inf])], "position": [[0.0, 0, 0]]}
    elif k == 1:
        m[rng.choice(["extra", "seqq", "Name"])] = rng.choice([1, "x", None])
    elif k == 2:
        m["v"] = rng.choice([0, 2, 1.5, "1", True])
    elif k == 3:
        m.pop("samples")
        m["motion"] = rng.choice([{"kind": "kepler", "mu": -1.0, "a": 1.0, "e": 0.0},
                                  {"kind": "warp"}, {"kind": "fixed", "position": [1, 2]}])
    elif k == 4:
        return _map_bytes(("client_id", cid), ("v", 1)) + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 30)))
    elif k == 5:
        raw = _map_bytes(("client_id", cid), ("v", 1), ("name", "track"), ("samples", good["samples"]))
        return raw[:rng.randrange(len(codec.encode("client_id")) + len(codec.encode(cid)) + 1, len(raw))]
    elif k == 6:
        m["samples"] = {"t": [0.5], "position": [[0.0, 0, 0]]}  # before the last sample
    elif k == 7:
        m["name"] = rng.choice(["moon", "ghost"])  # not its frame / unknown
    elif k == 8:
        m["samples"] = {"t": {"dtype": "<f8", "shape": [rng.choice([0, 1]), 2**64 - 1], "data": b""},
                        "position": [[0.0, 0, 0]]}
    elif k == 9:
        m["samples"] = {"t": [3.0], "position": [[0.0, 0]]}
    elif k == 10:
        m["seq"] = -1
    else:
        m.pop("name")
    return codec.encode(m)


def test_fuzz_of_hostile_updates_no_silent_refusal():
    svc = _sampled_svc()
    rng = random.Random(20261215)
    silent = []
    n = 2000
    for i in range(n):
        cid = rng.choice(["veh", "intruder", "c-" + str(rng.randrange(10**6))])
        payload = _hostile_update(rng, cid)
        r = svc.update(f"rfm/update/{cid}/track", payload)
        assert not r.ok, (i, payload)
        assert r.reply["code"] != errors.InternalError.code, (i, r.reply)
        if r.refused_to != cid:
            silent.append((i, payload, r.reply))
    assert silent == []
    assert svc.tree.frame("track").motion.window == (0.0, 1.0)


# ------------------------------------------------------------------------------ bounded everything


def _deep(depth: int) -> dict:
    d: dict = {}
    for _ in range(depth - 1):
        d = {"a": d}
    return d


def _deep_bytes(depth: int, tail: bytes = b"\x80") -> bytes:
    """msgpack of a map nested ``depth`` deep (built by hand: msgpack's packer stops at 512)."""
    return b"\x81\xa1a" * (depth - 1) + tail


def test_metadata_depth_and_size_are_bounded_with_the_option_named():
    svc = make(limits=codec.Limits(max_metadata_depth=8, max_metadata_bytes=1000))
    assert define(svc, "alice", "ok8", metadata=_deep(8)).ok
    err = refused(define(svc, "alice", "deep9", metadata=_deep(9)), errors.LimitExceededError, "frame.metadata")
    assert "--max-metadata-depth" in err["message"] and "9" in err["message"]
    err = refused(define(svc, "alice", "big", metadata={"blob": "x" * 2000}), errors.LimitExceededError,
                  "frame.metadata")
    assert "--max-metadata-bytes" in err["message"]
    assert "deep9" not in svc.tree and "big" not in svc.tree


@pytest.mark.parametrize("depth", [40, 1000, 100_000])
def test_deep_nesting_is_a_limit_error_never_a_recursion_error(depth):
    svc = make()
    fd = b"\x84\xa4name\xa4deep\xa6parent\xa5earth\xa6motion\x81\xa4kind\xa5fixed\xa8metadata" + _deep_bytes(depth)
    payload = b"\x84\xa1v\x01\xa2op\xa6define\xa9client_id\xa5alice\xa5frame" + fd
    r = svc.request("define", payload, "alice")
    assert not r.ok and r.reply["code"] in (errors.LimitExceededError.code, errors.InvalidMessageError.code), r.reply
    assert "deep" not in svc.tree
    # a listener decoding a frame event that deep gets a refusal too, not a RecursionError
    ev = b"\x86\xa1v\x01\xa5event\xa7defined\xa4name\xa4deep\xa3seq\x01\xa9server_id\xa1s\xa5frame" + fd
    if depth + 3 <= codec.DEFAULT_LIMITS.max_depth:
        assert codec.decode(ev, "frame_definition")["frame"]["name"] == "deep"
    else:
        with pytest.raises((errors.LimitExceededError, errors.InvalidMessageError)):
            codec.decode(ev, "frame_definition")


@pytest.mark.parametrize("shape", [[0, 2**64 - 1], [2**64 - 1, 0], [0, 2**40], [2**32, 2**32], [1, 2**63]])
def test_array_shapes_beyond_the_limits_are_limit_errors(shape):
    arr = {"dtype": "<f8", "shape": shape, "data": b""}
    payload = codec.encode({"v": 1, "target": "moon", "source": "mars", "t": 0.0, "states": arr})
    with pytest.raises(errors.LimitExceededError) as ei:
        codec.decode(payload, "transform_request")
    assert ei.value.field.startswith("states") and "--max-batch" in ei.value.message
    r = make().request("transform", payload)
    assert r.reply["code"] == errors.LimitExceededError.code


def test_samples_cap_defaults_slides_and_is_told_in_the_define_reply():
    svc = make(limits=codec.Limits(max_samples=5))
    r = call(svc, "define", {"v": 1, "op": "define", "client_id": "veh", "frame": {
        "name": "track", "parent": "earth", "motion": {"kind": "sampled", "t": [0.0], "position": [[0.0, 0, 0]]}}})
    assert r.ok and r.reply["frame"]["motion"]["max_samples"] == 5  # the owner is told the cap
    for k in range(1, 10):
        assert svc.update("rfm/update/veh/track", codec.encode({"v": 1, "name": "track", "client_id": "veh", "samples": {
            "t": [float(k)], "position": [[float(k), 0, 0]]}})).ok
    assert svc.tree.frame("track").motion.window == (5.0, 9.0)  # the window slid, as documented
    err = refused(call(svc, "define", {"v": 1, "op": "define", "client_id": "veh", "frame": {
        "name": "big", "parent": "earth", "motion": {"kind": "sampled", "t": [0.0], "position": [[0.0, 0, 0]],
                                                     "max_samples": 6}}}),
                  errors.LimitExceededError, "frame.motion.max_samples")
    assert "--max-samples" in err["message"]
    # a motion update without a cap gets the server's
    assert svc.update("rfm/update/veh/track", codec.encode({"v": 1, "name": "track", "client_id": "veh", "motion": {
        "kind": "sampled", "t": [20.0], "position": [[0.0, 0, 0]]}})).ok
    assert svc.tree.frame("track").motion.max_samples == 5


def test_restored_sampled_frames_without_a_cap_get_the_servers():
    tree = small_tree()
    from rfm_server.frames.motion import SampledMotion

    tree.add("track", "earth", SampledMotion([0.0], [[0.0, 0, 0]]), owner="veh")
    svc = FrameService(tree, "srv", clock=FakeClock(), limits=codec.Limits(max_samples=7))
    assert svc.tree.frame("track").motion.max_samples == 7


def test_frames_per_client_are_bounded():
    svc = make(limits=codec.Limits(max_frames_per_client=2))
    assert define(svc, "alice", "a1").ok and define(svc, "alice", "a2").ok
    err = refused(define(svc, "alice", "a3"), errors.LimitExceededError, "client_id")
    assert "--max-frames-per-client" in err["message"] and "a3" in err["message"]
    assert define(svc, "bob", "b1").ok  # per client
    assert define(svc, "alice", "a2", op="upsert", position=(1.0, 2.0, 3.0)).ok  # replacing is not adding
    r = call(svc, "intermediate", {"v": 1, "op": "create", "client_id": "alice", "parent": "earth", "vehicle": "veh",
                                   "t": 0.0, "position": [7000.0, 0, 0], "velocity": [0, 7.5, 0],
                                   "critical_position": [1024.0] * 3, "critical_velocity": [1.0] * 3})
    refused(r, errors.LimitExceededError, "client_id")
    assert call(svc, "status", {"v": 1}).reply["limits"]["max_frames_per_client"] == 2
    assert call(svc, "define", {"v": 1, "op": "remove", "client_id": "alice", "name": "a1"}).ok
    assert define(svc, "alice", "a3").ok  # room again after a removal
    refused(define(svc, "alice", "a4"), errors.LimitExceededError, "client_id")


def test_frame_counts_stay_right_when_a_define_is_undone():
    store = FailingStore()
    svc = make(store, limits=codec.Limits(max_frames_per_client=2))
    store.failing = False
    assert define(svc, "alice", "a1").ok
    store.failing = True
    refused(define(svc, "alice", "a2"), errors.InternalError)  # undone: not counted
    store.failing = False
    assert define(svc, "alice", "a2").ok
    refused(define(svc, "alice", "a3"), errors.LimitExceededError, "client_id")


# ------------------------------------------------------------------------------ nothing non-finite in an ok reply


def test_states_that_overflow_in_the_target_units_are_refused_not_inf():
    svc = make()
    r = call(svc, "transform", {"v": 1, "target": "earth", "source": "sun", "t": 0.0,
                                "states": np.full((1, 3), 1e308)})  # AU -> km overflows float64
    err = refused(r, errors.LimitExceededError, "states")
    assert "the transformed states overflow float64" in err["message"] and "larger units" in err["message"]
    r = call(svc, "transform", {"v": 1, "target": "earth", "source": "sun", "t": 0.0, "keep_dtype": True,
                                "states": np.full((2, 3), 3e37, dtype=np.float32)})  # float32 overflow
    err = refused(r, errors.LimitExceededError, "states")
    assert "overflow float32" in err["message"] and "without keep_dtype" in err["message"]
    r = call(svc, "transform", {"v": 1, "target": "earth", "source": "sun", "t": 0.0,
                                "states": np.full((2, 3), 3e37, dtype=np.float32)})  # float64 out: fine
    assert r.ok and np.isfinite(r.reply["states"]).all()


def test_intermediate_times_that_overflow_in_the_frame_unit_are_refused():
    tree = small_tree()
    tree.add("slow", "earth", __import__("rfm_server.frames.motion", fromlist=["FixedMotion"]).FixedMotion(),
             "km", "day")
    svc = FrameService(tree, "srv", clock=FakeClock(), store=MemoryStore())
    before = svc.tree.to_dicts()
    r = call(svc, "intermediate", {"v": 1, "op": "create", "client_id": "v", "parent": "slow", "vehicle": "veh",
                                   "t": -1.7e308, "position": [1.0, 0, 0], "velocity": [0, 1.0, 0],
                                   "critical_position": [1024.0] * 3, "critical_velocity": [1.0] * 3})
    assert r.ok or r.reply["code"] != errors.InternalError.code, r.reply
    if r.ok:
        codec.check_finite(r.reply, "reply")
    else:
        assert svc.tree.to_dicts() == before


# ------------------------------------------------------------------------------ fuzz: allowed but extreme inputs

EXTREME = [0.0, -0.0, 1.0, -1.0, 1e308, -1e308, 1.7976931348623157e308, 1e-308, 5e-324, 3.4e38, 1e200, 1e-110,
           1e15, 123456.789]


def _x(rng: random.Random) -> float:
    return rng.choice(EXTREME) * rng.choice([1, 1, -1])


def _vec(rng: random.Random, n: int = 3) -> list[float]:
    return [_x(rng) for _ in range(n)]


def _motion(rng: random.Random) -> dict:
    k = rng.randrange(5)
    if k == 0:
        return {"kind": "fixed", "position": _vec(rng)}
    if k == 1:
        return {"kind": "uniform", "epoch": _x(rng), "position": _vec(rng), "velocity": _vec(rng),
                "angular_velocity": _vec(rng)}
    if k == 2:
        return {"kind": "kepler", "mu": abs(_x(rng)) or 1.0, "a": abs(_x(rng)) or 1.0,
                "e": rng.choice([0.0, 0.5, 0.999999999, 1.0, 1.5, 1e10]), "i": _x(rng), "raan": _x(rng),
                "argp": _x(rng), "mean_anomaly": _x(rng), "epoch": _x(rng)}
    if k == 3:
        n = rng.randrange(1, 4)
        return {"kind": "sampled", "t": sorted({_x(rng) for _ in range(n)}),
                "position": [_vec(rng) for _ in range(len({_x(rng) for _ in range(n)}))],
                "max_extrapolation": abs(_x(rng))}
    return {"kind": rng.choice(["fixed", "uniform"])}


def _states(rng: random.Random) -> np.ndarray:
    width = rng.choice([3, 6, 9])
    n = rng.choice([0, 1, 3])
    vals = [rng.choice(EXTREME) * rng.choice([1, -1]) for _ in range(max(n, 1) * width)]
    arr = np.asarray(vals[: n * width], dtype=np.float64).reshape(n, width)
    if rng.random() < 0.3:
        arr = arr.astype(np.float32)  # may overflow to inf here: refused by the codec, fine
    if n == 1 and rng.random() < 0.3:
        arr = arr[0]
    return arr


def _extreme_requests(rng: random.Random, names: list[str], n: int):
    """(kind, payload) pairs that the contract allows to be sent (valid or not)."""
    for _ in range(n):
        kind = rng.choice(REQUEST_KINDS + ("update",))
        a, b = rng.choice(names), rng.choice(names)
        t = _x(rng)
        if kind == "transform":
            m: dict = {"v": 1, "target": a, "source": b, "t": t}
            if rng.random() < 0.8:
                m["states"] = _states(rng)
            if rng.random() < 0.3:
                m["keep_dtype"] = True
            if rng.random() < 0.3:
                m["order"] = rng.choice([1, 2, 3])
            if rng.random() < 0.3:
                m["want_matrix"] = True
        elif kind == "path":
            m = {"v": 1, "target": a, "source": b}
        elif kind == "list":
            m = {"v": 1, "names_only": rng.random() < 0.5, **({"root": a} if rng.random() < 0.5 else {})}
        elif kind == "status":
            m = {"v": 1}
        elif kind == "kinematics":
            m = {"v": 1, "nav": a, "inertial": b, "t": t, "expressed_in": rng.choice(["nav", "inertial"])}
        elif kind == "intermediate":
            op = rng.choice(["create", "jump", "release"])
            m = {"v": 1, "op": op, "client_id": "fuzz", "t": t, "position": _vec(rng), "velocity": _vec(rng)}
            if op == "create":
                m.update(parent=a, vehicle="fz", critical_position=[abs(_x(rng)) or 1.0] * 3,
                         critical_velocity=[abs(_x(rng)) or 1.0] * 3)
                if rng.random() < 0.3:
                    m.update(epoch=_vec(rng))
            else:
                m["name"] = rng.choice(["fz/if0", "fz/if1", a])
        elif kind == "access":
            m = {"v": 1, "identity": rng.choice(["fuzz", a, "x y", ""])}
        elif kind == "sync":
            m = {"v": 1, "seq": rng.choice([0, 1, 5, -1, 2**40, 2**63 - 1])}
        elif kind == "admin":
            m = {"v": 1, "op": rng.choice(["remove_stale", "remove_stale", "remove"]), "client_id": "fuzz",
                 "name": rng.choice(["fz1", a])}
        elif kind == "define":
            op = rng.choice(["define", "upsert", "redefine", "remove", "remove_stale"])
            name = rng.choice(["fz1", "fz2", "fz3", a])
            m = {"v": 1, "op": op, "client_id": "fuzz"}
            if op in ("define", "upsert"):
                fd = {"name": name, "parent": rng.choice(names + ["fz1"]), "motion": _motion(rng)}
                if rng.random() < 0.3:
                    fd["length_unit"] = rng.choice(["m", "km", "AU", "DU"])
                if rng.random() < 0.2:
                    fd["metadata"] = _deep(rng.choice([2, 31, 33, 60]))
                m["frame"] = fd
            else:
                m["name"] = name
                if op == "redefine":
                    m["motion"] = _motion(rng)
        else:  # update
            name = rng.choice(["fz1", "fz2", a])
            m = {"v": 1, "name": name, "client_id": "fuzz"}
            if rng.random() < 0.5:
                m["samples"] = {"t": [abs(_x(rng))], "position": [_vec(rng)]}
            else:
                m["motion"] = _motion(rng)
            yield kind, name, codec.encode(m)
            continue
        yield kind, None, codec.encode(m)


REPLY_SCHEMAS = {"admin": "define_reply"}


def _nonfinite(x) -> bool:
    try:
        codec.check_finite(x, "reply")
    except errors.LimitExceededError:
        return True
    return False


def _fuzz_extreme(n: int, seed: int) -> dict[int, int]:
    tree = load_frames_file(__import__("rfm_server.__main__", fromlist=["x"]).default_frames_file())
    svc = FrameService(tree, "srv", clock=FakeClock(), store=MemoryStore())
    names = svc.tree.frames()
    server_frames = [d for d in svc.tree.to_dicts() if d["owner"] is None]
    rng = random.Random(seed)
    codes: dict[int, int] = {}
    for i, (kind, name, payload) in enumerate(_extreme_requests(rng, names, n)):
        if kind == "update":
            r = svc.update(f"rfm/update/fuzz/{name}", payload)
        else:
            r = svc.request(kind, payload, "fuzz")  # writes on the fuzzer's own key
        if r.ok:
            codes[0] = codes.get(0, 0) + 1
            if r.reply is not None:
                assert not _nonfinite(r.reply), (i, kind, r.reply)
                # the project's own decoder takes every ok reply back
                codec.decode(codec.encode(r.reply), REPLY_SCHEMAS.get(kind, f"{kind}_reply"))
            for ev in r.events:
                assert not _nonfinite(ev), (i, kind, ev)
                codec.decode(codec.encode(ev), "frame_definition")
        else:
            assert r.reply["code"] != errors.InternalError.code, (i, kind, codec.unpack(payload), r.reply)
            codes[r.reply["code"]] = codes.get(r.reply["code"], 0) + 1
            if kind == "update":
                assert r.refused_to == "fuzz"
    assert [d for d in svc.tree.to_dicts() if d["owner"] is None] == server_frames  # tree unchanged
    svc.tree.transform("earth", "moon", 0.0)  # still answers
    return codes


def test_fuzz_extreme_inputs_on_every_key_no_internal_error():
    codes = _fuzz_extreme(2500, seed=20261215)
    assert codes.get(0, 0) > 100 and len(codes) >= 4, codes  # both accepted and refused inputs exercised


@pytest.mark.slow
def test_fuzz_extreme_inputs_20000():
    for seed in range(4):
        _fuzz_extreme(5000, seed)


# ------------------------------------------------------------------------------ stale frames: expiry and operator removal


def _stale_setup(store=None, expiry_s: float | None = 3600.0):
    clock = FakeClock()
    svc = make(store, clock=clock, stale_expiry_s=expiry_s)
    svc.client_up("alice")
    svc.client_up("bob")
    assert define(svc, "alice", "probe").ok
    assert define(svc, "alice", "probe/cam", parent="probe").ok
    assert define(svc, "bob", "lander").ok
    return svc, clock


def test_stale_frames_expire_after_the_configured_time():
    store = MemoryStore()
    svc, clock = _stale_setup(store)
    svc.client_down("alice")
    clock.t_s += 3599.0
    assert svc.expire_stale().events == []
    clock.t_s += 1.0
    r = svc.expire_stale()
    assert [(e["event"], e["name"]) for e in r.events] == [("removed", "probe/cam"), ("removed", "probe")]
    assert [f["stale_for_s"] for _, ev, f in r.log if ev == "stale_expired"] == [3600.0]
    assert r.persisted and "probe" not in svc.tree and "lander" in svc.tree
    assert "probe" not in [d["name"] for d in store.last["frames"]]
    assert svc.expire_stale().events == []


def test_expiry_waits_for_the_frames_below_and_keeps_fresh_ones():
    svc, clock = _stale_setup()
    assert define(svc, "bob", "probe/bob_cam", parent="probe").ok
    svc.client_down("alice")
    clock.t_s += 7200.0
    r = svc.expire_stale()
    assert [e["name"] for e in r.events] == ["probe/cam"]  # a stale leaf goes
    assert "probe" in svc.tree and r.log  # bob's frame below it is alive: it stays, and the log says why
    svc.client_up("alice")  # back: no longer stale, the clock restarts at the next loss
    svc.client_down("alice")
    clock.t_s += 3599.0
    svc.client_down("bob")
    assert svc.expire_stale().events == []
    clock.t_s += 3600.0
    assert {e["name"] for e in svc.expire_stale().events} == {"probe", "probe/bob_cam", "lander"}


def test_no_expiry_by_default_and_a_bad_expiry_is_refused():
    svc, clock = _stale_setup(expiry_s=None)
    svc.client_down("alice")
    clock.t_s += 1e9
    assert svc.expire_stale().events == [] and "probe" in svc.tree
    for bad in (0, -1.0, math.nan, "1h"):
        with pytest.raises(errors.InvalidMessageError):
            make(stale_expiry_s=bad)


def test_expiry_whose_snapshot_fails_keeps_the_frames_and_retries():
    store = FailingStore()
    store.failing = False
    svc, clock = _stale_setup(store)
    svc.client_down("alice")
    clock.t_s += 4000.0
    store.failing = True
    r = svc.expire_stale()
    assert r.events == [] and "probe" in svc.tree and "probe/cam" in svc.tree and r.log
    store.failing = False
    assert len(svc.expire_stale().events) == 2 and "probe" not in svc.tree


def test_stale_since_survives_a_snapshot():
    store = MemoryStore()
    svc, clock = _stale_setup(store)
    t_down = clock.t_s
    svc.client_down("alice")
    svc.persist()
    snap = store.last
    assert snap["stale_since"] == {"probe": t_down, "probe/cam": t_down}
    from rfm_server.protocol.handlers import tree_from_snapshot

    clock2 = FakeClock(t_down + 3000.0)
    svc2 = FrameService(tree_from_snapshot(snap), "srv-2", clock=clock2, stale_expiry_s=3600.0)
    svc2.start(["bob"], snap["stale_since"])
    clock2.t_s = t_down + 3600.0
    assert {e["name"] for e in svc2.expire_stale().events} == {"probe", "probe/cam"}


def test_an_operator_removes_a_stale_frame_without_the_owners_id():
    store = MemoryStore()
    svc, clock = _stale_setup(store, expiry_s=None)
    req = {"v": 1, "op": "remove_stale", "client_id": "operator", "name": "probe"}
    err = refused(call(svc, "admin", req), errors.NotOwnerError, "name")
    assert "not stale" in err["message"]
    svc.client_down("alice")
    r = call(svc, "admin", req)
    assert r.ok and r.persisted, r.reply
    codec.schemas().check("define_reply", codec.to_wire(r.reply))
    assert [(e["event"], e["name"]) for e in r.events] == [("removed", "probe/cam"), ("removed", "probe")]
    assert "probe" not in svc.tree and "probe" not in [d["name"] for d in store.last["frames"]]
    refused(call(svc, "admin", {**req, "name": "earth"}), errors.NotOwnerError, "name")  # the server's own


def test_operator_removal_refused_over_live_frames_and_undone_on_a_full_disk():
    store = FailingStore()
    store.failing = False
    svc, clock = _stale_setup(store, expiry_s=None)
    assert define(svc, "bob", "probe/bob_cam", parent="probe").ok
    svc.client_down("alice")
    req = {"v": 1, "op": "remove_stale", "client_id": "operator", "name": "probe"}
    err = refused(call(svc, "admin", req), errors.InvalidDefinitionError, "name")
    assert "probe/bob_cam" in err["message"]
    svc.client_down("bob")
    store.failing = True
    seq = svc.seq
    refused(call(svc, "admin", req), errors.InternalError)
    assert "probe" in svc.tree and "probe/bob_cam" in svc.tree and svc.tree.frame("probe").stale and svc.seq == seq


# ------------------------------------------------------------------------------ over the wire


def test_hostile_updates_over_the_wire_each_reach_their_sender(server, session_factory):
    """Every hostile update that names a client gets its error_reply on P/refused/<client_id>."""
    _wire_hostile(server, session_factory, 300)


@pytest.mark.slow
def test_hostile_updates_over_the_wire_5000(server, session_factory):
    _wire_hostile(server, session_factory, 5000)


def _wire_hostile(server, session_factory, n):
    from _wait import Collector

    s = session_factory(server.port)
    ok, r = __import__("tests.test_service", fromlist=["query"]).query(s, "rfm/define/veh", {
        "v": 1, "op": "define", "client_id": "veh", "frame": {
            "name": "track", "parent": "earth", "motion": {"kind": "sampled", "t": [0.0, 1.0],
                                                           "position": [[0.0, 0, 0], [1.0, 0, 0]]}}})
    assert ok, r
    got = Collector()
    sub = s.declare_subscriber("rfm/refused/*", lambda smp: got.append(
        (str(smp.key_expr).rsplit("/", 1)[1], codec.unpack(smp.payload.to_bytes()))))
    try:
        rng = random.Random(7)
        sent = []
        for i in range(n):
            cid = f"fz{i}"
            s.put(f"rfm/update/{cid}/track", _hostile_update(rng, cid))
            sent.append(cid)
        got.wait_for(lambda items: len(items) >= len(sent), 20.0 + n / 100, "a refusal per hostile update")
        items = got.snapshot()
        assert sorted(c for c, _ in items) == sorted(sent)  # none silent, none doubled
        for _, reply in items:
            codec.schemas().check("error_reply", reply)
            assert reply["code"] != errors.InternalError.code and reply.get("field"), reply
    finally:
        sub.undeclare()
    assert server.terminate() == 0


def test_a_second_client_with_a_live_clients_id_is_refused(server, session_factory):
    import zenoh

    from clients.client import connect
    from _wait import Collector

    tokens = Collector()  # the id's liveliness token as the router sees it come and go
    watch = session_factory(server.port).liveliness().declare_subscriber(
        "rfm/alive/twin", lambda smp: tokens.append(smp.kind))
    with connect(server.endpoint, client_id="twin") as first:
        first.define("twin_frame", "earth", {"kind": "fixed", "position": [7000.0, 0, 0]})
        with pytest.raises(errors.InvalidNameError, match="in use by a live session") as ei:
            connect(server.endpoint, client_id="twin")
        assert ei.value.field == "client_id"
        assert first.lookup("earth", "twin_frame", 0.0).path  # the first one is untouched
        assert "twin" in first.status()["clients_alive"]
    tokens.wait_for(lambda k: zenoh.SampleKind.DELETE in k, 10.0, "the first one's token to go")
    watch.undeclare()
    again = connect(server.endpoint, client_id="twin")  # free again
    again.close()


def test_fuzz_over_the_wire_every_key_listener_alive(server, session_factory, client_factory):
    """600 allowed-but-extreme messages on every queryable key and the update channel of a
    real server (20,000 in the slow tier): no code 16, no non-finite ok reply, a listener that
    keeps following, the server's own frames unchanged, the server alive."""
    _wire_fuzz(server, session_factory, client_factory, 600, 424242)


@pytest.mark.slow
def test_fuzz_over_the_wire_20000(server, session_factory, client_factory):
    _wire_fuzz(server, session_factory, client_factory, 20000, 7)


def _wire_fuzz(server, session_factory, client_factory, n, seed):
    from tests.test_service import query

    s = session_factory(server.port)
    watcher = client_factory(server, client_id="fz-watcher")
    ok, before = query(s, "rfm/list", {"v": 1})
    server_frames = [f for f in before["frames"] if f["owner"] is None]
    rng = random.Random(seed)
    codes: dict[int, int] = {}
    with watcher.listener() as tf:
        assert tf.wait_synced(10.0)
        for i, (kind, name, payload) in enumerate(_extreme_requests(rng, before["names"], n)):
            if kind == "update":
                s.put(f"rfm/update/fuzz/{name}", payload)
                continue
            ok, r = query(s, f"rfm/{kind}/fuzz" if kind in SCOPED_KINDS else f"rfm/{kind}", payload)
            if ok:
                assert not _nonfinite(r), (i, kind, r)
                codes[0] = codes.get(0, 0) + 1
            else:
                assert r["code"] != errors.InternalError.code, (i, kind, codec.unpack(payload), r)
                codes[r["code"]] = codes.get(r["code"], 0) + 1
        ok, r = query(s, "rfm/define/fz-end", {"v": 1, "op": "upsert", "client_id": "fz-end", "frame": {
            "name": "fz_end", "parent": "earth", "motion": {"kind": "fixed", "position": [1.0, 2.0, 3.0]}}})
        assert ok, r
        assert tf.wait_for(lambda t: "fz_end" in t, 10.0)  # the listener survived every event
    ok, after = query(s, "rfm/list", {"v": 1})
    assert [f for f in after["frames"] if f["owner"] is None] == server_frames
    ok, st = query(s, "rfm/status", {"v": 1})
    assert ok and "InternalError" not in st["errors"], st["errors"]
    assert codes.get(0, 0) > 100 and len(codes) >= 4, codes
    assert server.terminate() == 0


def test_stale_expiry_in_the_daemon_removes_and_persists(server_factory, agent_factory, client_factory, tmp_path):
    snap = tmp_path / "t.snap"
    srv = server_factory("--snapshot", str(snap), "--stale-expiry-s", "0.5")
    owner = agent_factory(srv, "short-lived")
    owner.call("define", name="lost_probe", parent="earth", motion={"kind": "fixed", "position": [7000.0, 0, 0]})
    watcher = client_factory(srv, client_id="expiry-watcher")
    with watcher.listener() as tf:
        assert tf.wait_for(lambda t: "lost_probe" in t, 10.0)
        owner.kill()
        assert tf.wait_for(lambda t: "lost_probe" not in t, 10.0)  # stale, then removed
    line = json.loads(srv.wait_line(lambda ln: '"stale_expired"' in ln, 10.0))
    assert line["name"] == "lost_probe" and line["stale_for_s"] >= 0.5
    assert srv.terminate() == 0
    from rfm_server.store import FileStore

    assert "lost_probe" not in FileStore(snap).load()[0]


# ------------------------------------------------------------------------------ figures (slow)


class _SnapshotOnly:
    """A file store without its journal: every acknowledgement rewrites the whole snapshot."""

    def __init__(self, path) -> None:
        from rfm_server.store import FileStore

        self._fs = FileStore(path)
        self.where = self._fs.where

    def save(self, data) -> None:
        self._fs.save(data)


@pytest.mark.slow
@pytest.mark.parametrize("n_samples", [0, 100])
def test_ack_cost_at_1000_frames_journal_vs_whole_snapshot(tmp_path, n_samples):
    """Prints the figures of docs/reliability.md (run with -s)."""
    import os
    import statistics
    import time

    from rfm_server.frames.tree import FrameTree
    from rfm_server.store import FileStore

    svc = FrameService(FrameTree("ssb", "AU", "s"), "s", clock=FakeClock())
    for k in range(1000):
        m = ({"kind": "fixed", "position": [1.0, 0, 0]} if not n_samples else
             {"kind": "sampled", "t": [float(i) for i in range(n_samples)],
              "position": [[float(i), 0, 0] for i in range(n_samples)]})
        assert call(svc, "define", {"v": 1, "op": "define", "client_id": "c", "frame": {
            "name": f"f{k}", "parent": "ssb", "motion": m}}).ok
    out = {}
    for label, store in (("whole snapshot", _SnapshotOnly(tmp_path / "a.snap")),
                         ("journal", FileStore(tmp_path / "b.snap"))):
        svc.store = store
        svc.persist()
        ts = []
        for k in range(20):
            t0 = time.perf_counter()
            r = call(svc, "define", {"v": 1, "op": "define", "client_id": "c", "frame": {
                "name": f"new{label[0]}{k}", "parent": "ssb", "motion": {"kind": "fixed"}}})
            ts.append(time.perf_counter() - t0)
            assert r.ok and r.persisted
        out[label] = statistics.median(ts) * 1e3
    size_mb = os.path.getsize(tmp_path / "b.snap") / 1e6
    print(f"\n1000 frames x {n_samples} samples (snapshot {size_mb:.2f} MB): define ack median "
          f"{out['whole snapshot']:.1f} ms with the whole snapshot, {out['journal']:.2f} ms with the journal")
    assert out["journal"] < out["whole snapshot"]


@pytest.mark.parametrize("motion", [
    {"kind": "kepler", "mu": 1.0, "a": 1e200, "e": 0.0},
    {"kind": "kepler", "mu": 1.0, "a": 1e-110, "e": 0.0},
    {"kind": "kepler", "mu": 1e-300, "a": 1e300, "e": 0.5, "mean_anomaly": 1e300},
    {"kind": "uniform", "velocity": [1e308, 1e308, 1e308], "epoch": -1e308},
    {"kind": "fixed", "position": [1.7976931348623157e308, 0.0, 0.0]},
])
def test_pinned_extremes_are_answered_without_internal_error(motion):
    """Pinned examples of the fuzz: each definition is refused cleanly or accepted, and every
    query through it is answered without code 16 and without non-finite values."""
    svc = make()
    r = call(svc, "define", {"v": 1, "op": "define", "client_id": "c", "frame": {
        "name": "x", "parent": "earth", "motion": motion}})
    assert r.ok or r.reply["code"] != errors.InternalError.code, r.reply
    if not r.ok:
        return
    for t in (0.0, 1e10, -1e308):
        for kind, msg in (("transform", {"v": 1, "target": "sun", "source": "x", "t": t, "states": np.ones((1, 6))}),
                          ("transform", {"v": 1, "target": "x", "source": "moon", "t": t}),
                          ("kinematics", {"v": 1, "nav": "x", "inertial": "ssb", "t": t})):
            q = call(svc, kind, msg)
            assert q.reply["code"] != errors.InternalError.code if not q.ok else not _nonfinite(q.reply), q.reply
