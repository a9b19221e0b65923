"""Mirror traffic: a partial mirror of one vehicle's path beside a full mirror, in one command.

    python bench/bench_mirror_traffic.py [--frames 10000] [--moving 1000] [--rounds 10] [--runs 3]
                                         [--json out.json] [--quick]

One ``rfm-server`` process on 127.0.0.1 holds a tree of ``--frames`` frames: the default solar
system network, 100 fixed group frames ``gNNN`` under the Earth with fixed children
``gNNN/sNNN`` (from a generated ``--network`` file), and ``--moving`` sampled frames ``mNNNN``
(10 per group) defined and updated by this process's client. Two mirrors in this process follow
the server side by side: a full :class:`~clients.mirror.TreeListener` (the baseline) and a
:class:`~clients.mirror.PartialMirror` of ``m0007`` (path ``m0007 -> g000 -> earth -> sun -> ssb``).
Each run publishes ``--rounds`` one-sample updates of every moving frame, waits until both
mirrors hold the server's last event, and counts what each mirror's subscriber callbacks
received (messages and payload bytes). Then the answers of the two mirrors and the server are
compared bit for bit on the vehicle's path, a widening (a lookup of another vehicle) is timed,
and the in-process lookups/s and memory per frame of both mirrors are measured.

Every wait has a deadline (the bench fails rather than hangs); the server is ended here.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from clients.processes import start_server, write_grid_network  # noqa: E402

GROUPS = 100
FOLLOWED = "m0007"
WAIT_S = 120.0


def network_file(path: Path, frames: int, moving: int) -> int:
    """Write the solar system plus GROUPS groups of fixed frames so that, with ``moving``
    frames defined later, the tree holds at least ``frames`` frames; returns the static count."""
    text = (REPO / "deploy/frames/solar_system.toml").read_text()
    base = sum(line.strip() == "[[frames]]" for line in text.splitlines()) + 1  # + the root
    per_group = max(0, math.ceil((frames - base - GROUPS - moving) / GROUPS))
    write_grid_network(path, GROUPS, per_group, first=1)
    return base + GROUPS * (1 + per_group)


def _rss_kb() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * (os.sysconf("SC_PAGE_SIZE") // 1024)


def _traced(make):
    """(object made, Python bytes it holds after a collection: tracemalloc, RSS kB delta)."""
    gc.collect()
    rss0 = _rss_kb()
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    obj = make()
    gc.collect()
    after = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    return obj, after - before, _rss_kb() - rss0


def _server_last(c, name: str) -> int:
    from rfm_server.protocol import codec

    for reply in c.session.get(f"{c.prefix}/frames/{name}", timeout=10.0):
        return codec.decode(reply.ok.payload.to_bytes(), "frame_definition")["last"]
    raise RuntimeError(f"no snapshot of {name}")


def _wait(pred, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError(f"bench: {what} not reached within {WAIT_S:g} s")
        time.sleep(0.01)  # a poll of in-process counters, not a wait for the network


#: the timed lookups, held by both mirrors: the vehicle's whole path (a sampled link, a fixed
#: one, a Kepler one, a fixed one), and one fixed link
LOOKUPS = {"ssb <- m0007": ("ssb", FOLLOWED), "earth <- g000": ("earth", "g000")}


def _lookups_per_s(mirror, pair: tuple[str, str], n: int, t: float) -> float:
    lk = mirror.lookup
    target, source = pair
    t0 = time.perf_counter()
    for _ in range(n):
        lk(target, source, t)
    return n / (time.perf_counter() - t0)


def tree_memory(n: int) -> dict[str, float]:
    """Bytes per frame of an in-process FrameTree (the mirror's store) of ``n`` frames of each
    kind: fixed, sampled with 1 sample, sampled with 100 samples (tracemalloc)."""
    from rfm_server.frames.tree import FrameTree

    out = {}
    kinds = {
        "fixed": lambda i: {"kind": "fixed", "position": [1e-6 * i, 0.0, 0.0]},
        "sampled_1": lambda i: {"kind": "sampled", "t": [0.0], "position": [[1e-6 * i, 0.0, 0.0]]},
        "sampled_100": lambda i: {"kind": "sampled", "t": [float(k) for k in range(100)],
                                  "position": [[1e-6 * i, 1e-3 * k, 0.0] for k in range(100)]},
    }
    for kind, motion in kinds.items():
        dicts = [{"name": f"f{i}", "parent": "root", "motion": motion(i)} for i in range(n)]

        def make():
            return FrameTree.from_dicts({"name": "root", "length_unit": "m", "time_unit": "s"}, dicts)

        tree, nbytes, _ = _traced(make)
        out[kind] = nbytes / n
        del tree
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000, help="frames in the tree (at least)")
    ap.add_argument("--moving", type=int, default=1_000, help="sampled frames updated every round")
    ap.add_argument("--rounds", type=int, default=10, help="updates per moving frame per run")
    ap.add_argument("--runs", type=int, default=3, help="runs of the update phase")
    ap.add_argument("--lookups", type=int, default=20_000, help="lookups per timing of a mirror")
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--quick", action="store_true", help="2,000 frames, 200 moving, 3 rounds, 1 run")
    a = ap.parse_args()
    if a.quick:
        a.frames, a.moving, a.rounds, a.runs, a.lookups = 2_000, 200, 3, 1, 5_000
    if a.moving < 8 or a.moving > a.frames or a.rounds < 1 or a.runs < 1:
        print("bench: need 8 <= --moving <= --frames, --rounds >= 1 and --runs >= 1", file=sys.stderr)
        return 2

    from clients import connect
    from clients.mirror import PartialMirror, TreeListener

    fig: dict = {"machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                             "load_before": os.getloadavg()},
                 "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "args": vars(a) | {"json": str(a.json)}}
    with tempfile.TemporaryDirectory(prefix="bench-mirror-") as tmp:
        net = Path(tmp) / "grid.toml"
        static = network_file(net, a.frames, a.moving)
        t_start = time.perf_counter()
        srv = start_server("--network", str(net), "--max-samples", "1000", log_path=Path(tmp) / "server.log",
                           timeout_s=120.0)
        try:
            with connect(srv.endpoint, client_id="bench-mirror", wait_s=30.0) as c:
                movers = [f"m{i:04d}" for i in range(a.moving)]
                t0 = time.perf_counter()
                for i, m in enumerate(movers):
                    c.define(m, f"g{i % GROUPS:03d}", {"kind": "sampled", "t": [0.0],
                                                       "position": [[1e-7 * i, 0.0, 0.0]]})
                fig["define_s"] = time.perf_counter() - t0
                fig["server_start_s"] = t0 - t_start
                total = static + a.moving
                full, full_bytes, full_rss = _traced(lambda: TreeListener(c))
                part, part_bytes, part_rss = _traced(lambda: PartialMirror(c, [FOLLOWED]))
                try:
                    assert len(full.frames()) == total, (len(full.frames()), total)
                    held = part.frames()
                    fig["tree"] = {"frames": total, "static": static, "moving": a.moving,
                                   "partial_holds": held, "partial_subscriptions": part.subscriptions}
                    runs = []
                    k = 0
                    for _ in range(a.runs):
                        e0, b0 = part.received_events, part.received_bytes
                        f0, fb0 = full.received_events, full.received_bytes
                        t0 = time.perf_counter()
                        for _r in range(a.rounds):
                            k += 1
                            for i, m in enumerate(movers):
                                c.update(m, [float(k)], [[1e-7 * i + 1e-9 * k, 0.0, 0.0]])
                        c.flush(timeout_s=WAIT_S)
                        seq = c.request("sync", {"v": 1, "seq": 0})["seq"]
                        _wait(lambda: full.last_seq >= seq, "the full mirror at the server's seq")
                        want = _server_last(c, FOLLOWED)
                        _wait(lambda: part.frame_seq.get(FOLLOWED) == want, "the partial mirror at m0007's last event")
                        dt = time.perf_counter() - t0
                        r = {"updates": a.rounds * a.moving, "seconds": dt,
                             "full_messages": full.received_events - f0, "full_bytes": full.received_bytes - fb0,
                             "partial_messages": part.received_events - e0,
                             "partial_bytes": part.received_bytes - b0}
                        r["messages_ratio"] = r["partial_messages"] / r["full_messages"]
                        r["bytes_ratio"] = r["partial_bytes"] / r["full_bytes"]
                        runs.append(r)
                        print(f"run {len(runs)}: {r['updates']} updates in {dt:.2f} s; full mirror "
                              f"{r['full_messages']} msgs / {r['full_bytes']} B, partial {r['partial_messages']} msgs / "
                              f"{r['partial_bytes']} B; ratio {100 * r['messages_ratio']:.3f} % msgs, "
                              f"{100 * r['bytes_ratio']:.3f} % bytes", flush=True)
                    fig["runs"] = runs
                    # the same answers: the partial mirror, the full mirror, the server, bit for bit
                    ts = np.linspace(0.0, float(k), 25)
                    diff = 0
                    for t in ts:
                        for order in (1, 2, 3):
                            ref = c.lookup("ssb", FOLLOWED, float(t), order).transform
                            for m in (part, full):
                                T = m.lookup("ssb", FOLLOWED, float(t), order).transform
                                diff += T.matrix.tobytes() != ref.matrix.tobytes() or \
                                    T.offset.tobytes() != ref.offset.tobytes()
                    fig["bit_identical"] = {"lookups_compared": 2 * 3 * len(ts), "differing": int(diff)}
                    # widening: a lookup of a vehicle the partial mirror does not hold
                    other = movers[len(movers) // 2 + 3]
                    t0 = time.perf_counter()
                    part.lookup(other, FOLLOWED, 1.0)
                    fig["widening_first_lookup_ms"] = (time.perf_counter() - t0) * 1e3
                    fig["partial_holds_after_widening"] = len(part.frames())
                    part.unfollow([other])
                    # lookups/s in process, interleaved, 5 timings each
                    lps = {(m, p): [] for m in ("full", "partial") for p in LOOKUPS}
                    for _ in range(5):
                        for p, pair in LOOKUPS.items():
                            lps[("full", p)].append(_lookups_per_s(full, pair, a.lookups, 0.5))
                            lps[("partial", p)].append(_lookups_per_s(part, pair, a.lookups, 0.5))
                    fig["lookups_per_s"] = {f"{m}: {p}": {"median": statistics.median(v), "min": min(v), "max": max(v)}
                                            for (m, p), v in lps.items()}
                    fig["memory"] = {
                        "full_mirror_bytes_per_frame": full_bytes / total, "full_mirror_rss_kb": full_rss,
                        "partial_mirror_bytes": part_bytes, "partial_mirror_frames": len(held),
                        "partial_mirror_rss_kb": part_rss,
                    }
                finally:
                    part.close()
                    full.close()
        finally:
            srv.kill()
    fig["memory"]["tree_bytes_per_frame"] = tree_memory(2_000)
    fig["machine"]["load_after"] = os.getloadavg()
    ratios_m = [r["messages_ratio"] for r in fig["runs"]]
    ratios_b = [r["bytes_ratio"] for r in fig["runs"]]
    mem = fig["memory"]
    print(f"tree: {fig['tree']['frames']} frames ({a.moving} moving); partial mirror of {FOLLOWED} holds "
          f"{len(fig['tree']['partial_holds'])} ({fig['tree']['partial_subscriptions']} subscriptions)")
    print(f"traffic ratio partial/full over {a.runs} runs: messages {100 * min(ratios_m):.3f}-{100 * max(ratios_m):.3f} %, "
          f"bytes {100 * min(ratios_b):.3f}-{100 * max(ratios_b):.3f} % (check: <= 1 %)")
    print(f"bit-identical: {fig['bit_identical']['differing']} of {fig['bit_identical']['lookups_compared']} differ")
    print(f"widening (first lookup of another vehicle): {fig['widening_first_lookup_ms']:.2f} ms")
    for what, v in fig["lookups_per_s"].items():
        print(f"lookups/s {what} (median, min-max of 5): {v['median']:,.0f} ({v['min']:,.0f}-{v['max']:,.0f})")
    tb = mem["tree_bytes_per_frame"]
    print(f"memory: full mirror {mem['full_mirror_bytes_per_frame']:,.0f} B/frame (tracemalloc; RSS +{mem['full_mirror_rss_kb']:,} kB); "
          f"partial mirror {mem['partial_mirror_bytes']:,} B for {mem['partial_mirror_frames']} frames; "
          f"tree alone: fixed {tb['fixed']:,.0f}, sampled 1 sample {tb['sampled_1']:,.0f}, "
          f"100 samples {tb['sampled_100']:,.0f} B/frame")
    print(f"load average before {fig['machine']['load_before']}, after {fig['machine']['load_after']}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(fig, indent=1, default=float))
    ok = max(ratios_m) <= 0.01 and max(ratios_b) <= 0.01 and fig["bit_identical"]["differing"] == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
