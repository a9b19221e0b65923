"""The RFM daemon as a separate process, spoken to with real zenoh sessions on 127.0.0.1."""

from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pytest

from rfm_server.protocol import codec
from rfm_server.frames import errors
from rfm_server.service import load_frames_file
from tests.conftest import REPO

SOLAR = REPO / "deploy" / "frames" / "solar_system.toml"


def query(session, key, msg, timeout=5.0):
    """(ok, decoded) of the single reply to a get."""
    payload = msg if isinstance(msg, (bytes, bytearray)) else codec.encode(msg)
    for r in session.get(key, payload=payload, timeout=timeout):
        if r.ok is not None:
            return True, codec.unpack(r.ok.payload.to_bytes())
        return False, codec.unpack(r.err.payload.to_bytes())
    raise AssertionError(f"no reply to {key}")


def query_retry(session, key, msg, timeout=10.0):
    """Like :func:`query`, retrying while no server answers (a session reconnecting)."""
    from _wait import poll_until

    def attempt():
        try:
            return (query(session, key, msg, timeout=1.0),)
        except AssertionError:  # no reply yet
            return None

    return poll_until(attempt, timeout, f"a reply on {key}", 0.05)[0]


def test_status_reports_counts(server, session_factory):
    s = session_factory(server.port)
    ok, st = query(s, "rfm/status", {"v": 1})
    assert ok
    codec.schemas().check("status_reply", st)
    assert st["frame_count"] == len(load_frames_file(SOLAR))
    ok, _ = query(s, "rfm/transform", {"v": 1, "target": "sun", "source": "earth", "t": 0.0})
    ok, _ = query(s, "rfm/transform", {"v": 1, "target": "sun", "source": "nowhere", "t": 0.0})
    assert not ok
    ok, st = query(s, "rfm/status", b"")  # a bare query is a status request too
    assert st["requests_served"]["transform"] == 2
    assert st["errors"]["UnknownFrameError"] == 1
    assert st["latency_us"]["transform"]["p50"] > 0


def test_transform_matches_local_tree(server, session_factory):
    tree = load_frames_file(SOLAR)
    s = session_factory(server.port)
    rng = np.random.default_rng(3)
    names = tree.frames()
    for _ in range(20):
        target, source = rng.choice(names, 2)
        t = float(rng.uniform(-3e8, 3e8))
        states = rng.normal(size=(5, 6))
        ok, r = query(s, "rfm/transform", {"v": 1, "target": str(target), "source": str(source), "t": t,
                                             "states": states})
        assert ok, r
        got = codec.array_from_wire(r["states"])
        want = tree.transform_states(str(target), str(source), t, states)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9 * np.abs(want).max())
        assert r["path"] == tree.path(str(target), str(source))


def test_transform_positions_matrix_and_float32(server, session_factory):
    s = session_factory(server.port)
    ok, r = query(s, "rfm/transform", {"v": 1, "target": "sun", "source": "moon", "t": 10.0})
    assert ok and codec.array_from_wire(r["matrix"]).shape == (6, 6)
    pos = np.ones((4, 3), dtype=np.float32)
    ok, r = query(s, "rfm/transform", {"v": 1, "target": "earth", "source": "moon", "t": 10.0, "states": pos,
                                         "keep_dtype": True, "want_matrix": True})
    assert ok
    out = codec.array_from_wire(r["states"])
    assert out.dtype == np.float32 and out.shape == (4, 3)
    assert codec.array_from_wire(r["matrix"]).shape == (3, 3)
    ok, r = query(s, "rfm/transform", {"v": 1, "target": "earth", "source": "moon", "t": 10.0,
                                         "states": np.ones((2, 5))})
    assert not ok and r["code"] == errors.InvalidMessageError.code and r["field"] == "states"


