"""``rfm-server`` / ``python -m rfm_server``: run the RFM daemon until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import tomllib
from pathlib import Path
from typing import Any, NoReturn

from rfm_server.access import ROLES
from rfm_server.protocol import codec
from rfm_server.frames import errors

__all__ = ["main", "build_parser", "default_frames_file", "package_version", "HelpFormatter", "add_version_arg",
           "DeprecatedAlias"]


def package_version() -> str:
    """The installed ``rfm`` distribution's version (:mod:`importlib.metadata`), else
    ``rfm_server.__version__`` (a source tree that is not installed)."""
    from importlib import metadata

    try:
        return metadata.version("rfm")
    except metadata.PackageNotFoundError:
        from rfm_server import __version__

        return __version__


class HelpFormatter(argparse.HelpFormatter):
    """Every program's help formatter: an option with a default other than None (and not a flag)
    gets `` (default: VALUE)`` appended to its help, unless its help already says
    ``%(default)s`` or ``(default: ...)`` in words (a default that is None is told in words)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if text == argparse.SUPPRESS or not action.option_strings or action.nargs == 0:
            return action.help
        if action.default is None or action.default is argparse.SUPPRESS:
            return action.help
        if "%(default)" in text or "(default:" in text:
            return action.help
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"


class _VersionAction(argparse._VersionAction):
    """argparse's ``version`` action with the version looked up when ``--version`` is given, not
    when the parser is built: otherwise every start of every program imports
    :mod:`importlib.metadata` (``rfm-server --help``: median 0.159 s of CPU with the lookup at
    build, 0.137 s without, 15 starts each in turn, bytecode cached)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        self.version = f"{parser.prog} {package_version()}"
        super().__call__(parser, namespace, values, option_string)


def add_version_arg(p: argparse.ArgumentParser) -> None:
    """``--version``: print ``PROG VERSION`` (:func:`package_version`) and exit 0."""
    p.add_argument("--version", action=_VersionAction,
                   help="print the program's version and exit")


class DeprecatedAlias(argparse.Action):
    """An old option name still accepted: stores into the new option's dest and prints one line
    saying which name to use."""

    def __init__(self, option_strings: list[str], dest: str, new: str = "", **kw: object) -> None:
        self.new = new
        super().__init__(option_strings, dest, **kw)  # type: ignore[arg-type]

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> None:
        print(f"{parser.prog}: {option_string} is deprecated, use {self.new} (same meaning)", file=sys.stderr)
        setattr(namespace, self.dest, values)


def default_frames_file() -> str | None:
    """The shipped example network (``deploy/frames/solar_system.toml``), if it can be found."""
    here = Path(__file__).resolve().parent
    for cand in (here.parent / "deploy" / "frames" / "solar_system.toml", here / "data" / "solar_system.toml"):
        if cand.is_file():
            return str(cand)
    return None


class _Parser(argparse.ArgumentParser):
    """An argument parser whose refusal is one line (no usage block), exit code 2."""

    def error(self, message: str) -> "NoReturn":  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``rfm-server`` command line (each option fills one :class:`~rfm_server.service.ServiceConfig` field)."""
    from rfm_server.logs import FORMATS

    p = _Parser(
        prog="rfm-server",
        description="The RFM server: one authoritative frame tree served over zenoh.",
        formatter_class=HelpFormatter,
    )
    add_version_arg(p)
    p.add_argument("--prefix", default="rfm", help="key expression prefix of the RFM network")
    p.add_argument("--mode", choices=["peer", "router", "client"], default=None,
                   help="zenoh mode (default: peer, or the --zenoh-config file's)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint to listen on, PROTOCOL/HOST:PORT, repeatable "
                        "(default: tcp/127.0.0.1:7447, or the --zenoh-config file's)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, PROTOCOL/HOST:PORT, repeatable "
                        "(default: none, or the --zenoh-config file's)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE.json5",
                   help="zenoh JSON5 configuration (see deploy/zenoh/); --mode/--listen/--connect override it "
                        "(default: none)")
    p.add_argument("--network", default=None, metavar="FILE.toml",
                   help="initial frame network, a TOML file ('none': an empty tree; default: "
                        "deploy/frames/solar_system.toml). With an existing --snapshot the snapshot wins and this "
                        "file is not applied (a log line says so); move the snapshot away to start from the "
                        "network file")
    p.add_argument("--frames", dest="network", action=DeprecatedAlias, new="--network", metavar="FILE.toml",
                   help=argparse.SUPPRESS)
    p.add_argument("--snapshot", default=None, metavar="FILE",
                   help="snapshot file: every acknowledged definition is written here first; reloaded at start. "
                        "Checksummed; the previous one is kept as FILE.prev. A damaged FILE stops the server "
                        "with a message saying how to recover, e.g. mv FILE.prev FILE (default: none, the tree "
                        "is not kept across restarts)")
    p.add_argument("--access", default=None, metavar="FILE.toml",
                   help=f"access policy: a [roles] table of identity = role ({', '.join(ROLES)}; see "
                        "rfm_server.access). Writes are then refused unless the key's owner has a role that "
                        "allows them, and rfm/access reports roles; needs --snapshot, so that frame names keep their owners "
                        "across restarts (default: none, everyone may do everything)")
    p.add_argument("--stale-policy", choices=["answer", "refuse"], default="answer",
                   help="queries through frames whose owner is gone: answer (flagged stale) or refuse")
    p.add_argument("--max-batch", type=_positive_int, default=codec.Limits.max_batch, metavar="N",
                   help="most states or samples in one message, and the largest array dimension")
    p.add_argument("--max-message-bytes", type=_positive_int, default=codec.Limits.max_message_bytes,
                   metavar="BYTES", help="largest message in bytes")
    p.add_argument("--max-samples", type=_positive_int, default=codec.Limits.max_samples, metavar="N",
                   help="samples a sampled frame holds: frames defined without max_samples get this cap, larger "
                        "ones are refused; at the cap the window slides (the oldest sample goes for each new "
                        "one), and the define reply's frame.motion.max_samples tells the owner")
    p.add_argument("--max-frames-per-client", type=_positive_int, default=codec.Limits.max_frames_per_client,
                   metavar="N", help="frames one client may own; more are refused with LimitExceededError")
    p.add_argument("--max-metadata-depth", type=_positive_int, default=codec.Limits.max_metadata_depth,
                   metavar="N", help="deepest nesting of a frame's metadata")
    p.add_argument("--max-metadata-bytes", type=_positive_int, default=codec.Limits.max_metadata_bytes,
                   metavar="BYTES", help="largest metadata of a frame, msgpack bytes")
    p.add_argument("--stale-expiry-s", type=_positive_float, default=None, metavar="SECONDS",
                   help="remove frames stale (owner gone) for this many seconds, with 'removed' events "
                        "(default: never; operators remove a stale frame with rfm admin remove-stale)")
    p.add_argument("--root", default="ssb", metavar="NAME", help="root frame of an empty tree")
    p.add_argument("--length-unit", default="AU", metavar="UNIT", help="root length unit of an empty tree")
    p.add_argument("--time-unit", default="s", metavar="UNIT", help="root time unit (query time) of an empty tree")
    p.add_argument("--server-id", default=None, metavar="ID", help="server instance id (default: random)")
    p.add_argument("--standby", action="store_true",
                   help="start as a standby: follow the primary's state (into --snapshot, if given), serve nothing "
                        "clients use, and take over when the primary's liveliness token goes (a server started "
                        "without it is a standby too when it finds a live primary)")
    p.add_argument("--replica-timeout-s", type=_positive_float, default=None, metavar="SECONDS",
                   help="how long a primary waits for a standby's confirmation of a change before acknowledging "
                        "writes without it (logged: standby_dropped; status replication.replicated false) "
                        "(default: 0.5)")
    p.add_argument("--update-coalesce-ms", type=_non_negative_float, default=2.0, metavar="MS",
                   help="while another session takes owners' updates directly (a direct mirror: client.listener("
                        "direct=True), as the monitor and display), take updates every MS (the first after a quiet "
                        "time gathers MS): the mirror applies an update before the server's work on it competes with "
                        "it for the CPU, and the server's events and acknowledgements come up to MS later; with no "
                        "such session, each is taken as it comes (default: 2; 0: never gather)")
    p.add_argument("--log-level", type=_log_level, default=None, metavar="LEVEL",
                   help=f"least severe log level written: {', '.join(_LEVELS)} (default: $RFM_LOG_LEVEL, else INFO)")
    p.add_argument("--log-format", choices=FORMATS, default=None,
                   help="log lines as text (one readable line per event: time, level, event, key=value) or "
                        "json (one object per line) (default: $RFM_LOG_FORMAT, else text when stderr is a "
                        "terminal and json otherwise)")
    return p


