"""A full mirror with direct samples (``client.listener(direct=True)``) on a real server over
zenoh on 127.0.0.1: owners' updates applied on arrival, never a sample the server did not take,
and the same answers as the server's events alone."""

from __future__ import annotations

import itertools
import threading
import time
from collections import deque

import numpy as np
import pytest
import zenoh

from clients.mirror import TreeListener
from rfm_server.frames import errors
from rfm_server.protocol import codec

SAMPLED = {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]], "max_samples": 200}


@pytest.fixture(scope="module")
def gathering_server(tmp_path_factory):
    """One server for the module whose updates gather 20 ms before it takes them: its events
    always come after the owners' updates reach the mirrors, so the direct path is exercised
    whatever the machine's load (on a default server either may come first)."""
    from clients.processes import start_server

    srv = start_server("--update-coalesce-ms", "20", log_path=tmp_path_factory.mktemp("gathering") / "server.log")
    try:
        yield srv
    finally:
        srv.kill()


class Recording(TreeListener):
    """A direct mirror that notes the times of every sample it applied on arrival."""

    def __init__(self, client, **kw):
        self.direct_times: list[float] = []
        self.held_then: list[float] = []  # the newest sample the mirror's tree held at that moment
        super().__init__(client, **kw)

    def _direct_applied(self, name, ts):
        self.direct_times.extend(ts)
        self.held_then.append(self.tree.frame(name).motion.window[1])


def _times(lst: TreeListener, name: str) -> list[float]:
    with lst._lock:
        m = lst.tree.frame(name).motion
        return list(getattr(m, "edges", [None])[0].motion._t if hasattr(m, "edges") else m._t)


def _paced_updates(owner, name: str, ks, wait_each) -> None:
    """One update per k, each after the previous one's server event reached ``wait_each``."""
    for k in ks:
        owner.update(name, float(k), np.array([[float(k), 2.0 * k, 0.5]]))
        assert wait_each(k), f"sample {k} never reached the mirrors"


@pytest.mark.parametrize("where", ["gathering", "default", "as they come"])
def test_direct_samples_end_equal_to_the_servers(where, gathering_server, shared_server, server_factory,
                                                 client_factory):
    """Paced updates: a direct mirror and an events-only mirror end holding the same samples,
    answering the same bits as the server; on the gathering server most samples were applied on
    arrival (on the default server, 2 ms, or one taking each update as it comes,
    ``--update-coalesce-ms 0``, the server's event may come first: then the sample is held)."""
    srv = {"gathering": gathering_server, "default": shared_server}.get(where) or server_factory(
        "--update-coalesce-ms", "0")
    owner = client_factory(srv)
    watcher = client_factory(srv)
    owner.define("dm-a", "earth", SAMPLED)
    direct = Recording(watcher, direct=True)
    plain = watcher.listener()
    try:
        for m in (direct, plain):
            assert m.wait_for(lambda t: "dm-a" in t, 10)

        def both(k):
            return all(m.wait_for(lambda t: t.frame("dm-a").motion.window[1] >= k, 10) for m in (direct, plain))

        _paced_updates(owner, "dm-a", range(1, 61), both)
        owner.flush(10)
        if where == "gathering":  # the session is learnt from the server's first event; then direct
            assert direct.direct_applied >= 50, (direct.direct_applied, direct.direct_times[:5])
        # each sample applied on arrival was in the mirror's tree from that moment
        assert direct.held_then == direct.direct_times
        assert direct.direct_rollbacks == 0 and direct.divergences == 0
        assert _times(direct, "dm-a") == _times(plain, "dm-a") == [float(k) for k in range(0, 61)]
        for t in (0.5, 17.25, 59.0, 60.0):
            a = direct.lookup("earth", "dm-a", t).transform
            b = plain.lookup("earth", "dm-a", t).transform
            c = owner.lookup("earth", "dm-a", t).transform
            assert np.array_equal(a.matrix, b.matrix) and np.array_equal(a.offset, b.offset)
            assert np.array_equal(a.offset, c.offset)
        assert direct.verify()
        with direct._lock:
            assert not any(direct._provisional.values())
    finally:
        direct.close()