def test_define_redefine_remove_and_ownership(server, session_factory):
    s = session_factory(server.port)
    events = []
    got = threading.Event()

    def on(sample):
        events.append(codec.decode(sample.payload.to_bytes(), "frame_definition"))
        got.set()

    sub = s.declare_subscriber("rfm/frames/**", on)
    fd = {"name": "probe", "parent": "earth", "motion": {"kind": "fixed", "position": [7000.0, 0.0, 0.0]}}
    ok, r = query(s, "rfm/define", {"v": 1, "op": "define", "client_id": "alice", "frame": fd})
    assert ok and r["frame"]["owner"] == "alice" and r["frame"]["length_unit"] == "km"
    codec.schemas().check("define_reply", r)
    # idempotent re-definition by the owner; a duplicate by another client
    assert query(s, "rfm/define", {"v": 1, "op": "define", "client_id": "alice", "frame": fd})[0]
    ok, r = query(s, "rfm/define", {"v": 1, "op": "define", "client_id": "bob", "frame": fd})
    assert not ok and r["code"] == errors.DuplicateFrameError.code
    ok, r = query(s, "rfm/define", {"v": 1, "op": "remove", "client_id": "bob", "name": "probe"})
    assert not ok and r["code"] == errors.NotOwnerError.code and "alice" in r["message"]
    ok, r = query(s, "rfm/define", {"v": 1, "op": "remove", "client_id": "alice", "name": "earth"})
    assert not ok and r["code"] == errors.NotOwnerError.code
    ok, r = query(s, "rfm/define", {"v": 1, "op": "redefine", "client_id": "alice", "name": "probe",
                                     "motion": {"kind": "fixed", "position": [8000.0, 0.0, 0.0]}})
    assert ok
    ok, r = query(s, "rfm/transform", {"v": 1, "target": "earth", "source": "probe", "t": 0.0, "states": np.zeros(3)})
    assert codec.array_from_wire(r["states"]).tolist() == [8000.0, 0.0, 0.0]
    ok, r = query(s, "rfm/define", {"v": 1, "op": "redefine", "client_id": "alice", "name": "probe", "parent": "moon"})
    assert ok and r["frame"]["parent"] == "moon"
    ok, r = query(s, "rfm/define", {"v": 1, "op": "remove", "client_id": "alice", "name": "probe"})
    assert ok
    ok, r = query(s, "rfm/path", {"v": 1, "target": "sun", "source": "probe"})
    assert not ok and r["code"] == errors.UnknownFrameError.code
    assert got.wait(5)
    sub.undeclare()
    kinds = [e["event"] for e in events]
    assert kinds[0] == "defined" and "redefined" in kinds and kinds[-1] == "removed"
    seqs = [e["seq"] for e in events]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_cycle_and_unknown_parent_refused(server, session_factory):
    s = session_factory(server.port)
    for name, parent in (("a", "b"), ("b", "a")):
        query(s, "rfm/define", {"v": 1, "op": "define", "client_id": "c", "frame": {
            "name": name, "parent": parent if name == "b" else "earth", "motion": {"kind": "fixed"}}})
    ok, r = query(s, "rfm/define", {"v": 1, "op": "redefine", "client_id": "c", "name": "a", "parent": "b",
                                     "motion": {"kind": "fixed"}})
    assert not ok and r["code"] == errors.CycleError.code
    ok, r = query(s, "rfm/define", {"v": 1, "op": "define", "client_id": "c", "frame": {
        "name": "x", "parent": "atlantis", "motion": {"kind": "fixed"}}})
    assert not ok and r["code"] == errors.UnknownFrameError.code


def test_path_list_frames_and_late_joiner(server, session_factory):
    s = session_factory(server.port)
    ok, r = query(s, "rfm/path", {"v": 1, "target": "moon", "source": "mars"})
    assert ok and r["path"] == ["mars", "sun", "earth", "moon"]
    ok, r = query(s, "rfm/list", {"v": 1, "root": "earth", "names_only": True})
    assert ok and r["names"] == ["earth", "earth_fixed", "moon"] and "frames" not in r
    ok, r = query(s, "rfm/list", {"v": 1})
    codec.schemas().check("list_reply", r)
    assert r["frames"][0]["parent"] is None
    replies = list(s.get("rfm/frames/**", timeout=5))
    names = {codec.unpack(x.ok.payload.to_bytes())["name"] for x in replies if x.ok is not None}
    assert names == set(r["names"])
    one = [x for x in s.get("rfm/frames/moon", timeout=5)]
    assert len(one) == 1 and codec.unpack(one[0].ok.payload.to_bytes())["frame"]["parent"] == "earth"
    err = [x for x in s.get("rfm/frames/atlantis", timeout=5)]
    assert err[0].err is not None
    assert codec.unpack(err[0].err.payload.to_bytes())["code"] == errors.UnknownFrameError.code


def test_intermediate_requests_are_validated(server, session_factory):
    """The intermediate-frame handler (issue 5) sits behind the same validation and error path."""
    s = session_factory(server.port)
    ok, r = query(s, "rfm/intermediate", {"v": 1, "op": "fly"})
    assert not ok and r["code"] == errors.InvalidMessageError.code
    ok, r = query(s, "rfm/intermediate", {"v": 1, "op": "create", "client_id": "v1", "parent": "sun",
                                           "position": [1.0, 0.0, float("nan")], "t": 0.0})
    assert not ok and r["code"] == errors.InvalidMessageError.code
    ok, r = query(s, "rfm/intermediate", {"v": 1, "op": "release", "client_id": "v1", "name": "ghost"})
    assert not ok and r["code"] != errors.InternalError.code and r["message"]


