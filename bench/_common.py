"""What the benchmark scripts share: the zenoh configuration of their bare peers and clients, and
the echo queryable that stands where the server stands."""

from __future__ import annotations

import json
from typing import Any, Callable


def zconf(port: int, listen: bool = False):
    """A zenoh config on loopback without multicast scouting: a peer listening on ``port``
    (``listen``), else a client connecting to it."""
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"' if listen else '"client"')
    c.insert_json5("scouting/multicast/enabled", "false")
    key = "listen/endpoints" if listen else "connect/endpoints"
    c.insert_json5(key, json.dumps([f"tcp/127.0.0.1:{port}"]))
    return c


def echo_handler() -> Callable[[Any], None]:
    """A queryable callback answering ``?n=N`` with N zero bytes (each size made once)."""
    cache: dict[int, bytes] = {}

    def on_query(q) -> None:
        with q:
            n = int(q.parameters.get("n") or 0)
            b = cache.get(n)
            if b is None:
                b = cache[n] = bytes(n)
            q.reply(q.key_expr, b)

    return on_query


def end_children(procs: list[Any]) -> None:
    """End each child process: up to 20 s to exit on its own (after its ``bye``), then stopped."""
    for p in procs:
        try:
            p.wait(20)
        except TimeoutError:
            pass
        p.stop()
