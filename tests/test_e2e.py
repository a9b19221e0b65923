"""End to end: server, vehicles, monitor and display as separate processes over loopback.

One short scenario (about 8 s wall): two heliocentric vehicles on the paper's orbit, one plain
float32 and one in an intermediate frame, in differently rotated navigation frames, and one
Earth-orbiting vehicle in an intermediate frame under the Kepler-moving Earth. The test
listens to the same zenoh traffic (states and errors) and checks the monitor's errors, the
display's recording, and every exit code. Processes come from the ``procs`` fixture
(``tests/conftest.py``, :class:`clients.processes.Child`).
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

from clients.processes import REPO, Child
from rfm_server.protocol import codec


class Tap:
    """The test's own subscriber to states and errors (to compare with what others did);
    :meth:`wait` wakes on every message."""

    def __init__(self, session: Any, prefix: str = "rfm") -> None:
        self.states: dict[str, list[dict[str, Any]]] = {}
        self.errors: dict[str, list[dict[str, Any]]] = {}
        self.lock = threading.Condition()
        self.subs = [session.declare_subscriber(f"{prefix}/state/*", self._state),
                     session.declare_subscriber(f"{prefix}/error/*", self._error)]

    def _state(self, s: Any) -> None:
        m = codec.decode(s.payload.to_bytes(), "vehicle_state")
        with self.lock:
            self.states.setdefault(m["vehicle"], []).append(m)
            self.lock.notify_all()

    def _error(self, s: Any) -> None:
        m = codec.decode(s.payload.to_bytes(), "vehicle_error")
        with self.lock:
            self.errors.setdefault(m["vehicle"], []).append(m)
            self.lock.notify_all()

    def wait(self, predicate: Callable[["Tap"], Any], timeout_s: float, what: str) -> None:
        """Return once ``predicate(tap)`` holds (checked on every message received)."""
        with self.lock:
            if not self.lock.wait_for(lambda: predicate(self), timeout_s):
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def read_rrd(path: Path) -> dict[str, list[Any]]:
    """Entity path -> list of record batches."""
    from rerun.chunk import RrdReader

    out: dict[str, list[Any]] = {}
    for ch in RrdReader(str(path)).stream():
        out.setdefault(ch.entity_path, []).append(ch.to_record_batch())
    return out


def rrd_points(batches: list[Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(state seq, sim_time in s, positions (N, 3)) of the Points3D rows, in seq order."""
    import pyarrow as pa

    seqs, ts, ps = [], [], []
    for rb in batches:
        col = rb.column("Points3D:positions").to_pylist()
        tcol = rb.column("sim_time").cast(pa.int64()).to_pylist()
        scol = rb.column("state_seq").to_pylist()
        for q, t, p in zip(scol, tcol, col):
            if p:
                seqs.append(q)
                ts.append(t * 1e-9)
                ps.append(p[0])
    order = np.argsort(seqs, kind="stable")
    return np.asarray(seqs)[order], np.asarray(ts)[order], np.asarray(ps, dtype=np.float64)[order]


VEHICLES = {
    "helio-plain": ["--preset", "helio", "--frames", "plain", "--nav-rotation", "20", "--nav-tilt", "10"],
    "helio-if": ["--preset", "helio", "--frames", "intermediate", "--nav-rotation", "-35", "--M", "90"],
    "earth-sat": ["--preset", "earth", "--frames", "intermediate"],
}