def test_a_sample_the_server_refuses_is_rolled_back(gathering_server, client_factory):
    """The owner's own session publishes a sample the server refuses (its ``sent`` hours off the
    server's clock) and the direct mirror takes it on arrival; the next event of the frame shows
    the server passed it over: rolled back (resync), the mirror ends holding the server's
    samples only."""
    owner = client_factory(gathering_server)
    watcher = client_factory(gathering_server)
    owner.define("dm-b", "earth", SAMPLED)
    direct = Recording(watcher, direct=True)
    try:
        assert direct.wait_for(lambda t: "dm-b" in t, 10)
        _paced_updates(owner, "dm-b", range(1, 6),
                       lambda k: direct.wait_for(lambda t: t.frame("dm-b").motion.window[1] >= k, 10))
        assert direct.wait_for(lambda t: direct.direct_applied > 0, 5), "the owner's session was never confirmed"
        with owner._lock:  # the session's next seq (taken: the owner's next update has the one after it)
            owner._seq += 1
            seq = owner._seq
        bad = {"v": 1, "name": "dm-b", "client_id": owner.client_id, "session": owner.session_id, "seq": seq,
               "sent": 1.0, "samples": {"t": np.array([5.5]), "position": np.array([[9.0, 9.0, 9.0]])}}
        owner.session.put(f"{owner.prefix}/update/{owner.client_id}/dm-b", codec.encode(bad))
        assert owner.wait_refusals(1, 10), "the server did not refuse the off-clock sample"
        assert owner.refusals[-1].field == "sent"
        # the mirror takes it on arrival (its session is the owner's, confirmed)
        assert direct.wait_for(lambda t: 5.5 in direct.direct_times, 10), direct.direct_times
        _paced_updates(owner, "dm-b", [6], lambda k: direct.wait_for(
            lambda t: direct.direct_rollbacks >= 1 and direct.synced.is_set() and t.frame("dm-b").motion.window[1] >= 6,
            10))
        assert direct.direct_rollbacks == 1 and direct.divergences == 0
        assert _times(direct, "dm-b") == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
        assert np.array_equal(direct.lookup("earth", "dm-b", 6.0).transform.offset,
                              owner.lookup("earth", "dm-b", 6.0).transform.offset)
    finally:
        direct.close()


def test_an_impostor_session_on_the_owners_key_is_never_applied(gathering_server, client_factory):
    """A second session publishing on the owner's key with the owner's client id but its own
    session id: the server refuses it, and the direct mirror never applies it, not even for a
    moment (its samples are remembered only as candidates the server never confirms)."""
    owner = client_factory(gathering_server)
    watcher = client_factory(gathering_server)
    owner.define("dm-c", "earth", SAMPLED)
    direct = Recording(watcher, direct=True)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", f'["{gathering_server.endpoint}"]')
    impostor = zenoh.open(conf)
    try:
        assert direct.wait_for(lambda t: "dm-c" in t, 10)
        _paced_updates(owner, "dm-c", range(1, 4),
                       lambda k: direct.wait_for(lambda t: t.frame("dm-c").motion.window[1] >= k, 10))
        forged = {"v": 1, "name": "dm-c", "client_id": owner.client_id, "session": "f" * 32, "seq": 1,
                  "samples": {"t": np.array([3.5]), "position": np.array([[7.0, 7.0, 7.0]])}}
        impostor.put(f"{owner.prefix}/update/{owner.client_id}/dm-c", codec.encode(forged))
        assert owner.wait_refusals(1, 10), "the server did not refuse the impostor"
        _paced_updates(owner, "dm-c", [4], lambda k: direct.wait_for(
            lambda t: t.frame("dm-c").motion.window[1] >= 4, 10))
        assert 3.5 not in direct.direct_times and 3.5 not in _times(direct, "dm-c")
        assert direct.direct_rollbacks == 0 and direct.divergences == 0
    finally:
        impostor.close()
        direct.close()


def test_a_burst_far_ahead_of_the_servers_events_never_outruns_the_window(gathering_server, client_factory):
    """300 updates as fast as the owner can send them into a frame keeping 100 samples: the
    direct mirror takes at most half a window ahead of the server's events, then waits for them;
    no rollback, no divergence, the server's 100 samples at the end."""
    owner = client_factory(gathering_server)
    watcher = client_factory(gathering_server)
    owner.define("dm-d", "earth", {**SAMPLED, "max_samples": 100})
    direct = Recording(watcher, direct=True)
    try:
        assert direct.wait_for(lambda t: "dm-d" in t, 10)
        _paced_updates(owner, "dm-d", [1], lambda k: direct.wait_for(lambda t: t.frame("dm-d").motion.window[1] >= 1, 10))
        for k in range(2, 302):
            owner.update("dm-d", float(k), np.array([[float(k), 0.0, 0.0]]))
        owner.flush(10)
        assert direct.wait_for(lambda t: t.frame("dm-d").motion.window[1] >= 301, 10)
        assert direct.direct_rollbacks == 0 and direct.divergences == 0
        assert _times(direct, "dm-d") == [float(k) for k in range(202, 302)]
    finally:
        direct.close()


