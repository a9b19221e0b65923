"""The system across network namespaces as hosts: ``deploy/netns/run.sh run`` (slow tier).

The script builds a switch namespace and four host namespaces (core, veh1, veh2, view) with a
run id of its own, runs the server as a zenoh router in core, four vehicles as zenoh clients on
two vehicle hosts, monitor and display in view, and tears everything down. The test checks that
the processes really were in different network stacks and saw each other's frames (the
monitor's errors for every vehicle, the recording holding every trajectory), that every process
exited 0, and that no namespace or device is left. Skipped, with the reason, when namespaces
cannot be made here (not root, no ``ip``, ``ip netns add`` refused).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.processes import Child

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "deploy" / "netns" / "run.sh"
VEHICLES = {"helio-plain", "helio-if", "earth-sat", "earth-plain"}


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


def netns_unavailable() -> str | None:
    """Why network namespaces cannot be used here, or None."""
    if shutil.which("ip") is None:
        return "the 'ip' command (iproute2) is not installed"
    if os.geteuid() != 0:
        return f"network namespaces need root (or CAP_NET_ADMIN + CAP_SYS_ADMIN); euid is {os.geteuid()}"
    probe = f"rfm-probe-{secrets.token_hex(4)}"
    r = _ip("netns", "add", probe)
    if r.returncode != 0:
        return f"'ip netns add {probe}' failed: {(r.stderr or r.stdout).strip()}"
    try:
        r = _ip("-n", probe, "link", "add", "name", "probe-a", "type", "veth", "peer", "name", "probe-b")
        if r.returncode != 0:
            return f"'ip link add ... type veth' failed inside a namespace: {(r.stderr or r.stdout).strip()}"
        r = _ip("-n", probe, "link", "add", "name", "probe-br", "type", "bridge")
        if r.returncode != 0:
            return f"'ip link add ... type bridge' failed inside a namespace: {(r.stderr or r.stdout).strip()}"
    finally:
        _ip("netns", "del", probe)
    return None


def leftovers(rid: str) -> list[str]:
    """Namespaces and devices of run ``rid`` still present in the caller's namespace."""
    names = [ln.split()[0] for ln in _ip("netns", "list").stdout.splitlines() if ln.strip()]
    left = [n for n in names if n.startswith(f"rfm-{rid}-")]
    for ln in _ip("-o", "link").stdout.splitlines():
        dev = ln.split(":")[1].strip().split("@")[0]
        if dev in (f"b{rid}",) or dev.startswith((f"r{rid}-", f"p{rid}-")):
            left.append(dev)
    return left


def read_rrd(path: Path) -> dict[str, list[Any]]:
    from rerun.chunk import RrdReader

    out: dict[str, list[Any]] = {}
    for ch in RrdReader(str(path)).stream():
        out.setdefault(ch.entity_path, []).append(ch.to_record_batch())
    return out


def points(batches: list[Any]) -> tuple[list[int], np.ndarray]:
    """State seqs (sorted) and positions of the Points3D rows of one entity."""
    seqs, ps = [], []
    for rb in batches:
        for q, p in zip(rb.column("state_seq").to_pylist(), rb.column("Points3D:positions").to_pylist()):
            if p:
                seqs.append(q)
                ps.append(p[0])
    order = np.argsort(seqs, kind="stable")
    return [seqs[i] for i in order], np.asarray(ps, dtype=np.float64)[order]


