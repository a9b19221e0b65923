"""``rfm vehicle``: one vehicle simulator, a separate process talking to the RFM over zenoh.

The vehicle defines its own frames under the parent it is given: a navigation frame
``<name>/nav`` (inertial, centred on the attracting body, optionally rotated) and a body frame
``<name>/body`` (sampled, velocity-aligned). With ``--frames intermediate`` it asks the server's
intermediate frame manager for an intermediate frame (``<name>/if0``) under its navigation
frame, integrates its float32 state relative to it, and reports the frame's motion after every
integration chunk in which it jumped, so every other process can transform to and from it.

It integrates two-body motion around the navigation frame's origin with the fixed-step
Cash-Karp RK5 of :mod:`rfm_server.precision.integrators` (float32 by default), and publishes its state in
its own frame, stamped with simulation time (tree time unit), on ``<prefix>/state/<client id>``
(``schemas/vehicle_state.json``); every message carries its initial state (the monitor's
truth).

Presets: ``helio`` (the paper's orbit: a = 40 DU, e = 0.2583 around the Sun, DU/TU, mu = 1)
and ``earth`` (a low Earth orbit in an Earth-centred equatorial frame on the Kepler-moving
Earth, km/s).

Preset ``aircraft`` flies :mod:`rfm_server.dynamics.aircraft`'s trimmed aircraft over the rotating
Earth instead: its navigation frame ``<name>/nav`` is a north-east-down frame fixed to the
WGS 84 ellipsoid at ``--lat``/``--lon`` under the Earth-fixed frame ``--parent`` (default the
server's ``earth_fixed``), its inertial frame is ``--inertial`` (default the server's
Earth-centred ``earth``); either is defined through the server (like ``rfm_server.dynamics.aircraft``'s
``eci`` / ``ecef``) when the tree lacks it. The frame-aware 6-DOF model
(:class:`~rfm_server.dynamics.RigidBody6DOF`, float64, RK4) takes everything it needs from the
RFM's tree (:class:`RemoteTree`): the navigation frame's kinematics relative to the inertial
frame and the force model's transforms at every RK4 stage time, computed from the vehicle's
local mirror exactly as the server's ``<prefix>/kinematics`` and ``<prefix>/transform`` answer
them (the server is asked only for what the mirror lacks), so a server restart or outage does
not stop it; cached per exact time (stages at t, t + h/2 twice, t + h = the next step's t). The
kinematics of a uniformly rotating Earth are constant, but this is not assumed. States are
published in ``<name>/nav`` (m, m/s) with a ``model`` block from which the monitor runs the
same model in-process.

While no server answers, the vehicle goes on: states are published as always (the programs'
publishers keep a cache for the subscribers that missed them), body samples and jump reports
are kept and sent, in order, when a server answers again; one line says the server went away,
one that it is back. Exit codes: ``clients/programs/_run.py``.

``--t0`` is the start: tree time, or a calendar time as ``rfm echo --time`` takes it
(``2026-06-21T10:00:00Z`` UTC, or ``tt:``/``tdb:``/``tai:``), TDB seconds past J2000 in the tree.

Example::

    rfm vehicle --name probe --preset helio --frames intermediate --time-scale 80 --sim-duration 1600
    rfm vehicle --name plane --preset aircraft --t0 2026-06-21T10:00:00Z   # on deploy/frames/demo.toml
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from clients.feed import declare_state_publisher
from clients.programs._run import (EXIT_FAILED, EXIT_INTERRUPTED, CalendarTime, DeprecatedAlias, add_connection_args,
                                   client_id_of, one_line_errors, plain, program_parser, run_program, time_arg)
from rfm_server.frames import errors
from rfm_server.frames import kepler
from rfm_server.frames.motion import FixedMotion, SampledMotion, UniformMotion
from rfm_server.frames.rotations import matrix_to_quat, quat_multiply
from rfm_server.frames.units import MU_EARTH_M3_PER_S2, length_unit_m, time_unit_s

__all__ = ["main", "build_parser", "PRESETS", "Vehicle", "AircraftVehicle", "RemoteTree"]

_DEG = math.pi / 180.0
#: obliquity of the ecliptic at J2000 (IAU 1976), rad: equatorial axes of the Earth nav frame
_OBLIQUITY = 84381.448 / 3600.0 * _DEG
#: the Earth's GM of rfm_server.frames.units in the earth preset's units, km^3/s^2
_MU_EARTH_KM3_PER_S2 = MU_EARTH_M3_PER_S2 / length_unit_m("km") ** 3

PRESETS: dict[str, dict[str, Any]] = {
    # the paper's scenario: canonical units, mu_sun = 1, one period = 2 pi 40**1.5 TU
    "helio": dict(parent="sun", length_unit="DU", time_unit="TU", mu=1.0, a=40.0, e=0.2583, i=0.0,
                  raan=0.0, argp=0.0, M=0.0, dt=2.0**-7, duration=2 * math.pi * 40.0**1.5),
    # a low Earth orbit, equatorial axes, km and s (mu_earth in km^3/s^2)
    "earth": dict(parent="earth", length_unit="km", time_unit="s", mu=_MU_EARTH_KM3_PER_S2, a=7000.0, e=0.001,
                  i=51.6, raan=30.0, argp=0.0, M=0.0, dt=0.125,
                  duration=2 * math.pi * math.sqrt(7000.0**3 / _MU_EARTH_KM3_PER_S2), tilt=_OBLIQUITY / _DEG),
    # an aircraft over the rotating Earth (rfm_server.dynamics.aircraft): NED nav frame, m and s, float64 RK4
    "aircraft": dict(kind="aircraft", parent="earth_fixed", inertial="earth", length_unit="m", time_unit="s",
                     dt=0.05, duration=120.0, lat=45.0, lon=7.0, altitude=1000.0, airspeed=60.0, heading=0.0),
}


def build_parser() -> argparse.ArgumentParser:
    p = program_parser("rfm vehicle", "One vehicle simulator on the RFM network.")
    p.add_argument("--name", required=True, help="vehicle name (one key chunk); its frames are <name>/...")
    p.add_argument("--preset", choices=sorted(PRESETS), default="helio",
                   help="orbit and units; aircraft: an aircraft over the rotating Earth")
    p.add_argument("--parent", default=None, help="frame under which the navigation frame is defined "
                   "(the attracting body's frame) (default: the preset's, sun or earth)")
    p.add_argument("--frames", choices=["plain", "intermediate"], default="plain",
                   help="the frames the vehicle integrates in: its navigation frame (plain) or an intermediate frame "
                        "the server creates under it (intermediate)")
    p.add_argument("--a", type=float, default=None, help="semi-major axis (nav length unit) (default: the preset's)")
    p.add_argument("--e", type=float, default=None, help="eccentricity (default: the preset's)")
    p.add_argument("--i", type=float, default=None, help="inclination, deg (default: the preset's)")
    p.add_argument("--raan", type=float, default=None, help="ascending node, deg (default: the preset's)")
    p.add_argument("--argp", type=float, default=None, help="argument of periapsis, deg (default: the preset's)")
    p.add_argument("--M", type=float, default=None, help="mean anomaly at start, deg (default: the preset's)")
    p.add_argument("--mu", type=float, default=None, help="gravitational parameter (nav units) (default: the preset's)")
    p.add_argument("--dt", type=float, default=None, help="time step (nav time unit; rounded to float32) (default: the preset's)")
    p.add_argument("--sim-duration", dest="duration", type=float, default=None, metavar="TIME",
                   help="simulated duration, nav time unit; --wall-duration sets the wall seconds (default: one "
                        "period)")
    p.add_argument("--duration", dest="duration", type=float, action=DeprecatedAlias, new="--sim-duration",
                   metavar="TIME", help=argparse.SUPPRESS)
    p.add_argument("--time-scale", type=float, default=None,
                   help="simulated time units per wall second, 0: as fast as possible (default: from "
                        "--wall-duration, else the simulated duration in 20 wall seconds)")
    p.add_argument("--wall-duration", type=float, default=None,
                   help="finish the simulated duration in this many wall seconds (sets the time scale) "
                        "(default: none)")
    p.add_argument("--rate", type=float, default=20.0, metavar="HZ", help="state publications per wall second")
    p.add_argument("--steps-per-publish", type=int, default=None,
                   help="with time scale 0: integration steps between publications (default: 2000; aircraft 20)")
    p.add_argument("--nav-rotation", type=float, default=0.0,
                   help="rotation of the navigation frame about the parent's z axis, deg")
    p.add_argument("--nav-tilt", type=float, default=None,
                   help="tilt of the navigation frame about the parent's x axis, deg (default: the preset's: 0; "
                        "earth: the obliquity)")
    p.add_argument("--t0", type=time_arg, default=0.0, metavar="T",
                   help="start time: tree time unit, or a calendar time, 2026-06-21T10:00:00Z (UTC) or with a scale "
                        "prefix utc:, tai:, tt:, tdb: (TDB seconds past J2000 in the tree) (default: 0)")
    p.add_argument("--dtype", choices=["float32", "float64"], default=None,
                   help="state dtype; the aircraft preset is float64 only (default: float32; aircraft float64)")
    g = p.add_argument_group("aircraft preset")
    g.add_argument("--inertial", default=None, help="Earth-centred inertial frame (default: earth)")
    g.add_argument("--lat", type=float, default=None, help="geodetic latitude of the NED frame, deg (default: 45)")
    g.add_argument("--lon", type=float, default=None, help="longitude of the NED frame, deg (default: 7)")
    g.add_argument("--altitude", type=float, default=None, help="initial height above the NED origin, m (default: 1000)")
    g.add_argument("--airspeed", type=float, default=None, help="trimmed airspeed, m/s (default: 60)")
    g.add_argument("--heading", type=float, default=None, help="heading from north, deg (default: 0)")
    add_connection_args(p, client_id="vehicle-NAME (NAME: --name)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stdout")
    return one_line_errors(p)


def _quat_zx(rot_z_deg: float, tilt_x_deg: float) -> np.ndarray:
    """q_nav2parent = Rz(rot) Rx(tilt), scalar first."""
    hz, hx = 0.5 * rot_z_deg * _DEG, 0.5 * tilt_x_deg * _DEG
    qz = np.array([math.cos(hz), 0.0, 0.0, math.sin(hz)])
    qx = np.array([math.cos(hx), math.sin(hx), 0.0, 0.0])
    return quat_multiply(qz, qx)


def _body_quat(r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Velocity-aligned body axes: x along v, z along r x v."""
    x = v / np.linalg.norm(v)
    z = np.cross(r, v)
    z = z / np.linalg.norm(z)
    y = np.cross(z, x)
    return matrix_to_quat(np.column_stack([x, y, z]))


