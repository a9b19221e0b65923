"""Consumers and vehicles that ride through a server outage.

The RFM server is also the zenoh router the other processes connect to, so while it is down
nothing flows at all. What must hold: no vehicle stops (the aircraft included: its
kinematics and transforms come from its local mirror), no state is lost for the monitor or the
display (states are published with a cache and recovered after the gap; transforms come from
the local mirror; states whose intermediate frame jumped during the outage are held until the
vehicle's queued jump reports are replayed), one line says the server went away and one that it
is back, and no vehicle is called stale for it.
"""

from __future__ import annotations

import json
import re
import threading

import pytest

from _wait import Tap

VEHICLES = {
    "o-plain": ["--preset", "helio", "--frames", "plain"],
    "o-if": ["--preset", "helio", "--frames", "intermediate", "--M", "90"],
    "o-air": ["--preset", "aircraft", "--dt", "0.1", "--sim-duration", "60"],
}


def _outage_run(server_factory, session_factory, procs, tmp_path, outage_s: float, wall_s: float) -> None:
    snap = tmp_path / "snap.msgpack"
    srv = server_factory("--snapshot", str(snap))
    ep = ["--endpoint", srv.endpoint]
    tap = Tap(session_factory(srv.port))
    n = str(len(VEHICLES))
    mon = procs("monitor", "monitor", *ep, "--exit-when-done", n, "--summary", str(tmp_path / "mon.json"),
                "--table-every", "0")
    disp = procs("display", "display", *ep, "--exit-when-done", n, "--save", str(tmp_path / "d.rrd"),
                 "--summary", str(tmp_path / "disp.json"), "--view", "helio=sun:AU")
    mon.wait_line("[monitor] ready", 60)
    disp.wait_line("[display] ready", 60)
    veh = {name: procs(name, "vehicle", "--name", name, *ep, *args, "--wall-duration", f"{wall_s:g}", "--rate", "20")
           for name, args in VEHICLES.items()}
    for name, p in veh.items():
        p.wait_line(f"[{name}] ready", 60)
    tap.wait(lambda t: all(len(t.errors.get(v, [])) > 20 for v in VEHICLES), 60, "errors flowing")
    srv.kill()
    for name, p in veh.items():
        p.wait_line(f"[{name}] server unavailable", 10)
    mon.wait_line("[monitor] server unavailable", 10)
    disp.wait_line("[display] server unavailable", 10)
    if outage_s > 0:
        threading.Event().wait(outage_s)  # the outage itself: a length of time, nothing to wait for
    srv2 = server_factory("--snapshot", str(snap), port=srv.port)
    for name, p in veh.items():
        p.wait_line(f"[{name}] server back", 30)
    veh["o-if"].wait_line("queued jump reports replayed", 30)
    codes = {name: p.wait(120) for name, p in veh.items()}
    assert codes == {name: 0 for name in VEHICLES}, {n: veh[n].tail() for n in VEHICLES}
    assert mon.wait(120) == 0, mon.tail()
    assert disp.wait(120) == 0, disp.tail()
    tap.close()
    assert "server back" in mon.text() and "server back" in disp.text()
    assert " is stale" not in mon.text(), mon.text()
    for name, p in veh.items():  # one line each way, not one per publication
        assert p.text().count("server unavailable") == 1 and p.text().count("server back") == 1, p.text()
    assert veh["o-if"].text().count("jump reports queued") == 1
    s = json.loads((tmp_path / "mon.json").read_text())["vehicles"]
    d = json.loads((tmp_path / "disp.json").read_text())
    for name in VEHICLES:
        v = s[name]
        assert v["status"] == "done" and v["missed"] == 0 and v["unresolved"] == 0, v
        published = int(re.search(r"(\d+) states published", veh[name].text()).group(1))
        assert v["states"] == published and v["errors_computed"] == published, (v, published)
        dv = d["vehicles"][name]
        assert dv["missed"] == 0 and dv["states"] == v["states"] and dv["status"] == "done", dv
    assert d["unresolved"] == 0 and d["logged_states"] == sum(s[n]["states"] for n in VEHICLES)
    # the intermediate frame stayed exact through the outage, the aircraft's truth too
    assert s["o-if"]["position_error_max"] < 1e-5, s["o-if"]
    assert s["o-air"]["position_error_max"] < 1e-6, s["o-air"]
    assert srv2.terminate() == 0


@pytest.mark.slow
def test_server_restart_mid_run_loses_no_state(server_factory, session_factory, procs, tmp_path):
    _outage_run(server_factory, session_factory, procs, tmp_path, outage_s=0.0, wall_s=10.0)


@pytest.mark.slow
def test_ten_second_outage_loses_no_state(server_factory, session_factory, procs, tmp_path):
    _outage_run(server_factory, session_factory, procs, tmp_path, outage_s=10.0, wall_s=20.0)
