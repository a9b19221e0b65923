"""What every long-running client program does around its work: stop on SIGINT/SIGTERM, and
turn the errors it cannot recover from into a one-line message and an exit code."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import Callable

from rfm_server.frames import errors

__all__ = ["run_program", "EXIT_USAGE", "EXIT_NO_SERVER"]

#: a refused request or a bad argument (a :class:`~rfm_server.frames.errors.FrameError`)
EXIT_USAGE = 2
#: no RFM server answered before the deadline
EXIT_NO_SERVER = 3


def run_program(prog: str, run: Callable[[argparse.Namespace, threading.Event], int], args: argparse.Namespace) -> int:
    """Call ``run(args, stop)``; ``stop`` is set by SIGINT or SIGTERM so ``run`` ends cleanly
    (closing its sessions) and returns its own exit code."""
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        return run(args, stop)
    except errors.ServerUnavailableError as exc:
        print(f"rfm {prog}: {exc}", file=sys.stderr)
        return EXIT_NO_SERVER
    except errors.FrameError as exc:
        print(f"rfm {prog}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_USAGE
