"""The operator tools' protocol, in-process: the owner's send time on updates and the
server's receive time on their events, the per-frame update records of the status reply, and the
operators' static frames (ops ``define_static`` / ``remove_static`` on ``P/admin/<id>``),
persisted through a restart with the memory and the file store. No network, no threads."""

from __future__ import annotations

import copy
import random

import numpy as np
import pytest
from jsonschema import Draft202012Validator

from rfm_server.frames import errors
from tests._decode import outcome
from rfm_server.protocol import codec
from rfm_server.protocol.handlers import (SENT_SKEW_MAX_S, STATIC_KINDS, UPDATE_RECORD_MAX, UPDATE_WINDOW_S,
                                          FrameService, MemoryStore, is_static, tree_from_snapshot)
from tests.test_protocol import FakeClock, _policy, _tree_state, call, define, denied, make, refused, upd

SCHEMAS = codec.schemas()
REGISTRY = SCHEMAS.registry()


def reference_check(name: str, msg) -> None:
    """Validate with jsonschema itself, not the project's compiled schemas."""
    Draft202012Validator(SCHEMAS.by_name[name], registry=REGISTRY).validate(codec.to_wire(msg))


def sampled(svc: FrameService, cid: str = "veh", name: str = "track") -> None:
    r = call(svc, "define", {"v": 1, "op": "define", "client_id": cid, "frame": {
        "name": name, "parent": "moon", "motion": {"kind": "sampled", "t": [0.0], "position": [[0.0, 0, 0]]}}})
    assert r.ok, r.reply


def sample_update(k: int, cid: str = "veh", name: str = "track", **extra) -> dict:
    return {"v": 1, "name": name, "client_id": cid, "seq": k,
            "samples": {"t": [float(k)], "position": [[float(k), 0.0, 0.0]]}, **extra}


def status_updates(svc: FrameService) -> dict:
    r = call(svc, "status", {"v": 1, "updates": True})
    assert r.ok, r.reply
    reference_check("status_reply", r.reply)
    return r.reply


# ------------------------------------------------------------------------------ send and receive times


def test_an_update_with_its_send_time_gives_the_event_both_times():
    clock = FakeClock(1_700_000_000.0)
    svc = make(clock=clock)
    sampled(svc)
    clock.t_s += 5.0
    r = upd(svc, sample_update(1, sent=clock.t_s - 0.004))
    assert r.ok, r.reply
    [ev] = r.events
    assert ev["event"] == "updated" and ev["received"] == clock.t_s and ev["sent"] == clock.t_s - 0.004
    reference_check("frame_definition", ev)
    # the published bytes decode again on the fast path to the same message
    assert codec.to_wire(codec.decode(codec.encode(ev), "frame_definition")) == codec.to_wire(ev)
    # an update of the earlier form (no sent): received only
    clock.t_s += 0.05
    [ev] = upd(svc, sample_update(2)).events
    assert ev["received"] == clock.t_s and "sent" not in ev
    reference_check("frame_definition", ev)
    # a motion update is timed the same way
    r = call(svc, "define", {"v": 1, "op": "define", "client_id": "veh", "frame": {
        "name": "probe", "parent": "earth", "motion": {"kind": "fixed", "position": [1.0, 0, 0]}}})
    assert r.ok
    [ev] = upd(svc, {"v": 1, "name": "probe", "client_id": "veh", "sent": clock.t_s - 1.0,
                     "motion": {"kind": "fixed", "position": [2.0, 0, 0]}}).events
    assert ev["received"] == clock.t_s and ev["sent"] == clock.t_s - 1.0 and "motion" in ev
    reference_check("frame_definition", ev)


@pytest.mark.parametrize("bad", [-1.0, True, "now", None, float("nan"), float("inf"), [1.0]])
def test_a_bad_send_time_is_refused_naming_it(bad):
    svc = make()
    sampled(svc)
    r = upd(svc, sample_update(1, sent=bad))
    refused(r, errors.InvalidMessageError, "sent")
    assert r.refused_to == "veh" and svc.tree.frame("track").motion.window == (0.0, 0.0)
    assert "track" not in status_updates(svc)["frame_updates"]


@pytest.mark.parametrize("skew, ok", [(-SENT_SKEW_MAX_S + 1.0, True), (SENT_SKEW_MAX_S - 1.0, True),
                                      (-SENT_SKEW_MAX_S - 1.0, False), (SENT_SKEW_MAX_S + 1.0, False),
                                      (1e300, False), (-1_700_000_000.0, False)])
