"""The client library against a server process; several client processes at once."""

from __future__ import annotations

import numpy as np
import pytest

from clients import RfmClient, TreeListener, connect
from rfm_server.frames import errors
from rfm_server.frames.motion import FixedMotion, UniformMotion
from rfm_server.service import load_frames_file
from tests.conftest import REPO

SOLAR = REPO / "deploy" / "frames" / "solar_system.toml"


def test_define_transform_and_errors(server, client_factory):
    c = client_factory(server, client_id="alice")
    fd = c.define("probe", "earth", FixedMotion([7000.0, 0.0, 0.0]))
    assert fd["owner"] == "alice" and c.owned == ["probe"]
    out = c.transform("earth", "probe", 0.0, [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(out, [[7000.0, 0.0, 0.0], [7001.0, 0.0, 0.0]])
    T = c.transform("earth", "probe", 0.0)
    assert T.matrix.shape == (6, 6)
    r = c.lookup("moon", "probe", 5.0, np.zeros((3, 6)))
    assert r.path == ["probe", "earth", "moon"] and r.stale == [] and r.states.shape == (3, 6)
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


def test_listener_mirrors_and_follows_updates(server, client_factory):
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


def test_update_by_non_owner_is_refused(server, client_factory):
    owner = client_factory(server, client_id="owner")
    thief = client_factory(server, client_id="thief")
    owner.define("craft", "sun", {"kind": "sampled", "t": [0.0], "position": [[1.0, 0, 0]]})
    before = owner.frame("craft")["motion"]["t"]
    thief.update("craft", [5.0], [[9.0, 9.0, 9.0]])
    deadline = __import__("time").monotonic() + 5
    while not thief.refusals and __import__("time").monotonic() < deadline:
        __import__("time").sleep(0.01)
    assert isinstance(thief.refusals[0], errors.NotOwnerError)
    assert owner.frame("craft")["motion"]["t"] == before


def test_clients_in_own_subtrees_transform_into_each_other(server, agent_factory):
    """Three client processes, each with its own subtree, each asking about another's frames."""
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


def test_connect_with_zenoh_config_file(server, tmp_path):
    conf = tmp_path / "client.json5"
    conf.write_text('{ mode: "client", connect: { endpoints: ["%s"] }, scouting: { multicast: { enabled: false } } }'
                    % server.endpoint)
    with connect(zenoh_config=str(conf), client_id="from-file") as c:
        assert "from-file" in c.status()["clients_alive"]


def test_connect_as_peer(server):
    with connect(server.endpoint, mode="peer", client_id="a-peer") as c:
        assert c.path("sun", "moon") == ["moon", "earth", "sun"]


def test_public_surface():
    import clients
    import clients.client

    assert set(clients.client.__all__) == {"connect", "RfmClient", "TreeListener", "TransformResult", "DEFAULT_ENDPOINT"}
    assert set(clients.client.__all__) <= set(clients.__all__)
    assert RfmClient is clients.RfmClient


def test_listener_stays_equal_to_server_under_random_changes(server, client_factory):
    """Seeded random defines / redefines / reparents / removes / updates by two owners; the
    mirror must end equal to the server's tree and answer the same transforms."""
    import random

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
