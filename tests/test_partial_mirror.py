"""Partial mirrors on a real server: per-frame event chains, exact-key subscriptions, widening.

A :class:`~clients.mirror.PartialMirror` follows named frames and their ancestors only. These
tests check the chain fields the server publishes (``prev`` on events, ``last`` on snapshots),
that the mirror holds exactly the named frames and their ancestors and receives no event of any
other frame (counted at its subscriber), that it widens on demand and on a re-parenting into a
branch it does not hold, that it follows removals, definitions again and a server restart, that
it repairs a broken chain, and that its answers are the bits of the server's and of a full mirror.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest
import zenoh

from clients.mirror import PartialMirror, TreeListener
from rfm_server.frames import errors
from rfm_server.frames.motion import FixedMotion
from rfm_server.protocol import codec
from rfm_server.protocol.handlers import REMOVED_CHAINS, FrameService
from rfm_server.frames.tree import FrameTree

#: the default network's ancestry of a frame defined under "earth"
EARTH_UP = ["earth", "sun", "ssb"]


def _sampled(x: float = 1.0, n: int = 3) -> dict[str, Any]:
    return {"kind": "sampled", "t": [float(i) for i in range(n)],
            "position": [[x + i * 0.1, 0.2 * i, 0.0] for i in range(n)],
            "velocity": [[0.1, 0.2, 0.0]] * n}


def _held(pm: PartialMirror) -> set[str]:
    with pm._lock:
        return set(pm.tree.frames())


def _server_last(c: Any, name: str) -> int:
    """The ``last`` of ``name``'s snapshot (the seq of its last event), asked of the server."""
    for reply in c.session.get(f"{c.prefix}/frames/{name}", timeout=5.0):
        assert reply.ok is not None, reply.err.payload.to_bytes()
        return codec.decode(reply.ok.payload.to_bytes(), "frame_definition")["last"]
    raise AssertionError(f"no snapshot of {name}")


def _caught_up(pm: PartialMirror, c: Any, name: str, timeout_s: float = 10.0) -> None:
    """Wait until ``pm`` holds ``name``'s last event (the server's ``last``)."""
    want = _server_last(c, name)
    assert pm.wait_for(lambda t: pm.frame_seq.get(name) == want, timeout_s), \
        f"{name}: mirror at {pm.frame_seq.get(name)}, server at {want}"


def _last_t(pm: PartialMirror, name: str) -> float:
    with pm._lock:
        return float(np.asarray(pm.tree.frame(name).motion.to_dict()["t"])[-1])


def _same_bits(a: Any, b: Any) -> bool:
    return a.matrix.tobytes() == b.matrix.tobytes() and a.offset.tobytes() == b.offset.tobytes()


class _Events:
    """Every frame event on ``P/frames/**`` (a raw subscriber), decoded, in arrival order."""

    def __init__(self, session: Any) -> None:
        self.items: list[dict[str, Any]] = []
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber("rfm/frames/**", self._on)
        # a query on the same session after the declaration: once answered, the server has the
        # subscription (another session's writes are not ordered with this declaration)
        assert any(r.ok is not None for r in session.get("rfm/frames/ssb", timeout=5.0))

    def _on(self, sample: Any) -> None:
        ev = codec.decode(sample.payload.to_bytes(), "frame_definition")
        with self.cond:
            self.items.append(ev)
            self.cond.notify_all()

    def wait(self, n: int, timeout_s: float = 10.0) -> list[dict[str, Any]]:
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.items) >= n, timeout_s), self.items
            return list(self.items)


