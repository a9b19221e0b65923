"""``rfm static NAME PARENT``: a static frame owned by the server (like tf2's
``static_transform_publisher``, without a process that must keep running).

    rfm static lidar base_link --position 0.2 0 0.5 --rpy 0 0 90 --length-unit m
    rfm static cam mast --quaternion 0.7071068 0 0 0.7071068

The frame is sent to the server as an operator request (op ``define_static`` on
``P/admin/<client id>``: with an access policy only a role with the ``admin`` action, in the
embedded default anyone). The server owns it (owner none, like its configuration's frames), keeps
it in its snapshot and journal, so it survives a restart of a server started with
``--snapshot``, and never marks it stale: nothing has to keep running once this command has
exited. Running the command again with other numbers replaces the frame; ``rfm remove NAME``
removes it.

Numbers: ``--position X Y Z`` in the parent's length unit (the frame's motion parameters are in
its parent's units, ``docs/design.md`` section 1); the orientation ``q_child2parent`` as
``--quaternion W X Y Z`` (scalar first) or ``--rpy ROLL PITCH YAW`` in degrees, Z-Y-X:
``R = Rz(yaw) Ry(pitch) Rx(roll)`` (tf2's convention, and ``rfm echo``'s). A quaternion whose
norm is within 1e-2 of 1 is normalised (said on stderr when off by more than 1e-6); one further
off is refused. ``--length-unit`` / ``--time-unit``: the units of coordinates in the new frame
(default: the parent's).

Exit codes are those of :mod:`clients.programs._run`: 0 defined, 2 refused or a bad argument
(one line naming what was wrong: an unsafe name, a bad number, an unknown parent with the
closest names, a name taken, no admin action), 3 no server answered within ``--wait``.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading

import numpy as np

from clients.programs._run import (EXIT_USAGE, add_connection_args, connect_program, one_line_errors, plain,
                                   program_parser, run_program)
from rfm_server.frames import errors
from rfm_server.frames.units import LENGTH_UNITS_M, TIME_UNITS_S

#: a quaternion whose norm is off 1 by at most this is normalised; further off is refused
QUAT_SLACK = 1e-2


def _number(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return x


def build_parser() -> argparse.ArgumentParser:
    p = program_parser(
        "rfm static",
        description="Define (or replace) a static frame NAME under PARENT, owned by the RFM server: kept in its "
                    "snapshot across restarts and never stale, so nothing has to keep running. An operator request "
                    "(the 'admin' action where the server has an access policy).")
    p.add_argument("name", metavar="NAME", help="the new frame's name (chunks of letters, digits and _ . + = ~ : - "
                   "separated by /)")
    p.add_argument("parent", metavar="PARENT", help="the frame it is defined in (an existing frame)")
    add_connection_args(p, wait_s=10.0, client_id="static-<pid>")
    p.add_argument("--position", nargs=3, type=_number, default=None, metavar=("X", "Y", "Z"),
                   help="the origin of NAME in PARENT, in PARENT's length unit (default: 0 0 0, PARENT's origin)")
    rot = p.add_mutually_exclusive_group()
    rot.add_argument("--quaternion", nargs=4, type=_number, default=None, metavar=("W", "X", "Y", "Z"),
                     help="orientation q_child2parent, scalar first (default: 1 0 0 0, PARENT's axes)")
    rot.add_argument("--rpy", nargs=3, type=_number, default=None, metavar=("ROLL", "PITCH", "YAW"),
                     help="orientation as roll, pitch, yaw in degrees, Z-Y-X: R = Rz(yaw) Ry(pitch) Rx(roll) "
                          "(default: 0 0 0)")
    p.add_argument("--length-unit", default=None, metavar="UNIT",
                   help=f"length unit of coordinates in NAME, one of {', '.join(LENGTH_UNITS_M)} (default: PARENT's)")
    p.add_argument("--time-unit", default=None, metavar="UNIT",
                   help=f"time unit of NAME, one of {', '.join(TIME_UNITS_S)} (default: PARENT's)")
    return one_line_errors(p)


def rpy_quaternion(roll_deg: float, pitch_deg: float, yaw_deg: float) -> list[float]:
    """``[w, x, y, z]`` of ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (angles in degrees), ``w >= 0``."""
    r, p, y = (math.radians(a) / 2.0 for a in (roll_deg, pitch_deg, yaw_deg))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    q = [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
         cr * cp * sy - sr * sp * cy]
    return [-c for c in q] if q[0] < 0 else q


def unit_quaternion(q: list[float]) -> tuple[list[float], float]:
    """``q`` normalised and its norm; ``InvalidDefinitionError`` (field ``--quaternion``) if the
    norm is off 1 by more than :data:`QUAT_SLACK`."""
    n = float(np.linalg.norm(q))
    if not abs(n - 1.0) <= QUAT_SLACK:
        raise errors.InvalidDefinitionError(
            f"--quaternion {' '.join(f'{c:g}' for c in q)} is not a unit quaternion (norm {n:.6g}); give W X Y Z "
            f"with norm 1 (within {QUAT_SLACK:g}), or the angles with --rpy", "--quaternion")
    return [c / n for c in q], n


def check_names(args: argparse.Namespace) -> None:
    """Refuse an unsafe NAME or PARENT before connecting (one line, exit 2)."""
    from rfm_server.frames.names import validate_frame_name

    for what, name in (("NAME", args.name), ("PARENT", args.parent)):
        try:
            validate_frame_name(name)
        except errors.InvalidNameError as exc:
            raise errors.InvalidNameError(f"{what} {name!r}: {plain(str(exc))}", what) from None


def run(args: argparse.Namespace, stop: threading.Event) -> int:
    check_names(args)
    for opt, unit, known in (("--length-unit", args.length_unit, LENGTH_UNITS_M),
                             ("--time-unit", args.time_unit, TIME_UNITS_S)):
        if unit is not None and unit not in known:
            raise errors.InvalidDefinitionError(f"{opt} {unit!r} is not a unit; use one of {', '.join(known)}", opt)
    if args.rpy is not None:
        q = rpy_quaternion(*args.rpy)
    elif args.quaternion is not None:
        q, n = unit_quaternion(list(args.quaternion))
        if abs(n - 1.0) > 1e-6:
            print(f"rfm static: --quaternion has norm {n:.9g}: normalised to {' '.join(f'{c:.9g}' for c in q)}",
                  file=sys.stderr)
    else:
        q = [1.0, 0.0, 0.0, 0.0]
    with connect_program(args, "static", stop) as client:
        try:
            frame = client.define_static(args.name, args.parent, args.position or (0.0, 0.0, 0.0), q,
                                         args.length_unit, args.time_unit)
        except errors.UnknownFrameError as exc:
            if exc.field == "frame.parent":
                print(f"rfm static: PARENT: {plain(str(exc))}", file=sys.stderr)
                return EXIT_USAGE
            raise
        st = client.status()
    m = frame["motion"]
    where = st.get("snapshot")
    kept = (f"kept in the server's snapshot {where}" if where else
            "NOT kept across a restart: this server has no --snapshot")
    print(f"static frame {frame['name']} in {frame['parent']}: position {' '.join(f'{c:g}' for c in m['position'])} "
          f"(in {frame['parent']}'s length unit), orientation [{' '.join(f'{c:.9g}' for c in m['orientation'])}], "
          f"units {frame.get('length_unit')} {frame.get('time_unit')}; owned by the server, never stale, {kept}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_program("static", run, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
