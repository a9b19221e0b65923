"""The zenoh adapter: the RFM daemon as a separate process, spoken to with real sessions on
127.0.0.1. The protocol's rules themselves are tested in-process in ``test_protocol.py``; these
tests cover what only the adapter does: keys, replies and error replies, event publication,
the late joiners' queryable, liveliness, the refusal channel, the snapshot file, signals,
startup failures and zenoh configurations.

Most tests share one module-scoped server and use frame names of their own.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from typing import Any, Iterator

import numpy as np
import pytest
import zenoh

from rfm_server.frames import errors
from rfm_server.protocol import codec
from rfm_server.protocol.handlers import UNENFORCED_ACTIONS
from rfm_server.service import load_frames_file
from clients.processes import ServerProcess, start_server
from tests.conftest import REPO, child_env, free_port

SOLAR = REPO / "deploy" / "frames" / "solar_system.toml"
MAX_BATCH = 1000


def query(session, key, msg, timeout=5.0):
    """(ok, decoded) of the single reply to a get."""
    payload = msg if isinstance(msg, (bytes, bytearray)) else codec.encode(msg)
    for r in session.get(key, payload=payload, timeout=timeout):
        if r.ok is not None:
            return True, codec.unpack(r.ok.payload.to_bytes())
        return False, codec.unpack(r.err.payload.to_bytes())
    raise AssertionError(f"no reply to {key}")


def query_after_server(session, key, msg, timeout=10.0):
    """Like :func:`query`, once the session sees a server's liveliness token (a session
    reconnecting to a restarted server, the old one gone: its queries reach it from then on)."""
    from _wait import Collector

    seen = Collector()
    sub = session.liveliness().declare_subscriber("rfm/server/*", lambda smp: seen.append(smp.kind),
                                                  history=True)
    try:
        seen.wait_for(lambda kinds: zenoh.SampleKind.PUT in kinds, timeout, "a server's token")
    finally:
        sub.undeclare()
    return query(session, key, msg)


class Events:
    """Frame events received on a subscription; ``wait(pred)`` returns the first that matches."""

    def __init__(self, session: Any, key: str) -> None:
        self.items: list[dict[str, Any]] = []
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: Any) -> None:
        with self._cond:
            self.items.append(codec.unpack(sample.payload.to_bytes()))
            self._cond.notify_all()

    def wait(self, pred: Any, timeout_s: float = 5.0) -> dict[str, Any]:
        with self._cond:
            ev = self._cond.wait_for(lambda: next((e for e in self.items if pred(e)), None), timeout_s)
            got = [(e.get("event"), e.get("name")) for e in self.items]
        assert ev is not None, f"no matching event in {timeout_s} s; got {got}"
        return ev

    def close(self) -> None:
        self._sub.undeclare()


@pytest.fixture(scope="module")
def adapter_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """One server with the example network for this module's tests (``--max-batch 1000``);
    each test uses frame names of its own and never stops it."""
    srv = start_server("--max-batch", str(MAX_BATCH), log_path=tmp_path_factory.mktemp("adapter") / "server.log")
    try:
        yield srv
    finally:
        srv.kill()


@pytest.fixture
def s(adapter_server: ServerProcess, session_factory: Any) -> Any:
    """A client session to the module's server."""
    return session_factory(adapter_server.port)


def test_status_counts_before_the_reply_leaves(s):
    ok, st0 = query(s, "rfm/status", {"v": 1})
    assert ok
    codec.schemas().check("status_reply", st0)
    assert st0["frame_count"] >= len(load_frames_file(SOLAR))
    assert query(s, "rfm/transform", {"v": 1, "target": "sun", "source": "earth", "t": 0.0})[0]
    assert not query(s, "rfm/transform", {"v": 1, "target": "sun", "source": "nowhere", "t": 0.0})[0]
    ok, st = query(s, "rfm/status", b"")  # a bare query is a status request too
    served = st0["requests_served"].get("transform", 0)
    assert st["requests_served"]["transform"] == served + 2
    assert st["errors"]["UnknownFrameError"] == st0["errors"].get("UnknownFrameError", 0) + 1
    assert st["latency_us"]["transform"]["p50"] > 0


