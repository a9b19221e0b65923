"""Vehicle states from the network, for programs that transform them (monitor, display).

:class:`StateFeed` subscribes to every vehicle's state (``<prefix>/state/*``), optionally to
the monitors' errors (``<prefix>/error/*/*``), to client liveliness and to the server's, knowing
no vehicle in advance; zenoh callbacks only decode and queue, a worker thread takes the queue
(:meth:`StateFeed.pump`), so no query is ever made inside a callback. :class:`StateFrames`
answers the transforms of one state from the local mirror once the mirror holds the state's
frame as its publisher had it, and from the server otherwise; :class:`HeldStates` keeps, in
order, the states that cannot be answered yet (no server, a jump report not yet replayed) and
hands them over the moment they can; :class:`Presence` tells a vehicle that has gone from a
server that is unavailable.

Nothing is lost in an outage: states and errors are published with
:func:`declare_state_publisher` (zenoh's advanced publisher: a cache of the last
:data:`STATE_CACHE` messages and a heartbeat) and received with an advanced subscriber that
detects gaps and fetches the missed messages from the publisher's cache once the route is back
(a restart of the router the clients connect to included).

Every key names the identity that publishes on it, so that zenoh's access control can bind it to
a login (:mod:`rfm_server.access`, action ``publish``): a vehicle puts its states on
``<prefix>/state/<client_id>`` (one chunk), a monitor its errors on
``<prefix>/error/<monitor client_id>/<vehicle>``. The feed refuses a state whose ``client_id``
is not the key's owner chunk (counted in :attr:`StateFeed.malformed`, one warning line per
owner and claimed id), so a writer cannot speak for another vehicle even where nothing
authenticates.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Any, Callable

from collections import deque

import zenoh
import zenoh.ext as zext

from clients.lookup import FrameLookup, MirrorFirst
from rfm_server.frames import errors
from rfm_server.frames.tree import FrameTree
from rfm_server.protocol import codec

__all__ = ["StateFeed", "StateFrames", "HeldStates", "Presence", "mirror_holds_state_frame",
           "declare_state_publisher", "STATE_CACHE", "HEARTBEAT_S"]

Handler = Callable[[str, dict[str, Any]], None]
_LOG = logging.getLogger("rfm.client")
#: messages each state (or error) publisher keeps for subscribers that missed them: 10,000 is
#: more than 8 minutes at 20 states per second
STATE_CACHE = 10_000
#: period of the publishers' heartbeat (last sequence number), seconds: how soon a subscriber
#: notices that the last messages before a silence were missed
HEARTBEAT_S = 0.5


def declare_state_publisher(session: Any, key: str) -> Any:
    """A reliable, blocking publisher on ``key`` that keeps its last :data:`STATE_CACHE`
    messages for the subscribers of :class:`StateFeed` to recover what an outage lost (zenoh's
    ``AdvancedPublisher`` with a cache, a heartbeat every :data:`HEARTBEAT_S` and publisher
    detection). Plain subscribers receive its messages as usual. ``put`` and ``undeclare``."""
    return zext.declare_advanced_publisher(
        session, key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE,
        cache=zext.CacheConfig(STATE_CACHE), sample_miss_detection=zext.MissDetectionConfig(heartbeat=HEARTBEAT_S),
        publisher_detection=True)


def _recovering_subscriber(session: Any, key: str, callback: Callable[[Any], None]) -> Any:
    """An advanced subscriber on ``key``: gaps are detected (sequence numbers, heartbeats) and
    filled from the publishers' caches; publishers that appear later send their history."""
    return zext.declare_advanced_subscriber(
        session, key, callback, history=zext.HistoryConfig(detect_late_publishers=True, max_samples=STATE_CACHE),
        recovery=zext.RecoveryConfig(heartbeat=True), subscriber_detection=True)