def test_a_send_time_far_from_the_servers_clock_is_refused_naming_sent(skew, ok):
    """``sent`` within SENT_SKEW_MAX_S of the server's clock is recorded; farther (1e300, the
    epoch, an hour and a second) refuses the update and the batch, field ``sent``, nothing
    applied or recorded."""
    clock = FakeClock(1_700_000_000.0)
    svc = make(clock=clock)
    sampled(svc)
    sent = clock.t_s + skew
    r = upd(svc, sample_update(1, sent=sent))
    batch = {"v": 1, "client_id": "veh", "sent": sent, "updates": [
        {"name": "track", "samples": {"t": np.array([2.0]), "position": np.zeros((1, 3))}}]}
    [b] = svc.update_batch("rfm/updates/veh", codec.encode(batch))
    if ok:
        assert r.ok and b.ok and r.events[0]["sent"] == sent
        assert status_updates(svc)["frame_updates"]["track"]["delay_s"] == pytest.approx(-skew)
        return
    refused(r, errors.InvalidMessageError, "sent")
    assert "server's clock" in r.error.message and f"{SENT_SKEW_MAX_S:g} s" in r.error.message
    assert isinstance(b.error, errors.InvalidMessageError) and b.error.field == "sent" and b.count == 1
    assert svc.tree.frame("track").motion.window == (0.0, 0.0)
    assert "track" not in status_updates(svc)["frame_updates"]


def test_status_gives_each_frames_rate_and_owner_to_server_delays():
    clock = FakeClock(1_700_000_000.0)
    svc = make(clock=clock)
    sampled(svc)
    sampled(svc, "veh2", "track2")
    st = call(svc, "status", {"v": 1}).reply  # without 'updates': as before, plus the server's clock
    assert st["server_time"] == clock.t_s and "frame_updates" not in st
    delays = [0.001, 0.003, 0.002, 0.010, 0.002]
    for k, d in enumerate(delays, 1):  # 20 Hz, each sent d before it arrived
        clock.t_s += 0.05
        assert upd(svc, sample_update(k, sent=clock.t_s - d)).ok
    for k in range(1, 4):  # 2 Hz, no send times (an older client)
        clock.t_s += 0.5
        assert upd(svc, sample_update(k, "veh2", "track2")).ok
    st = status_updates(svc)
    assert st["update_window_s"] == UPDATE_WINDOW_S and st["server_time"] == clock.t_s
    a, b = st["frame_updates"]["track"], st["frame_updates"]["track2"]
    assert a["updates"] == a["recent"] == 5 and a["rate_hz"] == pytest.approx(20.0)
    assert a["delay_p50_s"] == pytest.approx(0.002, abs=1e-6) and a["delay_max_s"] == pytest.approx(0.010, abs=1e-6)
    assert a["delay_s"] == pytest.approx(0.002, abs=1e-6) and a["last_received"] == pytest.approx(clock.t_s - 1.5)
    assert b["updates"] == 3 and b["rate_hz"] == pytest.approx(2.0) and b["last_received"] == clock.t_s
    assert b["delay_s"] is None and b["delay_p50_s"] is None and b["delay_max_s"] is None
    assert set(st["frame_updates"]) == {"track", "track2"}  # frames never updated have no record
    # past the window: the totals stay, the recent figures go
    clock.t_s += UPDATE_WINDOW_S + 1.0
    a = status_updates(svc)["frame_updates"]["track"]
    assert a["updates"] == 5 and a["recent"] == 0 and a["rate_hz"] is None and a["delay_p50_s"] is None
    assert a["delay_s"] == pytest.approx(0.002, abs=1e-6)  # the newest update's, however old
    # one update in the window: no rate yet
    clock.t_s += 1.0
    upd(svc, sample_update(6, sent=clock.t_s))
    a = status_updates(svc)["frame_updates"]["track"]
    assert a["recent"] == 1 and a["rate_hz"] is None and a["delay_p50_s"] == 0.0


def test_the_record_is_bounded_and_starts_again_with_a_new_frame_of_the_name():
    clock = FakeClock(1_700_000_000.0)
    svc = make(clock=clock)
    sampled(svc)
    n = UPDATE_RECORD_MAX + 100
    for k in range(1, n + 1):
        clock.t_s += 0.001
        upd(svc, sample_update(k, sent=clock.t_s))
    rec = svc.update_records["track"]
    assert len(rec.recent) == UPDATE_RECORD_MAX and rec.updates == n
    a = status_updates(svc)["frame_updates"]["track"]
    assert a["recent"] == UPDATE_RECORD_MAX and a["rate_hz"] == pytest.approx(1000.0, rel=1e-3)
    assert call(svc, "define", {"v": 1, "op": "remove", "client_id": "veh", "name": "track"}).ok
    assert "track" not in svc.update_records and status_updates(svc)["frame_updates"] == {}
    sampled(svc)
    upd(svc, sample_update(1))
    assert status_updates(svc)["frame_updates"]["track"]["updates"] == 1


