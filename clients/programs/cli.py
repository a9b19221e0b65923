"""The ``rfm`` command: one entry point for every program of the project.

``rfm server``   the RFM daemon (same as ``rfm-server`` / ``python -m rfm_server``)
``rfm demo``     server + several vehicles + error monitor + display, on the embedded default
``rfm vehicle``  one vehicle simulator
``rfm monitor``  the error monitor
``rfm display``  the rerun display
``rfm admin``    an operator's requests (remove stale frames) and an identity's role
``rfm frames``   the live frame tree: text, JSON or a picture
``rfm echo``     one transform, continuously
``rfm stat``     per frame: update rate, delays, age, stale; the server's requests and latencies
``rfm static``   a static frame owned by the server (persisted, never stale)
``rfm remove``   remove an own frame, or (operators) a static frame
``rfm study``    the paper's round-off study
"""

from __future__ import annotations

import importlib
import logging
import os
import sys

_COMMANDS = {
    "server": ("rfm_server.__main__", "the RFM daemon"),
    "demo": ("clients.programs.demo", "server, vehicles, monitor and display together"),
    "vehicle": ("clients.programs.vehicle", "one vehicle simulator"),
    "monitor": ("clients.programs.monitor", "the error monitor"),
    "display": ("clients.programs.display", "the rerun display"),
    "admin": ("clients.programs.admin", "operator requests: remove-stale, and access (an identity's role)"),
    "study": ("clients.programs.study", "the paper's round-off study"),
    "frames": ("clients.programs.frames", "the live frame tree: text, --json, --graph FILE (.svg/.png), --watch"),
    "echo": ("clients.programs.echo", "the transform TARGET <- SOURCE, continuously (--rate, --count, --json)"),
    "stat": ("clients.programs.stat", "per frame: update rate, owner->server and server->listener delays, age, stale "
                                      "(--window S, --json, --watch); the server's requests and latencies"),
    "static": ("clients.programs.static", "a static frame NAME PARENT owned by the server: persisted, never stale"),
    "remove": ("clients.programs.remove", "remove frames: your own (as their owner), static ones (operators)"),
}


def _usage() -> str:
    lines = ["usage: rfm COMMAND [options]   (rfm COMMAND --help for its options; rfm --version)", "", "commands:"]
    lines += [f"  {name:<9} {desc}" for name, (_, desc) in _COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if args[0] in ("-V", "--version"):
        from rfm_server.__main__ import package_version

        print(f"rfm {package_version()}")
        return 0
    name, rest = args[0], args[1:]
    if name not in _COMMANDS:
        print(f"rfm: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(_COMMANDS[name][0])
    rc = module.main(rest)
    return int(rc or 0)


#: the commands whose process ends without the interpreter's finalization once :func:`main` has
#: returned (their sessions closed, their files written and flushed): zenoh's own threads (Rust)
#: may still enter Python while it finalizes, and Python 3.11 ends such a thread with a forced
#: unwind, which the Rust runtime answers with an abort ("FATAL: exception not rethrown", exit
#: -6) after the program has done its work. The server (its own shutdown) and the study (a
#: process pool) end as usual.
HARD_EXIT = frozenset(_COMMANDS) - {"server", "study"}


def _code(value: object) -> int:
    """The exit code of ``SystemExit(value)``, as Python gives it (a message is printed, 1)."""
    if value is None:
        return 0
    if isinstance(value, int):
        return value
    print(value, file=sys.stderr)
    return 1


def entry() -> None:
    """The ``rfm`` console command and ``python -m clients.programs.cli``: :func:`main`, then the
    process ends with its exit code; for :data:`HARD_EXIT` commands by ``os._exit`` after
    flushing the standard streams and the logging handlers."""
    argv = sys.argv[1:]
    try:
        rc = int(main(argv) or 0)
    except SystemExit as exc:  # (argparse's usage errors, and sys.exit inside a program)
        rc = _code(exc.code)
    if argv and argv[0] in HARD_EXIT:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        logging.shutdown()
        os._exit(rc)
    sys.exit(rc)


if __name__ == "__main__":
    entry()
