"""Frame kinematics over the network: the ``kinematics`` queryable, and the aircraft vehicle flown with it.

Every server is a separate process on a free loopback port (``tests/conftest.py``): the kinematics
queries share the module's server (``shared_server``: they only read the default network, or define
a frame of their own name, and count requests with lower bounds); the vehicles each get a fresh
one. The aircraft vehicle is a separate process too (``python -m clients.programs.cli vehicle --preset aircraft``). Nothing
sleeps to wait for the network: replies are waited for by the client, states by an event with a
deadline.
"""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rfm_server.dynamics.aircraft import simulate
from clients.programs.monitor import AircraftTruth, Monitor
from rfm_server.protocol import codec
from rfm_server.frames import errors
from rfm_server.dynamics import frame_kinematics
from rfm_server.frames.motion import SampledMotion
from rfm_server.service import load_frames_file
from tests.conftest import REPO, child_env

DEFAULT_FRAMES = REPO / "deploy" / "frames" / "solar_system.toml"
_NAV_FIELDS = ("position_nav", "velocity_nav", "acceleration_nav", "angular_velocity_nav", "angular_acceleration_nav")
_INERTIAL_FIELDS = tuple(f.replace("_nav", "_inertial") for f in _NAV_FIELDS)


def _close(a: np.ndarray, b: np.ndarray, rel: float = 1e-12) -> bool:
    """Equal to ``rel`` relative to the larger vector norm (absolute for zero vectors: 1e-300)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    scale = max(float(np.max(np.abs(a))), float(np.max(np.abs(b))), 1e-300)
    return float(np.max(np.abs(a - b))) <= rel * scale


# ------------------------------------------------------------------------------ kinematics query
@pytest.mark.parametrize("nav, inertial, t", [
    ("earth_fixed", "earth", 0.0),        # uniform rotation about a tilted axis, same units
    ("earth_fixed", "earth", 1.2345e6),
    ("earth_fixed", "ssb", 3.0e7),        # + the Kepler-moving Earth; km/s in AU/s
    ("moon", "earth_fixed", -4.5e5),      # Kepler orbit seen from the rotating Earth
    ("mars", "earth", 8.0e6),             # across the tree (up then down), AU/day vs km/s
])
def test_kinematics_query_equals_in_process_frame_kinematics(shared_server, client_factory, nav, inertial, t):
    tree = load_frames_file(DEFAULT_FRAMES)  # the server's tree, built in-process from the same file
    rfm = client_factory(shared_server)
    want = frame_kinematics(tree, nav, inertial, t)
    got = rfm.kinematics(nav, inertial, t)
    assert (got.nav, got.inertial, got.t) == (nav, inertial, t)
    assert _close(got.R_nav2inertial, want.R_nav2inertial)
    for f in _NAV_FIELDS:
        assert _close(getattr(got, f), getattr(want, f)), f
    got_i = rfm.kinematics(nav, inertial, t, expressed_in="inertial")
    for f in _INERTIAL_FIELDS:
        assert _close(getattr(got_i, f), getattr(want, f)), f
    reply = rfm.request("kinematics", {"v": 1, "nav": nav, "inertial": inertial, "t": t})
    f = tree.frame(nav)
    assert (reply["length_unit"], reply["time_unit"]) == (f.length_unit, f.time_unit)
    with rfm.listener() as mirror:  # listener mode: frame_kinematics on the mirror
        local = mirror.kinematics(nav, inertial, t)
        for name in _NAV_FIELDS + _INERTIAL_FIELDS:
            assert _close(getattr(local, name), getattr(want, name)), name


def test_kinematics_of_a_sampled_frame_and_the_error_replies(shared_server, client_factory):
    rfm = client_factory(shared_server, client_id="kin-owner")
    ts = [0.0, 10.0, 20.0, 30.0]
    pos = [[7000.0 + 3.0 * k * k, 50.0 * k, -4.0 * k] for k in range(4)]
    vel = [[6.0 * k, 50.0, -4.0] for k in range(4)]
    quats = [[np.cos(0.05 * k), 0.0, 0.0, np.sin(0.05 * k)] for k in range(4)]
    rfm.define("probe", "earth_fixed", SampledMotion(ts, pos, vel, quats, max_extrapolation=1.0))
    with rfm.listener() as mirror:
        assert mirror.wait_for(lambda tr: "probe" in tr, 10.0)
        for t in (3.0, 14.5, 29.0):
            want = frame_kinematics(mirror.tree, "probe", "earth", t)
            got = rfm.kinematics("probe", "earth", t)
            for f in _NAV_FIELDS:
                assert _close(getattr(got, f), getattr(want, f)), (t, f)
    # the core's exception classes come back from the wire
    with pytest.raises(errors.UnknownFrameError):
        rfm.kinematics("no-such-frame", "earth", 0.0)
    with pytest.raises(errors.UnknownFrameError):
        rfm.kinematics("probe", "no-such-frame", 0.0)
    with pytest.raises(errors.FutureExtrapolationError):
        rfm.kinematics("probe", "earth", 45.0)  # 15 s past the last sample, 1 s allowed
    with pytest.raises(errors.PastExtrapolationError):
        rfm.kinematics("probe", "earth", -5.0)
    with pytest.raises(errors.FutureExtrapolationError):  # also as the inertial frame
        rfm.kinematics("earth_fixed", "probe", 45.0)
    with pytest.raises(errors.InvalidMessageError):
        rfm.request("kinematics", {"v": 1, "nav": "probe", "inertial": "earth"})  # no t
    with pytest.raises(errors.InvalidMessageError):
        rfm.request("kinematics", {"v": 1, "nav": "probe", "inertial": "earth", "t": 0.0, "expressed_in": "body"})
    # the server kept serving, and counted the requests
    st = rfm.status()
    assert st["requests_served"]["kinematics"] >= 10
    assert st["errors"].get("FutureExtrapolationError", 0) >= 2


# ------------------------------------------------------------------------------ aircraft vehicle
class _States:
    """Collects ``<prefix>/state/vehicle-<vehicle>`` messages (the vehicle's default client id);
    ``done`` is set by the last one."""

    def __init__(self, session: Any, vehicle: str, prefix: str = "rfm"):
        self.msgs: list[dict[str, Any]] = []
        self.done = threading.Event()
        self.sub = session.declare_subscriber(f"{prefix}/state/vehicle-{vehicle}", self._on)

    def _on(self, sample: Any) -> None:
        msg = codec.decode(sample.payload.to_bytes(), "vehicle_state")
        self.msgs.append(msg)
        if msg.get("done"):
            self.done.set()


def _fly(server: Any, rfm: Any, tmp_path: Path, name: str, extra: list[str], timeout_s: float = 60.0):
    states = _States(rfm.session, name, server.prefix)
    rfm.status()  # a round trip after the subscription: the server has it before the vehicle starts
    log = tmp_path / f"{name}.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "clients.programs.cli", "vehicle", "--name", name, "--preset",
                                 "aircraft", "--endpoint", server.endpoint, "--time-scale", "0",
                                 "--steps-per-publish", "10", *extra],
                                stdout=fh, stderr=subprocess.STDOUT, env=child_env(), cwd=str(REPO))
        try:
            assert states.done.wait(timeout_s), f"no final state; log:\n{log.read_text()[-3000:]}"
            rc = proc.wait(30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
            states.sub.undeclare()
    assert rc == 0, log.read_text()[-3000:]
    msgs = sorted(states.msgs, key=lambda m: m["seq"])
    assert [m["seq"] for m in msgs] == list(range(len(msgs)))  # reliable: nothing lost
    return msgs, log.read_text()


FLIGHT = dict(lat_deg=45.0, lon_deg=7.0, altitude_m=1000.0, airspeed_m_s=60.0, heading_deg=30.0)
FLIGHT_ARGS = ["--lat", "45", "--lon", "7", "--altitude", "1000", "--airspeed", "60", "--heading", "30"]


def test_aircraft_vehicle_defines_its_earth_frames_and_matches_simulate_in_eci(server_factory, client_factory,
                                                                               tmp_path):
    """An empty tree: the vehicle defines ``eci`` and ``ecef`` as rfm_server.dynamics.aircraft.earth_frames
    does, so the server's ECI is the in-process ECI and the states can be compared there.

    Tolerances: 1e-9 m in NED, 1e-8 m in ECI (about 10 ulp of the 6.4e6 m ECI position).
    The model, its step and its force model are the same code as in-process; what differs is
    that every kinematics and transform value came through the server (float64, exact on the
    wire) after the frames' definitions went through msgpack and the server's tree, and the ECI
    read-out is the server's transform: differences of rounding only (measured: 4e-13 m in NED,
    0 in ECI). A trimmed, steady flight is so smooth that even the RK4 truncation of this step is
    tiny (1.4e-11 m over 10 s, dt halved), so the bound is set on rounding, not on truncation: a
    wrong sign or a missing apparent term would be decimetres to metres off in 10 s.
    """
    server = server_factory("--network", "none")
    rfm = client_factory(server)
    duration, dt = 10.0, 0.05
    msgs, text = _fly(server, rfm, tmp_path, "plane", [*FLIGHT_ARGS, "--sim-duration", str(duration),
                                                        "--inertial", "eci", "--parent", "ecef"])
    assert "defined the inertial frame 'eci'" in text and "defined the Earth-fixed frame 'ecef'" in text
    assert msgs[-1]["done"] and msgs[-1]["step"] == round(duration / dt)
    assert all(m["frame"] == "plane/nav" and m["model"]["kind"] == "aircraft" for m in msgs)
    ref = simulate(**FLIGHT, duration_s=duration, dt_s=dt)
    ref_tree = ref.body.tree
    worst_eci = worst_ned = 0.0
    for m in msgs:
        k = m["step"]
        x = np.asarray(m["position"] + m["velocity"])
        eci_net = np.asarray(rfm.transform("eci", "plane/nav", m["t"], x))
        x_ref = np.concatenate([ref.position_ned_m[k], ref.velocity_ned_m_s[k]])
        eci_ref = ref_tree.transform_states("eci", "ned", float(ref.t_s[k]), x_ref)
        assert abs(m["t"] - float(ref.t_s[k])) <= 1e-12
        worst_eci = max(worst_eci, float(np.linalg.norm(eci_net[:3] - eci_ref[:3])))
        worst_ned = max(worst_ned, float(np.linalg.norm(x[:3] - x_ref[:3])))
        assert float(np.linalg.norm(eci_net[3:] - eci_ref[3:])) < 1e-9
    print(f"network vs in-process: ECI {worst_eci:.3e} m, NED {worst_ned:.3e} m over {len(msgs)} states")
    assert worst_eci < 1e-8 and worst_ned < 1e-9
    # it flew: about 600 m north-north-east, level to the metre
    assert np.linalg.norm(msgs[-1]["position"][:2]) > 550.0
    assert abs(msgs[-1]["position"][2] + 1000.0) < 5.0


def test_aircraft_vehicle_on_the_servers_earth_frames_and_its_monitor_truth(server, client_factory, tmp_path):
    """The default network: the vehicle flies under the server's ``earth_fixed`` with ``earth``
    as inertial frame (ecliptic axes, km: other rotation matrices and units than
    rfm_server.dynamics.aircraft's ``eci``/``ecef``, the same physics). Its NED states match simulate's, and
    the monitor's in-process truth for it (AircraftTruth) sees the same tiny difference."""
    rfm = client_factory(server)
    duration, dt = 6.0, 0.05
    msgs, text = _fly(server, rfm, tmp_path, "plane2", [*FLIGHT_ARGS, "--sim-duration", str(duration)])
    assert "defined the" not in text  # used the server's frames
    assert rfm.path("earth", "plane2/nav") == ["plane2/nav", "earth_fixed", "earth"]
    ref = simulate(**FLIGHT, duration_s=duration, dt_s=dt)
    worst = 0.0
    for m in msgs:
        k = m["step"]
        worst = max(worst, float(np.linalg.norm(np.asarray(m["position"]) - ref.position_ned_m[k])))
    print(f"network (server's earth frames) vs in-process, NED: {worst:.3e} m")
    assert worst < 1e-9  # rounding only (measured 7e-12 m): other rotation matrices and units

    class _NoFeed:
        received = malformed = 0

    mon = Monitor(rfm, _NoFeed(), publish=False)  # type: ignore[arg-type]
    for m in msgs:
        mon.on_state(m)
    tr = mon.tracks["plane2"]
    assert tr.truth == "aircraft" and tr.errors == len(msgs) and tr.unresolved == 0
    assert tr.pos_err_max < 1e-9 and tr.vel_err_max < 1e-10
    print(f"monitor truth (AircraftTruth) vs network: {tr.pos_err_max:.3e} m, {tr.vel_err_max:.3e} m/s")
    assert "aircraft" in mon.summary()["vehicles"]["plane2"]["truth"]
    # a model the monitor does not know: counted, no error, no crash
    odd = dict(msgs[0], vehicle="odd", model={"kind": "glider"})
    mon.on_state(odd)
    assert mon.tracks["odd"].truth == "none" and mon.tracks["odd"].errors == 0
    assert "no analytic truth" in mon.table()


def test_monitor_aircraft_truth_is_simulate():
    """AircraftTruth (the monitor's truth) steps the same model as rfm_server.dynamics.aircraft.simulate:
    the same numbers, bit for bit, at every step but the last (simulate ends its run on an exact
    t_end, a last step of t_end - t instead of dt)."""
    ref = simulate(**FLIGHT, duration_s=2.0, dt_s=0.05)
    truth = AircraftTruth({**FLIGHT, "kind": "aircraft", "dt": 0.05})
    for k in (0, 1, 17, 39):
        r, v = truth.at(k)
        assert np.array_equal(r, ref.position_ned_m[k]) and np.array_equal(v, ref.velocity_ned_m_s[k])
    r, _ = truth.at(3)  # going back restarts
    assert np.array_equal(r, ref.position_ned_m[3])