_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def _log_level(text: str) -> str:
    if text.upper() not in _LEVELS:
        raise argparse.ArgumentTypeError(f"unknown log level {text!r}; use one of {', '.join(_LEVELS)}")
    return text.upper()


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if n <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive integer")
    return n


def _number(text: str, unit: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of {unit}") from None


def _positive_float(text: str) -> float:
    x = _number(text, "seconds")
    if not (x > 0 and x < float("inf")):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive number of seconds")
    return x


def _non_negative_float(text: str) -> float:
    x = _number(text, "milliseconds")
    if not (x >= 0 and x <= 1000):
        raise argparse.ArgumentTypeError(f"{text!r} must be from 0 to 1000 milliseconds")
    return x


def main(argv: list[str] | None = None) -> int:
    """Run the daemon until SIGINT or SIGTERM.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        0 after a clean stop; 1 after a stop whose last snapshot could not be written (one
        ``shutdown_unsaved`` log line names what was not saved, where and why); 2 if the frames,
        snapshot or access policy file cannot be loaded (damaged, not a snapshot: the line says how to
        recover) or the session cannot be opened (a ``startup_failed`` log line says why).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.access is not None and args.snapshot is None:
        parser.error("--access needs --snapshot FILE: after a restart without a snapshot any writer could claim "
                     "the names of other owners' frames first")
    if args.log_level is None:
        try:
            args.log_level = _log_level(os.environ.get("RFM_LOG_LEVEL") or "INFO")
        except argparse.ArgumentTypeError as exc:
            parser.error(f"$RFM_LOG_LEVEL: {exc}")
    from rfm_server.service import RfmService, ServiceConfig, log, setup_logging
    from rfm_server.store import SnapshotError

    setup_logging(args.log_level, args.log_format)
    frames = args.network
    if frames in (None, "default"):
        frames = default_frames_file()
    elif frames in ("none", ""):
        frames = None
    cfg = ServiceConfig(
        prefix=args.prefix, mode=args.mode or ("peer" if not args.zenoh_config else None), listen=args.listen,
        connect=args.connect, zenoh_config=args.zenoh_config, frames=frames, snapshot=args.snapshot,
        stale_policy=args.stale_policy, access=args.access,
        limits=codec.Limits(max_batch=args.max_batch, max_message_bytes=args.max_message_bytes,
                            max_samples=args.max_samples, max_frames_per_client=args.max_frames_per_client,
                            max_metadata_depth=args.max_metadata_depth, max_metadata_bytes=args.max_metadata_bytes),
        stale_expiry_s=args.stale_expiry_s, server_id=args.server_id, root=args.root, length_unit=args.length_unit, time_unit=args.time_unit,
        standby=args.standby, update_coalesce_s=args.update_coalesce_ms / 1e3,
    )
    if args.replica_timeout_s is not None:
        cfg.replica_timeout_s = args.replica_timeout_s
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log("signal", signal=signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        service = RfmService(cfg)
    except (errors.FrameError, OSError, tomllib.TOMLDecodeError, SnapshotError) as exc:
        log("startup_failed", logging.ERROR, error=str(exc), kind=type(exc).__name__)
        return 2
    try:
        service.open()
    except Exception as exc:  # noqa: BLE001 -- zenoh.ZError and friends: report and exit non-zero
        log("startup_failed", logging.ERROR, error=str(exc), kind=type(exc).__name__)
        return 2
    try:
        service.wait(stop)
    finally:
        service.close()
    if service.unsaved:
        log("shutdown_unsaved", logging.ERROR, message=f"stopped, but {service.unsaved}")
        return 1
    log("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