def start_time(t0: float, tree_time_unit: str) -> float:
    """The start time in the tree's time unit: ``--t0`` as given (a number is already in it), or
    a calendar time's TDB seconds past J2000 divided by the unit."""
    if isinstance(t0, CalendarTime):
        return float(t0) / time_unit_s(tree_time_unit)
    return float(t0)


def _remove_leftovers(client: Any, name: str, nav: str, log: Any) -> None:
    """Remove what an earlier run of vehicle ``name`` (same client id) left under its navigation
    frame ``nav``: its intermediate frames released through the manager, the others removed."""
    try:
        names = client.list_frames(root=nav)
    except errors.UnknownFrameError:
        return
    for n in reversed(names):
        try:
            if n.startswith(f"{name}/if"):
                client.intermediate({"op": "release", "name": n})
            else:
                client.remove(n)
        except errors.AccessDeniedError:
            raise  # the run cannot write at all: one line and an exit code (run_program)
        except errors.FrameError as exc:
            log(f"[{name}] could not remove leftover frame {n!r}: {exc}")


#: body samples kept while no server answers (the body frame keeps 2,000)
BODY_BACKLOG = 2000


def send_body_sample(veh: Any, t: float, position: Any, velocity: Any, q_body2nav: Any) -> None:
    """Publish one body-frame sample of vehicle ``veh``; while no server's liveliness token is
    seen, samples are kept (the last :data:`BODY_BACKLOG`) and go out as one update when a
    server is back, so an outage neither loses them nor blocks the vehicle on unacknowledged
    updates."""
    backlog = veh.__dict__.setdefault("_body_backlog", deque(maxlen=BODY_BACKLOG))
    backlog.append((float(t), np.asarray(position, dtype=np.float64), np.asarray(velocity, dtype=np.float64),
                    np.asarray(q_body2nav, dtype=np.float64)))
    if not veh.client.server_alive.is_set():
        return
    ts, rs, vs, qs = zip(*backlog)
    try:
        veh.client.update(veh.body, list(ts), np.stack(rs), np.stack(vs), np.stack(qs))
        veh.updates += 1
    except errors.AccessDeniedError:
        raise  # not allowed to write: the run ends with one line (run_program), not a line per sample
    except errors.FrameError as exc:
        veh.log(f"[{veh.name}] body update failed: {type(exc).__name__}: {plain(str(exc))}")
    backlog.clear()


