"""A standby server: it follows the primary, takes over when the primary is killed, loses no
acknowledged change, and terms keep a deposed primary from accepting writes.

Two real ``rfm-server`` processes on loopback, each listening on its own port and connecting to
the other's; clients are zenoh peers connected to both (so a server's death leaves them linked
to the other). The partition test runs the servers in network namespaces of its own.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import pytest

from clients import connect
from clients.processes import ServerProcess, child_env, free_port
from rfm_server.frames import errors
from rfm_server.protocol import codec
from rfm_server.protocol.handlers import FrameService, MemoryStore
from rfm_server.replica import apply_record
from rfm_server.store import decode_snapshot
from rfm_server.frames.tree import FrameTree
from _wait import Collector


class Pair:
    """Two servers, ``a`` and ``b``, each listening on its port and connecting to the other's."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.ports = {"a": free_port(), "b": free_port()}
        self.procs: dict[str, ServerProcess] = {}
        self.runs = 0

    def endpoint(self, sid: str) -> str:
        return f"tcp/127.0.0.1:{self.ports[sid]}"

    def snap(self, sid: str) -> Path:
        return self.tmp / f"{sid}.snap"

    def start(self, sid: str, *extra: str) -> ServerProcess:
        other = "b" if sid == "a" else "a"
        self.runs += 1
        args = ["--connect", self.endpoint(other), "--snapshot", str(self.snap(sid)), "--server-id", sid, *extra]
        p = ServerProcess(self.ports[sid], self.tmp / f"{sid}.{self.runs}.log", args,
                          env=child_env(RFM_LOG_LEVEL="INFO"))
        self.procs[sid] = p
        return p

    def endpoints(self) -> list[str]:
        return [self.endpoint("a"), self.endpoint("b")]

    def stop(self) -> None:
        for p in self.procs.values():
            p.stop(signal.SIGTERM, 10.0)


@pytest.fixture
def pair(tmp_path: Path) -> Iterator[Pair]:
    pr = Pair(tmp_path)
    yield pr
    pr.stop()


@pytest.fixture
def peers() -> Iterator[Any]:
    """``make(pair, client_id)`` -> an RfmClient, a zenoh peer connected to both servers."""
    made: list[Any] = []

    def make(pr: Pair, cid: str, **kw: Any) -> Any:
        c = connect(pr.endpoints(), mode="peer", client_id=cid, **kw)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def event_line(p: ServerProcess, event: str, timeout_s: float = 20.0, nth: int = 1, **fields: Any) -> dict[str, Any]:
    """The ``nth`` log event ``event`` of ``p`` (with ``fields``), waiting up to ``timeout_s``."""
    from clients.processes import parse_log_line

    found = [0]

    def match(line: str) -> bool:  # (wait_line tests each line once, in order)
        rec = parse_log_line(line)
        if rec is not None and rec.get("event") == event and all(rec.get(k) == v for k, v in fields.items()):
            found[0] += 1
        return found[0] >= nth

    rec = parse_log_line(p.wait_line(match, timeout_s, f"log event {event} {fields}"))
    assert rec is not None
    return rec


def start_pair(pr: Pair) -> tuple[ServerProcess, ServerProcess]:
    a = pr.start("a")
    a.wait_ready(20)
    b = pr.start("b", "--standby")
    event_line(b, "standby_synced", primary="a")
    event_line(a, "standby_in_sync", standby="b")
    return a, b


# ------------------------------------------------------------------ pure: records replay the state