class StateFeed:
    """Vehicle states (and errors, liveliness) from zenoh, queued for a worker thread.

    Parameters
    ----------
    session : zenoh.Session
        The session to subscribe with (not closed by the feed).
    prefix : str
        Key prefix of the RFM network.
    errors_too : bool
        Also queue the monitors' errors (``<prefix>/error/<monitor id>/<vehicle>``, subscribed as
        ``<prefix>/error/*/*``, kind ``"error"``).
    maxsize : int
        Queue bound (0: unbounded; a full queue blocks zenoh's network thread).

    Queued items are ``(kind, msg)``: ``"state"`` (``schemas/vehicle_state.json``), ``"error"``
    (``schemas/vehicle_error.json``), ``"alive"`` / ``"gone"`` (``{"client_id": ...}``),
    ``"server_up"`` / ``"server_down"`` (``{"server_id": ...}``). :attr:`server_up` is whether a
    server's liveliness token is seen now, :attr:`server_since` the monotonic time it changed.

    A state is published on ``<prefix>/state/<client_id>``: one whose message ``client_id`` is not
    the key's last chunk is not queued but counted in :attr:`malformed`, with one warning log
    line (logger ``rfm.client``) the first time each (key owner, claimed id) pair is seen.
    """

    def __init__(self, session: Any, prefix: str = "rfm", errors_too: bool = False, maxsize: int = 0):
        self.prefix = prefix
        self.queue: "queue.Queue[tuple[str, dict[str, Any]]]" = queue.Queue(maxsize)
        self.received = 0
        self.malformed = 0
        self.gone_clients: set[str] = set()
        self.servers: set[str] = set()
        self._warned: set[tuple[str, str]] = set()  # (key owner, claimed client id) pairs logged
        self.server_up = False
        self.server_since = time.monotonic()
        self._decls = [_recovering_subscriber(session, f"{prefix}/state/*", self._decoded("state", "vehicle_state"))]
        if errors_too:
            self._decls.append(_recovering_subscriber(session, f"{prefix}/error/*/*",
                                                      self._decoded("error", "vehicle_error")))
        self._decls.append(session.liveliness().declare_subscriber(f"{prefix}/alive/*", self._on_alive, history=True))
        self._decls.append(session.liveliness().declare_subscriber(f"{prefix}/server/*", self._on_server, history=True))

    def _decoded(self, kind: str, schema: str) -> Callable[[Any], None]:
        """A subscriber callback queueing ``(kind, message)`` for messages valid under ``schema``."""

        def on_sample(sample: Any) -> None:
            try:
                msg = codec.decode(sample.payload.to_bytes(), schema)
            except errors.FrameError:
                self.malformed += 1
                return
            if kind == "state":
                owner = str(sample.key_expr).rsplit("/", 1)[-1]
                if msg.get("client_id") != owner:
                    self._refuse_state(owner, msg.get("client_id"))
                    return
                self.received += 1
            self.queue.put((kind, msg))

        return on_sample

    def _refuse_state(self, owner: str, claimed: Any) -> None:
        """Count a state whose ``client_id`` is not its key's owner; one warning per pair."""
        self.malformed += 1
        pair = (owner, str(claimed))
        if pair not in self._warned and len(self._warned) < 1024:
            self._warned.add(pair)
            _LOG.warning("vehicle state on %s/state/%s claims client id %r: refused (a client publishes "
                         "states only on the key of its own client id)", self.prefix, owner, claimed)

    def _on_alive(self, sample: Any) -> None:
        cid = str(sample.key_expr)[len(self.prefix) + len("/alive/"):]
        if sample.kind == zenoh.SampleKind.DELETE:
            self.gone_clients.add(cid)
            self.queue.put(("gone", {"client_id": cid}))
        else:
            self.gone_clients.discard(cid)
            self.queue.put(("alive", {"client_id": cid}))

    def _on_server(self, sample: Any) -> None:
        sid = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.DELETE:
            self.servers.discard(sid)
        else:
            self.servers.add(sid)
        up = bool(self.servers)
        if up != self.server_up:
            self.server_up = up
            self.server_since = time.monotonic()
            self.queue.put(("server_up" if up else "server_down", {"server_id": sid}))

    def wake(self) -> None:
        """Make :meth:`pump` run its ``tick`` now (an item of kind ``"wake"``, handled as nothing)."""
        self.queue.put(("wake", {}))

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
        int(a) >= int(b) for a, b in zip(kv, im["jumps_velocity"])) and _covers(tree, name, msg)


