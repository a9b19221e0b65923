"""Publish-to-monitor latency: RFM beside bare zenoh pub/sub on the same route, in one command.

    python bench/bench_latency.py [--samples 2000] [--runs 3] [--period-ms 3] [--json out.json]

Route and processes (all on 127.0.0.1, free ports, every process ended here):

    owner process  --update-->  rfm-server process  --frame event-->  monitor process
    (RfmClient.update)          (applies, re-publishes)                (TreeListener sees it)

    owner process  --put------>  relay process       --put--------->  monitor process
    (bare: a zenoh session)     (bare zenoh peer: subscribes,          (bare subscriber
                                 re-publishes the bytes)                callback)

    owner process  --put------>  relay process       --put--------->  monitor process
    (codec floor: the update    (decodes it with RFM's codec, encodes  (decodes the event with
     message as update() builds  the event the server would publish,    the codec, adds its sample
     it, encoded by the codec)   puts it)                               to a FrameTree)

    owner process  --put------>  relay process       ------------->  monitor process
    (bare direct: raw bytes)    (zenoh routing only: no subscriber)   (bare subscriber callback)

    owner process  --put------>  relay process       ------------->  monitor process
    (codec direct: the update   (zenoh routing only)                  (reads the update by its byte
     message, joined by its                                             layout, as a direct mirror
     byte layout as update()                                            does, appends its sample to a
     joins it)                                                          FrameTree)

    owner process  --put------>  rfm-server process  ------------->  monitor process
    (bare server: raw bytes     (zenoh routing only, by the server's  (bare subscriber callback)
     of update()'s size)         own zenoh: the route of the direct
                                 mirror's samples)

    bare session: as bare server, by the RFM clients' own sessions (the owner's RfmClient.session
    publishes, the monitor's RfmClient.session subscribes: the very sessions of the RFM route);
    bare wildcard: the same, the monitor's subscriber a wildcard of the direct mirror's shape
    (``bench/lat/wild$*/**`` as ``P/update$*/**``), so the two give what such a subscriber costs;
    bare relay wildcard: bare direct, the relay holding (never reading) a wildcard channel subscriber
    of the key, as the server holds ``P/update$*/**``: what that costs the route passing through

The direct mirror (``--mirror direct``, the default, as the monitor and display programs run)
takes the owner's update from the server's zenoh routing, with the server as one more
subscriber that checks, persists and publishes it: its route is the bare server route's, the
baseline to divide it by. The relay's direct route is the same shape through a process that
does nothing else; the events mirror's route (``--mirror events``) has a Python process between
owner and monitor, like the bare route.

The owner and monitor processes hold every route (an RfmClient and bare zenoh sessions, client
mode, connected to the server or to the relay, which are peers listening like the server
does); samples take the routes in turn at a fixed period (``--period-ms`` is the time between
two samples of one route), one sample of each per round, in an order drawn for each round from
``random.Random(seed + run)`` (``--seed``), so that no route always follows the same one (whose
work at the receivers it would meet) and all see the same load; ``--order rotating`` keeps one
order, rotated by one each round. The bare payloads have
the size of update()'s message. The codec floor is the work RFM's wire
format needs at each Python hop with no protocol around it (no ownership, flow control,
sequence checks, acknowledgements or persistence): what any design that decodes, checks and
re-encodes these messages in Python on this route would pay at least. Latency is the monitor's
arrival time minus the owner's send time, both CLOCK_MONOTONIC (one clock for every process on a
machine). bare zenoh's is the subscriber callback; the floor's, when its tree holds the sample.
RFM's arrival is when the monitor's mirror holds the sample (a ``TreeListener`` subclass notes
the time when it applies the server's event, or a direct update, under the mirror's lock; every
lookup from then on sees the sample), and also
reported: when a thread blocked in ``TreeListener.wait_for`` has woken. The first 10 % of each
run are a warm-up, dropped. ``--breakdown`` also times the RFM route's stages, sample by sample:
the owner's ``update()`` until it calls its publisher's put, the put until the mirror's zenoh
callback is entered (zenoh alone, as on the bare server route), and the mirror's work from
there until it holds the sample.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from clients.processes import Child, child_env, free_port, start_server  # noqa: E402
from bench._common import zconf  # noqa: E402

NAME = "latprobe"
#: the routes (the owner sends one sample of each per round, in an order drawn for the round
#: from a seeded generator, or this order rotated by one each round: ``--order``)
ROUTES = ("rfm", "bare", "codec", "bare_direct", "codec_direct", "bare_server", "bare_session", "bare_wildcard",
          "bare_relay_wild")


def _until_matched(pubs: list[Any], timeout_s: float) -> None:
    """Wait until zenoh knows a subscriber for each publisher (its matching status): a client
    session drops a put for which it knows none yet, and the monitor's subscribers are
    declared just before the run starts. SystemExit naming the keys still unmatched at the
    deadline."""
    changed = threading.Event()
    listeners = [p.declare_matching_listener(lambda status: changed.set()) for p in pubs]
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            changed.clear()
            waiting = [str(p.key_expr) for p in pubs if not p.matching_status.matching]
            if not waiting:
                return
            if not changed.wait(max(deadline - time.monotonic(), 0.0)):
                raise SystemExit(f"no subscriber known for {', '.join(waiting)} after {timeout_s:g} s")
    finally:
        for m in listeners:
            m.undeclare()


def _port(endpoint: str) -> int:
    """The port of a ``tcp/127.0.0.1:PORT`` endpoint."""
    return int(endpoint.rsplit(":", 1)[1])


def run_relay(port: int) -> None:
    """Bare zenoh peer standing where the server stands: every sample on bench/lat/in is put again
    on bench/lat/out (reliable, blocking congestion control, as the server's events); every update
    on bench/lat/codec-in is decoded by RFM's codec and the event the server would publish for it
    encoded and put on bench/lat/codec-out (the codec floor)."""
    import zenoh

    from rfm_server.protocol import codec

    block, reliable = zenoh.CongestionControl.BLOCK, zenoh.Reliability.RELIABLE
    seq = [0]
    server_id = os.urandom(16).hex()

    with zenoh.open(zconf(port, listen=True)) as s:
        pub = s.declare_publisher("bench/lat/out", congestion_control=block, reliability=reliable)
        cpub = s.declare_publisher("bench/lat/codec-out", congestion_control=block, reliability=reliable)

        def on_codec(sample) -> None:
            msg = codec.decode(sample.payload.to_bytes(), "frame_update")
            seq[0] += 1
            ev = {"v": 1, "event": "updated", "name": msg["name"], "seq": seq[0], "server_id": server_id,
                  "topology_version": 1, "prev": seq[0] - 1, "samples": msg["samples"], "stale": False,
                  "received": time.time(), "sent": msg["sent"]}
            cpub.put(codec.encode(ev))

        subs = [s.declare_subscriber("bench/lat/in", lambda sample: pub.put(sample.payload.to_bytes())),
                s.declare_subscriber("bench/lat/codec-in", on_codec),
                # the server's own update subscriber's shape: a wildcard channel (a ring: never full), never read here
                s.declare_subscriber("bench/lat/relaywild$*/**", zenoh.handlers.RingChannel(1024))]
        print(json.dumps({"ready": "relay"}), flush=True)
        sys.stdin.readline()
        for d in subs + [pub, cpub]:
            d.undeclare()


def run_owner(endpoint: str, relay_port: int, samples: int, period_s: float, breakdown: bool = False,
              seed: int | None = 0) -> None:
    import zenoh

    from clients.client import connect
    from rfm_server.protocol import codec

    with connect(endpoint, wait_s=20.0) as rfm, zenoh.open(zconf(relay_port, listen=False)) as bare, \
            zenoh.open(zconf(_port(endpoint), listen=False)) as at_server:
        rfm.define(NAME, "ssb", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]], "max_samples": 1000})
        block, reliable = zenoh.CongestionControl.BLOCK, zenoh.Reliability.RELIABLE
        spub = at_server.declare_publisher("bench/lat/server", congestion_control=block, reliability=reliable)
        sesspub = rfm.session.declare_publisher("bench/lat/session", congestion_control=block, reliability=reliable)
        wildpub = rfm.session.declare_publisher(f"bench/lat/wild/{rfm.client_id}/{NAME}", congestion_control=block,
                                                reliability=reliable)
        pub = bare.declare_publisher("bench/lat/in", congestion_control=block, reliability=reliable)
        cpub = bare.declare_publisher("bench/lat/codec-in", congestion_control=block, reliability=reliable)
        dpub = bare.declare_publisher("bench/lat/direct", congestion_control=block, reliability=reliable)
        cdpub = bare.declare_publisher("bench/lat/codec-direct", congestion_control=block, reliability=reliable)
        rwpub = bare.declare_publisher("bench/lat/relaywild/x", congestion_control=block, reliability=reliable)
        size = len(codec.encode({"v": 1, "name": NAME, "client_id": rfm.client_id, "session": rfm.session_id,
                                 "seq": samples, "samples": {"t": np.array([1.0]), "position": np.zeros((1, 3))},
                                 "sent": time.time()}))  # the size of update()'s message, byte for byte
        print(json.dumps({"ready": "owner", "payload_bytes": size}), flush=True)
        sys.stdin.readline()
        pos = np.zeros((1, 3))
        sent: dict[str, list[float]] = {r: [] for r in ROUTES}
        call: dict[str, list[float]] = {r: [] for r in ROUTES}
        rng = random.Random(seed)
        pad = bytes(max(size - 8, 0))

        def update_bytes(k: int) -> bytes:  # the message update() builds, encoded by the codec
            return codec.encode({"v": 1, "name": NAME, "client_id": rfm.client_id, "session": rfm.session_id,
                                 "seq": k, "sent": time.time(),
                                 "samples": {"t": np.atleast_1d(np.asarray(float(k), dtype=np.float64)),
                                             "position": np.atleast_2d(np.asarray(pos, dtype=np.float64))}})

        form = codec.OneSampleUpdate(NAME, rfm.client_id, rfm.session_id, True)
        put_at: list[float] = []  # (breakdown) when update() calls its publisher's put
        if breakdown:
            class TimedPublisher:  # the frame's publisher, noting the time of each put
                def __init__(self, pub):
                    self.pub = pub

                def put(self, raw):
                    put_at.append(time.monotonic())
                    self.pub.put(raw)

                def undeclare(self):
                    self.pub.undeclare()

            rfm._publishers[NAME] = TimedPublisher(rfm._publisher(NAME))

        def one_sample_bytes(k: int) -> bytes:  # the same message joined by its byte layout, as update() does
            t_data, p_data = codec.one_sample_bytes(float(k), pos)
            return form.encode(k, t_data, p_data, time.time())

        send = {"rfm": lambda k: rfm.update(NAME, float(k), pos),
                "bare": lambda k: pub.put(k.to_bytes(8, "little") + pad),
                "codec": lambda k: cpub.put(update_bytes(k)),
                "bare_direct": lambda k: dpub.put(k.to_bytes(8, "little") + pad),
                "codec_direct": lambda k: cdpub.put(one_sample_bytes(k)),
                "bare_server": lambda k: spub.put(k.to_bytes(8, "little") + pad),
                "bare_session": lambda k: sesspub.put(k.to_bytes(8, "little") + pad),
                "bare_wildcard": lambda k: wildpub.put(k.to_bytes(8, "little") + pad),
                "bare_relay_wild": lambda k: rwpub.put(k.to_bytes(8, "little") + pad)}
        _until_matched([pub, cpub, dpub, cdpub, spub, sesspub, wildpub, rwpub], 20.0)
        next_t = time.monotonic()
        n = len(ROUTES)
        for k in range(1, samples + 1):
            # the round's order: drawn (no route always follows the same one, whose work at the
            # receivers it would meet), or rotated (each route always follows the same one)
            for route in rng.sample(ROUTES, n) if seed is not None else ROUTES[k % n:] + ROUTES[:k % n]:
                next_t += period_s / n
                delay = next_t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)  # the send rate, not a wait for the network
                t0 = time.monotonic()
                send[route](k)
                call[route].append(time.monotonic() - t0)
                sent[route].append(t0)
        rfm.flush(10.0)
        for d in (pub, cpub, dpub, cdpub, spub, sesspub, wildpub, rwpub):
            d.undeclare()
        print(json.dumps({"sent": sent, "call": call, "put_at": put_at}), flush=True)


def run_monitor(endpoint: str, relay_port: int, samples: int, breakdown: bool, direct: bool) -> None:
    import zenoh

    from clients.client import connect
    from clients.mirror import TreeListener

    from rfm_server.frames.tree import FrameTree
    from rfm_server.protocol import codec

    seen_bare = [0.0] * (samples + 1)
    seen_codec = [0.0] * (samples + 1)  # the floor's tree holds the sample
    seen_direct = [0.0] * (samples + 1)
    seen_codec_direct = [0.0] * (samples + 1)  # the direct floor's tree holds the sample
    floor_direct = FrameTree("ssb")
    floor = FrameTree("ssb")
    floor.add_from_dict({"name": NAME, "parent": "ssb",
                         "motion": {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]], "max_samples": 1000}})
    floor_direct.add_from_dict({"name": NAME, "parent": "ssb",
                                "motion": {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]],
                                           "max_samples": 1000}})
    floor_lock = threading.Lock()
    seen_rfm = [0.0] * (samples + 1)  # the mirror holds the sample (any lookup sees it from then on)
    woke_rfm = [0.0] * (samples + 1)  # a thread waiting on the mirror (wait_for) has woken
    bare_done = threading.Event()

    def raw_handler(seen: list[float], done: threading.Event):
        """A bare route's callback: the sample's number (its first 8 bytes) seen now."""
        def on_sample(sample):
            now = time.monotonic()
            k = int.from_bytes(sample.payload.to_bytes()[:8], "little")
            if 0 < k <= samples:
                seen[k] = now
                if k == samples:
                    done.set()
        return on_sample

    def floor_handler(schema: str, tree: FrameTree, seen: list[float], done: threading.Event):
        """A codec floor's callback: the message decoded (``schema``), its sample added to
        ``tree``, then seen."""
        def on_sample(sample):
            msg = codec.decode(sample.payload.to_bytes(), schema)
            s = msg["samples"]
            with floor_lock:
                tree.add_samples(msg["name"], s["t"], s["position"])
            now = time.monotonic()
            k = int(s["t"][0])
            if 0 < k <= samples:
                seen[k] = now
                if k == samples:
                    done.set()
        return on_sample

    forms: list[Any] = []  # the direct floor's byte layout, learnt from its first message

    def direct_floor_handler(tree: FrameTree, seen: list[float], done: threading.Event):
        """The direct codec floor's callback: the update read by its byte layout (as a direct
        mirror reads its owner's; the first one decoded without numpy, giving the layout), its
        sample appended to ``tree``, then seen."""
        def on_sample(sample):
            raw = sample.payload.to_bytes()
            got = forms[0].match(raw) if forms else None
            if got is None:
                msg, t, _, p_data = codec.decode_one_sample_update(raw)
                forms.append(codec.OneSampleUpdate(msg["name"], msg["client_id"], msg["session"], "sent" in msg))
            else:
                _, t, _, p_data = got
            with floor_lock:
                tree.add_one_sample(NAME, t, np.frombuffer(p_data))
            now = time.monotonic()
            k = int(t)
            if 0 < k <= samples:
                seen[k] = now
                if k == samples:
                    done.set()
        return on_sample

    class Timed(TreeListener):
        """The mirror, noting when each sample of the probe frame is first held: applied from the
        server's event, or (a direct mirror) from the owner's update on arrival (instrumentation
        only)."""

        def _seen(self, ts, now: float) -> None:
            for t in np.atleast_1d(ts).tolist():
                if 0 < t <= samples and not seen_rfm[int(t)]:
                    seen_rfm[int(t)] = now

        def _apply(self, ev, *rest):  # rest: what the mirror passes beside the event (its fingerprint)
            super()._apply(ev, *rest)
            now = time.monotonic()
            if ev.get("name") == NAME and "samples" in ev:
                self._seen(ev["samples"]["t"], now)

        def _direct_applied(self, name, ts):
            now = time.monotonic()  # (first: the time the sample is held, not this method's work)
            if name == NAME:
                self._seen(ts, now)

        if breakdown:
            def _on_direct(self, cid, name, sample):  # (breakdown) when the owner's update reaches the mirror
                direct_at.append(time.monotonic())
                super()._on_direct(cid, name, sample)

    seen_server = [0.0] * (samples + 1)
    seen_session = [0.0] * (samples + 1)  # raw bytes routed as update()'s are, by the RFM clients' sessions
    seen_wild = [0.0] * (samples + 1)  # ... to a wildcard subscriber
    seen_relay_wild = [0.0] * (samples + 1)  # bare direct, the relay holding a wildcard subscriber of the key
    direct_at: list[float] = []
    with connect(endpoint, wait_s=20.0) as rfm, zenoh.open(zconf(relay_port, listen=False)) as bare, \
            zenoh.open(zconf(_port(endpoint), listen=False)) as at_server:
        lst = Timed(rfm, direct=direct)
        arrived = [threading.Event() for _ in range(7)]  # the last sample of the other routes came
        sesssub = rfm.session.declare_subscriber("bench/lat/session", raw_handler(seen_session, arrived[4]))
        # the same, to a subscriber of the direct mirror's shape (update$*/**: a wildcard)
        wildsub = rfm.session.declare_subscriber("bench/lat/wild$*/**", raw_handler(seen_wild, arrived[5]))
        ssub = at_server.declare_subscriber("bench/lat/server", raw_handler(seen_server, arrived[3]))
        sub = bare.declare_subscriber("bench/lat/out", raw_handler(seen_bare, bare_done))
        csub = bare.declare_subscriber("bench/lat/codec-out",
                                       floor_handler("frame_definition", floor, seen_codec, arrived[0]))
        dsubs = [bare.declare_subscriber("bench/lat/direct", raw_handler(seen_direct, arrived[1])),
                 bare.declare_subscriber("bench/lat/relaywild/x", raw_handler(seen_relay_wild, arrived[6])),
                 bare.declare_subscriber("bench/lat/codec-direct",
                                         direct_floor_handler(floor_direct, seen_codec_direct, arrived[2]))]
        extra = []
        event_at: list[float] = []
        if breakdown:
            # when the server's event reaches this process (before the mirror's work)
            extra = [rfm.session.declare_subscriber(f"{rfm.prefix}/frames/{NAME}",
                                                    lambda s: event_at.append(time.monotonic()))]
        try:
            if not lst.wait_for(lambda tree: NAME in tree, 20.0):
                raise SystemExit("the probe frame never reached the mirror")
            print(json.dumps({"ready": "monitor"}), flush=True)
            k = 1
            box = [0.0]

            def last(tree):
                box[0] = tree.frame(NAME).motion.window[1]
                return box[0] >= k

            while k <= samples:
                if not lst.wait_for(last, 20.0):
                    break
                now = time.monotonic()
                top = int(box[0])
                for j in range(k, min(top, samples) + 1):
                    woke_rfm[j] = now
                k = top + 1
            for done in (bare_done, *arrived):
                done.wait(20.0)
        finally:
            for d in [sub, csub, ssub, sesssub, wildsub, *dsubs, *extra]:
                d.undeclare()
            lst.close()
        out = {"rfm": seen_rfm[1:], "bare": seen_bare[1:], "codec": seen_codec[1:], "bare_direct": seen_direct[1:],
               "codec_direct": seen_codec_direct[1:], "bare_server": seen_server[1:], "bare_session": seen_session[1:], "bare_wildcard": seen_wild[1:], "bare_relay_wild": seen_relay_wild[1:], "rfm_woken": woke_rfm[1:]}
        if breakdown:
            out["rfm_event"] = (event_at + [0.0] * samples)[:samples]
            out["rfm_direct_at"] = direct_at
        print(json.dumps(out), flush=True)


#: the p50 ratios reported: (route, the bare route it is divided by)
RATIOS = {
    "rfm/bare": ("rfm", "bare"),                       # the events mirror's route: a Python process between
    "rfm/bare_direct": ("rfm", "bare_direct"),         # zenoh routing only, in the relay process
    "rfm/bare_server": ("rfm", "bare_server"),         # zenoh routing only, in the server's process
    "rfm/bare_session": ("rfm", "bare_session"),       # the same, by the RFM clients' own sessions
    "bare_wildcard/bare_session": ("bare_wildcard", "bare_session"),  # what a wildcard subscriber costs
    "bare_relay_wild/bare_direct": ("bare_relay_wild", "bare_direct"),  # ... held by the routing process
    "codec/bare": ("codec", "bare"),
    "codec_direct/bare_direct": ("codec_direct", "bare_direct"),
}


#: (breakdown) the stages of the RFM route: update() before its publisher's put; the put to the
#: mirror's zenoh callback (zenoh routing, by the server's zenoh, as the bare server route); the
#: mirror's work from its callback to holding the sample
STAGES = ("owner_before_put", "route_put_to_mirror", "mirror_work")


def _pct(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1e6
    return {"p50_us": round(float(np.percentile(a, 50)), 1), "p99_us": round(float(np.percentile(a, 99)), 1),
            "max_us": round(float(a.max()), 1), "n": int(a.size)}


def one_run(samples: int, period_s: float, logs: Path, breakdown: bool = False, direct: bool = True,
            coalesce_ms: float | None = None, seed: int | None = 0) -> dict:
    """One run: a server, a relay, an owner and a monitor started, ``samples`` rounds sent (the
    order of each drawn from ``random.Random(seed)``; None: rotated), every process ended."""
    env = child_env()
    extra = () if coalesce_ms is None else ("--update-coalesce-ms", f"{coalesce_ms:g}")
    srv = start_server(*extra, log_path=logs / "server.log")
    relay_port = free_port()
    me = [sys.executable, str(Path(__file__).resolve())]
    kids: list[Child] = []
    try:
        relay = Child("relay", me + ["--relay", str(relay_port)], logs / "relay.log", env=env, stdin=True,
                      split_stderr=True)
        kids.append(relay)
        relay.wait_line('"ready"', 20.0)
        owner = Child("owner", me + ["--owner", srv.endpoint, str(relay_port), str(samples), str(period_s),
                                     str(int(breakdown)), "rotate" if seed is None else str(seed)],
                      logs / "owner.log", env=env, stdin=True, split_stderr=True)
        kids.append(owner)
        ready = json.loads(owner.wait_line('"ready"', 30.0))
        owner.read_line(5.0)
        monitor = Child("monitor", me + ["--monitor", srv.endpoint, str(relay_port), str(samples), str(int(breakdown)),
                                         str(int(direct))],
                        logs / "monitor.log", env=env, stdin=True, split_stderr=True)
        kids.append(monitor)
        monitor.wait_line('"ready"', 30.0)
        monitor.read_line(5.0)
        owner.send("go")
        timeout = samples * period_s + 60.0
        owner_out = json.loads(owner.read_line(timeout))
        sent, call = owner_out["sent"], owner_out["call"]
        seen = json.loads(monitor.read_line(60.0))
        relay.send("end")
        for k in kids:
            k.wait(20.0)
    finally:
        for k in kids:
            k.stop()
        srv.terminate()
    warm = samples // 10
    out = {"payload_bytes": ready["payload_bytes"]}
    routes = [r for r in (*ROUTES, "rfm_woken", "rfm_event") if r in seen]
    for r in routes[len(ROUTES):]:
        sent[r] = sent["rfm"]
    for route in routes:
        lat = [b - a for a, b in zip(sent[route][warm:], seen[route][warm:]) if b > 0]
        out[route] = _pct(lat)
        out[route]["missing"] = sum(1 for b in seen[route] if b == 0)
    for name, (num, den) in RATIOS.items():
        out[name] = round(out[num]["p50_us"] / out[den]["p50_us"], 2)
    put_at, direct_at = owner_out.get("put_at") or [], seen.get("rfm_direct_at") or []
    if len(put_at) == len(direct_at) == samples:  # (breakdown) the RFM route's stages, sample by sample
        stages = {"owner_before_put": (sent["rfm"], put_at), "route_put_to_mirror": (put_at, direct_at),
                  "mirror_work": (direct_at, seen["rfm"])}
        for q, (a, b) in stages.items():
            out[q] = _pct([y - x for x, y in zip(a[warm:], b[warm:]) if y > 0])
    out["owner_call"] = {"rfm_update": _pct(call["rfm"][warm:]), "bare_put": _pct(call["bare"][warm:]),
                         "codec_put": _pct(call["codec"][warm:])}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description="publish-to-monitor latency, RFM vs bare zenoh")
    ap.add_argument("--samples", type=int, default=2000, help="samples per route per run")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--period-ms", type=float, default=5.0, help="time between two samples of one route")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--relay", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--owner", nargs=6, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--breakdown", action="store_true",
                    help="also time the event's and the raw update's arrival at the monitor (2 more subscribers)")
    ap.add_argument("--monitor", nargs=5, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--coalesce-ms", type=float, default=None,
                    help="the server's --update-coalesce-ms (default: the server's own default, 2 ms; 0: updates "
                         "applied as they come)")
    ap.add_argument("--order", choices=["shuffled", "rotating"], default="shuffled",
                    help="the routes' order in a round: drawn for each round (seeded), or the same order rotated "
                         "by one each round (each route always follows the same one)")
    ap.add_argument("--seed", type=int, default=0, help="the shuffled order's seed of the first run (run i: seed + i)")
    ap.add_argument("--mirror", choices=["direct", "events"], default="direct",
                    help="the monitor's mirror: direct samples (client.listener(direct=True), as the monitor program) "
                         "or the server's events alone")
    a = ap.parse_args()
    if a.relay is not None:
        run_relay(a.relay)
        return 0
    if a.owner is not None:
        run_owner(a.owner[0], int(a.owner[1]), int(a.owner[2]), float(a.owner[3]), a.owner[4] == "1",
                  None if a.owner[5] == "rotate" else int(a.owner[5]))
        return 0
    if a.monitor is not None:
        run_monitor(a.monitor[0], int(a.monitor[1]), int(a.monitor[2]), a.monitor[3] == "1", a.monitor[4] == "1")
        return 0
    runs = []
    with tempfile.TemporaryDirectory(prefix="rfm-latency-") as tmp:
        for i in range(a.runs):
            logs = Path(tmp) / f"run{i}"
            logs.mkdir()
            r = one_run(a.samples, a.period_ms / 1e3, logs, a.breakdown, a.mirror == "direct", a.coalesce_ms,
                        None if a.order == "rotating" else a.seed + i)
            runs.append(r)
            more = (f"; owner's call p50: update() {r['owner_call']['rfm_update']['p50_us']} us, bare put "
                    f"{r['owner_call']['bare_put']['p50_us']} us")
            if a.breakdown:
                more += (f"; RFM event at the monitor's zenoh callback p50 {r['rfm_event']['p50_us']} us"
                         + "".join(f", {q} p50 {r[q]['p50_us']} us" for q in STAGES if q in r))
            lat = ", ".join(f"{q} {r[q]['p50_us']:.0f} ({r[q]['p99_us']:.0f})" for q in (*ROUTES, "rfm_woken"))
            print(f"run {i + 1}: p50 (p99) us: {lat} | p50 ratios: "
                  + ", ".join(f"{q} {r[q]}" for q in RATIOS)
                  + " | missing: " + ", ".join(f"{q} {r[q]['missing']}" for q in ROUTES) + more, flush=True)
    summary = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": f"{platform.machine()}, "
        f"{os.cpu_count()} cores, {platform.platform()}", "python": platform.python_version(),
        "samples": a.samples, "runs": runs, "period_ms": a.period_ms, "mirror": a.mirror, "coalesce_ms": a.coalesce_ms,
        "order": a.order, "seed": a.seed if a.order == "shuffled" else None,
        "range": {route: {q: [min(r[route][q] for r in runs), max(r[route][q] for r in runs)]
                          for q in ("p50_us", "p99_us")} for route in (*ROUTES, "rfm_woken")},
        "p50_ratio_range": {q: [min(r[q] for r in runs), max(r[q] for r in runs)] for q in RATIOS},
    }
    print("p50 ratio ranges over the runs:", json.dumps(summary["p50_ratio_range"]))
    if a.json:
        a.json.write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