# ---------------------------------------------------------------------- the chain fields
def test_events_chain_per_frame_name_and_snapshots_carry_last(server, client_factory, session_factory):
    """``prev`` of each event is the seq of the previous event of that name (0 for the first),
    across a removal and a new definition; a snapshot's ``last`` is the seq of the frame's
    last event; ``?ancestors`` adds the ancestors' snapshots."""
    c = client_factory(server, client_id="chain")
    ev = _Events(session_factory(server.port))
    c.define("ca", "earth", _sampled())
    c.define("cb", "earth", FixedMotion([1.0, 0.0, 0.0]))
    c.update("ca", [5.0], [[1.0, 1.0, 1.0]])
    c.flush()
    c.remove("ca")
    c.define("ca", "mars", FixedMotion([0.0, 1.0, 0.0]))
    got = ev.wait(5)
    seq = {(e["name"], e["event"], i): e for i, e in enumerate(got)}
    ca = [e for e in got if e["name"] == "ca"]
    cb = [e for e in got if e["name"] == "cb"]
    assert [e["event"] for e in ca] == ["defined", "updated", "removed", "defined"] and len(seq) == 5
    assert ca[0]["prev"] == 0 and cb[0]["prev"] == 0
    for a, b in zip(ca, ca[1:]):
        assert b["prev"] == a["seq"] < b["seq"]
    assert _server_last(c, "ca") == ca[-1]["seq"] and _server_last(c, "cb") == cb[0]["seq"]
    assert _server_last(c, "ssb") == 0  # the network file's frames: no event since the server started
    replies = [codec.decode(r.ok.payload.to_bytes(), "frame_definition")
               for r in c.session.get("rfm/frames/ca?ancestors", accept_replies=zenoh.ReplyKeyExpr.ANY, timeout=5.0)]
    assert sorted(r["name"] for r in replies) == ["ca", "mars", "ssb", "sun"]  # zenoh may reorder them
    assert all(r["event"] == "snapshot" and "last" in r for r in replies)
    # without accepting replies on other keys, only the frame itself
    plain = [r for r in c.session.get("rfm/frames/ca?ancestors", timeout=5.0)]
    assert [str(r.ok.key_expr) for r in plain] == ["rfm/frames/ca"]


def test_the_removed_names_chains_are_bounded():
    """The server keeps the chain of at most REMOVED_CHAINS removed names: beyond, the oldest
    removed name's entry goes (a new definition of it starts at prev 0), a live frame's never."""
    svc = FrameService(FrameTree("root"), server_id="s")
    with svc.lock:
        svc._event("defined", "live")
        for i in range(REMOVED_CHAINS + 2):
            svc._event("removed", f"gone{i}")
        assert "gone0" not in svc.frame_seq and "gone1" not in svc.frame_seq
        assert svc.frame_seq[f"gone{REMOVED_CHAINS + 1}"] == svc.seq and svc.frame_seq["live"] == 1
        assert len(svc._removed_chains) == REMOVED_CHAINS
        assert svc._event("defined", "gone0")["prev"] == 0
        assert svc._event("updated", "live")["prev"] == 1


# ---------------------------------------------------------------------- what it holds and receives
def test_holds_the_named_frames_and_their_ancestors_and_receives_nothing_else(server, client_factory):
    """Following ``pv`` holds pv and its ancestors (one subscription each); the events of
    ``pv/nav`` (a name under pv's key), of pv's sibling and of a frame elsewhere never reach it."""
    c = client_factory(server, client_id="hold")
    c.define("pv", "earth", _sampled())
    c.define("pv/nav", "pv", _sampled())
    c.define("pw", "earth", _sampled())
    c.define("pm-other", "mars", _sampled())
    with c.listener(frames=["pv"]) as pm, c.listener() as full:
        assert isinstance(pm, PartialMirror) and type(full) is TreeListener
        assert _held(pm) == {"pv", *EARTH_UP} and pm.subscriptions == 4 and pm.followed == ["pv"]
        e0, f0 = pm.received_events, full.received_events
        for k in range(5):
            for name in ("pv/nav", "pw", "pm-other"):
                c.update(name, [10.0 + k], [[1.0, 2.0, 3.0]])
        c.update("pv", [10.0], [[4.0, 5.0, 6.0]])  # the last one: the mirror must see it
        c.flush()
        _caught_up(pm, c, "pv")
        assert full.wait_for(lambda t: full.received_events - f0 >= 16, 10.0)
        assert pm.received_events - e0 == 1, "an event of a frame not followed reached the partial mirror"
        assert "pv/nav" not in pm and "pw" not in pm and len(pm.tree.frame("pv").motion) == 4
        assert pm.divergences == 0 and pm.refetches == 0


def test_an_empty_partial_mirror_holds_the_global_frame_and_widens(server, client_factory):
    c = client_factory(server, client_id="empty")
    c.define("ev1", "mars", FixedMotion([1.0, 0.0, 0.0]))
    with c.listener(frames=[]) as pm:
        assert _held(pm) == {"ssb"} and pm.subscriptions == 1
        assert _same_bits(pm.lookup("ssb", "ev1", 3.0).transform, c.lookup("ssb", "ev1", 3.0).transform)
        assert _held(pm) == {"ssb", "sun", "mars", "ev1"} and pm.followed == ["ev1"]


