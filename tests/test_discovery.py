"""The display and the monitor know nothing of the vehicles in advance: they are started before
any vehicle exists, with no vehicle or vehicle-frame name on their command line, and find the
vehicle's frames (and the frame of its truth) through its messages and the RFM."""

from __future__ import annotations

import json
import uuid

from test_e2e import Tap, read_rrd


def test_monitor_and_display_discover_unknown_vehicle(server_factory, session_factory, procs, tmp_path, client_factory):
    srv = server_factory()
    ep = ["--endpoint", srv.endpoint]
    name = f"probe-{uuid.uuid4().hex[:6]}"
    c = client_factory(srv)
    before = c.list_frames()
    assert not any(n.startswith(name) for n in before)
    tap = Tap(session_factory(srv.port))
    mon_args = ["monitor", *ep, "--exit-when-done", "1", "--summary", str(tmp_path / "mon.json"), "--table-every", "0"]
    disp_args = ["display", *ep, "--exit-when-done", "1", "--save", str(tmp_path / "d.rrd"),
                 "--summary", str(tmp_path / "disp.json")]
    assert not any(name in a for a in mon_args + disp_args)
    mon = procs("monitor", *mon_args)
    disp = procs("display", *disp_args)
    mon.wait_line("[monitor] ready", 60)
    disp.wait_line("[display] ready", 60)
    # a vehicle under a planet the clients were never told about, in an intermediate frame
    veh = procs("veh", "vehicle", "--name", name, *ep, "--preset", "helio", "--parent", "mars", "--a", "0.05",
                "--e", "0.1", "--mu", "3.2e-7", "--duration", "200", "--dt", "0.0078125", "--frames", "intermediate",
                "--wall-duration", "2", "--rate", "15", "--quiet")
    assert veh.wait(60) == 0, veh.text()
    assert mon.wait(60) == 0, mon.text()
    assert disp.wait(90) == 0, disp.text()
    tap.close()
    n_states = len(tap.states[name])
    s = json.loads((tmp_path / "mon.json").read_text())["vehicles"][name]
    assert s["errors_computed"] == n_states and s["unresolved"] == 0
    assert s["state_frame"] == f"{name}/if0" and s["truth_frame"] == f"{name}/nav"
    assert s["path"] == [f"{name}/if0", f"{name}/nav"]
    d = json.loads((tmp_path / "disp.json").read_text())["vehicles"][name]
    assert d["states"] == n_states and d["logged"]["helio"] == n_states
    assert set(d["frames"]) == {f"{name}/nav", f"{name}/body", f"{name}/if0"}
    ent = read_rrd(tmp_path / "d.rrd")
    assert f"/helio/vehicles/{name}/position" in ent and f"/helio/frames/{name}.if0" in ent
