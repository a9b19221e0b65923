"""A client process for the tests: JSON commands on stdin, JSON results on stdout.

Usage: ``python tests/agent.py ENDPOINT CLIENT_ID [PREFIX]``. Commands (one JSON object a line):
``{"op": "define", "name", "parent", "motion", ...}``, ``{"op": "update", "name", "t", "position", ...}``,
``{"op": "transform", "target", "source", "t", "states"}``, ``{"op": "listen"}``,
``{"op": "mirror_transform", ...}``, ``{"op": "owned"}``, ``{"op": "wait_reannounced"}``, ``{"op": "exit"}``.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from clients import connect
from rfm_server.frames import errors


def main() -> int:
    endpoint, client_id = sys.argv[1], sys.argv[2]
    prefix = sys.argv[3] if len(sys.argv) > 3 else "rfm"
    out = sys.stdout
    with connect(endpoint, prefix=prefix, client_id=client_id) as rfm:
        listener = None
        out.write(json.dumps({"ready": True}) + "\n")
        out.flush()
        for line in sys.stdin:
            cmd = json.loads(line)
            op = cmd.pop("op")
            try:
                if op == "exit":
                    out.write(json.dumps({"result": "bye"}) + "\n")
                    out.flush()
                    break
                if op == "define":
                    res = rfm.define(**cmd)
                elif op == "update":
                    rfm.update(**cmd)
                    res = None
                elif op == "burst":  # n one-sample updates, t = t0 + i (as fast as possible)
                    for i in range(cmd["n"]):
                        t = cmd["t0"] + i
                        rfm.update(cmd["name"], [t], [[t, 0.0, 0.0]])
                    res = cmd["n"]
                elif op == "transform":
                    res = rfm.transform(cmd["target"], cmd["source"], cmd["t"], np.asarray(cmd["states"])).tolist()
                elif op == "listen":
                    listener = rfm.listener()
                    res = listener.frames()
                elif op == "mirror_transform":
                    assert listener is not None
                    ok = listener.wait_for(lambda t: cmd["source"] in t and cmd["target"] in t, 5.0)
                    res = listener.transform(cmd["target"], cmd["source"], cmd["t"], np.asarray(cmd["states"])).tolist() if ok else None
                elif op == "owned":
                    res = rfm.owned
                elif op == "wait_reannounced":
                    res = rfm.reannounced.wait(cmd.get("timeout_s", 10.0))
                else:
                    raise ValueError(f"unknown op {op!r}")
                out.write(json.dumps({"result": res}) + "\n")
            except errors.FrameError as exc:
                out.write(json.dumps({"error": exc.to_dict()}) + "\n")
            out.flush()
        if listener is not None:
            listener.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
