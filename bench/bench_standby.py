"""What a standby costs and how fast it takes over, side by side in one command.

    python bench/bench_standby.py [--defines 300] [--updates 3000] [--rounds 5] [--takeovers 5] [--json out.json]

1. Define latency, the baseline beside the replicated deployment, in the same run: two
   deployments up at once on 127.0.0.1 (free ports, every process ended here), each with
   ``--snapshot`` (a journal record fsynced before every define reply):

   - ``alone``: one ``rfm-server``, the client in client mode connected to it;
   - ``standby``: a primary and an ``rfm-server --standby`` (listening on its own port, each
     connecting to the other), the client a zenoh peer connected to both. The primary replies
     only once the standby has confirmed the change.

   One client per deployment defines ``--defines`` frames per round, one at a time (the reply
   waited for), rounds alternating between the deployments so both see the same machine load.
   Latency is the client's ``define()`` call, ``time.perf_counter``. The same for
   ``--updates`` one-sample updates then ``flush()`` (the update acknowledgements wait for the
   standby too): updates per second, per round.

2. Takeover: ``--takeovers`` times, a fresh pair (primary with a few frames, standby in sync),
   SIGKILL of the primary, then a status query loop from a client connected to both: the time
   from the kill to the first status answered by the standby, and the standby's own
   ``took_over`` figure (``after_ms``: from the primary's token going to the standby serving).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from clients import connect  # noqa: E402
from clients.processes import ServerProcess, child_env, free_port, parse_log_line  # noqa: E402
from rfm_server.frames import errors  # noqa: E402


def _event(p: ServerProcess, event: str, timeout_s: float = 30.0) -> dict[str, Any]:
    line = p.wait_line(lambda ln: (parse_log_line(ln) or {}).get("event") == event, timeout_s, event)
    rec = parse_log_line(line)
    assert rec is not None
    return rec


def start_pair(tmp: Path, tag: str, procs: list[ServerProcess]) -> tuple[ServerProcess, ServerProcess, list[str]]:
    """A primary and its standby, in sync; both appended to ``procs`` (for the caller to end)."""
    pa, pb = free_port(), free_port()
    ea, eb = f"tcp/127.0.0.1:{pa}", f"tcp/127.0.0.1:{pb}"
    env = child_env(RFM_LOG_LEVEL="INFO")
    a = ServerProcess(pa, tmp / f"{tag}-a.log", ["--connect", eb, "--snapshot", str(tmp / f"{tag}-a.snap"),
                                                 "--server-id", f"{tag}a"], env=env)
    procs.append(a)
    a.wait_ready(30)
    b = ServerProcess(pb, tmp / f"{tag}-b.log", ["--connect", ea, "--snapshot", str(tmp / f"{tag}-b.snap"),
                                                 "--server-id", f"{tag}b", "--standby"], env=env)
    procs.append(b)
    _event(b, "standby_synced")
    _event(a, "standby_in_sync")
    return a, b, [ea, eb]


def define_round(c: Any, tag: str, r: int, n: int) -> list[float]:
    out = []
    for i in range(n):
        t0 = time.perf_counter()
        c.define(f"{tag}/r{r}/f{i}", "earth", {"kind": "fixed", "position": [float(i), 0.0, 0.0]})
        out.append(time.perf_counter() - t0)
    return out


def update_round(c: Any, name: str, t0: float, n: int) -> float:
    start = time.perf_counter()
    for i in range(n):
        t = t0 + i
        c.update(name, t=[t], position=[[t, 0.0, 0.0]])
    c.flush(timeout_s=30.0)
    return n / (time.perf_counter() - start)


def pct(a: list[float]) -> dict[str, float]:
    x = np.asarray(a) * 1e3
    return {"p50_ms": float(np.percentile(x, 50)), "p90_ms": float(np.percentile(x, 90)),
            "p99_ms": float(np.percentile(x, 99)), "n": int(x.size)}


def bench_cost(tmp: Path, defines: int, updates: int, rounds: int) -> dict[str, Any]:
    env = child_env(RFM_LOG_LEVEL="INFO")
    procs: list[ServerProcess] = []
    try:
        solo = ServerProcess(free_port(), tmp / "alone.log", ["--snapshot", str(tmp / "alone.snap")], env=env)
        procs.append(solo)
        solo.wait_ready(30)
        a, b, eps = start_pair(tmp, "cost", procs)
        clients = {"alone": connect(solo.endpoint, client_id="bench-alone"),
                   "standby": connect(eps, mode="peer", client_id="bench-standby")}
        try:
            assert clients["standby"].status()["replication"]["replicated"] is True
            lat: dict[str, list[float]] = {k: [] for k in clients}
            ups: dict[str, list[float]] = {k: [] for k in clients}
            for k, c in clients.items():
                c.define(f"{k}-trk", "earth", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]],
                                               "max_samples": 1000})
                define_round(c, k, -1, 20)  # warm-up
            for r in range(rounds):
                order = list(clients) if r % 2 == 0 else list(reversed(list(clients)))
                for k in order:
                    lat[k] += define_round(clients[k], k, r, defines)
                for k in order:
                    ups[k].append(update_round(clients[k], f"{k}-trk", 1.0 + r * updates, updates))
            st = clients["standby"].status()["replication"]
            assert st["replicated"] is True and st["dropped"] == 0, st  # every define waited for the standby
        finally:
            for c in clients.values():
                c.close()
    finally:
        for p in procs:
            p.stop(signal.SIGTERM, 15.0)
    out: dict[str, Any] = {"define": {k: pct(v) for k, v in lat.items()},
                           "updates_per_s": {k: {"median": float(np.median(v)), "min": float(min(v)),
                                                 "max": float(max(v)), "rounds": len(v)} for k, v in ups.items()}}
    out["define_p50_ratio"] = out["define"]["standby"]["p50_ms"] / out["define"]["alone"]["p50_ms"]
    out["updates_ratio"] = out["updates_per_s"]["standby"]["median"] / out["updates_per_s"]["alone"]["median"]
    return out


def bench_takeover(tmp: Path, runs: int) -> dict[str, Any]:
    answered, after = [], []
    for r in range(runs):
        procs: list[ServerProcess] = []
        c = None
        try:
            a, b, eps = start_pair(tmp, f"to{r}", procs)
            c = connect(eps, mode="peer", client_id=f"bench-to{r}")
            for i in range(20):
                c.define(f"x{i}", "earth", {"kind": "fixed", "position": [float(i), 0.0, 0.0]})
            t_kill = time.monotonic()
            a.kill()
            while True:
                try:
                    st = c.status(timeout_s=0.2)
                except errors.ServerUnavailableError:
                    st = None
                if st is not None and st["server_id"] == f"to{r}b":
                    break
                if time.monotonic() - t_kill > 10:
                    raise RuntimeError("no takeover within 10 s")
            answered.append(time.monotonic() - t_kill)
            after.append(float(_event(b, "took_over")["after_ms"]))
        finally:
            if c is not None:
                c.close()
            for p in procs:
                p.stop(signal.SIGTERM, 10.0)
    x = np.asarray(answered) * 1e3
    return {"answered_ms": {"median": float(np.median(x)), "min": float(x.min()), "max": float(x.max()),
                            "runs": runs, "each": [round(v, 1) for v in x.tolist()]},
            "took_over_after_ms": {"median": float(np.median(after)), "min": min(after), "max": max(after),
                                   "each": after}}


def main() -> int:
    ap = argparse.ArgumentParser(description="define latency and update rate with and without a standby; takeover time")
    ap.add_argument("--defines", type=int, default=300, help="defines per deployment per round")
    ap.add_argument("--updates", type=int, default=3000, help="updates per deployment per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--takeovers", type=int, default=5, help="SIGKILL-takeover runs")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    for name, v in (("--defines", args.defines), ("--updates", args.updates), ("--rounds", args.rounds)):
        if v <= 0:
            ap.error(f"{name} must be a positive integer, got {v}")
    if args.takeovers < 0:
        ap.error(f"--takeovers must be 0 or more, got {args.takeovers}")
    load = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="rfm-bench-standby-") as td:
        tmp = Path(td)
        cost = bench_cost(tmp, args.defines, args.updates, args.rounds)
        take = bench_takeover(tmp, args.takeovers) if args.takeovers else None
    res = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": platform.platform(),
           "cpus": os.cpu_count(), "loadavg_before": load, "loadavg_after": os.getloadavg(), "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}}
    res.update(cost=cost, takeover=take)
    d = cost["define"]
    print(f"define latency, {args.rounds} rounds x {args.defines} per deployment (ms):")
    for k in ("alone", "standby"):
        print(f"  {k:<8} p50 {d[k]['p50_ms']:.2f}  p90 {d[k]['p90_ms']:.2f}  p99 {d[k]['p99_ms']:.2f}  (n={d[k]['n']})")
    print(f"  standby / alone p50: {cost['define_p50_ratio']:.2f}")
    u = cost["updates_per_s"]
    print(f"updates/s (one client, {args.updates} one-sample updates then flush, per round; median [min, max]):")
    for k in ("alone", "standby"):
        print(f"  {k:<8} {u[k]['median']:.0f} [{u[k]['min']:.0f}, {u[k]['max']:.0f}]")
    print(f"  standby / alone: {cost['updates_ratio']:.2f}")
    if take:
        t = take["answered_ms"]
        print(f"takeover, {t['runs']} SIGKILLs: first status answered by the standby after {t['median']:.0f} ms median "
              f"[{t['min']:.0f}, {t['max']:.0f}] ({t['each']}); took_over after_ms median "
              f"{take['took_over_after_ms']['median']:.0f} [{take['took_over_after_ms']['min']:.0f}, "
              f"{take['took_over_after_ms']['max']:.0f}]")
    print(f"load average before/after: {load[0]:.2f} / {res['loadavg_after'][0]:.2f} ({res['cpus']} cpus)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