def test_system_across_network_namespaces(tmp_path):
    why = netns_unavailable()
    if why:
        pytest.skip(f"network namespaces unavailable: {why}")
    rid = "t" + secrets.token_hex(3)
    res = tmp_path / "netns"
    env = dict(os.environ, RFM_PYTHON=sys.executable)
    t0 = time.monotonic()
    p = Child("run.sh", ["bash", str(SCRIPT), "run", "--id", rid, "--duration", "8", "--rate", "10",
                         "--results", str(res)], tmp_path / "run.log", env=env)
    try:
        rc = p.wait(80)
    except TimeoutError:
        # twice: the script's trap stops everything at once and tears the namespaces down
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(0.5)  # the first SIGTERM may already be enough
        except TimeoutError:
            p.send_signal(signal.SIGTERM)
        p.stop(signal.SIGTERM, 30.0)
        pytest.fail(f"run.sh did not finish within 80 s:\n{p.tail(4000)}")
    finally:
        p.stop(signal.SIGTERM, 30.0)  # nothing to do once it has exited
        left = leftovers(rid)
        if left:
            subprocess.run(["bash", str(SCRIPT), "down", "--id", rid], capture_output=True, timeout=60)
    out = p.text()
    wall = time.monotonic() - t0
    print(f"\nrun.sh run --duration 8 --rate 10: {wall:.1f} s wall\n{out}")
    assert rc == 0, out[-4000:]
    assert not left, f"left behind after the run: {left}"

    s = json.loads((res / "summary.json").read_text())
    # every process exited 0, each on its own host
    assert s["exit_codes"] == {n: 0 for n in ["server", "monitor", "display", *s["exit_codes"]]}
    assert set(s["exit_codes"]) == {"server", "monitor", "display", *VEHICLES}
    procs = s["processes"]
    assert procs["server"]["host"] == "core" and procs["monitor"]["host"] == procs["display"]["host"] == "view"
    veh_hosts = {procs[n]["host"] for n in VEHICLES}
    assert veh_hosts == {"veh1", "veh2"}
    netns_of = {h: {procs[n]["netns"] for n in procs if procs[n]["host"] == h} for h in ("core", "veh1", "veh2", "view")}
    assert all(len(v) == 1 for v in netns_of.values()), netns_of  # one network stack per host
    stacks = [next(iter(v)) for v in netns_of.values()]
    assert len(set(stacks)) == 4 and s["caller_netns"] not in stacks, (stacks, s["caller_netns"])
    assert s["endpoint"] == f"tcp/{s['addresses']['core']}:7447"
    # the router saw a TCP connection from every other host's address (one per client process)
    per_host: dict[str, int] = {}
    for c in s["router_connections"]:
        per_host[c["host"]] = per_host.get(c["host"], 0) + 1
    assert set(per_host) == {"veh1", "veh2", "view"}, s["router_connections"]
    for h in per_host:
        assert per_host[h] >= sum(1 for n in procs if procs[n]["host"] == h and n != "server")
    # the server's structured log names every vehicle's client among those it served
    events = [json.loads(ln) for ln in (res / "logs" / "server.log").read_text().splitlines() if ln.startswith("{")]
    assert {f"vehicle-{n}" for n in VEHICLES} <= {e.get("client_id") for e in events}

    # the monitor (view host) computed errors of every vehicle (veh hosts) through the server (core)
    v = s["vehicles"]
    assert set(v) == VEHICLES
    for n, x in v.items():
        assert x["status"] == "done" and x["missed"] == 0 and x["unresolved"] == 0, (n, x)
        assert x["states"] >= 20 and x["errors_computed"] == x["states"], (n, x)
    assert 1e-4 < v["helio-plain"]["position_error_final"] < 0.05  # DU, float32, one orbit (about 1.3e-2)
    assert v["helio-if"]["position_error_final"] < 1e-5  # about 7e-7
    assert v["helio-if"]["position_error_final"] * 100 < v["helio-plain"]["position_error_final"]
    assert v["earth-sat"]["position_error_final"] < 1e-3  # km, about 8e-5
    assert 1e-3 < v["earth-plain"]["position_error_final"] < 1.0  # km, about 7.7e-2
    assert v["earth-sat"]["position_error_final"] * 10 < v["earth-plain"]["position_error_final"]
    # on the demo's network: the Earth-relative vehicles end one LEO period (5828 s) after its epoch
    from rfm_server.frames import timescales

    t0 = timescales.parse_time("2026-06-21T10:00:00Z")
    assert all(abs(v[n]["t_final"] - (t0 + 46628 * 0.125)) < 1e-3 for n in ("earth-sat", "earth-plain"))

    # the recording (display, view host) holds every vehicle's whole trajectory
    ent = read_rrd(res / "recording.rrd")
    for n in VEHICLES:
        assert f"/helio/vehicles/{n}/trajectory" in ent and f"/errors/position/{n}" in ent, n
        seqs, ps = points(ent[f"/helio/vehicles/{n}/position"])
        assert seqs == list(range(v[n]["states"])), f"{n}: states missing from the recording"
        assert np.isfinite(ps).all() and ps.shape == (v[n]["states"], 3)
    for n in ("earth-sat", "earth-plain"):
        seqs, ps = points(ent[f"/earth/vehicles/{n}/position"])
        assert seqs == list(range(v[n]["states"]))
        r = np.linalg.norm(ps, axis=1)
        assert np.all((r > 6000) & (r < 8000)), f"{n}: LEO radius out of range in the earth view (km)"
    for n in VEHICLES:
        print(f"  {n:<12} host {procs[n]['host']}  states {v[n]['states']}  final pos err "
              f"{v[n]['position_error_final']:.3e} {v[n]['length_unit']}")
    assert wall < 90