def test_stale_policy_refuse(server_factory, session_factory):
    srv = server_factory("--stale-policy", "refuse")
    s = session_factory(srv.port)
    tok = s.liveliness().declare_token("rfm/alive/owner1")
    query(s, "rfm/status", {"v": 1})
    ok, _ = query(s, "rfm/define", {"v": 1, "op": "define", "client_id": "owner1", "frame": {
        "name": "buoy", "parent": "earth", "motion": {"kind": "fixed", "position": [1.0, 2.0, 3.0]}}})
    assert ok
    assert query(s, "rfm/transform", {"v": 1, "target": "sun", "source": "buoy", "t": 0.0})[0]
    stale = threading.Event()
    sub = s.declare_subscriber("rfm/frames/buoy",
                               lambda smp: stale.set() if codec.unpack(smp.payload.to_bytes())["event"] == "stale" else None)
    tok.undeclare()
    assert stale.wait(2.0)
    ok, r = query(s, "rfm/transform", {"v": 1, "target": "sun", "source": "buoy", "t": 0.0})
    assert not ok and r["code"] == errors.StaleFrameError.code and "owner1" in r["message"]
    sub.undeclare()


def test_snapshot_written_before_ack_and_reloaded(server_factory, session_factory, tmp_path):
    snap = tmp_path / "tree.snap"
    srv = server_factory("--snapshot", str(snap))
    s = session_factory(srv.port)
    ok, _ = query(s, "rfm/define", {"v": 1, "op": "define", "client_id": "c", "frame": {
        "name": "pad", "parent": "earth_fixed", "motion": {"kind": "fixed", "position": [6378.0, 0.0, 0.0]}}})
    assert ok
    data = codec.unpack(snap.read_bytes())  # on disk at ack time
    assert "pad" in [d["name"] for d in data["frames"]]
    assert not [p for p in os.listdir(tmp_path) if ".tmp-" in p]
    assert srv.terminate(signal.SIGINT) == 0
    srv2 = server_factory("--snapshot", str(snap), "--frames", "none", port=srv.port)
    ok, r = query_retry(s, "rfm/path", {"v": 1, "target": "sun", "source": "pad"})
    assert ok and r["path"] == ["pad", "earth_fixed", "earth", "sun"]
    assert srv2.terminate() == 0


def test_sigterm_exits_zero_and_logs_refusals(server, session_factory):
    s = session_factory(server.port)
    ok, r = query(s, "rfm/define", {"v": 1, "op": "define", "client_id": "c", "frame": {
        "name": "bad*name", "parent": "earth", "motion": {"kind": "fixed"}}})
    assert not ok and r["field"] == "frame.name"
    assert server.terminate(signal.SIGTERM) == 0
    refused = [e for e in server.log_events() if e["event"] == "refused"]
    assert refused and refused[0]["code"] == errors.InvalidMessageError.code
    assert refused[0]["field"] == "frame.name" and refused[0]["request"] == "define"
    assert any(e["event"] == "closed" for e in server.log_events())


@pytest.mark.parametrize("name", ["peer", "router", "client", "router-secure", "client-secure", "server-usrpwd-acl"])
def test_deploy_configs_load(name):
    import zenoh

    zenoh.Config.from_file(str(REPO / "deploy" / "zenoh" / f"{name}.json5"))  # a mistyped key raises


def test_server_with_zenoh_config_file(server_factory, session_factory):
    srv = server_factory("--zenoh-config", str(REPO / "deploy" / "zenoh" / "peer.json5"))  # --listen overrides
    s = session_factory(srv.port)
    ok, st = query(s, "rfm/status", {"v": 1})
    assert ok and st["frame_count"] > 1
    assert srv.terminate(signal.SIGINT) == 0


def test_custom_prefix_and_empty_tree(server_factory, session_factory):
    srv = server_factory("--frames", "none", "--root", "world", "--length-unit", "m", prefix="lab/rfm")
    s = session_factory(srv.port)
    ok, r = query(s, "lab/rfm/list", {"v": 1, "names_only": True})
    assert ok and r["names"] == ["world"] and r["length_unit"] == "m"
    assert list(s.get("rfm/status", timeout=1)) == []