def test_direct_is_for_the_full_mirror(shared_server, client_factory):
    c = client_factory(shared_server)
    with pytest.raises(TypeError, match="direct"):
        c.listener(frames=["earth"], direct=True)
    with pytest.raises(errors.UnknownFrameError):
        with c.listener(direct=True) as m:
            m.lookup("earth", "no-such-frame", 0.0)


def test_a_server_gathering_updates_applies_them_all_in_order_after_the_direct_mirror(server_factory, client_factory):
    """``rfm-server --update-coalesce-ms 5``: while a direct mirror follows, the server takes
    updates every 5 ms (it logs that it gathers); every one is applied in order and
    acknowledged, and the direct mirror holds samples before their events."""
    srv = server_factory("--update-coalesce-ms", "5")
    owner = client_factory(srv)
    watcher = client_factory(srv)
    owner.define("dm-e", "earth", SAMPLED)
    direct = Recording(watcher, direct=True)
    plain = watcher.listener()
    try:
        for m in (direct, plain):
            assert m.wait_for(lambda t: "dm-e" in t, 10) and m.wait_synced(10)
        # updates until the server logs that it gathers (it knows of the direct mirror: its
        # matching status may follow the mirror's subscription a moment later)
        for k in itertools.count(1):
            owner.update("dm-e", float(k), np.array([[float(k), 0.0, 0.0]]))
            assert plain.wait_for(lambda t: t.frame("dm-e").motion.window[1] >= k, 10)
            if _gathering_logged(srv):
                break
            assert k < 200, "the server never gathered while a direct mirror followed"
        first = k + 1
        # the direct mirror has the first event too: it confirmed the owner's session
        assert direct.wait_for(lambda t: t.frame("dm-e").motion.window[1] >= first - 1, 10)
        for k in range(first, first + 50):
            owner.update("dm-e", float(k), np.array([[float(k), 0.0, 0.0]]))
        flow = owner.flush(10)
        assert flow["unacknowledged"] == 0 and flow["refused"] == 0, flow
        for m in (direct, plain):
            assert m.wait_for(lambda t: t.frame("dm-e").motion.window[1] >= first + 49, 10)
        assert _times(direct, "dm-e") == _times(plain, "dm-e") == [float(k) for k in range(0, first + 50)]
        assert direct.direct_applied > 0 and direct.direct_rollbacks == 0 and direct.divergences == 0
    finally:
        direct.close()


def _gathering_logged(srv, gathering: bool = True) -> bool:
    """Whether the server's last ``update_gathering`` line read so far says it gathers
    (``gathering``; a thread of this process reads the server's log: a line may come later)."""
    lines = [e for e in srv.log_events() if e.get("event") == "update_gathering"]
    return bool(lines) and lines[-1].get("gathering") is gathering


def _wait_gathering_logged(srv, gathering: bool, timeout_s: float = 10.0) -> None:
    """Wait for the server's first ``update_gathering`` line saying ``gathering``."""
    from clients.processes import parse_log_line

    def says(line: str) -> bool:
        rec = parse_log_line(line)
        return rec is not None and rec.get("event") == "update_gathering" and rec.get("gathering") is gathering

    srv.wait_line(says, timeout_s, f"update_gathering {gathering}")


def _impostor_session(srv):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", f'["{srv.endpoint}"]')
    return zenoh.open(conf)


def _with_confirmed_owner(srv, client_factory, name):
    """An owner, a direct mirror (and an events-only one) that confirmed its session."""
    owner = client_factory(srv)
    watcher = client_factory(srv)
    owner.define(name, "earth", SAMPLED)
    direct = Recording(watcher, direct=True)
    plain = watcher.listener()
    assert direct.wait_for(lambda t: name in t, 10) and plain.wait_for(lambda t: name in t, 10)
    assert direct.wait_direct_keys(10)
    _paced_updates(owner, name, range(1, 4), lambda k: all(
        m.wait_for(lambda t: t.frame(name).motion.window[1] >= k, 10) for m in (direct, plain)))
    assert direct.direct_applied > 0
    return owner, direct, plain


