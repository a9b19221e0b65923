"""What a decoder makes of raw bytes, as one comparable value (fast and general paths agree)."""

from __future__ import annotations

from typing import Any

from rfm_server.frames import errors
from rfm_server.protocol import codec


def outcome(schema_set: Any, name: str, raw: bytes) -> tuple[Any, ...]:
    """``("ok", wire repr)`` of the decoded message, or ``("error", class name, field, message)``."""
    try:
        out = codec.decode(raw, name, schema_set=schema_set)
    except errors.FrameError as exc:
        return ("error", type(exc).__name__, exc.field, str(exc))
    return ("ok", repr(codec.to_wire(out)))