def test_replication_records_rebuild_the_primary_state_exactly():
    """Every change a FrameService makes goes to its replica hook; applying the records to a
    copy of its first state gives the same frames, samples, stale flags and stale times."""
    clock = [1000.0]
    prim = FrameService(FrameTree("ssb", "km", "s"), "p", clock=lambda: clock[0], store=MemoryStore())
    prim.start([])
    base = prim.snapshot_data()
    recs: list[dict[str, Any]] = []
    prim.replica = lambda rec: recs.append(codec.unpack(codec.encode(rec)))  # as on the wire
    def req(kind: str, owner: str, **msg: Any) -> None:
        r = prim.handle(kind, {"v": 1, "client_id": owner, **msg}, owner)
        assert r.ok, r.reply
    prim.client_up("c1")
    req("define", "c1", op="define", frame={"name": "a", "parent": "ssb", "motion": {"kind": "fixed", "position": [1, 2, 3]}})
    req("define", "c1", op="define", frame={"name": "trk", "parent": "a", "motion": {
        "kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]], "max_samples": 5}})
    for k in range(1, 9):  # past max_samples: the window slides on both sides
        r = prim.update(f"rfm/update/c1/trk", codec.encode({"v": 1, "name": "trk", "client_id": "c1", "samples": {
            "t": [float(k)], "position": [[float(k), 0.0, 0.0]]}}))
        assert r.ok, r.reply
    req("define", "c1", op="redefine", name="a", motion={"kind": "fixed", "position": [4, 5, 6]})
    req("define", "c1", op="define", frame={"name": "b", "parent": "ssb", "motion": {"kind": "fixed", "position": [0, 0, 1]}})
    req("define", "c1", op="remove", name="b")
    clock[0] += 5
    prim.client_down("c1")  # stale, with stale times
    std = FrameService(FrameTree.from_dicts(base["root"], base["frames"]), "s", store=MemoryStore())
    for rec in recs:
        apply_record(std, rec)
    want, got = prim.snapshot_data(), std.snapshot_data()
    assert codec.encode(got["frames"]) == codec.encode(want["frames"])
    assert got["stale_since"] == want["stale_since"] == {"a": 1005.0, "trk": 1005.0}
    assert std.tree.frame("trk").motion.window == (4.0, 8.0)


def test_a_write_naming_a_higher_term_is_refused_with_the_field():
    st = FrameService(FrameTree("ssb", "km", "s"), "p")
    st.term = 3
    st.deposable = True  # a standby holds its state
    fd = {"name": "x", "parent": "ssb", "motion": {"kind": "fixed", "position": [0, 0, 0]}}
    r = st.handle("define", {"v": 1, "client_id": "c", "op": "define", "frame": fd, "term": 4}, "c")
    assert isinstance(r.error, errors.NotPrimaryError) and r.error.field == "term" and r.error.code == 19
    assert "x" not in st.tree
    ok = st.handle("define", {"v": 1, "client_id": "c", "op": "define", "frame": fd, "term": 3}, "c")
    assert ok.ok and "x" in st.tree


# ------------------------------------------------------------------ processes


class Writer(threading.Thread):
    """A client writing without pause: a define, then a burst of updates of its track, flushed
    (so the acknowledgements pace it). Keeps what was acknowledged: defines by their reply,
    updates by the server's acknowledgement counts (watched on its own subscriber)."""

    def __init__(self, client: Any, tap: Any, burst: int = 20) -> None:
        super().__init__(daemon=True, name=f"writer-{client.client_id}")
        self.c, self.burst = client, burst
        self.stop = threading.Event()
        self.defined: list[str] = []  # acknowledged defines
        self.t = 0  # the last sample time published
        self.failures: list[str] = []
        self.acks = Collector()
        cid = client.client_id
        self.acks.subscriber = tap.declare_subscriber(  # type: ignore[attr-defined]
            f"rfm/ack/{cid}", lambda s: self.acks.append(codec.unpack(s.payload.to_bytes())))

    def run(self) -> None:
        cid = self.c.client_id
        i = 0
        while not self.stop.is_set():
            name = f"{cid}/f{i}"
            try:
                self.c.define(name, f"{cid}/trk", {"kind": "fixed", "position": [float(i), 0.0, 0.0]})
                self.defined.append(name)
            except errors.FrameError as exc:  # the primary went while it was in flight
                self.failures.append(f"define {name}: {type(exc).__name__}: {exc}")
            i += 1
            try:
                for _ in range(self.burst):
                    self.t += 1
                    self.c.update(f"{cid}/trk", t=[float(self.t)], position=[[float(self.t), 0.0, 0.0]])
                self.c.flush(timeout_s=5.0)
            except errors.FrameError as exc:
                self.failures.append(f"update: {type(exc).__name__}: {exc}")
        self.final = self.c.flush(timeout_s=10.0)  # everything published, acknowledged by the last server

    def acked_by(self, server: str) -> int:
        """Updates of this client's session acknowledged as applied by ``server`` (all applied:
        the first N sample times, 1..N for the first server)."""
        return max((a["applied"] for a in self.acks.snapshot() if a["server_id"] == server), default=0)


@pytest.mark.slow
def test_sigkill_of_the_primary_during_writes_loses_nothing_acknowledged(pair, peers, session_factory):
    a, b = start_pair(pair)
    tap = session_factory(pair.ports["b"])  # the test's own view of the acknowledgements
    clients = [peers(pair, f"w{k}") for k in range(3)]
    for c in clients:
        c.define(f"{c.client_id}/trk", "earth", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]]})
    writers = [Writer(c, tap) for c in clients]
    for w in writers:
        w.start()
    watcher = peers(pair, "watcher")
    try:
        for w in writers:  # writing for a while, each acknowledged by a with b in sync
            w.acks.wait_for(lambda items: any(x["applied"] >= 100 for x in items), 30.0, f"{w.c.client_id}: 100 acks")
        assert watcher.status()["replication"]["in_sync"] == ["b"]
        t_kill = time.monotonic()
        a.kill()
        defined_before = {w: list(w.defined) for w in writers}  # every define a acknowledged, or fewer
        # the standby answers within 1 s of the kill
        while True:
            try:
                st = watcher.status(timeout_s=0.2)
            except errors.ServerUnavailableError:
                st = None
            if st is not None and st["server_id"] == "b":
                break
            assert time.monotonic() - t_kill < 1.0, "the standby did not answer within 1 s of the SIGKILL"
        answered_s = time.monotonic() - t_kill
        assert st["term"] == 2 and st["replication"]["term"] == 2
        took = event_line(b, "took_over")
        assert took["from_primary"] == "a" and took["in_sync"] is True and took["term"] == 2
        # what b held when it took over (its snapshot, written before it served anyone): every
        # change a acknowledged
        tree, data, _ = decode_snapshot(pair.snap("b").read_bytes(), "b.snap")
        assert data["term"] == 2
        held = {d["name"]: d for d in data["frames"]}
        for w in writers:
            n_acked = w.acked_by("a")
            assert n_acked >= 100
            assert set(defined_before[w]) <= set(held), set(defined_before[w]) - set(held)
            t_held = set(held[f"{w.c.client_id}/trk"]["motion"]["t"])
            missing = set(map(float, range(1, n_acked + 1))) - t_held
            assert not missing, f"{w.c.client_id}: acknowledged samples missing on b: {sorted(missing)[:10]}"
        # the clients carry on with b: more defines and updates acknowledged by it
        for w in writers:
            w.acks.wait_for(lambda items: any(x["server_id"] == "b" and x["applied"] >= 100 for x in items), 30.0,
                            f"{w.c.client_id}: 100 acks from b")
            n = len(w.defined)
            deadline = time.monotonic() + 20
            while len(w.defined) < n + 3:
                assert time.monotonic() < deadline, w.failures
                k = len(w.acks.snapshot())
                w.acks.wait_for(lambda items: len(items) > k, 10.0, "more acks")
    finally:
        for w in writers:
            w.stop.set()
        for w in writers:
            w.join(30)
    # b's state holds every acknowledged define and every update acknowledged by a or b
    names = set(watcher.list_frames())
    for w in writers:
        assert set(w.defined) <= names
        t = watcher.frame(f"{w.c.client_id}/trk")["motion"]["t"]
        assert set(map(float, range(1, w.acked_by("a") + 1))) <= set(t)
        assert not w.is_alive() and w.final["unacknowledged"] == 0
        assert t[-1] == float(w.t)  # the last update, acknowledged by b
    print(f"\nstandby answered {answered_s * 1e3:.0f} ms after the SIGKILL (took_over after_ms "
          f"{took['after_ms']}); failures during the failover: {[len(w.failures) for w in writers]}")