@pytest.mark.parametrize("copy", ["times", "exact samples"])
def test_an_impostor_replaying_the_owners_update_never_gets_the_frames_trust(copy, gathering_server, client_factory):
    """An impostor session replays the owner's update (its times, or its samples bit for bit)
    with its own session id before the server's event: the server refuses it; the event matches
    the owner's update alone (or, exact copies, two sessions: neither is confirmed), so the
    impostor's next sample is never applied."""
    owner, direct, plain = _with_confirmed_owner(gathering_server, client_factory, f"dm-f-{copy[0]}")
    name = f"dm-f-{copy[0]}"
    imp = _impostor_session(gathering_server)
    key = f"{owner.prefix}/update/{owner.client_id}/{name}"

    def forged(t, pos, seq):
        return codec.encode({"v": 1, "name": name, "client_id": owner.client_id, "session": "f" * 32, "seq": seq,
                             "samples": {"t": np.array([t]), "position": np.array([pos])}})
    try:
        owner.update(name, 4.0, np.array([[4.0, 8.0, 0.5]]))
        imp.put(key, forged(4.0, [0.0, 0.0, 0.0] if copy == "times" else [4.0, 8.0, 0.5], 1))
        assert plain.wait_for(lambda t: t.frame(name).motion.window[1] >= 4, 10)
        assert direct.wait_for(lambda t: t.frame(name).motion.window[1] >= 4, 10)
        imp.put(key, forged(4.5, [1e6, 1e6, 1e6], 2))
        _paced_updates(owner, name, [5], lambda k: direct.wait_for(lambda t: t.frame(name).motion.window[1] >= 5, 10))
        assert 4.5 not in direct.direct_times and 4.5 not in _times(direct, name)
        assert direct._trusted.get(name) != "f" * 32
        assert direct.direct_rollbacks == 0 and direct.divergences == 0
    finally:
        imp.close()
        direct.close()


def test_an_impostors_far_future_sample_does_not_stop_the_direct_path(gathering_server, client_factory):
    owner, direct, plain = _with_confirmed_owner(gathering_server, client_factory, "dm-g")
    imp = _impostor_session(gathering_server)
    try:
        imp.put(f"{owner.prefix}/update/{owner.client_id}/dm-g", codec.encode(
            {"v": 1, "name": "dm-g", "client_id": owner.client_id, "session": "e" * 32, "seq": 1,
             "samples": {"t": np.array([1e9]), "position": np.array([[0.0, 0.0, 0.0]])}}))
        assert owner.wait_refusals(1, 10)
        n0 = direct.direct_applied
        _paced_updates(owner, "dm-g", range(4, 14), lambda k: direct.wait_for(
            lambda t: t.frame("dm-g").motion.window[1] >= k, 10))
        assert direct.direct_applied == n0 + 10
    finally:
        imp.close()
        direct.close()


def test_a_batch_or_a_motion_before_samples_makes_them_wait_for_its_event(gathering_server, client_factory):
    """``update_many`` then ``update`` of one frame, and ``update_motion`` then ``update``: the
    direct mirror does not take the later samples ahead of the batch or the motion (no rollback,
    no answer from the old motion); it ends holding the server's samples."""
    owner, direct, plain = _with_confirmed_owner(gathering_server, client_factory, "dm-h")
    try:
        owner.update_many([("dm-h", 4.0, np.array([[4.0, 8.0, 0.5]]))])
        owner.update("dm-h", 5.0, np.array([[5.0, 10.0, 0.5]]))
        owner.flush(10)
        for m in (direct, plain):
            assert m.wait_for(lambda t: t.frame("dm-h").motion.window[1] >= 5, 10)
        owner.update_motion("dm-h", {"kind": "sampled", "t": [10.0], "position": [[100.0, 0.0, 0.0]], "max_samples": 200})
        owner.update("dm-h", 11.0, np.array([[110.0, 0.0, 0.0]]))
        owner.flush(10)
        for m in (direct, plain):
            assert m.wait_for(lambda t: t.frame("dm-h").motion.window[1] >= 11, 10)
        assert 11.0 not in direct.direct_times
        assert direct.direct_rollbacks == 0 and direct.divergences == 0
        assert _times(direct, "dm-h") == _times(plain, "dm-h") == [10.0, 11.0]
        assert np.array_equal(direct.lookup("earth", "dm-h", 10.5).transform.offset,
                              owner.lookup("earth", "dm-h", 10.5).transform.offset)
    finally:
        direct.close()


