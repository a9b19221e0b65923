"""A client process for the standby tests: JSON commands on stdin, JSON results on stdout.

Usage: ``python tests/standby_client.py ZENOH_CONFIG.json5 CLIENT_ID``. Commands (one JSON
object a line): ``{"op": "define", "name", "parent", "position"}``, ``{"op": "status"}``,
``{"op": "term"}``, ``{"op": "frames"}``, ``{"op": "wait_server", "server_id", "timeout_s"}`` (until that
server's token is the client's current one), ``{"op": "exit"}``. A refusal is ``{"error": {code, name, message, field}}``.
"""

from __future__ import annotations

import sys
from typing import Any

from _agent_loop import serve
from clients import connect


def main() -> int:
    conf, client_id = sys.argv[1], sys.argv[2]
    with connect(zenoh_config=conf, client_id=client_id, timeout_s=3.0) as rfm:

        def run(op: str, cmd: dict[str, Any]) -> Any:
            if op == "define":
                return rfm.define(cmd["name"], cmd["parent"], {"kind": "fixed", "position": cmd["position"]})
            if op == "status":
                st = rfm.status()
                return {k: st.get(k) for k in ("server_id", "term", "replication")}
            if op == "frames":
                return rfm.list_frames()
            if op == "wait_server":
                with rfm._server_change:
                    rfm._server_change.wait_for(lambda: rfm.server_id == cmd["server_id"] and rfm.server_alive.is_set(),
                                                cmd["timeout_s"])
                return rfm.server_id
            if op == "term":
                return {"term": rfm.term, "server_id": rfm.server_id}
            raise ValueError(f"unknown op {op!r}")

        serve(run)
    return 0


if __name__ == "__main__":
    sys.exit(main())
