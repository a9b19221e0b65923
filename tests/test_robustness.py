"""Faults during a run: a vehicle killed (the others go on, the monitor and display mark it
stale), and the server killed and restarted (the simulation goes on and recovers)."""

from __future__ import annotations

import json

import pytest

from _wait import Tap


@pytest.mark.slow
def test_vehicle_killed_others_go_on_and_it_is_marked_stale(server_factory, session_factory, procs, tmp_path):
    srv = server_factory()
    ep = ["--endpoint", srv.endpoint]
    tap = Tap(session_factory(srv.port))
    mon = procs("monitor", "monitor", *ep, "--exit-when-done", "1", "--summary", str(tmp_path / "mon.json"),
                "--table-every", "0", "--stale-after", "30")
    disp = procs("display", "display", *ep, "--exit-when-done", "1", "--save", str(tmp_path / "d.rrd"),
                 "--summary", str(tmp_path / "disp.json"), "--stale-after", "30")
    mon.wait_line("[monitor] ready", 60)
    disp.wait_line("[display] ready", 60)
    a = procs("a", "vehicle", "--name", "va", *ep, "--frames", "intermediate", "--wall-duration", "8", "--quiet")
    b = procs("b", "vehicle", "--name", "vb", *ep, "--wall-duration", "30", "--quiet")
    tap.wait(lambda t: len(t.states.get("vb", [])) > 10 and len(t.states.get("va", [])) > 10, 60, "both vehicles")
    b.kill()
    # the liveliness token of the killed vehicle goes: stale well before any timeout
    tap.wait(lambda t: any(e["status"] == "stale" for e in t.errors.get("vb", [])), 10, "vb reported stale")
    assert a.wait(60) == 0, a.text()
    assert mon.wait(60) == 0 and disp.wait(90) == 0
    tap.close()
    sa = tap.states["va"]
    assert sa[-1]["done"] and len(sa) == sa[-1]["seq"] + 1
    s = json.loads((tmp_path / "mon.json").read_text())["vehicles"]
    assert s["vb"]["status"] == "stale" and s["va"]["status"] == "done"
    assert s["va"]["errors_computed"] == len(sa) and s["va"]["position_error_final"] < 1e-5
    d = json.loads((tmp_path / "disp.json").read_text())["vehicles"]
    assert d["vb"]["status"] == "stale" and d["va"]["status"] == "done"


@pytest.mark.slow
def test_server_restart_mid_run_simulation_recovers(server_factory, session_factory, procs, tmp_path):
    snap = tmp_path / "snap.msgpack"
    srv = server_factory("--snapshot", str(snap))
    ep = ["--endpoint", srv.endpoint]
    tap = Tap(session_factory(srv.port))
    mon = procs("monitor", "monitor", *ep, "--exit-when-done", "2", "--summary", str(tmp_path / "mon.json"),
                "--table-every", "0", "--stale-after", "60")
    mon.wait_line("[monitor] ready", 60)
    vi = procs("vi", "vehicle", "--name", "vi", *ep, "--frames", "intermediate", "--wall-duration", "14", "--quiet")
    vp = procs("vp", "vehicle", "--name", "vp", *ep, "--wall-duration", "14", "--quiet")
    tap.wait(lambda t: len(t.errors.get("vi", [])) > 20 and len(t.errors.get("vp", [])) > 20, 60, "errors flowing")
    srv.kill()
    killed_at = max(m["seq"] for m in tap.states["vi"])
    srv2 = server_factory("--snapshot", str(snap), port=srv.port)
    # after the restart, states flow again and the monitor computes errors from them again
    tap.wait(lambda t: any(e["seq"] > killed_at + 10 for e in t.errors.get("vi", [])), 60, "errors after restart")
    assert vi.wait(90) == 0, vi.text()
    assert vp.wait(90) == 0, vp.text()
    assert mon.wait(90) == 0, mon.text()
    tap.close()
    s = json.loads((tmp_path / "mon.json").read_text())["vehicles"]
    for n in ("vi", "vp"):
        assert s[n]["status"] == "done", s[n]
    # the intermediate frame kept being exact across the restart
    assert s["vi"]["position_error_final"] < 1e-5
    assert s["vi"]["position_error_final"] * 100 < s["vp"]["position_error_final"]
    last = [e for e in tap.errors["vi"] if e["status"] == "done"]
    assert last and last[-1]["position_error"] < 1e-5
    assert srv2.terminate() == 0