@pytest.mark.parametrize("gathering_ms, pause", [("20", False), ("1000", True)])
def test_a_gathering_server_stopped_keeps_every_update_it_received(gathering_ms, pause, server_factory, tmp_path):
    """SIGTERM to a gathering server, idle (an acknowledged update) or while 10 updates gather
    in its channel: exit 0, and the restarted server holds every one of them."""
    from clients import connect
    from clients.processes import start_server

    snap = tmp_path / "snap.msgpack"
    srv = server_factory("--update-coalesce-ms", gathering_ms, "--snapshot", str(snap))
    with connect(srv.endpoint, client_id="gath-owner") as c:
        # another session's subscriber of owners' updates: the server gathers them (declared on
        # the owner's session, so the server knows it before the updates that follow)
        follower = c.session.declare_subscriber(f"{srv.prefix}/update/**", lambda sample: None)
        c.define("gath", "earth", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]]})
        n = 10 if pause else 1
        for k in range(1, n + 1):
            c.update("gath", float(k), np.array([[float(k), 0.0, 0.0]]))
        if pause:  # while they gather (1 s), not waiting for the network: the server's channel holds them
            assert not c.wait_refusals(1, 0.3)
        else:
            assert c.flush(10)["applied"] == 1
        done = threading.Event()
        rc = []
        threading.Thread(target=lambda: (rc.append(srv.terminate()), done.set()), daemon=True).start()
        flow = c.flush(10)
        assert done.wait(20)
        follower.undeclare()
    assert rc == [0], srv.log_text()[-2000:]
    assert flow["applied"] == n and flow["unacknowledged"] == 0, flow
    assert "Traceback" not in srv.log_text()
    srv2 = start_server("--snapshot", str(snap), log_path=tmp_path / "again.log")
    try:
        with connect(srv2.endpoint, client_id="gath-reader") as r:
            assert r.frame("gath")["motion"]["t"] == [float(k) for k in range(0, n + 1)]
    finally:
        srv2.kill()


def test_a_gathering_server_gathers_only_while_someone_takes_updates_directly(server_factory, client_factory):
    """``--update-coalesce-ms 1000``: with no direct mirror the server takes each update as it
    comes (its event well within the gathering time). While a direct mirror follows (here on
    the owner's own session, so the server knows it before the next update) the server logs
    that it gathers and takes updates once a second: the first one of a stream gathers that
    long after it came, the next one (sent as soon as the first one's event is seen) is taken
    at the next tick, about a second after the first was taken, the mirror holding its sample first
    (from the second update on: the first one's event confirms the owner's session to it).
    Once the mirror is closed, the tick under way ends and updates come through at once again,
    the server logging it."""
    srv = server_factory("--update-coalesce-ms", "1000")
    owner = client_factory(srv)
    owner.define("dm-g", "earth", SAMPLED)
    plain = client_factory(srv).listener()
    assert plain.wait_for(lambda t: "dm-g" in t, 10)
    seen_at: dict[float, float] = {}

    def event_after(k: float) -> float:
        t0 = time.monotonic()
        owner.update("dm-g", k, np.array([[k, 0.0, 0.0]]))
        assert plain.wait_for(lambda t: t.frame("dm-g").motion.window[1] >= k, 10), f"no event for sample {k}"
        seen_at[k] = time.monotonic()
        return seen_at[k] - t0

    assert event_after(1.0) < 0.5
    assert not _gathering_logged(srv)
    direct = Recording(owner, direct=True)
    try:
        assert direct.wait_for(lambda t: t.frame("dm-g").motion.window[1] >= 1.0, 10) and direct.wait_synced(10)
        assert direct.wait_direct_keys(10)  # (declared on the owner's session: ahead of its next update)
        assert event_after(2.0) >= 0.999  # (its event confirms the owner's session to the mirror)
        _wait_gathering_logged(srv, True)
        assert direct.wait_for(lambda t: t.frame("dm-g").motion.window[1] >= 2.0, 10)
        event_after(3.0)
        # taken at the tick after the one that took sample 2 (that tick began before its event was
        # published: a second after, less the event's own delay; taken as it came, a moment after)
        assert seen_at[3.0] - seen_at[2.0] >= 0.5, seen_at
        assert direct.direct_times == [3.0]
    finally:
        direct.close()
    event_after(4.0)  # taken when the tick under way ends (at most a second)
    assert event_after(5.0) < 0.5
    _wait_gathering_logged(srv, False)  # (the first such line: it follows the one saying true)
    assert _gathering_logged(srv, False)
    assert owner.flush(10)["refused"] == 0