def test_deposed_primary_restarted_becomes_standby_and_takes_over_again(pair, peers):
    a, b = start_pair(pair)
    c = peers(pair, "owner")
    c.define("x1", "earth", {"kind": "fixed", "position": [1.0, 0.0, 0.0]})
    a.kill()
    event_line(b, "took_over", from_primary="a")
    c.wait_for_server(5.0)
    c.define("x2", "earth", {"kind": "fixed", "position": [2.0, 0.0, 0.0]})
    assert c.term == 2
    # a restarted as it was (no --standby): it finds b primary and becomes its standby
    a2 = pair.start("a")
    rec = event_line(a2, "standby")
    assert rec["primaries"] == ["rfm/term/2/b"] and rec["standby_option"] is False
    event_line(a2, "standby_synced", primary="b", term=2)
    event_line(b, "standby_in_sync", standby="a")
    assert "ready" not in [e.get("event") for e in a2.log_events()]  # it serves nothing
    st = c.status()
    assert st["server_id"] == "b" and st["replication"]["in_sync"] == ["a"] and st["replication"]["replicated"]
    c.define("x3", "earth", {"kind": "fixed", "position": [3.0, 0.0, 0.0]})  # replicated to a
    b.kill()
    took = event_line(a2, "took_over", from_primary="b")
    assert took["term"] == 3
    c.wait_for_server(5.0)
    assert {"x1", "x2", "x3"} <= set(c.list_frames())
    assert c.status()["server_id"] == "a" and c.term == 3