# ---------------------------------------------------------------------- widening
def test_widening_on_demand_and_its_refusals(server, client_factory):
    """A lookup naming a frame not held follows it (then answers locally, the server's bits);
    follow() widens explicitly; a name the server does not know, a bad name or one past
    max_frames is refused with nothing followed."""
    c = client_factory(server, client_id="widen")
    c.define("wa", "earth", _sampled())
    c.define("wb", "jupiter", _sampled(2.0))
    c.define("wc", "moon", FixedMotion([0.0, 0.0, 1.0]))
    with c.listener(frames=["wa"]) as pm:
        fetches: list[list[str]] = []
        fetch = pm._fetch
        pm._fetch = lambda names: fetches.append(list(names)) or fetch(names)  # counts the round trips
        c.define("wa2", "earth", FixedMotion([0.0, 1.0, 0.0]))
        assert _same_bits(pm.lookup("wa2", "wa", 1.0).transform, c.lookup("wa2", "wa", 1.0).transform)
        assert fetches == [["wa2"]]  # its ancestors held: one round trip, then local
        pm.unfollow("wa2")
        r = pm.lookup("wb", "wa", 1.5)
        assert _same_bits(r.transform, c.lookup("wb", "wa", 1.5).transform)
        assert r.path == c.path("wb", "wa") and pm.widenings == 2
        assert _held(pm) == {"wa", "wb", "jupiter", *EARTH_UP} and pm.followed == ["wa", "wb"]
        assert pm.wait_for(lambda t: not pm._loading and not pm._refetch, 5.0)  # the new branch confirmed
        n = pm.widenings
        pm.lookup("wb", "wa", 1.0)  # held now: no round trip
        assert pm.widenings == n
        assert pm.follow(["wc"]) == ["wc"] and {"wc", "moon"} <= _held(pm)
        subs = pm.subscriptions
        with pytest.raises(errors.UnknownFrameError, match="atlantis") as ei:
            pm.lookup("sun", "atlantis", 0.0)
        assert ei.value.field == "source"
        with pytest.raises(errors.UnknownFrameError, match="atlantis"):
            pm.follow("atlantis")
        with pytest.raises(errors.InvalidNameError) as ei:
            pm.follow(["bad name"])
        assert ei.value.field == "follow"
        assert pm.subscriptions == subs and "atlantis" not in pm.followed
        pm.unfollow(["wc"])
        assert "wc" not in pm and "moon" not in pm and pm.subscriptions == subs - 2
    with c.listener(frames=["wa"], max_frames=5) as small:
        with pytest.raises(errors.LimitExceededError, match="max_frames=5") as ei:
            small.follow(["wb"])  # wb, jupiter: 7 frames
        assert ei.value.field == "follow" and small.followed == ["wa"] and small.subscriptions == 4
    with pytest.raises(errors.UnknownFrameError, match="nowhere"):
        c.listener(frames=["wa", "nowhere"])


def test_a_followed_frame_reparented_into_a_branch_not_held(server, client_factory):
    """A followed frame moved under a frame the mirror does not hold: the mirror widens to
    the new ancestors and drops the old ones it no longer needs; answers stay the server's."""
    c = client_factory(server, client_id="reparent")
    c.define("rbase", "mars", FixedMotion([0.01, 0.0, 0.0]))
    c.define("rv", "earth", _sampled())
    with c.listener(frames=["rv"]) as pm:
        assert _held(pm) == {"rv", *EARTH_UP}
        c.redefine("rv", _sampled(3.0), parent="rbase")
        assert pm.wait_for(lambda t: "rv" in t and t.frame("rv").parent == "rbase", 10.0)
        assert pm.wait_for(lambda t: not pm._loading and not pm._refetch, 5.0)
        assert _held(pm) == {"rv", "rbase", "mars", "sun", "ssb"} and pm.subscriptions == 5
        assert pm.refetches >= 1 and pm.divergences == 0
        _caught_up(pm, c, "rv")
        assert _same_bits(pm.lookup("ssb", "rv", 1.0).transform, c.lookup("ssb", "rv", 1.0).transform)
        c.update("rv", [7.0], [[3.5, 0.0, 0.0]])  # the chain goes on from the refetched snapshot
        c.flush()
        _caught_up(pm, c, "rv")
        assert len(pm.tree.frame("rv").motion) == 4