def test_an_owners_old_session_is_trusted_no_more_once_it_is_gone(server_factory, client_factory):
    """An owner confirmed at a direct mirror closes (the server flags its frame stale) and its
    client id connects again in a new session, redefining the frame: an impostor publishing on
    the owner's key under the old session's id (readable by any subscriber) is not applied on
    arrival, not even provisionally; the new session's samples go direct again once an event
    of its own confirms it."""
    srv = server_factory("--update-coalesce-ms", "20")
    owner = client_factory(srv, client_id="dm-old-owner")
    watcher = client_factory(srv)
    owner.define("dm-o", "earth", SAMPLED)
    forged: list[bytes] = []
    seen_forged = threading.Event()

    class Watching(Recording):
        def _direct_update(self, cid, name, raw):
            out = super()._direct_update(cid, name, raw)
            if forged and raw == forged[0]:
                seen_forged.set()
            return out

    direct = Watching(watcher, direct=True)
    imp = _impostor_session(srv)
    try:
        assert direct.wait_for(lambda t: "dm-o" in t, 10)
        _paced_updates(owner, "dm-o", range(1, 4), lambda k: direct.wait_for(
            lambda t: t.frame("dm-o").motion.window[1] >= k, 10))
        assert direct.direct_times, "the first owner's samples never went direct"
        old_session = owner.session_id
        owner.close()
        assert direct.wait_for(lambda t: t.frame("dm-o").stale, 10)
        owner2 = client_factory(srv, client_id="dm-old-owner")
        owner2.redefine("dm-o", {**SAMPLED, "t": [10.0]})
        assert direct.wait_for(lambda t: t.frame("dm-o").motion.window[0] == 10.0, 10)
        before = list(direct.direct_times)
        forged.append(codec.encode({
            "v": 1, "name": "dm-o", "client_id": "dm-old-owner", "session": old_session, "seq": 99,
            "samples": {"t": np.array([11.5]), "position": np.array([[1e6, 1e6, 1e6]])}, "sent": time.time()}))
        imp.put(f"{srv.prefix}/update/dm-old-owner/dm-o", forged[0])
        assert seen_forged.wait(10)
        assert direct.direct_times == before and direct.direct_rollbacks == 0
        assert owner2.wait_refusals(1, 10) and owner2.refusals[-1].field == "session"
        _paced_updates(owner2, "dm-o", [12.0, 13.0, 14.0], lambda k: direct.wait_for(
            lambda t: t.frame("dm-o").motion.window[1] >= k, 10))
        assert 11.5 not in direct.direct_times and direct.direct_rollbacks == 0
        assert direct.direct_times[len(before):], "the new session's samples never went direct"
        assert _times(direct, "dm-o") == [10.0, 12.0, 13.0, 14.0]
    finally:
        imp.close()
        direct.close()


def test_a_direct_mirror_subscribes_each_owned_frame_and_each_owner_by_its_exact_key(gathering_server, client_factory):
    """A direct mirror subscribes ``P/update/<owner>/<name>`` for each owned frame it holds and
    ``P/updates/<owner>`` for each owner (exact keys, no wildcard), following definitions and
    removals; its samples come on those keys."""
    a, b, watcher = (client_factory(gathering_server) for _ in range(3))
    p = gathering_server.prefix
    a.define("dk-a1", "earth", SAMPLED)
    b.define("dk-b1", "earth", SAMPLED)
    direct = Recording(watcher, direct=True)

    def keys() -> set[str]:
        return {k for k in direct.direct_keys if a.client_id in k or b.client_id in k}

    try:
        assert direct.wait_for(lambda t: "dk-b1" in t, 10) and direct.wait_direct_keys(10)
        assert keys() == {f"{p}/update/{a.client_id}/dk-a1", f"{p}/updates/{a.client_id}",
                          f"{p}/update/{b.client_id}/dk-b1", f"{p}/updates/{b.client_id}"}
        assert not any(c in k for k in direct.direct_keys for c in "*$")
        a.define("dk-a2", "earth", SAMPLED)
        b.remove("dk-b1")
        assert direct.wait_for(lambda t: "dk-a2" in t and "dk-b1" not in t, 10) and direct.wait_direct_keys(10)
        assert keys() == {f"{p}/update/{a.client_id}/dk-a1", f"{p}/update/{a.client_id}/dk-a2",
                          f"{p}/updates/{a.client_id}"}
        _paced_updates(a, "dk-a2", range(1, 5), lambda k: direct.wait_for(
            lambda t: t.frame("dk-a2").motion.window[1] >= k, 10))
        assert 4.0 in direct.direct_times and direct.direct_rollbacks == 0
    finally:
        direct.close()
    assert direct.direct_keys == []


