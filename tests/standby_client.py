"""A client process for the standby tests: JSON commands on stdin, JSON results on stdout.

Usage: ``python tests/standby_client.py ZENOH_CONFIG.json5 CLIENT_ID``. Commands (one JSON
object a line): ``{"op": "define", "name", "parent", "position"}``, ``{"op": "status"}``,
``{"op": "term"}``, ``{"op": "frames"}``, ``{"op": "wait_server", "server_id", "timeout_s"}`` (until that
server's token is the client's current one), ``{"op": "exit"}``. A refusal is ``{"error": {code, name, message, field}}``.
"""

from __future__ import annotations

import json
import sys

from clients import connect
from rfm_server.frames import errors


def main() -> int:
    conf, client_id = sys.argv[1], sys.argv[2]
    out = sys.stdout
    with connect(zenoh_config=conf, client_id=client_id, timeout_s=3.0) as rfm:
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
                    res = rfm.define(cmd["name"], cmd["parent"], {"kind": "fixed", "position": cmd["position"]})
                elif op == "status":
                    st = rfm.status()
                    res = {k: st.get(k) for k in ("server_id", "term", "replication")}
                elif op == "frames":
                    res = rfm.list_frames()
                elif op == "wait_server":
                    with rfm._server_change:
                        rfm._server_change.wait_for(lambda: rfm.server_id == cmd["server_id"] and rfm.server_alive.is_set(),
                                                    cmd["timeout_s"])
                    res = rfm.server_id
                elif op == "term":
                    res = {"term": rfm.term, "server_id": rfm.server_id}
                else:
                    raise ValueError(f"unknown op {op!r}")
                out.write(json.dumps({"result": res}) + "\n")
            except errors.FrameError as exc:
                out.write(json.dumps({"error": exc.to_dict()}) + "\n")
            out.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