def test_transform_arrays_over_the_wire(s):
    tree = load_frames_file(SOLAR)
    rng = np.random.default_rng(3)
    names = tree.frames()
    for _ in range(5):
        target, source = (str(x) for x in rng.choice(names, 2))
        t = float(rng.uniform(-3e8, 3e8))
        states = rng.normal(size=(5, 6))
        ok, r = query(s, "rfm/transform", {"v": 1, "target": target, "source": source, "t": t, "states": states})
        assert ok, r
        want = tree.transform_states(target, source, t, states)
        np.testing.assert_allclose(codec.array_from_wire(r["states"]), want, rtol=1e-12,
                                   atol=1e-9 * np.abs(want).max())
        assert r["path"] == tree.path(target, source)
    ok, r = query(s, "rfm/transform", {"v": 1, "target": "earth", "source": "moon", "t": 10.0,
                                       "states": np.ones((4, 3), dtype=np.float32), "keep_dtype": True,
                                       "want_matrix": True})
    assert ok
    out = codec.array_from_wire(r["states"])
    assert out.dtype == np.float32 and out.shape == (4, 3)
    assert codec.array_from_wire(r["matrix"]).shape == (3, 3)


@pytest.mark.parametrize("key, msg, exc, field", [
    ("rfm/transform", b"\x93\x01", errors.InvalidMessageError, "<payload>"),
    ("rfm/transform", {"v": 1, "target": "sun", "source": "moon", "t": 0.0, "states": np.zeros((MAX_BATCH + 1, 3))},
     errors.LimitExceededError, "states"),
    ("rfm/intermediate/v1", {"v": 1, "op": "fly", "client_id": "v1"}, errors.InvalidMessageError, "op"),
    ("rfm/kinematics", {"v": 1, "nav": "ghost", "inertial": "sun", "t": 0.0}, errors.UnknownFrameError, None),
])
def test_refusals_are_error_replies(s, key, msg, exc, field):
    ok, r = query(s, key, msg)
    assert not ok
    codec.schemas().check("error_reply", r)
    assert r["code"] == exc.code and r["name"] == exc.__name__ and r["message"]
    if field is not None:
        assert r["field"] == field


def test_definitions_are_published_in_seq_order(s):
    events = Events(s, "rfm/frames/probe_pub")
    try:
        fd = {"name": "probe_pub", "parent": "earth", "motion": {"kind": "fixed", "position": [7000.0, 0.0, 0.0]}}
        ok, r = query(s, "rfm/define/alice", {"v": 1, "op": "define", "client_id": "alice", "frame": fd})
        assert ok and r["frame"]["owner"] == "alice"
        codec.schemas().check("define_reply", r)
        ok, r = query(s, "rfm/define/bob", {"v": 1, "op": "define", "client_id": "bob", "frame": fd})
        assert not ok and r["code"] == errors.DuplicateFrameError.code
        ok, _ = query(s, "rfm/define/alice", {"v": 1, "op": "redefine", "client_id": "alice", "name": "probe_pub",
                                              "parent": "moon"})
        assert ok
        ok, _ = query(s, "rfm/define/alice", {"v": 1, "op": "remove", "client_id": "alice", "name": "probe_pub"})
        assert ok
        events.wait(lambda e: e["event"] == "removed")
        for e in events.items:
            codec.schemas().check("frame_definition", e)
        assert [e["event"] for e in events.items] == ["defined", "redefined", "removed"]
        seqs = [e["seq"] for e in events.items]
        assert seqs == sorted(seqs) and len(set(seqs)) == 3
    finally:
        events.close()


def test_late_joiners_query_the_frames(s):
    ok, r = query(s, "rfm/list", {"v": 1, "names_only": True})
    replies = list(s.get("rfm/frames/**", timeout=5))
    names = {codec.unpack(x.ok.payload.to_bytes())["name"] for x in replies if x.ok is not None}
    assert names == set(r["names"])
    one = list(s.get("rfm/frames/moon", timeout=5))
    assert len(one) == 1
    msg = codec.unpack(one[0].ok.payload.to_bytes())
    assert str(one[0].ok.key_expr) == "rfm/frames/moon" and msg["frame"]["parent"] == "earth"
    codec.schemas().check("frame_definition", msg)
    err = list(s.get("rfm/frames/atlantis", timeout=5))
    assert err[0].err is not None
    assert codec.unpack(err[0].err.payload.to_bytes())["code"] == errors.UnknownFrameError.code


