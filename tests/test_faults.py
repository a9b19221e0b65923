"""Faults: owners and the server killed with SIGKILL, and thousands of bad requests."""

from __future__ import annotations

import random
import time
from typing import Any

import msgpack
import numpy as np
import pytest

from rfm_server.protocol import codec
from rfm_server.frames import errors
from _wait import Collector
from tests.test_service import query



def _acks(session: Any, client_id: str) -> Collector:
    """The server's acknowledgements of ``client_id``'s updates (``P/ack/<id>``), as they come;
    the subscriber lives as long as the session."""
    acks = Collector()
    acks.subscriber = session.declare_subscriber(  # type: ignore[attr-defined]  # kept: dropping undeclares
        f"rfm/ack/{client_id}", lambda smp: acks.append(codec.unpack(smp.payload.to_bytes())))
    return acks

def test_owner_sigkill_marks_frames_stale_within_1s(server, agent_factory, client_factory):
    owner = agent_factory(server, "doomed")
    owner.call("define", name="rover", parent="earth_fixed", motion={"kind": "fixed", "position": [6378.0, 0, 0]})
    owner.call("define", name="mast", parent="rover", motion={"kind": "fixed", "position": [0, 0, 0.002]})
    watcher = client_factory(server, client_id="watcher")
    with watcher.listener() as tf:
        assert not tf.is_stale("rover")
        t_kill = time.monotonic()
        owner.kill()
        assert tf.wait_for(lambda t: t.frame("rover").stale and t.frame("mast").stale, 1.0)
        dt = time.monotonic() - t_kill
        assert dt < 1.0, dt
        # policy 'answer': still answered, flagged stale
        r = watcher.lookup("sun", "mast", 0.0, order=1)
        assert r.stale == ["mast", "rover"]
        assert set(watcher.status()["stale_frames"]) == {"rover", "mast"}
        assert "doomed" not in watcher.status()["clients_alive"]


def test_server_sigkill_and_restart_loses_nothing_acknowledged(server_factory, agent_factory, client_factory, tmp_path):
    snap = tmp_path / "rfm.snap"
    srv = server_factory("--snapshot", str(snap))
    a = agent_factory(srv, "alpha")
    b = agent_factory(srv, "beta")
    acked = []
    for i in range(5):
        a.call("define", name=f"a{i}", parent="earth" if i == 0 else f"a{i - 1}", motion={"kind": "fixed", "position": [i, 0, 0]})
        acked.append(f"a{i}")
    b.call("define", name="track", parent="moon", motion={"kind": "sampled", "t": [0.0, 1.0],
                                                       "position": [[0, 0, 0], [1, 0, 0]]})
    acked.append("track")
    b.call("update", name="track", t=[2.0, 3.0], position=[[2, 0, 0], [3, 0, 0]])
    watcher = client_factory(srv, client_id="watcher")
    with watcher.listener() as tf:
        assert tf.wait_for(lambda t: t.frame("track").motion.window[1] == 3.0, 5.0)
        before = tf.transform("sun", "a4", 0.0, [[0.0, 0.0, 0.0]])
        old_server = tf.server_id
        srv.kill()
        # the mirror keeps answering while the server is gone
        np.testing.assert_array_equal(tf.transform("sun", "a4", 0.0, [[0.0, 0.0, 0.0]]), before)
        with pytest.raises(errors.ServerUnavailableError):
            watcher.status(timeout_s=0.5)
        srv2 = server_factory("--snapshot", str(snap), port=srv.port)
        assert a.call("wait_reannounced", timeout_s=15.0)
        assert b.call("wait_reannounced", timeout_s=15.0)
        st = watcher.wait_for_server(15.0)
        assert st["server_id"] != old_server
        names = watcher.list_frames()
        assert set(acked) <= set(names)
        assert not set(acked) & set(st["stale_frames"])  # owners alive again: fresh
        assert watcher.frame("track")["motion"]["t"][-1] == 3.0
        # the listener resynchronised with the new server and follows it
        assert tf.wait_for(lambda _t: tf.server_id == st["server_id"], 10.0)  # woken by its resync
        b.call("update", name="track", t=[4.0], position=[[4, 0, 0]])
        assert tf.wait_for(lambda t: t.frame("track").motion.window[1] == 4.0, 5.0)
        a.call("define", name="late", parent="a4", motion={"kind": "fixed"})
        assert tf.wait_for(lambda t: "late" in t, 5.0)
        np.testing.assert_allclose(watcher.transform("sun", "a4", 0.0, [[0.0, 0.0, 0.0]]), before, rtol=1e-14)
    assert srv2.terminate() == 0


# ------------------------------------------------------------------------------------- fuzz

WILD = ["a/*", "**", "a$b", "#x", "x?", "", "/lead", "trail/", "a//b", "sp ace", "@adm", "x" * 300, "é"]


