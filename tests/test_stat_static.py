"""``rfm stat``, ``rfm static`` and ``rfm remove`` end to end: the programs as processes
against real server processes on free loopback ports; publishers at known rates in the test; no
sleeps (waits on replies and output lines, with deadlines); every process ended at teardown."""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest

from clients.processes import Child, free_port
from tests.conftest import _tracked

CLI = [sys.executable, "-m", "clients.programs.cli"]


@pytest.fixture
def cli(tmp_path: Path) -> Iterator[Any]:
    """``run(name, *args, stdout_only=False)`` -> ``rfm *args`` as a :class:`Child` (stderr in the
    log only with ``stdout_only``); every one ended (SIGINT first) at teardown."""
    yield from _tracked(lambda name, *args, stdout_only=False: Child(name, [*CLI, *args], tmp_path / f"{name}.log",
                                                                     split_stderr=stdout_only),
                        lambda p: p.stop(signal.SIGINT, 20.0))


def finished(p: Child, timeout_s: float = 60.0) -> tuple[int, str]:
    """Exit code and output of a program that ends by itself."""
    rc = p.wait(timeout_s)
    return rc, p.text()


class Publisher:
    """An owner publishing one-sample updates of its sampled frame at ``rate_hz`` (deadline
    scheduled: sample k at start + k / rate) from a thread, until :meth:`stop`."""

    def __init__(self, client: Any, name: str, rate_hz: float) -> None:
        self.client, self.name, self.rate_hz = client, name, rate_hz
        client.define(name, "earth", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]]})
        self.count = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"pub-{name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t0 = time.monotonic()
        while True:
            k = self.count + 1
            if self._stop.wait(max(t0 + k / self.rate_hz - time.monotonic(), 0.0)):
                return
            self.client.update(self.name, [float(k)], [[float(k), 0.0, 0.0]])
            self.count = k

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10.0)


def test_stat_json_rates_are_the_publishers_and_the_delays_are_measured(server, client_factory, cli):
    pubs = []
    try:
        for name, rate in (("stat-slow", 20.0), ("stat-fast", 50.0)):
            pubs.append(Publisher(client_factory(server, client_id=f"{name}-owner"), name, rate))
        p = cli("stat", "stat", "--endpoint", server.endpoint, "--window", "2.5", "--json", stdout_only=True)
        rc, out = finished(p)
    finally:
        for pub in pubs:
            pub.stop()
    assert rc == 0, out
    doc = json.loads(out)
    assert doc["window_s"] == 2.5 and doc["server_id"] and "synchronis" in doc["clocks"]
    for pub in pubs:
        f = doc["frames"][pub.name]
        assert f["owner"] == f"{pub.name}-owner" and not f["stale"] and not f["static"]
        assert f["rate_hz"] == pytest.approx(pub.rate_hz, rel=0.10), (pub.name, f)
        assert f["updates"] >= 0.8 * 2.5 * pub.rate_hz, f
        # one machine, one clock: delays are small and positive; every update carried both times
        for key in ("owner_to_server_s", "server_to_listener_s"):
            d = f[key]
            assert d["n"] == f["updates"] and 0.0 <= d["min"] <= d["p50"] <= d["max"] < 2.0, (key, d)
        assert 0.0 <= f["age_s"] < 2.0, f
        srv = f["server"]  # the server's own view over its 10 s window: the same rate
        assert srv["rate_hz"] == pytest.approx(pub.rate_hz, rel=0.10) and srv["updates"] >= f["updates"]
        assert 0.0 <= srv["delay_p50_s"] <= srv["delay_max_s"] < 2.0
    quiet = doc["frames"]["moon"]
    assert quiet["updates"] == 0 and quiet["rate_hz"] is None and quiet["server"] is None and quiet["owner"] is None
    req = doc["requests"]
    assert req["served"]["define"] >= 2 and req["updates_applied"] >= sum(
        doc["frames"][p.name]["updates"] for p in pubs)
    assert {"p50", "p90", "p99", "max", "n"} <= set(req["latency_us"]["define"])


