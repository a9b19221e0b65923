"""``rfm stat``: per frame, how often it is updated and how late (like tf2's ``tf2_monitor``).

    rfm stat                         # measure for 3 s, then print the table
    rfm stat --window 10 --json      # one JSON document for scripts
    rfm stat --watch                 # a new table after every window until Ctrl-C

For ``--window`` seconds the program receives the server's frame events (``P/frames/**``). Every
``updated`` event of an owner's update carries ``received``, the server's wall time when it
applied the update, and ``sent``, the owner's wall time when it published it (schemas revision 5;
absent for an owner whose library is older). Per frame, over the window:

- ``rate_hz``: (n - 1) / (newest - oldest ``received``) over the n >= 2 updates seen;
- ``owner_to_server_s``: ``received - sent``, p50 and max (the owner's publication to the server
  applying it: the network, the server's queue and the tree);
- ``server_to_listener_s``: this program's arrival time minus ``received``, p50 and max;
- ``age_s``: seconds since the newest update, by the server's own clock (``server_time`` of the
  status reply minus the newest receive time: no clock offset involved), any time before the
  window included; ``stale``: the frame's owner is gone; ``static``: a static frame (``rfm
  static``), never stale.

Then one ``P/status`` query (with ``updates``) gives the server's side: per frame its own rate
and owner->server delays over its recent window (10 s), and for the server its requests served
and refused by kind and their latency percentiles (microseconds, over its newest 4096 requests
of each kind).

Clocks: the delays subtract wall clocks of two machines (owner and server, server and this
listener). On one machine they are exact; across machines they are only as good as the clocks'
synchronisation (NTP: typically a millisecond or more; PTP: microseconds), and a negative delay
means the clocks disagree by at least that much.

Exit codes are those of :mod:`clients.programs._run`: 0 done, 2 a bad argument (one line), 3 no
server answered within ``--wait`` (naming the endpoint tried), 130 interrupted (``--watch`` ends
so).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections import deque
from typing import Any

from clients.programs._run import (add_connection_args, connect_program, number_arg, one_line_errors, program_parser,
                                   run_program, stopped_code, undeclare)
from rfm_server.frames import errors

#: default seconds of frame events measured before the table is printed
WINDOW_S = 3.0
#: most update events kept per frame within one window (the newest)
MAX_EVENTS = 100_000

_CLOCK_NOTE = ("delays subtract wall clocks: owner->server uses the owner's and the server's, server->listener the "
               "server's and this machine's; across machines they are only as good as the clocks' synchronisation")


def build_parser() -> argparse.ArgumentParser:
    p = program_parser(
        "rfm stat",
        description="Per frame: update rate, delay from the owner's publication to the server and from the "
                    "server to this listener (p50 and max over the window), seconds since the last update, stale "
                    "and static flags; and the server's request counts and latency percentiles. Delays across "
                    "machines rely on synchronised wall clocks (NTP or PTP): they subtract the owner's, the "
                    "server's and this machine's clocks.")
    add_connection_args(p, wait_s=10.0, client_id="stat-<pid>")
    p.add_argument("--window", type=number_arg("a positive number of seconds", lambda x: x > 0), default=WINDOW_S, metavar="S",
                   help="seconds of frame events measured before printing; the rate needs two updates of a frame "
                        "in the window")
    p.add_argument("--json", action="store_true",
                   help="one JSON document (every frame, the server's figures) instead of the table; with --watch "
                        "one JSON line per window")
    p.add_argument("--watch", action="store_true",
                   help="measure window after window and print each until Ctrl-C (exit 130), the table in place on "
                        "a terminal (without it: one window)")
    return one_line_errors(p)


class EventTimes:
    """The ``updated`` events of each frame received during a window: (this machine's arrival
    time, the server's ``received``, the owner's ``sent``), all wall seconds; fed from zenoh's
    callback thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._times: dict[str, deque[tuple[float, float | None, float | None]]] = {}
        self.malformed = 0

    def on_sample(self, sample: Any) -> None:
        from rfm_server.protocol import codec

        arrival = time.time()
        try:
            ev = codec.decode(sample.payload.to_bytes(), "frame_definition")
        except errors.FrameError:
            with self._lock:
                self.malformed += 1
            return
        if ev["event"] != "updated":
            return
        with self._lock:
            q = self._times.get(ev["name"])
            if q is None:
                q = self._times[ev["name"]] = deque(maxlen=MAX_EVENTS)
            q.append((arrival, ev.get("received"), ev.get("sent")))

    def take(self) -> dict[str, list[tuple[float, float | None, float | None]]]:
        """The events gathered since the last call, and a new window begun."""
        with self._lock:
            out = {n: list(q) for n, q in self._times.items()}
            self._times.clear()
        return out


def _spread(xs: list[float]) -> dict[str, Any] | None:
    """p50, max, min and count of ``xs`` (seconds), None for none."""
    if not xs:
        return None
    s = sorted(xs)
    n = len(s)
    p50 = s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])
    return {"p50": p50, "max": s[-1], "min": s[0], "n": n}