def test_liveliness_marks_stale_then_fresh(s):
    events = Events(s, "rfm/frames/buoy_live")
    try:
        tok = s.liveliness().declare_token("rfm/alive/owner_live")
        ok, _ = query(s, "rfm/define/owner_live", {"v": 1, "op": "define", "client_id": "owner_live", "frame": {
            "name": "buoy_live", "parent": "earth", "motion": {"kind": "fixed", "position": [1.0, 2.0, 3.0]}}})
        assert ok
        tok.undeclare()
        events.wait(lambda e: e["event"] == "stale")
        ok, r = query(s, "rfm/transform", {"v": 1, "target": "sun", "source": "buoy_live", "t": 0.0})
        assert ok and r["stale"] == ["buoy_live"]  # default policy: answered, flagged
        tok = s.liveliness().declare_token("rfm/alive/owner_live")
        events.wait(lambda e: e["event"] == "fresh")
        tok.undeclare()
    finally:
        events.close()


def test_updates_are_published_and_refusals_reach_their_sender(s):
    ok, _ = query(s, "rfm/define/upd", {"v": 1, "op": "define", "client_id": "upd", "frame": {
        "name": "track_upd", "parent": "moon", "motion": {"kind": "sampled", "t": [0.0], "position": [[0.0, 0, 0]]}}})
    assert ok
    events = Events(s, "rfm/frames/track_upd")
    refusals = Events(s, "rfm/refused/intruder")
    try:
        s.put("rfm/update/upd/track_upd", codec.encode({"v": 1, "name": "track_upd", "client_id": "upd",
                                                        "samples": {"t": [1.0], "position": [[1.0, 0, 0]]}}))
        ev = events.wait(lambda e: e["event"] == "updated")
        assert list(ev["samples"]["t"]) == [1.0]
        s.put("rfm/update/intruder/track_upd", codec.encode({"v": 1, "name": "track_upd", "client_id": "intruder",
                                                             "samples": {"t": [2.0], "position": [[2.0, 0, 0]]}}))
        err = refusals.wait(lambda e: True)
        codec.schemas().check("error_reply", err)
        assert err["code"] == errors.NotOwnerError.code and "intruder" in err["message"]
    finally:
        events.close()
        refusals.close()


def test_snapshot_signals_and_refusal_log(server_factory, session_factory, tmp_path):
    """The snapshot is on disk at ack time and reloaded; SIGINT exits 0 after logging every
    refusal as a JSON line."""
    snap = tmp_path / "tree.snap"
    srv = server_factory("--snapshot", str(snap))
    s = session_factory(srv.port)
    ok, _ = query(s, "rfm/define/c", {"v": 1, "op": "define", "client_id": "c", "frame": {
        "name": "pad", "parent": "earth_fixed", "motion": {"kind": "fixed", "position": [6378.0, 0.0, 0.0]}}})
    assert ok
    from rfm_server.store import FileStore

    tree, _ = FileStore(snap).load()  # on disk (snapshot and journal) at ack time
    assert "pad" in tree
    assert not [p for p in os.listdir(tmp_path) if ".tmp-" in p]
    ok, r = query(s, "rfm/define/c", {"v": 1, "op": "define", "client_id": "c", "frame": {
        "name": "bad*name", "parent": "earth", "motion": {"kind": "fixed"}}})
    assert not ok and r["field"] == "frame.name"
    ok, st = query(s, "rfm/status", {"v": 1})
    assert st["snapshot"] == str(snap)
    assert srv.terminate(signal.SIGINT) == 0
    log = srv.log_events()
    refused = [e for e in log if e["event"] == "refused"]
    assert refused and refused[0]["code"] == errors.InvalidMessageError.code
    assert refused[0]["field"] == "frame.name" and refused[0]["request"] == "define"
    assert any(e["event"] == "closed" for e in log)
    srv2 = server_factory("--snapshot", str(snap), "--network", "none", port=srv.port)
    ok, r = query_after_server(s, "rfm/path", {"v": 1, "target": "sun", "source": "pad"})
    assert ok and r["path"] == ["pad", "earth_fixed", "earth", "sun"]
    assert srv2.terminate() == 0


