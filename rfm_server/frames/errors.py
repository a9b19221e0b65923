"""The one error taxonomy of RFM, shared by the core, the server and the wire.

Every error has a stable integer ``code`` and a ``name``; on the wire an error travels as
``{"code": int, "name": str, "message": str}`` (``schemas/error_reply.json``, with ``field`` when one is known) and is rebuilt on the
client side as the same exception class by :func:`from_code`.

::

    FrameError (1)
    ├── UnknownFrameError (2)            a frame name that is not in the tree
    ├── NotConnectedError (3)            two frames with no path between them
    ├── ExtrapolationError (4)           a time outside a sampled frame's window
    │   ├── PastExtrapolationError (5)       ... before its first sample
    │   └── FutureExtrapolationError (6)     ... after its last sample
    ├── InvalidDefinitionError (7)       a frame definition or core argument that cannot be accepted
    │   ├── DuplicateFrameError (8)          the name is taken
    │   ├── CycleError (9)                   the parent would be the frame or a descendant
    │   └── InvalidNameError (10)            not usable as a zenoh key chunk
    ├── NotOwnerError (11)               an update or removal by a client that does not own it
    ├── InvalidMessageError (12)         a wire message that does not parse or validate
    ├── LimitExceededError (13)          a request beyond a configured size limit
    ├── StaleFrameError (14)             a frame whose owner is gone (server policy: refuse)
    ├── ServerUnavailableError (15)      no RFM server answered before the deadline
    │   ├── RequestTimeoutError (17)         a reply that did not come in time, or was not a reply
    │   └── NotPrimaryError (19)             a write to a deposed primary (the client knows a higher term)
    ├── InternalError (16)               a bug: the server could not answer
    └── AccessDeniedError (18)           a write by an identity or session that may not make it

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
    "AccessDeniedError",
    "NotPrimaryError",
    "from_code",
    "as_frame_error",
    "CODES",
]


CODES: dict[int, type["FrameError"]] = {}
"""Every error class by its wire code, filled as the classes are defined."""


class FrameError(Exception):
    """Base of every RFM error. ``code`` is stable and travels on the wire.

    A subclass states its code as a class keyword, ``class X(FrameError, code=N)``, which also
    enters it in :data:`CODES`.
    """

    code = 1

    def __init_subclass__(cls, code: int, **kw: Any):
        super().__init_subclass__(**kw)
        if code in CODES:
            raise TypeError(f"error code {code} of {cls.__name__} is taken by {CODES[code].__name__}")
        cls.code = code
        CODES[code] = cls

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


CODES[FrameError.code] = FrameError


class UnknownFrameError(FrameError, KeyError, code=2):
    """A frame name that is not in the tree."""

    def __str__(self) -> str:  # KeyError would quote the message
        return self.message


class NotConnectedError(FrameError, code=3):
    """Two frames with no path between them."""


class ExtrapolationError(FrameError, code=4):
    """A time outside a sampled frame's window."""


class PastExtrapolationError(ExtrapolationError, code=5):
    """A time before a sampled frame's first sample."""


class FutureExtrapolationError(ExtrapolationError, code=6):
    """A time after a sampled frame's last sample."""


class InvalidDefinitionError(FrameError, ValueError, code=7):
    """A frame definition, or an argument of a core call, that cannot be accepted."""


class DuplicateFrameError(InvalidDefinitionError, code=8):
    """A new frame whose name is taken."""


class CycleError(InvalidDefinitionError, code=9):
    """A definition frame that is the frame itself or one of its descendants."""


class InvalidNameError(InvalidDefinitionError, code=10):
    """A frame name that is not usable as a zenoh key chunk."""


class NotOwnerError(FrameError, code=11):
    """An update or removal by a client that does not own the frame."""


class InvalidMessageError(FrameError, ValueError, code=12):
    """A wire message that does not parse or validate (raised by the wire layer only)."""


class LimitExceededError(FrameError, code=13):
    """A request beyond a configured size limit."""


class StaleFrameError(FrameError, code=14):
    """A frame whose owner is gone (server policy: refuse)."""


class ServerUnavailableError(FrameError, code=15):
    """No RFM server answered before the deadline."""


class RequestTimeoutError(ServerUnavailableError, code=17):
    """A reply that did not come in time, or was not a reply."""


class InternalError(FrameError, code=16):
    """A bug: the server could not answer."""


class AccessDeniedError(FrameError, code=18):
    """A request the sender may not make: the key's owner is not the message's ``client_id``
    (field ``client_id``), the owner's role does not allow the action (``client_id``), another
    live session holds the client id (``session``), or an unscoped write key (``key``)."""


class NotPrimaryError(ServerUnavailableError, code=19):
    """A write naming a higher term (field ``term``) than the server's, which a standby may have
    taken over from: the write was not applied. The message names the live server of the higher
    term (this one steps down to it), or says that no server of that term is live (a partition,
    or a forged term: this one stays primary). Send it again to the current primary (the client
    library does)."""


def from_code(code: int, message: str, field: str | None = None) -> FrameError:
    """Rebuild the exception of a wire error ``{"code", "message"}``.

    An unknown code (a newer server) becomes a plain :class:`FrameError` whose message keeps
    the code, so nothing is lost.
    """
    try:
        cls = CODES.get(int(code))
    except (TypeError, ValueError, OverflowError):
        cls = None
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
