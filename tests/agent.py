"""A client process for the tests: JSON commands on stdin, JSON results on stdout.

Usage: ``python tests/agent.py ENDPOINT CLIENT_ID [PREFIX]``. Commands (one JSON object a line):
``{"op": "define", "name", "parent", "motion", ...}``, ``{"op": "update", "name", "t", "position", ...}``,
``{"op": "transform", "target", "source", "t", "states"}``, ``{"op": "listen"}``,
``{"op": "mirror_transform", ...}``, ``{"op": "owned"}``, ``{"op": "wait_reannounced"}``, ``{"op": "exit"}``.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from _agent_loop import serve
from clients import connect


def main() -> int:
    endpoint, client_id = sys.argv[1], sys.argv[2]
    prefix = sys.argv[3] if len(sys.argv) > 3 else "rfm"
    with connect(endpoint, prefix=prefix, client_id=client_id) as rfm:
        listener = None

        def run(op: str, cmd: dict[str, Any]) -> Any:
            nonlocal listener
            if op == "define":
                return rfm.define(**cmd)
            if op == "update":
                rfm.update(**cmd)
                return None
            if op == "burst":  # n one-sample updates, t = t0 + i (as fast as possible)
                for i in range(cmd["n"]):
                    t = cmd["t0"] + i
                    rfm.update(cmd["name"], [t], [[t, 0.0, 0.0]])
                return cmd["n"]
            if op == "transform":
                return rfm.transform(cmd["target"], cmd["source"], cmd["t"], np.asarray(cmd["states"])).tolist()
            if op == "listen":
                listener = rfm.listener()
                return listener.frames()
            if op == "mirror_transform":
                assert listener is not None
                ok = listener.wait_for(lambda t: cmd["source"] in t and cmd["target"] in t, 5.0)
                return listener.transform(cmd["target"], cmd["source"], cmd["t"], np.asarray(cmd["states"])).tolist() if ok else None
            if op == "owned":
                return rfm.owned
            if op == "wait_reannounced":
                return rfm.reannounced.wait(cmd.get("timeout_s", 10.0))
            raise ValueError(f"unknown op {op!r}")

        serve(run)
        if listener is not None:
            listener.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
