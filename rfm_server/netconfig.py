"""The one builder of zenoh configurations, for the daemon and the clients alike.

Without a configuration file, multicast scouting is off and nothing listens beyond 127.0.0.1:
the embedded local default. With a file (``deploy/zenoh/*.json5``), its settings stand and only
the options given explicitly override them.
"""

from __future__ import annotations

import json
from typing import Iterable

import zenoh

__all__ = ["DEFAULT_ENDPOINT", "make_zenoh_config"]

#: where the embedded default server listens and clients connect
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def make_zenoh_config(
    mode: str | None = None,
    listen: Iterable[str] | None = None,
    connect: str | Iterable[str] | None = None,
    config_file: str | None = None,
    default_mode: str = "peer",
    default_listen: Iterable[str] | None = None,
    default_connect: Iterable[str] | None = None,
) -> zenoh.Config:
    """A zenoh config: from ``config_file`` if given, then the explicit options on top.

    Parameters
    ----------
    mode : ``"peer"``, ``"router"`` or ``"client"``, optional
        Overrides the file's mode; without a file, ``default_mode`` is used.
    listen, connect : locators, optional
        Override the file's endpoints. ``connect`` may be one locator string.
    config_file : path, optional
        A zenoh JSON5 configuration.
    default_listen, default_connect : locators, optional
        Used only without a file and when ``listen`` / ``connect`` are not given (``listen``
        only for a peer or router).

    Raises
    ------
    zenoh.ZError
        For an unreadable file or an unknown key.
    """
    if isinstance(connect, str):
        connect = [connect]
    if config_file:
        conf = zenoh.Config.from_file(config_file)
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        mode = mode or default_mode
        if listen is None and mode != "client" and default_listen is not None:
            listen = default_listen
        if connect is None and default_connect is not None:
            connect = default_connect
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf
