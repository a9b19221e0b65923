"""Benchmarks of the RFM service, each side by side with its baseline in the same run.

    python bench/bench_service.py [--quick] [--json out.json]

1. transform round trip, 1 state, RFM vs a bare zenoh get/reply with the same request and reply
   sizes (an echo queryable in its own process, like the server), interleaved rounds, and vs
   the same bare get/reply carrying the RFM codec's Python work on both sides (the floor);
2. a batch of 10,000 states (N, 6) float64 per request, RFM vs bare echo of the same sizes;
3. listener-mode lookup (in-process mirror), short fixed chain and a Kepler path;
4. sustained frame updates from several publisher processes: every sample re-published by the
   server must reach a subscriber (none lost), rate reported.

Everything runs on 127.0.0.1 with free ports; every process started here is ended here.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


from clients.processes import Child, free_port, start_server  # noqa: E402 (after the sys.path entry)
from bench._common import echo_handler, end_children, zconf  # noqa: E402


# ------------------------------------------------------------------ child roles


def run_echo(port: int) -> int:
    """A bare zenoh peer: queryable ``bench/echo`` replying ``reply_size`` zero bytes (a parameter)."""
    import zenoh

    on_query = echo_handler()

    def on_codec_query(q):
        # the Python floor: the RFM codec's work on a transform request and reply (decode +
        # validate the request, encode a reply of the same shape), no tree, no service
        from rfm_server.protocol import codec

        with q:
            m = codec.decode(q.payload.to_bytes(), "transform_request")
            q.reply(q.key_expr, codec.encode({"v": 1, "target": m["target"], "source": m["source"], "t": m["t"],
                                              "path": [m["source"], m["target"]], "stale": [],
                                              "topology_version": 1, "states": m["states"]}))

    with zenoh.open(zconf(port, listen=True)) as s:
        qq = s.declare_queryable("bench/echo", on_query)
        qc = s.declare_queryable("bench/codec", on_codec_query)
        print("ready", flush=True)
        sys.stdin.readline()  # until the parent closes our stdin
        qq.undeclare()
        qc.undeclare()
    return 0


def run_publisher(endpoint: str, client_id: str, count: int) -> int:
    """Define one sampled frame, wait for 'go' on stdin, publish ``count`` one-sample updates."""
    from clients import connect

    with connect(endpoint, client_id=client_id) as c:
        name = f"pub_{client_id}"
        c.define(name, "earth", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]], "max_samples": 1000})
        print("ready", flush=True)
        sys.stdin.readline()
        t0 = time.perf_counter()
        pos = np.zeros((1, 3))
        for i in range(1, count + 1):
            pos[0, 0] = i
            c.update(name, [float(i)], pos)
        dt = time.perf_counter() - t0
        print(json.dumps({"sent": count, "seconds": dt}), flush=True)
        sys.stdin.readline()
    return 0


# ------------------------------------------------------------------ measurements


def pct(a: list[float]) -> dict[str, float]:
    x = np.asarray(a)
    return {"median_us": float(np.median(x)), "p99_us": float(np.percentile(x, 99)), "n": int(x.size)}


def bench_round_trip(rfm, bare, rounds: int, per_round: int, states: np.ndarray, label: str,
                     floor: bool = False) -> dict:
    """RFM ``transform`` vs a bare get/reply of the same sizes, interleaved rounds; with ``floor``
    also a third baseline: the bare get/reply with the RFM codec's Python work on both sides
    (client encodes the request and decodes + validates the reply, the echo peer decodes +
    validates the request and encodes the reply)."""
    from rfm_server.protocol import codec

    target, source = "bench_b", "bench_a"
    req = codec.encode({"v": 1, "target": target, "source": source, "t": 1.0, "states": states})
    reply_size = 0
    for r in rfm.session.get("rfm/transform", payload=req, timeout=10):
        reply_size = len(r.ok.payload.to_bytes())
    t_rfm: list[float] = []
    t_bare: list[float] = []
    t_floor: list[float] = []
    sel = f"bench/echo?n={reply_size}"
    for _ in range(rounds):
        if floor:
            for _ in range(per_round):
                t0 = time.perf_counter()
                p = codec.encode({"v": 1, "target": target, "source": source, "t": 1.0, "states": states})
                for r in bare.get("bench/codec", payload=p, timeout=10):
                    _ = codec.decode(r.ok.payload.to_bytes(), "transform_reply")
                t_floor.append((time.perf_counter() - t0) * 1e6)
        for _ in range(per_round):
            t0 = time.perf_counter()
            out = rfm.transform(target, source, 1.0, states)
            t_rfm.append((time.perf_counter() - t0) * 1e6)
        for _ in range(per_round):
            t0 = time.perf_counter()
            for r in bare.get(sel, payload=req, timeout=10):
                _ = r.ok.payload.to_bytes()
            t_bare.append((time.perf_counter() - t0) * 1e6)
    assert out.shape == states.shape
    a, b = pct(t_rfm), pct(t_bare)
    out = {"label": label, "request_bytes": len(req), "reply_bytes": reply_size, "rfm": a, "bare": b,
           "overhead_median": a["median_us"] / b["median_us"] - 1.0, "overhead_p99": a["p99_us"] / b["p99_us"] - 1.0,
           "states_per_s_rfm": states.shape[0] / (a["median_us"] * 1e-6)}
    if floor:
        c = pct(t_floor)
        out["bare_with_codec"] = c
        out["codec_overhead_median"] = c["median_us"] / b["median_us"] - 1.0
        out["codec_overhead_p99"] = c["p99_us"] / b["p99_us"] - 1.0
    return out


def bench_listener(rfm, n: int) -> dict:
    out = {}
    with rfm.listener() as tf:
        for target, source in (("bench_b", "bench_a"), ("bench_u", "bench_a"), ("earth", "bench_b"), ("sun", "bench_a"),
                               ("moon", "mars")):
            x = np.zeros((1, 6))
            tf.transform(target, source, 1.0, x)
            t0 = time.perf_counter()
            for _ in range(n):
                tf.transform(target, source, 1.0, x)
            out[f"{target}<-{source}"] = {"us": (time.perf_counter() - t0) / n * 1e6,
                                           "path": tf.path(target, source)}
    return out


def bench_updates(endpoint: str, rfm, publishers: int, count: int, logs: Path) -> dict:
    import zenoh

    from rfm_server.protocol import codec

    procs = [Child(f"publisher-{i}", [sys.executable, __file__, "--publisher", endpoint, f"p{i}", str(count)],
                   logs / f"publisher-{i}.log", stdin=True, split_stderr=True) for i in range(publishers)]
    try:
        for p in procs:
            assert p.read_line(60).strip() == "ready"
        got: dict[str, list[float]] = {f"pub_p{i}": [] for i in range(publishers)}
        done = threading.Event()
        total = publishers * count
        counter = [0, 0.0]
        lock = threading.Lock()

        def on(sample):
            ev = codec.decode(sample.payload.to_bytes(), "frame_definition")
            if ev["event"] != "updated":
                return
            with lock:
                got[ev["name"]].append(float(ev["samples"]["t"][0]))
                counter[0] += 1
                counter[1] = time.perf_counter()
                if counter[0] == total:
                    done.set()

        sub = rfm.session.declare_subscriber("rfm/frames/pub_$*", on)
        before = rfm.status()["updates_applied"]
        t0 = time.perf_counter()
        for p in procs:
            p.send("go")
        sent = [json.loads(p.read_line(120)) for p in procs]
        done.wait(120)
        sub.undeclare()
        elapsed = (counter[1] or time.perf_counter()) - t0
        applied = rfm.status()["updates_applied"] - before
        lost = {k: count - len(v) for k, v in got.items()}
        in_order = all(v == sorted(v) and len(set(v)) == len(v) for v in got.values())
        for p in procs:
            p.send("bye")
        return {"publishers": publishers, "per_publisher": count, "received": counter[0], "applied": applied,
                "lost": lost, "in_order": in_order, "seconds": elapsed, "rate_per_s": counter[0] / elapsed,
                "publisher_seconds": [s["seconds"] for s in sent]}
    finally:
        end_children(procs)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", default=None)
    ap.add_argument("--echo", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--publisher", nargs=3, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.echo is not None:
        return run_echo(args.echo)
    if args.publisher is not None:
        return run_publisher(args.publisher[0], args.publisher[1], int(args.publisher[2]))

    import zenoh

    from clients import connect
    from rfm_server.frames.motion import FixedMotion, UniformMotion

    logs = Path(tempfile.mkdtemp(prefix="rfm-bench-"))
    eport = free_port()
    server = start_server(log_path=logs / "server.log")
    echo = Child("echo", [sys.executable, __file__, "--echo", str(eport)], logs / "echo.log", stdin=True,
                 split_stderr=True)
    results: dict = {"machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                                 "load_average_at_start": os.getloadavg()}}
    try:
        assert echo.read_line(60).strip() == "ready"
        endpoint = server.endpoint
        with connect(endpoint, client_id="bench", wait_s=20) as rfm, zenoh.open(zconf(eport)) as bare:
            rfm.define("bench_a", "earth", FixedMotion([7000.0, 0.0, 0.0]))
            rfm.define("bench_b", "bench_a", FixedMotion([1.0, 2.0, 3.0], [0.9238795325112867, 0.0, 0.0, 0.3826834323650898]))
            rfm.define("bench_u", "bench_a", UniformMotion([1.0, 2.0, 3.0], [0.1, 0.0, 0.0], angular_velocity=[0, 0, 1e-3]))
            # warm both paths
            for _ in range(200):
                rfm.transform("bench_b", "bench_a", 1.0, np.zeros((1, 6)))
                list(bare.get("bench/echo?n=10", payload=b"x", timeout=10))
            q = args.quick
            results["round_trip_1_state"] = bench_round_trip(rfm, bare, 5 if q else 20, 100 if q else 250,
                                                             np.zeros((1, 6)), "1 state (1, 6) float64", floor=True)
            results["batch_10000"] = bench_round_trip(rfm, bare, 3 if q else 8, 10 if q else 25,
                                                      np.random.default_rng(0).normal(size=(10_000, 6)),
                                                      "10,000 states (10000, 6) float64")
            results["listener"] = bench_listener(rfm, 2000 if q else 20000)
            results["updates"] = bench_updates(endpoint, rfm, 3, 2000 if q else 10000, logs)
            st = rfm.status()
            results["server_latency_us"] = st["latency_us"].get("transform")
    finally:
        echo.close_stdin()
        echo.stop(timeout_s=10)
        results["server_exit_code"] = server.stop(timeout_s=15)
    results["machine"]["load_average_at_end"] = os.getloadavg()
    print(json.dumps(results, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