def test_an_ancestor_reparented_into_a_branch_not_held(server, client_factory):
    """A held ancestor (not followed) moved under a frame not held: the followed frame below it
    keeps its place, the mirror widens to the ancestor's new ancestry and drops the old one."""
    c = client_factory(server, client_id="anc-reparent")
    c.define("abase", "neptune", FixedMotion([0.0, 0.02, 0.0]))
    c.define("amid", "earth", FixedMotion([0.01, 0.0, 0.0]))
    c.define("aleaf", "amid", _sampled())
    with c.listener(frames=["aleaf"]) as pm:
        assert _held(pm) == {"aleaf", "amid", *EARTH_UP}
        c.redefine("amid", FixedMotion([0.0, 0.0, 0.03]), parent="abase")
        assert pm.wait_for(lambda t: "amid" in t and t.frame("amid").parent == "abase", 10.0)
        assert pm.wait_for(lambda t: not pm._loading and not pm._refetch, 5.0)
        assert _held(pm) == {"aleaf", "amid", "abase", "neptune", "sun", "ssb"} and pm.subscriptions == 6
        _caught_up(pm, c, "amid")
        assert _same_bits(pm.lookup("ssb", "aleaf", 1.0).transform, c.lookup("ssb", "aleaf", 1.0).transform)


def test_removal_definition_again_and_an_ancestor_removed(server, client_factory):
    """A followed frame removed: the mirror lacks it (and its ancestors it no longer needs) but
    follows it still; defined again elsewhere it comes back with its new ancestors. An ancestor
    held only for removed frames goes with them."""
    c = client_factory(server, client_id="removal")
    c.define("mid", "earth", FixedMotion([0.0, 1.0, 0.0]))
    c.define("leaf", "mid", _sampled())
    with c.listener(frames=["leaf"]) as pm:
        assert _held(pm) == {"leaf", "mid", *EARTH_UP}
        c.remove("leaf")
        assert pm.wait_for(lambda t: "leaf" not in t, 10.0)
        assert _held(pm) == {"ssb"} and pm.followed == ["leaf"] and pm.subscriptions == 2  # ssb and leaf's key
        with pytest.raises(errors.UnknownFrameError, match="leaf"):
            pm.lookup("ssb", "leaf", 0.0)
        c.remove("mid")
        c.define("leaf", "saturn", FixedMotion([0.0, 0.0, 2.0]))
        assert pm.wait_for(lambda t: "leaf" in t, 10.0)
        assert pm.wait_for(lambda t: not pm._loading and not pm._refetch, 5.0)
        assert _held(pm) == {"leaf", "saturn", "sun", "ssb"} and pm.divergences == 0
        assert _same_bits(pm.lookup("ssb", "leaf", 2.0).transform, c.lookup("ssb", "leaf", 2.0).transform)


def test_a_broken_chain_is_refetched_and_a_forged_event_undone(shared_server, client_factory, session_factory):
    """An event whose ``prev`` is not the mirror's last of that frame is not applied: the frame
    is fetched again, and the event, still continuing no chain after the snapshot, is dropped as
    a divergence. A forged event that continues the chain is applied, and undone by the server's
    next event of that frame (its ``prev`` no longer matches: the frame is fetched again)."""
    c = client_factory(shared_server, client_id="forge-partial")
    c.define("fp", "earth", _sampled())
    forger = session_factory(shared_server.port)
    with c.listener(frames=["fp"]) as pm:
        last = pm.frame_seq["fp"]
        bogus = {"v": 1, "event": "updated", "name": "fp", "server_id": pm.server_id,
                 "samples": {"t": np.array([50.0]), "position": np.array([[9.0, 9.0, 9.0]])}}
        r0, d0 = pm.refetches, pm.divergences
        forger.put("rfm/frames/fp", codec.encode({**bogus, "seq": last + 10_000, "prev": last + 9_000}))
        # fetched again; after the snapshot the event still continues no chain: not the server's
        assert pm.wait_for(lambda t: pm.refetches == r0 + 1 and pm.divergences == d0 + 1, 10.0)
        assert pm.wait_for(lambda t: not pm._refetch and not pm._loading, 10.0)
        assert len(pm.tree.frame("fp").motion) == 3  # not applied
        with pm._lock:
            last = pm.frame_seq["fp"]
        forger.put("rfm/frames/fp", codec.encode({**bogus, "seq": last + 1, "prev": last}))
        assert pm.wait_for(lambda t: len(t.frame("fp").motion) == 4, 10.0)  # it looked like the server's
        c.update("fp", [3.0], [[1.3, 0.6, 0.0]])
        c.flush()
        # the forged sample is gone: the server's next event broke its chain (or, when the forged
        # seq was the one the server gave its event, showed two different events of one seq; the
        # mirror's frame_seq then equals the server's before that event arrives, so wait on the
        # samples themselves)
        assert pm.wait_for(lambda t: len(t.frame("fp").motion) == 4 and _last_t(pm, "fp") == 3.0
                           and not pm._refetch and not pm._loading, 10.0), \
            f"the forged sample stayed: last t {_last_t(pm, 'fp')}"
        _caught_up(pm, c, "fp")
        assert _same_bits(pm.lookup("ssb", "fp", 2.5).transform, c.lookup("ssb", "fp", 2.5).transform)