def _bad_requests(rng: random.Random, n: int, max_batch: int):
    """(key, payload) pairs, each of which must be refused."""
    valid_t = {"v": 1, "target": "moon", "source": "mars", "t": 0.0}
    for _ in range(n):
        k = rng.randrange(17)
        if k == 0:  # not msgpack at all / truncated
            raw = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
            try:
                if isinstance(msgpack.unpackb(raw), dict):
                    raw = b"\xc1" + raw
            except Exception:  # noqa: BLE001 -- we want undecodable bytes, whatever the reason
                pass
            yield rng.choice(["rfm/transform", "rfm/define/fuzz", "rfm/path", "rfm/list"]), raw
        elif k == 1:
            yield "rfm/transform", codec.encode(valid_t)[: rng.randrange(1, 20)]
        elif k == 2:  # missing field
            m = dict(valid_t)
            del m[rng.choice(["v", "target", "source", "t"])]
            yield "rfm/transform", codec.encode(m)
        elif k == 3:  # wrong types
            m = dict(valid_t)
            m[rng.choice(["target", "source", "t", "v"])] = rng.choice([None, True, [1], {"a": 1}, 3, "x"]) \
                if True else None
            if m["v"] == 1 and isinstance(m["target"], str) and isinstance(m["source"], str) and \
                    isinstance(m["t"], (int, float)) and not isinstance(m["t"], bool):
                m["t"] = "soon"
            yield "rfm/transform", codec.encode(m)
        elif k == 4:  # NaN / Inf in t or states
            m = dict(valid_t)
            bad = rng.choice([float("nan"), float("inf"), float("-inf")])
            if rng.random() < 0.5:
                m["t"] = bad
            else:
                st = np.zeros((rng.randrange(1, 5), 6))
                st[rng.randrange(st.shape[0]), rng.randrange(6)] = bad
                m["states"] = st
            yield "rfm/transform", codec.encode(m)
        elif k == 5:  # unknown frames
            m = dict(valid_t)
            m[rng.choice(["target", "source"])] = f"ghost{rng.randrange(10**6)}"
            yield rng.choice(["rfm/transform", "rfm/path"]), codec.encode(m)
        elif k == 6:  # wildcard / unsafe names
            m = dict(valid_t)
            m[rng.choice(["target", "source"])] = rng.choice(WILD)
            yield "rfm/transform", codec.encode(m)
        elif k == 7:  # define with unsafe name
            yield "rfm/define/fuzz", codec.encode({"v": 1, "op": "define", "client_id": "fuzz", "frame": {
                "name": rng.choice(WILD), "parent": "earth", "motion": {"kind": "fixed"}}})
        elif k == 8:  # cycle: no client owns 'earth' -> NotOwner; or self-parent
            name = rng.choice(["sun", "earth", "moon"])
            yield "rfm/define/fuzz", codec.encode({"v": 1, "op": "redefine", "client_id": "fuzz", "name": name,
                                              "parent": rng.choice(["moon", "earth_fixed", name]),
                                              "motion": {"kind": "fixed"}})
        elif k == 9:  # non-owner removal / duplicate definition
            name = rng.choice(["sun", "earth", "moon", "mars"])
            if rng.random() < 0.5:
                yield "rfm/define/fuzz", codec.encode({"v": 1, "op": "remove", "client_id": "fuzz", "name": name})
            else:
                yield "rfm/define/fuzz", codec.encode({"v": 1, "op": "define", "client_id": "fuzz", "frame": {
                    "name": name, "parent": "ssb", "motion": {"kind": "fixed"}}})
        elif k == 10:  # oversized batch
            m = dict(valid_t)
            m["states"] = np.zeros((max_batch + 1 + rng.randrange(100), 3))
            yield "rfm/transform", codec.encode(m)
        elif k == 11:  # wrong dtype / shape / byte count
            arr = {"dtype": rng.choice(["<i4", ">f8", "<f2", "float64", "<f8"]), "shape": [2, 3], "data": b"\0" * 48}
            if arr["dtype"] == "<f8":
                arr["data"] = b"\0" * rng.choice([0, 47, 49, 96])
            m = dict(valid_t, states=arr)
            yield "rfm/transform", codec.encode(m)
        elif k == 12:  # bad motion
            motion = rng.choice([{"kind": "warp"}, {"kind": "fixed", "position": [1, 2]},
                                 {"kind": "fixed", "orientation": [0, 0, 0, 0]},
                                 {"kind": "kepler", "mu": -1, "a": 1, "e": 0},
                                 {"kind": "kepler", "mu": 1, "a": 1, "e": 1.5},
                                 {"kind": "fixed", "position": [float("nan"), 0, 0]},
                                 {"kind": "uniform", "spin": 3}])
            yield "rfm/define/fuzz", codec.encode({"v": 1, "op": "define", "client_id": "fuzz", "frame": {
                "name": f"new{rng.randrange(10**6)}", "parent": "earth", "motion": motion}})
        elif k == 13:  # wrong version / extra field / bad op
            m = rng.choice([dict(valid_t, v=2), dict(valid_t, extra=1),
                            {"v": 1, "op": "explode", "client_id": "fuzz", "name": "earth"}])
            yield ("rfm/define/fuzz" if "op" in m else "rfm/transform"), codec.encode(m)
        elif k == 14:  # bad list root / not a map at all
            yield rng.choice([("rfm/list", codec.encode({"v": 1, "root": rng.choice(WILD + ["ghost"])})),
                              ("rfm/status", codec.encode([1, 2, 3])), ("rfm/path", codec.encode("hello"))])
        elif k == 15:  # bad client ids
            yield "rfm/define/fuzz", codec.encode({"v": 1, "op": "remove", "client_id": rng.choice(["", "a b", "x/y", "*"]),
                                                   "name": "earth"})
        else:  # writes on an unscoped key, on another client's key, or operator requests on the define key
            m = rng.choice([{"v": 1, "op": "remove", "client_id": "fuzz", "name": "earth"},
                            {"v": 1, "op": "remove_stale", "client_id": "fuzz", "name": "moon"},
                            {"v": 1, "op": "release", "client_id": "fuzz", "name": "moon"}])
            kind = "intermediate" if m["op"] == "release" else "define"
            keys = [f"rfm/{kind}", f"rfm/{kind}/other"] + (["rfm/define/fuzz"] if m["op"] == "remove_stale" else [])
            yield rng.choice(keys), codec.encode(m)


