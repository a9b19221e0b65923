"""Vehicle states from the network, for programs that transform them (monitor, display).

:class:`StateFeed` subscribes to every vehicle's state (``<prefix>/state/*``), optionally to
their errors (``<prefix>/error/*``), and to client liveliness, knowing no vehicle in advance;
zenoh callbacks only decode and queue, a worker thread takes the queue (:meth:`StateFeed.pump`),
so no query is ever made inside a callback. :class:`StateFrames` answers the transforms of one
state from the local mirror once the mirror holds the state's frame as its publisher had it,
and from the server otherwise.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any, Callable

import zenoh

from clients.lookup import FrameLookup, MirrorFirst
from rfm_server.frames import errors
from rfm_server.frames.tree import FrameTree
from rfm_server.protocol import codec

__all__ = ["StateFeed", "StateFrames", "mirror_holds_state_frame"]

Handler = Callable[[str, dict[str, Any]], None]


class StateFeed:
    """Vehicle states (and errors, liveliness) from zenoh, queued for a worker thread.

    Parameters
    ----------
    session : zenoh.Session
        The session to subscribe with (not closed by the feed).
    prefix : str
        Key prefix of the RFM network.
    errors_too : bool
        Also queue the monitor's errors (``<prefix>/error/*``, kind ``"error"``).
    maxsize : int
        Queue bound (0: unbounded; a full queue blocks zenoh's network thread).

    Queued items are ``(kind, msg)``: ``"state"`` (``schemas/vehicle_state.json``), ``"error"``
    (``schemas/vehicle_error.json``), ``"alive"`` / ``"gone"`` (``{"client_id": ...}``).
    """

    def __init__(self, session: Any, prefix: str = "rfm", errors_too: bool = False, maxsize: int = 0):
        self.prefix = prefix
        self.queue: "queue.Queue[tuple[str, dict[str, Any]]]" = queue.Queue(maxsize)
        self.received = 0
        self.malformed = 0
        self.gone_clients: set[str] = set()
        self._decls = [session.declare_subscriber(f"{prefix}/state/*", self._decoded("state", "vehicle_state"))]
        if errors_too:
            self._decls.append(session.declare_subscriber(f"{prefix}/error/*", self._decoded("error", "vehicle_error")))
        self._decls.append(session.liveliness().declare_subscriber(f"{prefix}/alive/*", self._on_alive, history=True))

    def _decoded(self, kind: str, schema: str) -> Callable[[Any], None]:
        """A subscriber callback queueing ``(kind, message)`` for messages valid under ``schema``."""

        def on_sample(sample: Any) -> None:
            try:
                msg = codec.decode(sample.payload.to_bytes(), schema)
            except errors.FrameError:
                self.malformed += 1
                return
            if kind == "state":
                self.received += 1
            self.queue.put((kind, msg))

        return on_sample

    def _on_alive(self, sample: Any) -> None:
        cid = str(sample.key_expr)[len(self.prefix) + len("/alive/"):]
        if sample.kind == zenoh.SampleKind.DELETE:
            self.gone_clients.add(cid)
            self.queue.put(("gone", {"client_id": cid}))
        else:
            self.gone_clients.discard(cid)
            self.queue.put(("alive", {"client_id": cid}))

    def close(self) -> None:
        """Undeclare the subscriptions (what is queued stays; see :meth:`drain`)."""
        for d in self._decls:
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._decls.clear()

    def pump(self, handle: Handler, stop: threading.Event, *, tick: Callable[[], None] | None = None,
             until: Callable[[], bool] | None = None, duration_s: float | None = None, tick_s: float = 0.1) -> None:
        """Hand queued items to ``handle(kind, msg)`` until ``stop`` is set, ``until()`` is true
        or ``duration_s`` wall seconds have passed; ``tick()`` runs after every item and at
        least every ``tick_s`` seconds (stale checks, tables)."""
        t0 = time.monotonic()
        while not stop.is_set():
            try:
                kind, msg = self.queue.get(timeout=tick_s)
                handle(kind, msg)
            except queue.Empty:
                pass
            if tick is not None:
                tick()
            if duration_s is not None and time.monotonic() - t0 >= duration_s:
                return
            if until is not None and until():
                return

    def drain(self, handle: Handler, timeout_s: float) -> None:
        """After :meth:`close`: hand what is still queued to ``handle(kind, msg)``, for at most
        ``timeout_s`` seconds (nothing received is dropped unless the deadline passes)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                kind, msg = self.queue.get_nowait()
            except queue.Empty:
                return
            handle(kind, msg)


def mirror_holds_state_frame(tree: FrameTree, msg: dict[str, Any]) -> bool:
    """Whether ``tree`` holds the frame of vehicle state ``msg`` as the vehicle had it when it
    published: the frame is there and, for an intermediate frame, its jump counters have
    reached those the state carries (a vehicle reports each jump before publishing)."""
    name = msg["frame"]
    if name not in tree:
        return False
    im = msg.get("intermediate")
    if im is None or im.get("name") != name:
        return True
    motion = tree.frame(name).motion
    kp, kv = getattr(motion, "jumps_position", None), getattr(motion, "jumps_velocity", None)
    if kp is None or kv is None:
        return False
    return all(int(a) >= int(b) for a, b in zip(kp, im["jumps_position"])) and all(
        int(a) >= int(b) for a, b in zip(kv, im["jumps_velocity"]))


class StateFrames:
    """Where the transforms of a vehicle state are answered: the local mirror, with a server
    round trip only for what the mirror lacks.

    :meth:`for_state` waits up to ``wait_s`` for the mirror to hold the state's frame as its
    publisher had it (:func:`mirror_holds_state_frame`), on the mirror's condition variable;
    then every lookup goes to a :class:`~clients.lookup.MirrorFirst` (the server answers frames
    and samples the mirror does not hold). If the mirror does not catch up in time, that state
    is answered by the server, and later states of the same frame version check the mirror
    without waiting again.

    Parameters
    ----------
    mirror : TreeListener
        The local mirror.
    server : FrameLookup
        The server client the mirror follows.
    wait_s : float
        Longest wait for the mirror per frame version, seconds.
    """

    def __init__(self, mirror: Any, server: FrameLookup, wait_s: float = 0.5) -> None:
        self.mirror = mirror
        self.server = server
        self.local = MirrorFirst(mirror, server)
        self.wait_s = wait_s
        self.server_answered = 0
        self._behind: dict[str, Any] = {}

    @staticmethod
    def _version(msg: dict[str, Any]) -> Any:
        im = msg.get("intermediate") or {}
        return tuple(im.get("jumps_position") or ()), tuple(im.get("jumps_velocity") or ())

    def for_state(self, msg: dict[str, Any]) -> FrameLookup:
        """The lookup to use for the transforms of state ``msg``."""
        name, version = msg["frame"], self._version(msg)
        behind = self._behind.get(name) == version
        if self.mirror.wait_for(lambda tree: mirror_holds_state_frame(tree, msg), 0.0 if behind else self.wait_s):
            self._behind.pop(name, None)
            return self.local
        self._behind[name] = version
        self.server_answered += 1
        return self.server

    @property
    def fallbacks(self) -> int:
        """Lookups the server answered (whole states plus single lookups the mirror lacked)."""
        return self.server_answered + self.local.fallbacks
