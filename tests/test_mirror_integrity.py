"""Mirrors that cannot be forged: a TreeListener against forged frame events on a real server.

In the default deployment (no authentication) any session may put on ``rfm/frames/**``. A
forged event with the next sequence number is applied like the server's, and must be undone:
the listener's ``P/sync`` check (every ``VERIFY_INTERVAL_S``) finds the mirror ahead of the
server, or the server's own event with the same number has other bytes; either is a divergence,
counted and followed by a resync. Each test ends with the mirror equal to the server's listing.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest

from clients.mirror import FINGERPRINT_RING, TreeListener
from rfm_server.frames.motion import FixedMotion
from rfm_server.protocol import codec

#: what a frame's listing entry and the mirror's copy of it must agree on
_KEYS = ("name", "parent", "motion", "length_unit", "time_unit", "owner", "metadata")


def _plain(x: Any) -> Any:
    """``x`` with numpy arrays and scalars as lists and floats (to compare decoded messages)."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def _server_view(client: Any) -> list[Any]:
    listing = client.frames()
    return [(_plain({k: f.get(k) for k in _KEYS}), bool(f.get("stale"))) for f in listing["frames"][1:]]


def _mirror_view(tree: Any) -> list[Any]:
    out = []
    for n in tree.frames()[1:]:
        d = tree.frame_to_dict(n)
        out.append((_plain({k: d.get(k) for k in _KEYS}), bool(tree.frame(n).stale)))
    return out


def wait_equal_to_server(tf: TreeListener, client: Any, timeout_s: float = 10.0) -> None:
    """Wait until the mirror holds exactly the server's listing (asked again each second, as
    other clients' frames may turn stale meanwhile)."""
    deadline = time.monotonic() + timeout_s
    while True:
        want = _server_view(client)
        if tf.wait_for(lambda t: tf.synced.is_set() and _mirror_view(t) == want,
                       min(1.0, max(deadline - time.monotonic(), 0.0))):
            return
        if time.monotonic() >= deadline:
            with tf._lock:
                got = _mirror_view(tf.tree)
            raise AssertionError(f"the mirror did not return to the server's state within {timeout_s} s:\n"
                                 f"mirror {got}\nserver {want}")


def forge(session: Any, tf: TreeListener, event: str, name: str, seq: int | None = None,
          server_id: str | None = None, **fields: Any) -> int:
    """Put a frame event on ``rfm/frames/<name>`` from ``session`` (not the server), with the
    listener's server id and its next sequence number unless told; returns the seq used."""
    with tf._lock:
        seq = tf.last_seq + 1 if seq is None else seq
        sid = tf.server_id if server_id is None else server_id
    ev = {"v": 1, "event": event, "name": name, "seq": seq, "server_id": sid, **fields}
    session.put(f"rfm/frames/{name}", codec.encode(ev))
    return seq


def _define_applied(client: Any, tf: TreeListener, name: str) -> tuple[int, bytes]:
    """Define ``name`` (fixed, in earth) and wait for the mirror to hold it; the mirror's last
    seq, applied from its event (fingerprinted), and that fingerprint."""
    client.define(name, "earth", FixedMotion([1.0, 0.0, 0.0]))
    assert tf.wait_for(lambda t: name in t, 5.0)
    with tf._lock:
        seq = tf.last_seq
        assert tf._ring_seq[seq % FINGERPRINT_RING] == seq
        return seq, tf._ring_fp[seq % FINGERPRINT_RING]


def _forged_fields(event: str, name: str) -> dict[str, Any]:
    if event == "defined":
        return {"frame": {"name": name, "parent": "earth", "motion": {"kind": "fixed", "position": [9.0, 9.0, 9.0]},
                          "owner": "nobody"}}
    if event == "updated":
        return {"samples": {"t": np.array([50.0]), "position": np.array([[9.0, 9.0, 9.0]])}}
    return {}


@pytest.mark.parametrize("event", ["defined", "removed", "updated"])
def test_a_forged_event_with_the_next_seq_is_undone(event, shared_server, client_factory, session_factory,
                                                    monkeypatch):
    """A forged event the mirror applies (right server id, next seq) is found by the next
    P/sync check (mirror ahead of the server) or by the server's own event of that seq, and
    the mirror returns to the server's state."""
    monkeypatch.setattr(TreeListener, "VERIFY_INTERVAL_S", 0.2)
    c = client_factory(shared_server, client_id=f"integ-{event}")
    c.define(f"{event}-fixed", "earth", FixedMotion([1.0, 2.0, 3.0]))
    c.define(f"{event}-track", "earth", {"kind": "sampled", "t": [0.0, 1.0], "position": [[0, 0, 0], [1, 0, 0]]})
    forger = session_factory(shared_server.port)
    with c.listener() as tf:
        assert tf.wait_for(lambda t: f"{event}-track" in t, 5.0)
        d0, r0 = tf.divergences, tf.resyncs
        target = {"defined": f"{event}-ghost", "removed": f"{event}-fixed", "updated": f"{event}-track"}[event]
        forge(forger, tf, event, target, **_forged_fields(event, target))
        assert tf.wait_for(lambda t: tf.divergences > d0, 10.0), "no divergence detected"
        wait_equal_to_server(tf, c)
        assert tf.resyncs > r0
        assert f"{event}-ghost" not in tf and f"{event}-fixed" in tf
        assert len(tf.tree.frame(f"{event}-track").motion) == 2