def test_file_store_writes_atomically(tmp_path):
    from rfm_server.store import FileStore

    path = tmp_path / "tree.snap"
    store = FileStore(path)
    assert store.where == str(path) and not store.exists()
    snap = {"v": 1, "kind": "rfm-snapshot", "server_id": "x", "saved_at": 0.0,
            "root": {"name": "ssb", "length_unit": "AU", "time_unit": "s", "global_frame": "ssb"},
            "frames": [{"name": "sun", "parent": "ssb", "motion": {"kind": "fixed"}, "length_unit": "AU",
                        "time_unit": "s", "owner": "c", "metadata": {}, "stale": True}]}
    store.save(snap)
    tree, data = store.load()
    assert data == snap and tree.frame("sun").stale and tree.frame("sun").owner == "c"
    store.save({**snap, "saved_at": 1.0})  # the previous one is kept beside it
    assert store.load()[1]["saved_at"] == 1.0 and FileStore(store.prev).load()[1]["saved_at"] == 0.0
    busy = tmp_path / "busy.snap"  # the rename fails (a non-empty folder is in the way)
    busy.mkdir()
    (busy / "keep").write_text("x")
    with pytest.raises(OSError):
        FileStore(busy).save(snap)
    assert (busy / "keep").read_text() == "x"
    with pytest.raises(OSError):
        FileStore(tmp_path / "missing" / "tree.snap").save(snap)
    assert sorted(os.listdir(tmp_path)) == ["busy.snap", "tree.snap", "tree.snap.prev"]  # no temporary file left


@pytest.mark.parametrize("name", ["peer", "router", "client", "router-secure", "client-secure", "server-usrpwd-acl",
                                  "server-mtls-acl"])
def test_deploy_configs_load(name):
    import zenoh

    zenoh.Config.from_file(str(REPO / "deploy" / "zenoh" / f"{name}.json5"))  # a mistyped key raises


def test_zenoh_config_file_custom_prefix_and_empty_tree(server_factory, session_factory):
    srv = server_factory("--zenoh-config", str(REPO / "deploy" / "zenoh" / "peer.json5"),  # --listen overrides
                         "--network", "none", "--root", "world", "--length-unit", "m", prefix="lab/rfm")
    s = session_factory(srv.port)
    ok, r = query(s, "lab/rfm/list", {"v": 1, "names_only": True})
    assert ok and r["names"] == ["world"] and r["length_unit"] == "m"
    assert list(s.get("rfm/status", timeout=1)) == []
    assert srv.terminate(signal.SIGINT) == 0


@pytest.mark.parametrize("what", ["frames", "snapshot", "access-not-toml", "access-role", "access-identity",
                                  "access-missing", "access-binary", "access-no-server"])
def test_bad_startup_files_exit_2_with_a_log_line(tmp_path, what):
    bad = tmp_path / "bad"
    if what == "frames":
        bad.write_text('[[frames]]\nname = "x*"\nparent = "ssb"\nmotion = { kind = "fixed" }\n')
        args = ["--network", str(bad)]
    elif what == "snapshot":
        bad.write_bytes(b"\xc1 not a snapshot")
        args = ["--snapshot", str(bad)]
    else:
        bad.write_text({"access-not-toml": "[roles\n", "access-role": '[roles]\nrfm-server = "server"\nx = "king"\n',
                        "access-identity": '[roles]\nrfm-server = "server"\n"a b" = "reader"\n',
                        "access-no-server": '[roles]\nveh = "writer"\n',
                        "access-missing": "", "access-binary": ""}[what])
        if what == "access-binary":
            bad.write_bytes(b"\xff\xfe[roles]")
        if what == "access-missing":
            bad.unlink()
        args = ["--access", str(bad), "--snapshot", str(tmp_path / "snapshot.json")]
    out = subprocess.run([sys.executable, "-m", "rfm_server", "--listen", f"tcp/127.0.0.1:{free_port()}", *args],
                         capture_output=True, timeout=60, env=child_env(), cwd=str(REPO))
    assert out.returncode == 2
    lines = out.stderr.decode().splitlines()
    assert "Traceback" not in out.stderr.decode()
    events = [json.loads(x) for x in lines if x.startswith("{")]
    assert events[-1]["event"] == "startup_failed" and events[-1]["error"]
    if what.startswith("access"):
        assert str(bad) in events[-1]["error"] and not any(e["event"] == "ready" for e in events)
    if what == "snapshot":
        assert bad.read_bytes() == b"\xc1 not a snapshot"  # never overwritten


