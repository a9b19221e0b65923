"""RFM: a Reference Frame Manager (Kalaver & Pritchett) as a pure core plus a zenoh service.

The core (:mod:`rfm_server.frames`, with :mod:`rfm_server.precision`, :mod:`rfm_server.dynamics`
and :mod:`rfm_server.protocol` built on it) imports no network code; :mod:`rfm_server.netconfig`,
:mod:`rfm_server.store` and :mod:`rfm_server.service` are the daemon around it.
Conventions are stated once in ``docs/design.md``: ``transform(target, source, t)`` maps
coordinates given in ``source`` into ``target``.
"""

from rfm_server.frames.errors import (
    AccessDeniedError,
    CycleError,
    DuplicateFrameError,
    ExtrapolationError,
    FrameError,
    FutureExtrapolationError,
    InternalError,
    InvalidDefinitionError,
    InvalidMessageError,
    InvalidNameError,
    LimitExceededError,
    NotConnectedError,
    NotOwnerError,
    NotPrimaryError,
    PastExtrapolationError,
    RequestTimeoutError,
    ServerUnavailableError,
    StaleFrameError,
    UnknownFrameError,
)
from rfm_server.frames.motion import (
    ComposedMotion,
    FixedMotion,
    FrameState,
    IntermediateMotion,
    KeplerMotion,
    Motion,
    SampledMotion,
    UniformMotion,
    motion_from_dict,
)
from rfm_server.frames.transforms import StateTransform
from rfm_server.frames.tree import Frame, FrameTree, validate_frame_name

__all__ = [
    "AccessDeniedError",
    "NotPrimaryError",
    "ComposedMotion",
    "CycleError",
    "DuplicateFrameError",
    "ExtrapolationError",
    "FixedMotion",
    "Frame",
    "FrameError",
    "FrameState",
    "FrameTree",
    "FutureExtrapolationError",
    "IntermediateMotion",
    "InternalError",
    "InvalidDefinitionError",
    "InvalidMessageError",
    "InvalidNameError",
    "KeplerMotion",
    "LimitExceededError",
    "Motion",
    "NotConnectedError",
    "NotOwnerError",
    "PastExtrapolationError",
    "RequestTimeoutError",
    "SampledMotion",
    "ServerUnavailableError",
    "StaleFrameError",
    "StateTransform",
    "UniformMotion",
    "UnknownFrameError",
    "motion_from_dict",
    "validate_frame_name",
]

__version__ = "0.1.0"