@pytest.mark.parametrize("what", ["frames", "snapshot"])
def test_bad_startup_files_exit_2_with_a_log_line(tmp_path, what):
    import subprocess
    import sys

    from tests.conftest import child_env, free_port

    bad = tmp_path / "bad"
    if what == "frames":
        bad.write_text('[[frames]]\nname = "x*"\nparent = "ssb"\nmotion = { kind = "fixed" }\n')
        args = ["--frames", str(bad)]
    else:
        bad.write_bytes(b"\xc1 not a snapshot")
        args = ["--snapshot", str(bad)]
    out = subprocess.run([sys.executable, "-m", "rfm_server", "--listen", f"tcp/127.0.0.1:{free_port()}", *args],
                         capture_output=True, timeout=60, env=child_env(), cwd=str(REPO))
    assert out.returncode == 2
    events = [__import__("json").loads(x) for x in out.stderr.decode().splitlines() if x.startswith("{")]
    assert events[-1]["event"] == "startup_failed" and events[-1]["error"]
    if what == "snapshot":
        assert bad.read_bytes() == b"\xc1 not a snapshot"  # never overwritten


BAD = [
    # (key, message, code, field or None, text the message must contain)
    ("rfm/transform", b"\x93\x01", errors.InvalidMessageError, "<payload>", "msgpack"),
    ("rfm/transform", {"v": 1, "target": "sun", "t": 0.0}, errors.InvalidMessageError, "<message>", "'source'"),
    ("rfm/transform", {"v": 1, "target": "sun", "source": 5, "t": 0.0}, errors.InvalidMessageError, "source", "string"),
    ("rfm/transform", {"v": 1, "target": "sun", "source": "moon", "t": float("nan")}, errors.InvalidMessageError, "t", "nan"),
    ("rfm/transform", {"v": 1, "target": "sun", "source": "moon", "t": 0.0, "states": np.array([[0.0, np.inf, 0.0]])},
     errors.InvalidMessageError, "states", "non-finite"),
    ("rfm/transform", {"v": 1, "target": "sun", "source": "vulcan", "t": 0.0}, errors.UnknownFrameError, None, "vulcan"),
    ("rfm/transform", {"v": 1, "target": "sun/*", "source": "moon", "t": 0.0}, errors.InvalidMessageError, "target", "sun/*"),
    ("rfm/transform", {"v": 1, "target": "sun", "source": "moon", "t": 0.0, "states": np.zeros((1001, 3))},
     errors.LimitExceededError, "states", "1000"),
    ("rfm/define", {"v": 1, "op": "redefine", "client_id": "c", "name": "earth", "parent": "moon", "motion": {"kind": "fixed"}},
     errors.NotOwnerError, None, "earth"),
    ("rfm/define", {"v": 1, "op": "define", "client_id": "c", "frame": {"name": "q", "parent": "earth",
                                                                         "motion": {"kind": "fixed", "orientation": [0, 0, 0, 0]}}},
     errors.InvalidDefinitionError, None, "orientation"),
]


@pytest.mark.parametrize("key, msg, exc, field, text", BAD)
def test_bad_requests_get_code_field_and_message(server_factory, session_factory, key, msg, exc, field, text):
    srv = server_factory("--max-batch", "1000")
    s = session_factory(srv.port)
    ok, r = query(s, key, msg)
    assert not ok
    codec.schemas().check("error_reply", r)
    assert r["code"] == exc.code and r["name"] == exc.__name__
    if field is not None:
        assert r["field"] == field
    assert text.lower() in r["message"].lower(), r["message"]


def test_usrpwd_and_access_control(server_factory, tmp_path):
    """deploy/zenoh/server-usrpwd-acl.json5: wrong password refused; a reader cannot define."""
    import json

    import zenoh

    creds = tmp_path / "credentials.txt"
    creds.write_text("vehicle:pw-v\ndisplay:pw-d\nrfm-server:pw-s\n")
    text = (REPO / "deploy" / "zenoh" / "server-usrpwd-acl.json5").read_text()
    conf_path = tmp_path / "server.json5"
    conf_path.write_text(text.replace("/etc/rfm/credentials.txt", str(creds)).replace('"change-me"', '"pw-s"'))
    srv = server_factory("--zenoh-config", str(conf_path), auth=("display", "pw-d"))

    def session(user, password):
        c = zenoh.Config()
        c.insert_json5("mode", '"client"')
        c.insert_json5("connect/endpoints", json.dumps([srv.endpoint]))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
        return zenoh.open(c)

    define = {"v": 1, "op": "define", "client_id": "x", "frame": {"name": "f", "parent": "earth", "motion": {"kind": "fixed"}}}
    with pytest.raises(zenoh.ZError):
        session("vehicle", "wrong")
    with session("display", "pw-d") as reader:
        assert query(reader, "rfm/status", {"v": 1})[0]
        assert list(reader.get("rfm/define", payload=codec.encode(define), timeout=1.0)) == []
    with session("vehicle", "pw-v") as writer:
        ok, r = query(writer, "rfm/define", define)
        assert ok and r["name"] == "f"
    assert srv.terminate() == 0
