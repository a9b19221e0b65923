"""What every long-running client program does around its work: stop on SIGINT/SIGTERM, and
turn the errors it cannot recover from into a one-line message and an exit code.

Exit codes of ``rfm vehicle``, ``rfm monitor``, ``rfm display`` and ``rfm demo``:

=====  ==================================================================================
0      the run finished
1      the run finished but did not do what was asked (e.g. every update refused)
2      a bad argument or a refused request, an access refusal included (one line names it)
3      no RFM server answered before the deadline (``--wait``)
130    interrupted (SIGINT or SIGTERM) before the run finished
=====  ==================================================================================
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import signal
import sys
import threading
from typing import Any, Callable, Iterable

from rfm_server.__main__ import DeprecatedAlias, HelpFormatter, add_version_arg, package_version
from rfm_server.frames import errors

__all__ = ["run_program", "add_connection_args", "client_id_of", "endpoint_arg", "EXIT_USAGE", "EXIT_NO_SERVER",
           "EXIT_INTERRUPTED", "EXIT_FAILED", "stopped_code", "plain", "program_parser", "HelpFormatter",
           "add_version_arg", "package_version", "connect_kwargs", "DeprecatedAlias", "connect_program",
           "one_line_errors", "number_arg", "safe_name", "check_frame", "undeclare", "refused_each",
           "add_vehicle_watch_args", "CalendarTime", "time_arg", "OneLineParser"]


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose bad argument is one line on stderr (``rfm PROG: <what was
    wrong> (see rfm PROG --help)``) and exit :data:`EXIT_USAGE`, no usage block. Its
    sub-command parsers (``add_subparsers``) are of the same class, so they do the same."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see {self.prog} --help)\n")


def program_parser(prog: str, description: str | None = None, **kw: Any) -> argparse.ArgumentParser:
    """An ``rfm PROG`` argument parser as every program has it: each option's default told in
    its help (:class:`HelpFormatter`), ``--version``, and a bad argument as one line
    (:class:`OneLineParser`)."""
    kw.setdefault("formatter_class", HelpFormatter)
    p = OneLineParser(prog=prog, description=description, **kw)
    add_version_arg(p)
    return p


def one_line_errors(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``p`` with a bad argument as one line, as a :class:`OneLineParser` has it (for a parser
    not made by :func:`program_parser`; one that was is returned as it is)."""
    if isinstance(p, OneLineParser):
        return p

    def error(message: str) -> None:
        p.exit(EXIT_USAGE, f"{p.prog}: {message} (see {p.prog} --help)\n")

    p.error = error  # type: ignore[method-assign]
    return p


def number_arg(what: str, ok: Callable[[float], bool] = lambda x: True,
               parse: Callable[[str], float] = float) -> Callable[[str], float]:
    """An argparse type: ``parse(text)`` if it is a finite number for which ``ok`` holds, else
    the error ``must be <what>, got '<text>'``.

    >>> number_arg("a positive number of seconds", lambda x: x > 0)("2.5")
    2.5
    """
    def check(text: str) -> float:
        try:
            x = parse(text)
        except ValueError:
            x = math.nan
        if not math.isfinite(x) or not ok(x):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return x

    return check


class CalendarTime(float):
    """A time given as a calendar date or with a scale prefix: TDB seconds past J2000, which a
    program divides by the tree's time unit (a plain number is already in that unit)."""

    text: str = ""


def time_arg(text: str) -> float:
    """An argparse type for a time option: a finite number (tree time unit, returned as a
    float), or a calendar time, ``2026-12-15T12:00:00Z`` (UTC) or with a scale prefix
    ``utc:``, ``tai:``, ``tt:``, ``tdb:`` (:func:`rfm_server.frames.timescales.parse_time`),
    returned as a :class:`CalendarTime` of TDB seconds past J2000.

    >>> time_arg("2.5")
    2.5
    >>> round(time_arg("tdb:2000-01-01T12:00:10"), 6)
    10.0
    """
    from rfm_server.frames import timescales

    try:
        x = float(text) if "_" not in text else None  # (1_000: parse_time names the underscore)
    except ValueError:
        x = None
    if x is not None:
        if not math.isfinite(x):
            raise argparse.ArgumentTypeError(f"must be a finite number (tree time unit) or a calendar time, got {text!r}")
        return x
    try:
        secs = timescales.parse_time(text)
    except errors.FrameError as exc:
        raise argparse.ArgumentTypeError(
            f"must be a finite number (tree time unit) or a calendar time such as 2026-12-15T12:00:00Z or "
            f"tdb:2026-12-15T12:00:00: {exc.message}") from None
    out = CalendarTime(secs)
    out.text = text
    return out