def test_refused_updates_are_not_recorded():
    svc = make()
    sampled(svc)
    r = upd(svc, sample_update(1, cid="intruder", sent=1.0), key="rfm/update/intruder/track")
    refused(r, errors.NotOwnerError)
    assert svc.update_records == {}


_A3 = {"dtype": "<f8", "shape": [1, 3], "data": bytes(24)}
_T1 = {"dtype": "<f8", "shape": [1], "data": bytes(8)}
_TEMPLATES = {
    "frame_update": {"v": 1, "name": "probe/cam", "client_id": "c-1", "seq": 3, "session": "0f" * 16,
                     "sent": 1_700_000_000.25, "samples": {"t": _T1, "position": _A3}},
    "frame_definition": {"v": 1, "event": "updated", "name": "probe", "seq": 7, "server_id": "s1",
                         "topology_version": 2, "stale": False, "samples": {"t": _T1, "position": _A3},
                         "received": 1_700_000_000.5, "sent": 1_700_000_000.25},
}
_VALUES = [None, 0, 1, 1.0, 0.0, -0.0, -1, -1e-300, 1e300, 2**62, True, False, float("nan"), float("inf"),
           float("-inf"), "1.0", [], {}, [1.0], _T1]



def test_the_fast_decoders_take_the_times_and_agree_with_the_general_path():
    """The sample messages with their wall times stay on the fast path, and on damaged times
    (and other damage) give the general path's result or error, exactly."""
    fast, general = codec.schemas(), codec.SchemaSet()
    general.fast.clear()
    for name, msg in _TEMPLATES.items():  # the common form: decoded by the fast decoder itself
        assert fast.fast[name](codec.unpack(codec.encode(msg)), codec.DEFAULT_LIMITS) is not None, name
        reference_check(name, msg)
    rng = random.Random(13)
    for i in range(1500):
        name = rng.choice(sorted(_TEMPLATES))
        msg = copy.deepcopy(_TEMPLATES[name])
        for _ in range(rng.randint(1, 2)):
            key = rng.choice(["sent", "received", "sent", "received", "seq", "extra", "v"])
            if rng.random() < 0.2:
                msg.pop(key, None)
            else:
                msg[key] = copy.deepcopy(rng.choice(_VALUES))
        raw = codec.encode(msg)
        assert outcome(fast, name, raw) == outcome(general, name, raw), (i, name, msg)


# ------------------------------------------------------------------------------ static frames

CAMERA = {"name": "mast/cam", "parent": "earth", "length_unit": "m", "time_unit": "s",
          "motion": {"kind": "fixed", "position": [1.0, 2.0, 3.0], "orientation": [0.0, 1.0, 0.0, 0.0]}}


def static(svc: FrameService, fd: dict | None = None, cid: str = "ops", **kw):
    return call(svc, "admin", {"v": 1, "op": "define_static", "client_id": cid, "frame": {**(fd or CAMERA), **kw}})


def remove_static(svc: FrameService, name: str, cid: str = "ops"):
    return call(svc, "admin", {"v": 1, "op": "remove_static", "client_id": cid, "name": name})


