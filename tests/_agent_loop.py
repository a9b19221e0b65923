"""The command loop of the test client processes (``agent.py``, ``standby_client.py``): one JSON
object a line on stdin, ``{"op": ..., ...}``; one JSON line on stdout for each, ``{"result": ...}``
or, for a refusal, ``{"error": {code, name, message, field}}``. ``{"ready": true}`` is written
first; ``{"op": "exit"}`` answers ``bye`` and ends the loop, as does the end of stdin."""

from __future__ import annotations

import json
import sys
from typing import Any, Callable

from rfm_server.frames import errors


def serve(run: Callable[[str, dict[str, Any]], Any]) -> None:
    """Answer the commands on stdin with ``run(op, arguments)``; an unknown op is ``run``'s to refuse."""
    out = sys.stdout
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
            out.write(json.dumps({"result": run(op, cmd)}) + "\n")
        except errors.FrameError as exc:
            out.write(json.dumps({"error": exc.to_dict()}) + "\n")
        out.flush()