def test_usrpwd_and_access_control(server_factory, tmp_path):
    """deploy/zenoh/server-usrpwd-acl.json5 with the server's --access on the same roles file: a
    wrong password is refused; a writer defines on its own key, and a message naming another
    writer's id on its own key is refused by the server (code 18, told to the sender); a
    reader's define is dropped by zenoh's access control (docs/security.md has the full matrix)."""
    import zenoh

    roles = REPO / "deploy" / "access" / "roles.example.toml"
    creds = tmp_path / "credentials.txt"
    creds.write_text("vehicle-leo:pw-v\ndisplay:pw-d\nrfm-server:pw-s\n")
    text = (REPO / "deploy" / "zenoh" / "server-usrpwd-acl.json5").read_text()
    conf_path = tmp_path / "server.json5"
    conf_path.write_text(text.replace("/etc/rfm/credentials.txt", str(creds)))
    srv = server_factory("--zenoh-config", str(conf_path), "--access", str(roles), "--snapshot", str(tmp_path / "snapshot.json"))

    def session(user, password):
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("connect/endpoints", json.dumps([srv.endpoint]))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
        return zenoh.open(c)

    def define(cid, name):
        return {"v": 1, "op": "define", "client_id": cid, "frame": {"name": name, "parent": "earth",
                                                                   "motion": {"kind": "fixed"}}}

    with pytest.raises(zenoh.ZError):
        session("vehicle-leo", "wrong")
    with session("display", "pw-d") as reader:
        ok, r = query(reader, "rfm/access", {"v": 1, "identity": "display"})
        assert ok and r["enforced"] is True and r["role"] == "reader" and r["actions"] == ["read"]
        assert list(reader.get("rfm/define/display", payload=codec.encode(define("display", "f_r")),
                               timeout=1.0)) == []
    with session("vehicle-leo", "pw-v") as writer:
        ok, r = query(writer, "rfm/define/vehicle-leo", define("vehicle-leo", "f_leo"))
        assert ok and r["frame"]["owner"] == "vehicle-leo"
        ok, r = query(writer, "rfm/define/vehicle-leo", define("vehicle-geo", "f_geo"))
        assert not ok and r["code"] == errors.AccessDeniedError.code and r["field"] == "client_id"
        ok, r = query(writer, "rfm/list", {"v": 1, "names_only": True})
        assert "f_leo" in r["names"] and "f_geo" not in r["names"] and "f_r" not in r["names"]
    assert srv.terminate() == 0


# ------------------------------------------------------------------------------ who may write, over the wire
S_A = "a" * 32  # two client sessions
S_B = "b" * 32


def _denied(r: dict, field: str, *words: str) -> None:
    codec.schemas().check("error_reply", r)
    assert r["code"] == errors.AccessDeniedError.code == 18 and r["name"] == "AccessDeniedError", r
    assert r["field"] == field, r
    for w in words:
        assert w in r["message"], (w, r["message"])


def _frame(s, name):
    """The server's definition of ``name`` (None if it has none)."""
    replies = [x for x in s.get(f"rfm/frames/{name}", timeout=5)]
    return codec.unpack(replies[0].ok.payload.to_bytes())["frame"] if replies and replies[0].ok is not None else None


