"""The schemas are the contract: well formed, versioned, and what the code sends validates."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import msgpack
import numpy as np
import pytest
from jsonschema import Draft202012Validator

from rfm_server.protocol import codec
from rfm_server.frames.motion import FixedMotion
from tests.conftest import REPO, TESTS

SCHEMAS = codec.schemas()
REGISTRY = SCHEMAS.registry()


def reference_check(name: str, msg) -> None:
    """Validate with jsonschema itself (the reference implementation), not the compiled form."""
    Draft202012Validator(SCHEMAS.by_name[name], registry=REGISTRY).validate(codec.to_wire(msg))


@pytest.mark.parametrize("name", codec.MESSAGE_NAMES)
def test_schema_is_valid_2020_12_and_versioned(name):
    doc = SCHEMAS.by_name[name]
    Draft202012Validator.check_schema(doc)
    assert doc["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert "v" in doc["required"] and doc["properties"]["v"] == {"$ref": "common.json#/$defs/version"}
    assert doc["description"]


def test_schema_names_match_core_name_rule():
    from rfm_server.frames.errors import InvalidNameError
    from rfm_server.frames.tree import validate_frame_name

    for n in ["a", "a/b", "Earth_1.x+=~:-", "a*", "a b", "/a", "a/", "a//b", "$x", "#", "?", "@a", "é", "x" * 200, "x" * 201]:
        try:
            validate_frame_name(n)
            core_ok = True
        except InvalidNameError:
            core_ok = False
        assert SCHEMAS.is_valid("path_request", {"v": 1, "target": n, "source": "a"}) == core_ok, n


def test_what_the_code_sends_validates(shared_server, client_factory, session_factory, monkeypatch):
    """Capture every message the client library encodes, every reply and every event."""
    import clients.client as client_mod
    from _wait import Collector

    server = shared_server
    sent = []
    real_encode = codec.encode

    def spy(msg):
        sent.append(msg)
        return real_encode(msg)

    events = Collector()
    s = session_factory(server.port)
    sub = s.declare_subscriber("rfm/frames/**", lambda smp: events.append(msgpack.unpackb(smp.payload.to_bytes())))
    replies = []
    real_decode = codec.decode

    def spy_decode(payload, schema, *a, **kw):
        replies.append((schema, msgpack.unpackb(payload, raw=False)))
        return real_decode(payload, schema, *a, **kw)

    monkeypatch.setattr(client_mod.codec, "encode", spy)
    monkeypatch.setattr(client_mod.codec, "decode", spy_decode)
    c = client_factory(server, client_id="spy")
    c.define("probe", "earth", FixedMotion([7000.0, 0.0, 0.0]))
    c.define("track", "probe", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]]})
    c.update("track", [1.0, 2.0], [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    c.update_motion("probe", FixedMotion([7001.0, 0.0, 0.0]))
    c.transform("sun", "probe", 0.0, np.zeros((3, 6)))
    c.transform("sun", "probe", 0.0, np.zeros((2, 3), dtype=np.float32), keep_dtype=True)
    c.lookup("sun", "probe", 0.0)
    c.lookup("sun", "probe", 0.0, order=1)
    c.path("moon", "probe")
    c.list_frames()
    c.frames("earth")
    c.frame("probe")
    c.redefine("probe", parent="moon")
    c.status()
    with c.listener() as tf:
        tf.wait_synced()
    c.remove("track")
    # the removal's event travels on its own: wait for it before closing the subscriber
    events.wait_for(lambda evs: any(e.get("event") == "removed" and e.get("name") == "track" for e in evs), 10,
                    "the 'removed' event")
    sub.undeclare()
    events = events.snapshot()
    for m in sent:
        if "samples" in m or ("motion" in m and "client_id" in m and "op" not in m):
            reference_check("frame_update", m)
        elif "op" in m:
            reference_check("define_request", m)
        elif "identity" in m:
            reference_check("access_request", m)
        elif set(m) == {"v", "seq"}:
            reference_check("sync_request", m)
        elif "target" in m and "t" in m:
            reference_check("transform_request", m)
        elif "target" in m:
            reference_check("path_request", m)
        elif "names_only" in m or "root" in m:
            reference_check("list_request", m)
        else:
            reference_check("status_request", m) if set(m) == {"v"} else None
    assert len(sent) >= 12
    for schema, msg in replies:
        reference_check(schema, msg)
    assert {s for s, _ in replies} >= {"define_reply", "transform_reply", "path_reply", "list_reply", "status_reply",
                                       "frame_definition", "access_reply"}
    assert any("session" in m for m in sent)  # the writes carry the client's session
    assert events
    for ev in events:
        reference_check("frame_definition", ev)
    assert {e["event"] for e in events} >= {"defined", "updated", "redefined", "removed"}


def test_standalone_client_needs_only_zenoh_msgpack_and_schemas(shared_server):
    server = shared_server
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-I", str(TESTS / "standalone_client.py"), server.endpoint, str(REPO / "schemas")],
                         capture_output=True, timeout=60, env=env, cwd="/")
    assert out.returncode == 0, out.stderr.decode()
    res = json.loads(out.stdout.decode().strip().splitlines()[-1])
    assert res["ack"] is True and res["project_imported"] is False
    assert res["enforced"] is False and res["sync_seq"] >= 2
    assert res["path"] == ["lander", "moon"]
    np.testing.assert_allclose(res["states"], [[1737.4, 0, 0, 0, 0, 0], [1738.4, 0, 0, 0, 0.001, 0]])


def test_the_access_reply_names_every_role_and_action():
    """schemas/access_reply.json's enums are rfm_server.access's roles and actions."""
    from rfm_server import access

    props = SCHEMAS.by_name["access_reply"]["properties"]
    assert props["role"]["anyOf"][0]["enum"] == list(access.ROLES)
    actions = sorted(set().union(*access.ROLE_ACTIONS.values()))
    assert props["actions"]["items"]["enum"] == actions and props["actions"]["maxItems"] == len(actions)