class Vehicle:
    """The simulator state and its conversation with the RFM (one per process)."""

    def __init__(self, args: argparse.Namespace, client: Any, log: Any = print, log_always: Any = None):
        from rfm_server.precision import integrators

        self.integrators = integrators
        self.args = args
        self.client = client
        self.log = log
        pre = dict(PRESETS[args.preset])
        for k in ("a", "e", "i", "raan", "argp", "M", "mu", "dt", "duration", "parent"):
            val = getattr(args, k)
            if val is not None:
                pre[k] = val
        self.p = pre
        self.name = args.name
        self.parent = pre["parent"]
        self.length_unit, self.time_unit = pre["length_unit"], pre["time_unit"]
        self.dtype = np.float32 if args.dtype == "float32" else np.float64
        self.dt = float(self.dtype(pre["dt"]))  # exactly representable in the state dtype
        # the model's gravitational parameter is the one the integrator uses (rounded to its dtype)
        self.mu = float(self.dtype(pre["mu"]))
        self.n_total = int(round(float(pre["duration"]) / self.dt))
        self.use_if = args.frames == "intermediate"
        self.nav = f"{self.name}/nav"
        self.body = f"{self.name}/body"
        self.if_name: str | None = None
        self.seq = 0
        self.updates = 0
        self.log_always = log_always or log
        self._jumps: deque[dict[str, Any]] = deque()  # jump reports not yet acknowledged, in order
        self._jumps_held = False
        self._jumps_done: deque[dict[str, Any]] = deque(maxlen=4096)  # acknowledged, for a server that lost some
        self._server_id = client.server_id
        listing = client.request("list", {"v": 1, "names_only": True})
        self.tree_time_unit = listing["time_unit"]
        #: nav time unit -> tree time unit
        self.k_tree = time_unit_s(self.time_unit) / time_unit_s(self.tree_time_unit)
        self.t0_tree = start_time(args.t0, self.tree_time_unit)
        self.t0_nav = self.t0_tree / self.k_tree

    # ---------------------------------------------------------------- time
    def t_nav(self, n: int) -> float:
        return self.t0_nav + n * self.dt

    def t_tree(self, n: int) -> float:
        return self.t0_tree + (n * self.dt) * self.k_tree

    # ---------------------------------------------------------------- set-up
    def _cleanup(self) -> None:
        _remove_leftovers(self.client, self.name, self.nav, self.log)

    def setup(self) -> None:
        pre, a = self.p, self.args
        self._body_n = 0
        self._cleanup()
        tilt = a.nav_tilt if a.nav_tilt is not None else pre.get("tilt", 0.0)
        q = _quat_zx(a.nav_rotation, tilt)
        self.client.define(self.nav, self.parent, FixedMotion([0.0, 0.0, 0.0], q), self.length_unit, self.time_unit,
                           metadata={"vehicle": self.name, "role": "navigation", "mu": self.mu})
        r0, v0 = kepler.elements_to_state(pre["a"], pre["e"], pre["i"] * _DEG, pre["raan"] * _DEG,
                                          pre["argp"] * _DEG, pre["M"] * _DEG, self.mu)
        r0 = np.asarray(r0, dtype=np.float64).reshape(1, 3)
        v0 = np.asarray(v0, dtype=np.float64).reshape(1, 3)
        integ = self.integrators
        if self.use_if:
            from rfm_server.precision.levels import select_levels_for_orbit

            cp, cv = select_levels_for_orbit(pre["a"], pre["e"], self.mu, self.dt, dim=3, dtype=self.dtype)
            self.cp, self.cv = np.asarray(cp, dtype=np.float64), np.asarray(cv, dtype=np.float64)
            self.lanes = integ.make_lanes(r0, v0, self.dtype, self.cp, self.cv)
        else:
            self.cp = self.cv = None
            self.lanes = integ.make_lanes(r0, v0, self.dtype)
        # the truth's initial state: the state as stored in the integration dtype
        r_st, v_st = integ.nav_state(self.lanes, self.dt)
        self.initial = {"t": self.t0_tree, "frame": self.nav, "position": r_st[0].tolist(),
                        "velocity": v_st[0].tolist(), "mu": self.mu, "length_unit": self.length_unit,
                        "time_unit": self.time_unit}
        qb = _body_quat(r_st[0], v_st[0])
        self.client.define(self.body, self.nav,
                           SampledMotion([self.t0_nav], [r_st[0]], [v_st[0]], [qb], max_extrapolation=8 * self.dt,
                                         max_samples=2000),
                           metadata={"vehicle": self.name, "role": "body"})
        warm = self.lanes.copy()
        self.integrators.integrate(warm, self.dt, 1, self.mu,
                                   **({"crit_pos": self.cp, "crit_vel": self.cv} if self.use_if else {}))
        if self.use_if:
            self._create_if()
        self.publisher = declare_state_publisher(self.client.session,
                                                 f"{self.client.prefix}/state/{self.client.client_id}")

    def _segment(self) -> dict[str, Any]:
        L = self.lanes
        epoch = [self.t_tree(int(k)) for k in L.n_anchor[0]]
        return {"t": self.t_tree(L.n), "epoch": epoch, "position": L.p_if[0].astype(np.float64).tolist(),
                "velocity": L.v_if[0].astype(np.float64).tolist()}

    def _create_if(self) -> None:
        seg = self._segment()
        msg = {"op": "create", "parent": self.nav, "vehicle": self.name, "t": seg["t"], "epoch": seg["epoch"],
               "position": seg["position"], "velocity": seg["velocity"], "critical_position": self.cp.tolist(),
               "critical_velocity": self.cv.tolist(), "dtype": self.args.dtype}
        if self.if_name is not None:
            msg["name"] = self.if_name
        reply = self.client.intermediate(msg)
        self.if_name = reply["name"]
        self._sent_segment = (tuple(seg["epoch"]), tuple(seg["position"]), tuple(seg["velocity"]))

    def _report_jump(self) -> None:
        """Tell the server the IF's motion in force now, if it changed (synchronously: a state
        published afterwards is always transformable). While no server answers, the reports
        are queued in order, said once, and replayed when a server answers again (each is a
        segment of the frame's piecewise motion: none may be skipped)."""
        seg = self._segment()
        key = (tuple(seg["epoch"]), tuple(seg["position"]), tuple(seg["velocity"]))
        if key != self._sent_segment:
            L = self.lanes
            self._jumps.append({"op": "jump", "name": self.if_name, **seg,
                                "jumps_position": L.k_pos[0].tolist(), "jumps_velocity": L.k_vel[0].tolist()})
            self._sent_segment = key
        self._flush_jumps()

    def _check_server_kept_jumps(self) -> None:
        """After a server restart: re-queue the acknowledged jump reports the new server does
        not hold (a server killed before it saved them), ahead of the queued ones."""
        sid = self.client.server_id
        if sid == self._server_id or not self._jumps_done:
            self._server_id = sid
            return
        try:
            t_last = self.client.frame(self.if_name)["motion"]["t_start"][-1]
        except errors.UnknownFrameError:
            self._server_id = sid  # the whole frame is gone: recreated at the next report
            return
        except errors.ServerUnavailableError:
            return  # try again at the next publication
        self._server_id = sid
        t_last_tree = self.t0_tree + (t_last - self.t0_nav) * self.k_tree  # segment times: the nav frame's unit
        lost = [m for m in self._jumps_done if m["t"] > t_last_tree + 1e-12 * abs(t_last_tree)]
        if lost:
            self.log_always(f"[{self.name}] the restarted server lacks {len(lost)} acknowledged jump "
                            f"report{'s' if len(lost) > 1 else ''}: sending {'them' if len(lost) > 1 else 'it'} again")
            self._jumps.extendleft(reversed(lost))

    def _flush_jumps(self) -> None:
        self._check_server_kept_jumps()
        replayed = 0
        while self._jumps:
            try:
                self.client.intermediate(self._jumps[0])
            except errors.UnknownFrameError:  # a server that lost it (restart without snapshot)
                self._create_if()  # with the segment in force now: older ones are gone with that server
                self._jumps.clear()
                break
            except errors.ServerUnavailableError:  # also RequestTimeoutError
                if not self._jumps_held:
                    self._jumps_held = True
                    self.log_always(f"[{self.name}] no server answers: jump reports queued until it is back")
                return
            except errors.AccessDeniedError:
                raise  # not allowed to write: the run ends with one line (run_program)
            except errors.FrameError as exc:
                self.log_always(f"[{self.name}] jump report refused: {type(exc).__name__}: {plain(str(exc))}")
            self._jumps_done.append(self._jumps.popleft())
            replayed += 1
        if self._jumps_held:
            self._jumps_held = False
            self.log_always(f"[{self.name}] server answers again: {replayed} queued jump report"
                            f"{'' if replayed == 1 else 's'} replayed")

    # ---------------------------------------------------------------- stepping
    def advance(self, n_target: int) -> None:
        n = min(n_target, self.n_total) - self.lanes.n
        if n <= 0:
            return
        kw = {"crit_pos": self.cp, "crit_vel": self.cv} if self.use_if else {}
        self.integrators.integrate(self.lanes, self.dt, n, self.mu, **kw)

    @property
    def finished(self) -> bool:
        return self.lanes.n >= self.n_total

    @property
    def n(self) -> int:
        """Integration steps done."""
        return int(self.lanes.n)

    def state_message(self, done: bool = False) -> dict[str, Any]:
        L = self.lanes
        msg: dict[str, Any] = {
            "v": 1, "vehicle": self.name, "client_id": self.client.client_id, "seq": self.seq,
            "t": self.t_tree(L.n), "t_frame": self.t_nav(L.n), "step": int(L.n), "dt": self.dt,
            "frame": self.if_name if self.use_if else self.nav,
            "position": L.x[0].astype(np.float64).tolist(), "velocity": L.u[0].astype(np.float64).tolist(),
            "length_unit": self.length_unit, "time_unit": self.time_unit, "dtype": self.args.dtype,
            "setting": "intermediate" if self.use_if else "plain", "done": bool(done), "wall_time": time.time(),
            "truncation": [float(L.trunc[0, 0]), float(L.trunc[0, 1])], "initial": self.initial,
            "frames": [self.nav, self.body] + ([self.if_name] if self.if_name else []),
        }
        if self.use_if:
            msg["intermediate"] = {"name": self.if_name, "critical_position": self.cp.tolist(),
                                   "critical_velocity": self.cv.tolist(), "jumps_position": L.k_pos[0].tolist(),
                                   "jumps_velocity": L.k_vel[0].tolist()}
        return msg

    def publish(self, done: bool = False) -> None:
        from rfm_server.protocol import codec

        if self.use_if:
            self._report_jump()
        # body frame sample (nav frame, float64 read-out), fire-and-forget
        if self.lanes.n > self._body_n:
            r, v = self.integrators.nav_state(self.lanes, self.dt)
            send_body_sample(self, self.t_nav(self.lanes.n), r[0], v[0], _body_quat(r[0], v[0]))
            self._body_n = self.lanes.n
        self.publisher.put(codec.encode(self.state_message(done)))
        self.seq += 1

    def close(self) -> None:
        pub = getattr(self, "publisher", None)
        if pub is not None:
            pub.undeclare()
            self.publisher = None