def _fuzz(server_factory, session_factory, n, seed):
    max_batch = 1000
    srv = server_factory("--max-batch", str(max_batch))
    s = session_factory(srv.port)
    ok, before = query(s, "rfm/list", {"v": 1})
    ok, want = query(s, "rfm/transform", {"v": 1, "target": "moon", "source": "mars", "t": 7.0, "states": np.ones((2, 6))})
    rng = random.Random(seed)
    codes: dict[int, int] = {}
    for i, (key, payload) in enumerate(_bad_requests(rng, n, max_batch)):
        ok, r = query(s, key, payload)
        assert not ok, (i, key, payload[:200], r)
        codec.schemas().check("error_reply", r)
        assert r["message"]
        assert r["code"] != errors.InternalError.code, r
        codes[r["code"]] = codes.get(r["code"], 0) + 1
    # garbage on the update channel too (no reply there; the server must survive it)
    for i in range(200):
        s.put(f"rfm/update/{rng.choice(['', 'fuzz/', 'other/'])}{rng.choice(['earth', 'moon', 'ghost'])}",
              rng.choice([b"\xc1", codec.encode({"v": 1, "name": "earth", "client_id": "fuzz", "samples": {"t": [0.0], "position": [[0, 0, 0]]}}),
                          codec.encode({"v": 1, "name": "moon", "client_id": "fuzz", "motion": {"kind": "fixed"}})]))
    ok, after = query(s, "rfm/list", {"v": 1})
    for d in (before, after):
        d.pop("seq", None)
    assert after == before
    ok, again = query(s, "rfm/transform", {"v": 1, "target": "moon", "source": "mars", "t": 7.0, "states": np.ones((2, 6))})
    assert ok and again["states"] == want["states"] and again["path"] == want["path"]
    ok, st = query(s, "rfm/status", {"v": 1})
    assert sum(st["errors"].values()) >= n
    expected = {errors.InvalidMessageError.code, errors.UnknownFrameError.code, errors.NotOwnerError.code,
                errors.LimitExceededError.code, errors.InvalidDefinitionError.code, errors.AccessDeniedError.code}
    assert expected <= set(codes), codes
    assert srv.terminate() == 0
    return codes


def test_fuzz_thousands_of_bad_requests(server_factory, session_factory):
    _fuzz(server_factory, session_factory, 2500, seed=20261213)


@pytest.mark.slow
def test_fuzz_many_seeds(server_factory, session_factory):
    for seed in range(4):
        _fuzz(server_factory, session_factory, 5000, seed=seed)


def test_restart_without_snapshot_clients_reannounce_everything(server_factory, agent_factory, client_factory):
    """No snapshot: the clients' re-announcements alone rebuild the tree, across owners."""
    srv = server_factory()
    a = agent_factory(srv, "parent-owner")
    b = agent_factory(srv, "child-owner")
    a.call("define", name="dock", parent="earth", motion={"kind": "fixed", "position": [42164.0, 0, 0]})
    b.call("define", name="ship", parent="dock", motion={"kind": "sampled", "t": [0.0], "position": [[0, 0, 0]]})
    b.call("update", name="ship", t=[1.0], position=[[1.0, 0, 0]])
    watcher = client_factory(srv, client_id="watcher2")
    with watcher.listener() as tf:  # the server's 'updated' event says it applied the sample
        assert tf.wait_for(lambda t: "ship" in t and t.frame("ship").motion.window[1] == 1.0, 5.0)
    srv.kill()
    srv2 = server_factory(port=srv.port)
    assert a.call("wait_reannounced", timeout_s=15.0) and b.call("wait_reannounced", timeout_s=15.0)
    watcher.wait_for_server(10)
    assert {"dock", "ship"} <= set(watcher.list_frames())
    assert watcher.frame("ship")["motion"]["t"] == [0.0, 1.0]
    assert watcher.frame("ship")["owner"] == "child-owner"
    assert srv2.terminate() == 0


