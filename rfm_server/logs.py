"""The server's log lines: JSON (one object a line, for programs) or text (one readable line a
line, for people), chosen by ``rfm-server --log-format`` (default: text when stderr is a terminal,
JSON otherwise, so pipes and files keep the machine format).

Both formats carry the same things: the time, the level, the event and its fields.

JSON::

    {"ts": 1797316201.123456, "level": "info", "logger": "rfm.server", "event": "ready", "prefix": "rfm"}

text (UTC time to the millisecond, level, event, ``key=value`` fields; a value with spaces,
quotes or ``=`` and every non-string value is written as JSON)::

    2026-12-15T08:30:01.123Z INFO    ready prefix=rfm endpoints=["tcp/127.0.0.1:7447"]

:func:`parse_line` reads either back (``clients.processes`` waits for the ``ready`` event this way).
"""

from __future__ import annotations

import json
import logging
import os
import re
import sys
import time
from typing import Any, TextIO

__all__ = ["FORMATS", "JsonFormatter", "TextFormatter", "default_format", "setup_logging", "parse_line", "log"]

_SERVER_LOG = logging.getLogger("rfm.server")


def log(event: str, level: int = logging.INFO, **fields: Any) -> None:
    """Log a structured event on the ``rfm.server`` logger (the server's and its replication's lines).

    Parameters
    ----------
    event : str
        What happened (the JSON line's ``event``).
    level : int
        A :mod:`logging` level.
    **fields
        Structured fields, each a JSON key of the line.
    """
    if _SERVER_LOG.isEnabledFor(level):
        _SERVER_LOG.log(level, event, extra={"fields": fields})

#: the values of ``--log-format``
FORMATS = ("text", "json")

_LEVELS = {"DEBUG": "debug", "INFO": "info", "WARNING": "warning", "ERROR": "error", "CRITICAL": "critical"}


def _fields(record: logging.LogRecord) -> dict[str, Any]:
    extra = getattr(record, "fields", None)
    return dict(extra) if extra else {}


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, logger, event and the record's structured fields."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": round(record.created, 6),
            "level": record.levelname.lower(),
            "logger": record.name,
            "event": record.getMessage(),
        }
        out.update(_fields(record))
        if record.exc_info:
            out["traceback"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


_BARE = re.compile(r"[^\s\"'=\\]+")


def _value(v: Any) -> str:
    if isinstance(v, str) and _BARE.fullmatch(v) and v not in ("true", "false", "null") and not _is_number(v):
        return v
    return json.dumps(v, default=str, ensure_ascii=False, separators=(",", ":"))


#: what Python's float() reads as a number (a bare value like it is quoted, so that it stays text)
_NUMBER = re.compile(r"[-+]?((\d[\d_]*\.?[\d_]*|\.\d[\d_]*)([eE][-+]?\d[\d_]*)?|inf(inity)?|nan)", re.IGNORECASE)


def _is_number(text: str) -> bool:
    return _NUMBER.fullmatch(text) is not None


class TextFormatter(logging.Formatter):
    """One readable line per event: ``<UTC time> <LEVEL> <event> key=value ...`` (a traceback, if
    any, on the lines after it, indented)."""

    def format(self, record: logging.LogRecord) -> str:
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
        ms = int(record.created * 1000) % 1000
        parts = [f"{stamp}.{ms:03d}Z", f"{record.levelname:<7}", record.getMessage()]
        if record.name != "rfm.server":
            parts.append(f"logger={_value(record.name)}")
        parts += [f"{k}={_value(v)}" for k, v in _fields(record).items()]
        line = " ".join(parts)
        if record.exc_info:
            line += "\n" + "\n".join("    " + t for t in self.formatException(record.exc_info).splitlines())
        return line


def default_format(stream: TextIO | None = None) -> str:
    """``$RFM_LOG_FORMAT`` if set to a known format, else ``text`` when ``stream`` (default stderr)
    is a terminal and ``json`` otherwise."""
    env = os.environ.get("RFM_LOG_FORMAT", "").strip().lower()
    if env in FORMATS:
        return env
    stream = sys.stderr if stream is None else stream
    try:
        return "text" if stream.isatty() else "json"
    except (AttributeError, ValueError):
        return "json"


def setup_logging(level: str = "INFO", fmt: str | None = None) -> None:
    """Send the ``rfm`` loggers' records to stderr at ``level`` (e.g. ``"INFO"``), as ``fmt``
    (``"text"`` or ``"json"``; default :func:`default_format`)."""
    fmt = fmt or default_format()
    if fmt not in FORMATS:
        raise ValueError(f"unknown log format {fmt!r}; use one of {', '.join(FORMATS)}")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(TextFormatter() if fmt == "text" else JsonFormatter())
    root = logging.getLogger("rfm")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False


_TEXT_LINE = re.compile(r"^(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z) +(DEBUG|INFO|WARNING|ERROR|CRITICAL) +(\S+)(.*)$")
_KEY = re.compile(r"\s+([^\s=\"]+)=")
_DECODER = json.JSONDecoder()


def parse_line(line: str) -> dict[str, Any] | None:
    """A server log line (either format) as the JSON format's dict (``ts``, ``level``,
    ``event``, fields), or None for any other line.

    >>> parse_line('2026-12-15T08:30:01.123Z INFO    ready prefix=rfm n=3')["n"]
    3
    """
    line = line.rstrip("\n")
    if line.startswith("{"):
        try:
            out = json.loads(line)
        except json.JSONDecodeError:
            return None
        return out if isinstance(out, dict) and isinstance(out.get("event"), str) else None
    m = _TEXT_LINE.match(line)
    if m is None:
        return None
    stamp, level, event, rest = m.groups()
    import calendar

    ts = calendar.timegm(time.strptime(stamp[:19], "%Y-%m-%dT%H:%M:%S")) + int(stamp[20:23]) / 1000
    out = {"ts": ts, "level": _LEVELS[level], "logger": "rfm.server", "event": event}
    pos = 0
    while True:
        k = _KEY.match(rest, pos)
        if k is None:
            break
        pos = k.end()
        if rest[pos:pos + 1] in ('"', "[", "{"):
            try:
                value, pos = _DECODER.raw_decode(rest, pos)
            except json.JSONDecodeError:
                value, pos = _bare(rest, pos)
        else:
            value, pos = _bare(rest, pos)
        out[k.group(1)] = value
    return out


def _bare(text: str, pos: int) -> tuple[Any, int]:
    end = pos
    while end < len(text) and not text[end].isspace():
        end += 1
    word = text[pos:end]
    if word in ("true", "false", "null") or _is_number(word):
        try:
            return json.loads(word), end
        except json.JSONDecodeError:
            pass
    return word, end