# ============================================================================ aircraft
class RemoteTree:
    """What :class:`~rfm_server.dynamics.RigidBody6DOF` needs of a tree, every value the RFM
    server's: ``transform(target, source, t, order)``, ``kinematics(nav, inertial, t)``,
    ``frame(name)`` (units, from the frame's definition) and ``time_unit`` (the tree's).

    With a ``mirror`` (the local :class:`~clients.mirror.TreeListener`), each value is computed
    from the mirror exactly as the server computes it (the same tree code on the same
    definitions: the ``<prefix>/transform`` and ``<prefix>/kinematics`` answers, bit for bit),
    and the server is asked only for what the mirror lacks; so the aircraft flies on through a
    server restart or outage. Without one, every value is a query.

    Answers are cached per exact ``(query, frames, t, order)`` in a small LRU: a fixed-step RK4
    asks at t, t + h/2 (twice) and t + h, which is the next step's t, so one step costs two
    lookups of each kind. Nothing is assumed constant in time. :attr:`queries` counts the
    server's answers, :attr:`local` the mirror's.
    """

    def __init__(self, client: Any, cache_size: int = 16, mirror: Any = None):
        from collections import OrderedDict

        self.client = client
        self.mirror = mirror
        self.time_unit = client.request("list", {"v": 1, "names_only": True})["time_unit"]
        self._units: dict[str, Any] = {}
        self._cache: "OrderedDict[tuple, Any]" = OrderedDict()
        self._size = cache_size
        self.queries = {"kinematics": 0, "transform": 0}
        self.local = {"kinematics": 0, "transform": 0}

    def _cached(self, key: tuple, local: Any, ask: Any) -> Any:
        hit = self._cache.get(key)
        if hit is None:
            hit = None
            if self.mirror is not None:
                try:
                    hit = local()
                    self.local[key[0]] += 1
                except (errors.UnknownFrameError, errors.FutureExtrapolationError):
                    hit = None  # the mirror lacks it (not yet received): the server has it
            if hit is None:
                hit = ask()
                self.queries[key[0]] += 1
            self._cache[key] = hit
            if len(self._cache) > self._size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return hit

    def frame(self, name: str) -> Any:
        f = self._units.get(name)
        if f is None:
            from types import SimpleNamespace

            fd = None
            if self.mirror is not None:
                try:
                    fd = self.mirror.definition(name)
                except errors.FrameError:
                    fd = None
            if fd is None:
                fd = self.client.frame(name)
            f = self._units[name] = SimpleNamespace(name=name, length_unit=fd["length_unit"], time_unit=fd["time_unit"])
        return f

    def transform(self, target: str, source: str, t: float, order: int = 2) -> Any:
        t = float(t)
        return self._cached(("transform", target, source, t, order),
                            lambda: self.mirror.lookup(target, source, t, order=order).transform,
                            lambda: self.client.lookup(target, source, t, order=order).transform)

    def kinematics(self, nav: str, inertial: str, t: float) -> Any:
        t = float(t)
        return self._cached(("kinematics", nav, inertial, t), lambda: self.mirror.kinematics_as_served(nav, inertial, t),
                            lambda: self.client.kinematics(nav, inertial, t))