def test_samples_published_across_a_server_restart_are_all_kept(server_factory, agent_factory, client_factory, tmp_path):
    """Samples sent while the server is down or re-announcing are not lost: the owner keeps
    what it published and re-announces it, and no update overtakes the announcement."""
    snap = tmp_path / "s.snap"
    srv = server_factory("--snapshot", str(snap))
    pub = agent_factory(srv, "publisher")
    pub.call("define", name="probe", parent="earth", motion={"kind": "sampled", "t": [0.0], "position": [[0.0, 0, 0]]})
    pub.call("burst", name="probe", t0=1.0, n=300)
    srv.kill()
    pub.call("burst", name="probe", t0=301.0, n=100)  # nobody listening
    srv2 = server_factory("--snapshot", str(snap), port=srv.port)
    pub.call("burst", name="probe", t0=401.0, n=300)  # races the re-announcement
    assert pub.call("wait_reannounced", timeout_s=15.0)
    pub.call("burst", name="probe", t0=701.0, n=100)
    watcher = client_factory(srv2, client_id="w")
    want = [float(i) for i in range(0, 801)]
    got: list[float] = []

    def all_kept(tree: Any) -> bool:
        got[:] = [float(x) for x in tree.frame("probe").motion.to_dict()["t"]] if "probe" in tree else []
        return got == want

    with watcher.listener() as tf:  # every 'updated' event wakes it
        if not tf.wait_for(all_kept, 10.0):
            raise AssertionError((len(got), sorted(set(want) - set(got))[:10]))
    assert srv2.terminate() == 0


# ------------------------------------------------------------------------------ damaged snapshots

import json  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

from rfm_server.protocol.handlers import FrameService  # noqa: E402
from rfm_server.service import load_frames_file  # noqa: E402
from rfm_server.store import FileStore, SnapshotError, decode_snapshot, encode_snapshot  # noqa: E402
from tests.conftest import REPO, child_env, free_port  # noqa: E402


def _good_snapshot_data(extra_frames: int = 3) -> dict:
    from rfm_server.__main__ import default_frames_file

    svc = FrameService(load_frames_file(default_frames_file()), "srv-snap", clock=lambda: 1234.5)
    for k in range(extra_frames):
        r = svc.request("define", codec.encode({"v": 1, "op": "define", "client_id": "c", "frame": {
            "name": f"pad{k}", "parent": "earth_fixed", "motion": {"kind": "fixed", "position": [6378.0 + k, 0, 0]}}}), "c")
        assert r.ok, r.reply
    return svc.snapshot_data()