def test_a_standby_that_does_not_confirm_is_dropped_and_the_primary_says_so(pair, peers):
    a, b = start_pair(pair)
    c = peers(pair, "owner")
    assert c.status()["replication"]["replicated"] is True
    os.kill(b.pid, signal.SIGSTOP)  # alive (its token stays) but confirming nothing
    try:
        t0 = time.perf_counter()
        c.define("y", "earth", {"kind": "fixed", "position": [1.0, 0.0, 0.0]})
        waited = time.perf_counter() - t0
        drop = event_line(a, "standby_dropped", standby="b")
        assert drop["waited_s"] == 0.5
        rep = c.status()["replication"]
        assert rep["replicated"] is False and rep["in_sync"] == [] and rep["standbys"] == ["b"] and rep["dropped"] == 1
        t0 = time.perf_counter()
        c.define("z", "earth", {"kind": "fixed", "position": [2.0, 0.0, 0.0]})
        unreplicated = time.perf_counter() - t0
        assert unreplicated < waited  # no more waiting for b
    finally:
        os.kill(b.pid, signal.SIGCONT)
    event_line(a, "standby_in_sync", standby="b", nth=2, timeout_s=10)  # b catches up: waited for again
    assert c.status()["replication"]["replicated"] is True
    print(f"\ndefine while b stopped: {waited * 1e3:.0f} ms (the 0.5 s bound), then {unreplicated * 1e3:.1f} ms")


def live_tokens(session: Any, key: str) -> list[str]:
    """The live liveliness tokens matching ``key``."""
    return sorted(str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=1.0) if r.ok is not None)


def test_a_client_claiming_a_higher_term_is_refused_and_the_pair_keeps_its_primary(pair, peers, session_factory):
    """A client's term is a message field any writer can set: a primary whose state a standby
    holds refuses a write naming a term no live server has (code 19, field term, nothing
    applied), and neither steps down nor makes the standby take over; an honest client carries on."""
    a, b = start_pair(pair)
    c = peers(pair, "liar")
    c.define("p", "earth", {"kind": "fixed", "position": [1.0, 0.0, 0.0]})
    assert c.term == 1
    c.term = 10**6
    with pytest.raises(errors.NotPrimaryError) as info:
        c.define("q", "earth", {"kind": "fixed", "position": [2.0, 0.0, 0.0]})
    assert info.value.code == 19 and info.value.field == "term"
    assert "no server of term 1000000 is live" in info.value.message, info.value.message
    refusal = event_line(a, "refused", code=19, field="term")
    assert refusal["error"] == "NotPrimaryError" and refusal["frame_name"] == "q"
    tap = session_factory(pair.ports["a"])
    assert live_tokens(tap, "rfm/term/*/*") == ["rfm/term/1/a"]
    assert live_tokens(tap, "rfm/standby/*") == ["rfm/standby/b"]
    honest = peers(pair, "honest")
    honest.define("h", "earth", {"kind": "fixed", "position": [3.0, 0.0, 0.0]})
    st = honest.status()
    assert st["server_id"] == "a" and st["term"] == 1 and honest.term == 1 and st["replication"]["in_sync"] == ["b"]
    names = set(honest.list_frames())
    assert {"p", "h"} <= names and "q" not in names
    assert live_tokens(tap, "rfm/term/*/*") == ["rfm/term/1/a"]
    for p, gone in ((a, ("stepped_down", "standby")), (b, ("took_over", "took_over_unsynced", "ready"))):
        assert not [e for e in p.log_events() if e.get("event") in gone], p.log_events()[-5:]