def _network_body_class() -> Any:
    from rfm_server.dynamics import RigidBody6DOF

    class NetworkRigidBody(RigidBody6DOF):
        """:class:`RigidBody6DOF` whose navigation-frame kinematics come from the server's
        ``kinematics`` queryable (through :class:`RemoteTree`) instead of a local tree."""

        def kinematics(self, t: float | None = None) -> Any:
            t = self.t if t is None else float(t)
            kin = self.tree.kinematics(self.nav, self.inertial, t)  # nav's units (the reply's)
            lf, tf = self._factors(self.nav)
            return kin if (lf == 1.0 and tf == 1.0) else kin.scaled(lf, tf)

    return NetworkRigidBody


class AircraftVehicle:
    """The ``aircraft`` preset: :mod:`rfm_server.dynamics.aircraft`'s trimmed aircraft flown over the network.

    Same interface as :class:`Vehicle` for :func:`run` (``setup``, ``advance``, ``publish``,
    ``finished``, ``n``, ``close``).
    """

    def __init__(self, args: argparse.Namespace, client: Any, log: Any = print, log_always: Any = None):
        pre = dict(PRESETS[args.preset])
        for k in ("dt", "duration", "parent", "inertial", "lat", "lon", "altitude", "airspeed", "heading"):
            val = getattr(args, k, None)
            if val is not None:
                pre[k] = val
        self.p, self.args, self.client, self.log = pre, args, client, log
        self.name = args.name
        self.parent, self.inertial = pre["parent"], pre["inertial"]
        self.length_unit, self.time_unit = "m", "s"
        self.dt = float(pre["dt"])
        self.n_total = int(round(float(pre["duration"]) / self.dt))
        self.nav = f"{self.name}/nav"
        self.body = f"{self.name}/body"
        self.if_name = None
        self.seq = 0
        self.updates = 0
        self.mirror = client.listener() if hasattr(client, "listener") else None  # closed with the client
        self.remote = RemoteTree(client, mirror=self.mirror)
        self.tree_time_unit = self.remote.time_unit
        self.k_tree = time_unit_s(self.time_unit) / time_unit_s(self.tree_time_unit)  # nav s -> tree units
        self.t0_tree = start_time(args.t0, self.tree_time_unit)
        self.t0_nav = self.t0_tree / self.k_tree
        self.model: Any = None
        self.publisher: Any = None
        self._n = 0
        self._body_n = -1

    # ---------------------------------------------------------------- time
    def t_nav(self, n: int) -> float:
        return self.t0_nav + n * self.dt

    @property
    def n(self) -> int:
        return self._n

    @property
    def finished(self) -> bool:
        return self._n >= self.n_total

    # ---------------------------------------------------------------- set-up
    def _define_earth(self) -> None:
        """Use the server's Earth-centred inertial and Earth-fixed frames, or define them (as
        :func:`rfm_server.dynamics.aircraft.earth_frames` does: inertial fixed at the root's origin, Earth-fixed
        turning about its z axis at OMEGA_EARTH_RAD_S, both in m and s)."""
        from rfm_server.dynamics.aircraft import OMEGA_EARTH_RAD_S

        names = self.client.list_frames()
        meta = {"defined_by": f"vehicle {self.name}"}
        if self.inertial not in names:
            self.client.define(self.inertial, names[0], FixedMotion([0.0, 0.0, 0.0]), "m", "s",
                               metadata={**meta, "role": "earth-centred inertial"})
            self.log(f"[{self.name}] defined the inertial frame {self.inertial!r} under {names[0]!r}")
        if self.parent not in names:
            self.client.define(self.parent, self.inertial,
                               UniformMotion(angular_velocity=[0.0, 0.0, OMEGA_EARTH_RAD_S]), "m", "s",
                               metadata={**meta, "role": "earth-fixed"})
            self.log(f"[{self.name}] defined the Earth-fixed frame {self.parent!r} under {self.inertial!r}")

    def _cleanup(self) -> None:
        _remove_leftovers(self.client, self.name, self.nav, self.log)

    def setup(self) -> None:
        from rfm_server.dynamics.aircraft import earth_frames, make_aircraft

        pre = self.p
        self._cleanup()
        self._define_earth()
        # the NED frame: exactly rfm_server.dynamics.aircraft.earth_frames' definition, in the parent's length unit
        ned = earth_frames(pre["lat"], pre["lon"]).frame("ned").motion
        scale = 1.0 / length_unit_m(self.remote.frame(self.parent).length_unit)
        self.client.define(self.nav, self.parent, FixedMotion(ned.position * scale, ned.orientation), "m", "s",
                           metadata={"vehicle": self.name, "role": "navigation", "axes": "north-east-down",
                                     "lat_deg": pre["lat"], "lon_deg": pre["lon"]})
        # the trimmed aircraft of rfm_server.dynamics.aircraft.make_aircraft, its kinematics asked of the server
        proto = make_aircraft(self.remote, pre["airspeed"], pre["altitude"], pre["heading"], pre["lat"],
                              nav=self.nav, inertial=self.inertial, ned=self.nav, ecef=self.parent,
                              t0_s=self.t0_tree)
        s = proto.state
        self.model = _network_body_class()(
            self.remote, self.nav, self.inertial, proto.mass, proto.inertia, proto.forces, position=s.position,
            velocity=s.velocity, q_body2nav=s.q_body2nav, omega_body=s.omega_body, t0=self.t0_tree)
        self.dt_tree = self.dt * self.k_tree
        self.initial = {"t": self.t0_tree, "frame": self.nav, "position": s.position.tolist(),
                        "velocity": s.velocity.tolist(), "mu": MU_EARTH_M3_PER_S2, "length_unit": "m", "time_unit": "s"}
        self.model_block = {"kind": "aircraft", "lat_deg": float(pre["lat"]), "lon_deg": float(pre["lon"]),
                            "altitude_m": float(pre["altitude"]), "airspeed_m_s": float(pre["airspeed"]),
                            "heading_deg": float(pre["heading"]), "dt": self.dt, "inertial": self.inertial,
                            "earth_fixed": self.parent}
        self.client.define(self.body, self.nav,
                           SampledMotion([self.t0_nav], [s.position], [s.velocity], [s.q_body2nav],
                                         max_extrapolation=max(8 * self.dt, 5.0), max_samples=2000),
                           metadata={"vehicle": self.name, "role": "body"})
        self._body_n = 0
        self.publisher = declare_state_publisher(self.client.session,
                                                 f"{self.client.prefix}/state/{self.client.client_id}")

    # ---------------------------------------------------------------- stepping
    def t_tree(self, n: int) -> float:
        """Tree time of step ``n``: ``t0 + n dt`` from the integer step count."""
        return self.t0_tree + n * self.dt_tree

    def advance(self, n_target: int) -> None:
        """Step the model to step ``min(n_target, n_total)``; each step is atomic (a refused
        query leaves the state at the step's start) and the model's time stays ``t_tree(n)``."""
        while self._n < min(n_target, self.n_total):
            self.model.step(self.dt_tree)
            self._n += 1
            if self.model.t != self.t_tree(self._n):
                raise errors.InternalError(
                    f"model time {self.model.t!r} {self.tree_time_unit} at step {self._n} is not "
                    f"t0 + n dt = {self.t_tree(self._n)!r} {self.tree_time_unit}")

    def state_message(self, done: bool = False) -> dict[str, Any]:
        s = self.model.state
        return {
            "v": 1, "vehicle": self.name, "client_id": self.client.client_id, "seq": self.seq,
            "t": self.t_tree(self._n), "t_frame": self.t_nav(self._n), "step": self._n, "dt": self.dt,
            "frame": self.nav, "position": s.position.tolist(), "velocity": s.velocity.tolist(),
            "length_unit": "m", "time_unit": "s", "dtype": "float64", "setting": "plain", "done": bool(done),
            "wall_time": time.time(), "initial": self.initial, "frames": [self.nav, self.body],
            "model": self.model_block,
        }

    def publish(self, done: bool = False) -> None:
        from rfm_server.protocol import codec

        if self._n > self._body_n:
            s = self.model.state
            send_body_sample(self, self.t_nav(self._n), s.position, s.velocity, s.q_body2nav)
            self._body_n = self._n
        self.publisher.put(codec.encode(self.state_message(done)))
        self.seq += 1

    def close(self) -> None:
        if self.publisher is not None:
            self.publisher.undeclare()
            self.publisher = None
        q, m = self.remote.queries, self.remote.local
        self.log(f"[{self.name}] kinematics and transforms: {m['kinematics']} and {m['transform']} from the local "
                 f"mirror, {q['kinematics']} and {q['transform']} asked of the server")


