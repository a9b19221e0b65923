"""The client library against a server process; several client processes at once.

Tests share one server per module (``shared_server``) and define frames under names of their
own; the ones that need a server of their own say so with ``server``.
"""

from __future__ import annotations

import inspect
import re
import time

import numpy as np
import pytest

from clients import FrameLookup, MirrorFirst, RfmClient, TransformResult, TreeListener, connect
from clients.feed import StateFrames
from clients.processes import free_port
from rfm_server.frames import errors
from rfm_server.frames.motion import FixedMotion, UniformMotion
from rfm_server.protocol import codec
from rfm_server.service import load_frames_file
from tests.conftest import REPO

SOLAR = REPO / "deploy" / "frames" / "solar_system.toml"


def test_define_transform_and_errors(shared_server, client_factory):
    server = shared_server
    c = client_factory(server, client_id="alice")
    fd = c.define("probe", "earth", FixedMotion([7000.0, 0.0, 0.0]))
    assert fd["owner"] == "alice" and c.owned == ["probe"]
    out = c.transform("earth", "probe", 0.0, [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(out, [[7000.0, 0.0, 0.0], [7001.0, 0.0, 0.0]])
    T = c.lookup("earth", "probe", 0.0).transform
    assert T.matrix.shape == (6, 6) and c.lookup("earth", "probe", 0.0, order=3).transform.matrix.shape == (9, 9)
    r = c.lookup("moon", "probe", 5.0)
    assert r.path == ["probe", "earth", "moon"] and r.stale == [] and c.transform("moon", "probe", 5.0, np.zeros((3, 6))).shape == (3, 6)
    assert c.path("moon", "probe") == ["probe", "earth", "moon"]
    assert "probe" in c.list_frames() and c.list_frames("earth")[0] == "earth"
    assert c.frame("probe")["parent"] == "earth"
    with pytest.raises(errors.UnknownFrameError):
        c.transform("earth", "nowhere", 0.0, [0.0, 0.0, 0.0])
    with pytest.raises(errors.DuplicateFrameError):
        c.define("probe", "earth", FixedMotion([1.0, 0.0, 0.0]))
    with pytest.raises(errors.InvalidMessageError):
        c.define("bad name", "earth", FixedMotion())
    with pytest.raises(errors.NotOwnerError):
        c.remove("earth")
    st = c.status()
    assert "alice" in st["clients_alive"]
    c.redefine("probe", UniformMotion(velocity=[1.0, 0.0, 0.0]))
    np.testing.assert_allclose(c.transform("earth", "probe", 2.0, [0.0, 0.0, 0.0]), [2.0, 0.0, 0.0])
    c.remove("probe")
    assert c.owned == [] and "probe" not in c.list_frames()


def test_no_server_is_server_unavailable(port):
    with pytest.raises(errors.ServerUnavailableError):
        connect(f"tcp/127.0.0.1:{port}", wait_s=0.3)


def test_server_gone_is_server_unavailable_not_not_connected(server_factory, client_factory):
    """Lookups after the server has gone: a transport failure, never 'no path between frames'."""
    srv = server_factory()
    c = client_factory(srv, client_id="orphan", timeout_s=1.0)
    with c.listener() as tf:
        srv.kill()
        for call in (lambda: c.lookup("sun", "moon", 0.0), lambda: c.transform("sun", "moon", 0.0, [0.0, 0.0, 0.0]),
                     lambda: c.path("sun", "moon"), lambda: c.frame("moon")):
            with pytest.raises(errors.ServerUnavailableError) as exc_info:
                call()
            assert not isinstance(exc_info.value, errors.NotConnectedError)
        # the mirror keeps answering
        assert tf.lookup("sun", "moon", 0.0).path == ["moon", "earth", "sun"]


def test_one_lookup_interface(shared_server, client_factory):
    """The server client and the mirror: the same signatures, result types, values and errors."""
    c = client_factory(shared_server, client_id="iface")
    c.define("iface-a", "earth", UniformMotion(velocity=[0.0, 1.0, 0.0], position=[7000.0, 0.0, 0.0]))
    c.define("iface-b", "moon", FixedMotion([0.0, 0.0, 10.0]))
    c.define("iface-s", "sun", {"kind": "sampled", "t": [0.0, 1.0], "position": [[1.0, 0, 0], [1.1, 0, 0]]})
    with c.listener() as tf:
        assert tf.wait_for(lambda t: "iface-s" in t, 5.0)
        fallback = MirrorFirst(tf, c)
        for impl in (c, tf, fallback):
            assert isinstance(impl, FrameLookup)
            for name in ("lookup", "transform"):
                assert inspect.signature(getattr(impl, name)) == inspect.signature(getattr(FrameLookup, name).__get__(impl))
        x = np.array([[1.0, 2.0, 3.0, 0.1, 0.2, 0.3], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
        answers = {}
        for impl in (c, tf, fallback):
            r = impl.lookup("iface-b", "iface-a", 100.0, 3)
            assert isinstance(r, TransformResult) and r.transform.matrix.shape == (9, 9)
            assert r.path == ["iface-a", "earth", "moon", "iface-b"] and r.stale == []
            y = impl.transform("iface-b", "iface-a", 100.0, x)
            assert isinstance(y, np.ndarray) and y.shape == x.shape
            y32 = impl.transform("iface-b", "iface-a", 100.0, x.astype(np.float32), keep_dtype=True)
            assert y32.dtype == np.float32
            answers[impl] = (r, y)
        (rc, yc), (rm, ym) = answers[c], answers[tf]
        np.testing.assert_allclose(rm.transform.matrix, rc.transform.matrix, rtol=1e-14, atol=1e-12)
        np.testing.assert_allclose(ym, yc, rtol=1e-14, atol=1e-9)
        # same errors, same fields
        cases = [
            (lambda f: f.lookup("iface-b", "nowhere", 0.0), errors.UnknownFrameError),
            (lambda f: f.transform("nowhere", "iface-a", 0.0, [0.0, 0.0, 0.0]), errors.UnknownFrameError),
            (lambda f: f.transform("sun", "iface-s", 1e9, [0.0, 0.0, 0.0]), errors.FutureExtrapolationError),
            (lambda f: f.transform("sun", "iface-s", -1e9, [0.0, 0.0, 0.0]), errors.PastExtrapolationError),
            (lambda f: f.transform("sun", "iface-a", 0.0, [0.0, 0.0]), errors.InvalidMessageError),
            (lambda f: f.transform("sun", "iface-a", 0.0, [0.0, float("nan"), 0.0]), errors.InvalidMessageError),
            (lambda f: f.lookup("sun", "iface-a", 0.0, 4), errors.InvalidMessageError),
        ]
        for call, kind in cases:
            got = []
            for impl in (c, tf, fallback):
                with pytest.raises(kind) as exc_info:
                    call(impl)
                got.append((type(exc_info.value), exc_info.value.field))
            assert len(set(got)) == 1, got


def test_returned_transforms_are_the_callers_own(shared_server, client_factory):
    """Mutating a returned transform or state array changes no later answer."""
    c = client_factory(shared_server, client_id="mutator")
    c.define("mut-a", "earth", FixedMotion([1.0, 2.0, 3.0]))
    with c.listener() as tf:
        assert tf.wait_for(lambda t: "mut-a" in t, 5.0)
        for impl in (c, tf):
            first = impl.lookup("earth", "mut-a", 0.0).transform
            want = first.offset.copy()
            for arr in (first.matrix, first.offset):
                if arr.flags.writeable:
                    arr[...] = 0.0
            np.testing.assert_array_equal(impl.lookup("earth", "mut-a", 0.0).transform.offset, want)
            y = impl.transform("earth", "mut-a", 0.0, [0.0, 0.0, 0.0])
            if y.flags.writeable:
                y[...] = 7.0
            np.testing.assert_array_equal(impl.transform("earth", "mut-a", 0.0, [0.0, 0.0, 0.0]), [1.0, 2.0, 3.0])


def test_listener_mirrors_and_follows_updates(shared_server, client_factory):
    server = shared_server
    owner = client_factory(server, client_id="owner")
    reader = client_factory(server, client_id="reader")
    owner.define("craft", "sun", {"kind": "sampled", "t": [0.0, 1.0], "position": [[1.0, 0, 0], [1.1, 0, 0]],
                                  "velocity": [[0.1, 0, 0], [0.1, 0, 0]]})
    with reader.listener() as tf:
        assert isinstance(tf, TreeListener)
        assert set(tf.frames()) == set(reader.list_frames())
        owner.update("craft", [2.0, 3.0], [[1.2, 0, 0], [1.3, 0, 0]], [[0.1, 0, 0], [0.1, 0, 0]])
        assert tf.wait_for(lambda t: t.frame("craft").motion.window[1] == 3.0, 5.0)
        for t in (0.5 * 86400.0, 2.5 * 86400.0, 3.0 * 86400.0):  # samples are in the Sun frame's days
            local = tf.transform("earth", "craft", t, [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
            remote = reader.transform("earth", "craft", t, [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
            np.testing.assert_allclose(local, remote, rtol=1e-13)
        owner.define("beacon", "craft", FixedMotion([0.0, 0.0, 1.0]))
        assert tf.wait_for(lambda t: "beacon" in t, 5.0)
        owner.remove("beacon")
        assert tf.wait_for(lambda t: "beacon" not in t, 5.0)
        with pytest.raises(errors.FutureExtrapolationError):
            tf.transform("sun", "craft", 100 * 86400.0, [0.0, 0.0, 0.0])
        with pytest.raises(errors.FutureExtrapolationError):
            reader.transform("sun", "craft", 100 * 86400.0, [0.0, 0.0, 0.0])


def test_update_by_non_owner_is_refused(shared_server, client_factory):
    owner = client_factory(shared_server, client_id="owner2")
    thief = client_factory(shared_server, client_id="thief")
    owner.define("loot", "sun", {"kind": "sampled", "t": [0.0], "position": [[1.0, 0, 0]]})
    before = owner.frame("loot")["motion"]["t"]
    thief.update("loot", [5.0], [[9.0, 9.0, 9.0]])
    assert thief.wait_refusals(1, 5.0)
    assert isinstance(thief.refusals[0], errors.NotOwnerError)
    assert owner.frame("loot")["motion"]["t"] == before


def test_a_refusal_flood_is_bounded_in_memory_and_in_the_log(shared_server, client_factory, monkeypatch):
    """Refusals are kept up to REFUSALS_KEPT (the newest) and all counted; the first REFUSALS_LOGGED
    are logged one line each, then one summary line at most every REFUSAL_SUMMARY_S."""
    import logging

    import clients.client as client_mod

    monkeypatch.setattr(client_mod, "REFUSALS_KEPT", 40)
    monkeypatch.setattr(client_mod, "REFUSALS_LOGGED", 5)
    monkeypatch.setattr(client_mod, "REFUSAL_SUMMARY_S", 3600.0)
    lines: list[str] = []
    handler = logging.Handler(logging.WARNING)
    handler.emit = lambda record: lines.append(record.getMessage())  # type: ignore[method-assign]
    log = logging.getLogger("rfm.client")
    log.addHandler(handler)
    try:
        owner = client_factory(shared_server, client_id="flood-owner")
        thief = client_factory(shared_server, client_id="flood-thief")
        owner.define("flooded", "sun", {"kind": "sampled", "t": [0.0], "position": [[1.0, 0, 0]]})
        for k in range(120):
            thief.update("flooded", [float(k + 1)], [[9.0, 9.0, 9.0]])
        assert thief.wait_refusals(120, 20.0), thief.refusal_count
        assert thief.refusal_count == 120 and len(thief.refusals) == 40
        assert all(isinstance(e, errors.NotOwnerError) for e in thief.refusals)
        refused = [ln for ln in lines if "refused" in ln]
        assert len(refused) == 5 and "summary line" in refused[-1], refused
        monkeypatch.setattr(client_mod, "REFUSAL_SUMMARY_S", 0.0)
        thief.update("flooded", [500.0], [[9.0, 9.0, 9.0]])
        assert thief.wait_refusals(121, 10.0)
        summary = [ln for ln in lines if "refused" in ln][5:]
        assert len(summary) == 1 and "116 more updates refused" in summary[0] and "121 in all" in summary[0], summary
        assert thief.flush(10.0)["refused"] == 121
    finally:
        log.removeHandler(handler)


def test_clients_in_own_subtrees_transform_into_each_other(shared_server, agent_factory):
    """Three client processes, each with its own subtree, each asking about another's frames."""
    server = shared_server
    tree = load_frames_file(SOLAR)
    agents = [agent_factory(server, f"agent{i}") for i in range(3)]
    parents = ["earth", "mars", "moon"]
    for i, a in enumerate(agents):
        a.call("define", name=f"base{i}", parent=parents[i], motion={"kind": "fixed", "position": [10.0 * (i + 1), 0, 0]})
        a.call("define", name=f"arm{i}", parent=f"base{i}",
               motion={"kind": "uniform", "angular_velocity": [0, 0, 0.1], "position": [0, 1.0, 0]})
        tree.add_from_dict({"name": f"base{i}", "parent": parents[i], "motion": {"kind": "fixed", "position": [10.0 * (i + 1), 0, 0]}})
        tree.add_from_dict({"name": f"arm{i}", "parent": f"base{i}",
                            "motion": {"kind": "uniform", "angular_velocity": [0, 0, 0.1], "position": [0, 1.0, 0]}})
    agents[2].call("listen")
    for i, a in enumerate(agents):
        j = (i + 1) % 3
        states = [[1.0, 2.0, 3.0, 0.1, 0.2, 0.3]]
        got = np.asarray(a.call("transform", target=f"arm{j}", source=f"arm{i}", t=12.5, states=states))
        want = tree.transform_states(f"arm{j}", f"arm{i}", 12.5, states)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-6)
    mirror = np.asarray(agents[2].call("mirror_transform", target="arm0", source="arm1", t=3.0, states=[[0.0, 0.0, 0.0]]))
    np.testing.assert_allclose(mirror, tree.transform_states("arm0", "arm1", 3.0, [[0.0, 0.0, 0.0]]), rtol=1e-9, atol=1e-6)
    for a in agents:
        assert a.close() == 0


def test_connect_with_zenoh_config_file(shared_server, tmp_path):
    server = shared_server
    conf = tmp_path / "client.json5"
    conf.write_text('{ mode: "client", connect: { endpoints: ["%s"] }, scouting: { multicast: { enabled: false } } }'
                    % server.endpoint)
    with connect(zenoh_config=str(conf), client_id="from-file") as c:
        assert "from-file" in c.status()["clients_alive"]


def test_connect_as_peer(shared_server):
    server = shared_server
    with connect(server.endpoint, mode="peer", client_id="a-peer") as c:
        assert c.path("sun", "moon") == ["moon", "earth", "sun"]


def test_public_surface():
    import clients
    import clients.client
    import clients.lookup
    import clients.mirror

    assert set(clients.__all__) == {"connect", "RfmClient", "TreeListener", "FrameLookup", "MirrorFirst",
                                    "TransformResult", "DEFAULT_ENDPOINT"}
    for mod in (clients.client, clients.lookup, clients.mirror):
        assert set(mod.__all__) <= {n for n, v in vars(mod).items() if getattr(v, "__module__", mod.__name__) == mod.__name__}
    assert RfmClient is clients.RfmClient and TreeListener is clients.mirror.TreeListener


def test_listener_stays_equal_to_server_under_random_changes(shared_server, client_factory):
    """Seeded random defines / redefines / reparents / removes / updates by two owners; the
    mirror must end equal to the server's tree and answer the same transforms."""
    import random

    server = shared_server
    rng = random.Random(7)
    owners = [client_factory(server, client_id=f"own{i}") for i in range(2)]
    reader = client_factory(server, client_id="mirror")
    with reader.listener() as tf:
        mine: dict[str, int] = {}  # frame -> owner index
        sampled: dict[str, float] = {}
        for step in range(150):
            op = rng.random()
            names = sorted(mine)
            if op < 0.4 or not names:
                i = rng.randrange(2)
                name = f"f{step}"
                parent = rng.choice(["earth", "moon", "mars"] + names)
                if rng.random() < 0.3:
                    owners[i].define(name, parent, {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, float(step)]]})
                    sampled[name] = 0.0
                else:
                    owners[i].define(name, parent, {"kind": "fixed", "position": [rng.uniform(-1, 1) for _ in range(3)]})
                mine[name] = i
            elif op < 0.6:
                name = rng.choice(names)
                if name in sampled:
                    sampled[name] += 1.0
                    owners[mine[name]].update(name, [sampled[name]], [[rng.random(), 0.0, 0.0]])
                else:
                    owners[mine[name]].redefine(name, FixedMotion([rng.random(), 1.0, 0.0]))
            elif op < 0.75:
                name = rng.choice(names)
                below = set(reader.list_frames(name))
                target = rng.choice([n for n in names + ["earth"] if n not in below])
                owners[mine[name]].redefine(name, parent=target)
                sampled.pop(name, None)  # re-parented: its motion is now 'composed' (kept in space)
            else:
                name = rng.choice(names)
                if len(reader.list_frames(name)) == 1:
                    owners[mine[name]].remove(name)
                    mine.pop(name)
                    sampled.pop(name, None)
        listing = reader.frames()

        def same(tree) -> bool:
            return tree.frames() == listing["names"] and all(
                len(tree.frame(n).motion) == len(reader.frame(n)["motion"]["t"]) for n in sampled)

        assert tf.wait_for(same, 10.0), (tf.frames(), listing["names"])
        pairs = [(rng.choice(listing["names"]), rng.choice(listing["names"])) for _ in range(30)]
        for target, source in pairs:
            t = 0.5 * 86400.0 if any(n in sampled for n in (target, source)) else 1000.0
            try:
                remote = reader.transform(target, source, t, [[0.1, 0.2, 0.3, 0.0, 0.0, 0.0]])
            except errors.ExtrapolationError:
                with pytest.raises(errors.ExtrapolationError):
                    tf.transform(target, source, t, [[0.1, 0.2, 0.3, 0.0, 0.0, 0.0]])
                continue
            local = tf.transform(target, source, t, [[0.1, 0.2, 0.3, 0.0, 0.0, 0.0]])
            np.testing.assert_allclose(local, remote, rtol=1e-12, atol=1e-9 * max(1.0, np.abs(remote).max()))
        assert tf.resyncs == 1  # followed by events alone, no gap


def test_a_frame_re_parented_off_a_sampled_frame_answers_alike_on_the_server_and_its_mirrors(shared_server,
                                                                                          client_factory):
    """A frame fixed on a sampled frame, re-parented to the Earth, then the sampled frame's next
    sample: the link the frame left was captured with the samples it held then, on the server
    as in a mirror that saw the re-parenting and one loaded after it. All three give the same
    bits inside that window and refuse a time beyond it."""
    owner, reader = client_factory(shared_server), client_factory(shared_server)
    owner.define("rp-s", "earth", {"kind": "sampled", "t": [0.0, 1.0],
                                   "position": [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], "max_samples": 100})
    owner.define("rp-f", "rp-s", {"kind": "fixed", "position": [0.0, 1.0, 0.0]})
    x = [[0.1, 0.2, 0.3, 0.0, 0.0, 0.0]]
    with reader.listener() as saw:
        assert saw.wait_for(lambda tree: "rp-f" in tree, 10)
        owner.redefine("rp-f", parent="earth")
        owner.update("rp-s", 2.0, [5.0, 0.0, 0.0])
        assert owner.flush(10)["applied"] >= 1
        moved = lambda tree: tree.frame("rp-f").parent == "earth" and tree.frame("rp-s").motion.window[1] == 2.0
        assert saw.wait_for(moved, 10)
        with reader.listener() as loaded:
            assert loaded.wait_for(lambda tree: "rp-f" in tree and moved(tree), 10)
            remote = reader.transform("earth", "rp-f", 0.5, x)
            for mirror in (saw, loaded):
                np.testing.assert_array_equal(mirror.transform("earth", "rp-f", 0.5, x), remote)
            for answer in (reader, saw, loaded):
                with pytest.raises(errors.FutureExtrapolationError):
                    answer.transform("earth", "rp-f", 2.0, x)


def test_mirror_first_asks_the_server_only_for_what_the_mirror_lacks():
    class Stub(FrameLookup):
        def __init__(self, exc=None):
            self.exc, self.calls = exc, 0

        def lookup(self, target, source, t, order=2):
            self.calls += 1
            if self.exc:
                raise self.exc
            return TransformResult(None, [source, target], [])

        def transform(self, target, source, t, states, *, keep_dtype=False):
            return self.lookup(target, source, t) and np.asarray(states)

    server = Stub()
    for exc, asks_server in ((None, False), (errors.UnknownFrameError("x"), True),
                             (errors.FutureExtrapolationError("x"), True), (errors.NotConnectedError("x"), False)):
        mirror, server.calls = Stub(exc), 0
        frames = MirrorFirst(mirror, server)
        if exc is None or asks_server:
            frames.lookup("a", "b", 0.0)
            frames.transform("a", "b", 0.0, [0.0, 0.0, 0.0])
        else:
            with pytest.raises(type(exc)):
                frames.lookup("a", "b", 0.0)
        assert server.calls == (2 if asks_server else 0) and frames.fallbacks == server.calls


def test_mirror_holds_state_frame_follows_the_jump_counters():
    from clients.feed import mirror_holds_state_frame
    from rfm_server.frames.motion import IntermediateMotion
    from rfm_server.frames.tree import FrameTree

    tree = FrameTree("sun", "DU", "TU")
    tree.add("v/nav", "sun", FixedMotion([1.0, 0.0, 0.0]))
    im = IntermediateMotion([0.0], [[0.0] * 3], [[0.5, 0.0, 0.0]], [[0.0] * 3], jumps_position=[1, 0, 0])
    tree.add("v/if0", "v/nav", im)
    state = {"frame": "v/if0", "intermediate": {"name": "v/if0", "jumps_position": [1, 0, 0], "jumps_velocity": [0, 0, 0]}}
    assert mirror_holds_state_frame(tree, state)
    assert not mirror_holds_state_frame(tree, {**state, "intermediate": {**state["intermediate"], "jumps_position": [2, 0, 0]}})
    assert mirror_holds_state_frame(tree, {"frame": "v/nav"}) and not mirror_holds_state_frame(tree, {"frame": "w/nav"})


def test_child_processes_always_end_with_their_group(tmp_path):
    """A child that ignores SIGINT and SIGTERM and leaves a grandchild: stop() still ends both."""
    import os
    import select
    import signal
    import sys

    from clients.processes import Child

    # a child that ignores SIGINT/SIGTERM and a grandchild, both blocked until a signal ends them
    code = ("import signal, subprocess, sys\n"
            "signal.signal(signal.SIGINT, signal.SIG_IGN); signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
            "g = subprocess.Popen([sys.executable, '-c', 'import signal; signal.pause()'])\n"
            "print('grandchild', g.pid, flush=True)\n"
            "signal.pause()\n")
    p = Child("stubborn", [sys.executable, "-c", code], tmp_path / "stubborn.log")
    grandchild = int(p.wait_line("grandchild", 30).split()[1])
    gone = os.pidfd_open(grandchild)  # readable once the grandchild has ended
    try:
        with pytest.raises(TimeoutError):
            p.wait_line("never printed", 0.0)  # not there: refused at once, nothing waited for
        assert p.stop(signal.SIGINT, 0.5, escalate_s=0.5) == -signal.SIGKILL
        assert select.select([gone], [], [], 10.0)[0] == [gone]
    finally:
        os.close(gone)
    assert "grandchild" in (tmp_path / "stubborn.log").read_text()


def test_a_server_that_does_not_answer_is_a_request_timeout(shared_server, session_factory):
    """A queryable that holds the query past the deadline: RequestTimeoutError, not a frame error."""
    held = []
    session = session_factory(shared_server.port)
    q = session.declare_queryable("mute/transform", held.append)  # never replies; local to the client's session
    try:
        c = RfmClient(session, prefix="mute", client_id="impatient", timeout_s=0.3)
        try:
            with pytest.raises(errors.RequestTimeoutError):
                c.lookup("sun", "moon", 0.0)
            with pytest.raises(errors.RequestTimeoutError):
                c.transform("sun", "moon", 0.0, [0.0, 0.0, 0.0])
        finally:
            c.close()
    finally:
        held.clear()
        q.undeclare()


class _Feed:
    """What Presence and HeldStates read of a StateFeed."""

    def __init__(self) -> None:
        self.server_up, self.server_since = True, 0.0


class _Mirror:
    """A mirror holding a FrameTree; ``wait_for`` checks its predicate once (no waiting)."""

    def __init__(self, tree) -> None:
        self.tree = tree

    def wait_for(self, predicate, timeout_s=0.0):
        return bool(predicate(self.tree))


def test_held_states_keep_order_until_the_mirror_reaches_their_frame():
    """No server: a state whose intermediate frame jumped beyond the mirror is held, and so is
    every later state of that vehicle (even those the mirror could answer); the moment the
    mirror reaches the jump, all go out in arrival order. Another vehicle is not held up."""
    from clients.feed import HeldStates
    from rfm_server.frames.motion import IntermediateMotion
    from rfm_server.frames.tree import FrameTree

    tree = FrameTree("sun", "DU", "TU")
    tree.add("v/nav", "sun", FixedMotion([1.0, 0.0, 0.0]))
    tree.add("w/nav", "sun", FixedMotion([2.0, 0.0, 0.0]))
    tree.add("v/if0", "v/nav", IntermediateMotion([0.0], [[0.0] * 3], [[0.5, 0.0, 0.0]], [[0.0] * 3],
                                                  jumps_position=[1, 0, 0]))
    feed = _Feed()
    feed.server_up = False
    frames = StateFrames(_Mirror(tree), server=None)
    held = HeldStates(frames, lambda: feed.server_up)
    done: list[tuple[str, int]] = []

    def compute(msg, lookup):
        assert lookup is frames.local
        done.append((msg["vehicle"], msg["seq"]))

    def state(vehicle, seq, jumps=None):
        if jumps is None:
            return {"vehicle": vehicle, "seq": seq, "frame": f"{vehicle}/nav"}
        return {"vehicle": vehicle, "seq": seq, "frame": "v/if0",
                "intermediate": {"name": "v/if0", "jumps_position": jumps, "jumps_velocity": [0, 0, 0]}}

    held.submit(state("v", 0, [1, 0, 0]), compute)
    held.submit(state("v", 1, [2, 0, 0]), compute)  # the jump the mirror has not heard of
    held.submit(state("v", 2, [1, 0, 0]), compute)  # answerable, but after a held one
    held.submit(state("w", 0), compute)
    assert done == [("v", 0), ("w", 0)] and len(held) == 2
    assert held.retry() == 0 and len(held) == 2
    tree.frame("v/if0").motion.jumps_position[:] = [2, 0, 0]  # the replayed jump report arrived
    assert held.retry() == 2 and len(held) == 0
    assert done == [("v", 0), ("w", 0), ("v", 1), ("v", 2)] and held.ever_held == 2


def test_presence_tells_an_outage_from_a_vehicle_that_left(monkeypatch):
    import clients.feed as feed_mod

    now = [100.0]
    monkeypatch.setattr(feed_mod.time, "monotonic", lambda: now[0])
    feed = _Feed()
    feed.server_since = 99.9  # the first server, seen at start
    pr = feed_mod.Presence(feed, stale_after_s=2.0, grace_s=1.0, reconnect_s=8.0)
    # a vehicle that leaves while the server is up: stale once the grace has passed
    pr.gone("a")
    assert pr.verdict("a", last_wall=100.0) is None
    now[0] = 101.5
    assert pr.verdict("a", last_wall=100.0) == "its client left"
    # an outage: every token goes with the router; nothing is stale while the server is away
    pr.alive("a")
    pr.gone("a"), pr.gone("b")
    feed.server_up = False
    now[0] = 112.0
    assert pr.verdict("a", 101.5) is None and pr.verdict("b", 101.5) is None
    # the server is back: clients have reconnect_s to come back and send what they published
    feed.server_up, feed.server_since = True, 112.0
    pr.alive("a")
    now[0] = 115.0
    assert pr.verdict("a", 101.5) is None and pr.verdict("b", 101.5) is None
    now[0] = 120.5
    assert pr.verdict("a", 120.0) is None  # back and publishing
    assert pr.verdict("b", 101.5) == "its client left and did not come back after the server did"
    assert pr.verdict("a", 117.0).startswith("no state for")  # back, then silent


def test_connect_checks_the_locator_and_its_wait_is_interruptible():
    import threading

    from clients.client import Interrupted

    with pytest.raises(errors.InvalidMessageError, match="not a zenoh locator"):
        connect("127.0.0.1:7447", wait_s=0)
    stop = threading.Event()
    told: list[str] = []

    def announce(line: str) -> None:  # the wait has begun: interrupt it now
        told.append(line)
        stop.set()

    t0 = time.monotonic()
    with pytest.raises(Interrupted):
        connect(f"tcp/127.0.0.1:{free_port()}", wait_s=30, stop=stop, announce=announce)
    assert time.monotonic() - t0 < 5
    assert told and "waiting up to 30 s for a zenoh router" in told[0]


def test_a_mirror_past_an_old_state_sends_it_to_the_server():
    """Mirrors keep a window of an intermediate frame's newest segments: a state older than the
    window is not the mirror's to answer (times: tree in s, the frame's parent in min)."""
    from clients.feed import mirror_holds_state_frame, mirror_is_past_state_frame
    from rfm_server.frames.motion import IntermediateMotion
    from rfm_server.frames.tree import FrameTree

    tree = FrameTree("sun", "km", "s")
    tree.add("v/nav", "sun", FixedMotion([1.0, 0.0, 0.0]), time_unit="min")
    seg = [[0.0] * 3]
    tree.add("v/if0", "v/nav", IntermediateMotion([10.0, 20.0], seg * 2, seg * 2, seg * 2, jumps_position=[2, 0, 0]))
    im = {"name": "v/if0", "jumps_position": [1, 0, 0], "jumps_velocity": [0, 0, 0]}
    inside, before = {"frame": "v/if0", "t": 900.0, "intermediate": im}, {"frame": "v/if0", "t": 540.0, "intermediate": im}
    assert mirror_holds_state_frame(tree, inside) and not mirror_is_past_state_frame(tree, inside)  # 15 min
    assert not mirror_holds_state_frame(tree, before) and mirror_is_past_state_frame(tree, before)  # 9 min < 10


class _CountingSession:
    """A zenoh session that records what the client sends through it (gets, puts, publishers)."""

    def __init__(self, session) -> None:
        self._session, self.sent = session, []

    def get(self, key, *args, **kw):
        self.sent.append(("get", str(key)))
        return self._session.get(key, *args, **kw)

    def put(self, key, *args, **kw):
        self.sent.append(("put", str(key)))
        return self._session.put(key, *args, **kw)

    def declare_publisher(self, key, *args, **kw):
        self.sent.append(("publisher", str(key)))
        return self._session.declare_publisher(key, *args, **kw)

    def __getattr__(self, name):
        return getattr(self._session, name)


def _write_policy(path, roles: dict[str, str]):
    path.write_text("[roles]\n" + "".join(f'"{i}" = "{r}"\n' for i, r in roles.items()))
    return path


def test_a_write_the_role_forbids_is_refused_before_sending(server_factory, client_factory, tmp_path):
    """Server with an access policy (``--access``): the client learns its role at connect; a
    reader's writes and a writer's administration raise AccessDeniedError at once, naming the
    identity, its role and the operation, with nothing sent; an operator removes a stale frame."""
    policy = _write_policy(tmp_path / "roles.toml", {"rfm-server": "server", "ro-display": "reader",
                                                     "rw-vehicle": "writer", "rw-gone": "writer", "ops": "operator"})
    srv = server_factory("--access", str(policy), "--snapshot", str(tmp_path / "snapshot.json"))
    reader = client_factory(srv, client_id="ro-display")
    assert reader.access == {"v": 1, "enforced": True, "identity": "ro-display", "role": "reader", "actions": ["read"]}
    assert reader.role == "reader"
    counted = reader.session = _CountingSession(reader.session)
    calls = {
        "define": lambda: reader.define("ro-frame", "earth", FixedMotion()),
        "redefine": lambda: reader.redefine("earth", FixedMotion()),
        "remove": lambda: reader.remove("earth"),
        "intermediate": lambda: reader.intermediate({"op": "release", "name": "earth"}),
        "update": lambda: reader.update("earth", [0.0], [[0.0, 0.0, 0.0]]),
        "motion update": lambda: reader.update_motion("earth", FixedMotion()),
        "admin": lambda: reader.remove_stale("earth"),
    }
    for what, call in calls.items():
        with pytest.raises(errors.AccessDeniedError) as exc_info:
            call()
        msg = str(exc_info.value)
        assert exc_info.value.field == "client_id" and exc_info.value.code == 18
        assert "'ro-display'" in msg and "'reader'" in msg and what in msg, msg
    assert counted.sent == []  # refused here: no round trip
    assert "earth" in reader.list_frames()  # reads are a reader's to make

    writer = client_factory(srv, client_id="rw-vehicle")
    assert writer.role == "writer"
    writer.define("rw-frame", "earth", FixedMotion([1.0, 0.0, 0.0]))
    counted = writer.session = _CountingSession(writer.session)
    with pytest.raises(errors.AccessDeniedError, match="'rw-vehicle' has role 'writer'.*'admin' is needed"):
        writer.remove_stale("rw-frame")
    assert counted.sent == []

    # the same refusal made by the server when the client does not know its role
    reader.session = reader.session._session
    reader.access, reader._access_for = None, reader.server_id
    with pytest.raises(errors.AccessDeniedError):
        reader.define("ro-frame", "earth", FixedMotion())
    assert "ro-frame" not in reader.list_frames()

    # an operator clears the stale frames of a writer that has gone
    ops = client_factory(srv, client_id="ops")
    with ops.listener() as tf:
        with connect(srv.endpoint, client_id="rw-gone") as gone:
            gone.define("gone-frame", "earth", FixedMotion([0.0, 1.0, 0.0]))
        assert tf.wait_for(lambda t: "gone-frame" in t and t.frame("gone-frame").stale, 10.0)
        ops.remove_stale("gone-frame")
        assert tf.wait_for(lambda t: "gone-frame" not in t, 5.0)
    assert "gone-frame" not in ops.list_frames()


def test_the_login_is_the_client_id_and_a_silent_refusal_is_an_access_error(server_factory, tmp_path):
    """User/password with zenoh access control generated from the policy: the client id
    defaults to the login; a client id that is not the login has its writes dropped by zenoh,
    which the client reports as AccessDeniedError naming the key, not as a missing server."""
    from rfm_server import acl
    from rfm_server.access import Policy

    policy = _write_policy(tmp_path / "roles.toml", {"rfm-server": "server", "vehicle-leo": "writer",
                                                     "vehicle-geo": "writer", "display": "reader"})
    creds = tmp_path / "credentials.txt"
    creds.write_text("rfm-server:pw-s\nvehicle-leo:pw-l\nvehicle-geo:pw-g\ndisplay:pw-d\nstranger:pw-x\n")
    port = free_port()
    conf = acl.server_config(Policy.load(policy), "usrpwd", listen=f"tcp/127.0.0.1:{port}", credentials=str(creds))
    server_conf = tmp_path / "server.json5"
    server_conf.write_text(acl.render(conf))
    srv = server_factory("--zenoh-config", str(server_conf), "--access", str(policy), "--snapshot",
                         str(tmp_path / "snapshot.json"), port=port)

    def client_conf(user: str, password: str):
        path = tmp_path / f"client-{user}.json5"
        path.write_text('{ mode: "client", connect: { endpoints: ["%s"] }, scouting: { multicast: { enabled: false } },'
                        ' transport: { auth: { usrpwd: { user: "%s", password: "%s" } } } }' % (srv.endpoint, user, password))
        return str(path)

    leo = client_conf("vehicle-leo", "pw-l")
    with connect(zenoh_config=leo, wait_s=10) as c:
        assert c.client_id == "vehicle-leo" and c.role == "writer"
        c.define("leo-frame", "earth", FixedMotion([1.0, 0.0, 0.0]))
        assert c.frame("leo-frame")["owner"] == "vehicle-leo"
    with connect(zenoh_config=leo, client_id="vehicle-geo", wait_s=10, timeout_s=2.0) as c:
        assert c.role == "writer"  # vehicle-geo may write, but this login is vehicle-leo
        with pytest.raises(errors.AccessDeniedError, match="no reply to rfm/define/vehicle-geo.*not your login"):
            c.define("geo-frame", "earth", FixedMotion())
        c.update("leo-frame", [1.0], [[0.0, 0.0, 0.0]])  # dropped by zenoh, and so would its acknowledgement be
        with pytest.raises(errors.RequestTimeoutError, match="no acknowledgement ever came.*not your login"):
            c.flush(timeout_s=0.5)
        c.window = None  # nothing to flush at close
    with connect(zenoh_config=client_conf("display", "pw-d"), wait_s=10) as c:
        assert c.client_id == "display" and c.role == "reader"
        with pytest.raises(errors.AccessDeniedError, match="'display' has role 'reader'"):
            c.define("display-frame", "earth", FixedMotion())
        assert "leo-frame" in c.list_frames() and "geo-frame" not in c.list_frames()
    # a login the policy does not name is shown nothing by zenoh, the server included
    with pytest.raises(errors.ServerUnavailableError, match="you log in as 'stranger'.*policy does not name"):
        connect(zenoh_config=client_conf("stranger", "pw-x"), wait_s=0.5)


def test_every_write_names_its_client_and_carries_its_session(shared_server, client_factory, session_factory):
    """The scoped keys and the ``session`` field on the wire, seen by a raw subscriber."""
    from _wait import Collector

    c = client_factory(shared_server, client_id="scoped")
    assert re.fullmatch(r"[0-9a-f]{32}", c.session_id)
    seen = Collector()
    tap = session_factory(shared_server.port)
    sub = tap.declare_subscriber("rfm/update/**", lambda s: seen.append((str(s.key_expr), codec.unpack(s.payload.to_bytes()))))
    try:
        c.define("scoped/track", "earth", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]]})
        c.update("scoped/track", [1.0], [[1.0, 0.0, 0.0]])
        seen.wait_for(lambda items: items, 5.0, "the update on the wire")
        key, msg = seen.snapshot()[0]
        assert key == "rfm/update/scoped/scoped/track" and msg["session"] == c.session_id
        assert c.flush()["applied"] == 1
    finally:
        sub.undeclare()


def test_a_program_refused_access_says_so_in_one_line(server_factory, procs, tmp_path):
    """``rfm vehicle`` as a reader identity (``--client-id``): one line naming the refusal and
    exit code 2, no traceback."""
    policy = _write_policy(tmp_path / "roles.toml", {"rfm-server": "server", "display": "reader"})
    srv = server_factory("--access", str(policy), "--snapshot", str(tmp_path / "snapshot.json"))
    p = procs("veh", "vehicle", "--name", "ro", "--client-id", "display", "--endpoint", srv.endpoint,
              "--wall-duration", "1", "--quiet")
    assert p.wait(60) == 2
    lines = [ln for ln in p.text().splitlines() if ln.strip()]
    assert "Traceback" not in p.text()
    assert [ln for ln in lines if ln.startswith("rfm vehicle: access denied:")] == lines[-1:], lines
    assert "'display' has role 'reader'" in lines[-1]


def test_rfm_admin_removes_stale_frames_for_an_operator_only(server_factory, client_factory, procs, tmp_path):
    """``rfm admin remove-stale``: an operator removes a gone writer's stale frame; a writer is
    refused in one line (exit 2); ``rfm admin access`` prints the identity's role."""
    policy = _write_policy(tmp_path / "roles.toml", {"rfm-server": "server", "w-left": "writer", "ops": "operator"})
    srv = server_factory("--access", str(policy), "--snapshot", str(tmp_path / "snapshot.json"))
    ep = ["--endpoint", srv.endpoint]
    watcher = client_factory(srv, client_id="ops-watch")
    with watcher.listener() as tf:
        with connect(srv.endpoint, client_id="w-left") as gone:
            gone.define("left-frame", "earth", FixedMotion([0.0, 0.0, 1.0]))
        assert tf.wait_for(lambda t: "left-frame" in t and t.frame("left-frame").stale, 10.0)
        refused = procs("admin-w", "admin", *ep, "--client-id", "w-left", "remove-stale", "left-frame")
        assert refused.wait(60) == 2
        assert "access denied:" in refused.text() and "'w-left' has role 'writer'" in refused.text()
        assert "Traceback" not in refused.text()
        ok = procs("admin-ops", "admin", *ep, "--client-id", "ops", "remove-stale", "left-frame")
        assert ok.wait(60) == 0 and "removed left-frame" in ok.text()
        assert tf.wait_for(lambda t: "left-frame" not in t, 5.0)
    who = procs("admin-who", "admin", *ep, "--client-id", "ops", "access")
    assert who.wait(60) == 0 and "identity ops: role operator, actions admin, publish, read, write" in who.text()


def test_the_login_identity_of_a_zenoh_config(tmp_path):
    """The default client id: the usrpwd user, else the common name of the mutual-TLS client
    certificate (deploy/tls/make-certs.sh issues CN = identity), else none."""
    import json
    import shutil
    import subprocess

    import zenoh

    from clients.client import login_identity

    conf = zenoh.Config()
    assert login_identity(conf) is None
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": "vehicle-leo", "password": "pw"}))
    assert login_identity(conf) == "vehicle-leo"
    if shutil.which("openssl") is None:
        pytest.skip("no openssl to issue a certificate")
    subprocess.run(["bash", str(REPO / "deploy" / "tls" / "make-certs.sh"), str(tmp_path / "tls"), "display"],
                   check=True, capture_output=True, timeout=60)
    tls = {"root_ca_certificate": str(tmp_path / "tls" / "ca.pem"),
           "connect_certificate": str(tmp_path / "tls" / "clients" / "display.pem"),
           "connect_private_key": str(tmp_path / "tls" / "clients" / "display-key.pem")}
    conf = zenoh.Config()
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    assert login_identity(conf) is None  # a certificate without mutual TLS authenticates nobody
    conf.insert_json5("transport/link/tls/enable_mtls", "true")
    assert login_identity(conf) == "display"


def test_the_write_check_keeps_the_access_answer_it_used_not_one_that_came_after(shared_server, client_factory):
    """``update()`` remembers the access answer that allowed writes; one that replaces it
    meanwhile (another thread's ``fetch_access``, here right after the check) is not taken for
    allowed: the next write is checked against it and refused before sending."""
    c = client_factory(shared_server)
    c.define("ac-w", "earth", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]]})
    refusing = {"v": 1, "enforced": True, "identity": c.client_id, "role": "reader", "actions": ["read"]}
    check = c.check_allowed

    def check_then_replaced(action, operation):
        used = check(action, operation)
        c.access = refusing
        return used

    c._writes_allowed_by = object()  # (nothing remembered: the next write is checked)
    c.check_allowed = check_then_replaced
    c.update("ac-w", 1.0, [1.0, 0.0, 0.0])  # allowed by the answer it was checked with
    del c.check_allowed
    with pytest.raises(errors.AccessDeniedError):
        c.update("ac-w", 2.0, [2.0, 0.0, 0.0])
    assert c.flow()["sent"] == 1