def test_an_owners_single_update_ahead_of_an_earlier_message_waits_for_its_event(gathering_server, client_factory,
                                                                                 monkeypatch):
    """The order of an owner session's messages (their ``seq``) gates direct samples: a
    session's first message is in order; one past a gap is not (the gap may be a batch still on
    its way: a single update and a batch arrive on separate subscriptions); late ones fill the
    gap; a gap counts as filled once it is ``DIRECT_GAP_S`` old or holds ``DIRECT_GAP_MAX``
    messages; a message of no session or of no integer seq is never in order."""
    from clients import mirror

    direct = Recording(client_factory(gathering_server), direct=True)
    try:
        with direct._lock:
            order = direct._in_order
            assert [order("s1", 10), order("s1", 11), order("s1", 13), order("s1", 14)] == [True, True, False, False]
            assert [order("s1", 12), order("s1", 15), order("s1", 12)] == [True, True, True]
            assert [order(None, 1), order("s1", "16"), order("s1", 16.0)] == [False, False, False]
            monkeypatch.setattr(mirror, "DIRECT_GAP_S", 0.0)
            assert order("s2", 1) and order("s2", 3)  # (a gap of no age: filled at once)
            monkeypatch.setattr(mirror, "DIRECT_GAP_S", 3600.0)
            monkeypatch.setattr(mirror, "DIRECT_GAP_MAX", 2)
            assert [order("s3", 1), order("s3", 3), order("s3", 4), order("s3", 5), order("s3", 6)] == \
                [True, False, False, True, True]
    finally:
        direct.close()


def test_a_batch_sent_before_the_session_is_confirmed_holds_back_the_samples_after_it(server_factory,
                                                                                       client_factory):
    """A single update, a batch of the same frame (it reaches the mirror before the first
    one's event, so while the session is not confirmed yet), then, once that event confirmed
    the session, another single update: it waits for the batch's event (no rollback); the
    mirror ends holding the server's samples. The server gathers 200 ms: the first update's
    event must come after its direct copy (which the session's confirmation needs), and under
    a full suite's load 20 ms was once not enough."""
    srv = server_factory("--update-coalesce-ms", "200")
    owner, watcher = client_factory(srv), client_factory(srv)
    direct = Recording(watcher, direct=True)
    try:
        owner.define("dm-bt", "earth", SAMPLED)
        assert direct.wait_for(lambda t: "dm-bt" in t, 10) and direct.wait_direct_keys(10)
        owner.update("dm-bt", 1.0, np.array([[1.0, 0.0, 0.0]]))
        owner.update_many([("dm-bt", 2.0, np.array([[2.0, 0.0, 0.0]]))])  # (its event 20 ms later at least)
        assert direct.wait_for(lambda t: direct._trusted.get("dm-bt") == owner.session_id, 10)
        owner.update("dm-bt", 3.0, np.array([[3.0, 0.0, 0.0]]))
        assert owner.flush(10)["refused"] == 0
        assert direct.wait_for(lambda t: t.frame("dm-bt").motion.window[1] >= 3.0, 10)
        assert direct.direct_rollbacks == 0 and direct.divergences == 0
        assert _times(direct, "dm-bt") == [0.0, 1.0, 2.0, 3.0]
        # the moment itself, set up: a batch's entry remembered while the session was not
        # confirmed makes the frame wait for its event when the session is confirmed
        from clients import mirror
        from clients.client import batch_entries

        u = {"t": np.array([4.0]), "position": np.array([[4.0, 0.0, 0.0]])}
        batch = {"v": 1, "client_id": owner.client_id, "session": "a" * 32, "seq": 7,
                 "updates": batch_entries([("dm-bt", 5.0, np.array([[5.0, 0.0, 0.0]]))], True)}
        with direct._changed:
            cands = direct._candidates["dm-bt"] = deque([("a" * 32, mirror._samples_key(u), 4.0)])
            direct._direct_batch(owner.client_id, codec.encode(batch))
            assert ("a" * 32, mirror._BATCH_KEY, 5.0) in cands
            direct._confirm_session("dm-bt", u, [4.0], cands)
            assert direct._trusted["dm-bt"] == "a" * 32 and direct._behind["dm-bt"][0] == 5.0
    finally:
        direct.close()


