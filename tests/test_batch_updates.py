"""Batches of updates (``frame_update_batch`` on ``P/updates/<client_id>``): many frames' samples
in one message, applied in order per frame, none lost; a bad entry refused alone, told to its
sender with a code and a field naming the entry; a batch refused as a whole counted for all of
its entries; the one-frame ``frame_update`` still accepted beside it.

A server in this process (real zenoh sessions on 127.0.0.1), or the pure ``FrameService``.
"""

from __future__ import annotations

import copy
import random
import threading

import msgpack
import numpy as np
import pytest
import zenoh

from clients.client import connect
from clients.processes import free_port
from rfm_server.frames import errors
from rfm_server.frames.tree import FrameTree
from rfm_server.protocol import codec
from rfm_server.protocol.handlers import FrameService
from rfm_server.service import RfmService, ServiceConfig
from tests._mutate import encoded, mutate

SAMPLED = {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]], "max_samples": 2000}
SESSION = "0f" * 16


@pytest.fixture
def service():
    port = free_port()
    srv = RfmService(ServiceConfig(listen=[f"tcp/127.0.0.1:{port}"])).open()
    try:
        yield srv
    finally:
        srv.close()


def _endpoint(srv: RfmService) -> str:
    return srv.cfg.listen[0]


class Events:
    """The ``updated`` events with samples seen on ``rfm/frames/**``: sample times per frame."""

    def __init__(self, session: zenoh.Session) -> None:
        self.times: dict[str, list[float]] = {}
        self.events: dict[str, int] = {}
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber("rfm/frames/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        ev = codec.decode(sample.payload.to_bytes(), "frame_definition")
        if ev["event"] != "updated" or "samples" not in ev:
            return
        with self.cond:
            self.times.setdefault(ev["name"], []).extend(np.atleast_1d(ev["samples"]["t"]).tolist())
            self.events[ev["name"]] = self.events.get(ev["name"], 0) + 1
            self.cond.notify_all()

    def wait_count(self, n: int, timeout_s: float = 10.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: sum(map(len, self.times.values())) >= n, timeout_s)

    def close(self) -> None:
        self.sub.undeclare()


def test_batches_are_applied_in_order_per_frame_and_none_is_lost(service):
    """4 frames x 300 entries in batches of 64 (entries of one frame spread over many messages,
    some carrying 3 samples), sent from two threads of one client for two of the frames each:
    every sample applied and published once, in order per frame, one event per entry."""
    with connect(_endpoint(service), client_id="batch-order", wait_s=5.0) as rfm:
        names = [f"b{i}" for i in range(4)]
        for n in names:
            rfm.define(n, "ssb", SAMPLED)
        events = Events(rfm.session)
        try:
            rfm.batch_max = 64

            def send(mine: list[str]) -> None:
                items = []
                for k in range(1, 301):
                    for n in mine:
                        if k % 10 == 0:  # every tenth entry: 3 samples of its frame
                            t = [k - 0.75, k - 0.5, k - 0.25]
                            items.append((n, t, np.full((3, 3), float(k))))
                        else:
                            items.append((n, float(k), [[float(k), 0.0, 0.0]]))
                for j in range(0, len(items), 50):  # several calls, each split in messages
                    rfm.update_many(items[j:j + 50], merge=False)

            threads = [threading.Thread(target=send, args=(names[i::2],)) for i in range(2)]
            for th in threads:
                th.start()
            for th in threads:
                th.join(30)
            counts = rfm.flush(10.0)
            per_frame = 300 + 30 * 2  # 270 one-sample entries and 30 three-sample ones
            assert events.wait_count(4 * per_frame), events.times.keys()
        finally:
            events.close()
    assert counts == {"sent": 1200, "applied": 1200, "refused": 0, "unacknowledged": 0, "window": 256}
    assert service.state.stats.updates_applied == 1200
    for n in names:
        ts = events.times[n]
        assert len(ts) == per_frame and ts == sorted(ts) and len(set(ts)) == per_frame, n  # once, in order
        assert events.events[n] == 300  # one event per entry
        m = service.tree.frame(n).motion
        assert m.window[1] == 299.75 and len(m) == per_frame + 1  # entry 300 held 3 samples
    assert rfm.refusal_count == 0


def test_a_bad_entry_is_refused_alone_with_a_field_naming_it(service):
    """Entries for an unknown frame, another client's frame, a NaN position and a time not after
    the frame's last: each refused alone (its code, field ``updates[<i>]...``, the frame named);
    the good entries around them applied; the acks count 2 applied, 4 refused."""
    with connect(_endpoint(service), client_id="batch-other", wait_s=5.0) as other, \
            connect(_endpoint(service), client_id="batch-bad", wait_s=5.0) as rfm:
        other.define("theirs", "ssb", SAMPLED)
        rfm.define("mine", "ssb", SAMPLED)
        rfm.update("mine", 5.0, [[5.0, 0.0, 0.0]])
        rfm.flush(5.0)
        n = rfm.update_many(merge=False, updates=[
            ("mine", 6.0, [[6.0, 0.0, 0.0]]),
            ("nosuch", 1.0, [[0.0, 0.0, 0.0]]),
            ("theirs", 1.0, [[0.0, 0.0, 0.0]]),
            ("mine", 7.0, [[np.nan, 0.0, 0.0]]),
            ("mine", 6.0, [[0.0, 0.0, 0.0]]),  # not after 6.0
            ("mine", 8.0, [[8.0, 0.0, 0.0]]),
        ])
        assert n == 6
        counts = rfm.flush(5.0)
        assert rfm.wait_refusals(4, 5.0)
        refusals = list(rfm.refusals)
        assert "theirs" not in service.tree.frames() or service.tree.frame("theirs").motion.window[1] == 0.0
    assert (counts["applied"], counts["refused"]) == (3, 4)  # the single update, entries 0 and 5
    got = sorted((r.field, type(r), r.code) for r in refusals)
    assert got == sorted([
        ("updates[1].name", errors.UnknownFrameError, 2),
        ("updates[2].name", errors.NotOwnerError, 11),
        ("updates[3].samples.position", errors.InvalidMessageError, 12),
        ("updates[4].samples.t", errors.InvalidDefinitionError, 7),
    ]), got
    by_field = {r.field: str(r) for r in refusals}
    assert "'nosuch'" in by_field["updates[1].name"] and "'theirs'" in by_field["updates[2].name"]
    assert "'mine'" in by_field["updates[3].samples.position"] and "non-finite" in by_field["updates[3].samples.position"]
    m = service.tree.frame("mine").motion
    assert m.window == (0.0, 8.0) and len(m) == 4  # 0, 5, 6, 8: the good entries, in order


def _raw_batch(cid: str, session: str, entries: list, **extra) -> bytes:
    return codec.encode({"v": 1, "client_id": cid, "session": session, "seq": 1, "updates": entries, **extra})


def test_a_batch_refused_as_a_whole_counts_every_entry(service):
    """A batch on another client's key, one with an unknown field in its envelope, one that does
    not decode: one refusal each (AccessDeniedError client_id, InvalidMessageError naming the
    field), every entry of the first two counted as refused; nothing applied."""
    with connect(_endpoint(service), client_id="batch-whole", wait_s=5.0) as rfm:
        rfm.define("w", "ssb", SAMPLED)
        entries = [{"name": "w", "samples": {"t": np.array([float(k)]), "position": np.zeros((1, 3))}}
                   for k in range(1, 6)]
        s = rfm.session
        # the key of another client, naming this one
        s.put("rfm/updates/batch-intruder", _raw_batch(rfm.client_id, rfm.session_id, entries))
        s.put(f"rfm/updates/{rfm.client_id}", _raw_batch(rfm.client_id, rfm.session_id, entries, colour="red"))
        s.put(f"rfm/updates/{rfm.client_id}", b"\xc1 not msgpack")
        with rfm._flow:  # raw puts: the library did not count them (5 + 1 undecodable)
            rfm._sent += 6
        assert rfm.wait_refusals(2, 5.0)
        counts = rfm.flush(5.0)
        refusals = list(rfm.refusals)
    # the intruder's key counts for the intruder (its owner chunk), not for batch-whole
    assert (counts["applied"], counts["refused"]) == (0, 6)
    fields = sorted((type(r).__name__, r.field) for r in refusals)
    assert ("InvalidMessageError", "colour") in fields and ("InvalidMessageError", "<payload>") in fields, fields
    assert service.tree.frame("w").motion.window[1] == 0.0
    assert service.state.stats.updates_applied == 0


def test_items_of_one_frame_merge_into_one_entry_and_event(service):
    """update_many's default: the items of one frame in a call are one entry (its samples in
    order), one event per frame per call; flow control counts the entries."""
    with connect(_endpoint(service), client_id="batch-merge", wait_s=5.0) as rfm:
        for n in ("m0", "m1"):
            rfm.define(n, "ssb", SAMPLED)
        events = Events(rfm.session)
        try:
            for call in range(10):
                items = [(f"m{i % 2}", float(call * 10 + i // 2 + 1), [[float(i), 0.0, 0.0]]) for i in range(20)]
                assert rfm.update_many(items) == 2
            counts = rfm.flush(5.0)
            assert events.wait_count(200)
        finally:
            events.close()
    assert (counts["sent"], counts["applied"]) == (20, 20)
    for n in ("m0", "m1"):
        assert events.events[n] == 10 and events.times[n] == [float(x) for x in range(1, 101)]
        assert len(service.tree.frame(n).motion) == 101


def test_one_frame_updates_still_work_beside_batches(service):
    """update() (frame_update on P/update/<id>/<name>) and update_many() on the same frame, one
    after the other: all applied in order."""
    with connect(_endpoint(service), client_id="batch-mixed", wait_s=5.0) as rfm:
        rfm.define("mix", "ssb", SAMPLED)
        for k in range(1, 61):
            if k % 3:
                rfm.update("mix", float(k), [[float(k), 0.0, 0.0]])
            else:
                rfm.update_many([("mix", float(k), [[float(k), 0.0, 0.0]])])
        counts = rfm.flush(5.0)
    assert counts["applied"] == 60 and counts["refused"] == 0
    m = service.tree.frame("mix").motion
    assert len(m) == 61 and m.window == (0.0, 60.0)


def test_update_many_refuses_a_malformed_item_before_sending(service):
    with connect(_endpoint(service), client_id="batch-args", wait_s=5.0) as rfm:
        rfm.define("args", "ssb", SAMPLED)
        with pytest.raises(errors.InvalidMessageError) as exc:
            rfm.update_many([("args", 1.0, [[0.0, 0.0, 0.0]]), ("args", 2.0)])
        assert exc.value.field == "updates[1]"
        assert rfm.flow()["sent"] == 0


# ------------------------------------------------------------------ the pure service


def _svc() -> FrameService:
    svc = FrameService(FrameTree("ssb", "AU", "s"), "s1")
    svc.client_up("c1")
    for name in ("p", "q"):
        fd = {"name": name, "parent": "ssb", "motion": dict(SAMPLED)}
        assert svc.handle("define", {"v": 1, "op": "define", "client_id": "c1", "frame": fd}, "c1").ok
    return svc


def _entries(*names_times):
    return [{"name": n, "samples": {"t": np.array([t]), "position": np.zeros((1, 3))}} for n, t in names_times]


def test_keys_naming_no_client_are_refused_and_counted_for_nobody():
    svc = _svc()
    raw = _raw_batch("c1", SESSION, _entries(("p", 1.0)))
    for key, told in [("rfm/updates", None), ("rfm/updates/c1/p", "c1"), ("rfm/updates/a b", None)]:
        [r] = svc.update_batch(key, raw)
        assert isinstance(r.error, errors.AccessDeniedError) and r.error.field == "key", key
        assert r.counted is False and r.refused_to == told, key
        assert "rfm/updates/c1" in r.error.message
    assert svc.tree.frame("p").motion.window[1] == 0.0


def test_a_bad_envelope_is_refused_even_when_every_entry_is_bad():
    """No client id, or a session that is not one, beside entries that all fail: the message is
    refused as a whole naming the envelope's field (never an internal error), nothing bound."""
    svc = _svc()
    for msg, field, says in [({"v": 1, "updates": [{"name": "p"}]}, "<message>", "missing required field 'client_id'"),
                             ({"v": 1, "client_id": "c1", "session": 5, "updates": [{"name": "p"}, {}]}, "session",
                              "session")]:
        [r] = svc.update_batch("rfm/updates/c1", codec.encode(msg))
        assert isinstance(r.error, errors.InvalidMessageError) and r.error.field == field, r.reply
        assert says in r.error.message
        assert r.count == len(msg["updates"]) and r.refused_to == "c1"
    assert "c1" not in svc.sessions


def test_the_session_binding_holds_for_batches():
    """The first write binds the client id to its session; a batch from another session is
    refused as a whole (field session), whatever its entries."""
    svc = _svc()
    [ok] = svc.update_batch("rfm/updates/c1", _raw_batch("c1", SESSION, _entries(("p", 1.0))))
    assert ok.ok and svc.sessions["c1"] == SESSION
    [r] = svc.update_batch("rfm/updates/c1", _raw_batch("c1", "ab" * 16, _entries(("p", 2.0), ("q", 2.0))))
    assert isinstance(r.error, errors.AccessDeniedError) and r.error.field == "session" and r.count == 2
    assert svc.tree.frame("p").motion.window[1] == 1.0 and svc.tree.frame("q").motion.window[1] == 0.0


def test_entries_with_motion_and_samples_together():
    """An entry with motion (a fixed frame's new position) beside sample entries; an entry that
    fails its schema (no samples nor motion) refused alone with its index."""
    svc = _svc()
    fd = {"name": "fx", "parent": "ssb", "motion": {"kind": "fixed", "position": [1.0, 0.0, 0.0]}}
    assert svc.handle("define", {"v": 1, "op": "define", "client_id": "c1", "frame": fd}, "c1").ok
    ents = _entries(("p", 1.0)) + [{"name": "fx", "motion": {"kind": "fixed", "position": [2.0, 0.0, 0.0]}},
                                   {"name": "q"}] + _entries(("q", 1.0))
    seq0 = svc.seq
    rs = svc.update_batch("rfm/updates/c1", _raw_batch("c1", SESSION, ents))
    assert [r.ok for r in rs] == [True, True, False, True]
    assert rs[2].error.field == "updates[2]" and "'q'" in rs[2].error.message
    assert [r.events[0]["seq"] for r in rs if r.ok] == [seq0 + 1, seq0 + 2, seq0 + 3]  # one event per entry
    assert svc.tree.frame("fx").motion.position.tolist() == [2.0, 0.0, 0.0]


_A3 = {"dtype": "<f8", "shape": [1, 3], "data": bytes(24)}
_T1 = {"dtype": "<f8", "shape": [1], "data": bytes(8)}
_BATCH = {"v": 1, "client_id": "c-1", "session": SESSION, "seq": 3, "sent": 1.5,
          "updates": [{"name": "a", "samples": {"t": _T1, "position": _A3}},
                      {"name": "b/c", "samples": {"t": _T1, "position": _A3, "velocity": _A3, "orientation": None}}]}
_VALUES = [None, 1, 1.0, True, -1, float("nan"), float("inf"), "x", "a b", [], [1.0], {}, _A3, _T1,
           {"dtype": "<f8", "shape": [1, 3], "data": bytes(16)}, {"dtype": "<f8", "shape": [1], "data": bytes.fromhex("000000000000f87f")},
           {"kind": "fixed", "position": [0.0, 0.0, 0.0]}, SESSION, "0F" * 16]


def _batch_outcome(ss, raw):
    try:
        msg, entries = codec.decode_update_batch(raw, schema_set=ss)
    except errors.FrameError as exc:
        return ("error", type(exc).__name__, exc.field, str(exc))
    return ("ok", repr(codec.to_wire({k: v for k, v in msg.items() if k != "updates"})),
            [(e.index, repr(codec.to_wire(e.entry)), e.error and (type(e.error).__name__, e.error.field, str(e.error)))
             for e in entries])


def test_the_fast_batch_decoder_agrees_with_the_general_path():
    fast, general = codec.schemas(), codec.SchemaSet()
    general.fast.clear()
    assert "frame_update_batch" in fast.fast
    rng = random.Random(14)
    for i in range(1500):
        msg = copy.deepcopy(_BATCH)
        for _ in range(rng.randint(0, 3)):
            r = rng.random()
            if r < 0.3:
                holder = rng.choice(msg["updates"]) if isinstance(msg.get("updates"), list) and msg["updates"] else msg
            elif r < 0.5 and isinstance(msg.get("updates"), list) and msg["updates"] \
                    and isinstance(msg["updates"][0], dict) and isinstance(msg["updates"][0].get("samples"), dict):
                holder = msg["updates"][0]["samples"]
            else:
                holder = msg
            if not isinstance(holder, dict):
                continue
            mutate(rng, holder, ["extra", "seq", "session", "motion", "updates", "name"], _VALUES)
        raw = encoded(msg)
        if raw is None:
            continue
        a, b = _batch_outcome(fast, raw), _batch_outcome(general, raw)
        assert a == b, (i, msg)
    # the general path's per-entry refusals, as a reference validator sees the entries
    raw = msgpack.packb({**_BATCH, "updates": [_BATCH["updates"][0], {"name": "x"}]})
    _, entries = codec.decode_update_batch(raw)
    assert entries[0].error is None and entries[1].error.field == "updates[1]"


def test_an_empty_batch_is_refused_by_both_decoders_naming_updates():
    """``updates: []`` fails the schema (minItems 1): the batch decoder (fast schema set and the
    general one) and the general message decoder all refuse it, InvalidMessageError field updates."""
    raw = _raw_batch("c1", SESSION, [])
    fast, general = codec.schemas(), codec.SchemaSet()
    general.fast.clear()
    a, b = _batch_outcome(fast, raw), _batch_outcome(general, raw)
    assert a == b and a[:3] == ("error", "InvalidMessageError", "updates"), (a, b)
    with pytest.raises(errors.InvalidMessageError) as info:
        codec.decode(raw, "frame_update_batch")
    assert info.value.field == "updates" and "0 items" in str(info.value)
    svc = _svc()
    [r] = svc.update_batch("rfm/updates/c1", raw)
    assert isinstance(r.error, errors.InvalidMessageError) and r.error.field == "updates"
    assert r.refused_to == "c1" and r.count == 1 and svc.stats.updates_applied == 0


def test_the_server_tells_the_sender_of_an_empty_batch(service):
    """An empty batch on the owner's key reaches the owner as a refusal (P/refused/<id>) naming
    ``updates``; the owner's next batch is applied."""
    with connect(_endpoint(service), client_id="batch-empty", wait_s=5.0) as rfm:
        rfm.define("e", "ssb", SAMPLED)
        rfm.session.put(f"rfm/updates/{rfm.client_id}", _raw_batch(rfm.client_id, rfm.session_id, []))
        with rfm._flow:  # a raw put: the library did not count it (one refused in the acknowledgements)
            rfm._sent += 1
        assert rfm.wait_refusals(1, 5.0)
        [r] = list(rfm.refusals)
        assert isinstance(r, errors.InvalidMessageError) and r.field == "updates", r
        assert "0 items" in str(r)
        rfm.update_many([("e", 1.0, [1.0, 2.0, 3.0])])
        counts = rfm.flush(5.0)
    assert (counts["applied"], counts["refused"]) == (1, 1), counts
    assert service.tree.frame("e").motion.window[1] == 1.0