def test_pure_a_higher_term_refusal_names_the_live_primary_or_none():
    st = FrameService(FrameTree("ssb", "km", "s"), "a")
    st.term, st.deposable = 1, True
    fd = {"name": "x", "parent": "ssb", "motion": {"kind": "fixed", "position": [0, 0, 0]}}
    r = st.handle("define", {"v": 1, "client_id": "c", "op": "define", "frame": fd, "term": 7}, "c")
    assert isinstance(r.error, errors.NotPrimaryError) and "no server of term 7 is live" in r.error.message
    st.live_terms["b"] = 2
    r = st.handle("define", {"v": 1, "client_id": "c", "op": "define", "frame": fd, "term": 7}, "c")
    assert isinstance(r.error, errors.NotPrimaryError) and "server b of term 2 is live" in r.error.message
    assert "x" not in st.tree and st.term == 1


def test_clean_handover_of_an_idle_pair_is_in_sync_after_sigterm_and_sigkill(pair, peers):
    """A standby counted in sync, with no write since, takes over as in sync: no
    took_over_unsynced, after a SIGTERM of the primary and after a SIGKILL."""
    a, b = start_pair(pair)
    event_line(b, "standby_counted", in_sync=True)  # the primary's word, with no write to carry it
    a.stop(signal.SIGTERM, 10.0)
    assert event_line(b, "primary_gone", primary="a")["in_sync"] is True
    assert event_line(b, "took_over", from_primary="a")["in_sync"] is True
    a2 = pair.start("a")  # back as b's standby
    event_line(a2, "standby_synced", primary="b", term=2)
    event_line(a2, "standby_counted", in_sync=True)
    b.kill()
    assert event_line(a2, "primary_gone", primary="b")["in_sync"] is True
    took = event_line(a2, "took_over", from_primary="b")
    assert took["in_sync"] is True and took["term"] == 3
    for p in (b, a2):
        assert not [e for e in p.log_events() if e.get("event") == "took_over_unsynced"]
    c = peers(pair, "after")
    c.wait_for_server(5.0)
    assert c.status()["server_id"] == "a" and c.term == 3


def test_a_takeover_whose_snapshot_cannot_be_written_serves_fully(pair, peers):
    """The standby's snapshot folder replaced by a file (a real fault: no file can be made
    under it): at the takeover one snapshot_failed line, then a full primary (took_over and
    ready lines, tokens), which clients reach and write to."""
    folder = pair.tmp / "bsnap"
    folder.mkdir()
    a = pair.start("a")
    a.wait_ready(20)
    b = pair.start("b", "--standby", "--snapshot", str(folder / "b.snap"))  # the later option wins
    event_line(b, "standby_synced", primary="a")
    event_line(a, "standby_in_sync", standby="b")
    c = peers(pair, "owner")  # no write: b has nothing to save before the takeover
    for f in folder.iterdir():
        f.unlink()
    folder.rmdir()
    folder.write_text("not a folder")
    a.kill()
    took = event_line(b, "took_over", from_primary="a")
    assert took["term"] == 2
    ready = event_line(b, "ready")
    assert ready["term"] == 2
    failed = [e for e in b.log_events() if e.get("event") == "snapshot_failed"]
    assert len(failed) == 1 and failed[0]["term"] == 2, failed
    c.wait_for_server(5.0)
    st = c.status()
    assert st["server_id"] == "b" and st["term"] == 2 and "earth" in c.list_frames()
    fresh = peers(pair, "fresh")
    assert fresh.status()["server_id"] == "b"
    # a definition is durable before its reply: refused while nothing can be written, undone
    with pytest.raises(errors.InternalError, match="could not write the snapshot"):
        c.define("y", "earth", {"kind": "fixed", "position": [2.0, 0.0, 0.0]})
    assert "y" not in c.list_frames()
    assert len([e for e in b.log_events() if e.get("event") == "snapshot_failed"]) == 1
    folder.unlink()  # the fault mended: the next write and the snapshot go through
    folder.mkdir()
    c.define("y", "earth", {"kind": "fixed", "position": [2.0, 0.0, 0.0]})
    event_line(b, "snapshot_saved_again")
    assert decode_snapshot((folder / "b.snap").read_bytes(), "b.snap")[1]["term"] == 2


