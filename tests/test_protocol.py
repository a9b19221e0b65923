"""The protocol's rules in-process: :class:`rfm_server.protocol.handlers.FrameService` with a
fake clock and memory or failing snapshot stores; no network, no files, no threads."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from rfm_server.frames import errors
from rfm_server.frames.motion import FixedMotion
from rfm_server.frames.tree import FrameTree
from rfm_server.protocol import codec
from rfm_server.protocol.handlers import SCOPED_KINDS, UNENFORCED_ACTIONS, FrameService, MemoryStore, Result, tree_from_snapshot

from tests.conftest import REPO, child_env


class FakeClock:
    """Wall-clock seconds that move only when told."""

    def __init__(self, t_s: float = 1_000_000.0) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


class FailingStore:
    """A snapshot store whose disk is full while ``failing`` is set."""

    where = "/full/disk/tree.snap"

    def __init__(self) -> None:
        self.failing = True
        self.saved: list[dict] = []

    def save(self, data: dict) -> None:
        if self.failing:
            raise OSError(28, "No space left on device")
        self.saved.append(data)


def small_tree() -> FrameTree:
    """ssb -> sun -> earth (km) -> moon, sun -> mars; earth -> earth_fixed (server's frames)."""
    tree = FrameTree("ssb", "AU", "s")
    tree.add("sun", "ssb", FixedMotion([0.001, 0.0, 0.0]))
    tree.add("earth", "sun", FixedMotion([1.0, 0.0, 0.0]), "km", "s")
    tree.add("moon", "earth", FixedMotion([384400.0, 0.0, 0.0]))
    tree.add("earth_fixed", "earth", FixedMotion([0.0, 0.0, 0.0], [np.cos(0.2), 0.0, 0.0, np.sin(0.2)]))
    tree.add("mars", "sun", FixedMotion([1.5, 0.0, 0.0]))
    return tree


def make(store=None, **kw) -> FrameService:
    return FrameService(small_tree(), "srv-1", clock=kw.pop("clock", FakeClock()), store=store, **kw)


OWN = object()  # a write on the key of the client its message names


def call(svc: FrameService, kind: str, msg, owner=OWN) -> Result:
    """A request as the daemon hands it over: encoded bytes, decoded and validated first; a write
    kind on ``P/<kind>/<owner>`` (by default the message's own client's key; None: the unscoped
    key ``P/<kind>``)."""
    if owner is OWN:
        owner = msg.get("client_id") if isinstance(msg, dict) and kind in SCOPED_KINDS else None
    return svc.request(kind, msg if isinstance(msg, (bytes, bytearray)) else codec.encode(msg), owner)


def upd(svc: FrameService, msg, key: str | None = None) -> Result:
    """An update put on ``key``, by default the client's own ``rfm/update/<client_id>/<name>``."""
    if key is None:
        key = f"rfm/update/{msg['client_id']}/{msg['name']}"
    return svc.update(key, msg if isinstance(msg, (bytes, bytearray)) else codec.encode(msg))


def define(svc: FrameService, cid: str, name: str, parent: str = "earth", position=(7000.0, 0.0, 0.0),
           op: str = "define", **frame) -> Result:
    fd = {"name": name, "parent": parent, "motion": {"kind": "fixed", "position": list(position)}, **frame}
    return call(svc, "define", {"v": 1, "op": op, "client_id": cid, "frame": fd})


def refused(result: Result, exc: type[errors.FrameError], field: str | None = None) -> dict:
    """The result is a refusal of class ``exc`` (and ``field``); returns its error_reply."""
    assert not result.ok, result.reply
    assert type(result.error) is exc, (result.error, result.reply)
    codec.schemas().check("error_reply", result.reply)
    assert result.reply["code"] == exc.code and result.reply["name"] == exc.__name__
    if field is not None:
        assert result.reply["field"] == field, result.reply
    assert not result.events
    return result.reply


def position_in(svc: FrameService, target: str, source: str) -> list[float]:
    return svc.tree.transform_states(target, source, 0.0, np.zeros(3)).tolist()


# ------------------------------------------------------------------------------ the layer


def test_protocol_imports_no_zenoh():
    code = ("import sys, rfm_server.protocol.handlers, rfm_server.protocol.intermediate, "
            "rfm_server.protocol.kinematics, rfm_server.protocol.codec; "
            "print(sorted(m for m in sys.modules if m == 'zenoh' or m.startswith('zenoh.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env=child_env(), cwd=str(REPO))
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_unknown_stale_policy_is_refused_with_its_field():
    with pytest.raises(errors.InvalidMessageError) as ei:
        make(stale_policy="ignore")
    assert ei.value.field == "stale_policy"


# ------------------------------------------------------------------------------ define


def test_define_new_frame_persists_then_publishes():
    store = MemoryStore()
    svc = make(store)
    svc.alive.add("alice")
    r = define(svc, "alice", "probe")
    assert r.ok and r.persisted
    codec.schemas().check("define_reply", r.reply)
    assert r.reply["frame"]["owner"] == "alice" and r.reply["frame"]["length_unit"] == "km"
    assert r.reply["persisted"] is True
    [ev] = r.events
    codec.schemas().check("frame_definition", codec.to_wire(ev))
    assert (ev["event"], ev["name"], ev["seq"], ev["server_id"]) == ("defined", "probe", 1, "srv-1")
    assert "probe" in [d["name"] for d in store.last["frames"]]
    assert store.last["saved_at"] == 1_000_000.0
    assert not [rec for rec in r.log if rec[1] == "no_liveliness_token"]


def test_define_without_a_token_is_accepted_with_a_warning():
    svc = make()
    r = define(svc, "ghost", "probe")
    assert r.ok and r.reply["persisted"] is False and not r.persisted
    assert [rec[2]["client_id"] for rec in r.log if rec[1] == "no_liveliness_token"] == ["ghost"]


def test_same_definition_again_is_idempotent():
    store = MemoryStore()
    svc = make(store)
    define(svc, "alice", "probe")
    writes, seq, topo = len(store.saved), svc.seq, svc.tree.topology_version
    r = define(svc, "alice", "probe")
    assert r.ok and r.events == [] and r.reply["frame"]["owner"] == "alice"
    assert (len(store.saved), svc.seq, svc.tree.topology_version) == (writes, seq, topo)
    # ... and makes a stale frame fresh again
    svc.client_down("alice")
    r = define(svc, "alice", "probe", op="upsert")
    assert r.ok and [e["event"] for e in r.events] == ["fresh"] and not svc.tree.frame("probe").stale


def test_duplicate_define_is_refused():
    svc = make()
    define(svc, "alice", "probe")
    msg = refused(define(svc, "bob", "probe"), errors.DuplicateFrameError, "frame.name")
    assert "alice" in msg["message"] and "upsert" in msg["message"]
    # a different definition by the owner itself needs redefine or upsert
    refused(define(svc, "alice", "probe", position=(1.0, 2.0, 3.0)), errors.DuplicateFrameError, "frame.name")
    refused(define(svc, "alice", "moon"), errors.DuplicateFrameError)


def test_upsert_defines_replaces_and_checks_the_owner():
    svc = make()
    r = define(svc, "alice", "probe", op="upsert")
    assert r.ok and r.events[0]["event"] == "defined"
    r = define(svc, "alice", "probe", parent="moon", position=(1.0, 0.0, 0.0), op="upsert", metadata={"k": 1})
    assert r.ok and r.events[0]["event"] == "redefined"
    assert r.reply["frame"]["parent"] == "moon" and r.reply["frame"]["metadata"] == {"k": 1}
    assert position_in(svc, "moon", "probe") == [1.0, 0.0, 0.0]
    msg = refused(define(svc, "bob", "probe", op="upsert"), errors.NotOwnerError, "client_id")
    assert "'bob'" in msg["message"] and "'alice'" in msg["message"]
    msg = refused(define(svc, "bob", "earth", op="upsert"), errors.NotOwnerError, "client_id")
    assert "server configuration" in msg["message"]


def test_redefine_motion_and_parent():
    svc = make()
    define(svc, "alice", "probe")
    r = call(svc, "define", {"v": 1, "op": "redefine", "client_id": "alice", "name": "probe",
                             "motion": {"kind": "fixed", "position": [8000.0, 0.0, 0.0]}})
    assert r.ok and r.events[0]["event"] == "redefined" and r.events[0]["frame"]["parent"] == "earth"
    assert position_in(svc, "earth", "probe") == [8000.0, 0.0, 0.0]
    before = position_in(svc, "sun", "probe")
    r = call(svc, "define", {"v": 1, "op": "redefine", "client_id": "alice", "name": "probe", "parent": "moon"})
    assert r.ok and r.reply["frame"]["parent"] == "moon"
    np.testing.assert_allclose(position_in(svc, "sun", "probe"), before, rtol=1e-15)  # kept in space
    refused(call(svc, "define", {"v": 1, "op": "redefine", "client_id": "alice", "name": "probe"}),
            errors.InvalidMessageError, "motion")
    refused(call(svc, "define", {"v": 1, "op": "redefine", "client_id": "bob", "name": "probe",
                                 "motion": {"kind": "fixed"}}), errors.NotOwnerError, "client_id")
    refused(call(svc, "define", {"v": 1, "op": "redefine", "client_id": "c", "name": "earth", "parent": "moon",
                                 "motion": {"kind": "fixed"}}), errors.NotOwnerError, "client_id")


def test_cycle_and_unknown_parent_are_refused():
    svc = make()
    define(svc, "c", "a")
    define(svc, "c", "b", parent="a")
    refused(call(svc, "define", {"v": 1, "op": "redefine", "client_id": "c", "name": "a", "parent": "b",
                                 "motion": {"kind": "fixed"}}), errors.CycleError)
    msg = refused(define(svc, "c", "x", parent="atlantis"), errors.UnknownFrameError)
    assert "atlantis" in msg["message"]
    assert svc.tree.frame("a").parent == "earth"


def test_remove_and_its_refusals():
    svc = make()
    define(svc, "alice", "probe")
    define(svc, "alice", "mast", parent="probe")
    refused(call(svc, "define", {"v": 1, "op": "remove", "client_id": "bob", "name": "mast"}),
            errors.NotOwnerError, "client_id")
    refused(call(svc, "define", {"v": 1, "op": "remove", "client_id": "alice", "name": "earth"}), errors.NotOwnerError)
    msg = refused(call(svc, "define", {"v": 1, "op": "remove", "client_id": "alice", "name": "probe"}),
                  errors.InvalidDefinitionError)
    assert "mast" in msg["message"]
    r = call(svc, "define", {"v": 1, "op": "remove", "client_id": "alice", "name": "mast"})
    assert r.ok and r.reply["frame"] is None
    assert [(e["event"], e["frame"]) for e in r.events] == [("removed", None)]
    refused(call(svc, "path", {"v": 1, "target": "sun", "source": "mast"}), errors.UnknownFrameError)


def test_events_carry_increasing_seq():
    svc = make()
    seqs = []
    for i in range(4):
        seqs += [e["seq"] for e in define(svc, "c", f"f{i}").events]
    seqs += [e["seq"] for e in svc.client_down("c").events]
    seqs += [e["seq"] for e in svc.client_up("c").events]
    assert seqs == list(range(1, 13))
    assert call(svc, "list", {"v": 1, "names_only": True}).reply["seq"] == 12


# ------------------------------------------------------------------------------ persistence failure


def _tree_state(svc: FrameService) -> list[dict]:
    return [dict(d, stale=svc.tree.frame(d["name"]).stale) for d in svc.tree.to_dicts()]


@pytest.mark.parametrize("change", ["define", "upsert", "redefine-motion", "redefine-parent", "remove"])
def test_persist_failure_undoes_the_change_and_names_the_snapshot(change):
    store = FailingStore()
    svc = make(store)
    store.failing = False
    define(svc, "alice", "probe")
    define(svc, "bob", "child", parent="probe")  # another owner's frame below alice's
    svc.client_down("bob")  # stale flags must come back too
    before, seq = _tree_state(svc), svc.seq
    store.failing = True
    msg = {
        "define": {"v": 1, "op": "define", "client_id": "alice",
                   "frame": {"name": "new", "parent": "earth", "motion": {"kind": "fixed"}}},
        "upsert": {"v": 1, "op": "upsert", "client_id": "alice",
                   "frame": {"name": "probe", "parent": "moon", "motion": {"kind": "fixed"}, "metadata": {"a": 1}}},
        "redefine-motion": {"v": 1, "op": "redefine", "client_id": "alice", "name": "probe",
                            "motion": {"kind": "fixed", "position": [1.0, 2.0, 3.0]}},
        "redefine-parent": {"v": 1, "op": "redefine", "client_id": "alice", "name": "probe", "parent": "mars"},
        "remove": {"v": 1, "op": "remove", "client_id": "bob", "name": "child"},
    }[change]
    r = call(svc, "define", msg)
    err = refused(r, errors.InternalError)
    assert "/full/disk/tree.snap" in err["message"] and "undone" in err["message"]
    assert _tree_state(svc) == before and svc.seq == seq
    assert position_in(svc, "earth", "child") == [14000.0, 0.0, 0.0]
    # the disk is back: the same request is accepted and written
    store.failing = False
    assert call(svc, "define", msg).ok and store.saved


# ------------------------------------------------------------------------------ transform, path, list, status


def test_transform_states_matrix_and_refusals():
    svc = make()
    r = call(svc, "transform", {"v": 1, "target": "earth", "source": "moon", "t": 0.0, "states": np.ones((4, 3))})
    assert r.ok and r.reply["path"] == ["moon", "earth"] and r.reply["stale"] == []
    np.testing.assert_array_equal(r.reply["states"], np.ones((4, 3)) + [384400.0, 0.0, 0.0])
    assert "matrix" not in r.reply
    r = call(svc, "transform", {"v": 1, "target": "sun", "source": "moon", "t": 10.0})
    assert r.ok and r.reply["matrix"].shape == (6, 6)  # order 2 by default
    refused(call(svc, "transform", {"v": 1, "target": "sun", "source": "moon", "t": 0.0, "states": np.ones((2, 5))}),
            errors.InvalidMessageError, "states")
    refused(call(svc, "transform", {"v": 1, "target": "sun", "source": "moon", "t": 0.0, "states": np.ones((2, 6)),
                                    "order": 1}), errors.InvalidMessageError, "order")


def test_path_and_list():
    svc = make()
    r = call(svc, "path", {"v": 1, "target": "moon", "source": "mars"})
    assert r.reply["path"] == ["mars", "sun", "earth", "moon"]
    r = call(svc, "list", {"v": 1, "root": "earth", "names_only": True})
    assert r.reply["names"] == ["earth", "earth_fixed", "moon"] and "frames" not in r.reply
    r = call(svc, "list", {"v": 1})
    codec.schemas().check("list_reply", codec.to_wire(r.reply))
    assert r.reply["frames"][0]["parent"] is None and r.reply["server_id"] == "srv-1"
    refused(call(svc, "list", {"v": 1, "root": "ghost"}), errors.UnknownFrameError)


def test_status_counts_and_fake_clock():
    clock = FakeClock()
    svc = make(MemoryStore(), clock=clock)
    call(svc, "transform", {"v": 1, "target": "sun", "source": "nowhere", "t": 0.0})
    call(svc, "transform", b"\xc1")
    clock.t_s += 42.5
    svc.stats.served("transform", 12.0)
    r = call(svc, "status", b"")  # a bare query is a status request
    codec.schemas().check("status_reply", r.reply)
    st = r.reply
    assert st["uptime_s"] == 42.5 and st["snapshot"] == "<memory>" and st["frame_count"] == 6
    assert st["errors"] == {"UnknownFrameError": 1, "InvalidMessageError": 1}
    assert st["requests_served"] == {"transform": 1} and st["latency_us"]["transform"]["p50"] == 12.0


BAD = [
    # (kind, message, error class, field or None, text the message must contain)
    ("transform", b"\x93\x01", errors.InvalidMessageError, "<payload>", "msgpack"),
    ("transform", {"v": 1, "target": "sun", "t": 0.0}, errors.InvalidMessageError, "<message>", "'source'"),
    ("transform", {"v": 1, "target": "sun", "source": 5, "t": 0.0}, errors.InvalidMessageError, "source", "string"),
    ("transform", {"v": 1, "target": "sun", "source": "moon", "t": float("nan")}, errors.InvalidMessageError, "t", "nan"),
    ("transform", {"v": 1, "target": "sun", "source": "moon", "t": 0.0, "states": np.array([[0.0, np.inf, 0.0]])},
     errors.InvalidMessageError, "states", "non-finite"),
    ("transform", {"v": 1, "target": "sun", "source": "vulcan", "t": 0.0}, errors.UnknownFrameError, None, "vulcan"),
    ("transform", {"v": 1, "target": "sun/*", "source": "moon", "t": 0.0}, errors.InvalidMessageError, "target", "sun/*"),
    ("transform", {"v": 1, "target": "sun", "source": "moon", "t": 0.0, "states": np.zeros((1001, 3))},
     errors.LimitExceededError, "states", "1000"),
    ("define", {"v": 1, "op": "redefine", "client_id": "c", "name": "earth", "parent": "moon",
                "motion": {"kind": "fixed"}}, errors.NotOwnerError, "client_id", "earth"),
    ("define", {"v": 1, "op": "define", "client_id": "c", "frame": {
        "name": "q", "parent": "earth", "motion": {"kind": "fixed", "orientation": [0, 0, 0, 0]}}},
     errors.InvalidDefinitionError, None, "orientation"),
    ("define", {"v": 1, "op": "define", "client_id": "c", "frame": {
        "name": "bad*name", "parent": "earth", "motion": {"kind": "fixed"}}}, errors.InvalidMessageError, "frame.name", ""),
    ("define", {"v": 1, "op": "explode", "client_id": "c", "name": "earth"}, errors.InvalidMessageError, "op", ""),
    ("status", codec.encode([1, 2, 3]), errors.InvalidMessageError, None, ""),
    ("intermediate", {"v": 1, "op": "fly", "client_id": "v1"}, errors.InvalidMessageError, "op", ""),
    ("intermediate", {"v": 1, "op": "create", "client_id": "v1", "parent": "sun",
                      "position": [1.0, 0.0, float("nan")], "t": 0.0}, errors.InvalidMessageError, None, ""),
    ("intermediate", {"v": 1, "op": "release", "client_id": "v1", "name": "ghost"}, errors.UnknownFrameError, None, "ghost"),
    ("kinematics", {"v": 1, "nav": "ghost", "inertial": "sun", "t": 0.0}, errors.UnknownFrameError, None, "ghost"),
]


@pytest.mark.parametrize("kind, msg, exc, field, text", BAD)
def test_bad_requests_get_code_field_and_message(kind, msg, exc, field, text):
    svc = make(limits=codec.Limits(max_batch=1000))
    before = _tree_state(svc)
    err = refused(call(svc, kind, msg), exc, field)
    assert err["message"] and text.lower() in err["message"].lower(), err["message"]
    assert _tree_state(svc) == before and svc.stats.counts()[1] == {exc.__name__: 1}


def test_an_internal_failure_is_mapped_once(monkeypatch):
    svc = make()

    def broken(target, source):
        raise ZeroDivisionError("division by zero")

    monkeypatch.setattr(svc.tree, "path_frames", broken)
    err = refused(call(svc, "path", {"v": 1, "target": "sun", "source": "moon"}), errors.InternalError)
    assert err["message"] == "path: ZeroDivisionError: division by zero"
    assert [rec[1] for rec in call(svc, "path", {"v": 1, "target": "sun", "source": "moon"}).log] == ["internal_error"]
    refused(svc.handle("teleport", {"v": 1}), errors.InvalidMessageError, "<kind>")
    refused(svc.request("teleport", b""), errors.InvalidMessageError, "<kind>")


# ------------------------------------------------------------------------------ liveliness and stale policy


def test_owner_down_makes_its_frames_stale_and_up_fresh():
    svc = make()
    svc.client_up("alice")
    define(svc, "alice", "rover")
    define(svc, "alice", "mast", parent="rover")
    define(svc, "bob", "buoy")
    r = svc.client_down("alice")
    assert r.dirty and [(e["event"], e["name"], e["stale"]) for e in r.events] == [
        ("stale", "rover", True), ("stale", "mast", True)]
    for e in r.events:
        codec.schemas().check("frame_definition", codec.to_wire(e))
    t = call(svc, "transform", {"v": 1, "target": "sun", "source": "mast", "t": 0.0})
    assert t.ok and t.reply["stale"] == ["mast", "rover"]  # policy 'answer': flagged
    st = call(svc, "status", {"v": 1}).reply
    assert st["stale_frames"] == ["rover", "mast"] and "alice" not in st["clients_alive"]
    r = svc.client_up("alice")
    assert [(e["event"], e["name"]) for e in r.events] == [("fresh", "rover"), ("fresh", "mast")]
    assert svc.client_up("alice").events == []  # nothing stale: nothing to announce
    assert call(svc, "status", {"v": 1}).reply["clients_alive"] == ["alice"]


def test_start_marks_frames_of_absent_owners_stale_without_events():
    tree = small_tree()
    tree.add("rover", "earth", FixedMotion(), owner="alice")
    tree.add("buoy", "earth", FixedMotion(), owner="bob")
    svc = FrameService(tree, "srv-2", clock=FakeClock())
    svc.start(["bob"])
    assert svc.tree.frame("rover").stale and not svc.tree.frame("buoy").stale and svc.seq == 0
    assert not svc.tree.frame("earth").stale  # the configuration's frames are never stale
    assert [e["name"] for e in svc.client_up("alice", announce=False).events] == []
    assert not svc.tree.frame("rover").stale


def test_stale_policy_refuse():
    svc = make(stale_policy="refuse")
    define(svc, "owner1", "buoy")
    assert call(svc, "transform", {"v": 1, "target": "sun", "source": "buoy", "t": 0.0}).ok
    svc.client_down("owner1")
    msg = refused(call(svc, "transform", {"v": 1, "target": "sun", "source": "buoy", "t": 0.0}), errors.StaleFrameError)
    assert "owner1" in msg["message"] and "refuse" in msg["message"]
    refused(call(svc, "kinematics", {"v": 1, "nav": "buoy", "inertial": "sun", "t": 0.0}), errors.StaleFrameError)
    r = call(svc, "path", {"v": 1, "target": "sun", "source": "buoy"})  # the path is still told, flagged
    assert r.ok and r.reply["stale"] == ["buoy"]
    assert call(svc, "transform", {"v": 1, "target": "sun", "source": "moon", "t": 0.0}).ok


def test_kinematics_answers_from_the_tree():
    svc = make()
    r = call(svc, "kinematics", {"v": 1, "nav": "moon", "inertial": "earth", "t": 0.0})
    assert r.ok and r.events == []
    codec.schemas().check("kinematics_reply", r.reply)
    assert r.reply["position"] == [-384400.0, 0.0, 0.0] or r.reply["position"] == [384400.0, 0.0, 0.0]


# ------------------------------------------------------------------------------ owners' updates


def _sampled(svc: FrameService, cid: str = "veh") -> None:
    r = call(svc, "define", {"v": 1, "op": "define", "client_id": cid, "frame": {
        "name": "track", "parent": "moon", "motion": {"kind": "sampled", "t": [0.0, 1.0],
                                                      "position": [[0.0, 0, 0], [1.0, 0, 0]]}}})
    assert r.ok, r.reply


def test_updates_from_the_owner_are_applied_and_published():
    svc = make(MemoryStore())
    _sampled(svc)
    writes = len(svc.store.saved)
    r = upd(svc, {"v": 1, "name": "track", "client_id": "veh", "samples": {
        "t": [2.0, 3.0], "position": [[2.0, 0, 0], [3.0, 0, 0]]}})
    assert r.ok and r.reply is None and r.dirty and svc.dirty
    [ev] = r.events
    assert ev["event"] == "updated" and list(ev["samples"]["t"]) == [2.0, 3.0]
    codec.schemas().check("frame_definition", codec.to_wire(ev))
    assert svc.tree.frame("track").motion.window == (0.0, 3.0)
    r = upd(svc, {"v": 1, "name": "track", "client_id": "veh", "motion": {
        "kind": "sampled", "t": [5.0], "position": [[5.0, 0, 0]]}})
    assert r.ok and r.events[0]["motion"]["t"] == [5.0]
    assert len(svc.store.saved) == writes  # updates are written later, in the background
    assert svc.persist_if_dirty() and not svc.dirty and not svc.persist_if_dirty()
    assert call(svc, "status", {"v": 1}).reply["updates_applied"] == 2


def test_refused_updates_go_back_to_their_sender(monkeypatch):
    svc = make()
    _sampled(svc)
    samples = {"t": [2.0], "position": [[2.0, 0, 0]]}
    r = upd(svc, {"v": 1, "name": "track", "client_id": "veh", "samples": samples}, "rfm/update/veh/moon")
    assert refused(r, errors.InvalidMessageError, "name")["message"].endswith("expected rfm/update/veh/track")
    assert r.refused_to == "veh"
    r = upd(svc, {"v": 1, "name": "track", "client_id": "intruder", "samples": samples})
    refused(r, errors.NotOwnerError, "client_id")
    assert r.refused_to == "intruder"
    r = svc.update("rfm/update/veh/track", b"\xc1")
    refused(r, errors.InvalidMessageError, "<payload>")
    assert r.refused_to == "veh"  # the key's owner
    r = svc.update("rfm/update/track", b"\xc1")
    refused(r, errors.AccessDeniedError, "key")
    assert r.refused_to == "track" and not r.counted  # no frame chunk: told to the key's chunk, counted for nobody
    r = svc.update("rfm/update", b"\xc1")
    refused(r, errors.AccessDeniedError, "key")
    assert r.refused_to is None and not r.counted  # no chunk at all: nobody to tell; the daemon logs it
    r = upd(svc, {"v": 1, "name": "track", "client_id": "veh", "samples": {"t": [0.5], "position": [[9.0, 0, 0]]}})
    refused(r, errors.InvalidDefinitionError)  # a sample before the last one
    assert r.refused_to == "veh"

    def broken(*a, **kw):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(svc.tree, "add_samples", broken)
    r = upd(svc, {"v": 1, "name": "track", "client_id": "veh", "samples": samples})
    assert refused(r, errors.InternalError)["message"] == "update: RuntimeError: disk on fire"
    assert r.refused_to == "veh"
    assert svc.tree.frame("track").motion.window == (0.0, 1.0)


# ------------------------------------------------------------------------------ intermediate frames


def _create(svc: FrameService, cid: str = "v1", **kw) -> Result:
    req = {"v": 1, "op": "create", "client_id": cid, "parent": "earth", "vehicle": "veh", "t": 0.0,
           "position": [7000.0, 0.0, 0.0], "velocity": [0.0, 7.5, 0.0], "critical_position": [1024.0] * 3,
           "critical_velocity": [1.0] * 3, **kw}
    return call(svc, "intermediate", req)


def test_intermediate_create_jump_release():
    store = MemoryStore()
    svc = make(store)
    r = _create(svc)
    assert r.ok and r.persisted
    codec.schemas().check("intermediate_reply", codec.to_wire(r.reply))
    name = r.reply["name"]
    assert name == "veh/if0" and r.reply["frame"]["owner"] == "v1"
    assert [(e["event"], e["name"]) for e in r.events] == [("defined", name)]
    assert name in [d["name"] for d in store.last["frames"]]
    assert _create(svc).reply["name"] == "veh/if1"
    jump = {"v": 1, "op": "jump", "client_id": "v1", "name": name, "t": 10.0, "epoch": [10.0] * 3,
            "position": [7000.0, 75.0, 0.0], "velocity": [0.0, 7.5, 0.0]}
    writes = len(store.saved)
    r = call(svc, "intermediate", jump)
    # durable before the reply: this store does not journal, so the whole snapshot is written
    assert r.ok and r.reply["changed"] and len(store.saved) == writes + 1
    [ev] = r.events
    assert ev["event"] == "updated" and ev["motion"]["kind"] == "intermediate"
    r = call(svc, "intermediate", {**jump, "t": 11.0})  # the same motion: nothing to publish
    assert r.ok and not r.reply["changed"] and r.events == []
    refused(call(svc, "intermediate", {**jump, "client_id": "v2"}), errors.NotOwnerError)
    refused(call(svc, "intermediate", {"v": 1, "op": "release", "client_id": "v2", "name": name}), errors.NotOwnerError)
    define(svc, "v1", "sensor", parent=name)
    r = call(svc, "intermediate", {"v": 1, "op": "release", "client_id": "v1", "name": name})
    assert r.ok and "removed" not in r.reply and r.reply["frame"] is None
    assert [(e["event"], e["name"]) for e in r.events] == [("removed", "sensor"), ("removed", name)]
    assert name not in svc.tree and name not in [d["name"] for d in store.last["frames"]]
    refused(call(svc, "intermediate", {"v": 1, "op": "jump", "client_id": "v1", "name": "sun", "t": 0.0,
                                       "position": [0.0] * 3, "velocity": [0.0] * 3}), errors.NotOwnerError)


@pytest.mark.parametrize("other", ["v2", "static", "config"])
def test_intermediate_release_never_removes_frames_of_other_owners(other):
    """A recursive release refuses (NotOwnerError naming the frames, tree unchanged) when frames
    of another client, a static frame or a configuration frame hang below the IF, as a direct
    remove of those frames would be refused."""
    store = MemoryStore()
    svc = make(store)
    name = _create(svc).reply["name"]
    define(svc, "v1", "mine", parent=name)
    if other == "v2":
        assert define(svc, "v2", "theirs", parent=name).ok
    elif other == "static":
        r = call(svc, "admin", {"v": 1, "op": "define_static", "client_id": "ops",
                                "frame": {"name": "theirs", "parent": name,
                                          "motion": {"kind": "fixed", "position": [1.0, 0.0, 0.0]}}})
        assert r.ok, r.reply
    else:
        svc.tree.add("theirs", name, FixedMotion([1.0, 0.0, 0.0]))
    before, saves = _tree_state(svc), len(store.saved)
    err = refused(call(svc, "intermediate", {"v": 1, "op": "release", "client_id": "v1", "name": name}),
                  errors.NotOwnerError, "name")
    assert "'theirs'" in err["message"] and "'mine'" not in err["message"]
    assert _tree_state(svc) == before and len(store.saved) == saves
    assert svc.intermediate.release_owner("v1") == [] and name in svc.tree
    if other == "v2":  # once the other owner has removed its frame, the release goes through
        assert call(svc, "define", {"v": 1, "op": "remove", "client_id": "v2", "name": "theirs"}).ok
        r = call(svc, "intermediate", {"v": 1, "op": "release", "client_id": "v1", "name": name})
        assert r.ok and [e["name"] for e in r.events] == ["mine", name]


@pytest.mark.parametrize("other", ["bob", "config"])
def test_stale_removals_never_take_live_or_server_frames_below(other):
    """remove_stale and stale expiry, the other recursive removals, refuse (naming them) or keep
    the frame when a live client's frame or a configuration frame hangs below the stale one."""
    clock = FakeClock()
    svc = make(clock=clock, stale_expiry_s=10.0)
    svc.client_up("alice")
    define(svc, "alice", "rover")
    if other == "bob":
        svc.client_up("bob")
        assert define(svc, "bob", "theirs", parent="rover").ok
    else:
        svc.tree.add("theirs", "rover", FixedMotion([1.0, 0.0, 0.0]))
    svc.client_down("alice")
    before = _tree_state(svc)
    err = refused(call(svc, "admin", {"v": 1, "op": "remove_stale", "client_id": "ops", "name": "rover"}),
                  errors.InvalidDefinitionError, "name")
    assert "theirs" in err["message"] and _tree_state(svc) == before
    clock.t_s += 60.0
    r = svc.expire_stale()
    assert r.events == [] and r.error is not None and "theirs" in r.error.message
    assert _tree_state(svc) == before


def test_intermediate_persist_failure_is_undone():
    store = FailingStore()
    svc = make(store)
    before = _tree_state(svc)
    err = refused(_create(svc), errors.InternalError)
    assert store.where in err["message"] and _tree_state(svc) == before and svc.seq == 0
    store.failing = False
    name = _create(svc).reply["name"]
    before = _tree_state(svc)
    store.failing = True
    refused(call(svc, "intermediate", {"v": 1, "op": "release", "client_id": "v1", "name": name}), errors.InternalError)
    assert _tree_state(svc) == before
    # a jump that cannot be saved is undone: the frame keeps its segments and counters
    motion = svc.tree.frame(name).motion
    segs, counters = motion.to_dict(), motion.jumps_position.tolist()
    err = refused(call(svc, "intermediate", {"v": 1, "op": "jump", "client_id": "v1", "name": name, "t": 10.0,
                                             "position": [7000.0, 75.0, 0.0], "velocity": [0.0, 7.5, 0.0],
                                             "jumps_position": [1, 0, 0]}), errors.InternalError)
    assert "jump" in err["message"] and store.where in err["message"]
    assert motion.to_dict() == segs and motion.jumps_position.tolist() == counters
    assert _tree_state(svc) == before


def test_an_acknowledged_jump_is_in_the_journal_before_its_reply(tmp_path):
    """With the daemon's journaling store, a jump is one small record written before the reply:
    a server killed right after it (nothing else saved) restarts with the segment."""
    from rfm_server.store import FileStore

    store = FileStore(tmp_path / "tree.snap")
    svc = make(store)
    svc.persist()  # the daemon's first snapshot at start
    name = _create(svc).reply["name"]
    size = store.journal_bytes if hasattr(store, "journal_bytes") else None
    for k in range(1, 4):
        r = call(svc, "intermediate", {"v": 1, "op": "jump", "client_id": "v1", "name": name, "t": 10.0 * k,
                                       "position": [7000.0, 75.0 * k, 0.0], "velocity": [0.0, 7.5, 0.0],
                                       "jumps_position": [0, k, 0]})
        assert r.ok and r.reply["changed"]
    tree, _ = FileStore(store.path).load()  # as after a SIGKILL: snapshot + journal replayed
    restored = tree.frame(name).motion
    assert restored.to_dict() == svc.tree.frame(name).motion.to_dict()
    assert len(restored) == 4 and restored.jumps_position.tolist() == [0, 3, 0]
    if size is not None:  # each record is small: in proportion to the jump, not the frame
        assert (store.journal_bytes - size) / 3 < 600


# ------------------------------------------------------------------------------ late joiners and snapshots


def test_frames_query_for_late_joiners():
    svc = make()
    define(svc, "c", "probe")
    r = svc.frames_query("**", lambda name: True)
    assert r.ok and [n for n, _ in r.replies] == svc.tree.frames()
    for _, msg in r.replies:
        assert msg["event"] == "snapshot" and msg["seq"] == svc.seq
        codec.schemas().check("frame_definition", codec.to_wire(msg))
    r = svc.frames_query("moon", lambda name: name == "moon")
    assert [m["frame"]["parent"] for _, m in r.replies] == ["earth"]
    assert "atlantis" in refused(svc.frames_query("atlantis", lambda name: False), errors.UnknownFrameError)["message"]
    assert svc.frames_query("atl*", lambda name: False).ok  # a pattern may match nothing


def test_snapshot_round_trip_keeps_owners_and_stale_flags():
    store = MemoryStore()
    svc = make(store)
    define(svc, "alice", "probe")
    svc.client_down("alice")
    svc.persist()
    data = codec.unpack(codec.encode(store.last))
    tree = tree_from_snapshot(data)
    assert tree.to_dicts() == svc.tree.to_dicts() and tree.frame("probe").stale
    with pytest.raises(errors.InvalidMessageError):
        tree_from_snapshot({"kind": "something else"})


# ------------------------------------------------------------------------------ who may write

S_A = "a" * 32  # two sessions (uuid4().hex form)
S_B = "b" * 32


def denied(result: Result, field: str, *words: str) -> dict:
    """An AccessDeniedError (code 18) naming ``field``, whose message holds every one of ``words``."""
    err = refused(result, errors.AccessDeniedError, field)
    assert err["code"] == 18
    for w in words:
        assert w in err["message"], (w, err["message"])
    return err


def _owned_setup(svc: FrameService) -> None:
    """alice owns probe (fixed) and track (sampled) and an intermediate frame; bob owns nothing."""
    assert define(svc, "alice", "probe").ok
    _sampled(svc, "alice")
    assert _create(svc, "alice").ok


@pytest.mark.parametrize("case", ["define", "upsert", "redefine", "remove", "create", "jump", "release", "update"])
def test_a_key_owner_that_is_not_the_message_client_is_refused(case):
    """bob's message on alice's key (or alice's name in a message on bob's key): refused with
    field client_id, nothing changes, nothing is published."""
    svc = make()
    _owned_setup(svc)
    inter = next(n for n in svc.tree.frames() if n.startswith("veh"))
    before, seq = _tree_state(svc), svc.seq
    fd = {"name": "probe", "parent": "moon", "motion": {"kind": "fixed"}}
    msgs = {
        "define": ("define", {"v": 1, "op": "define", "client_id": "bob", "frame": {**fd, "name": "new"}}),
        "upsert": ("define", {"v": 1, "op": "upsert", "client_id": "bob", "frame": fd}),
        "redefine": ("define", {"v": 1, "op": "redefine", "client_id": "bob", "name": "probe", "parent": "moon"}),
        "remove": ("define", {"v": 1, "op": "remove", "client_id": "bob", "name": "probe"}),
        "create": ("intermediate", {"v": 1, "op": "create", "client_id": "bob", "parent": "earth", "vehicle": "x",
                                    "t": 0.0, "position": [7000.0, 0, 0], "velocity": [0, 7.5, 0],
                                    "critical_position": [1024.0] * 3, "critical_velocity": [1.0] * 3}),
        "jump": ("intermediate", {"v": 1, "op": "jump", "client_id": "bob", "name": inter, "t": 10.0,
                                  "position": [7000.0, 75.0, 0.0], "velocity": [0.0, 7.5, 0.0],
                                  "jumps_position": [0, 1, 0]}),
        "release": ("intermediate", {"v": 1, "op": "release", "client_id": "bob", "name": inter}),
    }
    if case == "update":
        msg = {"v": 1, "name": "track", "client_id": "bob", "samples": {"t": [2.0], "position": [[2.0, 0, 0]]}}
        r = upd(svc, msg, "rfm/update/alice/track")
        denied(r, "client_id", "rfm/update/alice/track", "'bob'", "rfm/update/bob/track")
        assert r.refused_to == "alice"  # the key's owner: the authenticated sender in a secured deployment
        r = upd(svc, {**msg, "client_id": "alice"}, "rfm/update/bob/track")  # alice's id on bob's key
        denied(r, "client_id")
        assert r.refused_to == "bob"
    else:
        kind, msg = msgs[case]
        denied(call(svc, kind, msg, owner="alice"), "client_id", f"rfm/{kind}/alice", "'bob'", f"rfm/{kind}/bob")
        # and alice's own id in a message sent on bob's key
        denied(call(svc, kind, {**msg, "client_id": "alice"}, owner="bob"), "client_id", f"rfm/{kind}/bob")
    assert _tree_state(svc) == before and svc.seq == seq
    assert svc.stats.counts()[1] == {"AccessDeniedError": 2}


def test_a_wildcard_owner_chunk_is_no_one():
    svc = make()
    msg = {"v": 1, "op": "define", "client_id": "alice", "frame": {
        "name": "probe", "parent": "earth", "motion": {"kind": "fixed"}}}
    for owner in ("*", "**", "$*"):  # a get on P/define/* reaches the queryable with that chunk
        denied(call(svc, "define", msg, owner=owner), "client_id")
    assert "probe" not in svc.tree


def test_unscoped_write_keys_are_refused_naming_the_scoped_key():
    svc = make()
    _owned_setup(svc)
    before, seq = _tree_state(svc), svc.seq
    d = {"v": 1, "op": "redefine", "client_id": "alice", "name": "probe", "parent": "moon"}
    denied(call(svc, "define", d, owner=None), "key", "rfm/define takes no requests", "rfm/define/alice")
    denied(call(svc, "define", {**d, "op": "remove_stale"}, owner=None), "key", "rfm/admin/alice")
    denied(call(svc, "intermediate", {"v": 1, "op": "release", "client_id": "alice", "name": "probe"}, owner=None),
           "key", "rfm/intermediate/alice")
    denied(call(svc, "define", b"\xc1", owner=None), "key", "rfm/define/<client_id>")  # whatever it holds
    assert svc.handle("define", d).error.field == "key"  # handle without an owner: the same refusal
    samples = {"t": [2.0], "position": [[2.0, 0, 0]]}
    r = upd(svc, {"v": 1, "name": "track", "client_id": "alice", "samples": samples}, "rfm/update/track")
    denied(r, "key", "rfm/update/track takes no updates", "rfm/update/alice/<frame name>")
    assert r.refused_to == "track" and not r.counted  # the key's chunk, never the client the payload names
    # a frame name of two chunks on the old key P/update/<name>: refused, to the key's owner chunk
    assert define(svc, "alice", "sat/cam").ok
    before, seq = _tree_state(svc), svc.seq
    r = upd(svc, {"v": 1, "name": "sat/cam", "client_id": "alice", "motion": {"kind": "fixed"}}, "rfm/update/sat/cam")
    denied(r, "key", "rfm/update/alice/sat/cam")
    assert r.refused_to == "sat"
    assert upd(svc, {"v": 1, "name": "sat/cam", "client_id": "alice", "motion": {"kind": "fixed"}}).ok  # its own key
    assert svc.seq == seq + 1


@pytest.mark.parametrize("key, told", [("rfm/update/mallory", "mallory"), ("rfm/update/alice", "alice"),
                                       ("rfm/update", None), ("rfm/update/bad*chunk", None)])
def test_an_update_without_a_frame_chunk_is_counted_for_nobody_and_told_to_the_key_only(key, told):
    """zenoh's ``P/update/**`` matches ``P/update/<id>`` (``**`` is zero chunks too): such a put,
    whatever client its payload names, is refused, counted in no client's acknowledgements, and its
    refusal goes to the key's chunk (the publisher itself under the access rules) or only to the log."""
    svc = make()
    _owned_setup(svc)
    before, seq = _tree_state(svc), svc.seq
    for payload in (codec.encode({"v": 1, "name": "track", "client_id": "alice",
                                  "samples": {"t": [2.0], "position": [[2.0, 0, 0]]}}), b"\xc1", b""):
        r = svc.update(key, payload)
        denied(r, "key", "takes no updates")
        assert r.refused_to == told and not r.counted
    assert _tree_state(svc) == before and svc.seq == seq


def test_remove_stale_only_on_the_admin_key():
    svc = make()
    assert define(svc, "alice", "probe").ok
    svc.client_down("alice")
    before, seq = _tree_state(svc), svc.seq
    req = {"v": 1, "op": "remove_stale", "client_id": "ops", "name": "probe"}
    denied(call(svc, "define", req), "key", "operator request", "rfm/admin/ops")
    assert _tree_state(svc) == before and svc.seq == seq
    refused(call(svc, "admin", {"v": 1, "op": "remove", "client_id": "ops", "name": "probe"}),
            errors.InvalidMessageError, "op")
    denied(call(svc, "admin", req, owner="alice"), "client_id")
    assert _tree_state(svc) == before
    r = call(svc, "admin", req)
    assert r.ok and r.reply["op"] == "remove_stale" and "probe" not in svc.tree
    assert [e["event"] for e in r.events] == ["removed"]
    codec.schemas().check("define_reply", r.reply)


def _policy(**roles):
    from rfm_server.access import Policy

    return Policy({"rfm-server": "server", **roles}, "roles.toml")


def test_a_policy_allows_each_role_its_actions_only():
    svc = make(policy=_policy(veh="writer", display="reader", ops="operator"))
    fd = {"name": "probe", "parent": "earth", "motion": {"kind": "fixed"}}
    for cid, role in (("display", "'reader'"), ("stranger", "no role")):
        denied(call(svc, "define", {"v": 1, "op": "define", "client_id": cid, "frame": fd}), "client_id",
               role, "roles.toml", "'write'")
        denied(_create(svc, cid), "client_id", "'write'")
    assert "probe" not in svc.tree and svc.seq == 0
    assert call(svc, "define", {"v": 1, "op": "define", "client_id": "veh", "frame": fd}).ok
    _sampled(svc, "veh")
    svc.client_down("veh")  # gone: its frames stale
    before, seq = _tree_state(svc), svc.seq
    # a reader's update, on its own key, for a frame it claims: refused before ownership is looked at
    r = upd(svc, {"v": 1, "name": "track", "client_id": "display", "samples": {"t": [2.0], "position": [[2.0, 0, 0]]}})
    denied(r, "client_id", "'reader'")
    assert r.refused_to == "display"
    req = {"v": 1, "op": "remove_stale", "client_id": "veh", "name": "probe"}
    denied(call(svc, "admin", req), "client_id", "role 'writer'", "'admin'", "rfm/admin/veh")
    assert _tree_state(svc) == before and svc.seq == seq
    assert call(svc, "admin", {**req, "client_id": "ops"}).ok and "probe" not in svc.tree
    assert call(svc, "transform", {"v": 1, "target": "sun", "source": "moon", "t": 0.0}).ok  # reads: anyone


def test_access_replies():
    r = call(make(), "access", {"v": 1, "identity": "anyone"})
    assert r.reply == {"v": 1, "enforced": False, "identity": "anyone", "role": None,
                       "actions": list(UNENFORCED_ACTIONS)}
    assert {"read", "write", "admin"} <= set(UNENFORCED_ACTIONS) and "serve" not in UNENFORCED_ACTIONS
    codec.schemas().check("access_reply", r.reply)
    svc = make(policy=_policy(veh="writer", display="reader", ops="operator"))
    from rfm_server.access import ROLE_ACTIONS

    want = {"veh": ("writer", sorted(ROLE_ACTIONS["writer"])), "display": ("reader", ["read"]),
            "ops": ("operator", sorted(ROLE_ACTIONS["operator"])),
            "rfm-server": ("server", sorted(ROLE_ACTIONS["server"])), "stranger": (None, [])}
    assert "admin" in want["ops"][1] and "write" in want["veh"][1] and "admin" not in want["veh"][1]
    for identity, (role, actions) in want.items():
        r = call(svc, "access", {"v": 1, "identity": identity})
        assert r.reply == {"v": 1, "enforced": True, "identity": identity, "role": role, "actions": actions}
        codec.schemas().check("access_reply", r.reply)
    refused(call(svc, "access", {"v": 1, "identity": "a/b"}), errors.InvalidMessageError, "identity")
    refused(call(svc, "access", {"v": 1}), errors.InvalidMessageError)


def test_a_live_client_id_is_held_by_its_first_session():
    svc = make()
    svc.client_up("alice")
    fd = {"name": "probe", "parent": "earth", "motion": {"kind": "fixed"}}
    r = call(svc, "define", {"v": 1, "op": "define", "client_id": "alice", "session": S_A, "frame": fd})
    assert r.ok and svc.sessions == {"alice": S_A}
    assert any(rec[1] == "session_bound" for rec in r.log)
    before, seq = _tree_state(svc), svc.seq
    attempts = [
        ("define", {"v": 1, "op": "redefine", "client_id": "alice", "name": "probe", "parent": "moon"}),
        ("define", {"v": 1, "op": "remove", "client_id": "alice", "name": "probe"}),
        ("define", {"v": 1, "op": "define", "client_id": "alice", "frame": {**fd, "name": "other"}}),
        ("intermediate", {"v": 1, "op": "release", "client_id": "alice", "name": "probe"}),
        ("admin", {"v": 1, "op": "remove_stale", "client_id": "alice", "name": "probe"}),
    ]
    for kind, msg in attempts:
        for session in (S_B, None):  # another session, or none
            m = msg if session is None else {**msg, "session": session}
            err = denied(call(svc, kind, m), "session", "client id 'alice' is held by another live session",
                         "rfm/alive/alice")
            assert S_A not in err["message"]  # the holder's session is never told
    upd_msg = {"v": 1, "name": "probe", "client_id": "alice", "motion": {"kind": "fixed", "position": [1.0, 0, 0]}}
    for m in ({**upd_msg, "session": S_B}, upd_msg):
        r = upd(svc, m)
        denied(r, "session")
        assert r.refused_to == "alice"
    assert _tree_state(svc) == before and svc.seq == seq
    # the holder goes on
    assert upd(svc, {**upd_msg, "session": S_A}).ok
    assert call(svc, "define", {**attempts[0][1], "session": S_A}).ok
    # its token goes: the binding ends, the next live session takes the id
    svc.client_down("alice")
    assert svc.sessions == {}
    svc.client_up("alice")
    assert upd(svc, {**upd_msg, "session": S_B}).ok and svc.sessions == {"alice": S_B}
    denied(upd(svc, {**upd_msg, "session": S_A}), "session")


def test_no_binding_without_a_token_or_without_a_session():
    svc = make()
    fd = {"name": "probe", "parent": "earth", "motion": {"kind": "fixed"}}
    # no token up: a session is not bound (nothing would ever end the binding)
    assert call(svc, "define", {"v": 1, "op": "define", "client_id": "alice", "session": S_A, "frame": fd}).ok
    assert svc.sessions == {}
    svc.client_up("alice")
    # a write without a session binds nothing (clients that carry none share the id, as before)
    m = {"v": 1, "op": "redefine", "client_id": "alice", "name": "probe", "parent": "moon"}
    assert call(svc, "define", m).ok and svc.sessions == {}
    assert call(svc, "define", {**m, "parent": "earth", "session": S_B}).ok and svc.sessions == {"alice": S_B}
    refused(call(svc, "define", {**m, "session": "A" * 32}), errors.InvalidMessageError, "session")
    refused(call(svc, "define", {**m, "session": "a" * 31}), errors.InvalidMessageError, "session")
    refused(upd(svc, {"v": 1, "name": "probe", "client_id": "alice", "session": "a" * 32 + "\n",
                      "motion": {"kind": "fixed"}}), errors.InvalidMessageError, "session")


def test_bindings_are_rebuilt_after_a_restart():
    """A restarted server knows no session: the first write of the live client (its
    re-announcement) binds it again, and another session is refused from then on."""
    store = MemoryStore()
    svc = make(store)
    svc.client_up("alice")
    fd = {"name": "probe", "parent": "earth", "motion": {"kind": "fixed"}}
    assert call(svc, "define", {"v": 1, "op": "define", "client_id": "alice", "session": S_A, "frame": fd}).ok
    svc.persist()
    again = FrameService(tree_from_snapshot(store.last), "srv-2", clock=FakeClock(), store=store)
    again.start(["alice"], store.last["stale_since"])
    assert again.sessions == {}
    assert call(again, "define", {"v": 1, "op": "upsert", "client_id": "alice", "session": S_A, "frame": fd}).ok
    assert again.sessions == {"alice": S_A}
    denied(call(again, "define", {"v": 1, "op": "remove", "client_id": "alice", "session": S_B, "name": "probe"}),
           "session")
    assert "probe" in again.tree


def test_sync_replies_fingerprint_the_bytes_published():
    import hashlib

    from rfm_server.protocol.handlers import SYNC_RING

    svc = make()
    r = call(svc, "sync", {"v": 1, "seq": 0})
    assert r.reply == {"v": 1, "server_id": "srv-1", "seq": 0, "fingerprint": None}
    codec.schemas().check("sync_reply", r.reply)
    raws = {}
    for i in range(3):
        for ev in define(svc, "c", f"p{i}").events:
            raws[ev["seq"]] = svc.encode_event(ev)
            assert raws[ev["seq"]] == codec.encode(ev)  # the bytes published are the event's encoding
    for seq, raw in raws.items():
        r = call(svc, "sync", {"v": 1, "seq": seq})
        assert r.reply == {"v": 1, "server_id": "srv-1", "seq": 3,
                           "fingerprint": hashlib.blake2b(raw, digest_size=8).hexdigest()}
        codec.schemas().check("sync_reply", r.reply)
    assert call(svc, "sync", {"v": 1, "seq": 4}).reply["fingerprint"] is None  # newer than the current seq
    for seq in range(4, SYNC_RING + 10):  # the ring keeps the newest SYNC_RING
        svc.seq = seq
        svc.record_published(seq, b"%d" % seq)
    assert call(svc, "sync", {"v": 1, "seq": 3}).reply["fingerprint"] is None
    assert call(svc, "sync", {"v": 1, "seq": 9}).reply["fingerprint"] is None  # older than the ring
    assert call(svc, "sync", {"v": 1, "seq": 10}).reply["fingerprint"] == hashlib.blake2b(
        b"10", digest_size=8).hexdigest()
    svc.seq += 1  # an event never published (none recorded): unknown
    assert call(svc, "sync", {"v": 1, "seq": svc.seq}).reply["fingerprint"] is None
    refused(call(svc, "sync", {"v": 1, "seq": -1}), errors.InvalidMessageError, "seq")
    refused(call(svc, "sync", {"v": 1}), errors.InvalidMessageError)