def _connect(args: argparse.Namespace, stop: threading.Event, note: Any) -> Any:
    """The vehicle's connection, client id ``--client-id`` (default the identity the zenoh
    configuration authenticates with, else ``vehicle-<name>``): a second vehicle with the same client id while the first
    runs is refused here (the library refuses a live client id), before it touches anything,
    and the message says so in the vehicle's terms."""
    from clients.client import connect

    cid = client_id_of(args, f"vehicle-{args.name}")
    try:
        return connect(args.endpoint, prefix=args.prefix, client_id=cid,
                       zenoh_config=args.zenoh_config, mode=args.mode, wait_s=args.wait, stop=stop, announce=note)
    except errors.InvalidNameError as exc:
        if exc.field != "client_id" or "in use" not in str(exc):
            raise
        if cid != f"vehicle-{args.name}":
            raise errors.InvalidNameError(f"{exc.message}; give this vehicle another --client-id (or login)",
                                          "client_id") from None
        raise errors.InvalidNameError(
            f"a vehicle named {args.name!r} is already running (its client id vehicle-{args.name} is live); "
            "choose another --name or stop that vehicle first", "name") from None


class ServerWatch:
    """One line when the server goes away, one when it is back (from the client's view of the
    server's liveliness token); :meth:`check` is called from the program's loop."""

    def __init__(self, client: Any, who: str, say: Any) -> None:
        self.client, self.who, self.say = client, who, say
        self.up = client.server_alive.is_set()
        self.lost_at: float | None = None

    def check(self) -> None:
        up = self.client.server_alive.is_set()
        if up == self.up:
            return
        self.up = up
        if not up:
            self.lost_at = time.monotonic()
            self.say(f"[{self.who}] server unavailable: going on from the local state")
        else:
            away = "" if self.lost_at is None else f" after {time.monotonic() - self.lost_at:.1f} s"
            self.say(f"[{self.who}] server back{away} (id {self.client.server_id})")