def safe_name(name: str, what: str) -> str:
    """``name`` if it is a safe frame name (:func:`~rfm_server.frames.names.validate_frame_name`),
    else ``InvalidNameError`` whose message starts with ``what`` (the argument at fault)."""
    from rfm_server.frames.names import validate_frame_name

    try:
        return validate_frame_name(name, what)
    except errors.InvalidNameError as exc:
        raise errors.InvalidNameError(f"{what}: {exc.message}", what) from None


def check_frame(listener: Any, name: str, what: str) -> None:
    """Refuse a name the mirror does not hold (``UnknownFrameError``), naming the closest known
    ones (:func:`clients.mirror.closest_frames`)."""
    from clients.mirror import closest_frames

    if name in listener:
        return
    known = listener.frames()
    close = closest_frames(name, known)
    hint = f"closest: {', '.join(close)}" if close else f"{len(known)} frames known, e.g. {', '.join(known[:5])}"
    raise errors.UnknownFrameError(f"unknown frame {name!r} ({what}; {hint})", what)


#: the run finished without doing what was asked
EXIT_FAILED = 1
#: a refused request or a bad argument (a :class:`~rfm_server.frames.errors.FrameError`)
EXIT_USAGE = 2
#: no RFM server answered before the deadline
EXIT_NO_SERVER = 3
#: stopped by SIGINT or SIGTERM before the end of the run (the shell's 128 + SIGINT)
EXIT_INTERRUPTED = 130


_NUMPY_REPR = re.compile(r"np\.(?:float|int|uint|bool_?|str_)\d*\(([^()]*)\)")


def plain(text: str) -> str:
    """``text`` for a person: numpy scalar reprs (``np.float64(29.125)``) as plain numbers and
    zenoh's Rust source places removed.

    >>> plain("requested t=np.float64(29.125) but latest np.int64(3)")
    'requested t=29.125 but latest 3'
    """
    from clients.client import zenoh_message

    return zenoh_message(_NUMPY_REPR.sub(r"\1", text))


def endpoint_arg(text: str) -> str:
    """argparse type of ``--endpoint``: a zenoh locator (:func:`clients.client.check_locator`)."""
    from clients.client import check_locator

    try:
        return check_locator(text)
    except errors.FrameError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_connection_args(p: argparse.ArgumentParser, wait_s: float = 20.0, client_id: str | None = None) -> None:
    """The connection options every program shares: ``--endpoint`` (checked at once), ``--mode``,
    ``--prefix``, ``--zenoh-config`` and ``--wait``; with ``client_id`` (the program's own
    default, as told in the help, e.g. ``display-<pid>``) also ``--client-id`` (read it with
    :func:`client_id_of`). Pass them to :func:`clients.client.connect` with :func:`connect_kwargs`."""
    g = p.add_argument_group("connection")
    g.add_argument("--endpoint", default=None, type=endpoint_arg, metavar="ENDPOINT",
                   help="zenoh endpoint of the RFM server (its router), PROTOCOL/HOST:PORT; overrides the "
                        "--zenoh-config file's endpoints (default: the --zenoh-config file's connect endpoints if a "
                        "file is given, else tcp/127.0.0.1:7447)")
    g.add_argument("--mode", choices=["client", "peer"], default=None,
                   help="zenoh mode of this program (default: client, or the --zenoh-config file's)")
    g.add_argument("--prefix", default="rfm", help="key expression prefix of the RFM network")
    g.add_argument("--zenoh-config", default=None, metavar="FILE.json5",
                   help="zenoh JSON5 configuration (see deploy/zenoh/): its endpoints, TLS and login are used; an "
                        "explicit --endpoint or --mode overrides it (default: none)")
    g.add_argument("--wait", type=float, default=wait_s, metavar="SECONDS",
                   help="seconds to wait for the RFM server at start (announced at once)")
    if client_id is not None:
        g.add_argument("--client-id", default=None, metavar="ID",
                       help="the identity this program writes as, the owner of its frames; in a deployment that "
                            "authenticates, your login (user name or certificate common name) (default: the "
                            "identity --zenoh-config authenticates with (usrpwd user or client certificate's "
                            f"common name), else {client_id})")