def test_scoped_keys_are_served_and_refusals_reach_the_sender(s):
    fd = {"name": "own_scoped", "parent": "earth", "motion": {"kind": "fixed", "position": [1.0, 0.0, 0.0]}}
    d = {"v": 1, "op": "define", "client_id": "carol", "frame": fd}
    ok, r = query(s, "rfm/define", d)
    assert not ok
    _denied(r, "key", "rfm/define takes no requests", "rfm/define/carol")
    ok, r = query(s, "rfm/define/dave", d)
    assert not ok
    _denied(r, "client_id", "rfm/define/dave", "'carol'")
    create = {"v": 1, "op": "create", "client_id": "carol", "parent": "earth", "vehicle": "own_scoped", "t": 0.0,
              "position": [7000.0, 0.0, 0.0], "velocity": [0.0, 7.5, 0.0], "critical_position": [1024.0] * 3,
              "critical_velocity": [1.0] * 3}
    ok, r = query(s, "rfm/intermediate", create)
    assert not ok
    _denied(r, "key", "rfm/intermediate/carol")
    ok, r = query(s, "rfm/intermediate/dave", create)
    assert not ok
    _denied(r, "client_id")
    assert _frame(s, "own_scoped") is None
    ok, r = query(s, "rfm/define/carol", d)
    assert ok and r["frame"]["owner"] == "carol"
    defined = _frame(s, "own_scoped")
    mine, theirs = Events(s, "rfm/refused/own_scoped"), Events(s, "rfm/refused/dave")
    try:
        moved = {"v": 1, "name": "own_scoped", "client_id": "carol", "motion": {"kind": "fixed", "position": [9.0, 0, 0]}}
        # a key without a frame chunk: told to the key's chunk, never to the client the payload names
        s.put("rfm/update/own_scoped", codec.encode(moved))
        _denied(mine.wait(lambda e: True), "key", "rfm/update/own_scoped takes no updates", "rfm/update/carol/<frame name>")
        s.put("rfm/update/dave/own_scoped", codec.encode(moved))  # carol's id on dave's key: told to dave
        _denied(theirs.wait(lambda e: True), "client_id", "rfm/update/dave/own_scoped", "'carol'")
        assert _frame(s, "own_scoped") == defined
    finally:
        mine.close()
        theirs.close()
    ok, r = query(s, "rfm/define/carol", {"v": 1, "op": "remove", "client_id": "carol", "name": "own_scoped"})
    assert ok


def test_remove_stale_goes_on_the_admin_key(s):
    events = Events(s, "rfm/frames/stale_adm")
    try:
        tok = s.liveliness().declare_token("rfm/alive/erin")
        ok, _ = query(s, "rfm/define/erin", {"v": 1, "op": "define", "client_id": "erin", "frame": {
            "name": "stale_adm", "parent": "earth", "motion": {"kind": "fixed"}}})
        assert ok
        tok.undeclare()
        events.wait(lambda e: e["event"] == "stale")
        req = {"v": 1, "op": "remove_stale", "client_id": "ops", "name": "stale_adm"}
        ok, r = query(s, "rfm/define/ops", req)
        assert not ok
        _denied(r, "key", "rfm/admin/ops")
        ok, r = query(s, "rfm/define", req)
        assert not ok
        _denied(r, "key", "rfm/admin/ops")
        assert _frame(s, "stale_adm") is not None
        ok, r = query(s, "rfm/admin/ops", req)
        assert ok and r["op"] == "remove_stale"
        events.wait(lambda e: e["event"] == "removed")
    finally:
        events.close()


def test_access_and_sync_over_the_wire(s):
    import hashlib

    from _wait import Collector

    ok, r = query(s, "rfm/access", {"v": 1, "identity": "anyone"})
    assert ok and r == {"v": 1, "enforced": False, "identity": "anyone", "role": None,
                        "actions": list(UNENFORCED_ACTIONS)}
    assert {"read", "write", "admin"} <= set(r["actions"]) and "serve" not in r["actions"]
    codec.schemas().check("access_reply", r)
    raw = Collector()
    sub = s.declare_subscriber("rfm/frames/sync_probe", lambda smp: raw.append(smp.payload.to_bytes()))
    try:
        ok, _ = query(s, "rfm/define/sync_c", {"v": 1, "op": "define", "client_id": "sync_c", "frame": {
            "name": "sync_probe", "parent": "earth", "motion": {"kind": "fixed"}}})
        assert ok
        raw.wait_for(lambda items: items, 5, "the defined event")
    finally:
        sub.undeclare()
    got = raw.snapshot()[0]
    seq = codec.unpack(got)["seq"]
    ok, r = query(s, "rfm/sync", {"v": 1, "seq": seq})
    assert ok and r["seq"] >= seq and r["fingerprint"] == hashlib.blake2b(got, digest_size=8).hexdigest()
    codec.schemas().check("sync_reply", r)
    ok, r = query(s, "rfm/sync", {"v": 1, "seq": r["seq"] + 1000})
    assert ok and r["fingerprint"] is None
    ok, r = query(s, "rfm/sync", {"v": 1, "seq": -1})
    assert not ok and r["field"] == "seq"


