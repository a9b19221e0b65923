"""``rfm echo TARGET SOURCE``: one transform, continuously (like tf2's ``tf2_echo``).

    rfm echo earth vehicle-1                 # once a second until Ctrl-C
    rfm echo sun vehicle-1 --rate 10 --count 5 --json

Each line (or block) is ``T_source2target`` (:meth:`clients.lookup.FrameLookup.lookup`): the
source origin's position in the target frame (target length unit), the orientation
``R_source2target`` as a quaternion ``[w, x, y, z]`` (``w >= 0``) and as roll, pitch, yaw in
degrees (Z-Y-X: ``R = Rz(yaw) Ry(pitch) Rx(roll)``, as tf2's ``getRPY``), the source origin's
velocity in the target frame and the source's angular velocity relative to the target in the
target's axes (rad per target time unit), with ``--order 3`` the acceleration too; the path from
source to target and its stale frames.

Time: ``--time T`` (tree time unit, or a calendar time: ``2026-12-15T12:00:00Z`` is UTC, a
prefix ``utc:``, ``tai:``, ``tt:`` or ``tdb:`` names the scale, and it becomes TDB seconds past
J2000 in the tree's time unit, :mod:`rfm_server.frames.timescales`), else the *current* tree time, chosen again for each line:
the newest sample time that every sampled frame on the path holds (the smallest of their newest
sample times), or, with no sampled frame on the path, the newest sample time of any sampled
frame of the tree, or 0 when the tree holds none.

Lookups are answered by the local mirror (:class:`~clients.mirror.TreeListener`), in-process;
``--via server`` asks the server for each one instead (a round trip per line). Exit codes are
those of :mod:`clients.programs._run`: 0 after ``--count`` lines, 2 a bad argument, an unsafe or
unknown frame name or a first lookup refused (one line), 3 no server answered within ``--wait``,
130 interrupted (without ``--count`` echo ends so). A lookup refused after the first success
(e.g. a frame removed) is one line on stderr, said once until the answer changes, and echo goes on.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from typing import Any

import numpy as np

from clients.programs._run import (CalendarTime, add_connection_args, check_frame, connect_program, number_arg,
                                   plain, program_parser, run_program, safe_name, stopped_code, time_arg)
from rfm_server.frames import errors
from rfm_server.frames.rotations import matrix_to_quat, vee
from rfm_server.frames.units import time_unit_s

#: default lines per second
RATE_HZ = 1.0


def build_parser() -> argparse.ArgumentParser:
    p = program_parser(
        "rfm echo", "Print the transform that maps coordinates given in SOURCE into TARGET, "
        "continuously: position, orientation (quaternion and roll/pitch/yaw in degrees), velocity, angular "
        "velocity, and the path.")
    p.add_argument("target", metavar="TARGET", help="the frame the states are expressed in")
    p.add_argument("source", metavar="SOURCE", help="the frame whose origin and axes are shown in TARGET")
    add_connection_args(p, wait_s=10.0, client_id="echo-<pid>")
    p.add_argument("--rate", type=number_arg("a positive number of Hz", lambda x: x > 0), default=RATE_HZ, metavar="HZ",
                   help=f"lines per second (default: {RATE_HZ:g})")
    p.add_argument("--count", type=number_arg("a whole number >= 1", lambda n: n >= 1, int), default=None, metavar="N",
                   help="stop after N lines, exit 0 (default: until Ctrl-C, exit 130)")
    p.add_argument("--time", type=time_arg, default=None, metavar="T",
                   help="tree time of every line, in the tree's time unit, or a calendar time: 2026-12-15T12:00:00Z "
                        "(UTC, leap seconds included), tdb:2026-12-15T12:00:00, tt:..., tai:... (TDB seconds past "
                        "J2000 in the tree's time unit) (default: the current tree time, chosen "
                        "again for each line: the newest sample time every sampled frame on the path holds; with "
                        "none on the path the newest sample of the tree; 0 when the tree holds none)")
    p.add_argument("--order", type=int, choices=(1, 2, 3), default=2,
                   help="kinematic order: 1 position and orientation, 2 + velocity and angular velocity, "
                        "3 + acceleration (default: 2)")
    p.add_argument("--json", action="store_true",
                   help="one JSON object per line, with the matrix and offset of the transform (default: text)")
    p.add_argument("--via", choices=("mirror", "server"), default="mirror",
                   help="who computes each transform: the local mirror of the tree, in-process, or the server, a "
                        "round trip each; the current time is the mirror's either way (default: mirror)")
    return p


# ------------------------------------------------------------------ the numbers
def rpy_deg(R: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw in degrees of a rotation matrix, Z-Y-X: ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    pitch = math.asin(max(-1.0, min(1.0, -float(R[2, 0]))))
    if abs(float(R[2, 0])) < 1.0 - 1e-12:
        roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
        yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    else:  # gimbal lock: yaw and roll share one axis, all of it given to yaw
        roll = 0.0
        yaw = math.atan2(-float(R[0, 1]), float(R[1, 1]))
    return np.degrees([roll, pitch, yaw]) + 0.0  # + 0.0: no "-0"


def describe(T: Any) -> dict[str, Any]:
    """Position, orientation, velocity, angular velocity (and acceleration) of ``T_source2target``.

    ``T.matrix`` is ``[[sx R, 0], [sx Rdot, sv R]]`` (:mod:`rfm_server.frames.transforms`), so
    ``Rdot R^T = M10 M00^T / sx^2`` and the angular velocity is its axial vector.
    """
    M, c = T.matrix, T.offset
    R = T.rotation
    out: dict[str, Any] = {"position": c[0:3].tolist(), "quaternion_wxyz": matrix_to_quat(R).tolist(),
                           "rpy_deg": rpy_deg(R).tolist()}
    if T.order >= 2:
        s2 = T.scale ** 2
        W = M[3:6, 0:3] @ M[0:3, 0:3].T / s2
        out["velocity"] = c[3:6].tolist()
        out["angular_velocity"] = vee(W).tolist()
    if T.order >= 3:
        out["acceleration"] = c[6:9].tolist()
    return out


def _tree_time(tree: Any, name: str, t_parent: float) -> float:
    """A time of ``name``'s motion (its parent's time unit) in tree time, rounded down so that
    the tree maps it back to at most ``t_parent`` (no extrapolation past the newest sample)."""
    f = tree.frame(name)
    tfac = time_unit_s(tree.time_unit) / time_unit_s(tree.frame(f.parent).time_unit)  # as the tree's links
    t = t_parent / tfac
    while t * tfac > t_parent:
        t = math.nextafter(t, -math.inf)
    return t


def current_time(listener: Any, target: str, source: str) -> tuple[float, str]:
    """The current tree time for the pair (module docstring) and what it is, for the text."""
    out: list[Any] = []

    def newest(tree: Any, names: list[str]) -> dict[str, float]:
        got = {}
        for n in names:
            f = tree.frame(n)
            if f.motion is not None and f.motion.kind == "sampled" and len(f.motion):
                got[n] = _tree_time(tree, n, f.motion.window[1])
        return got

    def take(tree: Any) -> bool:
        on_path = newest(tree, tree.path(target, source))
        if on_path:
            name = min(on_path, key=on_path.__getitem__)
            out.append((on_path[name], f"the newest sample of {name!r} on the path"))
            return True
        anywhere = newest(tree, tree.frames())
        if anywhere:
            name = max(anywhere, key=anywhere.__getitem__)
            out.append((anywhere[name], f"no sampled frame on the path; the newest sample of the tree, of {name!r}"))
        else:
            out.append((0.0, "no sampled frame in the tree: 0"))
        return True

    listener.wait_for(take, 0.0)
    return out[0]


def _vec(x: list[float]) -> str:
    return "[" + ", ".join(f"{v:.9g}" for v in x) + "]"


def render_text(rec: dict[str, Any]) -> str:
    lu, tu = rec["length_unit"], rec["time_unit"]
    lines = [f"At tree time {rec['t']!r} {rec['tree_time_unit']} ({rec['time_from']}): {rec['source']} in "
             f"{rec['target']}",
             f"- Translation: {_vec(rec['position'])} {lu}",
             f"- Rotation: in Quaternion [w, x, y, z] {_vec(rec['quaternion_wxyz'])}",
             f"            in RPY (degree) {_vec(rec['rpy_deg'])}"]
    if "velocity" in rec:
        lines.append(f"- Velocity: {_vec(rec['velocity'])} {lu}/{tu}")
        lines.append(f"- Angular velocity: {_vec(rec['angular_velocity'])} rad/{tu}")
    if "acceleration" in rec:
        lines.append(f"- Acceleration: {_vec(rec['acceleration'])} {lu}/{tu}^2")
    lines.append(f"- Path: {' -> '.join(rec['path'])}" + (f"  (stale: {', '.join(rec['stale'])})" if rec["stale"] else ""))
    return "\n".join(lines)


# ------------------------------------------------------------------ the program
def run(args: argparse.Namespace, stop: threading.Event) -> int:
    for name, what in ((args.target, "TARGET"), (args.source, "SOURCE")):
        safe_name(name, what)
    client = connect_program(args, "echo", stop)
    with client:
        listener = client.listener()
        for name, what in ((args.target, "TARGET"), (args.source, "SOURCE")):
            check_frame(listener, name, what)
        frames = listener if args.via == "mirror" else client
        unit = listener.definition(args.target)
        tree_unit: list[str] = []
        listener.wait_for(lambda tree: tree_unit.append(tree.time_unit) or True, 0.0)
        given = args.time
        if isinstance(given, CalendarTime):  # TDB seconds past J2000, in the tree's time unit
            given = float(given) / time_unit_s(tree_unit[0])
        period_s = 1.0 / args.rate
        next_s = time.monotonic()
        done, last_error = 0, None
        while args.count is None or done < args.count:
            if stop.wait(max(next_s - time.monotonic(), 0.0)):
                return stopped_code(stop)
            next_s = max(next_s + period_s, time.monotonic())  # behind (a slow lookup): no burst to catch up
            try:
                if given is not None:
                    t, why = given, "given"
                else:
                    t, why = current_time(listener, args.target, args.source)
                r = frames.lookup(args.target, args.source, t, args.order)
            except errors.FrameError as exc:
                if done == 0 or isinstance(exc, errors.AccessDeniedError):
                    raise
                text = f"rfm echo: {type(exc).__name__}: {plain(str(exc))}"
                if text != last_error:
                    print(text, file=sys.stderr, flush=True)
                last_error = text
                continue
            last_error = None
            rec = {"t": t, "time_from": why, "tree_time_unit": tree_unit[0],
                   "target": args.target, "source": args.source, "order": args.order,
                   "length_unit": unit["length_unit"], "time_unit": unit["time_unit"], **describe(r.transform),
                   "path": r.path, "stale": r.stale, "matrix": r.transform.matrix.tolist(),
                   "offset": r.transform.offset.tolist()}
            print(json.dumps(rec) if args.json else render_text(rec), flush=True)
            done += 1
        return 0


def main(argv: list[str] | None = None) -> int:
    return run_program("echo", run, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