def _variants(good: bytes, data: dict) -> dict[str, bytes]:
    """20 damaged versions of the snapshot file ``good`` (whose map is ``data``)."""
    head = good.index(b"\n") + 1

    def flip(pos: int, bit: int = 0) -> bytes:
        b = bytearray(good)
        b[pos] ^= 1 << bit
        return bytes(b)

    coord = good.index(codec.encode(6378.0 + 1))  # a stored coordinate: a flipped bit must not load
    with_body = lambda obj: encode_snapshot(obj)  # noqa: E731 -- checksum right, structure wrong
    no_root = {k: v for k, v in data.items() if k != "root"}
    no_frames = {k: v for k, v in data.items() if k != "frames"}
    orphan = dict(data, frames=data["frames"] + [dict(data["frames"][-1], name="orphan", parent="nowhere")])
    bad_motion = dict(data, frames=[dict(data["frames"][0], motion={"kind": "warp"})] + data["frames"][1:])
    return {
        "flip-coordinate": flip(coord + 3, 2),
        "flip-body-start": flip(head),
        "flip-body-end": flip(len(good) - 1, 7),
        "flip-header-digest": flip(good.index(b"sha256=") + 9, 0),
        "flip-header-length": flip(good.index(b"bytes=") + 6, 0),
        "truncated-half": good[: len(good) // 2],
        "truncated-one-byte": good[:-1],
        "truncated-header": good[: head - 5],
        "header-only": good[:head],
        "empty": b"",
        "extended": good + b"\x00garbage",
        "version-3": good.replace(b"RFMSNAP 2", b"RFMSNAP 3", 1),
        "legacy-number": codec.encode(42),
        "legacy-list": codec.encode([1, 2, 3]),
        "legacy-nil": codec.encode(None),
        "checksummed-number": with_body(7),
        "checksummed-list": with_body([data]),
        "no-root": with_body(no_root),
        "no-frames": with_body(no_frames),
        "frames-not-a-list": with_body(dict(data, frames={"a": 1})),
        "frame-without-name": with_body(dict(data, frames=[{"parent": "ssb"}])),
        "orphan-frame": with_body(orphan),
        "bad-motion": with_body(bad_motion),
        "random-bytes": bytes(random.Random(5).randrange(256) for _ in range(300)),
    }


def test_every_damaged_snapshot_variant_is_refused_with_its_file_and_problem(tmp_path):
    data = _good_snapshot_data()
    store = FileStore(tmp_path / "tree.snap")
    store.save(data)
    store.save(data)  # the second save keeps the first as .prev
    good = (tmp_path / "tree.snap").read_bytes()
    assert decode_snapshot(good)[1] == data and (tmp_path / "tree.snap.prev").read_bytes() == good
    variants = _variants(good, data)
    assert len(variants) >= 20
    for name, raw in variants.items():
        (tmp_path / "tree.snap").write_bytes(raw)
        with pytest.raises(SnapshotError) as ei:
            store.load()
        msg = str(ei.value)
        assert msg.startswith(str(tmp_path / "tree.snap")), (name, msg)
        assert f"mv {store.prev} {store.path}" in msg and "intact" in msg, (name, msg)  # how to recover
    # the same damage without an intact .prev: says so
    (tmp_path / "tree.snap.prev").write_bytes(variants["truncated-half"])
    (tmp_path / "tree.snap").write_bytes(variants["flip-coordinate"])
    with pytest.raises(SnapshotError, match="checksum mismatch.*damaged too"):
        store.load()
    os.unlink(tmp_path / "tree.snap.prev")
    with pytest.raises(SnapshotError, match="no previous snapshot"):
        store.load()
    # only .prev left (the operator removed the main file): refused, with the command
    (tmp_path / "tree.snap.prev").write_bytes(good)
    os.unlink(tmp_path / "tree.snap")
    with pytest.raises(SnapshotError, match="is missing but"):
        store.load()


def test_a_format_1_snapshot_still_loads():
    data = _good_snapshot_data()
    tree, out, version = decode_snapshot(codec.encode(data))
    assert version == 1 and out == data and "pad0" in tree


def _run_server(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rfm_server", "--listen", f"tcp/127.0.0.1:{free_port()}", *args],
                          capture_output=True, timeout=timeout, env=child_env(), cwd=str(REPO))


@pytest.mark.parametrize("variant", ["flip-coordinate", "truncated-half", "legacy-number", "legacy-nil",
                                     "no-frames", "orphan-frame"])
def test_the_server_refuses_a_damaged_snapshot_in_one_line_and_keeps_it(tmp_path, variant):
    data = _good_snapshot_data()
    store = FileStore(tmp_path / "tree.snap")
    store.save(data)
    store.save(data)
    raw = _variants((tmp_path / "tree.snap").read_bytes(), data)[variant]
    (tmp_path / "tree.snap").write_bytes(raw)
    out = _run_server("--snapshot", str(tmp_path / "tree.snap"))
    err = out.stderr.decode()
    assert out.returncode == 2, err
    assert "Traceback" not in err
    lines = [json.loads(x) for x in err.splitlines() if x.startswith("{")]
    failed = [e for e in lines if e["event"] == "startup_failed"]
    assert len(failed) == 1 and str(tmp_path / "tree.snap") in failed[0]["error"], err
    assert f"mv {store.prev}" in failed[0]["error"]
    assert (tmp_path / "tree.snap").read_bytes() == raw  # never overwritten
    assert FileStore(store.prev).load()[1] == data  # the last good state is kept


# ------------------------------------------------------------------------------ --network with a snapshot


def test_frames_file_with_an_existing_snapshot_is_not_applied_and_says_so(server_factory, session_factory, tmp_path):
    snap = tmp_path / "tree.snap"
    srv = server_factory("--snapshot", str(snap))
    s = session_factory(srv.port)
    ok, r = query(s, "rfm/define/c", {"v": 1, "op": "define", "client_id": "c", "frame": {
        "name": "pad", "parent": "earth_fixed", "motion": {"kind": "fixed", "position": [6378.0, 0.0, 0.0]}}})
    assert ok, r
    assert srv.terminate() == 0
    other = tmp_path / "other.toml"
    other.write_text('[tree]\nroot = "ssb"\n[[frames]]\nname = "extra"\nparent = "ssb"\nmotion = { kind = "fixed" }\n')
    srv2 = server_factory("--snapshot", str(snap), "--network", str(other), port=srv.port)
    from tests.test_service import query_after_server

    ok, r = query_after_server(s, "rfm/list", {"v": 1, "names_only": True})
    assert ok and "pad" in r["names"] and "extra" not in r["names"]  # the snapshot won
    [line] = [e for e in srv2.log_events() if e["event"] == "frames_not_applied"]
    assert line["frames"] == str(other) and line["snapshot"] == str(snap)
    assert "was not applied" in line["message"] and f"mv {snap}" in line["message"]
    assert srv2.terminate() == 0


# ------------------------------------------------------------------------------ a full disk


@pytest.fixture
def small_disk(tmp_path):
    """A 2 MB tmpfs mounted for the test (root only; skipped elsewhere)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {r.stderr.decode().strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _fill(folder) -> None:
    """Write a file until the disk refuses, in ever smaller pieces (down to one byte)."""
    fd = os.open(folder / "filler", os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        chunk = 1 << 16
        while chunk:
            try:
                os.write(fd, b"\0" * chunk)
            except OSError:
                chunk //= 2
    finally:
        os.close(fd)


def test_full_disk_undoes_changes_and_sigterm_says_what_was_not_saved(server_factory, session_factory, small_disk):
    snap = small_disk / "tree.snap"
    srv = server_factory("--snapshot", str(snap))
    s = session_factory(srv.port)
    ok, r = query(s, "rfm/define/rover", {"v": 1, "op": "define", "client_id": "rover", "frame": {
        "name": "track", "parent": "earth", "motion": {"kind": "sampled", "t": [float(k) for k in range(20)],
                                                       "position": [[7000.0 + k, 0, 0] for k in range(20)]}}})
    assert ok, r
    saved = snap.read_bytes()
    _fill(small_disk)
    # the journal's last block may still take a few small records: define until the disk refuses
    for k in range(100):
        ok, r = query(s, "rfm/define/rover", {"v": 1, "op": "define", "client_id": "rover", "frame": {
            "name": f"late{k}", "parent": "earth", "motion": {"kind": "fixed"}}})
        if not ok:
            break
    assert not ok and r["code"] == errors.InternalError.code and "undone" in r["message"], r
    late = f"late{k}"
    ok, r = query(s, "rfm/intermediate/rover", {"v": 1, "op": "create", "client_id": "rover", "parent": "earth",
                                          "vehicle": "rover", "t": 0.0, "position": [7000.0, 0, 0],
                                          "velocity": [0, 7.5, 0], "critical_position": [1024.0] * 3,
                                          "critical_velocity": [1.0] * 3})
    assert not ok and "undone" in r["message"], r
    ok, r = query(s, "rfm/list", {"v": 1, "names_only": True})
    assert late not in r["names"] and not any(n.startswith("rover/") for n in r["names"])
    acks = _acks(s, "rover")
    s.put("rfm/update/rover/track", codec.encode({"v": 1, "name": "track", "client_id": "rover",
                                             "samples": {"t": np.arange(20.0, 520.0),  # more than a block
                                                         "position": np.full((500, 3), 7020.0)}}))
    acks.wait_for(lambda got: any(a.get("applied", 0) >= 1 for a in got), 10.0, "the update's acknowledgement")
    rc = srv.terminate()
    log = srv.log_text()
    assert rc == 1, log
    assert "Traceback" not in log
    [line] = [e for e in srv.log_events() if e["event"] == "shutdown_unsaved"]
    assert "track" in line["message"] and str(snap) in line["message"] and "No space left" in line["message"]
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler", "tree.snap", "tree.snap.journal"]  # no temporary file
    assert snap.read_bytes() == saved  # the snapshot is intact
    tree, _ = FileStore(snap).load()  # and with its journal: every acknowledged change, not the refused one
    assert "track" in tree and late not in tree and all(f"late{j}" in tree for j in range(k))


# ------------------------------------------------------------------------------ the journal


def _journal_svc(path, clock=None):
    from tests.test_protocol import FakeClock, small_tree

    store = FileStore(path)
    svc = FrameService(small_tree(), "srv-j", clock=clock or FakeClock(), store=store)
    svc.persist()
    return svc, store


def _define(svc, cid, name, parent="earth", **motion):
    r = svc.request("define", codec.encode({"v": 1, "op": "define", "client_id": cid, "frame": {
        "name": name, "parent": parent, "motion": {"kind": "fixed", **motion}}}), cid)
    assert r.ok, r.reply
    return r


def _state(tree):
    return [dict(d, stale=tree.frame(d["name"]).stale) for d in tree.to_dicts()]


def test_journal_replays_every_acknowledged_change(tmp_path):
    svc, store = _journal_svc(tmp_path / "t.snap")
    svc.client_up("alice")
    _define(svc, "alice", "probe", position=[7000.0, 0, 0])
    _define(svc, "alice", "probe/cam", parent="probe")
    _define(svc, "bob", "rock")
    assert svc.request("define", codec.encode({"v": 1, "op": "redefine", "client_id": "alice", "name": "probe",
                                                "parent": "moon"}), "alice").ok
    assert svc.request("define", codec.encode({"v": 1, "op": "remove", "client_id": "bob", "name": "rock"}), "bob").ok
    svc.client_down("alice")  # stale flags: written by the periodic call, as a record
    assert svc.persist_if_dirty() and store.journal_bytes > 0
    snapshot_size = os.path.getsize(store.path)
    tree, data = FileStore(store.path).load()
    assert _state(tree) == _state(svc.tree) and data["journal_seq"] == svc.journal_seq == 6
    assert data["stale_since"] == svc.stale_since and set(svc.stale_since) == {"probe", "probe/cam"}
    assert os.path.getsize(store.path) == snapshot_size  # the acks did not rewrite the snapshot
    svc.client_up("alice")  # fresh again: the stale times go too
    assert svc.persist_if_dirty()
    tree, data = FileStore(store.path).load()
    assert _state(tree) == _state(svc.tree) and data["stale_since"] == {} == svc.stale_since


def test_journal_compaction_empties_it_and_a_half_done_one_is_harmless(tmp_path, monkeypatch):
    import rfm_server.store as store_mod

    monkeypatch.setattr(store_mod, "MIN_COMPACT_BYTES", 2000)
    svc, store = _journal_svc(tmp_path / "t.snap")
    for k in range(30):
        _define(svc, "c", f"f{k}")
    assert store.compaction_due()
    journal_before = (tmp_path / "t.snap.journal").read_bytes()
    assert svc.persist_if_dirty()  # the compaction: a full snapshot, journal emptied
    assert store.journal_bytes == 0 and os.path.getsize(store.journal) == 0
    tree, data = FileStore(store.path).load()
    assert _state(tree) == _state(svc.tree) and data["journal_seq"] == 30
    # a compaction stopped before emptying the journal: its records are in the snapshot, skipped
    (tmp_path / "t.snap.journal").write_bytes(journal_before)
    _define(svc, "c", "after")  # appended after them
    st = FileStore(store.path)
    tree, data = st.load()
    assert _state(tree) == _state(svc.tree) and st.replayed == 1


def test_a_torn_last_record_is_dropped_and_other_damage_refused(tmp_path):
    svc, store = _journal_svc(tmp_path / "t.snap")
    _define(svc, "c", "a1")
    _define(svc, "c", "a2")
    good = (tmp_path / "t.snap.journal").read_bytes()
    (tmp_path / "t.snap.journal").write_bytes(good[:-5])  # the last append cut short by a crash
    st = FileStore(store.path)
    tree, data = st.load()
    assert "a1" in tree and "a2" not in tree and st.torn_record_dropped and data["journal_seq"] == 1
    assert 0 < os.path.getsize(st.journal) < len(good) - 5  # cut back to the last whole record
    svc2 = FrameService(tree, "srv-j2", clock=svc.clock, store=st)
    svc2.journal_seq = data["journal_seq"]
    _define(svc2, "c", "a3")  # appends after the last whole record
    assert {"a1", "a3"} <= set(FileStore(store.path).load()[0].frames())
    raw = bytearray((tmp_path / "t.snap.journal").read_bytes())
    raw[12] ^= 0x10  # inside the first record's body
    (tmp_path / "t.snap.journal").write_bytes(bytes(raw))
    with pytest.raises(SnapshotError, match="record 1 .*checksum"):
        FileStore(store.path).load()


def test_a_journal_that_does_not_follow_the_snapshot_is_refused(tmp_path):
    svc, store = _journal_svc(tmp_path / "t.snap")
    _define(svc, "c", "a1")
    svc.persist()  # snapshot with journal_seq 1, .prev without it
    _define(svc, "c", "a2")  # journal: record 2
    os.replace(store.prev, store.path)  # an operator puts .prev back (journal_seq 0)
    with pytest.raises(SnapshotError, match="does not follow.*mv .*journal"):
        FileStore(store.path).load()


def test_an_acknowledgement_costs_in_proportion_to_the_change(tmp_path):
    """At 1,000 frames an acknowledged define appends one small record; the snapshot is not
    rewritten."""
    svc, store = _journal_svc(tmp_path / "t.snap")
    for k in range(1000):
        _define(svc, "c", f"f{k}")
    svc.persist()
    size = os.path.getsize(store.path)
    j0 = store.journal_bytes
    _define(svc, "c", "one_more")
    assert store.journal_bytes - j0 < 1000 < size // 100
    assert os.path.getsize(store.path) == size


@pytest.mark.slow  # three server lifetimes; one SIGKILL and restart is in the default tier
def test_journal_across_two_sigkills_keeps_every_acknowledged_define(server_factory, session_factory, tmp_path):
    from tests.test_service import query_after_server

    snap = tmp_path / "t.snap"
    srv = server_factory("--snapshot", str(snap))
    s = session_factory(srv.port)
    names = []
    for round_ in range(3):
        for k in range(3):
            name = f"r{round_}k{k}"
            ok, r = query(s, "rfm/define/c", {"v": 1, "op": "define", "client_id": "c", "frame": {
                "name": name, "parent": "earth", "motion": {"kind": "fixed", "position": [7000.0 + k, 0, 0]}}})
            assert ok, r
            names.append(name)
        srv.kill()
        srv = server_factory("--snapshot", str(snap), port=srv.port)
        ok, r = query_after_server(s, "rfm/list", {"v": 1, "names_only": True})
        assert set(names) <= set(r["names"]), (names, r["names"])
    assert srv.terminate() == 0


def _samples(svc, name, t0, n=1, cid="veh"):
    r = svc.update(f"rfm/update/{cid}/{name}", codec.encode({"v": 1, "name": name, "client_id": cid, "samples": {
        "t": np.arange(t0, t0 + n, dtype=float), "position": np.full((n, 3), t0)}}))
    assert r.ok, r.reply


def test_sample_updates_are_journaled_as_batches_not_whole_frames(tmp_path):
    svc, store = _journal_svc(tmp_path / "t.snap")
    svc.client_up("veh")
    r = svc.request("define", codec.encode({"v": 1, "op": "define", "client_id": "veh", "frame": {
        "name": "track", "parent": "earth", "motion": {"kind": "sampled", "t": [float(k) for k in range(1000)],
                                                       "position": [[float(k), 0, 0] for k in range(1000)]}}}), "veh")
    assert r.ok
    j0 = store.journal_bytes
    for k in range(10):
        _samples(svc, "track", 1000.0 + k)
    assert svc.persist_if_dirty()
    assert store.journal_bytes - j0 < 3000  # ten samples, not the thousand held
    tree, _ = FileStore(store.path).load()
    assert _state(tree) == _state(svc.tree)


def test_batches_with_stale_flags_removals_and_releases_replay_exactly(tmp_path, monkeypatch):
    svc, store = _journal_svc(tmp_path / "t.snap")
    svc.client_up("veh")
    assert svc.request("intermediate", codec.encode({
        "v": 1, "op": "create", "client_id": "veh", "parent": "earth", "vehicle": "veh", "t": 0.0,
        "position": [7000.0, 0, 0], "velocity": [0, 7.5, 0], "critical_position": [1024.0] * 3,
        "critical_velocity": [1.0] * 3}), "veh").ok
    for name, parent in (("track", "earth"), ("sub", "veh/if0"), ("other", "moon")):
        assert svc.request("define", codec.encode({"v": 1, "op": "define", "client_id": "veh", "frame": {
            "name": name, "parent": parent, "motion": {"kind": "sampled", "t": [0.0], "position": [[0.0, 0, 0]],
                                                       "max_samples": 50}}}), "veh").ok
    _samples(svc, "track", 1.0, 3)
    _samples(svc, "sub", 1.0, 2)
    _samples(svc, "other", 1.0, 2)
    svc.client_down("veh")  # every frame of veh: whole state, batches dropped
    _samples(svc, "track", 4.0, 2)
    svc.client_up("veh")
    _samples(svc, "track", 6.0, 60)  # past the cap of 50: the whole (slid) frame instead
    _samples(svc, "sub", 3.0, 2)
    _samples(svc, "other", 3.0, 1)
    assert svc.persist_if_dirty()
    _samples(svc, "sub", 5.0, 1)  # then the frame goes with its parent's release
    _samples(svc, "other", 4.0, 1)
    r = svc.request("intermediate", codec.encode({"v": 1, "op": "release", "client_id": "veh", "name": "veh/if0"}), "veh")
    assert r.ok and "sub" not in svc.tree
    _samples(svc, "other", 5.0, 1)
    assert svc.persist_if_dirty()
    tree, _ = FileStore(store.path).load()
    assert _state(tree) == _state(svc.tree)
    assert tree.frame("track").motion.window == (16.0, 65.0)


def test_read_only_folder_undoes_changes_and_sigterm_says_so(server_factory, session_factory, small_disk):
    snap = small_disk / "tree.snap"
    srv = server_factory("--snapshot", str(snap))
    s = session_factory(srv.port)
    ok, r = query(s, "rfm/define/rover", {"v": 1, "op": "define", "client_id": "rover", "frame": {
        "name": "track", "parent": "earth", "motion": {"kind": "sampled", "t": [0.0], "position": [[7000.0, 0, 0]]}}})
    assert ok, r
    r = subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], capture_output=True)
    assert r.returncode == 0, r.stderr
    ok, r = query(s, "rfm/define/rover", {"v": 1, "op": "define", "client_id": "rover", "frame": {
        "name": "late", "parent": "earth", "motion": {"kind": "fixed"}}})
    assert not ok and r["code"] == errors.InternalError.code and "undone" in r["message"], r
    ok, r = query(s, "rfm/list", {"v": 1, "names_only": True})
    assert "late" not in r["names"] and "track" in r["names"]
    acks = _acks(s, "rover")
    s.put("rfm/update/rover/track", codec.encode({"v": 1, "name": "track", "client_id": "rover",
                                             "samples": {"t": [1.0], "position": [[7001.0, 0, 0]]}}))
    acks.wait_for(lambda got: any(a.get("applied", 0) >= 1 for a in got), 10.0, "the update's acknowledgement")
    rc = srv.terminate()
    log = srv.log_text()
    assert rc == 1 and "Traceback" not in log, log
    [line] = [e for e in srv.log_events() if e["event"] == "shutdown_unsaved"]
    assert "track" in line["message"] and "Read-only file system" in line["message"]
    subprocess.run(["mount", "-o", "remount,rw", str(small_disk)], capture_output=True)
    tree, _ = FileStore(snap).load()
    assert "track" in tree and "late" not in tree


def test_a_reannouncement_refused_after_a_restart_is_kept_and_said(server_factory, client_factory):
    """No snapshot: another client defines an owner's frame name on the restarted server before
    the owner's re-announcement. The refusal is kept (``reannounce_refused``, counted), said in
    one error line, and the owner's frame below it is not re-announced under the other's frame."""
    import logging
    import threading

    srv = server_factory()
    owner = client_factory(srv, client_id="reann-owner")
    owner.define("berth", "earth", {"kind": "fixed", "position": [42164.0, 0, 0]})
    owner.define("crane", "berth", {"kind": "fixed", "position": [0.001, 0, 0]})
    squatted = threading.Event()
    reannounce = owner._reannounce

    def after_the_squat() -> None:  # the other client wins the race to the restarted server
        squatted.wait(20.0)
        reannounce()

    owner._reannounce = after_the_squat
    lines: list[tuple[int, str]] = []
    handler = logging.Handler(logging.WARNING)
    handler.emit = lambda record: lines.append((record.levelno, record.getMessage()))  # type: ignore[method-assign]
    log = logging.getLogger("rfm.client")
    log.addHandler(handler)
    try:
        srv.kill()
        srv2 = server_factory(port=srv.port)
        squatter = client_factory(srv2, client_id="reann-squatter")
        squatter.define("berth", "earth", {"kind": "fixed", "position": [-1.0, 0, 0]})
        squatted.set()
        assert owner.reannounced.wait(15.0)
    finally:
        log.removeHandler(handler)
    assert set(owner.reannounce_refused) == {"berth", "crane"} and owner.reannounce_refusals == 2
    assert isinstance(owner.reannounce_refused["crane"], errors.NotOwnerError)
    assert "berth" in str(owner.reannounce_refused["crane"])
    said = [text for level, text in lines if "re-announcement of 'berth'" in text]
    assert len(said) == 1 and all(level == logging.ERROR for level, text in lines if "re-announcement" in text), lines
    assert "refused" in said[0] and type(owner.reannounce_refused["berth"]).__name__ in said[0], said
    frames = {f["name"]: f for f in squatter.frames()["frames"]}
    assert frames["berth"]["owner"] == "reann-squatter" and "crane" not in frames
    assert srv2.terminate() == 0