def test_the_term_survives_restarts_and_an_adopted_term_too(server_factory, client_factory, tmp_path):
    """Each start as primary writes its term: restarts give terms 1, 2, 3; a term taken from a
    client (50) is written at once, so the next start is above it."""
    snap = str(tmp_path / "t.snap")
    terms = []
    for _ in range(3):
        srv = server_factory("--snapshot", snap)
        terms.append(srv.wait_ready()["term"])
        srv.stop(signal.SIGTERM, 10.0)
    assert terms == [1, 2, 3]
    srv = server_factory("--snapshot", snap)
    assert srv.wait_ready()["term"] == 4
    c = client_factory(srv, client_id="old-client")
    c.term = 50
    c.define("p", "earth", {"kind": "fixed", "position": [1.0, 0.0, 0.0]})
    assert event_line(srv, "term_adopted")["term"] == 50
    assert decode_snapshot(Path(snap).read_bytes(), "t.snap")[1]["term"] == 50  # written before the reply
    srv.kill()  # no last snapshot at a SIGKILL: the term was written at the adoption
    srv = server_factory("--snapshot", snap)
    assert srv.wait_ready()["term"] == 51


def test_a_server_that_never_had_a_standby_takes_a_clients_higher_term(server_factory, client_factory, tmp_path):
    """Nobody can have taken over from a server that never handed its state to a standby: a
    client's higher term (a server restarted with its snapshot lost) is taken, not refused."""
    srv = server_factory("--snapshot", str(tmp_path / "s.snap"))
    c = client_factory(srv, client_id="old-client")
    c.term = 5
    c.define("p", "earth", {"kind": "fixed", "position": [1.0, 0.0, 0.0]})
    rec = event_line(srv, "term_adopted")
    assert rec["term"] == 5 and rec["was"] == 1
    assert c.status()["term"] == 5 and c.term == 5
    assert not [e for e in srv.log_events() if e.get("event") == "stepped_down"]


def test_pure_term_adoption_and_refusal():
    st = FrameService(FrameTree("ssb", "km", "s"), "p")
    st.term = 1
    fd = {"name": "x", "parent": "ssb", "motion": {"kind": "fixed", "position": [0, 0, 0]}}
    r = st.handle("define", {"v": 1, "client_id": "c", "op": "define", "frame": fd, "term": 4}, "c")
    assert r.ok and st.term == 4 and any(e == "term_adopted" for _, e, _ in r.log)
    st.deposable = True
    fd2 = {**fd, "name": "y"}
    r = st.handle("define", {"v": 1, "client_id": "c", "op": "define", "frame": fd2, "term": 5}, "c")
    assert isinstance(r.error, errors.NotPrimaryError) and "y" not in st.tree and st.term == 4


