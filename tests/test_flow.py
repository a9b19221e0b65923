"""Flow control of owners' updates: every sample sent is applied, or its sender is told.

Default tier (a server in this process, about 2 s in all): publishers flooding for a moment,
a client closing right after its last update, a raw publisher overflowing a tiny update queue,
a server that never acknowledges. Slow tier: the flood of docs/reliability.md (8 publisher
processes for 30 s, 2 querying processes; ``tests/flood.py``).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh

from clients.client import RfmClient, connect
from clients.processes import free_port
from rfm_server.frames import errors
from tests._decode import outcome
from tests._mutate import encoded, mutate
from rfm_server.protocol import codec
from rfm_server.service import RfmService, ServiceConfig

SAMPLED = {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]], "max_samples": 500}


def _server(**kw) -> RfmService:
    port = free_port()
    return RfmService(ServiceConfig(listen=[f"tcp/127.0.0.1:{port}"], **kw)).open()


def _endpoint(srv: RfmService) -> str:
    return srv.cfg.listen[0]


@pytest.fixture
def service():
    srv = _server()
    try:
        yield srv
    finally:
        srv.close()


def _flood(rfm: RfmClient, name: str, seconds: float, out: dict) -> None:
    pos = np.zeros((1, 3))
    n, t_end = 0, time.monotonic() + seconds
    while time.monotonic() < t_end:
        n += 1
        rfm.update(name, float(n), pos)
    out[name] = n


def test_publishers_flooding_lose_nothing_silently(service):
    clients = [connect(_endpoint(service), client_id=f"flow-{i}", wait_s=5.0) for i in range(4)]
    try:
        for i, c in enumerate(clients):
            c.define(f"flow{i}", "ssb", SAMPLED)
        sent: dict[str, int] = {}
        threads = [threading.Thread(target=_flood, args=(c, f"flow{i}", 1.0, sent)) for i, c in enumerate(clients)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(30)
        counts = [c.flush(10.0) for c in clients]
        status = clients[0].status()
    finally:
        for c in clients:
            c.close()
    total = sum(sent.values())
    assert total > 100
    assert [c["sent"] for c in counts] == [sent[f"flow{i}"] for i in range(4)]
    assert all(c["unacknowledged"] == 0 and c["refused"] == 0 for c in counts), counts
    assert status["updates_applied"] == total == sum(c["applied"] for c in counts)  # 0 silent losses
    assert status["stale_frames"] == []  # no link reset while the owners live
    assert all(c.unflushed is None for c in clients)


def test_a_client_closing_right_after_sending_loses_nothing(service):
    with connect(_endpoint(service), client_id="flow-closer", wait_s=5.0) as rfm:
        rfm.define("closer", "ssb", SAMPLED)
        for k in range(1, 2001):
            rfm.update("closer", float(k), [[float(k), 0.0, 0.0]])
    assert rfm.unflushed is None and rfm.flow()["applied"] == 2000
    assert service.state.stats.updates_applied == 2000
    assert service.tree.frame("closer").motion.window[1] == 2000.0


def test_a_full_update_queue_refuses_and_tells_the_sender():
    srv = _server(update_queue=8)
    try:
        with connect(_endpoint(srv), client_id="flow-raw", wait_s=5.0) as rfm:
            rfm.define("raw", "ssb", SAMPLED)
            pub = rfm.session.declare_publisher(f"rfm/update/{rfm.client_id}/raw",
                                                congestion_control=zenoh.CongestionControl.BLOCK)
            with srv.state.lock:  # the worker waits: the queue fills at once
                for k in range(1, 101):
                    msg = {"v": 1, "name": "raw", "client_id": rfm.client_id, "session": rfm.session_id, "seq": k,
                           "samples": {"t": np.array([float(k)]), "position": np.zeros((1, 3))}}
                    pub.put(codec.encode(msg))
                # the worker holds at most one batch (<= 8) and waits for the lock; 8 more queue up
                with srv._uq_cond:
                    assert srv._uq_cond.wait_for(
                        lambda: srv.state.stats.counts()[1].get("LimitExceededError", 0) >= 84, 5.0)
            pub.undeclare()
            with rfm._flow:  # raw puts: the library did not count them
                rfm._sent += 100
            counts = rfm.flush(5.0)
            assert counts["applied"] + counts["refused"] == 100 and counts["refused"] >= 84
            assert rfm.wait_refusals(1, 5.0)
            exc = rfm.refusals[-1]
            assert isinstance(exc, errors.LimitExceededError) and exc.field == "update_queue"
            assert "update queue is full" in str(exc)
            assert srv.state.stats.updates_applied == counts["applied"]
    finally:
        srv.close()


def test_update_waits_for_the_window_then_raises_if_no_acknowledgement(service):
    with connect(_endpoint(service), client_id="flow-window", wait_s=5.0, timeout_s=0.3) as rfm:
        rfm.define("win", "ssb", SAMPLED)
        rfm.window = 4
        rfm.update("win", 0.5, [[0.0, 0.0, 0.0]])
        rfm.flush(5.0)
        with service.state.lock:  # the server applies nothing meanwhile
            for k in range(1, 5):
                rfm.update("win", float(k), [[0.0, 0.0, 0.0]])
            with pytest.raises(errors.RequestTimeoutError, match="not acknowledged"):
                rfm.update("win", 5.0, [[0.0, 0.0, 0.0]])
            with pytest.raises(errors.RequestTimeoutError, match="4 of the 5 updates"):
                rfm.flush(0.1)
        assert rfm.flush(5.0) == {"sent": 5, "applied": 5, "refused": 0, "unacknowledged": 0, "window": 4}
        rfm.update("win", 5.0, [[0.0, 0.0, 0.0]])  # room again
        assert rfm.flush(5.0)["applied"] == 6


def test_an_update_whose_put_fails_is_not_counted_sent_and_the_next_one_goes(service):
    """The one-sample path counts an update sent before its put: a put that raises takes the
    count back (nothing waits for an acknowledgement that cannot come), the error reaches the
    caller, and the next update goes through the window as usual."""
    with connect(_endpoint(service), client_id="flow-putfail", wait_s=5.0) as rfm:
        rfm.define("pf", "ssb", SAMPLED)
        rfm.update("pf", 1.0, [0.0, 0.0, 0.0])
        assert rfm.flush(5.0)["sent"] == 1
        real = rfm._publisher("pf")

        class Failing:
            def put(self, raw):
                raise zenoh.ZError("the session is gone (test)")

            def undeclare(self):
                real.undeclare()

        rfm._publishers["pf"] = Failing()
        for position in ([1.0, 0.0, 0.0], np.array([[1.0, 0.0, 0.0]])):
            with pytest.raises(zenoh.ZError, match="test"):
                rfm.update("pf", 2.0, position)
        assert rfm.flow()["sent"] == 1 and rfm.flow()["unacknowledged"] == 0
        rfm._publishers["pf"] = real
        rfm.update("pf", 2.0, np.array([[2.0, 0.0, 0.0]]))
        assert rfm.flush(5.0) == {"sent": 2, "applied": 2, "refused": 0, "unacknowledged": 0, "window": rfm.window}


@pytest.mark.parametrize("window", [1, 3])
def test_threads_publishing_at_once_never_take_the_window_beyond_its_size(service, window):
    """Twelve threads of one client publish 40 updates each at once, the interpreter switching
    threads every microsecond, the acknowledgements freeing the window one by one: the room is
    seen and taken in one step (the fast path and the waiting one alike), so a watcher never
    sees more than ``window`` updates unacknowledged, and every update is applied."""
    import sys

    with connect(_endpoint(service), client_id=f"flow-threads-{window}", wait_s=5.0, timeout_s=10.0) as rfm:
        names = [f"thr{window}-{i}" for i in range(12)]
        for n in names:
            rfm.define(n, "ssb", SAMPLED)
        rfm.window = window
        most, done, go = [0], threading.Event(), threading.Barrier(len(names) + 1)

        def watch() -> None:
            go.wait(5.0)
            while not done.is_set():
                with rfm._flow_lock:
                    most[0] = max(most[0], rfm._sent - rfm._handled())

        def publish(name: str) -> None:
            go.wait(5.0)
            for k in range(1, 41):
                rfm.update(name, float(k), [float(k), 0.0, 0.0] if k % 2 else np.array([[float(k), 0.0, 0.0]]))

        switch = sys.getswitchinterval()
        sys.setswitchinterval(1e-6)
        try:
            watcher = threading.Thread(target=watch)
            threads = [threading.Thread(target=publish, args=(n,)) for n in names[1:]]
            for th in [watcher, *threads]:
                th.start()
            publish(names[0])
            for th in threads:
                th.join(30.0)
        finally:
            done.set()
            sys.setswitchinterval(switch)
        watcher.join(5.0)
        assert not any(th.is_alive() for th in [watcher, *threads])
        flow = rfm.flush(10.0)
        assert flow["applied"] == 12 * 40 and flow["refused"] == 0 and flow["unacknowledged"] == 0, flow
        assert 1 <= most[0] <= window, most[0]


def test_refused_updates_are_counted_as_handled(service):
    with connect(_endpoint(service), client_id="flow-refused", wait_s=5.0) as rfm:
        rfm.define("ref", "ssb", SAMPLED)
        rfm.update("ref", 1.0, [[0.0, 0.0, 0.0]])
        rfm.update("ref", 1.0, [[1.0, 0.0, 0.0]])  # not after the last sample (and not it): refused
        counts = rfm.flush(5.0)
        assert (counts["applied"], counts["refused"]) == (1, 1)
        assert rfm.wait_refusals(1, 5.0)


def test_a_server_that_never_acknowledges_turns_the_window_off(service, monkeypatch):
    """Backward compatibility: a server without acknowledgements (its status has no
    ``update_queue`` limit) costs one timeout, then updates flow as before."""
    monkeypatch.setattr(service, "_send_ack", lambda cid: None)
    monkeypatch.setattr(service.state, "update_queue", None)
    with connect(_endpoint(service), client_id="flow-old", wait_s=5.0, timeout_s=0.2) as rfm:
        rfm.define("old", "ssb", SAMPLED)
        rfm.window = 2
        for k in range(1, 6):
            rfm.update("old", float(k), [[0.0, 0.0, 0.0]])
        assert rfm.window is None and rfm.flow()["sent"] == 5
    assert rfm.unflushed is None


# ------------------------------------------------------------------ the sample messages' fast decoders
_A3 = {"dtype": "<f8", "shape": [1, 3], "data": bytes(24)}
_T1 = {"dtype": "<f8", "shape": [1], "data": bytes(8)}
_TEMPLATES = {
    "frame_update": {"v": 1, "name": "probe/cam", "client_id": "c-1", "seq": 3, "session": "0f" * 16,
                     "samples": {"t": _T1, "position": _A3, "velocity": _A3, "orientation": None}},
    "frame_definition": {"v": 1, "event": "updated", "name": "probe", "seq": 7, "server_id": "s1",
                         "topology_version": 2, "stale": False, "samples": {"t": _T1, "position": _A3}},
}
_VALUES = [None, 1, 1.0, True, 0, -1, 2.5, float("nan"), float("inf"), "x", "a b", "c-1", [], [1.0], [[1.0, 2.0, 3.0]],
           {}, _A3, _T1, {"dtype": "<f4", "shape": [1, 3], "data": bytes(12)},
           {"dtype": "<f8", "shape": [1, 3], "data": bytes(16)}, {"dtype": "<i4", "shape": [1], "data": bytes(4)},
           {"dtype": "<f8", "shape": [1], "data": b"\x00" * 7 + b"\x7f" + b""},
           {"dtype": "<f8", "shape": [1], "data": bytes.fromhex("000000000000f87f")},  # NaN
           {"dtype": "<f8", "shape": [1.0], "data": bytes(8)}, {"dtype": "<f8", "shape": [True], "data": bytes(8)},
           {"event": "updated"}, "updated", "snapshot", "bogus", {"kind": "fixed", "position": [0.0, 0.0, 0.0]},
           "0f" * 16, "0F" * 16, "0f" * 15, "0f" * 16 + "\n", 0x0f]  # sessions: valid, upper case, short, newline



def test_fast_sample_decoders_agree_with_the_general_path():
    """frame_update and frame_definition (the messages of every sample) take a fast decoder;
    on valid and damaged variants it gives the general path's result or error, exactly."""
    import copy
    import random

    fast, general = codec.schemas(), codec.SchemaSet()
    general.fast.clear()
    assert "frame_update" in fast.fast and "frame_definition" in fast.fast
    rng = random.Random(10)
    for i in range(1500):
        name = rng.choice(sorted(_TEMPLATES))
        msg = copy.deepcopy(_TEMPLATES[name])
        for _ in range(rng.randint(0, 3)):
            holder = msg["samples"] if rng.random() < 0.4 and isinstance(msg.get("samples"), dict) else msg
            mutate(rng, holder, ["extra", "seq", "session", "motion", "angular_velocity", "frame"], _VALUES)
        raw = encoded(msg)
        if raw is None:
            continue
        assert outcome(fast, name, raw) == outcome(general, name, raw), (i, name, msg)


@pytest.mark.slow
def test_flood_8_publishers_30s_2_queriers(tmp_path):
    """docs/reliability.md's flood figures: 0 silent losses, 0 link resets, bounded memory."""
    from tests.flood import flood

    r = flood(8, 30.0, 2, log_dir=tmp_path)
    print(r)
    assert r["sent"] > 0 and r["silent"] == 0, r
    assert r["link_resets"] == 0 and r["stale_while_alive"] == 0 and r["unflushed"] == 0, r
    assert r["errors"] == [] and r["queries"] > 0 and r["queries_failed"] == 0, r
    assert r["server_rss_mb"]["max"] < 400, r
