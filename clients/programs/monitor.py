"""``rfm monitor``: the error monitor.

Subscribes to every vehicle's state (``<prefix>/state/*``), knowing no vehicle or frame name in
advance. Each state is expressed in the vehicle's own frame; the monitor asks the RFM to
transform it into the frame where the vehicle's truth is known (the frame named by the
``initial`` block the vehicle publishes with every state), propagates the truth there
analytically (float64 Kepler, :func:`rfm_server.frames.kepler.propagate`, from that initial state), and
publishes the difference on ``<prefix>/error/<its client id>/<vehicle>`` (``schemas/vehicle_error.json``) with
the estimated round-off bound (:mod:`rfm_server.precision.roundoff`: eqs. 26-30 for intermediate frames,
eq. 11 summed over steps without).

A vehicle whose state carries a ``model`` block is not a two-body orbit. For ``kind:
"aircraft"`` (``rfm vehicle --preset aircraft``) the truth is
:mod:`rfm_server.dynamics.aircraft`'s model run in-process in float64 (:class:`AircraftTruth`: the frames
of ``earth_frames``, the Earth-fixed one turning as the network's does (its definition, read
once from the mirror or the server), and the trimmed aircraft of ``make_aircraft`` from the
vehicle's start time, stepped with the vehicle's dt, as ``simulate`` runs them), in the
vehicle's NED navigation frame; the error is then what the network adds (the kinematics and
transforms asked of the server) plus the vehicle frames' round-off, not a truncation error. A model of another kind gets no truth: the monitor counts
its states, says so once and publishes no error for it.

A vehicle is *stale* when its client's liveliness token disappears or no state came for
``--stale-after`` seconds, unless it said it was done. A live table is printed every
``--table-every`` seconds; at exit (SIGINT/SIGTERM, ``--duration``, or ``--exit-when-done N``)
a summary is printed and written as JSON (``--summary``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from clients.feed import HeldStates, Presence, StateFeed, StateFrames, declare_state_publisher
from clients.programs._run import (add_connection_args, add_vehicle_watch_args, client_id_of, plain, program_parser,
                                   run_program, stopped_code)
from rfm_server.protocol import codec
from rfm_server.frames import errors
from rfm_server.frames import kepler
from rfm_server.precision import roundoff
from rfm_server.frames.units import length_unit_m, time_unit_s

__all__ = ["main", "build_parser", "Monitor", "VehicleTrack", "truth_state", "roundoff_bounds", "AircraftTruth"]


def truth_state(initial: dict[str, Any], t_tree: float, tree_time_unit: str) -> tuple[np.ndarray, np.ndarray]:
    """Float64 Kepler propagation of a published initial state to tree time ``t_tree``,
    in the initial state's frame and units."""
    k = time_unit_s(tree_time_unit) / time_unit_s(initial["time_unit"])
    dt = (t_tree - initial["t"]) * k
    r, v = kepler.propagate(np.asarray(initial["position"]), np.asarray(initial["velocity"]), dt, initial["mu"])
    return np.asarray(r), np.asarray(v)