def test_a_replica_timeout_that_is_not_positive_is_one_line_and_exit_2():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "rfm_server", "--replica-timeout-s", "0"], capture_output=True,
                       text=True, timeout=60, env=child_env())
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--replica-timeout-s" in lines[0] and "positive" in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_pure_samples_already_held_are_applied_without_a_change():
    """An owner's update whose samples its frame holds already, exactly (a re-announcement after
    a failover carried them before the queued update came), is applied without a change or an
    event; the samples after them are appended; a differing sample at a held time is refused."""
    st = FrameService(FrameTree("ssb", "km", "s"), "p")
    st.start([])
    fd = {"name": "s", "parent": "ssb", "motion": {"kind": "sampled", "t": [0.0, 1.0, 2.0],
                                                   "position": [[0, 0, 0], [1, 0, 0], [2, 0, 0]]}}
    assert st.handle("define", {"v": 1, "client_id": "c", "op": "define", "frame": fd}, "c").ok

    def upd(ts: list[float], xs: list[float]) -> Any:
        msg = {"v": 1, "client_id": "c", "name": "s",
               "samples": {"t": ts, "position": [[x, 0.0, 0.0] for x in xs]}}
        return st.update("rfm/update/c/s", codec.encode(msg))

    r = upd([1.0, 2.0], [1.0, 2.0])
    assert r.ok and r.events == [] and st.tree.frame("s").motion._t == [0.0, 1.0, 2.0]
    r = upd([2.0, 3.0], [2.0, 3.0])
    assert r.ok and len(r.events) == 1 and st.tree.frame("s").motion._t == [0.0, 1.0, 2.0, 3.0]
    r = upd([1.0], [9.0])  # not what is held at t=1: refused as before
    assert isinstance(r.error, errors.InvalidDefinitionError) and "increase strictly" in r.error.message
    # samples older than a max_samples window are not held: refused (they cannot be checked)
    fd = {"name": "w", "parent": "ssb", "motion": {"kind": "sampled", "t": [5.0, 6.0], "max_samples": 2,
                                                   "position": [[5, 0, 0], [6, 0, 0]]}}
    assert st.handle("define", {"v": 1, "client_id": "c", "op": "define", "frame": fd}, "c").ok
    msg = {"v": 1, "client_id": "c", "name": "w", "samples": {"t": [3.0, 4.0, 7.0],
                                                            "position": [[3, 0, 0], [4, 0, 0], [7, 0, 0]]}}
    r = st.update("rfm/update/c/w", codec.encode(msg))
    assert isinstance(r.error, errors.InvalidDefinitionError) and st.tree.frame("w").motion._t == [5.0, 6.0]


@pytest.mark.slow
def test_a_failover_during_updates_keeps_the_counts_true(pair, peers):
    """Updates published without flushing while the primary is SIGKILLed: the client's counts
    never show a negative unacknowledged number, the re-announcement's samples that overtook
    the queued updates are not reported refused, and the new primary holds every sample."""
    a, b = start_pair(pair)
    c = peers(pair, "pub")
    names = ["k0", "k1", "k2"]
    for n in names:
        c.define(n, "earth", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]]})
    t, lows, killed = 0, [], False
    t_max = 3000  # samples per frame at most: within what the client keeps for its re-announcement
    deadline = time.monotonic() + 60
    while True:  # until the new primary has acknowledged a good run of updates
        assert time.monotonic() < deadline, c.flow()
        f = c.flow()
        if killed and c.server_id == "b" and f["applied"] >= 1200 and t >= 1200:
            break
        if t >= t_max:  # all published: wait on a reply (with its deadline) while the failover goes on
            try:
                c.status(timeout_s=1.0)
            except errors.FrameError:
                pass
            continue
        t += 1
        for n in names:
            c.update(n, t=[float(t)], position=[[float(t), 0.0, 0.0]])
        f = c.flow()
        lows.append(f["unacknowledged"])
        if not killed and f["applied"] >= 600:
            a.kill()
            killed = True
    final = c.flush(timeout_s=10.0)
    assert min(lows) >= 0 and final["unacknowledged"] == 0, (min(lows), final)
    assert c.refusal_count == 0, [str(r) for r in c.refusals[:3]]
    assert t * len(names) < 10_000  # within what a client keeps for the re-announcement
    for n in names:
        held = c.frame(n)["motion"]["t"]
        assert [float(x) for x in held] == [float(k) for k in range(t + 1)], n
    assert event_line(b, "took_over", from_primary="a")["term"] == 2
