"""An RFM client written with only zenoh, msgpack and the JSON schemas (no project import).

Usage: ``python tests/standalone_client.py ENDPOINT SCHEMA_DIR``. Asks what it may do, defines a
frame on its own key (``rfm/define/<client_id>``, with a session id), moves it with an update on
``rfm/update/<client_id>/<name>``, asks for a transform of two states into another frame and for
the fingerprint of the newest event, prints one JSON line with the result. Every message
it sends is checked against ``SCHEMA_DIR`` first (with ``jsonschema`` when installed).
"""

import json
import pathlib
import struct
import sys
import threading
import uuid

import msgpack
import zenoh

endpoint, schema_dir = sys.argv[1], pathlib.Path(sys.argv[2])

try:
    import jsonschema
    from referencing import Registry, Resource

    docs = [json.loads(p.read_text()) for p in schema_dir.glob("*.json")]
    registry = Registry().with_resources((d["$id"], Resource.from_contents(d)) for d in docs)

    def check(name, msg):
        schema = json.loads((schema_dir / f"{name}.json").read_text())
        jsonschema.Draft202012Validator(schema, registry=registry).validate(msg)
except ImportError:  # the schemas are still the contract; just not machine-checked here
    def check(name, msg):
        pass


def array(rows):
    flat = [x for r in rows for x in r]
    return {"dtype": "<f8", "shape": [len(rows), len(rows[0])], "data": struct.pack(f"<{len(flat)}d", *flat)}


def ask(session, key, msg, schema):
    check(schema, msg)
    for reply in session.get(key, payload=msgpack.packb(msg, use_bin_type=True), timeout=10):
        if reply.ok is not None:
            return msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
        raise RuntimeError(msgpack.unpackb(reply.err.payload.to_bytes(), raw=False))
    raise RuntimeError("no reply")


conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("scouting/multicast/enabled", "false")
ME = "standalone"
session = uuid.uuid4().hex  # one per client: the server binds the live client id to it
with zenoh.open(conf) as s:
    access = ask(s, "rfm/access", {"v": 1, "identity": ME}, "access_request")
    check("access_reply", access)
    token = s.liveliness().declare_token(f"rfm/alive/{ME}")
    moved = threading.Event()
    sub = s.declare_subscriber("rfm/frames/lander", lambda smp: moved.set() if msgpack.unpackb(
        smp.payload.to_bytes(), raw=False).get("event") == "updated" else None)
    ack = ask(s, f"rfm/define/{ME}", {"v": 1, "op": "define", "client_id": ME, "session": session, "frame": {
        "name": "lander", "parent": "moon", "length_unit": "m", "time_unit": "s",
        "motion": {"kind": "fixed", "position": [1.0, 0.0, 0.0]}}}, "define_request")  # parent (moon) units: km
    upd = {"v": 1, "name": "lander", "client_id": ME, "session": session,
           "motion": {"kind": "fixed", "position": [1737.4, 0.0, 0.0]}}
    check("frame_update", upd)
    s.put(f"rfm/update/{ME}/lander", msgpack.packb(upd, use_bin_type=True))
    if not moved.wait(10):
        raise RuntimeError("the update's event did not come")
    sub.undeclare()
    sync = ask(s, "rfm/sync", {"v": 1, "seq": 1}, "sync_request")
    check("sync_reply", sync)
    rep = ask(s, "rfm/transform", {"v": 1, "target": "moon", "source": "lander", "t": 0.0,
                                    "states": array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [1000.0, 0.0, 0.0, 0.0, 1.0, 0.0]])},
              "transform_request")
    st = rep["states"]
    vals = struct.unpack(f"<{st['shape'][0] * st['shape'][1]}d", st["data"])
    token.undeclare()
    print(json.dumps({"ack": ack["ok"], "enforced": access["enforced"], "sync_seq": sync["seq"],
                      "path": rep["path"], "states": [list(vals[:6]), list(vals[6:])],
                      "project_imported": any(m.split(".")[0] in ("rfm_server", "clients") for m in sys.modules)}))
