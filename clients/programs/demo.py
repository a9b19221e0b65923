"""``rfm demo``: the whole distributed simulation on one machine, as separate processes.

Starts, on the embedded local default (zenoh over 127.0.0.1, a free port unless ``--port``):

1. the RFM server (``python -m rfm_server``, a snapshot file, the demo's network
   ``deploy/frames/demo.toml``: the solar-system example with ``earth_fixed`` on the real
   ITRF93 orientation, the Earth orientation PCK's records over the demo's day, shipped cut so
   the base install needs no kernel; :func:`demo_network` finds it and its epoch, and one line
   says which Earth orientation the run has);
2. the error monitor and the rerun display (saving ``recordings/demo.rrd``);
3. the vehicles, each in its own local frames:

   ============  ======  ==============  ====================================================
   name          parent  frames          orbit
   ============  ======  ==============  ====================================================
   helio-plain   sun     plain float32   the paper's a = 40 DU, e = 0.2583 (nav rotated 20 deg)
   helio-if      sun     intermediate    the same orbit, M0 = 90 deg (nav rotated -35 deg)
   earth-sat     earth   intermediate    LEO 7000 km, i = 51.6 deg, equatorial nav frame (km, s)
   earth-plain   earth   plain float32   the same LEO, M0 = 180 deg
   ============  ======  ==============  ====================================================

   The Earth-relative vehicles (:data:`EARTH_VEHICLES`) start at the network's epoch
   (``--t0 2026-06-21T10:00:00Z``), the heliocentric ones at t = 0 (their own elements).

Opt-in (``--vehicles ...,aircraft`` or ``--with-aircraft``): ``aircraft``, ``rfm vehicle --preset
aircraft``: a trimmed aircraft over the rotating Earth at 45 N 7 E, integrated in its
NED frame under the server's ``earth_fixed`` (ITRF93) on kinematics from the tree; shown in an
extra Earth-fixed view (``ground=earth_fixed:km:6500``: the LEO vehicles, at 7000 km, are left
out of it; the heliocentric ones, at times outside the ITRF93 records, too), its monitor truth
the same model in-process on the same Earth rotation. Not in the default set.

Every process is a :class:`~clients.processes.Child` (own process group, output in
``results/demo/logs/<name>.log``, readiness a line waited for with a deadline). It prints the
monitor's live table while running, stops after ``--duration`` wall seconds (or Ctrl-C), ends
every process (SIGINT, then SIGTERM/SIGKILL past a deadline), checks exit codes, and leaves the
recording and ``results/demo/summary.json`` (the monitor's error summary plus the processes'
exit codes); :func:`final_table` formats that summary.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

from clients.processes import Child, child_env, free_port, log_event
from clients.programs._run import DeprecatedAlias, program_parser

__all__ = ["main", "build_parser", "final_table", "demo_network", "VEHICLES", "OPTIONAL_VEHICLES"]

VEHICLES: list[tuple[str, list[str]]] = [
    ("helio-plain", ["--preset", "helio", "--frames", "plain", "--nav-rotation", "20", "--nav-tilt", "10"]),
    ("helio-if", ["--preset", "helio", "--frames", "intermediate", "--M", "90", "--nav-rotation", "-35",
                  "--nav-tilt", "5"]),
    ("earth-sat", ["--preset", "earth", "--frames", "intermediate"]),
    ("earth-plain", ["--preset", "earth", "--frames", "plain", "--M", "180", "--raan", "120"]),
]
#: vehicles available with --vehicles but not started by default
OPTIONAL_VEHICLES: list[tuple[str, list[str]]] = [
    ("aircraft", ["--preset", "aircraft", "--lat", "45", "--lon", "7", "--heading", "60", "--dt", "0.1",
                  "--sim-duration", "240"]),
]
#: the display's view of the aircraft: Earth-fixed, km, only what is within 6500 km of the centre
AIRCRAFT_VIEW = "ground=earth_fixed:km:6500"
#: vehicles that start at the demo network's epoch (the others keep their own, t = 0)
EARTH_VEHICLES = ("earth-sat", "earth-plain", "aircraft")
#: the demo's network: the example one with the Earth-fixed frame on ITRF93 over the demo's hours
DEMO_NETWORK = "demo.toml"


def demo_network() -> tuple[str | None, str | None, str]:
    """(path of the demo's network file, its epoch as UTC text, a line saying which Earth
    orientation the demo runs on). Without the file (an install that lacks it): (None, None,
    the line saying the demo falls back to the example network's uniform rotation)."""
    import importlib.util
    import tomllib

    spec = importlib.util.find_spec("rfm_server")
    here = Path(spec.origin).resolve().parent if spec and spec.origin else Path(".")
    for cand in (here.parent / "deploy" / "frames" / DEMO_NETWORK, here / "data" / DEMO_NETWORK):
        if cand.is_file():
            doc = tomllib.loads(cand.read_text())
            ef = next((f for f in doc.get("frames", []) if f.get("name") == "earth_fixed"), {})
            epoch = (ef.get("metadata") or {}).get("demo_epoch_utc")
            span = (ef.get("motion") or {}).get("span", "?")
            if epoch:
                return str(cand), str(epoch), (f"Earth orientation ITRF93 (Earth orientation PCK records over {span}, "
                                               f"from {cand.name}); Earth-relative vehicles start at {epoch}")
    return None, None, (f"{DEMO_NETWORK} not found: Earth-fixed frame is the example network's uniform rotation, "
                        "every vehicle starts at t = 0")


def build_parser() -> argparse.ArgumentParser:
    p = program_parser("rfm demo", "Server, vehicles, error monitor and rerun display.")
    p.add_argument("--duration", type=float, default=25.0, metavar="SECONDS", help="wall seconds of simulation")
    p.add_argument("--port", type=int, default=None, metavar="PORT",
                   help="server port on 127.0.0.1 (default: a free one)")
    p.add_argument("--recording", default="recordings/demo.rrd", metavar="OUT.rrd",
                   help="rerun recording written by the display")
    p.add_argument("--results", default="results/demo", metavar="DIR", help="folder of the summary and the process logs")
    p.add_argument("--serve", action="store_true", help="also serve the rerun web viewer on 127.0.0.1 (URL printed)")
    p.add_argument("--grpc-port", type=int, default=9876, metavar="PORT", help="with --serve: the viewer's gRPC port")
    p.add_argument("--web-port", type=int, default=9090, metavar="PORT",
                   help="with --serve: the web viewer's HTTP port")
    p.add_argument("--viewer", dest="connect", default=None, metavar="URL",
                   help="also stream to a running rerun viewer at URL (default: none)")
    p.add_argument("--connect", dest="connect", action=DeprecatedAlias, new="--viewer", metavar="URL",
                   help=argparse.SUPPRESS)
    p.add_argument("--rate", type=float, default=20.0, metavar="HZ",
                   help="state publications per wall second, of each vehicle")
    p.add_argument("--vehicles", default=",".join(n for n, _ in VEHICLES), metavar="NAMES",
                   help="comma-separated subset of: " + ", ".join(n for n, _ in VEHICLES + OPTIONAL_VEHICLES)
                   + " (default: %(default)s, all but " + ", ".join(n for n, _ in OPTIONAL_VEHICLES) + ")")
    p.add_argument("--with-aircraft", action="store_true", help="add the aircraft to the chosen vehicles")
    p.add_argument("--quiet", action="store_true", help="no live table")
    return p


def chosen_vehicles(text: str, with_aircraft: bool = False) -> list[tuple[str, list[str]]]:
    """The vehicles named in ``--vehicles`` (comma-separated), in the table's order.

    Raises
    ------
    ValueError
        A name not in the table (all unknown ones named, with the known ones), or none given.
    """
    known = [n for n, _ in VEHICLES + OPTIONAL_VEHICLES]
    wanted = [w.strip() for w in text.split(",") if w.strip()] + (["aircraft"] if with_aircraft else [])
    unknown = [w for w in wanted if w not in known]
    if unknown:
        raise ValueError(f"unknown vehicle{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} in "
                         f"--vehicles; known: {', '.join(known)}")
    if not wanted:
        raise ValueError(f"--vehicles names no vehicle; known: {', '.join(known)}")
    return [v for v in VEHICLES + OPTIONAL_VEHICLES if v[0] in wanted]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        chosen = chosen_vehicles(args.vehicles, args.with_aircraft)
    except ValueError as exc:
        parser.error(str(exc))  # one line and exit 2
    if args.serve:
        from clients.processes import port_taken

        for opt, port in (("--grpc-port", args.grpc_port), ("--web-port", args.web_port)):
            if port_taken(port):
                parser.error(f"{opt} {port}: port {port} on 127.0.0.1 is in use by another program; "
                             f"choose a free one (e.g. {opt} {port + 1})")
    results = Path(args.results)
    logs = results / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    Path(args.recording).parent.mkdir(parents=True, exist_ok=True)
    port = args.port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = child_env()
    py = sys.executable
    n_veh = len(chosen)
    summary_path = results / "summary.json"
    snapshot = results / "server-snapshot.msgpack"
    if snapshot.exists():
        snapshot.unlink()
    procs: dict[str, Child] = {}
    network, epoch, earth_line = demo_network()

    def start(name: str, cmd: list[str]) -> Child:
        log = logs / f"{name}.log"
        log.unlink(missing_ok=True)
        procs[name] = Child(name, cmd, log, env=env)
        return procs[name]

    codes: dict[str, int] = {}
    interrupted = False

    def on_sigint(signum: int, _frame: object) -> None:
        nonlocal interrupted
        interrupted = True

    signal.signal(signal.SIGINT, on_sigint)
    signal.signal(signal.SIGTERM, on_sigint)
    t_begin = time.monotonic()
    ok = True
    early = False
    try:
        print(f"[demo] server on {endpoint} (logs in {logs})", flush=True)
        print(f"[demo] {earth_line}", flush=True)
        start("server", [py, "-m", "rfm_server", "--listen", endpoint, "--snapshot", str(snapshot)]
              + (["--network", network] if network else []))
        _wait_line(procs["server"], lambda line: log_event(line) == "ready", 30, "the server did not start",
                   lambda: interrupted)
        common = ["--endpoint", endpoint]
        start("monitor", [py, "-m", "clients.programs.cli", "monitor", *common, "--exit-when-done", str(n_veh),
                          "--summary", str(summary_path), "--table-every", "2"])
        disp = [py, "-m", "clients.programs.cli", "display", *common, "--exit-when-done", str(n_veh), "--save", args.recording,
                "--view", "helio=sun:AU", "--view", "earth=earth:km:50000",
                "--summary", str(results / "display.json")]
        if any(n == "aircraft" for n, _ in chosen):
            disp += ["--view", AIRCRAFT_VIEW]
        if args.serve:
            disp += ["--serve", "--grpc-port", str(args.grpc_port), "--web-port", str(args.web_port),
                     "--viewer-log", str(logs / "rerun-viewer.log")]
        if args.connect:
            disp += ["--viewer", args.connect]
        start("display", disp)
        for name in ("monitor", "display"):
            _wait_line(procs[name], f"[{name}] ready", 60, f"the {name} did not start", lambda: interrupted)
        if args.serve:
            for line in procs["display"].text().splitlines():
                if "web viewer" in line:
                    print(line, flush=True)
        wall = max(args.duration - 3.0, 2.0)
        for name, extra in chosen:
            t0 = ["--t0", epoch] if epoch and name in EARTH_VEHICLES else []
            start(name, [py, "-m", "clients.programs.cli", "vehicle", "--name", name, *common, *extra, *t0,
                         "--wall-duration", f"{wall:g}", "--rate", str(args.rate)])
        print(f"[demo] {n_veh} vehicles started: {', '.join(n for n, _ in chosen)}; running {args.duration:g} s "
              f"(Ctrl-C stops early)", flush=True)
        deadline = time.monotonic() + args.duration + 60.0
        next_print = time.monotonic() + 3.0
        for name, _ in chosen:  # the live table every 3 s while the vehicles run
            while not interrupted and procs[name].alive and time.monotonic() < deadline:
                try:
                    procs[name].wait(max(min(next_print, deadline, time.monotonic() + 0.5) - time.monotonic(), 0.0))
                except TimeoutError:
                    pass
                if not args.quiet and time.monotonic() >= next_print:
                    table = _last_table(procs["monitor"].text())
                    el = time.monotonic() - t_begin
                    print(f"[demo] t = {el:4.1f} s\n{table}" if table else f"[demo] t = {el:4.1f} s", flush=True)
                    next_print = time.monotonic() + 3.0
        if interrupted:
            print("[demo] interrupted: stopping the vehicles", flush=True)
        early = interrupted  # a Ctrl-C from here on only ends the viewer's serving
        for name, _ in chosen:
            codes[name] = procs[name].stop(signal.SIGINT, 20)
        for name in ("monitor", "display"):
            p = procs[name]
            if name == "display" and args.serve and not interrupted:
                try:
                    p.wait_line("viewer still serving", 60)
                    print("[demo] run finished; the web viewer is still serving (URL above): Ctrl-C to end",
                          flush=True)
                    while not interrupted and p.alive:
                        try:
                            p.wait(0.5)  # wakes for Ctrl-C, handled by on_sigint
                        except TimeoutError:
                            pass
                except TimeoutError:
                    pass
            until = time.monotonic() + 40.0  # they exit once every vehicle is done; a Ctrl-C is passed on at once
            seen = interrupted
            while p.alive and time.monotonic() < until and interrupted == seen:
                try:
                    p.wait(0.5)
                except TimeoutError:
                    pass
            codes[name] = p.stop(signal.SIGINT, 30)
    except _Interrupted:
        early = True
        print("[demo] interrupted while starting: stopping everything", flush=True)
    except RuntimeError as exc:
        print(f"[demo] {exc}", file=sys.stderr, flush=True)
        ok = False
    finally:
        for name, p in reversed(list(procs.items())):
            if name not in codes:
                codes[name] = p.stop(signal.SIGINT, 20)
    bad = {n: c for n, c in codes.items() if c != 0}
    out: dict[str, Any] = {}
    if summary_path.exists():
        out = json.loads(summary_path.read_text())
    out["exit_codes"] = codes
    out["endpoint"] = endpoint
    out["recording"] = args.recording
    out["wall_s"] = time.monotonic() - t_begin
    summary_path.write_text(json.dumps(out, indent=2))
    print(final_table(out), flush=True)
    print(f"[demo] recording: {args.recording}   summary: {summary_path}   logs: {logs}", flush=True)
    if early:
        print("[demo] interrupted before the end of the run (exit 130)", file=sys.stderr, flush=True)
        return 130
    if bad:
        print(f"[demo] processes that did not exit 0: {bad} (see their logs)", file=sys.stderr, flush=True)
    return 0 if ok and not bad else 1


def _last_table(text: str) -> str:
    lines = text.splitlines()
    for i in range(len(lines) - 1, -1, -1):
        if lines[i].startswith("vehicle "):
            block = [lines[i]]
            for ln in lines[i + 1:]:
                if ln.startswith("[") or not ln.strip():
                    break
                block.append(ln)
            return "\n".join(block)
    return ""


class _Interrupted(Exception):
    pass


def _wait_line(p: Child, match: Any, timeout_s: float, what: str, interrupted: Any = lambda: False) -> None:
    """Wait for ``p`` to print ``match``, up to ``timeout_s``; ``RuntimeError`` naming ``what``
    (with its output) if it ends or the deadline passes; ``_Interrupted`` within 0.2 s of a
    Ctrl-C (``interrupted()`` true)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if interrupted():
            raise _Interrupted()
        left = deadline - time.monotonic()
        try:
            p.wait_line(match, max(min(left, 0.2), 0.0))
            return
        except TimeoutError as exc:
            if not p.alive or left <= 0.2:
                raise RuntimeError(f"{what}: {exc}") from None


def final_table(out: dict[str, Any]) -> str:
    """The end-of-run table of a demo summary (``results/demo/summary.json``, or any dict with
    the monitor's ``vehicles`` summaries): per vehicle its setting, states received, final and
    largest position errors (vehicle length unit), final relative error and round-off bound.

    >>> print(final_table({"vehicles": {}}))
    vehicle      setting      states    final pos err  max pos err       rel round-off bound
    """
    rows = [f"{'vehicle':<12} {'setting':<12} {'states':>6} {'final pos err':>16} {'max pos err':>12} "
            f"{'rel':>9} {'round-off bound':>15}"]
    for n, v in out.get("vehicles", {}).items():
        b = v.get("roundoff_bound_position")
        rows.append(f"{n:<12} {v['setting']:<12} {v['states']:>6} {v['position_error_final']:>13.3e} {v['length_unit']:<2} "
                    f"{v['position_error_max']:>12.3e} {v['position_error_rel_final']:>9.2e} "
                    f"{('-' if b is None else f'{b:.2e}'):>15}")
    return "\n".join(rows)


if __name__ == "__main__":
    sys.exit(main())
