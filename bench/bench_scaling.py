"""Limits of each part, measured side by side with bare zenoh, and the large case computed from them.

    python bench/bench_scaling.py [--queriers 1,2,4] [--seconds 3] [--frames 10000] [--json out.json]
    python bench/bench_scaling.py --model FIGURES.json [--sites 100] [--vehicles 1000] [--rate-hz 50]

Measured (all on 127.0.0.1, free ports, every process ended here):

1. **Queries per second** served by one ``rfm-server``: ``K`` querier processes each send
   one-state ``transform`` requests back to back for ``--seconds`` (a path of two fixed links), beside
   the same ``K`` processes sending gets of the same request and reply sizes to a bare zenoh
   echo queryable in its own process (the ceiling of one Python queryable process).
2. **Memory per frame**: resident memory (``VmRSS``) of a server process serving ``--frames``
   frames (a flat tree of fixed frames under the root, from a generated network file) minus that
   of a server serving one; and the same for a process holding a full mirror
   (``TreeListener``) of each tree.
3. **Mirror lookups per second**: one state through the mirror (two fixed links, and one
   sampled link at a new time per call) in the mirror process.

``--model`` turns a figures file (this script's ``--json`` output, optionally with
``"updates_per_s"`` from ``bench/bench_updates.py``) into the resources of a large deployment:
``--sites`` sites, each with ``--vehicles`` vehicles publishing ``--frames-per-vehicle`` frame
updates at ``--rate-hz``; see docs/scaling.md for the arrangement it assumes.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from clients.processes import Child, free_port, start_server  # noqa: E402
from bench._common import echo_handler, end_children, zconf  # noqa: E402


def rss_kib(pid: int) -> int:
    """Resident memory of process ``pid`` in KiB (``VmRSS`` of /proc/<pid>/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for process {pid}")


def write_network(path: Path, frames: int) -> None:
    """A frames file: ``frames`` fixed frames under the root, plus ``a`` and ``b`` for the queries."""
    lines = ['[tree]', 'root = "ssb"', 'length_unit = "km"', 'time_unit = "s"', '',
             '[[frames]]', 'name = "a"', 'parent = "ssb"', 'motion = { kind = "fixed", position = [1.0, 2.0, 3.0] }', '',
             '[[frames]]', 'name = "b"', 'parent = "ssb"',
             'motion = { kind = "fixed", position = [-1.0, 0.5, 2.0], orientation = [0.9238795325112867, 0.0, 0.0, 0.3826834323650898] }',
             '']
    for i in range(max(frames - 2, 0)):
        lines += ['[[frames]]', f'name = "f{i:05d}"', 'parent = "ssb"',
                  f'motion = {{ kind = "fixed", position = [{i}.0, 1.0, 0.0] }}', '']
    path.write_text("\n".join(lines))


# ------------------------------------------------------------------ child roles


def run_echo(port: int) -> int:
    """A bare zenoh peer answering ``bench/echo?n=N`` with N zero bytes, like the server stands."""
    import zenoh

    on_query = echo_handler()

    with zenoh.open(zconf(port, listen=True)) as s:
        qq = s.declare_queryable("bench/echo", on_query)
        print("ready", flush=True)
        sys.stdin.readline()
        qq.undeclare()
    return 0


def run_querier(kind: str, port: int, seconds: float, reply_bytes: int) -> int:
    """Wait for 'go', send queries back to back for ``seconds``, print how many were answered."""
    import zenoh

    from rfm_server.protocol import codec

    req = codec.encode({"v": 1, "target": "b", "source": "a", "t": 1.0, "states": np.zeros((1, 6))})
    key = "rfm/transform" if kind == "rfm" else f"bench/echo?n={reply_bytes}"
    with zenoh.open(zconf(port, listen=False)) as s:
        for _ in range(20):  # warm-up
            for _r in s.get(key, payload=req, timeout=10):
                pass
        print("ready", flush=True)
        sys.stdin.readline()
        n = bad = 0
        t0 = time.perf_counter()
        end = t0 + seconds
        while time.perf_counter() < end:
            for r in s.get(key, payload=req, timeout=10):
                if r.ok is None:
                    bad += 1
                elif kind == "rfm":
                    codec.decode(r.ok.payload.to_bytes(), "transform_reply")
            n += 1
        print(json.dumps({"queries": n, "errors": bad, "seconds": time.perf_counter() - t0}), flush=True)
        sys.stdin.readline()
    return 0


def run_mirror(endpoint: str, lookups: int) -> int:
    """Hold a full mirror of the server's tree; print its memory, then lookup rates."""
    from clients import connect

    before = rss_kib(os.getpid())
    with connect(endpoint) as c, c.listener() as tf:
        frames = len(tf.frames())
        after = rss_kib(os.getpid())
        x = np.zeros((1, 6))
        for _ in range(1000):  # warm-up: the path and the composed transform cached
            tf.transform("b", "a", 1.0, x)
        t0 = time.perf_counter()
        for _ in range(lookups):
            tf.transform("b", "a", 1.0, x)
        fixed_us = (time.perf_counter() - t0) / lookups * 1e6
        print(json.dumps({"frames": frames, "rss_before_kib": before, "rss_after_kib": after,
                          "lookup_fixed_us": fixed_us}), flush=True)
    return 0


# ------------------------------------------------------------------ measurements


def queries_per_s(kind: str, port: int, k: int, seconds: float, reply_bytes: int, logs: Path) -> dict:
    procs = [Child(f"{kind}-q{i}", [sys.executable, __file__, "--querier", kind, str(port), str(seconds), str(reply_bytes)],
                   logs / f"{kind}-q{i}.log", stdin=True, split_stderr=True) for i in range(k)]
    try:
        for p in procs:
            line = p.read_line(60).strip()
            if line != "ready":
                raise RuntimeError(f"querier not ready: {line!r}\n{p.tail()}")
        for p in procs:
            p.send("go")
        outs = [json.loads(p.read_line(seconds + 60)) for p in procs]
        for p in procs:
            p.send("bye")
        total = sum(o["queries"] for o in outs)
        span = max(o["seconds"] for o in outs)
        return {"queriers": k, "queries": total, "errors": sum(o["errors"] for o in outs), "per_s": total / span}
    finally:
        end_children(procs)


def mirror_figures(endpoint: str, lookups: int, log: Path) -> dict:
    """Run a mirror process against ``endpoint`` and return its figures (the process ended)."""
    with Child("mirror", [sys.executable, __file__, "--mirror", endpoint, str(lookups)], log, split_stderr=True) as m:
        line = m.read_line(300)
        try:
            return json.loads(line)
        except ValueError:
            raise RuntimeError(f"mirror process said {line!r}\n{m.tail()}") from None


def measure(args: argparse.Namespace) -> dict:
    from clients import connect
    from rfm_server.protocol import codec

    out: dict = {"machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                             "load_avg_start": os.getloadavg()}, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    with tempfile.TemporaryDirectory(prefix="rfm-scaling-") as tmp:
        logs = Path(tmp)
        small, big = logs / "small.toml", logs / "big.toml"
        write_network(small, 2)
        write_network(big, args.frames)
        # 1. queries per second, RFM beside a bare echo, interleaved per K
        echo_port = free_port()
        echo = Child("echo", [sys.executable, __file__, "--echo", str(echo_port)], logs / "echo.log", stdin=True,
                     split_stderr=True)
        srv = start_server("--network", str(small), log_path=logs / "server-small.log")
        small_rss = rss_kib(srv.pid)  # at ready, before any query, as the big tree's below
        try:
            if echo.read_line(30).strip() != "ready":
                raise RuntimeError("echo peer not ready")
            with connect(srv.endpoint) as c:
                req = codec.encode({"v": 1, "target": "b", "source": "a", "t": 1.0, "states": np.zeros((1, 6))})
                reply_bytes = max(len(r.ok.payload.to_bytes()) for r in c.session.get("rfm/transform", payload=req, timeout=10))
            rows = []
            for k in args.queriers:
                rfm = queries_per_s("rfm", srv.port, k, args.seconds, reply_bytes, logs)
                bare = queries_per_s("bare", echo_port, k, args.seconds, reply_bytes, logs)
                rows.append({"queriers": k, "rfm_per_s": rfm["per_s"], "bare_per_s": bare["per_s"],
                             "ratio": rfm["per_s"] / bare["per_s"], "rfm_errors": rfm["errors"],
                             "bare_errors": bare["errors"]})
            out["queries"] = {"request_bytes": len(req), "reply_bytes": reply_bytes, "rows": rows}
            small_mirror = mirror_figures(srv.endpoint, args.lookups, logs / "mirror-small.log")
        finally:
            echo.send("bye")
            try:
                echo.wait(20)
            except TimeoutError:
                pass
            echo.stop()
            srv.terminate()
        # 2. memory per frame: a server and a mirror of the big tree against the small one
        srv = start_server("--network", str(big), log_path=logs / "server-big.log", timeout_s=120)
        try:
            big_rss = rss_kib(srv.pid)
            big_mirror = mirror_figures(srv.endpoint, args.lookups, logs / "mirror-big.log")
        finally:
            srv.terminate()
    extra = args.frames - 2
    out["memory"] = {
        "frames": args.frames,
        "server_rss_kib": {"small": small_rss, "big": big_rss},
        "server_bytes_per_frame": (big_rss - small_rss) * 1024 / extra,
        "mirror_rss_delta_kib": {"small": small_mirror["rss_after_kib"] - small_mirror["rss_before_kib"],
                                 "big": big_mirror["rss_after_kib"] - big_mirror["rss_before_kib"]},
        "mirror_bytes_per_frame": ((big_mirror["rss_after_kib"] - big_mirror["rss_before_kib"])
                                   - (small_mirror["rss_after_kib"] - small_mirror["rss_before_kib"])) * 1024 / extra,
    }
    out["mirror_lookup_us"] = {"small_tree": small_mirror["lookup_fixed_us"], "big_tree": big_mirror["lookup_fixed_us"]}
    out["machine"]["load_avg_end"] = os.getloadavg()
    return out


# ------------------------------------------------------------------ the large case


def model(fig: dict, sites: int, vehicles: int, rate_hz: float, frames_per_vehicle: int, event_bytes: int,
          displays: int, followed: int) -> dict:
    """Resources of ``sites`` x ``vehicles`` from measured figures (see docs/scaling.md)."""
    upd = float(fig.get("updates_per_s") or 0.0)
    q = max(r["rfm_per_s"] for r in fig["queries"]["rows"])
    per_site_updates = vehicles * rate_hz * frames_per_vehicle
    servers_per_site = math.ceil(per_site_updates / upd) if upd else None
    mem_server = fig["memory"]["server_bytes_per_frame"]
    mem_mirror = fig["memory"]["mirror_bytes_per_frame"]
    frames_per_site = vehicles * (frames_per_vehicle + 1)  # + a vehicle's body or sensor frames, static
    full_mirror_bps = per_site_updates * event_bytes
    partial_bps = followed * rate_hz * event_bytes
    return {
        "inputs": {"sites": sites, "vehicles_per_site": vehicles, "rate_hz": rate_hz,
                   "frames_per_vehicle_updated": frames_per_vehicle, "event_bytes": event_bytes,
                   "displays_per_site": displays, "frames_followed_per_display": followed,
                   "server_updates_per_s": upd, "server_queries_per_s": q,
                   "server_bytes_per_frame": mem_server, "mirror_bytes_per_frame": mem_mirror},
        "per_site": {
            "frame_updates_per_s": per_site_updates,
            "servers_needed_for_updates": servers_per_site,
            "frames": frames_per_site,
            "server_memory_mib": frames_per_site * mem_server / 2**20,
            "full_mirror_memory_mib": frames_per_site * mem_mirror / 2**20,
            "full_mirror_inbound_mbit_s": full_mirror_bps * 8 / 1e6,
            "partial_mirror_inbound_kbit_s": partial_bps * 8 / 1e3,
            "server_outbound_mbit_s_to_full_mirrors": full_mirror_bps * 8 / 1e6 * displays,
        },
        "whole": {
            "frame_updates_per_s": per_site_updates * sites,
            "servers": (servers_per_site or 0) * sites,
            "wan_mbit_s_per_site_if_every_display_follows_remote": partial_bps * displays * 8 / 1e6,
        },
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--queriers", default="1,2,4", help="querier process counts to run (default 1,2,4)")
    ap.add_argument("--seconds", type=float, default=3.0, help="seconds of queries per count and route (default 3)")
    ap.add_argument("--frames", type=int, default=10_000, help="frames of the big tree (default 10,000)")
    ap.add_argument("--lookups", type=int, default=20_000, help="mirror lookups timed (default 20,000)")
    ap.add_argument("--json", default=None, help="also write the figures here")
    ap.add_argument("--model", default=None, metavar="FIGURES.json", help="compute the large case from this file")
    ap.add_argument("--sites", type=int, default=100)
    ap.add_argument("--vehicles", type=int, default=1000)
    ap.add_argument("--rate-hz", type=float, default=50.0)
    ap.add_argument("--frames-per-vehicle", type=int, default=1, help="frames updated per vehicle per step (default 1)")
    ap.add_argument("--event-bytes", type=int, default=200, help="bytes of one frame update event (default 200)")
    ap.add_argument("--displays", type=int, default=4, help="full-mirror consumers per site (default 4)")
    ap.add_argument("--followed", type=int, default=10, help="frames a partial mirror follows (default 10)")
    ap.add_argument("--echo", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--querier", nargs=4, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--mirror", nargs=2, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.echo is not None:
        return run_echo(a.echo)
    if a.querier is not None:
        return run_querier(a.querier[0], int(a.querier[1]), float(a.querier[2]), int(a.querier[3]))
    if a.mirror is not None:
        return run_mirror(a.mirror[0], int(a.mirror[1]))
    if a.model is not None:
        try:
            fig = json.loads(Path(a.model).read_text())
        except (OSError, ValueError) as exc:
            print(f"bench_scaling: cannot read figures file {a.model}: {exc}", file=sys.stderr)
            return 2
        res = model(fig, a.sites, a.vehicles, a.rate_hz, a.frames_per_vehicle, a.event_bytes, a.displays, a.followed)
        print(json.dumps(res, indent=2))
        return 0
    try:
        a.queriers = [int(x) for x in a.queriers.split(",") if x]
    except ValueError:
        print(f"bench_scaling: --queriers takes counts separated by commas, not {a.queriers!r}", file=sys.stderr)
        return 2
    fig = measure(a)
    print(f"\nqueries/s, one-state transform ({fig['queries']['request_bytes']} B request, "
          f"{fig['queries']['reply_bytes']} B reply), {a.seconds:g} s per row:")
    print(f"{'queriers':>8} {'RFM /s':>10} {'bare echo /s':>13} {'ratio':>6}")
    for r in fig["queries"]["rows"]:
        print(f"{r['queriers']:>8} {r['rfm_per_s']:>10,.0f} {r['bare_per_s']:>13,.0f} {r['ratio']:>6.2f}")
    m = fig["memory"]
    print(f"\nmemory per frame ({m['frames']:,} fixed frames vs 2): server {m['server_bytes_per_frame']:,.0f} B, "
          f"full mirror {m['mirror_bytes_per_frame']:,.0f} B")
    print(f"mirror lookup, one state, two fixed links: {fig['mirror_lookup_us']['small_tree']:.2f} us (tree of 3), "
          f"{fig['mirror_lookup_us']['big_tree']:.2f} us (tree of {m['frames']:,})")
    print(f"load average start {fig['machine']['load_avg_start']}, end {fig['machine']['load_avg_end']}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(fig, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
