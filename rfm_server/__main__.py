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

from rfm_server.protocol import codec
from rfm_server.frames import errors

__all__ = ["main", "build_parser", "default_frames_file"]


def default_frames_file() -> str | None:
    """The shipped example network (``deploy/frames/solar_system.toml``), if it can be found."""
    here = Path(__file__).resolve().parent
    for cand in (here.parent / "deploy" / "frames" / "solar_system.toml", here / "data" / "solar_system.toml"):
        if cand.is_file():
            return str(cand)
    return None


def build_parser() -> argparse.ArgumentParser:
    """The ``rfm-server`` command line (each option fills one :class:`~rfm_server.service.ServiceConfig` field)."""
    p = argparse.ArgumentParser(
        prog="rfm-server",
        description="The RFM server: one authoritative frame tree served over zenoh.",
    )
    p.add_argument("--prefix", default="rfm", help="key expression prefix (default: rfm)")
    p.add_argument("--mode", choices=["peer", "router", "client"], default=None,
                   help="zenoh mode (default: peer, or the config file's)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint to listen on, repeatable (default: tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, repeatable")
    p.add_argument("--zenoh-config", default=None, metavar="FILE.json5",
                   help="zenoh JSON5 configuration (see deploy/); --mode/--listen/--connect override it")
    p.add_argument("--frames", default="default", metavar="FILE.toml",
                   help="initial frame network (default: deploy/frames/solar_system.toml; 'none': empty tree)")
    p.add_argument("--snapshot", default=None, metavar="FILE",
                   help="snapshot file: every acknowledged definition is written here first; reloaded at start")
    p.add_argument("--stale-policy", choices=["answer", "refuse"], default="answer",
                   help="queries through frames whose owner is gone: answer (flagged stale) or refuse")
    p.add_argument("--max-batch", type=int, default=codec.Limits.max_batch,
                   help="most states or samples in one message")
    p.add_argument("--max-message-bytes", type=int, default=codec.Limits.max_message_bytes)
    p.add_argument("--root", default="ssb", help="root frame of an empty tree")
    p.add_argument("--length-unit", default="AU", help="root length unit of an empty tree")
    p.add_argument("--time-unit", default="s", help="root time unit (query time) of an empty tree")
    p.add_argument("--server-id", default=None, help="server instance id (default: random)")
    p.add_argument("--log-level", default=os.environ.get("RFM_LOG_LEVEL", "INFO"))
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the daemon until SIGINT or SIGTERM.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        0 after a clean stop; 2 if the frames or snapshot file cannot be loaded or the session
        cannot be opened (a ``startup_failed`` log line says why).
    """
    args = build_parser().parse_args(argv)
    from rfm_server.service import RfmService, ServiceConfig, log, setup_logging

    setup_logging(args.log_level)
    frames = args.frames
    if frames == "default":
        frames = default_frames_file()
    elif frames in ("none", ""):
        frames = None
    cfg = ServiceConfig(
        prefix=args.prefix, mode=args.mode or ("peer" if not args.zenoh_config else None), listen=args.listen,
        connect=args.connect, zenoh_config=args.zenoh_config, frames=frames, snapshot=args.snapshot,
        stale_policy=args.stale_policy,
        limits=codec.Limits(max_batch=args.max_batch, max_message_bytes=args.max_message_bytes),
        server_id=args.server_id, root=args.root, length_unit=args.length_unit, time_unit=args.time_unit,
    )
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log("signal", signal=signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        service = RfmService(cfg)
    except (errors.FrameError, OSError, tomllib.TOMLDecodeError) as exc:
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
    log("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