def frame_figures(events: list[tuple[float, float | None, float | None]]) -> dict[str, Any]:
    """One frame's figures over a window from its update events (arrival, received, sent)."""
    stamps = [r if r is not None else a for a, r, _ in events]  # the server's stamps; arrival if none
    n = len(stamps)
    span = max(stamps) - min(stamps) if n >= 2 else 0.0
    return {"updates": n, "rate_hz": (n - 1) / span if span > 0 else None,
            "owner_to_server_s": _spread([r - s for _, r, s in events if r is not None and s is not None]),
            "server_to_listener_s": _spread([a - r for a, r, _ in events if r is not None])}


def collect(client: Any, times: EventTimes, window_s: float, started: float) -> dict[str, Any]:
    """The document of one window: every frame of the server's listing with this listener's
    figures and the server's, and the server's request figures."""
    from types import SimpleNamespace

    from rfm_server.protocol.handlers import is_static

    events = times.take()
    listing = client.frames()
    st = client.status(updates=True)
    server_time = st.get("server_time")
    records = st.get("frame_updates") or {}
    stale = set(listing.get("stale") or ())
    frames: dict[str, Any] = {}
    for fd in listing["frames"]:
        name = fd["name"]
        f = SimpleNamespace(owner=fd.get("owner"), metadata=fd.get("metadata") or {})
        rec = records.get(name)
        age = (server_time - rec["last_received"]) if rec is not None and server_time is not None else None
        frames[name] = {"parent": fd.get("parent"), "owner": fd.get("owner"),
                        "kind": (fd.get("motion") or {}).get("kind"), "stale": name in stale,
                        "static": is_static(f), **frame_figures(events.get(name, [])),
                        "age_s": age, "server": rec}
    return {"window_s": window_s, "measured_s": time.monotonic() - started, "server_id": st["server_id"],
            "server_time": server_time, "listener_time": time.time(), "update_window_s": st.get("update_window_s"),
            "clocks": _CLOCK_NOTE, "frames": frames, "malformed_events": times.malformed,
            "requests": {"served": st["requests_served"], "errors": st["errors"], "latency_us": st["latency_us"],
                         "updates_applied": st.get("updates_applied"), "uptime_s": st.get("uptime_s")}}


def _ms(x: float | None) -> str:
    return "-" if x is None else f"{x * 1e3:.2f}"


def _pair(s: dict[str, Any] | None) -> str:
    return "-" if s is None else f"{_ms(s['p50'])}/{_ms(s['max'])}"


def _us(x: float) -> str:
    return f"{x:.0f} us" if x < 1e4 else f"{x / 1e3:.1f} ms"


def render_text(doc: dict[str, Any]) -> str:
    """The table of one window: the frames updated or stale, then the server's requests."""
    rows = [(n, f) for n, f in doc["frames"].items() if f["updates"] or f["server"] or f["stale"]]
    quiet = len(doc["frames"]) - len(rows)
    head = ("frame", "owner", "rate Hz", "n", "owner->server ms", "server->here ms", "last s", "flags")
    table = [head]
    for n, f in rows:
        flags = ",".join(k for k in ("stale", "static") if f[k]) or "-"
        table.append((n, str(f["owner"] if f["owner"] is not None else "(server)"),
                      "-" if f["rate_hz"] is None else f"{f['rate_hz']:.2f}", str(f["updates"]),
                      _pair(f["owner_to_server_s"]), _pair(f["server_to_listener_s"]),
                      "-" if f["age_s"] is None else f"{f['age_s']:.2f}", flags))
    widths = [max(len(r[i]) for r in table) for i in range(len(head))]
    lines = [f"rfm stat: server {doc['server_id']}, {doc['window_s']:g} s window; delays p50/max "
             "(across machines: only with synchronised clocks)"]
    if len(table) > 1:
        lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in table]
    else:
        lines.append("no frame was updated (and none is stale)")
    if quiet:
        lines.append(f"({quiet} other frames: no updates, not stale)")
    req = doc["requests"]
    served = ", ".join(f"{k} {v}" for k, v in sorted(req["served"].items())) or "none"
    lines.append(f"server requests: {served}; updates applied {req['updates_applied']}")
    for k, p in sorted(req["latency_us"].items()):
        lines.append(f"  {k:<13} p50 {_us(p['p50'])}, p90 {_us(p['p90'])}, p99 {_us(p['p99'])}, max {_us(p['max'])} "
                     f"(last {int(p['n'])})")
    if req["errors"]:
        lines.append("server refusals: " + ", ".join(f"{k} {v}" for k, v in sorted(req["errors"].items())))
    return "\n".join(lines)


def run(args: argparse.Namespace, stop: threading.Event) -> int:
    import zenoh

    client = connect_program(args, "stat", stop)
    with client:
        times = EventTimes()
        sub = client.session.declare_subscriber(f"{client.prefix}/frames/**", times.on_sample)
        try:
            tty = sys.stdout.isatty()
            times.take()
            started = time.monotonic()
            while True:
                if stop.wait(max(started + args.window - time.monotonic(), 0.0)):
                    return stopped_code(stop)
                doc = collect(client, times, args.window, started)
                started = time.monotonic()
                if args.json:
                    text = json.dumps(doc, indent=None if args.watch else 1)
                else:
                    text = render_text(doc)
                    if args.watch and tty:
                        sys.stdout.write("\x1b[H\x1b[2J")
                    elif args.watch:
                        text += "\n"
                print(text, flush=True)
                if not args.watch:
                    return 0
        finally:
            undeclare(sub)


def main(argv: list[str] | None = None) -> int:
    return run_program("stat", run, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