def test_the_periodic_check_finds_a_mirror_ahead_of_the_server(server_factory, client_factory, session_factory,
                                                               monkeypatch):
    """One step at a time: the forged event is applied (what a mirror without checks would
    keep), one P/sync check says the mirror is ahead, and the resync undoes it."""
    monkeypatch.setattr(TreeListener, "VERIFY_INTERVAL_S", 3600.0)  # the test calls verify() itself
    srv = server_factory()
    c = client_factory(srv, client_id="integ-ahead")
    forger = session_factory(srv.port)
    with c.listener() as tf:
        seq, fp = _define_applied(c, tf, "ahead-a")
        # the server fingerprints the bytes it published exactly as the mirror does
        assert c.request("sync", {"v": 1, "seq": seq})["fingerprint"] == fp.hex()
        assert tf.verify() and tf.divergences == 0
        forge(forger, tf, "defined", "ghost", **_forged_fields("defined", "ghost"))
        assert tf.wait_for(lambda t: "ghost" in t, 5.0)  # applied: it looked like the server's
        assert tf.verify() is False and tf.divergences == 1
        wait_equal_to_server(tf, c)
        assert "ghost" not in tf and tf.resyncs == 2 and tf.verify()


def test_a_forged_event_with_an_applied_seq_is_a_divergence(shared_server, client_factory, session_factory):
    """An event whose seq the mirror has applied, with other bytes: the two cannot both be the
    server's; the mirror resynchronises (the forged removal is not applied)."""
    c = client_factory(shared_server, client_id="integ-replay")
    forger = session_factory(shared_server.port)
    with c.listener() as tf:
        seq, _ = _define_applied(c, tf, "replay-a")
        d0, r0 = tf.divergences, tf.resyncs
        forge(forger, tf, "removed", "replay-a", seq=seq)
        assert tf.wait_for(lambda t: tf.divergences > d0, 10.0), "no divergence detected"
        wait_equal_to_server(tf, c)
        assert tf.resyncs > r0 and "replay-a" in tf


def test_an_event_of_another_server_is_not_applied(shared_server, client_factory, session_factory):
    """An event naming another server id: a resync from the server (as for a restarted
    server), not the forged change."""
    c = client_factory(shared_server, client_id="integ-other")
    forger = session_factory(shared_server.port)
    with c.listener() as tf:
        r0 = tf.resyncs
        forge(forger, tf, "defined", "other-ghost", server_id="not-the-server", **_forged_fields("defined", "other-ghost"))
        assert tf.wait_for(lambda t: tf.resyncs > r0, 10.0)
        wait_equal_to_server(tf, c)
        assert "other-ghost" not in tf


def test_the_periodic_check_finds_a_last_event_that_is_not_the_servers(server_factory, client_factory, monkeypatch):
    """The mirror's last event with a fingerprint the server does not have (what a forged event
    leaves when the server's own event of that seq never reached this mirror): a divergence."""
    monkeypatch.setattr(TreeListener, "VERIFY_INTERVAL_S", 3600.0)  # the test calls verify() itself
    srv = server_factory()
    c = client_factory(srv, client_id="integ-print")
    with c.listener() as tf:
        _define_applied(c, tf, "print-a")
        assert tf.verify()
        with tf._lock:
            tf._ring_fp[tf.last_seq % FINGERPRINT_RING] = bytes(8)
        assert tf.verify() is False and tf.divergences == 1
        assert tf.wait_for(lambda t: tf.resyncs == 2 and tf.synced.is_set(), 10.0)
        wait_equal_to_server(tf, c)
        assert tf.verify()


def test_events_of_a_term_below_the_clients_are_ignored_and_counted(shared_server, client_factory, session_factory,
                                                                    monkeypatch):
    """A deposed primary (term 1 here) still publishing while the client has seen a newer
    primary's term (set on the client, as a reply of a term-2 primary does): its events are not
    applied and not taken for another server (no resync); events of the client's term are."""
    monkeypatch.setattr(TreeListener, "VERIFY_INTERVAL_S", 60.0)  # no P/sync check within the test
    c = client_factory(shared_server, client_id="integ-term")
    c.define("term-fixed", "earth", FixedMotion([1.0, 2.0, 3.0]))
    forger = session_factory(shared_server.port)
    with c.listener() as tf:
        assert tf.wait_for(lambda t: "term-fixed" in t, 5.0)
        resyncs = tf.resyncs
        c.term = 2  # the client has seen term 2: events of term 1 are a deposed primary's
        fields = _forged_fields("defined", "term-old")
        forge(forger, tf, "defined", "term-old", term=1, **fields)
        seq = forge(forger, tf, "defined", "term-new", term=2, **_forged_fields("defined", "term-new"))
        assert tf.wait_for(lambda t: "term-new" in t, 5.0), "an event of the client's term was not applied"
        with tf._lock:
            assert "term-old" not in tf.tree
            assert tf.lower_term_events == 1
            assert tf.resyncs == resyncs
            assert tf.last_seq == seq