def add_vehicle_watch_args(p: argparse.ArgumentParser, summary: str, drain_s: float) -> None:
    """The options of a program that follows the vehicles' states (``rfm monitor``, ``rfm
    display``): ``--duration``, ``--exit-when-done``, ``--stale-after``, ``--summary`` (``summary``:
    what the file holds) and ``--drain-timeout`` (default ``drain_s``)."""
    p.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                   help="stop after this many wall seconds (default: run until Ctrl-C or --exit-when-done)")
    p.add_argument("--exit-when-done", type=int, default=None, metavar="N",
                   help="stop once N vehicles have said they are done (default: never)")
    p.add_argument("--stale-after", type=float, default=2.0, metavar="SECONDS",
                   help="seconds without a state before a vehicle is shown stale")
    p.add_argument("--summary", default=None, metavar="FILE.json",
                   help=f"write {summary} as JSON to this file (default: none)")
    p.add_argument("--drain-timeout", type=float, default=drain_s, metavar="SECONDS",
                   help="at exit, seconds at most to process the states still queued")


def connect_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The :func:`clients.client.connect` keywords of the connection options (endpoint, mode,
    prefix, zenoh config, wait); the caller adds ``client_id``, ``stop`` and ``announce``."""
    return {"endpoint": args.endpoint, "mode": getattr(args, "mode", None), "prefix": args.prefix,
            "zenoh_config": args.zenoh_config, "wait_s": args.wait}


def connect_program(args: argparse.Namespace, prog: str, stop: threading.Event) -> Any:
    """The client of a one-shot ``rfm PROG`` (:func:`clients.client.connect` with the connection
    options, client id :func:`client_id_of` (fallback ``PROG-<pid>``), waits told on stderr as
    ``rfm PROG: ...``); a server not found names the endpoint tried."""
    import os

    from clients.client import connect

    try:
        return connect(**connect_kwargs(args), client_id=client_id_of(args, f"{prog}-{os.getpid()}"), stop=stop,
                       announce=lambda text: print(f"rfm {prog}: {text}", file=sys.stderr, flush=True))
    except errors.ServerUnavailableError as exc:
        if args.endpoint is None or args.endpoint in exc.message:
            raise  # connect names the endpoint, or the file whose endpoints it tried
        raise errors.ServerUnavailableError(f"{exc.message} (endpoint tried: {args.endpoint})", exc.field) from None


def client_id_of(args: argparse.Namespace, fallback: str) -> str | None:
    """The client id a program connects as: ``--client-id``; else None when ``--zenoh-config``
    authenticates (a usrpwd user or a mutual-TLS certificate: the library then takes that
    identity, so identity and login agree); else ``fallback``."""
    if getattr(args, "client_id", None):
        return args.client_id
    if getattr(args, "zenoh_config", None):
        import zenoh

        from clients.client import login_identity

        try:
            if login_identity(zenoh.Config.from_file(args.zenoh_config)) is not None:
                return None
        except zenoh.ZError:
            pass  # connect() says what is wrong with the file
    return fallback


class _OneLineLog(logging.Handler):
    """The library's warnings as one line each on stderr (``rfm PROG: ...``), numbers plain; the
    same kind of message (its format) at most once every ``every_s`` seconds, with a count of
    those left out, so a refusal repeated 20 times a second is one line, not a flood."""

    def __init__(self, prog: str, every_s: float = 10.0) -> None:
        super().__init__(logging.WARNING)
        self.prog, self.every_s = prog, every_s
        self._last: dict[str, tuple[float, int]] = {}

    def emit(self, record: logging.LogRecord) -> None:
        import time

        now = time.monotonic()
        key = str(record.msg)
        t_last, skipped = self._last.get(key, (-1e9, 0))
        if now - t_last < self.every_s:
            self._last[key] = (t_last, skipped + 1)
            return
        self._last[key] = (now, 0)
        more = f" ({skipped} more like it in {now - t_last:.0f} s)" if skipped else ""
        try:
            print(f"rfm {self.prog}: {plain(record.getMessage())}{more}", file=sys.stderr, flush=True)
        except Exception:  # noqa: BLE001 - logging must never raise
            self.handleError(record)


def undeclare(*entities: Any) -> None:
    """Undeclare zenoh subscribers, publishers or queryables; one whose session is closing
    already (nothing left to undeclare) is passed over."""
    import zenoh

    for entity in entities:
        try:
            entity.undeclare()
        except zenoh.ZError:
            pass


def refused_each(prog: str, items: Iterable[str], act: Callable[[str], bool | None]) -> int:
    """``act(item)`` for each item, in order; how many failed: returned False (it said why), or
    refused with a :class:`~rfm_server.frames.errors.FrameError` (said here in one line, ``rfm
    PROG: ITEM: <error>: <message>``, and the next item tried). An access refusal is raised
    (nothing else would pass either)."""
    failed = 0
    for item in items:
        try:
            ok = act(item)
        except errors.AccessDeniedError:
            raise
        except errors.FrameError as exc:
            print(f"rfm {prog}: {item}: {type(exc).__name__}: {plain(str(exc))}", file=sys.stderr)
            ok = False
        failed += ok is False
    return failed


def stopped_code(stop: threading.Event) -> int:
    """``EXIT_INTERRUPTED`` if ``stop`` was set (a signal), else 0."""
    return EXIT_INTERRUPTED if stop.is_set() else 0


def run_program(prog: str, run: Callable[[argparse.Namespace, threading.Event], int], args: argparse.Namespace) -> int:
    """Call ``run(args, stop)``; ``stop`` is set by SIGINT or SIGTERM so ``run`` ends cleanly
    (closing its sessions) and returns its own exit code (:data:`EXIT_INTERRUPTED` when it was
    stopped before its end). A second signal while ``run`` is ending raises KeyboardInterrupt.
    Errors it cannot recover from become one line on stderr and an exit code."""
    import zenoh

    from clients.client import Interrupted, zenoh_message

    stop = threading.Event()
    lib = logging.getLogger("rfm")
    if not lib.handlers:
        lib.addHandler(_OneLineLog(prog))
        lib.propagate = False

    def on_signal(*_: Any) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    # what cannot be recovered from: (error, exit code, the line's text after "rfm PROG: "), first match
    endings: list[tuple[type[BaseException] | tuple[type[BaseException], ...], int, Callable[[Any], str]]] = [
        ((Interrupted, KeyboardInterrupt), EXIT_INTERRUPTED, lambda e: plain(str(e)) or "interrupted"),
        (errors.ServerUnavailableError, EXIT_NO_SERVER, lambda e: plain(str(e))),
        (errors.AccessDeniedError, EXIT_USAGE, lambda e: f"access denied: {plain(str(e))}"),
        (errors.FrameError, EXIT_USAGE, lambda e: f"{type(e).__name__}: {plain(str(e))}"),
        (zenoh.ZError, EXIT_USAGE, lambda e: f"zenoh: {zenoh_message(e)}"),
    ]
    try:
        return run(args, stop)
    except (Interrupted, KeyboardInterrupt, errors.FrameError, zenoh.ZError) as exc:
        code, say = next((code, say) for kinds, code, say in endings if isinstance(exc, kinds))
        print(f"rfm {prog}: {say(exc)}", file=sys.stderr)
        return code