def test_stat_text_and_watch(server, client_factory, cli):
    pub = Publisher(client_factory(server, client_id="watched-owner"), "watched", 20.0)
    try:
        p = cli("stat-watch", "stat", "--endpoint", server.endpoint, "--window", "0.5", "--watch", "--json",
                stdout_only=True)
        lines = [json.loads(p.read_line(60.0)) for _ in range(2)]  # stdout: one JSON line per window
        assert p.stop(signal.SIGINT, 20.0) == 130
        assert len(lines) == 2 and all(d["frames"]["watched"]["updates"] > 0 for d in lines)
        rc, out = finished(cli("stat-text", "stat", "--endpoint", server.endpoint, "--window", "0.5"))
    finally:
        pub.stop()
    assert rc == 0, out
    head = next(line for line in out.splitlines() if line.startswith("frame "))
    for col in ("rate Hz", "owner->server ms", "server->here ms", "last s", "flags"):
        assert col in head
    row = next(line for line in out.splitlines() if line.startswith("watched "))
    assert "watched-owner" in row
    assert "synchronised clocks" in out and "server requests:" in out


def _frame(client: Any, name: str) -> dict:
    return next(fd for fd in client.frames()["frames"] if fd["name"] == name)


def _wait_gone(client: Any, client_id: str, timeout_s: float = 20.0) -> None:
    """Until the server no longer lists ``client_id`` alive (its token went), by its replies."""
    deadline = time.monotonic() + timeout_s
    while client_id in client.status()["clients_alive"]:
        assert time.monotonic() < deadline, f"{client_id} still alive after {timeout_s} s"


