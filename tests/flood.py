"""Flood driver for the flow-control tests and figures: N publisher processes sending samples as
fast as they can, M querying processes, one server; every figure counted.

    python -m tests.flood --publishers 8 --seconds 30 --queriers 2       # the slow-tier figures

Each publisher (``python -m tests.flood publish``) defines one sampled frame, publishes one sample
per update for ``--seconds`` with the client library (``--raw``: bare zenoh puts), then flushes
(``RfmClient.flush``), notes the wall time, closes and prints one JSON line: sent, acknowledged,
applied, refused, whether the flush completed, the slowest update call. The parent adds the
server's ``updates_applied``, its ``client_down`` log events before each publisher's close
(a link reset while the owner lives), and the server's RSS (``/proc/<pid>/status``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from clients.processes import Child, child_env, start_server


def _rss_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def publish(endpoint: str, name: str, seconds: float, raw: bool, close_at_once: bool) -> None:
    import numpy as np
    import zenoh

    from clients.client import connect
    from rfm_server.frames import errors
    from rfm_server.protocol import codec

    with connect(endpoint, client_id=f"flood-{name}", wait_s=20.0) as rfm:
        rfm.define(name, "ssb", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]], "max_samples": 1000})
        lost = []  # the server's token seen going away while both live: the link was reset
        watch = rfm.session.liveliness().declare_subscriber(
            f"{rfm.prefix}/server/*", lambda s: lost.append(1) if s.kind == zenoh.SampleKind.DELETE else None)
        if os.environ.get("FLOOD_WINDOW") and hasattr(rfm, "window"):  # measurements of the window's size
            rfm.window = int(os.environ["FLOOD_WINDOW"]) or None
        print(json.dumps({"ready": name}), flush=True)
        sys.stdin.readline()  # the parent's "go" (all publishers start together)
        pos = np.zeros((1, 3))
        sent, worst, err = 0, 0.0, None
        pub = None
        if raw:
            pub = rfm.session.declare_publisher(f"{rfm.prefix}/update/{rfm.client_id}/{name}",
                                                congestion_control=zenoh.CongestionControl.BLOCK,
                                                reliability=zenoh.Reliability.RELIABLE)
        t_end = time.monotonic() + seconds
        try:
            while True:
                now = time.monotonic()
                if now >= t_end:
                    break
                t0 = time.perf_counter()
                if raw:
                    msg = {"v": 1, "name": name, "client_id": rfm.client_id, "session": rfm.session_id, "seq": sent + 1,
                           "samples": {"t": np.array([float(sent + 1)]), "position": pos}}
                    pub.put(codec.encode(msg))
                else:
                    rfm.update(name, float(sent + 1), pos)
                sent += 1
                worst = max(worst, time.perf_counter() - t0)
        except errors.FrameError as exc:  # the library told the publisher (e.g. no acknowledgement)
            err = f"{type(exc).__name__}: {exc}"
        flushed = None
        if not close_at_once and hasattr(rfm, "flush"):
            try:
                rfm.flush(30.0)
                flushed = True
            except errors.FrameError as exc:
                flushed, err = False, f"{type(exc).__name__}: {exc}"
        stale = None
        if not close_at_once:  # close() right after the last update: no query may flush for us
            try:
                stale = name in rfm.status(timeout_s=10.0)["stale_frames"]
            except errors.FrameError as exc:
                err = err or f"status: {exc}"
        if pub is not None:
            pub.undeclare()
        watch.undeclare()
        counts = rfm.flow() if hasattr(rfm, "flow") else {}
        out = {"name": name, "sent": sent, "max_update_s": round(worst, 4), "flushed": flushed, "error": err,
               "stale_while_alive": stale, "link_lost": len(lost), **counts}
    # close() flushes first (a closing client loses nothing): counts after close are final
    if hasattr(rfm, "flow"):
        out.update(rfm.flow())
    out["sent"] = sent  # raw puts are not the library's
    print(json.dumps(out), flush=True)


def query_loop(endpoint: str, seconds: float) -> None:
    from clients.client import connect
    from rfm_server.frames import errors

    n = failed = 0
    with connect(endpoint, wait_s=20.0) as rfm:
        print(json.dumps({"ready": "querier"}), flush=True)
        sys.stdin.readline()
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            try:
                rfm.list_frames()
                n += 1
            except errors.FrameError:
                failed += 1
    print(json.dumps({"queries": n, "failed": failed}), flush=True)


def flood(publishers: int, seconds: float, queriers: int = 0, raw: bool = False, close_at_once: bool = False,
          log_dir: Path | None = None, server_args: tuple[str, ...] = ()) -> dict[str, Any]:
    """Run one flood; the totals (see the module docstring)."""
    log_dir = Path(log_dir or tempfile.mkdtemp(prefix="rfm-flood-"))
    env = child_env()
    srv = start_server(*server_args, log_path=log_dir / "server.log")
    kids: list[Child] = []
    try:
        for i in range(publishers):
            cmd = [sys.executable, "-m", "tests.flood", "publish", srv.endpoint, f"flood{i}", str(seconds)]
            cmd += ["--raw"] if raw else []
            cmd += ["--close-at-once"] if close_at_once else []
            kids.append(Child(f"pub{i}", cmd, log_dir / f"pub{i}.log", env=env, stdin=True, split_stderr=True))
        for i in range(queriers):
            kids.append(Child(f"query{i}", [sys.executable, "-m", "tests.flood", "query", srv.endpoint, str(seconds)],
                              log_dir / f"query{i}.log", env=env, stdin=True, split_stderr=True))
        for k in kids:
            k.wait_line(lambda line: line.startswith('{"ready"'), 60.0, "ready")
        rss0 = _rss_kb(srv.pid)
        t0 = time.monotonic()
        for k in kids:
            k.send("go")
        rss_max = rss0
        results = []
        for k in kids:
            while True:  # bounded: each child's own deadline plus its flush timeout
                try:
                    line = k.read_line(timeout_s=1.0)
                    if not line.startswith('{"ready"'):
                        break
                except TimeoutError:
                    rss_max = max(rss_max, _rss_kb(srv.pid))
                    if time.monotonic() - t0 > seconds + 120:
                        raise
            results.append(json.loads(line))
            rss_max = max(rss_max, _rss_kb(srv.pid))
        elapsed = time.monotonic() - t0
        for k in kids:
            k.wait(30.0)
        from clients.client import connect

        with connect(srv.endpoint, wait_s=10.0) as rfm:
            status = rfm.status()
        events = srv.log_events()
    finally:
        for k in kids:
            k.stop()
        srv.terminate()
    pubs = [r for r in results if "sent" in r]
    # a publisher's token seen going and coming back by the server: a link reset
    ups = [e["client_id"] for e in events if e.get("event") == "client_up" and str(e.get("client_id")).startswith("flood-")]
    resets = len(ups) - len(set(ups)) + sum(r.get("link_lost", 0) for r in pubs)
    sent = sum(r["sent"] for r in pubs)
    refused = sum(r.get("refused", 0) for r in pubs)
    applied = status["updates_applied"]
    return {
        "publishers": publishers, "seconds": seconds, "queriers": queriers, "raw": raw, "close_at_once": close_at_once,
        "sent": sent, "applied": applied, "refused": refused, "silent": sent - applied - refused,
        "applied_per_s": round(applied / seconds), "link_resets": resets,
        "stale_while_alive": sum(1 for r in pubs if r.get("stale_while_alive")),
        "unflushed": sum(1 for r in pubs if r.get("flushed") is False),
        "errors": [r["error"] for r in pubs if r.get("error")][:4],
        "max_update_s": max((r["max_update_s"] for r in pubs), default=0.0),
        "queries": sum(r.get("queries", 0) for r in results), "queries_failed": sum(r.get("failed", 0) for r in results),
        "server_rss_mb": {"start": round(rss0 / 1024, 1), "max": round(rss_max / 1024, 1)},
        "elapsed_s": round(elapsed, 1), "log_dir": str(log_dir),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd")
    p = sub.add_parser("publish")
    p.add_argument("endpoint"), p.add_argument("name"), p.add_argument("seconds", type=float)
    p.add_argument("--raw", action="store_true"), p.add_argument("--close-at-once", action="store_true")
    q = sub.add_parser("query")
    q.add_argument("endpoint"), q.add_argument("seconds", type=float)
    ap.add_argument("--publishers", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--queriers", type=int, default=2)
    ap.add_argument("--raw", action="store_true")
    ap.add_argument("--close-at-once", action="store_true")
    a = ap.parse_args(argv)
    if a.cmd == "publish":
        publish(a.endpoint, a.name, a.seconds, a.raw, a.close_at_once)
    elif a.cmd == "query":
        query_loop(a.endpoint, a.seconds)
    else:
        print(json.dumps(flood(a.publishers, a.seconds, a.queriers, a.raw, a.close_at_once), indent=1))


if __name__ == "__main__":
    main()