def run(args: argparse.Namespace, stop: threading.Event) -> int:
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    note = lambda *a: print(*a, flush=True)  # noqa: E731 - said even with --quiet
    with _connect(args, stop, lambda text: note(f"[{args.name}] {text}")) as client:
        veh = (AircraftVehicle if PRESETS[args.preset].get("kind") == "aircraft" else Vehicle)(
            args, client, log=say, log_always=note)
        watch = ServerWatch(client, veh.name, note)
        try:
            veh.setup()
            scale = args.time_scale
            sim_total = veh.n_total * veh.dt
            if args.wall_duration:
                scale = sim_total / args.wall_duration
            if scale is None:
                scale = sim_total / 20.0
            say(f"[{veh.name}] ready: frames {veh.nav}, {veh.body}{', ' + veh.if_name if veh.if_name else ''}; "
                f"dt {veh.dt:g} {veh.time_unit}, {veh.n_total} steps, time scale {scale:g} {veh.time_unit}/s")
            period = 1.0 / args.rate
            veh.publish()
            wall0 = time.monotonic()
            k = 0
            while not veh.finished and not stop.is_set():
                k += 1
                if scale > 0:
                    target = int(scale * k * period / veh.dt)
                else:
                    target = veh.n + args.steps_per_publish
                veh.advance(target)
                watch.check()
                veh.publish(done=veh.finished)
                if scale > 0:
                    stop.wait(max(0.0, wall0 + k * period - time.monotonic()))
            if not veh.finished:  # stopped early: a last message says so
                veh.publish(done=True)
            say(f"[{veh.name}] {'finished' if veh.finished else 'stopped'} at step {veh.n} "
                f"(t = {veh.t_nav(veh.n):.6g} {veh.time_unit}), {veh.seq} states published")
        finally:
            veh.close()
        rc = max(refusal_verdict(veh.name, veh.updates, client), reannounce_verdict(veh.name, client))
        if not veh.finished:
            print(f"rfm vehicle: {veh.name} interrupted at step {veh.n} of {veh.n_total}", file=sys.stderr)
            return EXIT_INTERRUPTED
    return rc