def test_distributed_simulation_end_to_end(server_factory, session_factory, procs, tmp_path):
    from clients.client import connect
    from clients.programs.monitor import truth_state

    srv = server_factory("--snapshot", str(tmp_path / "snap.msgpack"))
    ep = ["--endpoint", srv.endpoint]
    tap = Tap(session_factory(srv.port))
    rrd = tmp_path / "e2e.rrd"
    mon = procs("monitor", "monitor", *ep, "--exit-when-done", "3", "--summary", str(tmp_path / "mon.json"),
                "--table-every", "0")
    disp = procs("display", "display", *ep, "--exit-when-done", "3", "--save", str(rrd), "--view", "helio=sun:AU",
                 "--view", "earth=earth:km:50000", "--summary", str(tmp_path / "disp.json"))
    mon.wait_line("[monitor] ready", 60)
    disp.wait_line("[display] ready", 60)
    vehicles = {n: procs(n, "vehicle", "--name", n, *ep, *a, "--wall-duration", "4", "--rate", "15", "--quiet")
                for n, a in VEHICLES.items()}
    for n, v in vehicles.items():
        assert v.wait(90) == 0, v.text()
    assert mon.wait(90) == 0, mon.text()
    assert disp.wait(120) == 0, disp.text()
    tap.close()

    summary = json.loads((tmp_path / "mon.json").read_text())["vehicles"]
    assert set(summary) == set(VEHICLES)
    for n in VEHICLES:
        states = tap.states[n]
        assert states[-1]["done"] and len(states) == states[-1]["seq"] + 1, f"{n}: states lost"
        s = summary[n]
        assert s["states"] == len(states) and s["errors_computed"] == len(states) and s["unresolved"] == 0
        assert len(tap.errors[n]) >= len(states)
        assert s["status"] == "done"
    # the paper's effect: the intermediate frame cuts the error by orders of magnitude
    plain, inter = summary["helio-plain"], summary["helio-if"]
    assert plain["position_error_final"] < 0.05  # DU, float32 over one orbit (about 1e-2)
    assert inter["position_error_final"] < 1e-5
    assert inter["position_error_final"] * 100 < plain["position_error_final"]
    assert inter["position_error_final"] < 10 * inter["roundoff_bound_position"] + 1e-6
    assert summary["earth-sat"]["position_error_final"] < 1e-3  # km
    assert summary["helio-if"]["path"] == ["helio-if/if0", "helio-if/nav"]

    # independent check of the monitor: transform a few published states ourselves
    with connect(srv.endpoint, client_id="e2e-checker") as c:
        for n in VEHICLES:
            st = tap.states[n]
            for m in (st[1], st[len(st) // 2], st[-1]):
                got = c.transform(m["initial"]["frame"], m["frame"], m["t"], m["position"] + m["velocity"])
                r, v = truth_state(m["initial"], m["t"], "s")
                err = float(np.linalg.norm(got[:3] - r))
                mine = [e for e in tap.errors[n] if e["seq"] == m["seq"] and e["status"] != "stale"][0]
                assert err == pytest.approx(mine["position_error"], rel=1e-6, abs=1e-12)

        # the recording: entities, one Points3D row per state, positions = the states in the sun frame
        ent = read_rrd(rrd)
        for n in VEHICLES:
            assert f"/helio/vehicles/{n}/trajectory" in ent
            assert f"/errors/position/{n}" in ent and f"/helio/frames/{n}.nav" in ent
            seqs, ts, ps = rrd_points(ent[f"/helio/vehicles/{n}/position"])
            st = sorted(tap.states[n], key=lambda m: m["seq"])
            assert len(ps) == len(st) and seqs.tolist() == [m["seq"] for m in st]
            np.testing.assert_allclose(ts, [m["t"] for m in st], rtol=1e-12, atol=1e-9)
            for k in (0, len(st) // 3, len(st) - 1):
                m = st[k]
                exp = c.transform("sun", m["frame"], m["t"], m["position"])
                np.testing.assert_allclose(ps[k], exp, rtol=1.2e-7, atol=1e-12)  # float32 in the recording
                # and the displayed position agrees with the truth within the vehicle's error
                r, _ = truth_state(m["initial"], m["t"], "s")
                truth_sun = c.transform("sun", m["initial"]["frame"], m["t"], r)
                bound = 0.05 if n == "helio-plain" else 1e-4
                assert float(np.linalg.norm(ps[k] - truth_sun)) < bound
        assert "/helio-if/if0" not in ent  # frame names are flattened, never nested entities
        assert "/helio/frames/helio-if.if0" in ent
        assert "/earth/vehicles/earth-sat/position" in ent and "/earth/vehicles/helio-if/position" not in ent
    assert srv.terminate(signal.SIGINT) == 0


@pytest.mark.slow
def test_rfm_demo_command(tmp_path):
    """The README's first command, shortened: every process exits 0, recording and summary left."""
    rec, res = tmp_path / "demo.rrd", tmp_path / "results"
    demo = Child("demo", [sys.executable, "-m", "clients.programs.cli", "demo", "--duration", "10", "--recording",
                          str(rec), "--results", str(res), "--quiet"], tmp_path / "demo.log")
    try:
        rc = demo.wait(180)
    finally:
        demo.stop(signal.SIGINT, 30)
    assert rc == 0, demo.tail()
    summary = json.loads((res / "summary.json").read_text())
    assert set(summary["exit_codes"].values()) == {0} and len(summary["exit_codes"]) == 7
    v = summary["vehicles"]
    assert set(v) == {"helio-plain", "helio-if", "earth-sat", "earth-plain"}
    assert all(x["status"] == "done" and x["missed"] == 0 and x["unresolved"] == 0 for x in v.values())
    assert v["helio-if"]["position_error_final"] * 100 < v["helio-plain"]["position_error_final"]
    assert v["earth-sat"]["position_error_final"] * 10 < v["earth-plain"]["position_error_final"]
    ent = read_rrd(rec)
    assert all(f"/helio/vehicles/{n}/position" in ent for n in v)