def _covers(tree: FrameTree, name: str, msg: dict[str, Any]) -> bool:
    """Whether intermediate frame ``name`` of ``tree`` still holds the segment in force at the
    time of state ``msg``: mirrors keep a window of recent segments (the server's events carry
    the newest ones), so a mirror far ahead of an old state no longer has the segment that
    state was expressed in. Segment times are in the frame's parent's time unit; the state's
    ``t`` is tree time."""
    from rfm_server.frames.units import time_unit_s

    f = tree.frame(name)
    segs = getattr(f.motion, "_segs", None)
    if "t" not in msg or not segs:
        return True
    parent_unit = tree.frame(f.parent).time_unit if f.parent is not None else tree.time_unit
    t_parent = float(msg["t"]) * time_unit_s(tree.time_unit) / time_unit_s(parent_unit)
    return segs[0][0] <= t_parent * (1.0 + 1e-12)


def mirror_is_past_state_frame(tree: FrameTree, msg: dict[str, Any]) -> bool:
    """Whether ``tree`` has moved past the segment of intermediate-frame state ``msg`` for good
    (its window starts after the state's time): only the server can answer that state."""
    name = msg["frame"]
    im = msg.get("intermediate")
    if im is None or im.get("name") != name or name not in tree:
        return False
    return not _covers(tree, name, msg)


