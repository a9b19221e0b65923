"""``rfm display``: the rerun display of the RFM network.

Subscribes to every vehicle's state and error (``<prefix>/state/*``, ``<prefix>/error/*/*``: each
on the key of its publisher, ``state/<client id>``, ``error/<monitor client id>/<vehicle>``),
knowing no vehicle or frame name in advance, transforms them into its display frame(s) with
the local mirror of the RFM tree (a server round trip only for what the mirror lacks), and
logs to rerun on the ``sim_time`` timeline (duration, seconds of tree time):

- ``<view>/vehicles/<v>/position``    Points3D, one row per state received
- ``<view>/vehicles/<v>/trajectory``  LineStrips3D, one segment per state (from the previous
                                      position): the stream grows linearly with the states; the
                                      3D views show every segment up to the time cursor
- ``<view>/frames/<frame>``           Transform3D + TransformAxes3D of the vehicle's frames
                                      (state frame every state; the others every few states)
- ``<view>/bodies/<body>``            Points3D of the server's bodies (frames with metadata "body")
- ``errors/position/<v>``, ``errors/position_rel/<v>``, ``errors/velocity/<v>``,
  ``errors/roundoff_bound/<v>``       Scalars (from the monitor)
- ``status/<v>``                      TextLog: discovered / stale / live / done

A view is ``NAME=FRAME[:UNIT[:RANGE]]`` (``--view``, repeatable): positions in FRAME, in UNIT
(default the frame's own), vehicles farther than RANGE from its origin are left out, and so is a
vehicle, from then on, whose state a frame on the way has no motion for (a time outside an
ephemeris frame's span: one line says so; ``outside`` in the summary counts them). Default:
``helio=sun:AU``. Frame names in ``/`` become ``.`` in entity paths.

Sinks: ``--save out.rrd`` (file), ``--viewer URL`` (a running viewer, ``rr.connect_grpc``),
``--serve`` (starts the ``rerun`` binary bound to 127.0.0.1 with its web viewer, prints the
URL, and also saves when ``--save`` is given). With none of these it refuses to start: data
is never silently dropped (no ``rr.spawn`` without a display). ``--serve`` refuses ports that
are taken (naming them) and checks that the viewer started (its output goes to
``--viewer-log``); ``--viewer`` refuses a URL where nothing listens.

A ``--view`` frame the server does not hold is waited for at most ``--view-wait`` seconds
(never past ``--duration``), announced in one line; then the display exits 2.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clients.feed import HeldStates, Presence, StateFeed, StateFrames
from clients.processes import Child, child_env, port_taken
from clients.programs._run import (EXIT_USAGE, add_connection_args, add_vehicle_watch_args, client_id_of,
                                   DeprecatedAlias, plain, program_parser, run_program, stopped_code)
from rfm_server.frames import errors
from rfm_server.frames.units import length_unit_m

__all__ = ["main", "build_parser", "Display", "View", "parse_view", "entity_name", "blueprint"]

_COLORS = [(230, 90, 60), (60, 160, 230), (120, 200, 80), (220, 180, 40), (190, 90, 210), (80, 210, 200)]
_STALE = (128, 128, 128)


def entity_name(frame: str) -> str:
    return frame.replace("/", ".")


@dataclass
class View:
    name: str
    frame: str
    unit: str | None = None
    range: float | None = None
    scale: float = 1.0  # frame length unit -> view unit
    axis_length: float = 1.0


def parse_view(text: str) -> View:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"view {text!r}: expected NAME=FRAME[:UNIT[:RANGE]]")
    name, rest = text.split("=", 1)
    parts = rest.split(":")
    unit = parts[1] if len(parts) > 1 and parts[1] else None
    rng = float(parts[2]) if len(parts) > 2 and parts[2] else None
    return View(name, parts[0], unit, rng)


def blueprint(views: list[View], vehicles: list[str] | None = None) -> Any:
    import rerun.blueprint as rrb

    # the trajectories are logged one segment per state: show every segment up to the cursor
    history = rrb.VisibleTimeRange("sim_time", start=rrb.TimeRangeBoundary.infinite(),
                                   end=rrb.TimeRangeBoundary.cursor_relative())
    spatial = [rrb.Spatial3DView(origin=f"/{v.name}", name=f"{v.name}: frame {v.frame} ({v.unit})",
                                 time_ranges=[history]) for v in views]
    plots = rrb.Vertical(
        # one subtree per quantity, one entity per vehicle below it: rerun's blueprint filters
        # support only a trailing "/**" wildcard, so a quantity cannot be picked out by pattern
        rrb.TimeSeriesView(origin="/errors/position_rel", name="relative position error"),
        rrb.TimeSeriesView(origin="/errors/position", name="position error (vehicle units)"),
        rrb.TimeSeriesView(origin="/errors/roundoff_bound", name="round-off bound"),
        rrb.TextLogView(origin="/status", name="vehicle status"),
    )
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*spatial), plots, column_shares=[3, 2]),
                         rrb.TimePanel(state="expanded"), collapse_panels=False)


@dataclass
class Track:
    name: str
    color: tuple[int, int, int]
    frames: list[str] = field(default_factory=list)
    last_point: dict[str, list[float]] = field(default_factory=dict)  # per view: the previous position
    last_seq: int = -1
    missed: int = 0
    states: int = 0
    logged: dict[str, int] = field(default_factory=dict)
    outside: dict[str, int] = field(default_factory=dict)  # per view: states left out (no motion at their time)
    status: str = "live"
    client_id: str | None = None
    last_wall: float = 0.0
    done: bool = False


class Display:
    """Logs vehicle states to rerun (worker side; the feed fills its queue).

    ``mirror`` is the local mirror of the tree (:class:`~clients.mirror.TreeListener`) and
    ``client`` the server client it follows: transforms come from the mirror, with a server
    round trip only for what it lacks (:class:`~clients.feed.StateFrames`).
    """

    #: longest wait for a view's frame to appear in the tree (e.g. ``--centre`` on a vehicle still starting)
    VIEW_FRAME_WAIT_S = 30.0

    def __init__(self, client: Any, mirror: Any, rr: Any, views: list[View], frames_every: int = 5,
                 stale_after_s: float = 2.0, feed: StateFeed | None = None, view_wait_s: float | None = None,
                 say: Any = None, stop: threading.Event | None = None):
        self.client = client
        self.mirror = mirror
        self.frames = StateFrames(mirror, client)
        self.feed = feed
        self.held = None if feed is None else HeldStates(self.frames, lambda: feed.server_up,
                                                         server_since=lambda: feed.server_since)
        self.presence = None if feed is None else Presence(feed, stale_after_s)
        self._server_lost_at: float | None = None
        self.rr = rr
        self.views = views
        self.frames_every = frames_every
        self.stale_after_s = stale_after_s
        self.tracks: dict[str, Track] = {}
        self.unresolved = 0
        self.logged_states = 0
        defs = [mirror.definition(n) for n in mirror.frames()]
        self.bodies = [d["name"] for d in defs if (d.get("metadata") or {}).get("body") and d.get("parent")]
        wait_s = self.VIEW_FRAME_WAIT_S if view_wait_s is None else view_wait_s
        for v in views:
            if v.frame not in mirror:
                if say is not None:
                    say(f"[display] frame {v.frame!r} of view {v.name!r} is not on the server yet: "
                        f"waiting up to {wait_s:g} s for it")
                deadline = time.monotonic() + wait_s
                found = False
                while not found and (stop is None or not stop.is_set()):
                    left = deadline - time.monotonic()
                    found = mirror.wait_for(lambda tree: v.frame in tree, max(min(left, 0.2), 0.0))
                    if left <= 0.2:
                        break
                if stop is not None and stop.is_set():
                    from clients.client import Interrupted

                    raise Interrupted(f"interrupted while waiting for frame {v.frame!r}")
                if not found:
                    raise errors.UnknownFrameError(
                        f"display frame {v.frame!r} (view {v.name!r}) is not on the server (waited {wait_s:g} s); "
                        f"frames there: {', '.join(mirror.frames()[:12])}{' ...' if len(mirror.frames()) > 12 else ''}",
                        "view")
            own = mirror.definition(v.frame)["length_unit"]
            v.unit = v.unit or own
            v.scale = length_unit_m(own) / length_unit_m(v.unit)
            v.axis_length = (v.range or 1.0) * 0.05 if v.range else 1.0
            rr.log(f"{v.name}", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def handle(self, kind: str, msg: dict[str, Any]) -> None:
        if kind == "state":
            self.on_state(msg)
        elif kind == "error":
            self.on_error(msg)
        elif kind == "gone":
            if self.presence is not None:
                self.presence.gone(msg["client_id"])
            else:
                for tr in self.tracks.values():
                    if tr.client_id == msg["client_id"] and not tr.done:
                        self._set_status(tr, "stale", "its client left")
        elif kind == "alive" and self.presence is not None:
            self.presence.alive(msg["client_id"])
        elif kind == "server_down":
            self._server_lost_at = time.monotonic()
            print("[display] server unavailable: states are kept and drawn from the local mirror", flush=True)
        elif kind == "server_up":
            if self._server_lost_at is not None:
                print(f"[display] server back after {time.monotonic() - self._server_lost_at:.1f} s "
                      f"(id {msg['server_id']}); {len(self.held) if self.held is not None else 0} states held for it",
                      flush=True)
            self._server_lost_at = None

    def _set_status(self, tr: Track, status: str, why: str = "") -> None:
        if tr.status == status:
            return
        tr.status = status
        level = "WARN" if status == "stale" else "INFO"
        self.rr.log(f"status/{tr.name}", self.rr.TextLog(f"{tr.name}: {status}{' (' + why + ')' if why else ''}", level=level))

    def check_stale(self) -> None:
        if self.held is not None:
            self.held.retry()
        now = time.monotonic()
        for tr in self.tracks.values():
            if tr.status != "live":
                continue
            if self.presence is not None:
                why = self.presence.verdict(tr.client_id, tr.last_wall)
            else:
                why = f"no state for {now - tr.last_wall:.1f} s" if now - tr.last_wall > self.stale_after_s else None
            if why is not None:
                self._set_status(tr, "stale", why)

    def finish(self, timeout_s: float) -> None:
        """Log the states still held (waiting for the mirror or the server), for at most
        ``timeout_s``; what is left counts as unresolved."""
        if self.held is None:
            return
        self.unresolved += self.held.drain(timeout_s)

    def on_state(self, msg: dict[str, Any]) -> None:
        rr = self.rr
        name = msg["vehicle"]
        tr = self.tracks.get(name)
        if tr is None:
            tr = self.tracks[name] = Track(name, _COLORS[len(self.tracks) % len(_COLORS)])
            rr.set_time("sim_time", duration=float(msg["t"]))
            rr.log(f"status/{name}", rr.TextLog(f"{name}: discovered ({msg['setting']}, frame {msg['frame']})"))
        tr.client_id = msg.get("client_id")
        tr.frames = list(msg.get("frames") or [msg["frame"]])
        tr.last_wall = time.monotonic()
        tr.done = bool(msg.get("done"))
        self._set_status(tr, "done" if tr.done else "live")
        tr.states += 1
        if tr.last_seq >= 0 and msg["seq"] > tr.last_seq + 1:
            tr.missed += msg["seq"] - tr.last_seq - 1
        tr.last_seq = max(tr.last_seq, int(msg["seq"]))
        if self.held is None:
            try:
                self._draw(msg, self.frames.for_state(msg))
            except errors.ServerUnavailableError as exc:
                self._unresolved(msg, exc)
        else:
            self.held.submit(msg, self._draw)

    def _unresolved(self, msg: dict[str, Any], exc: errors.FrameError) -> None:
        self.unresolved += 1
        if self.unresolved <= 3:
            print(f"[display] {msg['vehicle']}: no transform of {msg['frame']!r}: {plain(str(exc))}", flush=True)

    def _draw(self, msg: dict[str, Any], frames: Any) -> None:
        """Log state ``msg`` with transforms from ``frames``; ``ServerUnavailableError`` before
        anything is logged propagates (the state is held and drawn later)."""
        rr = self.rr
        name = msg["vehicle"]
        tr = self.tracks[name]
        t = float(msg["t"])
        x = np.asarray(msg["position"] + msg["velocity"], dtype=np.float64)
        answers = []
        for v in self.views:  # every lookup first: a state is drawn whole or held whole
            if v.name in tr.outside:
                tr.outside[v.name] += 1
                continue
            try:
                answers.append((v, frames.lookup(v.frame, msg["frame"], t, 2).transform))
            except errors.ServerUnavailableError:
                raise
            except errors.ExtrapolationError as exc:  # a frame on the way has no motion then (e.g. an ephemeris span)
                tr.outside[v.name] = 1
                print(f"[display] {name}: left out of view {v.name!r} from here on: {plain(str(exc))}", flush=True)
            except errors.FrameError as exc:
                self._unresolved(msg, exc)
        rr.set_time("sim_time", duration=t)
        rr.set_time("state_seq", sequence=int(msg["seq"]))
        for v, T in answers:
            p = T.apply(x)[:3] * v.scale
            if v.range is not None and float(np.linalg.norm(p)) > v.range:
                tr.last_point.pop(v.name, None)  # out of range: the line restarts when it is back
                continue
            base = f"{v.name}/vehicles/{name}"
            color = _STALE if tr.status == "stale" else tr.color
            # the views show every state up to the cursor (the trajectory's segments): a small
            # point per state, named on hover rather than labelled, keeps the path readable
            rr.log(f"{base}/position", rr.Points3D([p], colors=[color], radii=[v.axis_length * 0.04],
                                                   labels=[name], show_labels=False))
            prev = tr.last_point.get(v.name)
            point = p.tolist()
            if prev is not None:  # one new segment per state: the stream is linear in the states
                rr.log(f"{base}/trajectory", rr.LineStrips3D([[prev, point]], colors=[color]))
            tr.last_point[v.name] = point
            tr.logged[v.name] = tr.logged.get(v.name, 0) + 1
            self._log_frame(v, msg["frame"], T)
            if tr.states % self.frames_every == 1:
                for f in tr.frames:
                    if f == msg["frame"]:
                        continue
                    try:
                        self._log_frame(v, f, frames.lookup(v.frame, f, t).transform)
                    except errors.FrameError:
                        continue
                if v.name == self.views[0].name and tr.name == sorted(self.tracks)[0]:
                    self._log_bodies(frames, v, t)
        self.logged_states += 1

    def _log_frame(self, v: View, frame: str, T: Any) -> None:
        rr = self.rr
        R = np.asarray(T.matrix[0:3, 0:3]) * v.scale
        s = float(np.cbrt(abs(np.linalg.det(R)))) or 1.0
        rr.log(f"{v.name}/frames/{entity_name(frame)}",
               rr.Transform3D(translation=np.asarray(T.offset[0:3]) * v.scale, mat3x3=R / s),
               rr.TransformAxes3D(axis_length=v.axis_length))

    def _log_bodies(self, frames: Any, v: View, t: float) -> None:
        rr = self.rr
        for b in self.bodies:
            try:
                p = frames.transform(v.frame, b, t, np.zeros(3)) * v.scale
            except errors.FrameError:
                continue
            if v.range is not None and float(np.linalg.norm(p)) > v.range:
                continue
            rr.log(f"{v.name}/bodies/{entity_name(b)}", rr.Points3D([p], labels=[b], radii=[v.axis_length * 0.1],
                                                                     colors=[(200, 200, 200)]))

    def on_error(self, msg: dict[str, Any]) -> None:
        rr = self.rr
        name = msg["vehicle"]
        rr.set_time("sim_time", duration=float(msg["t"]))
        if msg["status"] == "stale":
            tr = self.tracks.get(name)
            if tr is not None:
                self._set_status(tr, "stale", "reported by the monitor")
            return
        rr.log(f"errors/position/{name}", rr.Scalars(msg["position_error"]))
        rr.log(f"errors/velocity/{name}", rr.Scalars(msg["velocity_error"]))
        if msg.get("position_error_rel") is not None:
            rr.log(f"errors/position_rel/{name}", rr.Scalars(msg["position_error_rel"]))
        if msg.get("roundoff_bound_position") is not None:
            rr.log(f"errors/roundoff_bound/{name}", rr.Scalars(msg["roundoff_bound_position"]))

    def summary(self) -> dict[str, Any]:
        return {"vehicles": {n: {"states": t.states, "missed": t.missed, "logged": t.logged, "outside": t.outside,
                                 "status": t.status, "frames": t.frames}
                             for n, t in sorted(self.tracks.items())},
                "logged_states": self.logged_states, "unresolved": self.unresolved,
                "server_lookups": self.frames.fallbacks,
                "held_for_the_server": None if self.held is None else self.held.ever_held}


def build_parser() -> argparse.ArgumentParser:
    p = program_parser("rfm display", "Rerun display of the RFM network.")
    add_connection_args(p, client_id="display-<pid>")
    p.add_argument("--view", action="append", type=parse_view, default=None, metavar="NAME=FRAME[:UNIT[:RANGE]]",
                   help="a view: its name, the frame it is drawn in, its length unit and range; repeatable "
                        "(default: helio=sun:AU)")
    p.add_argument("--view-wait", type=float, default=Display.VIEW_FRAME_WAIT_S, metavar="SECONDS",
                   help="seconds to wait for a view's frame to appear (never past --duration)")
    p.add_argument("--centre", default=None, metavar="VEHICLE",
                   help="add a view centred on this vehicle's navigation frame (<VEHICLE>/nav) (default: none)")
    p.add_argument("--save", default=None, metavar="OUT.rrd", help="write the recording to this file (default: none)")
    p.add_argument("--viewer", dest="connect", default=None, metavar="URL",
                   help="stream to a running rerun viewer at URL (e.g. rerun+http://127.0.0.1:9876/proxy); refused "
                        "if nothing listens (default: none)")
    p.add_argument("--connect", dest="connect", action=DeprecatedAlias, new="--viewer", metavar="URL",
                   help=argparse.SUPPRESS)
    p.add_argument("--serve", action="store_true", help="start a rerun web viewer on 127.0.0.1 and print its URL")
    p.add_argument("--grpc-port", type=int, default=9876, metavar="PORT", help="with --serve: the viewer's gRPC port")
    p.add_argument("--web-port", type=int, default=9090, metavar="PORT",
                   help="with --serve: the web viewer's HTTP port")
    p.add_argument("--viewer-log", default=None, metavar="FILE",
                   help="with --serve: the viewer's output (default: rfm-viewer-<pid>.log in the temporary folder)")
    add_vehicle_watch_args(p, summary="what was logged", drain_s=15.0)
    p.add_argument("--frames-every", type=int, default=5, metavar="N",
                   help="log every frame of a vehicle (its axes) once every N of its states")
    p.add_argument("--application-id", default="rfm", metavar="ID", help="the rerun application id of the recording")
    return p


#: longest wait for the rerun viewer to say it serves, seconds
VIEWER_START_S = 20.0


def check_viewer_url(url: str, timeout_s: float = 2.0) -> None:
    """``InvalidMessageError`` (field ``viewer``) unless a TCP connection to ``url``'s host and
    port succeeds: streaming to nothing would lose the data."""
    import socket
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(url.split("+", 1)[-1] if url.startswith("rerun+") else url)
        host, port = parts.hostname, parts.port
    except ValueError:
        host = port = None
    if not host or not port:
        raise errors.InvalidMessageError(
            f"--viewer {url!r}: expected a viewer URL like rerun+http://127.0.0.1:9876/proxy", "viewer")
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        raise errors.InvalidMessageError(
            f"--viewer {url!r}: no viewer listens at {host}:{port} ({exc.strerror or exc}); start one "
            f"(rerun --serve-web --bind 127.0.0.1 --port {port}) or use --save FILE", "viewer") from None


def _start_viewer(args: argparse.Namespace) -> Child:
    """The ``rerun`` web viewer bound to 127.0.0.1, in its own process group (the ``rerun``
    entry point is a wrapper that starts the real binary as a child: both end together),
    returned once it says it hosts the web viewer.

    Raises
    ------
    InvalidMessageError
        A port is taken (named, field ``grpc_port`` or ``web_port``), or the viewer ended or
        did not say it serves within :data:`VIEWER_START_S` (its last line and log named).
    """
    for opt, port in (("--grpc-port", args.grpc_port), ("--web-port", args.web_port)):
        if port_taken(port):
            raise errors.InvalidMessageError(
                f"{opt} {port}: port {port} on 127.0.0.1 is in use by another program; choose a free one "
                f"(e.g. {opt} {port + 1})", opt[2:].replace("-", "_"))
    cmd = [os.path.join(os.path.dirname(sys.executable), "rerun"), "--serve-web", "--bind", "127.0.0.1",
           "--port", str(args.grpc_port), "--web-viewer-port", str(args.web_port), "--hide-welcome-screen"]
    if not os.path.exists(cmd[0]):
        cmd[0] = "rerun"
    import tempfile

    log = args.viewer_log or os.path.join(tempfile.gettempdir(), f"rfm-viewer-{os.getpid()}.log")
    # CI=1: no analytics files in the home folder; no colours in the log
    viewer = Child("rerun-viewer", cmd, Path(log), env=child_env(NO_COLOR="1", RUST_LOG_STYLE="never"))
    try:
        viewer.wait_line("Hosting a web-viewer", VIEWER_START_S, "the viewer's 'Hosting a web-viewer' line")
    except TimeoutError:
        lines = [ln for ln in viewer.lines if ln.strip()]
        last = _ANSI.sub("", lines[-1]).strip() if lines else "no output"
        viewer.stop(signal.SIGTERM, 5.0)
        raise errors.InvalidMessageError(
            f"--serve: the rerun viewer did not start on ports {args.grpc_port} and {args.web_port} "
            f"({'it exited' if not viewer.alive else 'no answer'}: {last}); its log: {log}", "serve") from None
    return viewer


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def run(args: argparse.Namespace, stop: threading.Event) -> int:
    import rerun as rr

    from clients.client import connect

    if not (args.save or args.connect or args.serve):
        print("rfm display: choose --save FILE, --viewer URL or --serve (data is never silently dropped)",
              file=sys.stderr)
        return EXIT_USAGE
    if args.connect:
        check_viewer_url(args.connect)
    views = args.view or [parse_view("helio=sun:AU")]
    if args.centre:
        views.append(View(f"centre_{args.centre}", f"{args.centre}/nav"))
    say = lambda text: print(text, flush=True)  # noqa: E731
    viewer = None
    t_start = time.monotonic()
    rr.init(args.application_id)
    sinks = []
    if args.save:
        os.makedirs(os.path.dirname(os.path.abspath(args.save)), exist_ok=True)
        sinks.append(rr.FileSink(args.save))
    url = args.connect
    if args.serve:
        viewer = _start_viewer(args)
        url = f"rerun+http://127.0.0.1:{args.grpc_port}/proxy"
        print(f"[display] web viewer: http://127.0.0.1:{args.web_port}/?url={url.replace('+', '%2B')} "
              f"(viewer log {viewer.log_path})", flush=True)
    if url:
        sinks.append(rr.GrpcSink(url))
    rr.set_sinks(*sinks)
    rc = 0
    try:
        with connect(args.endpoint, prefix=args.prefix, client_id=client_id_of(args, f"display-{os.getpid()}"),
                     zenoh_config=args.zenoh_config, mode=args.mode,
                     wait_s=args.wait, stop=stop, announce=lambda text: say(f"[display] {text}")) as client, \
                client.listener(direct=True) as mirror:
            feed = StateFeed(client.session, args.prefix, errors_too=True)
            try:
                view_wait = args.view_wait
                if args.duration is not None:
                    view_wait = max(min(view_wait, args.duration - (time.monotonic() - t_start)), 0.0)
                disp = Display(client, mirror, rr, views, args.frames_every, args.stale_after, feed=feed,
                               view_wait_s=view_wait, say=say, stop=stop)
                mirror.on_change.append(lambda: len(disp.held or ()) and feed.wake())  # held states: retried at once
                rr.send_blueprint(blueprint(views))
                print(f"[display] ready: views {', '.join(f'{v.name}={v.frame} ({v.unit})' for v in views)}", flush=True)

                def all_done() -> bool:
                    return args.exit_when_done is not None and sum(t.done for t in disp.tracks.values()) >= args.exit_when_done

                left = None if args.duration is None else max(args.duration - (time.monotonic() - t_start), 0.0)
                feed.pump(disp.handle, stop, tick=disp.check_stale, until=all_done, duration_s=left)
                feed.close()
                feed.drain(disp.handle, args.drain_timeout)
                disp.finish(args.drain_timeout)
            finally:
                feed.close()
            rc = stopped_code(stop)
            summary = disp.summary()
            print(f"[display] logged {disp.logged_states} states of {len(disp.tracks)} vehicles", flush=True)
            if args.summary:
                with open(args.summary, "w") as fh:
                    json.dump(summary, fh, indent=2)
    finally:
        rec = rr.get_global_data_recording()
        if rec is not None:
            rec.flush(timeout_sec=30.0)
        rr.disconnect()
        if viewer is not None:
            if not stop.is_set() and args.serve:
                print("[display] viewer still serving; Ctrl-C to stop it", flush=True)
                try:
                    while not stop.wait(0.5):
                        if not viewer.alive:
                            print("[display] the viewer ended", flush=True)
                            break
                except KeyboardInterrupt:
                    pass
            viewer.stop(signal.SIGTERM, 10.0)
    if args.save:
        print(f"[display] recording saved to {args.save}", flush=True)
    return rc


def main(argv: list[str] | None = None) -> int:
    return run_program("display", run, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