class AircraftTruth:
    """Float64 in-process truth of an aircraft vehicle (a state's ``model`` block, kind
    ``aircraft``): :func:`rfm_server.dynamics.aircraft.earth_frames` + :func:`~rfm_server.dynamics.aircraft.make_aircraft`
    from tree time ``t0`` (the vehicle's initial state's), stepped with the vehicle's ``dt`` (what
    :func:`rfm_server.dynamics.aircraft.simulate` runs), state relative to its NED frame, m and
    m/s. ``earth_motion``: the Earth-fixed frame's motion relative to the inertial frame as the
    network defines it (a rotation about the common origin, e.g. ITRF93's Chebyshev records),
    else ``earth_frames``' uniform rotation. :meth:`at` steps forward on demand (a step asked
    twice is not recomputed; an earlier step restarts from the beginning)."""

    def __init__(self, model: dict[str, Any], t0: float = 0.0, earth_motion: Any = None):
        self.model = dict(model)
        self.t0 = float(t0)
        self.earth_motion = earth_motion
        self._start()

    def _start(self) -> None:
        from rfm_server.dynamics.aircraft import earth_frames, make_aircraft
        from rfm_server.frames.tree import FrameTree

        m = self.model
        tree = FrameTree("eci", "m", "s")
        if self.earth_motion is not None:
            tree.add("ecef", "eci", self.earth_motion)
        tree = earth_frames(m["lat_deg"], m["lon_deg"], tree)
        self.body = make_aircraft(tree, m["airspeed_m_s"], m["altitude_m"], m["heading_deg"], m["lat_deg"],
                                  t0_s=self.t0)
        self.n = 0

    def at(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        if step < self.n:
            self._start()
        while self.n < step:
            self.body.step(float(self.model["dt"]))
            self.n += 1
        s = self.body.state
        return s.position, s.velocity


def roundoff_bounds(msg: dict[str, Any], track: "VehicleTrack | None" = None) -> tuple[float | None, float | None]:
    """Bound (position, velocity) on the round-off of a vehicle's state, in its units: the study's
    bound, :func:`rfm_server.precision.roundoff.roundoff_bound`, on what the messages say.

    A two-body vehicle (``initial`` with ``mu``): its orbit is the float64 Kepler propagation of
    the ``initial`` state, sampled over the ``step * dt`` integrated, with its state transition
    matrices (:func:`~rfm_server.precision.roundoff.orbit_growth`); with an intermediate frame
    the levels and jump counts of the ``intermediate`` block (an analytic frame re-anchored
    exactly, as the vehicles integrate: the study's ``f32_if_x64``); the truncation term is the
    message's embedded estimate (from float32 stage derivatives it also counts their rounding:
    looser, still a bound). A vehicle of another model (no ``mu``): the published elements seen
    so far (``track``) as the state's magnitudes, no growth (None when none was seen).
    """
    N = roundoff.mantissa_bits(msg.get("dtype", "float32"))
    steps = int(msg.get("step", 0))
    dt = msg.get("dt")
    ini = msg.get("initial") or {}
    trunc = msg.get("truncation") or [0.0, 0.0]
    im = msg.get("intermediate")
    if steps <= 0 or dt is None:
        return None, None
    if "mu" in ini and "model" not in msg:
        r0 = np.asarray(ini["position"], dtype=np.float64).reshape(1, -1)
        v0 = np.asarray(ini["velocity"], dtype=np.float64).reshape(1, -1)
        rs, vs, acc, phi = roundoff.orbit_growth(r0, v0, float(ini["mu"]), steps * float(dt), n_samples=32)
    else:
        if track is None or track.lsb_samples == 0:
            return None, None
        # magnitudes whose LSB is the mean LSB seen (2**(e - N + 1) is the LSB of 2**e)
        rs = (track.lsb_pos_sum / track.lsb_samples * 2.0 ** (N - 1))[None, None]
        vs = (track.lsb_vel_sum / track.lsb_samples * 2.0 ** (N - 1))[None, None]
        acc, phi = np.zeros_like(vs), None
    kw: dict[str, Any] = {}
    if im is not None:
        kw = dict(scheme="if_analytic", reanchor="exact", crit_position=im["critical_position"],
                  crit_velocity=im["critical_velocity"],
                  jumps_position=np.asarray(im["jumps_position"], dtype=float)[None],
                  jumps_velocity=np.asarray(im["jumps_velocity"], dtype=float)[None])
    pos, vel = roundoff.roundoff_bound(N, steps, float(dt), rs, vs, acc, growth=phi,
                                       truncation=(float(trunc[0]), float(trunc[1])), **kw)
    return float(pos[0]), float(vel[0])


@dataclass
class VehicleTrack:
    """What the monitor knows of one vehicle (all learnt from its messages)."""

    name: str
    client_id: str | None = None
    setting: str = "plain"
    truth_frame: str = ""
    state_frame: str = ""
    length_unit: str = "DU"
    time_unit: str = "TU"
    states: int = 0
    errors: int = 0
    unresolved: int = 0
    last_seq: int = -1
    missed: int = 0
    last_wall: float = 0.0
    status: str = "live"
    done: bool = False
    step: int = 0
    t: float = 0.0
    pos_err: float = math.nan
    vel_err: float = math.nan
    pos_rel: float = math.nan
    pos_err_max: float = 0.0
    vel_err_max: float = 0.0
    pos_err_sum: float = 0.0
    bound_pos: float | None = None
    bound_vel: float | None = None
    truncation: float | None = None
    latency_sum_s: float = 0.0
    latency_max_s: float = 0.0
    lsb_pos_sum: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lsb_vel_sum: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lsb_samples: int = 0
    path: list[str] = field(default_factory=list)
    truth: str = "kepler"  # "kepler", "aircraft" or "none" (a model the monitor does not know)
    model_truth: Any = None

    def summary(self) -> dict[str, Any]:
        return {
            "vehicle": self.name, "setting": self.setting, "truth": self.truth, "status": self.status, "truth_frame": self.truth_frame,
            "state_frame": self.state_frame, "path": self.path, "length_unit": self.length_unit,
            "time_unit": self.time_unit, "states": self.states, "errors_computed": self.errors,
            "unresolved": self.unresolved, "missed": self.missed, "steps": self.step, "t_final": self.t,
            "position_error_final": self.pos_err, "velocity_error_final": self.vel_err,
            "position_error_rel_final": self.pos_rel, "position_error_max": self.pos_err_max,
            "velocity_error_max": self.vel_err_max,
            "position_error_mean": self.pos_err_sum / self.errors if self.errors else None,
            "position_error_final_m": self.pos_err * length_unit_m(self.length_unit) if self.errors else None,
            "roundoff_bound_position": self.bound_pos, "roundoff_bound_velocity": self.bound_vel,
            "truncation_estimate": self.truncation,
            "latency_mean_s": self.latency_sum_s / self.errors if self.errors else None,
            "latency_max_s": self.latency_max_s,
        }


class Monitor:
    """Turns vehicle states into errors (worker side; the feed fills its queue).

    Transforms are answered by ``frames`` (the local mirror, with a server round trip only for
    what it lacks); without ``frames``, by the server client for every state.
    """

    def __init__(self, client: Any, feed: StateFeed, stale_after_s: float = 2.0, publish: bool = True,
                 on_error: Callable[[dict[str, Any]], None] | None = None, frames: StateFrames | None = None):
        self.client = client
        self.feed = feed
        self.frames = frames
        self.held = None if frames is None else HeldStates(frames, lambda: feed.server_up,
                                                           server_since=lambda: feed.server_since)
        self.presence = Presence(feed, stale_after_s)
        self._server_lost_at: float | None = None
        self.stale_after_s = stale_after_s
        self.tracks: dict[str, VehicleTrack] = {}
        self.tree_time_unit = client.request("list", {"v": 1, "names_only": True})["time_unit"]
        self._pubs: dict[str, Any] = {}
        self.publish = publish
        self.on_error = on_error
        self.errors_published = 0

    def _put(self, vehicle: str, msg: dict[str, Any]) -> None:
        if not self.publish:
            return
        pub = self._pubs.get(vehicle)
        if pub is None:
            pub = declare_state_publisher(self.client.session,
                                          f"{self.client.prefix}/error/{self.client.client_id}/{vehicle}")
            self._pubs[vehicle] = pub
        pub.put(codec.encode(msg))
        self.errors_published += 1
        if self.on_error is not None:
            self.on_error(msg)

    def handle(self, kind: str, msg: dict[str, Any]) -> None:
        if kind == "state":
            self.on_state(msg)
        elif kind == "gone":
            self.presence.gone(msg["client_id"])
        elif kind == "alive":
            self.presence.alive(msg["client_id"])
            for tr in self.tracks.values():
                if tr.client_id == msg["client_id"] and tr.status == "stale":
                    tr.status = "live"
        elif kind == "server_down":
            self._server_lost_at = time.monotonic()
            print(f"[monitor] server unavailable: states are kept and transformed from the local mirror "
                  f"(vehicles are not stale for that)", flush=True)
        elif kind == "server_up":
            if self._server_lost_at is not None:
                held = len(self.held) if self.held is not None else 0
                print(f"[monitor] server back after {time.monotonic() - self._server_lost_at:.1f} s "
                      f"(id {msg['server_id']}); {held} states held for it", flush=True)
            self._server_lost_at = None

    def check_stale(self) -> None:
        if self.held is not None:
            self.held.retry()
        for tr in self.tracks.values():
            if tr.status == "live":
                why = self.presence.verdict(tr.client_id, tr.last_wall)
                if why is not None:
                    self._mark_stale(tr, why)

    def finish(self, timeout_s: float) -> None:
        """Hand over the states still held (waiting for the mirror, or the server), for at most
        ``timeout_s``; what is left counts as unresolved."""
        if self.held is None:
            return
        self.held.drain(timeout_s)
        for q in self.held.held.values():
            for msg, _, _ in q:
                self.tracks[msg["vehicle"]].unresolved += 1
        if len(self.held):
            print(f"[monitor] {len(self.held)} states could not be transformed before the deadline", flush=True)

    def _mark_stale(self, tr: VehicleTrack, why: str) -> None:
        if tr.status == "stale":
            return
        tr.status = "stale"
        print(f"[monitor] {tr.name} is stale ({why})", flush=True)
        self._put(tr.name, self._error_msg(tr, tr.last_seq if tr.last_seq >= 0 else 0))

    def _error_msg(self, tr: VehicleTrack, seq: int, latency_s: float | None = None) -> dict[str, Any]:
        out: dict[str, Any] = {
            "v": 1, "vehicle": tr.name, "seq": seq, "t": tr.t, "truth_frame": tr.truth_frame or tr.state_frame or "unknown",
            "position_error": 0.0 if math.isnan(tr.pos_err) else tr.pos_err,
            "velocity_error": 0.0 if math.isnan(tr.vel_err) else tr.vel_err,
            "length_unit": tr.length_unit, "time_unit": tr.time_unit, "setting": tr.setting,
            "status": tr.status, "step": tr.step, "roundoff_bound_position": tr.bound_pos,
            "roundoff_bound_velocity": tr.bound_vel, "truncation_estimate": tr.truncation,
        }
        if tr.state_frame:
            out["state_frame"] = tr.state_frame
        if tr.path:
            out["path"] = tr.path
        if not math.isnan(tr.pos_rel):
            out["position_error_rel"] = tr.pos_rel
            out["position_error_m"] = out["position_error"] * length_unit_m(tr.length_unit)
        if latency_s is not None:
            out["latency_s"] = latency_s
        return out

    def _definition(self, name: str) -> dict[str, Any]:
        """A frame's definition: the local mirror's (it holds the network's frames through a
        server outage), else the server's."""
        mirror = getattr(self.frames, "mirror", None)
        if mirror is not None:
            try:
                return mirror.definition(name)
            except errors.FrameError:
                pass
        return self.client.frame(name)

    def _earth_motion(self, name: str, model: dict[str, Any], t0: float) -> Any:
        """The motion of an aircraft's Earth-fixed frame relative to its inertial frame, as the
        RFM defines it, for the truth; ``None`` (the truth uses ``earth_frames``' uniform
        rotation, said in one line) when the network's cannot be reproduced in the truth's tree:
        not a child of the inertial frame, a time unit other than s, or a moving origin."""
        from rfm_server.frames.motion import motion_from_dict

        ecef, eci = model.get("earth_fixed"), model.get("inertial")
        why = None
        try:
            fd = self._definition(ecef)
            if fd.get("parent") != eci:
                why = f"its parent is {fd.get('parent')!r}, not the inertial frame {eci!r}"
            elif self._definition(eci)["time_unit"] != "s":
                why = "the inertial frame's time unit is not s"
            else:
                motion = motion_from_dict(fd["motion"])
                st = motion.state(t0)
                if any(np.any(np.asarray(x) != 0.0) for x in (st.p, st.v, st.a)):
                    why = "its origin moves relative to the inertial frame's"
                else:
                    return motion
        except (errors.FrameError, KeyError, TypeError) as exc:
            why = f"its definition could not be read ({type(exc).__name__}: {plain(str(exc))})"
        print(f"[monitor] {name}: the Earth-fixed frame {ecef!r} is not reproduced in the truth ({why}); "
              "the truth turns the Earth uniformly", flush=True)
        return None

    def on_state(self, msg: dict[str, Any]) -> None:
        name = msg["vehicle"]
        tr = self.tracks.get(name)
        if tr is None:
            tr = self.tracks[name] = VehicleTrack(name)
            print(f"[monitor] discovered vehicle {name!r} (state frame {msg['frame']!r}, truth frame "
                  f"{msg['initial']['frame']!r}, {msg['setting']})", flush=True)
        tr.client_id = msg.get("client_id")
        tr.setting = msg["setting"]
        tr.state_frame = msg["frame"]
        ini = msg["initial"]
        tr.truth_frame = ini["frame"]
        tr.length_unit, tr.time_unit = ini["length_unit"], ini["time_unit"]
        if tr.last_seq >= 0 and msg["seq"] > tr.last_seq + 1:
            tr.missed += msg["seq"] - tr.last_seq - 1
        tr.last_seq = max(tr.last_seq, msg["seq"])
        tr.states += 1
        tr.last_wall = time.monotonic()
        tr.done = bool(msg.get("done"))
        tr.status = "done" if tr.done else "live"
        model = msg.get("model")
        if model is not None and tr.model_truth is None and tr.truth != "none":
            if model.get("kind") == "aircraft" and all(
                    k in model for k in ("lat_deg", "lon_deg", "altitude_m", "airspeed_m_s", "heading_deg", "dt")):
                t0 = float(msg["initial"]["t"])
                tr.truth, tr.model_truth = "aircraft", AircraftTruth(model, t0, self._earth_motion(name, model, t0))
            else:
                tr.truth = "none"
                print(f"[monitor] {name}: model {model.get('kind')!r} has no truth here; no error computed", flush=True)
        if tr.truth == "none":
            tr.step, tr.t = int(msg.get("step", 0)), float(msg["t"])
            return
        x = np.asarray(msg["position"] + msg["velocity"], dtype=np.float64)
        if msg["setting"] == "plain":
            N = roundoff.mantissa_bits(msg.get("dtype", "float32"))
            tr.lsb_pos_sum += roundoff.lsb_bound(x[:3], N)
            tr.lsb_vel_sum += roundoff.lsb_bound(x[3:], N)
            tr.lsb_samples += 1
        if self.held is None:
            lookup = self.client if self.frames is None else self.frames.for_state(msg)
            try:
                self._compute(msg, lookup)
            except errors.ServerUnavailableError as exc:
                self._unresolved(tr, msg, exc)
        else:
            self.held.submit(msg, self._compute)

    def _unresolved(self, tr: VehicleTrack, msg: dict[str, Any], exc: errors.FrameError) -> None:
        tr.unresolved += 1
        if tr.unresolved <= 3 or tr.unresolved % 100 == 0:
            print(f"[monitor] {tr.name}: cannot transform {msg['frame']!r} -> {tr.truth_frame!r} at "
                  f"t = {float(msg['t']):.9g}: {type(exc).__name__}: {plain(str(exc))}", flush=True)

    def _compute(self, msg: dict[str, Any], lookup: Any) -> None:
        """The error of state ``msg`` with transforms from ``lookup``; ``ServerUnavailableError``
        propagates (the state is held and tried again), other refusals count as unresolved."""
        name = msg["vehicle"]
        tr = self.tracks[name]
        ini = msg["initial"]
        x = np.asarray(msg["position"] + msg["velocity"], dtype=np.float64)
        try:
            res = lookup.lookup(ini["frame"], msg["frame"], msg["t"], x.size // 3)
        except errors.ServerUnavailableError:
            raise
        except errors.FrameError as exc:
            self._unresolved(tr, msg, exc)
            return
        got = res.transform.apply(x)
        if tr.model_truth is not None:
            r_true, v_true = tr.model_truth.at(int(msg.get("step", 0)))
        else:
            r_true, v_true = truth_state(ini, msg["t"], self.tree_time_unit)
        tr.pos_err = float(np.linalg.norm(got[:3] - r_true))
        tr.vel_err = float(np.linalg.norm(got[3:] - v_true))
        tr.pos_rel = tr.pos_err / max(float(np.linalg.norm(r_true)), 1e-300)
        tr.pos_err_max = max(tr.pos_err_max, tr.pos_err)
        tr.vel_err_max = max(tr.vel_err_max, tr.vel_err)
        tr.pos_err_sum += tr.pos_err
        tr.errors += 1
        tr.step, tr.t, tr.path = int(msg.get("step", 0)), float(msg["t"]), list(res.path)
        tr.bound_pos, tr.bound_vel = roundoff_bounds(msg, tr)
        trunc = msg.get("truncation")
        tr.truncation = None if trunc is None else float(trunc[0])
        latency = time.time() - float(msg["wall_time"]) if "wall_time" in msg else None
        if latency is not None:
            tr.latency_sum_s += latency
            tr.latency_max_s = max(tr.latency_max_s, latency)
        self._put(name, self._error_msg(tr, msg["seq"], latency))

    def table(self) -> str:
        head = f"{'vehicle':<14} {'setting':<12} {'status':<6} {'states':>6} {'steps':>8} {'pos err':>10} {'rel':>9} {'bound':>9} {'vel err':>9}"
        rows = [head, "-" * len(head)]
        for tr in sorted(self.tracks.values(), key=lambda x: x.name):
            b = "-" if tr.bound_pos is None else f"{tr.bound_pos:.2e}"
            if tr.truth == "none":
                rows.append(f"{tr.name:<14} {tr.setting:<12} {tr.status:<6} {tr.states:>6} {tr.step:>8} "
                            f"{'no analytic truth':>30}")
                continue
            rows.append(f"{tr.name:<14} {tr.setting:<12} {tr.status:<6} {tr.states:>6} {tr.step:>8} "
                        f"{tr.pos_err:>7.2e} {tr.length_unit:<2} {tr.pos_rel:>9.2e} {b:>9} {tr.vel_err:>9.2e}")
        return "\n".join(rows)

    def summary(self) -> dict[str, Any]:
        return {"vehicles": {n: tr.summary() for n, tr in sorted(self.tracks.items())},
                "states_received": self.feed.received, "malformed": self.feed.malformed,
                "errors_published": self.errors_published,
                "server_lookups": None if self.frames is None else self.frames.fallbacks,
                "held_for_the_server": None if self.held is None else self.held.ever_held}

    def close(self) -> None:
        for p in self._pubs.values():
            p.undeclare()
        self._pubs.clear()


def build_parser() -> argparse.ArgumentParser:
    p = program_parser("rfm monitor", "Error monitor: vehicle states vs analytic truth.")
    add_connection_args(p, client_id="monitor-<pid>")
    add_vehicle_watch_args(p, summary="the final summary", drain_s=10.0)
    p.add_argument("--table-every", type=float, default=2.0, metavar="SECONDS",
                   help="seconds between live tables (0: none)")
    return p


def run(args: argparse.Namespace, stop: threading.Event) -> int:
    from clients.client import connect

    with connect(args.endpoint, prefix=args.prefix, client_id=client_id_of(args, f"monitor-{os.getpid()}"),
                 zenoh_config=args.zenoh_config, mode=args.mode,
                 wait_s=args.wait, stop=stop, announce=lambda text: print(f"[monitor] {text}", flush=True)) as client, \
            client.listener(direct=True) as mirror:
        feed = StateFeed(client.session, args.prefix)
        mon = Monitor(client, feed, args.stale_after, frames=StateFrames(mirror, client))
        mirror.on_change.append(lambda: len(mon.held or ()) and feed.wake())  # held states: retried at once
        print("[monitor] ready", flush=True)
        next_table = [time.monotonic() + (args.table_every or math.inf)]

        def tick() -> None:
            mon.check_stale()
            now = time.monotonic()
            if args.table_every and now >= next_table[0]:
                print(mon.table(), flush=True)
                next_table[0] = now + args.table_every

        def all_done() -> bool:
            return args.exit_when_done is not None and sum(t.done for t in mon.tracks.values()) >= args.exit_when_done

        try:
            feed.pump(mon.handle, stop, tick=tick, until=all_done, duration_s=args.duration)
            feed.close()
            feed.drain(mon.handle, args.drain_timeout)
            mon.finish(args.drain_timeout)
            summary = mon.summary()
            print("[monitor] final summary\n" + mon.table(), flush=True)
            if args.summary:
                os.makedirs(os.path.dirname(os.path.abspath(args.summary)), exist_ok=True)
                tmp = args.summary + ".tmp"
                with open(tmp, "w") as fh:
                    json.dump(summary, fh, indent=2, default=float)
                os.replace(tmp, args.summary)
                print(f"[monitor] summary written to {args.summary}", flush=True)
        finally:
            feed.close()
            mon.close()
    return stopped_code(stop)


def main(argv: list[str] | None = None) -> int:
    return run_program("monitor", run, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
