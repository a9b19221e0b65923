"""The lookup interface shared by the server client and the local mirror.

:class:`FrameLookup` is what a caller needs to express states of one frame in another, in the
manner of tf2's ``BufferInterface``: :class:`~clients.client.RfmClient` answers it with a round
trip to the RFM server, :class:`~clients.mirror.TreeListener` from its local copy of the tree,
and :class:`MirrorFirst` from the mirror with the server as a fallback for what the mirror does
not hold yet. The three take the same arguments, return the same types and raise the same
errors, so a caller switches between them without edits.

Direction: ``lookup(target, source, t)`` is ``T_source2target``: it maps coordinates given in
``source`` into ``target``. Times are tree time (the root frame's time unit, float64); states are
in the source frame's units going in and in the target frame's units coming out.

>>> T = frames.lookup("sun", "probe", 0.0).transform             # doctest: +SKIP
>>> frames.transform("sun", "probe", 0.0, [[0.0, 0.0, 0.0]])     # doctest: +SKIP
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any

import numpy as np

from rfm_server.frames import errors
from rfm_server.frames.transforms import StateTransform

__all__ = ["FrameLookup", "TransformResult", "MirrorFirst", "states_order", "check_order", "owned_transform"]

_F64 = np.dtype(np.float64)


@dataclass(frozen=True)
class TransformResult:
    """The answer of :meth:`FrameLookup.lookup`.

    Attributes
    ----------
    transform : StateTransform
        ``T_source2target`` at the asked time, of the asked kinematic order: ``matrix`` of shape
        ``(3 order, 3 order)`` and ``offset`` of shape ``(3 order,)``, target units. Owned by the
        caller: never an object shared with the tree or another caller.
    path : list of str
        Frame names from ``source`` to ``target`` through their shared node.
    stale : list of str
        The frames of ``path`` whose owner has gone (answered from their last definition).
    topology_version : int or None
        The tree's topology counter when the answer was computed (None if unknown).
    """

    transform: StateTransform
    path: list[str]
    stale: list[str]
    topology_version: int | None = None


def states_order(states: Any) -> tuple[np.ndarray, int]:
    """``states`` as an array (float64 unless float32) and the kinematic order its width needs.

    Raises
    ------
    InvalidMessageError
        Not numbers, not finite, or the last axis not 3, 6 or 9 wide (field ``states``): what
        the server refuses.
    """
    try:
        x = states if type(states) is np.ndarray else np.asarray(states)
    except (TypeError, ValueError):  # a ragged list
        raise errors.InvalidMessageError("states must be a regular array of numbers", "states") from None
    if x.dtype.kind not in "biuf":
        raise errors.InvalidMessageError(f"states must be numbers, got dtype {x.dtype}", "states")
    if x.dtype is not _F64 and x.dtype != np.float32:
        x = x.astype(np.float64, copy=False)
    width = x.shape[-1] if x.ndim else 0
    if width not in (3, 6, 9) or x.ndim > 2:
        raise errors.InvalidMessageError(
            f"states must have shape (3|6|9,) or (n, 3|6|9), got shape {list(x.shape)}", "states")
    if not np.isfinite(x).all():
        raise errors.InvalidMessageError("states must be finite (no NaN or infinity)", "states")
    return x, width // 3


def check_order(order: Any) -> int:
    """``order`` as an int, or ``InvalidMessageError`` (field ``order``) unless it is 1, 2 or 3."""
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not 1 <= order <= 3:
        raise errors.InvalidMessageError(f"order must be 1, 2 or 3, got {order!r}", "order")
    return int(order)


def owned_transform(T: StateTransform) -> StateTransform:
    """A copy of ``T`` whose arrays nobody else holds."""
    return StateTransform(np.array(T.matrix, dtype=np.float64), np.array(T.offset, dtype=np.float64))


class FrameLookup(abc.ABC):
    """Transforms between any two frames of the RFM tree.

    Errors (all :class:`~rfm_server.frames.errors.FrameError`): ``UnknownFrameError`` (a name not
    in the tree), ``NotConnectedError`` (no path between the two frames),
    ``PastExtrapolationError`` / ``FutureExtrapolationError`` (``t`` outside a sampled frame's
    data), ``InvalidMessageError`` (bad arguments), ``StaleFrameError`` (a stale frame under the
    server's ``refuse`` policy); for the server client also ``ServerUnavailableError`` (no server
    answered) and ``RequestTimeoutError`` (the server did not answer in time).
    """

    @abc.abstractmethod
    def lookup(self, target: str, source: str, t: float, order: int = 2) -> TransformResult:
        """``T_source2target`` at time ``t``.

        Parameters
        ----------
        target, source : str
            Frame names: the result maps coordinates given in ``source`` into ``target``.
        t : float
            Tree time (root frame's time unit).
        order : int
            Kinematic order of the transform: 1 position, 2 + velocity, 3 + acceleration.

        Returns
        -------
        TransformResult
            ``transform`` (matrix ``(3 order, 3 order)``, offset ``(3 order,)``), ``path``,
            ``stale``, ``topology_version``.

        Raises
        ------
        FrameError
            See the class docstring.
        """

    @abc.abstractmethod
    def transform(self, target: str, source: str, t: float, states: Any, *, keep_dtype: bool = False) -> np.ndarray:
        """``states`` given in ``source``, expressed in ``target`` at time ``t``.

        Parameters
        ----------
        target, source : str
            Frame names.
        t : float
            Tree time (root frame's time unit).
        states : array_like, shape (3,), (6,), (9,) or (n, 3|6|9)
            Positions, + velocities, + accelerations, in ``source``'s units.
        keep_dtype : bool
            Keep float32 states float32 in the answer (computed in float64).

        Returns
        -------
        numpy.ndarray
            The same shape as ``states``, in ``target``'s units; a new array.

        Raises
        ------
        FrameError
            See the class docstring.
        """


class MirrorFirst(FrameLookup):
    """Lookups answered by the local mirror, with a server round trip only for what the mirror
    lacks: a frame it does not hold yet (``UnknownFrameError``) or samples it has not received
    yet (``FutureExtrapolationError``). Every other answer and error is the mirror's.

    Parameters
    ----------
    mirror : FrameLookup
        Usually a :class:`~clients.mirror.TreeListener`.
    server : FrameLookup
        Usually the :class:`~clients.client.RfmClient` the mirror follows.

    Attributes
    ----------
    fallbacks : int
        How many lookups the server answered.
    """

    _LACKS = (errors.UnknownFrameError, errors.FutureExtrapolationError)

    def __init__(self, mirror: FrameLookup, server: FrameLookup) -> None:
        self.mirror = mirror
        self.server = server
        self.fallbacks = 0

    def lookup(self, target: str, source: str, t: float, order: int = 2) -> TransformResult:
        try:
            return self.mirror.lookup(target, source, t, order)
        except self._LACKS:
            self.fallbacks += 1
            return self.server.lookup(target, source, t, order)

    def transform(self, target: str, source: str, t: float, states: Any, *, keep_dtype: bool = False) -> np.ndarray:
        try:
            return self.mirror.transform(target, source, t, states, keep_dtype=keep_dtype)
        except self._LACKS:
            self.fallbacks += 1
            return self.server.transform(target, source, t, states, keep_dtype=keep_dtype)
