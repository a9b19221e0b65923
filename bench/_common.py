"""What the benchmark scripts share: the zenoh configuration of their bare peers and clients, the
echo queryable that stands where the server stands, and the start of a script's child roles."""

from __future__ import annotations

import json
from typing import Any, Callable, Sequence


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


def run_child_role(args: Any, roles: dict[str, tuple[Callable[..., None], Sequence[Callable[[Any], Any]]]]) -> bool:
    """Run the child role a script was started in, if any. ``roles`` maps the parsed option of
    each role (its argparse ``dest``; the option's value a word or a list of words) to the
    role's function and one converter per word (``int``, :func:`word_flag`, ...); the converted
    words are the function's arguments. True if a role ran, False where none was asked for."""
    for dest, (fn, converters) in roles.items():
        value = getattr(args, dest)
        if value is None:
            continue
        words = value if isinstance(value, list) else [value]
        fn(*(convert(w) for convert, w in zip(converters, words, strict=True)))
        return True
    return False


def word_flag(word: str) -> bool:
    """A flag as a child's command line carries it: ``"1"`` true, any other word false."""
    return word == "1"


def word_list(word: str) -> list[str]:
    """A list as a child's command line carries it: comma-separated words."""
    return word.split(",")
