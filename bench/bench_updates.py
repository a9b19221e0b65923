"""Sustained frame updates per second: RFM beside bare zenoh pub/sub of the same payloads.

    python bench/bench_updates.py [--publishers 3] [--updates 30000] [--frames 20] [--batch 64]
                                  [--samples 1] [--rounds 3] [--json out.json]
                                  [--modes rfm-batch,rfm-single,bare-batch,bare-single]

Processes (all on 127.0.0.1, free ports, every process ended here): ``--publishers`` publisher
processes and one subscriber process, zenoh clients connected to a listening peer, which is
the ``rfm-server`` process (RFM modes) or a bare zenoh relay process (bare modes) standing where
the server stands. Each publisher sends ``--updates`` frame updates over ``--frames`` frames of
its own, round robin, sample times increasing per frame, as fast as it can. A frame update is
one sample of one frame (a frame's state at one time); ``--samples`` of them of one frame travel
together (one entry of a batch, one ``update`` call, one event), so a round has
``updates / samples`` entries per publisher:

- ``rfm-batch``: ``RfmClient.update_many`` with ``--batch`` items per call (one
  ``frame_update_batch`` message each; the items of one frame in a call merged into one entry
  unless ``--no-merge``), then ``flush``; the server applies them and publishes one ``updated``
  event per entry on ``P/frames/<name>``;
- ``rfm-single``: ``RfmClient.update``, one message per frame update;
- ``bare-batch``: the same ``frame_update_batch`` bytes (encoded by the publisher exactly as the
  library would) put on ``bench/upd/in/<publisher>``; the relay re-puts each message on
  ``bench/upd/out/<publisher>``;
- ``bare-single``: one message per frame update, of the size of RFM's ``updated`` event, through
  the relay.

The subscriber receives everything (``P/frames/**``, or ``bench/upd/out/**``) and checks, per
frame, that every update arrived once and in order (RFM: the sample times of each frame's
events; bare: a per-publisher sequence number); the rate is the frame updates received divided
by the time from the first to the last one. Puts are reliable with blocking congestion control
everywhere (as the server's events), and every publisher keeps its session open until the
subscriber has everything (a closing zenoh session drops what it has not sent), so nothing is
dropped by design on any route; the subscriber counts it if something is. Modes alternate round by round, so all see the same
machine state; report the ratios and their range across rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from clients.processes import Child, child_env, free_port, start_server  # noqa: E402
from bench._common import run_child_role, word_flag, word_list, zconf  # noqa: E402

MODES = ("rfm-batch", "rfm-single", "bare-batch", "bare-single")


def run_relay(port: int) -> None:
    """A bare zenoh peer where the server stands: every message on bench/upd/in/<p> put again on
    bench/upd/out/<p> (reliable, blocking congestion control)."""
    import zenoh

    with zenoh.open(zconf(port, listen=True)) as s:
        pubs: dict[str, object] = {}

        def relay(sample) -> None:
            k = str(sample.key_expr).rsplit("/", 1)[-1]
            pub = pubs.get(k)
            if pub is None:
                pub = pubs[k] = s.declare_publisher(f"bench/upd/out/{k}", congestion_control=zenoh.CongestionControl.BLOCK,
                                                    reliability=zenoh.Reliability.RELIABLE)
            pub.put(sample.payload.to_bytes())  # type: ignore[attr-defined]

        sub = s.declare_subscriber("bench/upd/in/*", relay)
        print(json.dumps({"ready": "relay"}), flush=True)
        sys.stdin.readline()
        sub.undeclare()


def _names(tag: str, frames: int) -> list[str]:
    return [f"{tag}-f{j}" for j in range(frames)]


def _times(i: int, frames: int, per: int) -> np.ndarray:
    """The sample times of entry ``i`` (frame ``i % frames``, its ``i // frames``-th entry)."""
    j = i // frames
    return np.arange(j * per + 1, j * per + per + 1, dtype=np.float64)


def run_publisher(mode: str, endpoint: str, tag: str, updates: int, frames: int, batch: int, per: int,
                  merge: bool) -> None:
    """Send ``updates`` frame updates (``updates // per`` entries of ``per`` samples) over
    ``frames`` frames; print the time it took."""
    import zenoh

    from clients.client import batch_entries, connect
    from rfm_server.protocol import codec

    names = _names(tag, frames)
    pos = np.zeros((per, 3))
    entries = updates // per
    if mode.startswith("rfm"):
        with connect(endpoint, client_id=tag, wait_s=20.0) as rfm:
            for n in names:
                rfm.define(n, "ssb", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]],
                                      "max_samples": 1000})
            rfm.batch_max = batch
            print(json.dumps({"ready": tag}), flush=True)
            sys.stdin.readline()
            t0 = time.monotonic()
            if mode == "rfm-batch":
                k = 0
                while k < entries:
                    m = min(batch, entries - k)
                    rfm.update_many([(names[(k + i) % frames], _times(k + i, frames, per), pos) for i in range(m)],
                                    merge=merge)
                    k += m
            else:
                for k in range(entries):
                    rfm.update(names[k % frames], _times(k, frames, per), pos)
            t_sent = time.monotonic()
            flow = rfm.flush(60.0)
            t1 = time.monotonic()
            print(json.dumps({"sent_s": t_sent - t0, "flushed_s": t1 - t0, "flow": flow,
                              "refusals": rfm.refusal_count}), flush=True)
            sys.stdin.readline()  # "end": the subscriber has everything
        return
    port = int(endpoint.rsplit(":", 1)[1])
    with zenoh.open(zconf(port, listen=False)) as s:
        pub = s.declare_publisher(f"bench/upd/in/{tag}", congestion_control=zenoh.CongestionControl.BLOCK,
                                  reliability=zenoh.Reliability.RELIABLE)
        session = "0" * 32
        if mode == "bare-batch":
            # the very bytes update_many would put: built (and encoded) in the timed loop as it does
            print(json.dumps({"ready": tag}), flush=True)
            sys.stdin.readline()
            t0 = time.monotonic()
            k, seq = 0, 0
            while k < entries:
                m = min(batch, entries - k)
                ups = batch_entries([(names[(k + i) % frames], _times(k + i, frames, per), pos) for i in range(m)],
                                    merge)
                for j in range(0, len(ups), batch):
                    seq += 1
                    pub.put(codec.encode({"v": 1, "client_id": tag, "session": session, "seq": seq,
                                          "updates": ups[j:j + batch], "sent": time.time()}))
                k += m
        else:
            # one message per frame update, of the size of RFM's updated event
            ev = {"v": 1, "event": "updated", "name": names[0], "seq": 123456, "server_id": "0123456789ab",
                  "topology_version": 12, "samples": {"t": _times(0, 1, per), "position": pos}, "stale": False,
                  "received": time.time(), "sent": time.time()}
            pad = bytes(max(len(codec.encode(ev)) - 8, 0))
            print(json.dumps({"ready": tag}), flush=True)
            sys.stdin.readline()
            t0 = time.monotonic()
            for k in range(entries):
                pub.put(struct.pack("<q", k) + pad)
        t_sent = time.monotonic()
        print(json.dumps({"sent_s": t_sent - t0, "flushed_s": t_sent - t0}), flush=True)
        # a closing session drops what it has not sent yet: closed only once the subscriber has all
        sys.stdin.readline()
        pub.undeclare()