def refusal_verdict(name: str, updates: int, client: Any, settle_s: float = 1.0) -> int:
    """0, or ``EXIT_FAILED`` with one line when the server refused every update sent (a run
    that moved nothing on the server is not a success); a partial refusal is counted in one
    line. Refusals arrive asynchronously: up to ``settle_s`` is given for the last ones."""
    if updates == 0:
        return 0
    if client.refusal_count:
        client.wait_refusals(updates, settle_s)
    refused = client.refusal_count
    if refused == 0:
        return 0
    last = client.refusals[-1]
    if refused >= updates:
        print(f"rfm vehicle: {name}: all {updates} updates were refused by the server "
              f"(last: {type(last).__name__}: {plain(str(last))})", file=sys.stderr)
        return EXIT_FAILED
    print(f"rfm vehicle: {name}: {refused} of {updates} updates were refused by the server "
          f"(last: {type(last).__name__}: {plain(str(last))})", file=sys.stderr)
    return 0


def reannounce_verdict(name: str, client: Any) -> int:
    """0, or ``EXIT_FAILED`` with one line naming the frames whose re-announcement to a restarted
    server was refused (another client took the name: the vehicle's updates of them are refused)."""
    refused = dict(client.reannounce_refused)
    if not refused:
        return 0
    what = "; ".join(f"{frame} ({type(exc).__name__}: {plain(str(exc))})" for frame, exc in refused.items())
    print(f"rfm vehicle: {name}: FAILED: the restarted server refused the re-announcement of {len(refused)} "
          f"frame(s): {what}", file=sys.stderr)
    return EXIT_FAILED


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    aircraft = PRESETS[args.preset].get("kind") == "aircraft"
    if aircraft and (args.frames != "plain" or args.dtype == "float32"):
        print("rfm vehicle: the aircraft preset integrates in float64 in its navigation frame "
              "(no --frames intermediate, no --dtype float32)", file=sys.stderr)
        return 2
    if args.dtype is None:
        args.dtype = "float64" if aircraft else "float32"
    if args.steps_per_publish is None:
        args.steps_per_publish = 20 if aircraft else 2000
    return run_program("vehicle", run, args)


if __name__ == "__main__":
    sys.exit(main())