def test_a_restarted_server_reloads_the_followed_set(server_factory, client_factory, tmp_path):
    """A new server id: the followed set is loaded again from the new server (a resync), whose
    chains start again; the updates after the restart are applied."""
    snap = tmp_path / "snap.msgpack"
    srv = server_factory("--snapshot", str(snap))
    c = client_factory(srv, client_id="restart")
    c.define("rs", "earth", _sampled())
    with c.listener(frames=["rs"]) as pm:
        sid, r0 = pm.server_id, pm.resyncs
        srv.kill()
        server_factory("--snapshot", str(snap), port=srv.port)
        assert pm.wait_for(lambda t: pm.server_id != sid and pm.synced.is_set(), 30.0)
        assert pm.resyncs > r0 and _held(pm) == {"rs", *EARTH_UP}
        assert c.reannounced.wait(20.0)
        c.update("rs", [3.0], [[1.3, 0.0, 0.0]])
        c.flush()
        _caught_up(pm, c, "rs")
        assert _last_t(pm, "rs") == 3.0
        assert _same_bits(pm.lookup("ssb", "rs", 2.5).transform, c.lookup("ssb", "rs", 2.5).transform)


# ---------------------------------------------------------------------- same answers, less traffic
def test_answers_are_bit_identical_to_the_server_and_a_full_mirror(shared_server, client_factory):
    c = client_factory(shared_server, client_id="bits")
    c.define("bv", "earth", _sampled(n=20))
    c.define("bv/nav", "bv", {"kind": "fixed", "position": [1e-7, 2e-7, 0.0], "orientation": [0.6, 0.0, 0.8, 0.0]},
             length_unit="km")
    c.define("bt", "moon", _sampled(0.5, n=20))
    with c.listener(frames=["bv/nav"]) as pm, c.listener() as full:
        assert full.wait_for(lambda t: "bt" in t, 5.0)
        for t in (0.0, 3.25, 7.5, 18.999):
            for order in (1, 2, 3):
                want = c.lookup("bt", "bv/nav", t, order).transform
                assert _same_bits(pm.lookup("bt", "bv/nav", t, order).transform, want)
                assert _same_bits(full.lookup("bt", "bv/nav", t, order).transform, want)
            x = np.array([[1.0, 2.0, 3.0, 0.1, 0.2, 0.3]])
            assert pm.transform("ssb", "bv/nav", t, x).tobytes() == c.transform("ssb", "bv/nav", t, x).tobytes()


def _grid_network(path: Any, groups: int, per_group: int) -> None:
    """A network file: the default solar system plus ``groups`` fixed frames under the Earth
    with ``per_group`` fixed frames each (names ``gNNN`` and ``gNNN/sNNN``)."""
    from clients.processes import write_grid_network

    write_grid_network(path, groups, per_group)


def test_a_partial_mirror_receives_under_one_percent_of_a_full_mirrors_traffic(server_factory, client_factory,
                                                                              tmp_path):
    """The bench's measurement, smaller (bench/bench_mirror_traffic.py has the 10,000-frame
    one): 1,000 frames of which 200 move; a mirror of one vehicle's path receives at most 1 %
    of a full mirror's messages and bytes, and answers the same bits."""
    net = tmp_path / "grid.toml"
    _grid_network(net, 20, 39)  # 20 + 780 static frames with the solar system's
    srv = server_factory("--network", str(net))
    c = client_factory(srv, client_id="traffic")
    movers = [f"m{i:03d}" for i in range(200)]
    for i, m in enumerate(movers):
        c.define(m, f"g{i % 20:03d}", _sampled(1e-6 * i, n=1))
    with c.listener(frames=["m007"]) as pm, c.listener() as full:
        assert len(full.frames()) > 1000 and len(pm.frames()) == 5
        e0, b0, f0, fb0 = pm.received_events, pm.received_bytes, full.received_events, full.received_bytes
        rounds = 3
        for k in range(1, rounds + 1):
            for i, m in enumerate(movers):
                c.update(m, [float(k)], [[1e-6 * i + 1e-7 * k, 0.0, 0.0]])
        c.flush()
        seq = c.request("sync", {"v": 1, "seq": 0})["seq"]
        assert full.wait_for(lambda t: full.last_seq >= seq, 20.0)
        _caught_up(pm, c, "m007")
        msgs, nbytes = pm.received_events - e0, pm.received_bytes - b0
        fmsgs, fbytes = full.received_events - f0, full.received_bytes - fb0
        assert fmsgs == rounds * len(movers) and msgs == rounds
        assert msgs <= 0.01 * fmsgs and nbytes <= 0.01 * fbytes, (msgs, fmsgs, nbytes, fbytes)
        for t in (0.5, 1.5, 2.75):
            want = c.lookup("ssb", "m007", t).transform
            assert _same_bits(pm.lookup("ssb", "m007", t).transform, want)
            assert _same_bits(full.lookup("ssb", "m007", t).transform, want)