def test_static_survives_a_restart_and_never_goes_stale(server_factory, client_factory, cli, tmp_path):
    snap = tmp_path / "tree.snap"
    srv = server_factory("--snapshot", str(snap))
    rc, out = finished(cli("static", "static", "mast/cam", "earth", "--endpoint", srv.endpoint, "--client-id",
                           "ops-static", "--position", "1", "2", "3", "--rpy", "0", "0", "90", "--length-unit", "m"))
    assert rc == 0, out
    assert "static frame mast/cam in earth" in out and str(snap) in out and "never stale" in out
    c = client_factory(srv, client_id="checker")
    _wait_gone(c, "ops-static")  # the command has exited and the server has seen its token go
    fd = _frame(c, "mast/cam")
    assert fd["owner"] is None and not fd["stale"] and fd["metadata"]["rfm"] == {"static": True, "by": "ops-static"}
    assert "mast/cam" not in c.status()["stale_frames"]
    r = c.lookup("earth", "mast/cam", 0.0)
    assert r.stale == []
    np.testing.assert_allclose(r.transform.apply(np.zeros(3)), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(r.transform.apply(np.array([1000.0, 0.0, 0.0])), [1.0, 3.0, 3.0], atol=1e-9)
    c.close()
    srv.kill()  # SIGKILL: nothing written at shutdown; the definition was journaled before the reply
    srv2 = server_factory("--snapshot", str(snap))
    c2 = client_factory(srv2, client_id="checker2")
    fd2 = _frame(c2, "mast/cam")
    assert fd2["owner"] is None and not fd2["stale"] and fd2["motion"] == fd["motion"]
    assert (fd2["length_unit"], fd2["parent"]) == ("m", "earth")
    np.testing.assert_allclose(c2.lookup("earth", "mast/cam", 0.0).transform.apply(np.zeros(3)), [1.0, 2.0, 3.0])
    assert "mast/cam" not in c2.status()["stale_frames"]


def test_remove_an_owners_frame_and_a_static_frame(server, client_factory, cli):
    owner = client_factory(server, client_id="leaver")
    owner.define("leaver/probe", "earth", {"kind": "fixed", "position": [7000.0, 0.0, 0.0]})
    owner.close()  # gone: its frame stale, its client id free
    live = client_factory(server, client_id="stayer")
    live.define("stayer/probe", "earth", {"kind": "fixed", "position": [8000.0, 0.0, 0.0]})
    ep = ["--endpoint", server.endpoint]
    rc, out = finished(cli("static", "static", "lidar", "earth", *ep, "--quaternion", "1", "0", "0", "0"))
    assert rc == 0, out
    runs = {  # all at once: each is a process of its own
        "owner": cli("rm-owner", "remove", "leaver/probe", *ep, "--client-id", "leaver"),
        "static": cli("rm-static", "remove", "lidar", *ep),
        "not-yours": cli("rm-not-yours", "remove", "stayer/probe", *ep),
        "not-static": cli("rm-not-static", "remove", "moon", *ep),
        "unknown": cli("rm-unknown", "remove", "stayer/prboe", *ep),
    }
    results = {k: finished(p) for k, p in runs.items()}
    assert results["owner"] == (0, "removed leaver/probe (owner leaver)"), results["owner"]
    assert results["static"] == (0, "removed static frame lidar"), results["static"]
    for key, words in (("not-yours", ["'stayer/probe' is not yours", "'stayer'"]),
                       ("not-static", ["'moon' is not static", "configuration"]),
                       ("unknown", ["unknown frame 'stayer/prboe'", "did you mean stayer/probe"])):
        rc, out = results[key]
        assert rc == 2 and len(out.splitlines()) == 1 and out.startswith("rfm remove: "), (key, out)
        for w in words:
            assert w in out, (key, out)
    names = live.list_frames()
    assert "leaver/probe" not in names and "lidar" not in names and "stayer/probe" in names and "moon" in names


def test_refusals_are_one_line_and_a_non_zero_exit(server, cli):
    ep = ["--endpoint", server.endpoint]
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    runs = {
        "unsafe": (cli("bad-name", "static", "cam*", "earth", *ep), 2, ["'cam*'", "not a safe zenoh key"]),
        "unsafe-remove": (cli("bad-rm", "remove", "a//b", *ep), 2, ["'a//b'"]),
        "number": (cli("bad-number", "static", "cam", "earth", *ep, "--position", "1", "nan", "0"), 2,
                   ["--position", "'nan'"]),
        "quaternion": (cli("bad-quat", "static", "cam", "earth", *ep, "--quaternion", "0", "0", "0", "0"), 2,
                       ["not a unit quaternion"]),
        "parent": (cli("bad-parent", "static", "cam", "eartj", *ep), 2, ["'eartj'", "did you mean 'earth'"]),
        "taken": (cli("taken", "static", "moon", "earth", *ep), 2, ["'moon' already exists"]),
        "unit": (cli("bad-unit", "static", "cam", "earth", *ep, "--length-unit", "furlong"), 2,
                 ["--length-unit", "'furlong'"]),
        "window": (cli("bad-window", "stat", *ep, "--window", "0"), 2, ["--window"]),
        "no-server": (cli("no-server", "stat", "--endpoint", nowhere, "--wait", "1"), 3, [nowhere, "1 s"]),
    }
    for key, (p, code, words) in runs.items():
        rc, out = finished(p)
        lines = [x for x in out.splitlines() if "waiting up to" not in x]  # the stated wait, told at once
        assert rc == code and len(lines) == 1, (key, rc, out)
        for w in words:
            assert w in lines[0], (key, out)
    assert "waiting up to 1 s" in runs["no-server"][0].text()


def test_updates_carry_the_send_time_and_stop_for_a_server_that_refuses_it(server, client_factory, session_factory):
    """The events of a client's updates carry the server's receive time and the owner's send time;
    told by a server that the field is unknown (what an older server says), the client sends its
    next updates without it, and they are applied."""
    from types import SimpleNamespace

    import msgpack
    from _wait import Collector

    from rfm_server.frames import errors
    from rfm_server.protocol import codec

    events = Collector()
    s = session_factory(server.port)
    sub = s.declare_subscriber("rfm/frames/timed", lambda smp: events.append(msgpack.unpackb(smp.payload.to_bytes())))
    c = client_factory(server, client_id="timed-owner")
    c.define("timed", "earth", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]]})
    before = time.time()
    c.update("timed", [1.0], [[1.0, 0.0, 0.0]])
    events.wait_for(lambda evs: any(e["event"] == "updated" for e in evs), 20, "the first update's event")
    ev = next(e for e in events.snapshot() if e["event"] == "updated")
    assert before <= ev["sent"] <= ev["received"] <= time.time()
    old = codec.error_to_wire(errors.InvalidMessageError("frame_update: sent: unknown field 'sent'", "sent"))
    c._on_refused(SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: codec.encode(old))))
    assert c.send_time is False
    c.update("timed", [2.0], [[2.0, 0.0, 0.0]])
    events.wait_for(lambda evs: sum(e["event"] == "updated" for e in evs) >= 2, 20, "the second update's event")
    ev2 = [e for e in events.snapshot() if e["event"] == "updated"][1]
    assert "sent" not in ev2 and ev2["received"] >= ev["received"]
    assert c.flush()["refused"] == 0
    sub.undeclare()