def test_a_live_client_id_is_held_by_its_session(s):
    """The first write carrying a session while the client's token is up binds the id; another
    session is refused (queries: the error reply; updates: on P/refused/<id>) until the token goes."""
    events = Events(s, "rfm/frames/held_f")
    refusals = Events(s, "rfm/refused/held")
    try:
        ok, _ = query(s, "rfm/define/held", {"v": 1, "op": "define", "client_id": "held", "frame": {
            "name": "held_f", "parent": "earth", "motion": {"kind": "fixed"}}})
        assert ok
        tok = s.liveliness().declare_token("rfm/alive/held")  # up, down (stale), up again (fresh): the server saw it
        tok.undeclare()
        events.wait(lambda e: e["event"] == "stale")
        tok = s.liveliness().declare_token("rfm/alive/held")
        fresh = events.wait(lambda e: e["event"] == "fresh")
        redefine = {"v": 1, "op": "redefine", "client_id": "held", "name": "held_f",
                    "motion": {"kind": "fixed", "position": [1.0, 0, 0]}}
        ok, _ = query(s, "rfm/define/held", {**redefine, "session": S_A})
        assert ok
        held = _frame(s, "held_f")
        for other in ({**redefine, "session": S_B}, redefine):
            ok, r = query(s, "rfm/define/held", {**other, "motion": {"kind": "fixed", "position": [2.0, 0, 0]}})
            assert not ok
            _denied(r, "session", "held by another live session")
        s.put("rfm/update/held/held_f", codec.encode({"v": 1, "name": "held_f", "client_id": "held", "session": S_B,
                                                      "motion": {"kind": "fixed", "position": [3.0, 0, 0]}}))
        _denied(refusals.wait(lambda e: True), "session")
        assert _frame(s, "held_f") == held
        tok.undeclare()  # the holder is gone: the binding ends with its token
        events.wait(lambda e: e["event"] == "stale" and e["seq"] > fresh["seq"])
        ok, _ = query(s, "rfm/define/held", {**redefine, "session": S_B})
        assert ok
    finally:
        events.close()
        refusals.close()


def test_a_policy_refuses_what_a_role_may_not_do(server_factory, session_factory, tmp_path):
    roles = tmp_path / "roles.toml"
    roles.write_text('[roles]\nrfm-server = "server"\nveh = "writer"\ndisplay = "reader"\nops = "operator"\n')
    srv = server_factory("--access", str(roles), "--snapshot", str(tmp_path / "snapshot.json"))
    s = session_factory(srv.port)
    ok, r = query(s, "rfm/access", {"v": 1, "identity": "display"})
    assert ok and r == {"v": 1, "enforced": True, "identity": "display", "role": "reader", "actions": ["read"]}
    fd = {"name": "pol_f", "parent": "earth", "motion": {"kind": "fixed"}}
    for cid, why in (("display", "role 'reader'"), ("nobody", "no role")):
        ok, r = query(s, f"rfm/define/{cid}", {"v": 1, "op": "define", "client_id": cid, "frame": fd})
        assert not ok
        _denied(r, "client_id", why, str(roles))
    events = Events(s, "rfm/frames/pol_f")
    refusals = Events(s, "rfm/refused/display")
    try:
        tok = s.liveliness().declare_token("rfm/alive/veh")
        ok, _ = query(s, "rfm/define/veh", {"v": 1, "op": "define", "client_id": "veh", "frame": fd})
        assert ok
        s.put("rfm/update/display/pol_f", codec.encode({"v": 1, "name": "pol_f", "client_id": "display",
                                                        "motion": {"kind": "fixed", "position": [1.0, 0, 0]}}))
        _denied(refusals.wait(lambda e: True), "client_id", "role 'reader'")
        tok.undeclare()
        events.wait(lambda e: e["event"] == "stale")
        req = {"v": 1, "op": "remove_stale", "name": "pol_f"}
        ok, r = query(s, "rfm/admin/veh", {**req, "client_id": "veh"})
        assert not ok
        _denied(r, "client_id", "role 'writer'", "'admin'")
        ok, r = query(s, "rfm/admin/ops", {**req, "client_id": "ops"})
        assert ok
        events.wait(lambda e: e["event"] == "removed")
    finally:
        events.close()
        refusals.close()
    assert srv.terminate() == 0
    refused = [e for e in srv.log_events() if e["event"] == "refused"]
    assert {e.get("key") for e in refused} >= {"rfm/define/display", "rfm/update/display/pol_f", "rfm/admin/veh"}