class _Link:
    """What a mirror needs of its connection, over a plain session: for a peer that plays a
    server whose snapshots lack ``last`` (RfmClient would not connect to it)."""

    def __init__(self, session: Any, prefix: str) -> None:
        self.session, self.prefix, self.timeout_s = session, prefix, 5.0

    def request(self, kind: str, msg: dict[str, Any], timeout_s: float | None = None) -> dict[str, Any]:
        raise errors.ServerUnavailableError(f"no {kind} here")

    def _forget_listener(self, lst: Any) -> None:
        pass


def test_a_server_whose_snapshots_lack_last_is_refused_with_a_clear_error(shared_server, session_factory):
    """A server whose snapshots carry no ``last`` (played by a queryable answering so): the
    partial mirror refuses to start, naming the field."""
    older = session_factory(shared_server.port)

    def answer(query: Any) -> None:
        with query:
            name = str(query.key_expr).split("/frames/", 1)[1]
            query.reply(query.key_expr, codec.encode({
                "v": 1, "event": "snapshot", "name": name, "seq": 3, "server_id": "older",
                "frame": {"name": name, "parent": None, "motion": None, "length_unit": "m", "time_unit": "s"}}))

    q = older.declare_queryable("older/frames/**", answer)
    try:
        link = _Link(session_factory(shared_server.port), "older")
        with pytest.raises(errors.InvalidMessageError, match="older than partial mirrors") as ei:
            PartialMirror(link, ["root"])
        assert ei.value.field == "last"
    finally:
        q.undeclare()


def test_events_during_a_refetch_are_buffered_and_none_is_lost(shared_server, client_factory, session_factory):
    """A stream of 1,000 updates of a followed frame with chain breaks forged into it twice:
    a break fetches the frame again while the stream goes on; the events buffered meanwhile are
    replayed after the snapshot (the forged ones dropped), so the mirror ends with exactly the
    server's samples."""
    c = client_factory(shared_server, client_id="flood-partial")
    c.define("fl", "earth", {**_sampled(n=1), "max_samples": 5000})
    forger = session_factory(shared_server.port)
    with c.listener(frames=["fl"]) as pm:
        r0, d0 = pm.refetches, pm.divergences
        for k in range(1, 1001):
            c.update("fl", [float(k)], [[1.0 + 1e-4 * k, 0.0, 0.0]])
            if k in (300, 700):
                forger.put("rfm/frames/fl", codec.encode({
                    "v": 1, "event": "stale", "name": "fl", "server_id": pm.server_id, "stale": True,
                    "seq": 10_000_000 + k, "prev": 9_999_999}))
        c.flush()
        _caught_up(pm, c, "fl", 20.0)
        assert pm.wait_for(lambda t: not pm._refetch and not pm._loading, 10.0)
        # one fetch per break, or one for both when the second came while the first was fetched;
        # each forged event, replayed after the snapshot, continues no chain: dropped
        assert r0 + 1 <= pm.refetches <= r0 + 2 and pm.divergences == d0 + 2
        want = np.asarray(c.frame("fl")["motion"]["t"])
        with pm._lock:
            got = np.asarray(pm.tree.frame("fl").motion.to_dict()["t"])
            assert not pm.tree.frame("fl").stale
        assert got.tobytes() == want.tobytes() and len(got) == 1001