def test_define_static_makes_a_server_owned_persisted_frame():
    store = MemoryStore()
    svc = make(store)
    r = static(svc)
    assert r.ok and r.persisted, r.reply
    reference_check("define_reply", r.reply)
    f = svc.tree.frame("mast/cam")
    assert f.owner is None and is_static(f) and f.length_unit == "m" and not f.stale
    assert f.metadata == {"rfm": {"static": True, "by": "ops"}}
    assert r.reply["op"] == "define_static" and r.reply["frame"]["owner"] is None
    [ev] = r.events
    assert (ev["event"], ev["name"], ev["stale"]) == ("defined", "mast/cam", False)
    reference_check("frame_definition", ev)
    assert "mast/cam" in [d["name"] for d in store.last["frames"]]
    # where it is: the position in the parent's unit (km), the child's own coordinates in m, its y axis
    # along the parent's -y (180 degrees about x)
    np.testing.assert_allclose(svc.tree.transform_states("earth", "mast/cam", 0.0, np.zeros(3)), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(svc.tree.transform_states("earth", "mast/cam", 0.0, np.array([0.0, 1000.0, 0.0])),
                               [1.0, 1.0, 3.0], atol=1e-12)
    # the same again: accepted, nothing changes, no event
    seq, writes = svc.seq, len(store.saved)
    r = static(svc)
    assert r.ok and r.events == [] and svc.seq == seq and len(store.saved) == writes
    # new numbers (and another operator): replaced in place
    r = static(svc, cid="ops2", motion={"kind": "fixed", "position": [0.0, 0.0, 5.0]})
    assert r.ok and [e["event"] for e in r.events] == ["redefined"]
    assert svc.tree.frame("mast/cam").metadata["rfm"]["by"] == "ops2"
    np.testing.assert_allclose(svc.tree.transform_states("earth", "mast/cam", 0.0, np.zeros(3)), [0, 0, 5.0])
    # a new parent too
    r = static(svc, parent="moon")
    assert r.ok and svc.tree.frame("mast/cam").parent == "moon"
    assert svc.tree.frame("mast/cam").metadata == {"rfm": {"static": True, "by": "ops"}}


def test_a_static_frame_is_never_stale():
    svc = make()
    svc.client_up("ops")
    assert static(svc).ok
    assert svc.client_down("ops").events == []  # the operator that defined it goes: nothing stale
    assert not svc.tree.frame("mast/cam").stale
    restarted = FrameService(tree_from_snapshot(codec.unpack(codec.encode(svc.snapshot_data()))), "srv-2",
                             clock=FakeClock())
    restarted.start(alive=[])  # nobody alive after a restart: owned frames stale, this one not
    assert not restarted.tree.frame("mast/cam").stale and is_static(restarted.tree.frame("mast/cam"))
    r = call(restarted, "transform", {"v": 1, "target": "sun", "source": "mast/cam", "t": 0.0})
    assert r.ok and r.reply["stale"] == []


def test_static_frames_survive_a_restart_with_the_memory_store():
    store = MemoryStore()
    svc = make(store)
    assert static(svc).ok
    assert static(svc, name="mast", parent="earth", motion={"kind": "fixed", "position": [7.0, 0, 0]}).ok
    before = [d for d in svc.tree.to_dicts() if d["name"] in ("mast", "mast/cam")]
    svc2 = FrameService(tree_from_snapshot(codec.unpack(codec.encode(store.last))), "srv-2", clock=FakeClock(),
                        store=store)
    svc2.start(alive=[])
    assert [d for d in svc2.tree.to_dicts() if d["name"] in ("mast", "mast/cam")] == before
    assert remove_static(svc2, "mast/cam").ok and "mast/cam" not in store.last["frames"]


def test_static_frames_survive_a_restart_with_the_file_store(tmp_path):
    """Journaled before the reply: a server killed right after (no snapshot since) restarts with
    the frame; a removal the same way."""
    from rfm_server.store import FileStore

    store = FileStore(tmp_path / "tree.snap")
    svc = make(store)
    svc.persist()  # the daemon's first snapshot at start
    assert static(svc).ok
    tree, data = FileStore(store.path).load()  # as after a SIGKILL: snapshot + journal replayed
    assert tree.frame_to_dict("mast/cam") == svc.tree.frame_to_dict("mast/cam")
    svc2 = FrameService(tree, "srv-2", clock=FakeClock(), store=FileStore(store.path))
    svc2.journal_seq = data.get("journal_seq", 0)
    svc2.start(alive=[], stale_since=data.get("stale_since"))
    assert is_static(svc2.tree.frame("mast/cam")) and not svc2.tree.frame("mast/cam").stale
    svc2.persist()
    assert remove_static(svc2, "mast/cam").ok
    tree, _ = FileStore(store.path).load()
    assert "mast/cam" not in tree


def test_define_static_refusals_name_what_was_wrong():
    svc = make()
    define(svc, "alice", "probe")
    before, seq = _tree_state(svc), svc.seq
    err = refused(static(svc, name="moon"), errors.DuplicateFrameError, "frame.name")
    assert "server configuration" in err["message"]
    err = refused(static(svc, name="probe"), errors.DuplicateFrameError, "frame.name")
    assert "'alice'" in err["message"]
    err = refused(static(svc, parent="eartth"), errors.UnknownFrameError, "frame.parent")
    assert "'eartth'" in err["message"] and "'earth'" in err["message"]  # the closest name
    err = refused(static(svc, motion={"kind": "sampled", "t": [0.0], "position": [[0.0, 0, 0]]}),
                  errors.InvalidDefinitionError, "frame.motion")
    assert "'sampled'" in err["message"] and "'fixed'" in err["message"] and STATIC_KINDS == ("fixed",)
    refused(static(svc, motion={"kind": "fixed", "orientation": [2.0, 0.0, 0.0, 0.0]}), errors.InvalidDefinitionError)
    refused(static(svc, motion={"kind": "fixed", "position": [float("nan"), 0.0, 0.0]}), errors.InvalidMessageError)
    refused(static(svc, name="cam*"), errors.InvalidMessageError, "frame.name")  # not a safe key chunk
    refused(static(svc, length_unit="furlong"), errors.InvalidMessageError)
    refused(call(svc, "admin", {"v": 1, "op": "define_static", "client_id": "ops"}), errors.InvalidMessageError)
    assert _tree_state(svc) == before and svc.seq == seq


def test_static_ops_go_on_the_admin_key_only_and_need_the_admin_action():
    svc = make()
    req = {"v": 1, "op": "define_static", "client_id": "ops", "frame": CAMERA}
    denied(call(svc, "define", req), "key", "operator request", "rfm/admin/ops")
    denied(call(svc, "admin", req, owner=None), "key", "rfm/admin/ops")  # the unscoped P/admin
    denied(call(svc, "admin", req, owner="alice"), "client_id")
    denied(call(svc, "define", {"v": 1, "op": "remove_static", "client_id": "ops", "name": "moon"}), "key",
           "rfm/admin/ops")
    assert "mast/cam" not in svc.tree and svc.seq == 0
    svc = make(policy=_policy(veh="writer", display="reader", ops="operator"))
    for cid, role in (("veh", "role 'writer'"), ("display", "role 'reader'"), ("stranger", "no role")):
        denied(static(svc, cid=cid), "client_id", role, "'admin'", f"rfm/admin/{cid}")
    assert static(svc, cid="ops").ok
    denied(remove_static(svc, "mast/cam", cid="veh"), "client_id", "'admin'")
    assert remove_static(svc, "mast/cam", cid="ops").ok and "mast/cam" not in svc.tree


def test_remove_static_and_its_refusals():
    store = MemoryStore()
    svc = make(store)
    assert static(svc).ok
    define(svc, "alice", "probe")
    before, seq = _tree_state(svc), svc.seq
    err = refused(remove_static(svc, "mast/cma"), errors.UnknownFrameError, "name")
    assert "'mast/cam'" in err["message"]  # the closest name
    err = refused(remove_static(svc, "probe"), errors.NotOwnerError, "name")
    assert "'alice'" in err["message"] and "rfm/define/alice" in err["message"]
    err = refused(remove_static(svc, "moon"), errors.NotOwnerError, "name")
    assert "configuration" in err["message"]
    # the owners' remove on P/define: not theirs, and the message says who removes it
    err = refused(call(svc, "define", {"v": 1, "op": "remove", "client_id": "alice", "name": "mast/cam"}),
                  errors.NotOwnerError, "client_id")
    assert "remove_static" in err["message"]
    define(svc, "alice", "mast/cam/lens", parent="mast/cam")
    err = refused(remove_static(svc, "mast/cam"), errors.InvalidDefinitionError, "name")
    assert "mast/cam/lens" in err["message"]
    assert call(svc, "define", {"v": 1, "op": "remove", "client_id": "alice", "name": "mast/cam/lens"}).ok
    assert _tree_state(svc) == before
    r = remove_static(svc, "mast/cam")
    assert r.ok and r.persisted and r.reply["op"] == "remove_static" and r.reply["frame"] is None
    reference_check("define_reply", r.reply)
    assert [(e["event"], e["name"]) for e in r.events] == [("removed", "mast/cam")]
    assert "mast/cam" not in svc.tree and "mast/cam" not in [d["name"] for d in store.last["frames"]]
    assert svc.seq > seq


def test_a_stale_frame_with_a_static_frame_below_it_says_who_removes_that():
    svc = make()
    define(svc, "alice", "probe")
    assert static(svc, parent="probe").ok
    svc.client_down("alice")
    assert svc.tree.frame("probe").stale and not svc.tree.frame("mast/cam").stale
    err = refused(call(svc, "admin", {"v": 1, "op": "remove_stale", "client_id": "ops", "name": "probe"}),
                  errors.InvalidDefinitionError, "name")
    assert "mast/cam" in err["message"] and "remove_static" in err["message"]
    # the path through the stale owner's frame is flagged, the static frame itself is not stale
    r = call(svc, "path", {"v": 1, "target": "sun", "source": "mast/cam"})
    assert r.reply["stale"] == ["probe"]
