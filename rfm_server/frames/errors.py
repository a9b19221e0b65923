"""The one error taxonomy of RFM, shared by the core, the server and the wire.

Every error has a stable integer ``code`` and a ``name``; on the wire an error travels as
``{"code": int, "name": str, "message": str}`` (``schemas/error.json``) and is rebuilt on the
client side as the same exception class by :func:`from_code`.

::

    FrameError (1)
    ├── UnknownFrameError (2)            a frame name that is not in the tree
    ├── NotConnectedError (3)            two frames with no path between them
    ├── ExtrapolationError (4)           a time outside a sampled frame's window
    │   ├── PastExtrapolationError (5)       ... before its first sample
    │   └── FutureExtrapolationError (6)     ... after its last sample
    ├── InvalidDefinitionError (7)       a frame definition that cannot be accepted
    │   ├── DuplicateFrameError (8)          the name is taken
    │   ├── CycleError (9)                   the parent would be the frame or a descendant
    │   └── InvalidNameError (10)            not usable as a zenoh key chunk
    ├── NotOwnerError (11)               an update or removal by a client that does not own it
    ├── InvalidMessageError (12)         a wire message that does not parse or validate
    ├── LimitExceededError (13)          a request beyond a configured size limit
    ├── StaleFrameError (14)             a frame whose owner is gone (server policy: refuse)
    ├── ServerUnavailableError (15)      no RFM server answered before the deadline
    │   └── RequestTimeoutError (17)         a reply that did not come in time, or was not a reply
    └── InternalError (16)               a bug: the server could not answer

Every error carries ``message`` and, where one field of a message or argument was wrong,
``field`` (a dotted path such as ``"frame.motion.position"``), given to the constructor and
carried on the wire.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "FrameError",
    "UnknownFrameError",
    "NotConnectedError",
    "ExtrapolationError",
    "PastExtrapolationError",
    "FutureExtrapolationError",
    "InvalidDefinitionError",
    "DuplicateFrameError",
    "CycleError",
    "InvalidNameError",
    "NotOwnerError",
    "InvalidMessageError",
    "LimitExceededError",
    "StaleFrameError",
    "ServerUnavailableError",
    "RequestTimeoutError",
    "InternalError",
    "from_code",
    "as_frame_error",
    "CODES",
]


class FrameError(Exception):
    """Base of every RFM error. ``code`` is stable and travels on the wire."""

    code = 1

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.message = message
        #: the message field or argument that was wrong (dotted path), or None
        self.field = field

    @property
    def name(self) -> str:
        return type(self).__name__

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"code": self.code, "name": self.name, "message": self.message}
        if self.field is not None:
            out["field"] = self.field
        return out


class UnknownFrameError(FrameError, KeyError):
    code = 2

    def __str__(self) -> str:  # KeyError would quote the message
        return self.message


class NotConnectedError(FrameError):
    code = 3


class ExtrapolationError(FrameError):
    code = 4


class PastExtrapolationError(ExtrapolationError):
    code = 5


class FutureExtrapolationError(ExtrapolationError):
    code = 6


class InvalidDefinitionError(FrameError, ValueError):
    code = 7


class DuplicateFrameError(InvalidDefinitionError):
    code = 8


class CycleError(InvalidDefinitionError):
    code = 9


class InvalidNameError(InvalidDefinitionError):
    code = 10


class NotOwnerError(FrameError):
    code = 11


class InvalidMessageError(FrameError, ValueError):
    code = 12


class LimitExceededError(FrameError):
    code = 13


class StaleFrameError(FrameError):
    code = 14


class ServerUnavailableError(FrameError):
    code = 15


class RequestTimeoutError(ServerUnavailableError):
    code = 17


class InternalError(FrameError):
    code = 16


CODES: dict[int, type[FrameError]] = {
    cls.code: cls
    for cls in (
        FrameError,
        UnknownFrameError,
        NotConnectedError,
        ExtrapolationError,
        PastExtrapolationError,
        FutureExtrapolationError,
        InvalidDefinitionError,
        DuplicateFrameError,
        CycleError,
        InvalidNameError,
        NotOwnerError,
        InvalidMessageError,
        LimitExceededError,
        StaleFrameError,
        ServerUnavailableError,
        RequestTimeoutError,
        InternalError,
    )
}


def from_code(code: int, message: str, field: str | None = None) -> FrameError:
    """Rebuild the exception of a wire error ``{"code", "message"}``.

    An unknown code (a newer server) becomes a plain :class:`FrameError` whose message keeps
    the code, so nothing is lost.
    """
    cls = CODES.get(int(code))
    if cls is None:
        return FrameError(f"[code {code}] {message}", field)
    return cls(message, field)


def as_frame_error(exc: BaseException, context: str) -> FrameError:
    """``exc`` itself if it is a :class:`FrameError`, else the one form every internal failure
    takes: an :class:`InternalError` naming ``context`` (what was being done), the exception's
    type and its text."""
    if isinstance(exc, FrameError):
        return exc
    return InternalError(f"{context}: {type(exc).__name__}: {exc}")