def test_concurrent_lookups_of_a_frame_not_held_widen_once(shared_server, client_factory):
    """Eight threads asking at once for a frame the mirror does not hold: all get the server's
    answer, and the mirror follows the frame once."""
    c = client_factory(shared_server, client_id="concurrent")
    c.define("cc-a", "earth", FixedMotion([1.0, 0.0, 0.0]))
    c.define("cc-b", "uranus", FixedMotion([0.0, 1.0, 0.0]))
    want = c.lookup("cc-b", "cc-a", 2.0).transform
    with c.listener(frames=["cc-a"]) as pm:
        w0 = pm.widenings
        start = threading.Barrier(8)
        results: list[Any] = []

        def ask() -> None:
            start.wait(10.0)
            try:
                results.append(pm.lookup("cc-b", "cc-a", 2.0).transform)
            except Exception as exc:  # noqa: BLE001 -- collected, asserted below
                results.append(exc)

        threads = [threading.Thread(target=ask) for _ in range(8)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(20.0)
        assert len(results) == 8 and all(not isinstance(r, Exception) and _same_bits(r, want) for r in results), results
        assert pm.widenings == w0 + 1 and pm.followed == ["cc-a", "cc-b"]


def test_a_global_frame_below_the_root_is_held_and_orients_the_answers(server_factory, client_factory, tmp_path):
    """With the server's global frame below the root (here the Earth), the partial mirror holds
    its ancestry too and orients its tree the same way: the answers are the server's bits."""
    from clients.processes import REPO

    net = tmp_path / "earth-global.toml"
    net.write_text((REPO / "deploy/frames/solar_system.toml").read_text().replace(
        'time_unit = "s"\n', 'time_unit = "s"\nglobal_frame = "earth"\n', 1))
    srv = server_factory("--network", str(net))
    c = client_factory(srv, client_id="global")
    c.define("gm", "mars", _sampled(0.3, n=5))
    with c.listener(frames=["gm"]) as pm:
        assert pm.global_frame == "earth" and pm.tree.global_frame == "earth"
        assert _held(pm) == {"gm", "mars", "earth", "sun", "ssb"}
        for t in (0.5, 2.25):
            for target in ("ssb", "sun", "earth"):
                assert _same_bits(pm.lookup(target, "gm", t, 3).transform, c.lookup(target, "gm", t, 3).transform)


def test_frames_query_ancestors_in_process():
    """``frames_query`` with ``ancestors``: a plain name gets its ancestry (parent first, each
    with ``last``); a pattern gets its matches only; an unknown name is refused."""
    svc = FrameService(FrameTree("root"), server_id="s")
    svc.tree.add_from_dict({"name": "a", "parent": "root", "motion": {"kind": "fixed", "position": [1.0, 0.0, 0.0]}})
    svc.tree.add_from_dict({"name": "a/b", "parent": "a", "motion": {"kind": "fixed", "position": [0.0, 1.0, 0.0]}})
    with svc.lock:
        svc._event("updated", "a")
    r = svc.frames_query("a/b", lambda n: n == "a/b", ancestors=True)
    assert [n for n, _ in r.replies] == ["a/b", "a", "root"]
    assert [m["last"] for _, m in r.replies] == [0, 1, 0]
    r = svc.frames_query("a/*", lambda n: n == "a/b", ancestors=True)
    assert [n for n, _ in r.replies] == ["a/b"]
    assert not svc.frames_query("zz", lambda n: False, ancestors=True).ok


# ---------------------------------------------------------------------- structure churn
def _settled_like_the_server(pm: PartialMirror, c: Any, leaf: str, timeout_s: float = 15.0) -> None:
    """Wait until ``pm`` holds, for ``leaf`` and each of its ancestors on the server, the frame's
    last event (the server's ``last``) with nothing buffered or to fetch; then its held frames
    are exactly that ancestry (and the global frame's), the definitions are the server's and a
    lookup is the server's bits."""
    chain = c.path("ssb", leaf)[:-1]  # leaf .. the child of ssb (ssb: the global frame's ancestry)
    want = {n: _server_last(c, n) for n in chain}
    ok = pm.wait_for(lambda t: not pm._loading and not pm._refetch
                     and all(pm.frame_seq.get(n) == s and n in t for n, s in want.items()), timeout_s)
    with pm._lock:
        state = (sorted(pm.tree.frames()), dict(pm.frame_seq))
    assert ok, f"mirror {state}, server {want}"
    assert _held(pm) == {*chain, "ssb"}
    for n in chain:
        mine = pm.definition(n)
        theirs = c.frame(n)
        assert mine == {k: theirs[k] for k in mine}, n
    assert _same_bits(pm.lookup("ssb", leaf, 0.5).transform, c.lookup("ssb", leaf, 0.5).transform)
    assert pm._worker.is_alive() and pm.worker_errors == 0 and pm.divergences == 0


def test_a_followed_frame_removed_and_defined_again_with_its_ancestors_repeatedly(server, client_factory):
    """Six times: remove the followed frame and its parent, define both again (under the same
    grandparent). The mirror drops the branch and fetches it again each time, its worker lives
    (no exception), and it ends holding exactly the server's frames and answers."""
    c = client_factory(server, client_id="churn")
    c.define("cp", "ssb", FixedMotion([1.0, 0.0, 0.0]))
    c.define("cq", "cp", FixedMotion([2.0, 0.0, 0.0]))
    c.define("cq/c", "cq", FixedMotion([3.0, 0.0, 0.0]))
    with c.listener(frames=["cq/c"]) as pm:
        r0 = pm.refetches
        for i in range(6):
            c.remove("cq/c")
            c.remove("cq")
            c.define("cq", "cp", FixedMotion([float(i), 0.5, 0.0]))
            c.define("cq/c", "cq", FixedMotion([5.0, 0.0, float(i)]))
        _settled_like_the_server(pm, c, "cq/c")
        assert pm.refetches > r0  # the branch came back by fetches, not by luck
        np.testing.assert_array_equal(pm.lookup("ssb", "cq/c", 0.0).transform.translation, [11.0, 0.5, 5.0])


def test_a_short_storm_of_structure_changes_ends_like_the_server(server, client_factory):
    """120 seeded random structure changes around a followed frame (removals, definitions again
    under other parents, re-parentings of it and its ancestors, new motions), with lookups
    between them: the worker lives and the mirror ends equal to the server."""
    import random

    rnd = random.Random(7)
    c = client_factory(server, client_id="storm")
    fx = lambda x: FixedMotion([x, 0.0, 0.0])  # noqa: E731
    c.define("sp", "ssb", fx(1.0))
    c.define("sp2", "ssb", fx(100.0))
    c.define("sq", "sp", fx(2.0))
    c.define("sq/c", "sq", fx(3.0))
    with c.listener(frames=["sq/c"]) as pm:
        for i in range(120):
            k = rnd.randrange(6)
            if k == 0:
                c.remove("sq/c")
                c.define("sq/c", "sq", fx(rnd.random()))
            elif k == 1:
                c.redefine("sq", parent=rnd.choice(["sp", "sp2", "ssb"]))
            elif k == 2:
                c.redefine("sp", motion=fx(rnd.random() * 10))
            elif k == 3:
                if c.frame("sq/c")["parent"] != "sq":
                    c.redefine("sq/c", parent="sp")
                c.remove("sq/c")
                c.remove("sq")
                c.define("sq", rnd.choice(["sp", "sp2"]), fx(rnd.random()))
                c.define("sq/c", "sq", fx(5.0))
            elif k == 4:
                c.redefine("sq/c", parent=rnd.choice(["sq", "sp", "sp2"]))
            else:
                c.redefine("sp2", motion=fx(rnd.random() * 10))
            if i % 10 == 0:
                try:  # a lookup during the storm: the mirror may lag, but answers or refuses cleanly
                    pm.lookup("ssb", "sq/c", 0.0)
                except errors.UnknownFrameError:
                    pass
        _settled_like_the_server(pm, c, "sq/c")


def test_an_unexpected_exception_in_the_worker_is_logged_once_and_resynchronised(server, client_factory, caplog):
    """A bug in the worker (an exception injected into the merge of a fetch, twice in a row) is
    logged once with its traceback, the mirror loads everything again, and the worker goes on:
    later changes reach the mirror."""
    import logging

    c = client_factory(server, client_id="worker-bug")
    c.define("wp", "ssb", FixedMotion([1.0, 0.0, 0.0]))
    c.define("wq", "wp", FixedMotion([2.0, 0.0, 0.0]))
    with c.listener(frames=["wq"]) as pm:
        real, fails = pm._merge, [2]

        def broken(*a: Any, **kw: Any) -> None:
            if fails[0]:
                fails[0] -= 1
                raise RuntimeError("injected merge failure")
            real(*a, **kw)

        pm._merge = broken  # type: ignore[method-assign]
        r0 = pm.resyncs
        with caplog.at_level(logging.DEBUG, logger="rfm.client"):
            c.remove("wq")
            c.define("wq", "mars", FixedMotion([4.0, 0.0, 0.0]))  # a parent not held: a fetch
            assert pm.wait_for(lambda t: pm.resyncs > r0 and pm.synced.is_set() and "wq" in t, 15.0)
        errs = [r for r in caplog.records if r.levelno >= logging.ERROR]
        assert len(errs) == 1 and "injected merge failure" in errs[0].getMessage() and errs[0].exc_info
        assert pm.worker_errors == 2 and pm._worker.is_alive()
        pm.worker_errors = 0
        c.redefine("wq", parent="wp")
        _settled_like_the_server(pm, c, "wq")