class HeldStates:
    """States whose transforms cannot be answered yet, kept in arrival order per vehicle.

    A state is handed to ``compute(msg, lookup)`` at once when the mirror holds its frame as the
    vehicle had it (:func:`mirror_holds_state_frame`); lookups then go to the mirror, the server
    answering only what the mirror lacks. Otherwise it is held, and so is every later state of
    the same vehicle, until :meth:`retry` can hand them over in order: when the mirror catches
    up (its events are a moment behind; after an outage, the vehicle replays its queued jump
    reports), or, with a server up for ``patience_s`` since the state was held, by the server.
    Nothing here waits. ``compute`` raising ``ServerUnavailableError`` (a server that went away
    under it) holds the state too.

    Parameters
    ----------
    frames : StateFrames
        Where lookups are answered.
    server_up : callable
        Whether a server is up now (:attr:`StateFeed.server_up`).
    patience_s : float
        Longest wait, with a server up, for the mirror to reach a held state's frame before
        the server answers it.
    server_since : callable
        When the server's availability last changed (:attr:`StateFeed.server_since`).
    max_held : int
        Most states held in all; past it the oldest are handed to the server (counted in
        :attr:`forced`).
    """

    def __init__(self, frames: "StateFrames", server_up: Callable[[], bool], patience_s: float = 10.0,
                 max_held: int = 200_000, server_since: Callable[[], float] = lambda: 0.0) -> None:
        self.frames = frames
        self.server_up = server_up
        self.server_since = server_since
        self.patience_s = patience_s
        self.max_held = max_held
        self.held: dict[str, deque[tuple[dict[str, Any], float, Callable[..., None]]]] = {}
        self.count = 0
        self.ever_held = 0
        self.forced = 0

    def __len__(self) -> int:
        return self.count

    def submit(self, msg: dict[str, Any], compute: Callable[[dict[str, Any], FrameLookup], None]) -> None:
        q = self.held.get(msg["vehicle"])
        if q or not self._try(msg, compute, None):
            self.held.setdefault(msg["vehicle"], deque()).append((msg, time.monotonic(), compute))
            self.count += 1
            self.ever_held += 1
            if self.count > self.max_held:
                self._force_oldest()

    def retry(self) -> int:
        """Hand over what can be, oldest first per vehicle; the number handed over."""
        done = 0
        for name, q in list(self.held.items()):
            while q:
                msg, since, compute = q[0]
                if not self._try(msg, compute, since):
                    break
                q.popleft()
                self.count -= 1
                done += 1
            if not q:
                del self.held[name]
        return done

    def wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the mirror to reach the frame of a held state (at the head
        of its vehicle's queue); whether it did."""
        heads = [q[0][0] for q in self.held.values() if q]
        if not heads:
            return True
        return self.frames.mirror.wait_for(lambda tree: any(mirror_holds_state_frame(tree, m) for m in heads), timeout_s)

    def drain(self, timeout_s: float) -> int:
        """Retry the held states until none is left or ``timeout_s`` has passed (a program's
        last step); the number still held."""
        deadline = time.monotonic() + timeout_s
        self.retry()
        while len(self) and time.monotonic() < deadline:
            self.wait(min(0.5, deadline - time.monotonic()))
            self.retry()
        return len(self)

    def _force_oldest(self) -> None:
        name = min(self.held, key=lambda n: self.held[n][0][1])
        msg, _, compute = self.held[name].popleft()
        self.count -= 1
        self.forced += 1
        try:
            compute(msg, self.frames.server)
        except errors.ServerUnavailableError:
            compute(msg, self.frames.mirror)  # no server: the mirror's answer, or the caller's error count

    def _try(self, msg: dict[str, Any], compute: Callable[[dict[str, Any], FrameLookup], None],
             since: float | None) -> bool:
        """Hand ``msg`` to ``compute`` if it can be answered now; never waits (a held state is
        tried again by :meth:`retry`, so one slow frame never stalls the others)."""
        mirror = self.frames.mirror
        if mirror.wait_for(lambda tree: mirror_holds_state_frame(tree, msg), 0.0):
            lookup: FrameLookup = self.frames.local
        elif not self.server_up():
            return False
        elif mirror.wait_for(lambda tree: mirror_is_past_state_frame(tree, msg), 0.0):
            lookup = self.frames.server  # the server keeps every segment; the mirror a recent window
            self.frames.server_answered += 1
        elif since is None or time.monotonic() - max(since, self.server_since()) < self.patience_s:
            return False  # the mirror is a moment behind, or a server is back and the vehicle replays its jumps
        else:
            lookup = self.frames.server
            self.frames.server_answered += 1
        try:
            compute(msg, lookup)
        except errors.ServerUnavailableError:
            return False
        return True


class Presence:
    """Whether a vehicle is stale, telling a vehicle that has gone from a server that is away.

    A client's liveliness token also disappears for everybody when the router between them
    restarts (the RFM server is often that router): a ``gone`` is only believed if a server is
    still up ``grace_s`` later. After an outage every client reconnects on its own schedule
    (zenoh retries with a growing period, up to 4 s by default) and then sends what it
    published meanwhile: for ``reconnect_s`` after a server is back, neither a missing token
    nor silence makes a vehicle stale. Silence means no state for ``stale_after_s``.
    """

    def __init__(self, feed: StateFeed, stale_after_s: float, grace_s: float = 1.0, reconnect_s: float = 8.0) -> None:
        self.feed = feed
        self.stale_after_s = stale_after_s
        self.grace_s = grace_s
        self.reconnect_s = reconnect_s
        self._gone: dict[str, float] = {}
        self._t0 = time.monotonic()

    def gone(self, client_id: str) -> None:
        self._gone[client_id] = time.monotonic()

    def alive(self, client_id: str) -> None:
        self._gone.pop(client_id, None)

    def verdict(self, client_id: str | None, last_wall: float) -> str | None:
        """Why the vehicle of ``client_id`` last heard of at ``last_wall`` is stale, or None."""
        now = time.monotonic()
        if not self.feed.server_up:
            return None  # server unavailable: not a statement about the vehicle
        back = self.feed.server_since
        # a server that came back (not the first one seen) leaves every client time to reconnect
        settling = back > self._t0 + 0.5 and now - back < self.reconnect_s
        t_gone = self._gone.get(client_id or "")
        if t_gone is not None and now - t_gone >= self.grace_s:
            if t_gone >= back:
                return "its client left"
            if not settling:
                return "its client left and did not come back after the server did"
        if settling:
            return None
        if now - last_wall > self.stale_after_s:
            return f"no state for {now - last_wall:.1f} s"
        return None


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
