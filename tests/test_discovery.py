"""The display and the monitor know nothing of the vehicles in advance: they are started before
any vehicle exists, with no vehicle or vehicle-frame name on their command line, and find the
vehicle's frames (and the frame of its truth) through its messages and the RFM.

The run is ``system_run`` (``tests/conftest.py``): its probe vehicle, under a planet and with a
name made for the run, is the one nobody was told about.
"""

from __future__ import annotations

import json

import pytest
from test_e2e import read_rrd


@pytest.mark.shares("rerun")  # rerun imported in-process (~0.4 s): on one worker with its other users
def test_monitor_and_display_discover_unknown_vehicle(system_run):
    run, name = system_run, system_run.probe
    assert not any(n.startswith(name) for n in run.frames_before)
    assert not any(name in a for a in run.argv["monitor"] + run.argv["display"])
    run.check_exit(name, "monitor", "display")
    n_states = len(run.tap.states[name])
    s = json.loads(run.mon_json.read_text())["vehicles"][name]
    assert s["errors_computed"] == n_states and s["unresolved"] == 0
    assert s["state_frame"] == f"{name}/if0" and s["truth_frame"] == f"{name}/nav"
    assert s["path"] == [f"{name}/if0", f"{name}/nav"]
    d = json.loads(run.disp_json.read_text())["vehicles"][name]
    assert d["states"] == n_states and d["logged"]["helio"] == n_states
    assert set(d["frames"]) == {f"{name}/nav", f"{name}/body", f"{name}/if0"}
    ent = read_rrd(run.rrd)
    assert f"/helio/vehicles/{name}/position" in ent and f"/helio/frames/{name}.if0" in ent