def run_subscriber(mode: str, endpoint: str, tags: list[str], updates: int, frames: int, per: int) -> None:
    """Receive every frame update of the round; check once and in order per frame; print counts."""
    import msgpack
    import zenoh

    expected = len(tags) * updates
    frames_of = {n: tag for tag in tags for n in _names(tag, frames)}
    last: dict[str, float] = {}
    count = [0, 0, 0, 0]  # frame updates received, out of order or repeated, foreign, messages
    times = [0.0, 0.0]
    done = threading.Event()
    lock = threading.Lock()

    def _arrived(now: float, n: int) -> None:
        """Count ``n`` updates arrived in one message at ``now`` (caller holds ``lock``)."""
        if count[0] == 0:
            times[0] = now
        count[0] += n
        count[3] += 1
        times[1] = now
        if count[0] >= expected:
            done.set()

    def on_event(sample) -> None:
        now = time.monotonic()
        ev = msgpack.unpackb(sample.payload.to_bytes())
        s = ev.get("samples")
        name = ev.get("name")
        if s is None or name not in frames_of:
            return
        ts = np.frombuffer(s["t"]["data"], dtype="<f8")
        with lock:
            prev = last.get(name, 0.0)
            if ts[0] <= prev or np.any(np.diff(ts) <= 0):
                count[1] += 1
            last[name] = float(ts[-1])
            _arrived(now, len(ts))

    def on_bare_batch(sample) -> None:
        now = time.monotonic()
        msg = msgpack.unpackb(sample.payload.to_bytes())
        tag = str(sample.key_expr).rsplit("/", 1)[-1]
        with lock:
            prev = last.get(tag, 0.0)
            if msg["seq"] != prev + 1:
                count[1] += 1
            last[tag] = msg["seq"]
            _arrived(now, sum(np.frombuffer(u["samples"]["t"]["data"], dtype="<f8").size for u in msg["updates"]))

    def on_bare_single(sample) -> None:
        now = time.monotonic()
        k = struct.unpack_from("<q", sample.payload.to_bytes())[0]
        tag = str(sample.key_expr).rsplit("/", 1)[-1]
        with lock:
            prev = last.get(tag, -1)
            if k != prev + 1:
                count[1] += 1
            last[tag] = k
            _arrived(now, per)

    port = int(endpoint.rsplit(":", 1)[1])
    with zenoh.open(zconf(port, listen=False)) as s:
        if mode.startswith("rfm"):
            sub = s.declare_subscriber("rfm/frames/**", on_event)
        else:
            sub = s.declare_subscriber("bench/upd/out/*", on_bare_batch if mode == "bare-batch" else on_bare_single)
        print(json.dumps({"ready": "subscriber"}), flush=True)
        sys.stdin.readline()  # "go": the publishers start now
        finished = done.wait(float(sys.stdin.readline() or 120.0))
        sub.undeclare()
        with lock:
            out = {"received": count[0], "expected": expected, "out_of_order": count[1], "finished": finished,
                   "messages": count[3],
                   "span_s": times[1] - times[0]}
            if mode.startswith("rfm"):
                # every frame's last sample time: its entries times the samples per entry
                entries = updates // per
                out["frames_complete"] = sum(1 for n in frames_of if last.get(n) == float(per * (
                    entries // frames + (1 if int(n.rsplit("-f", 1)[1]) < entries % frames else 0))))
                out["frames"] = len(frames_of)
        print(json.dumps(out), flush=True)


def one_round(mode: str, rnd: int, a: argparse.Namespace, logs: Path) -> dict:
    env = child_env()
    me = [sys.executable, str(Path(__file__).resolve())]
    kids: list[Child] = []
    srv = None
    try:
        if mode.startswith("rfm"):
            extra = () if a.coalesce_ms is None else ("--update-coalesce-ms", f"{a.coalesce_ms:g}")
            srv = start_server(*extra, log_path=logs / f"server-{mode}-{rnd}.log")
            endpoint = srv.endpoint
        else:
            port = free_port()
            relay = Child("relay", me + ["--relay", str(port)], logs / f"relay-{rnd}.log", env=env, stdin=True,
                          split_stderr=True)
            kids.append(relay)
            relay.wait_line('"ready"', 20.0)
            endpoint = f"tcp/127.0.0.1:{port}"
        tags = [f"bp{rnd}-{i}" for i in range(a.publishers)]
        sub = Child("subscriber", me + ["--subscriber", mode, endpoint, ",".join(tags), str(a.updates), str(a.frames),
                                        str(a.samples)],
                    logs / f"sub-{mode}-{rnd}.log", env=env, stdin=True, split_stderr=True)
        kids.append(sub)
        sub.wait_line('"ready"', 30.0)
        sub.read_line(5.0)
        pubs = []
        for tag in tags:
            p = Child(tag, me + ["--publisher", mode, endpoint, tag, str(a.updates), str(a.frames), str(a.batch),
                                 str(a.samples), str(int(a.merge))],
                      logs / f"{tag}-{mode}.log", env=env, stdin=True, split_stderr=True)
            kids.append(p)
            pubs.append(p)
        for p in pubs:
            p.wait_line('"ready"', 60.0)
            p.read_line(5.0)
        sub.send("go")
        sub.send(str(a.timeout))
        for p in pubs:
            p.send("go")
        sent = [json.loads(p.read_line(a.timeout + 60.0)) for p in pubs]
        seen = json.loads(sub.read_line(a.timeout + 30.0))
        for p in pubs:
            p.send("end")
        if mode.startswith("bare"):
            kids[0].send("end")
        for k in kids:
            k.wait(30.0)
    finally:
        for k in kids:
            k.stop()
        if srv is not None:
            srv.terminate()
    out = {"mode": mode, "round": rnd + 1, **seen,
           "rate_per_s": round(seen["received"] / seen["span_s"]) if seen["span_s"] > 0 else None,
           "publisher_s": [round(x["flushed_s"], 3) for x in sent],
           "lost": seen["expected"] - seen["received"]}
    if mode.startswith("rfm"):
        out["applied"] = sum(x["flow"]["applied"] for x in sent)
        out["refused"] = sum(x["flow"]["refused"] for x in sent)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description="sustained frame updates per second, RFM vs bare zenoh")
    ap.add_argument("--publishers", type=int, default=3)
    ap.add_argument("--updates", type=int, default=30000, help="frame updates per publisher per round")
    ap.add_argument("--frames", type=int, default=20, help="frames per publisher")
    ap.add_argument("--batch", type=int, default=64, help="entries per batch message")
    ap.add_argument("--samples", type=int, default=1, help="samples of one frame per entry (per update() call)")
    ap.add_argument("--no-merge", dest="merge", action="store_false",
                    help="batch modes: one entry per item (update_many(..., merge=False)); by default the items "
                         "of one frame in a call are one entry")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--coalesce-ms", type=float, default=None,
                    help="the server's --update-coalesce-ms (default: the server's own default)")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--timeout", type=float, default=60.0, help="most seconds a round's subscriber waits")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--relay", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--publisher", nargs=8, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--subscriber", nargs=6, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if run_child_role(a, {"relay": (run_relay, (int,)),
                          "publisher": (run_publisher, (str, str, str, int, int, int, int, word_flag)),
                          "subscriber": (run_subscriber, (str, str, word_list, int, int, int))}):
        return 0
    if a.samples < 1 or a.updates % a.samples:
        ap.error(f"--updates ({a.updates}) must be a multiple of --samples ({a.samples})")
    modes = [m for m in a.modes.split(",") if m]
    bad = [m for m in modes if m not in MODES]
    if bad:
        ap.error(f"unknown mode(s) {bad}; choose from {', '.join(MODES)}")
    rows = []
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory(prefix="rfm-updates-") as tmp:
        for rnd in range(a.rounds):
            for mode in modes:
                r = one_round(mode, rnd, a, Path(tmp))
                rows.append(r)
                extra = f", applied {r['applied']}, refused {r['refused']}" if "applied" in r else ""
                print(f"round {rnd + 1} {mode:11s}: {r['rate_per_s']} frame updates/s received "
                      f"({r['received']}/{r['expected']} in {r['messages']} messages, lost {r['lost']}, "
                      f"out of order {r['out_of_order']}"
                      f"{extra}; publishers done in {r['publisher_s']} s)", flush=True)
            load.append(os.getloadavg()[0])
    summary: dict = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": f"{platform.machine()}, "
        f"{os.cpu_count()} cores, {platform.platform()}", "python": platform.python_version(),
        "publishers": a.publishers, "updates": a.updates, "frames": a.frames, "batch": a.batch,
        "samples_per_entry": a.samples, "merge": a.merge, "coalesce_ms": a.coalesce_ms,
        "load_1min": [round(x, 2) for x in load], "rounds": rows,
    }
    for m in modes:
        rates = [r["rate_per_s"] for r in rows if r["mode"] == m]
        summary[m] = {"rate_range": [min(rates), max(rates)],
                      "lost": sum(r["lost"] for r in rows if r["mode"] == m),
                      "out_of_order": sum(r["out_of_order"] for r in rows if r["mode"] == m)}
        print(f"{m:11s}: {min(rates)}-{max(rates)} frame updates/s, lost {summary[m]['lost']}, "
              f"out of order {summary[m]['out_of_order']}")
    for rfm, bare in (("rfm-batch", "bare-batch"), ("rfm-single", "bare-single"), ("rfm-batch", "rfm-single")):
        if rfm in modes and bare in modes:
            ratios = [r["rate_per_s"] / b["rate_per_s"] for r, b in
                      zip([x for x in rows if x["mode"] == rfm], [x for x in rows if x["mode"] == bare])]
            summary[f"{rfm}/{bare}"] = [round(min(ratios), 2), round(max(ratios), 2)]
            print(f"{rfm} / {bare}: {min(ratios):.2f}-{max(ratios):.2f} (per round)")
    print(f"load average (1 min) before and after each round: {summary['load_1min']}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
