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
            pub = rfm.session.declare_publisher("rfm/update/raw", congestion_control=zenoh.CongestionControl.BLOCK)
            with srv.state.lock:  # the worker waits: the queue fills at once
                for k in range(1, 101):
                    msg = {"v": 1, "name": "raw", "client_id": rfm.client_id, "seq": k,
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


def test_refused_updates_are_counted_as_handled(service):
    with connect(_endpoint(service), client_id="flow-refused", wait_s=5.0) as rfm:
        rfm.define("ref", "ssb", SAMPLED)
        rfm.update("ref", 1.0, [[0.0, 0.0, 0.0]])
        rfm.update("ref", 1.0, [[0.0, 0.0, 0.0]])  # not after the last sample: refused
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