class _Counting(Recording):
    """A direct mirror counting its owners' updates received after it was closed."""

    after_close = 0

    def _on_direct(self, cid, name, sample):
        if self._closed:
            type(self).after_close += 1
        super()._on_direct(cid, name, sample)


def test_a_direct_mirror_closed_while_it_subscribes_a_large_tree_ends_at_once_and_leaves_nothing(
        gathering_server, client_factory):
    """``close()`` while the mirror's thread is still declaring the subscriptions of 600 owned
    frames: it returns within 2 s, the thread has ended, no subscription is left, and the
    owners' updates published afterwards reach the session (a control subscriber) but never
    the closed mirror."""
    owner, watcher = client_factory(gathering_server), client_factory(gathering_server)
    names = [f"dm-big-{i}" for i in range(600)]
    for n in names:
        owner.define(n, "earth", SAMPLED)
    got = threading.Event()
    control = watcher.session.declare_subscriber(f"{gathering_server.prefix}/update/{owner.client_id}/{names[-1]}",
                                                 lambda sample: got.set())
    try:
        direct = _Counting(watcher, direct=True)
        t0 = time.monotonic()
        direct.close()
        assert time.monotonic() - t0 < 2.0
        assert not direct._keys_thread.is_alive() and direct.direct_keys == [] and not direct._direct_owners
        for n in names[::50] + names[-1:]:
            owner.update(n, 1.0, np.array([[1.0, 0.0, 0.0]]))
        assert owner.flush(10)["refused"] == 0 and got.wait(10)
        assert _Counting.after_close == 0
    finally:
        control.undeclare()


def test_a_server_stopped_while_it_takes_updates_queues_every_one_before_its_wake_up(monkeypatch):
    """The stop comes while the gathering receiver is handling what it took (held in its
    handler of the first update while five more updates, then the stop's wake-up, reach its
    channel): the receiver takes from its channel until the stop's own wake-up, so no update
    received before it is left behind."""
    from clients import connect
    from clients.processes import free_port
    from rfm_server.service import RfmService, ServiceConfig

    handle, gather = RfmService._on_update, RfmService._gather_updates
    left: list[int] = []
    holding, release = threading.Event(), threading.Event()

    def held(self, sample):
        if not holding.is_set():  # the first update: the receiver stays in its handler until released
            holding.set()
            release.wait(20)
        handle(self, sample)

    def gather_then_count(self, sub):
        gather(self, sub)
        rest = []
        while (s := sub.try_recv()) is not None:
            rest.append(str(s.key_expr))
        wake = f"{self.prefix}/update"  # updates ahead of a wake-up still there: received, never queued
        left.append(rest.index(wake) if wake in rest else 0)

    monkeypatch.setattr(RfmService, "_on_update", held)
    monkeypatch.setattr(RfmService, "_gather_updates", gather_then_count)
    srv = RfmService(ServiceConfig(listen=[f"tcp/127.0.0.1:{free_port()}"], update_coalesce_s=0.01)).open()
    arrived, woken = [0], threading.Event()
    all_in = threading.Event()

    def observe(sample):  # what reaches the server's session, next to its update channel
        if str(sample.key_expr) == f"{srv.prefix}/update":
            woken.set()
        else:
            arrived[0] += 1
            if arrived[0] == 6:
                all_in.set()

    observer = srv.session.declare_subscriber(f"{srv.prefix}/update$*/**", observe)
    try:
        with connect(srv.cfg.listen[0], client_id="stop-race", wait_s=10.0) as c:
            follower = c.session.declare_subscriber(f"{srv.prefix}/direct", lambda sample: None)
            c.define("sr", "ssb", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]], "max_samples": 5000})
            c.update("sr", 1.0, np.array([[1.0, 0.0, 0.0]]))
            assert holding.wait(20)
            for k in range(2, 7):
                c.update("sr", float(k), np.array([[float(k), 0.0, 0.0]]))
            assert all_in.wait(20)
            closing = threading.Thread(target=srv.close, daemon=True)
            closing.start()
            assert woken.wait(20)  # the stop's wake-up is in the channel, behind the five
            release.set()
            closing.join(20)
            assert not closing.is_alive()
            follower.undeclare()
    finally:
        release.set()
        try:
            observer.undeclare()
        except zenoh.ZError:
            pass  # (its session closed with the server)
        srv.close()
    assert left == [0]
