"""The protocol's rules, pure: one request in, one reply plus the frame events to publish out.

:class:`FrameService` holds everything the RFM server decides with: the
:class:`~rfm_server.frames.tree.FrameTree`, the
:class:`~rfm_server.protocol.intermediate.IntermediateFrameManager`, the server id, the event
sequence counter, the set of live clients, the stale policy, the limits, a clock and a snapshot
store. It imports no network code, opens no file and starts no thread; the daemon
(:mod:`rfm_server.service`) is a zenoh adapter around it, and the tests drive it in-process with
a fake clock and a memory store.

Every handler returns a :class:`Result`: the reply map (or the ``error_reply`` map when the
request is refused), the ``frame_definition`` events to publish on ``P/frames/<name>`` (``seq``
already assigned, in order), whether the snapshot was written before the reply, and the log
records the daemon writes. A :class:`~rfm_server.frames.errors.FrameError` raised by a rule is
the refusal; any other exception is mapped once by
:func:`~rfm_server.frames.errors.as_frame_error` to an ``InternalError``.

Event order. ``seq`` is assigned under :attr:`FrameService.lock`; a caller that publishes the
events of a request of a kind in :data:`EVENT_KINDS` (and of updates and liveliness changes)
holds that lock across the call and the publication, so publication order is ``seq`` order.
Read-only kinds return no events and may be called without it.

Persistence. A change of the tree's definitions (define, upsert, redefine, remove, remove_stale,
stale expiry, intermediate create and release) is one transaction: the frames it touches are
captured as they were, the change is applied, it is made durable through the store, and on
``OSError`` (or a refusal half-way) the captured frames are restored and the request is refused
with an ``InternalError`` naming the snapshot. A store with ``append`` (the file store) keeps a
journal: the change is one record of the frames it touched, so an acknowledgement costs in
proportion to the change, and the store says when a full snapshot (the compaction) is due. A
store with only ``save`` gets the whole snapshot each time. An intermediate frame's jump is
acknowledged by its reply, so it is durable first: one small journal record of the new segment.
Owners' sample and motion updates only mark the state :attr:`~FrameService.dirty`; the daemon
makes them durable in the background.
"""

from __future__ import annotations

import difflib
import hashlib
import logging
import math
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Protocol

import numpy as np

from rfm_server.access import READ_QUERIES, REQUEST_ACTIONS, ROLE_ACTIONS, Policy
from rfm_server.frames import errors
from rfm_server.frames.motion import IntermediateMotion, motion_from_dict
from rfm_server.frames.tree import FrameTree
from rfm_server.protocol import codec
from rfm_server.protocol.intermediate import (
    PUBLISHED_SEGMENTS,
    IntermediateFrameManager,
    frame_dict,
    handle_intermediate_request,
)
from rfm_server.protocol.kinematics import handle_kinematics_request

__all__ = [
    "FrameService",
    "Result",
    "RequestStats",
    "SnapshotStore",
    "MemoryStore",
    "REQUEST_KINDS",
    "READ_KINDS",
    "SCOPED_KINDS",
    "UNSCOPED_KINDS",
    "EVENT_KINDS",
    "SYNC_RING",
    "UNENFORCED_ACTIONS",
    "SERVICE_VERSION",
    "STALE_POLICIES",
    "ADMIN_OPS",
    "STATIC_KINDS",
    "UPDATE_WINDOW_S",
    "UPDATE_RECORD_MAX",
    "UpdateRecord",
    "is_static",
    "tree_from_snapshot",
    "apply_journal_record",
]

SERVICE_VERSION = "0.1.0"

#: the read-only query kinds, each served on ``P/<kind>`` to anyone (``rfm_server.access.READ_QUERIES``)
READ_KINDS: tuple[str, ...] = tuple(READ_QUERIES)
#: the write kinds, each served on ``P/<kind>/<client_id>``: the key names its owner, who must be
#: the message's ``client_id`` (``admin`` takes ``define_request`` messages with the ops of
#: :data:`ADMIN_OPS`)
SCOPED_KINDS = ("define", "intermediate", "admin")
#: the unscoped write keys ``P/<kind>`` still answered, with an ``AccessDeniedError`` naming the
#: scoped key to use
UNSCOPED_KINDS = ("define", "intermediate")
#: every request kind; each is decoded with the schema :data:`REQUEST_SCHEMAS` names
REQUEST_KINDS = SCOPED_KINDS + READ_KINDS
#: the schema of each request kind
REQUEST_SCHEMAS = {**{k: f"{k}_request" for k in REQUEST_KINDS}, "admin": "define_request"}
#: the request kinds whose handlers may return frame events
EVENT_KINDS = frozenset({"define", "intermediate", "admin"})
#: events whose fingerprint the server keeps for ``P/sync`` (the newest ones)
SYNC_RING = 4096
#: removed frame names whose last event seq the server keeps for the events' ``prev`` (the
#: newest removals; a name defined again after its entry went starts a chain at ``prev`` 0, which
#: a partial mirror that held it sees as a break and answers with a refetch of that frame)
REMOVED_CHAINS = 65_536
#: what everyone may do on a server without an access policy: every action but the server's own
UNENFORCED_ACTIONS = tuple(sorted(frozenset().union(*ROLE_ACTIONS.values()) - {"serve"}))
STALE_POLICIES = ("answer", "refuse")
#: the operators' ops of ``define_request``, served on ``P/admin/<client_id>`` (action ``admin``)
ADMIN_OPS = ("remove_stale", "define_static", "remove_static")
#: the motion kinds of a static frame (op ``define_static``): one that needs nobody to publish it
STATIC_KINDS = ("fixed",)
#: the metadata key marking a static frame (``{"static": true, "by": <client id>}``); the
#: server's own frames (owner None) without it are the configuration's
STATIC_MARK = "rfm"
#: seconds of owners' updates over which a frame's rate and delays are given (status ``updates``)
UPDATE_WINDOW_S = 10.0
#: most updates kept per frame for its rate and delays (the newest ones): a status with updates
#: copies them under the lock (1,000 frames x 256: about 12 ms on 2 cores, 40 ms for the whole reply)
UPDATE_RECORD_MAX = 256
#: farthest an update's ``sent`` (the owner's wall clock) may be from the server's wall clock,
#: seconds, either way: an update whose ``sent`` is farther is refused (InvalidMessageError,
#: field ``sent``; the client library then sends its updates without ``sent``), so the
#: owner->server delays of the status reply and of the events stay measurements
SENT_SKEW_MAX_S = 3600.0


def is_static(frame: Any) -> bool:
    """Whether ``frame`` (a :class:`~rfm_server.frames.tree.Frame`) is a static frame an operator
    defined (op ``define_static``): owned by the server, marked in its metadata."""
    mark = frame.metadata.get(STATIC_MARK) if frame.owner is None and frame.metadata else None
    return isinstance(mark, dict) and mark.get("static") is True


class UpdateRecord:
    """The owners' updates of one frame as the server received them: a total, the newest receive
    time and owner->server delay, and the newest :data:`UPDATE_RECORD_MAX` (receive time, delay)
    pairs for the rate and delay percentiles over :data:`UPDATE_WINDOW_S` (delay None: the update
    carried no ``sent``). Appended under :attr:`FrameService.lock`."""

    __slots__ = ("updates", "recent")

    def __init__(self) -> None:
        self.updates = 0
        self.recent: deque[tuple[float, float | None]] = deque(maxlen=UPDATE_RECORD_MAX)

    def add(self, received: float, delay: float | None) -> None:
        """One update received at ``received`` (server wall seconds), ``delay`` after it was sent."""
        self.updates += 1
        self.recent.append((received, delay))

    def snapshot(self) -> tuple[int, float, float | None, list[tuple[float, float | None]]]:
        """A copy of the record (taken under the lock; :meth:`summarise` it outside): the total,
        the newest receive time and delay (those of the newest pair), the recent pairs."""
        last_received, last_delay = self.recent[-1] if self.recent else (0.0, None)
        return self.updates, last_received, last_delay, list(self.recent)

    def summary(self, now: float, window_s: float = UPDATE_WINDOW_S) -> dict[str, Any]:
        """:meth:`summarise` of this record now."""
        return self.summarise(self.snapshot(), now, window_s)

    @staticmethod
    def summarise(snap: tuple[int, float, float | None, list[tuple[float, float | None]]], now: float,
                  window_s: float = UPDATE_WINDOW_S) -> dict[str, Any]:
        """The ``frame_updates`` entry of the status reply from a :meth:`snapshot`: totals, and
        over the updates received in ``[now - window_s, now]``: their count, rate ((n - 1) /
        span, None for n < 2) and owner->server delay p50 and max (None: none carried ``sent``)."""
        updates, last_received, last_delay, recent = snap
        lo = now - window_s
        times, delays = [], []
        for t, d in reversed(recent):
            if t < lo:
                break
            times.append(t)
            if d is not None:
                delays.append(d)
        span = times[0] - times[-1] if len(times) >= 2 else 0.0
        out: dict[str, Any] = {"updates": updates, "last_received": last_received, "recent": len(times),
                               "rate_hz": (len(times) - 1) / span if span > 0 else None,
                               "delay_s": last_delay, "delay_p50_s": None, "delay_max_s": None}
        if delays:
            delays.sort()
            k = len(delays)
            out["delay_p50_s"] = float(delays[k // 2] if k % 2 else 0.5 * (delays[k // 2 - 1] + delays[k // 2]))
            out["delay_max_s"] = float(delays[-1])
        return out


class SnapshotStore(Protocol):
    """Where the snapshot goes: ``save(data)`` writes the whole map or raises ``OSError``.

    ``where`` (optional) names the place for messages and the status reply, e.g. a path.
    A journaling store also has ``append(record)`` (one change, durable on return, or
    ``OSError``) and ``compaction_due()`` (True when the next write should be a full ``save``,
    after which the journal restarts).
    """

    def save(self, data: dict[str, Any]) -> None: ...


def apply_journal_record(tree: FrameTree, rec: dict[str, Any]) -> None:
    """Replay one journal record on ``tree``: each named subtree put back as recorded (a
    record holds absolute states, so replaying it again changes nothing).

    Raises
    ------
    FrameError
        A record whose frames cannot be put in the tree.
    KeyError, TypeError, ValueError
        A record that is not shaped like one (the caller names the file and record).
    """
    for n, dicts in rec["frames"].items():
        if n in tree:
            tree.remove(n, recursive=True)
        for d in dicts or ():
            tree.add_from_dict(d)
            tree.set_stale(d["name"], bool(d.get("stale")))

    def arr(x: Any) -> Any:
        return codec.array_from_wire(x, "samples") if isinstance(x, dict) else x

    for n, batches in rec.get("samples", {}).items():
        for b in batches:
            tree.add_samples(n, arr(b["t"]), arr(b["position"]), arr(b.get("velocity")), arr(b.get("orientation")),
                             arr(b.get("angular_velocity")))
    for n, segs in rec.get("jumps", {}).items():
        motion = tree.frame(n).motion
        for s in segs:  # a segment already there (the record replayed again) is not added twice
            motion.append(s["t"], s["epoch"], s["position"], s["velocity"])  # type: ignore[union-attr]
            motion.jumps_position = np.asarray(s["jumps_position"], dtype=np.int64)  # type: ignore[union-attr]
            motion.jumps_velocity = np.asarray(s["jumps_velocity"], dtype=np.int64)  # type: ignore[union-attr]


class MemoryStore:
    """A snapshot store in memory: ``saved`` holds every map saved, the last one last."""

    where = "<memory>"

    def __init__(self) -> None:
        self.saved: list[dict[str, Any]] = []

    @property
    def last(self) -> dict[str, Any] | None:
        """The newest snapshot saved, or None."""
        return self.saved[-1] if self.saved else None

    def save(self, data: dict[str, Any]) -> None:
        """Keep ``data`` (a snapshot map)."""
        self.saved.append(data)


@dataclass
class Result:
    """What one handler decided.

    Attributes
    ----------
    reply : dict or None
        The reply map; the ``error_reply`` map when ``error`` is set; None for an accepted
        update or liveliness change (no reply channel).
    events : list of dict
        ``frame_definition`` maps to publish, each on ``P/frames/<event["name"]>``, in order.
    error : FrameError or None
        The refusal, if the request was refused.
    request : dict or None
        The decoded request (None if it did not decode), for the log.
    persisted : bool
        The snapshot was written before this reply.
    dirty : bool
        The tree changed without a snapshot being written (motion updates, jumps).
    refused_to : str or None
        For a refused update: the client to send the ``error_reply`` to (``P/refused/<id>``):
        the key's owner chunk; for a key without a frame chunk (``P/update/<chunk>``) that chunk
        if it is a client id, else None (the log only). Never a client id read from the payload.
    counted : bool
        For an update: whether it counts in its client's acknowledgement counts (``P/ack/<id>``);
        False for a key without a frame chunk, which names no client's update.
    count : int
        For an update: how many updates it counts for (1; a batch refused as a whole counts
        every entry it holds).
    replies : list of (str, dict)
        For the late-joiners' frames query: ``(frame name, frame_definition)`` per match.
    log : list of (int, str, dict)
        ``(level, event, fields)`` records for the daemon's log.
    """

    reply: dict[str, Any] | None = None
    events: list[dict[str, Any]] = field(default_factory=list)
    error: errors.FrameError | None = None
    request: dict[str, Any] | None = None
    persisted: bool = False
    dirty: bool = False
    refused_to: str | None = None
    counted: bool = True
    #: for an update: how many updates it stands for in the acknowledgement counts (a batch
    #: refused as a whole: all of its entries)
    count: int = 1
    replies: list[tuple[str, dict[str, Any]]] = field(default_factory=list)
    log: list[tuple[int, str, dict[str, Any]]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True if the request was accepted."""
        return self.error is None


class RequestStats:
    """Counters and latencies of the requests served (``status_reply``'s figures).

    Parameters
    ----------
    window : int
        Latencies kept per request kind (the newest ones).
    """

    def __init__(self, window: int = 4096) -> None:
        self.requests: dict[str, int] = {}
        self.errors: dict[str, int] = {}
        self.latency: dict[str, deque[float]] = {}
        self.updates_applied = 0
        self.window = window
        self.lock = threading.Lock()

    def served(self, kind: str, dt_us: float) -> None:
        """Count one request of ``kind`` answered in ``dt_us`` microseconds."""
        with self.lock:
            self.requests[kind] = self.requests.get(kind, 0) + 1
            q = self.latency.get(kind)
            if q is None:
                q = self.latency[kind] = deque(maxlen=self.window)
            q.append(dt_us)

    def error(self, name: str) -> None:
        """Count one refusal with the error class ``name``."""
        with self.lock:
            self.errors[name] = self.errors.get(name, 0) + 1

    def counts(self) -> tuple[dict[str, int], dict[str, int]]:
        """Copies of (requests served by kind, errors by class name)."""
        with self.lock:
            return dict(self.requests), dict(self.errors)

    def percentiles(self) -> dict[str, dict[str, float]]:
        """p50, p90, p99, max and count of the kept latencies (microseconds), by kind."""
        with self.lock:
            items = [(k, np.asarray(v)) for k, v in self.latency.items() if v]
        out = {}
        for k, a in items:
            p50, p90, p99 = np.percentile(a, [50, 90, 99])
            out[k] = {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(a.max()),
                      "n": float(a.size)}
        return out


def tree_from_snapshot(data: dict[str, Any]) -> FrameTree:
    """The tree of a snapshot map (as written by :meth:`FrameService.snapshot_data`), stale
    flags included.

    Raises
    ------
    FrameError
        A snapshot whose frames cannot be rebuilt (unknown parents, invalid motions).
    """
    try:
        root, frames = data["root"], data["frames"]
    except (KeyError, TypeError):
        raise errors.InvalidMessageError("the snapshot has no 'root' and 'frames'", "<snapshot>") from None
    tree = FrameTree.from_dicts(root, frames)
    for d in frames:
        if d.get("stale"):
            tree.set_stale(d["name"], True)
    return tree


def _same_definition(tree: FrameTree, name: str, fd: dict[str, Any]) -> bool:
    """True if the ``frame`` map ``fd`` describes frame ``name`` exactly as it is defined."""
    f = tree.frame(name)
    if f.parent != fd.get("parent"):
        return False
    par = tree.frame(f.parent) if f.parent is not None else None
    lu = fd.get("length_unit") or (par.length_unit if par else f.length_unit)
    tu = fd.get("time_unit") or (par.time_unit if par else f.time_unit)
    if (lu, tu) != (f.length_unit, f.time_unit):
        return False
    if (fd.get("metadata") or {}) != f.metadata:
        return False
    try:
        return f.motion == motion_from_dict(fd["motion"])
    except errors.FrameError:
        return False


class FrameService:
    """The RFM server's state and rules, without the network.

    Parameters
    ----------
    tree : FrameTree
        The authoritative tree (this object owns it from now on).
    server_id : str
        This server instance's id (carried by every event).
    prefix : str
        The key-expression prefix (only for messages naming keys, e.g. ``P/update/<name>``).
    stale_policy : {"answer", "refuse"}
        Queries through stale frames: answered and flagged, or refused with ``StaleFrameError``.
    limits : codec.Limits
        Message size limits applied when decoding.
    clock : callable
        Wall-clock seconds (``time.time`` by default); tests pass a fake one.
    store : SnapshotStore or None
        Where snapshots go; None: nothing is persisted (``persisted`` is false in replies).
    stale_expiry_s : float or None
        A frame stale for this long (seconds of ``clock``) is removed by :meth:`expire_stale`
        (``removed`` events, persisted); None: stale frames stay until their owner comes back
        or an operator removes them (op ``remove_stale`` on ``P/admin/<id>``).
    policy : rfm_server.access.Policy or None
        The access policy (``rfm-server --access``): a write's key owner must have a role that
        allows the kind's action (:data:`rfm_server.access.REQUEST_ACTIONS`). None: everyone may
        do everything (the embedded default).

    Who may write. A write (define, intermediate, admin request, update) arrives on a key that
    names its owner; the handlers refuse with
    :class:`~rfm_server.frames.errors.AccessDeniedError`, the frames unchanged:

    - an unscoped key (``P/define``, ``P/intermediate``, ``P/update/<name>``): field ``key``, the
      message naming the scoped key to use;
    - a key owner that is not the message's ``client_id`` (field ``client_id``);
    - with a policy, a key owner whose role does not allow the action (field ``client_id``);
    - a client id bound to another session (field ``session``): the first write carrying a
      ``session`` while the client's liveliness token is up binds ``client_id -> session``; while
      the binding stands (until :meth:`client_down`), a write for that id with another session or
      none is refused. After a restart the bindings are rebuilt from the first writes.

    Raises
    ------
    InvalidMessageError
        An unknown stale policy (field ``stale_policy``), a stale expiry that is not a positive
        number (``stale_expiry_s``).
    """

    def __init__(self, tree: FrameTree, server_id: str, *, prefix: str = "rfm", stale_policy: str = "answer",
                 limits: codec.Limits | None = None, clock: Callable[[], float] = time.time,
                 store: SnapshotStore | None = None, stale_expiry_s: float | None = None,
                 policy: Policy | None = None) -> None:
        if stale_policy not in STALE_POLICIES:
            raise errors.InvalidMessageError(
                f"stale_policy must be 'answer' or 'refuse', got {stale_policy!r}", "stale_policy")
        if stale_expiry_s is not None and not (isinstance(stale_expiry_s, (int, float))
                                               and math.isfinite(stale_expiry_s) and stale_expiry_s > 0):
            raise errors.InvalidMessageError(
                f"stale_expiry_s must be a positive number of seconds, got {stale_expiry_s!r}", "stale_expiry_s")
        self.tree = tree
        self.server_id = server_id
        self.stale_expiry_s = stale_expiry_s
        #: when each stale frame became stale (``clock`` seconds)
        self.stale_since: dict[str, float] = {}
        self.prefix = prefix.rstrip("/")
        self.stale_policy = stale_policy
        self.limits = limits if limits is not None else codec.Limits()
        self.clock = clock
        self.store = store
        self.intermediate = IntermediateFrameManager(tree)
        self.policy = policy
        #: live client id -> the session bound to it (see "Who may write")
        self.sessions: dict[str, str] = {}
        #: ``seq % SYNC_RING`` -> (seq, blake2b-8 digest of the bytes published for it)
        self._published: list[tuple[int, bytes] | None] = [None] * SYNC_RING
        self._update_base = f"{self.prefix}/update/"
        self._batch_base = f"{self.prefix}/updates/"
        self.stats = RequestStats()
        #: frame name -> the owners' updates received for it (:class:`UpdateRecord`)
        self.update_records: dict[str, UpdateRecord] = {}
        self.started_s = clock()
        #: held across a handler call and the publication of its events (seq order)
        self.lock = threading.RLock()
        self.alive: set[str] = set()
        self.seq = 0
        #: frame name -> the seq of the last event published for a frame of that name (the
        #: events' ``prev``, the snapshots' ``last``); kept after a removal for the newest
        #: :data:`REMOVED_CHAINS` removed names (:attr:`_removed_chains`, oldest first)
        self.frame_seq: dict[str, int] = {}
        self._removed_chains: dict[str, None] = {}
        #: the tree changed since the last snapshot
        self.dirty = False
        #: the frames changed since the last snapshot (for the message when it cannot be saved)
        self.unsaved: set[str] = set()
        #: sample batches applied since the last write, per frame not in :attr:`unsaved` (a
        #: journal records these instead of the whole frame)
        self.pending_samples: dict[str, list[dict[str, Any]]] = {}
        self._pending_rows: dict[str, int] = {}
        self.saved_at_s: float | None = None
        #: the number of the last journal record written or replayed (journaling stores only)
        self.journal_seq = 0
        #: the primary's term (stored with the snapshot; grows by one at each takeover), carried
        #: by replies and events; a write naming a higher one is refused (``NotPrimaryError``)
        self.term = 0
        #: ``replica(record)``, called under :attr:`lock` with every change of the state as it is
        #: made (a record shaped like a journal record: absolute frame states, sample batches), in
        #: order; the daemon publishes them to its standbys. None: not replicated
        self.replica: Callable[[dict[str, Any]], None] | None = None
        #: a standby may hold this state (the daemon handed it over, or took it over): a write
        #: naming a higher term is then refused (``NotPrimaryError``); otherwise its term is taken
        self.deposable = False
        #: the other live primaries' terms (server id -> term), from their ``P/term/<term>/<id>``
        #: tokens, kept by the daemon: named in the refusal of a write of a higher term. A
        #: client's term never makes this server step down (a token of a higher term does)
        self.live_terms: dict[str, int] = {}
        self._counts: dict[Any, int] = {}
        self._counts_key: tuple[int, int] | None = None
        self._cap_samples()
        self._handlers: dict[str, Callable[[dict[str, Any]], Result]] = {
            "define": self.define, "transform": self.transform, "path": self.path, "list": self.list_frames,
            "status": self.status, "intermediate": self.intermediate_request, "kinematics": self.kinematics,
            "access": self.access, "sync": self.sync, "admin": self.admin,
        }

    # ------------------------------------------------------------------ entry points
    #: most updates queued by the adapter (``P/ack/<client_id>`` acknowledges them); None: no queue
    update_queue: int | None = None

    def request(self, kind: str, payload: bytes | None, owner: str | None = None) -> Result:
        """Decode ``payload`` as the request of ``kind`` (:data:`REQUEST_SCHEMAS`) and answer it
        (:meth:`handle`).

        Parameters
        ----------
        kind : str
            One of :data:`REQUEST_KINDS`.
        payload : bytes or None
            The query's msgpack payload; empty or None is a bare ``{"v": 1}``.
        owner : str or None
            For a write kind (:data:`SCOPED_KINDS`), the owner chunk of the key it came on
            (``P/<kind>/<owner>``); None: the unscoped key ``P/<kind>``, refused. Ignored for
            the read kinds.

        Returns
        -------
        Result
            The reply, or the ``error_reply`` of an undecodable, invalid or refused request.
        """
        if kind not in self._handlers:
            return self._unknown_kind(kind, None)
        if kind in SCOPED_KINDS and owner is None:
            return self._refused(kind, self._unscoped(kind, payload), None)
        try:
            msg = codec.decode(payload, REQUEST_SCHEMAS[kind], self.limits)
        except Exception as exc:  # noqa: BLE001 -- every failure becomes the one error reply
            return self._refused(kind, exc, None)
        return self.handle(kind, msg, owner)

    def handle(self, kind: str, msg: dict[str, Any], owner: str | None = None) -> Result:
        """Answer one decoded, schema-validated request of ``kind``; a write kind is first
        checked against its key's ``owner`` (see "Who may write" in the class docstring).

        Returns
        -------
        Result
            The reply and events; a refusal is a result with ``error`` and the ``error_reply``
            map (never an exception).
        """
        fn = self._handlers.get(kind)
        if fn is None:
            return self._unknown_kind(kind, msg)
        try:
            bound = adopted = None
            if kind in SCOPED_KINDS:
                if owner is None:
                    raise self._unscoped(kind, msg)
                known = msg.get("term")
                if known is not None and known > self.term:
                    if self.deposable:
                        raise self._not_primary(known)
                    # nobody can have taken over from a server that never handed its state to a
                    # standby: the client's term is an earlier life's (a snapshot lost): adopted
                    adopted = (logging.WARNING, "term_adopted", {
                        "client_id": owner, "term": known, "was": self.term,
                        "message": "a client knows a higher term and no standby ever held this server's state: "
                                   "its term is taken"})
                    self.term = known
                bound = self._authorize(kind, owner, msg)
            result = fn(msg)
        except Exception as exc:  # noqa: BLE001 -- every failure becomes the one error reply
            return self._refused(kind, exc, msg)
        result.request = msg
        if bound is not None:
            result.log.append(bound)
        if adopted is not None:
            result.log.append(adopted)
        return result

    def _not_primary(self, known: int) -> errors.NotPrimaryError:
        """The refusal of a write naming ``known``, a term above this server's (a deposable one)."""
        live = dict(self.live_terms)
        higher = max(((t, sid) for sid, t in live.items() if (t, sid) > (self.term, self.server_id)), default=None)
        if higher is not None:
            return errors.NotPrimaryError(
                f"this server ({self.server_id}, term {self.term}) is not the primary: server {higher[1]} of term "
                f"{higher[0]} is live, and this one steps down to standby. The write was not applied", "term")
        return errors.NotPrimaryError(
            f"the write names term {known}, but no server of term {known} is live: this server "
            f"({self.server_id}) is the primary of term {self.term}, the highest live term it sees (a partition "
            "may hide the server of the higher term; a client's term does not depose a primary). The write was "
            "not applied", "term")

    # ------------------------------------------------------------------ who may write
    def _unscoped(self, kind: str, payload: bytes | dict[str, Any] | None) -> errors.AccessDeniedError:
        """The refusal of a request on the unscoped key ``P/<kind>``, naming the scoped key."""
        if isinstance(payload, dict):
            cid, op = payload.get("client_id"), payload.get("op")
        else:
            cid, op = codec.peek_client_id(payload, self.limits), None
            try:
                op = codec.decode(payload, REQUEST_SCHEMAS[kind], self.limits).get("op")
            except Exception:  # noqa: BLE001 -- only for a better message: the key is wrong anyway
                pass
        to = "admin" if op in ADMIN_OPS else kind
        scoped = f"{self.prefix}/{to}/{cid if codec.is_client_id(cid) else '<client_id>'}"
        return errors.AccessDeniedError(
            f"{self.prefix}/{kind} takes no requests: writes go on the key that names their client; "
            f"send this request on {scoped}", "key")

    def _authorize(self, kind: str, owner: str, msg: dict[str, Any]) -> tuple[int, str, dict[str, Any]] | None:
        """Check a write of ``kind`` that came on ``P/<kind>/<owner>``; bind its session. Returns
        the log record of a new binding, or None.

        Raises
        ------
        AccessDeniedError
            See "Who may write" in the class docstring.
        """
        cid = msg["client_id"]
        key = f"{self.prefix}/{kind}/{owner}"
        if owner != cid:
            raise errors.AccessDeniedError(
                f"{key} is the key of client {owner!r}, but the message names client_id {cid!r}: a client "
                f"writes only on its own keys ({self.prefix}/{kind}/{cid} for {cid!r})", "client_id")
        self._check_role(owner, REQUEST_ACTIONS[kind], key)
        with self.lock:
            return self._check_session(cid, msg.get("session"))

    def _check_role(self, identity: str, action: str, key: str) -> None:
        if self.policy is None or self.policy.allows(identity, action):
            return
        role = self.policy.role(identity)
        has = f"role {role!r}" if role is not None else "no role"
        raise errors.AccessDeniedError(
            f"identity {identity!r} has {has} in the access policy ({self.policy.source or 'the policy'}), "
            f"which does not allow {action!r}: {key} refused", "client_id")

    def _check_session(self, cid: str, session: str | None) -> tuple[int, str, dict[str, Any]] | None:
        """Bind or check ``cid``'s session (caller holds the lock); the log record of a new binding."""
        bound = self.sessions.get(cid)
        if bound is None:
            if session is not None and cid in self.alive:
                self.sessions[cid] = session
                return (logging.INFO, "session_bound", {"client_id": cid})
            return None
        if session != bound:
            what = "this write carries no session" if session is None else "this write comes from another session"
            raise errors.AccessDeniedError(
                f"client id {cid!r} is held by another live session; {what}. Use another client id, or "
                f"wait until the holder's token {self.prefix}/alive/{cid} goes", "session")
        return None

    def access(self, msg: dict[str, Any]) -> Result:
        """``access_request``: the role and actions of ``identity`` under the access policy
        (without one, ``enforced`` false and :data:`UNENFORCED_ACTIONS`)."""
        identity = msg["identity"]
        if self.policy is None:
            return Result({"v": 1, "enforced": False, "identity": identity, "role": None,
                           "actions": list(UNENFORCED_ACTIONS)})
        role = self.policy.role(identity)
        return Result({"v": 1, "enforced": True, "identity": identity, "role": role,
                       "actions": sorted(ROLE_ACTIONS[role]) if role is not None else []})

    def encode_event(self, ev: dict[str, Any]) -> bytes:
        """The bytes to publish for frame event ``ev``, their fingerprint recorded for
        :meth:`sync` (the one encode of the event; caller holds the lock, as for publication)."""
        if self.term:
            ev["term"] = self.term
        raw = codec.encode(ev)
        self.record_published(ev["seq"], raw)
        return raw

    def record_published(self, seq: int, raw: bytes) -> None:
        """Remember the blake2b-8 digest of ``raw``, the bytes published for event ``seq``
        (the newest :data:`SYNC_RING` are kept)."""
        self._published[seq % SYNC_RING] = (seq, hashlib.blake2b(raw, digest_size=8).digest())

    def sync(self, msg: dict[str, Any]) -> Result:
        """``sync_request``: the current seq and the fingerprint (16 hex characters) of the bytes
        published for event ``seq``; null for 0, a seq newer than the current one, one older than
        the newest :data:`SYNC_RING` events, or one never published."""
        q = int(msg["seq"])
        with self.lock:
            cur = self.seq
            ent = self._published[q % SYNC_RING] if 0 < q <= cur else None
        fp = ent[1].hex() if ent is not None and ent[0] == q else None
        return Result({"v": 1, "server_id": self.server_id, "seq": cur, "fingerprint": fp})

    def _unknown_kind(self, kind: str, msg: dict[str, Any] | None) -> Result:
        return self._refused(kind, errors.InvalidMessageError(
            f"unknown request kind {kind!r}; known: {', '.join(REQUEST_KINDS)}", "<kind>"), msg)

    def _refused(self, kind: str, exc: BaseException, msg: dict[str, Any] | None) -> Result:
        err = errors.as_frame_error(exc, kind)
        self.stats.error(err.name)
        out = Result(codec.error_to_wire(err), error=err, request=msg)
        if not isinstance(exc, errors.FrameError):
            out.log.append((logging.ERROR, "internal_error", {
                "request": kind, "error": str(exc), "type": type(exc).__name__,
                "traceback": "".join(traceback.format_exception(exc))}))
        return out

    # ------------------------------------------------------------------ events and frames
    def _event(self, event: str, name: str, **extra: Any) -> dict[str, Any]:
        """One ``frame_definition`` event with the next ``seq`` (caller holds the lock)."""
        self.seq += 1
        seq = self.seq
        msg: dict[str, Any] = {"v": 1, "event": event, "name": name, "seq": seq, "server_id": self.server_id,
                               "topology_version": self.tree.topology_version,
                               "prev": self.frame_seq.get(name, 0)}
        msg.update(extra)
        self.frame_seq[name] = seq
        if event == "removed" or event == "defined":  # a new frame of that name starts a new record
            self.update_records.pop(name, None)
            self._chain_kept(name, event == "removed")
        return msg

    def _chain_kept(self, name: str, removed: bool) -> None:
        """Keep the per-name chain of a removed frame among the newest :data:`REMOVED_CHAINS`
        removed names (bounded memory); a defined name is no longer among them."""
        rc = self._removed_chains
        rc.pop(name, None)
        if removed:
            rc[name] = None
            if len(rc) > REMOVED_CHAINS:
                oldest = next(iter(rc))
                del rc[oldest]
                self.frame_seq.pop(oldest, None)

    def frame_dict(self, name: str) -> dict[str, Any]:
        """The ``frame`` map of ``name`` with its ``stale`` flag and ``depth``."""
        return frame_dict(self.tree, name)

    def _stale_on(self, frames: list[Any]) -> list[str]:
        stale = [f.name for f in frames if f.stale]
        if stale and self.stale_policy == "refuse":
            owners = sorted({str(self.tree.frame(n).owner) for n in stale})
            raise errors.StaleFrameError(
                f"frames {stale} on the path are stale (owner(s) {owners} gone); "
                "this server refuses stale frames (--stale-policy refuse)")
        return stale

    def _owned(self, name: str, cid: str | None, what: str) -> Any:
        f = self.tree.frame(name)
        if f.owner != cid:
            if is_static(f):
                whose = (f"the server: a static frame, which an operator changes with op 'define_static' and "
                         f"removes with op 'remove_static' on {self.prefix}/admin/<client_id>")
            else:
                whose = "the server configuration" if f.owner is None else repr(f.owner)
            raise errors.NotOwnerError(f"client {cid!r} cannot {what} frame {name!r}: it is owned by {whose}",
                                       "client_id")
        return f

    # ------------------------------------------------------------------ persistence
    @property
    def snapshot_where(self) -> str | None:
        """The store's name for messages (its path for a file store), or None without a store."""
        if self.store is None:
            return None
        return str(getattr(self.store, "where", None) or type(self.store).__name__)

    def snapshot_data(self) -> dict[str, Any]:
        """The snapshot map: root, every frame (with its stale flag), server id, time saved."""
        frames = []
        for d in self.tree.to_dicts():
            d["stale"] = self.tree.frame(d["name"]).stale
            frames.append(d)
        return {"v": 1, "kind": "rfm-snapshot", "server_id": self.server_id, "saved_at": self.clock(),
                "root": self.tree.root_dict(), "frames": frames,
                "stale_since": {n: t for n, t in self.stale_since.items() if n in self.tree},
                "journal_seq": self.journal_seq, "term": self.term}

    def persist(self) -> bool:
        """Write the snapshot now (no-op without a store); returns whether one was written.

        Raises
        ------
        OSError
            The store could not write it (the state stays dirty).
        """
        with self.lock:
            if self.store is None:
                return False
            self.store.save(self.snapshot_data())
            self.dirty = False
            self.unsaved.clear()
            self.pending_samples.clear()
            self._pending_rows.clear()
            self.saved_at_s = self.clock()
            return True

    def _touch(self, names: Iterable[str]) -> None:
        """Frames whose whole state must be written next (their pending sample batches with it)."""
        names = list(names)
        for n in names:
            self.unsaved.add(n)
            self.pending_samples.pop(n, None)
            self._pending_rows.pop(n, None)
        self._replicate_frames(names)

    def _replicate_frames(self, names: list[str]) -> None:
        """Hand :attr:`replica` the frames at and below ``names`` as they are now, with their
        stale times (after a change of them; caller holds the lock)."""
        if self.replica is None or not names:
            return
        frames = self._capture(names)
        covered = set(names) | {d["name"] for ds in frames.values() for d in ds or ()}
        self.replica({"frames": frames, "stale_since": {n: self.stale_since.get(n) for n in sorted(covered)}})

    def _pending(self, name: str, samples: dict[str, Any]) -> None:
        """Remember a sample batch applied to ``name`` for the next journal record; past the
        frame's cap of rows the whole frame is smaller, so it is written instead."""
        if self.replica is not None:
            self.replica({"samples": {name: [samples]}})
        if name in self.unsaved:
            return
        t = samples["t"]
        n = (t.shape[0] if t.ndim else 1) if type(t) is np.ndarray else (int(np.shape(t)[0]) if np.ndim(t) else 1)
        rows = self._pending_rows.get(name, 0) + n
        if rows > self.limits.max_samples:
            self._touch([name])
            return
        self.pending_samples.setdefault(name, []).append(samples)
        self._pending_rows[name] = rows

    def unsaved_summary(self, exc: BaseException) -> str:
        """One sentence: what could not be saved, where, why (for a shutdown that cannot save)."""
        names = sorted(self.unsaved | set(self.pending_samples))
        what = (f"the changes to {len(names)} frame(s) ({', '.join(names[:5])}{', ...' if len(names) > 5 else ''})"
                if names else "the latest changes")
        since = "" if self.saved_at_s is None else f" since the snapshot written at {self.saved_at_s:.3f}"
        return f"{what}{since} could not be saved to {self.snapshot_where}: {exc}"

    def persist_if_dirty(self) -> bool:
        """Make the changes since the last write durable (the daemon's periodic call): with a
        journaling store, one journal record of the frames changed, or a full snapshot (the
        compaction) once the store says the journal is due; otherwise a full snapshot. Returns
        whether anything was written. Raises ``OSError`` like :meth:`persist`."""
        with self.lock:
            journal = getattr(self.store, "append", None)
            if journal is not None and self.store.compaction_due():  # type: ignore[union-attr]
                return self.persist()
            if not self.dirty:
                return False
            if journal is None or not (self.unsaved or self.pending_samples):
                return self.persist()
            self._append(sorted(self.unsaved), with_samples=True)
            self.dirty = False
            return True

    def _append(self, names: list[str], with_samples: bool = False) -> None:
        """One journal record: the frames at and below ``names`` as they are now (None: gone),
        their stale times, and (``with_samples``) the sample batches applied to other frames since
        the last write; written before ``journal_seq`` moves. Raises ``OSError``."""
        frames = self._capture(names)
        covered = set(names) | {d["name"] for ds in frames.values() for d in ds or ()}
        # batches of frames whose whole state is in this record, or that are gone, are not needed
        drop = [n for n in self.pending_samples if n in covered or n not in self.tree]
        # the stale times of the frames recorded (None: not stale, or gone), not of every frame
        rec: dict[str, Any] = {"seq": self.journal_seq + 1, "frames": frames,
                               "stale_since": {n: self.stale_since.get(n) for n in sorted(covered)}}
        if with_samples:
            rec["samples"] = {n: b for n, b in self.pending_samples.items() if n not in drop}
        self.store.append(rec)  # type: ignore[union-attr]
        self.journal_seq = rec["seq"]
        self.unsaved.difference_update(covered)
        for n in drop + list(rec.get("samples", ())):
            self.pending_samples.pop(n, None)
            self._pending_rows.pop(n, None)
        self.saved_at_s = self.clock()

    def _durable(self, touched: list[str]) -> None:
        """Make one change of the definitions durable before its reply: a journal record of the
        frames ``touched`` (cost in proportion to the change) with a journaling store, else the
        whole snapshot. Raises ``OSError``. Once durable, the change goes to :attr:`replica`."""
        if self.store is not None:
            if getattr(self.store, "append", None) is None:
                self.persist()
            else:
                self._append(touched)
        self._replicate_frames(touched)

    def _capture(self, names: Iterable[str]) -> dict[str, list[dict[str, Any]] | None]:
        """The frames at and below each of ``names`` as they are (None: no such frame)."""
        out: dict[str, list[dict[str, Any]] | None] = {}
        for n in names:
            if n not in self.tree:
                out[n] = None
                continue
            dicts = []
            for m in self.tree.subtree(n):
                d = self.tree.frame_to_dict(m)
                d["stale"] = self.tree.frame(m).stale
                dicts.append(d)
            out[n] = dicts
        return out

    def _restore(self, before: dict[str, list[dict[str, Any]] | None]) -> None:
        """Put the captured frames back as they were."""
        for n, dicts in before.items():
            if n in self.tree:
                self.tree.remove(n, recursive=True)
            for d in dicts or ():
                self.tree.add_from_dict(d)
                self.tree.set_stale(d["name"], d["stale"])
                if d["stale"]:
                    self.stale_since.setdefault(d["name"], self.clock())

    def _transaction(self, op: str, name: str, touched: list[str], apply: Callable[[], Any]) -> Any:
        """Apply a change of the definitions and persist it; undo it if persisting fails.

        Returns
        -------
        Any
            What ``apply`` returned.

        Raises
        ------
        InternalError
            The snapshot could not be written; the frames ``touched`` are as before the change.
        FrameError
            ``apply`` refused; the frames ``touched`` are as before it started.
        """
        before = self._capture(touched)
        try:
            out = apply()
        except BaseException:  # a refusal half-way through: nothing of it stays
            if codec.encode(self._capture(touched)) != codec.encode(before):
                self._restore(before)
            raise
        try:
            self._durable(touched)
        except OSError as exc:
            self._restore(before)
            raise errors.InternalError(
                f"could not write the snapshot {self.snapshot_where!r} ({exc}); the {op} of {name!r} was undone"
            ) from None
        return out

    # ------------------------------------------------------------------ requests
    def admin(self, msg: dict[str, Any]) -> Result:
        """An operator request on ``P/admin/<client_id>`` (a ``define_request``; with an access
        policy only roles with the ``admin`` action), one of :data:`ADMIN_OPS`:

        - ``remove_stale`` removes a stale frame, and the stale frames below it, whatever its
          owner: the way to clear frames whose owner is gone for good;
        - ``define_static`` defines a static frame owned by the server itself (owner None, like
          the configuration's frames; :meth:`define_static`): persisted, never stale;
        - ``remove_static`` removes such a frame (:meth:`remove_static`).

        Raises
        ------
        InvalidMessageError
            Another op (field ``op``): those go on ``P/define/<client_id>``.
        NotOwnerError
            ``remove_stale`` of a frame that is not stale, ``remove_static`` of a frame that is
            not a static frame (field ``name``).
        InvalidDefinitionError
            Frames below it are not stale (``remove_stale``) or exist (``remove_static``).
        InternalError
            The snapshot could not be written (the change was undone).
        """
        op, cid = msg["op"], msg["client_id"]
        if op not in ADMIN_OPS:
            raise errors.InvalidMessageError(
                f"{self.prefix}/admin/{cid} takes operator requests (ops {', '.join(map(repr, ADMIN_OPS))}); "
                f"op {op!r} goes on {self.prefix}/define/{cid}", "op")
        with self.lock:
            if op == "define_static":
                return self.define_static(msg["frame"], cid)
            if op == "remove_static":
                return self.remove_static(msg["name"], cid)
            return self._remove_stale_request(msg["name"], cid)

    def _unknown_frame(self, name: str, field: str, what: str = "frame") -> errors.UnknownFrameError:
        """An ``UnknownFrameError`` for ``name`` naming the closest known names."""
        close = difflib.get_close_matches(name, self.tree.frames(), n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(map(repr, close))}?" if close else f" ({len(self.tree)} frames known)"
        return errors.UnknownFrameError(f"unknown {what} {name!r}{hint}", field)

    def define_static(self, fd: dict[str, Any], cid: str) -> Result:
        """Op ``define_static`` (caller holds the lock, the request authorised): the static frame
        ``fd`` (a ``frame`` map with a motion of :data:`STATIC_KINDS`), owned by the server
        (owner None) and marked in its metadata (``{"rfm": {"static": true, "by": cid}}``, so it
        is told apart from the configuration's frames and survives in the snapshot and journal
        like any definition). A static frame of the same name is replaced (``redefined``); the
        same definition again changes nothing (no event). Never stale: only frames with an owner
        become stale.

        Raises
        ------
        InvalidDefinitionError
            No parent or motion, a motion kind outside :data:`STATIC_KINDS` (``frame.motion``),
            a motion or unit the tree refuses.
        UnknownFrameError
            An unknown parent (field ``frame.parent``, with the closest names).
        DuplicateFrameError
            The name is a frame owned by a client, or one of the configuration's frames
            (``frame.name``).
        LimitExceededError
            Metadata beyond the limits (``frame.metadata``).
        InternalError
            The snapshot could not be written (the change was undone).
        """
        tree = self.tree
        name = fd["name"]
        parent, md = fd.get("parent"), fd.get("motion")
        if parent is None:
            raise errors.InvalidDefinitionError(
                f"static frame {name!r} needs a definition frame (parent)", "frame.parent")
        if md is None:
            raise errors.InvalidDefinitionError(f"static frame {name!r} needs a motion", "frame.motion")
        if md.get("kind") not in STATIC_KINDS:
            raise errors.InvalidDefinitionError(
                f"a static frame has a {' or '.join(map(repr, STATIC_KINDS))} motion; {name!r} was given kind "
                f"{md.get('kind')!r}: a moving frame needs an owner that publishes it (op 'define' on "
                f"{self.prefix}/define/<client_id>)", "frame.motion")
        if parent not in tree:
            raise self._unknown_frame(parent, "frame.parent", "definition frame (parent)")
        meta = {**(fd.get("metadata") or {}), STATIC_MARK: {"static": True, "by": cid}}
        self._check_metadata(meta, "frame.metadata")
        fd = {**fd, "metadata": meta}
        if name in tree:
            f = tree.frame(name)
            if not is_static(f):
                whose = "one of the server configuration's frames" if f.owner is None else f"owned by {f.owner!r}"
                raise errors.DuplicateFrameError(
                    f"frame {name!r} already exists ({whose}, parent {f.parent!r}); a static frame needs a name of "
                    "its own", "frame.name")
            if _same_definition(tree, name, fd):
                reply = {"v": 1, "ok": True, "op": "define_static", "name": name,
                         "topology_version": tree.topology_version, "frame": self.frame_dict(name),
                         "persisted": self.store is not None}
                return Result(reply)
            event = "redefined"

            def apply() -> None:
                tree.redefine(name, motion=motion_from_dict(md), parent=parent,
                              length_unit=fd.get("length_unit"), time_unit=fd.get("time_unit"))
                f.metadata = dict(meta)
        else:
            event = "defined"

            def apply() -> None:
                tree.add(name, parent, motion_from_dict(md), fd.get("length_unit"), fd.get("time_unit"),
                         owner=None, metadata=meta)
        self._transaction("define_static", name, [name], apply)
        frame = self.frame_dict(name)
        ev = self._event(event, name, frame=frame, stale=False, global_frame=tree.global_frame)
        reply = {"v": 1, "ok": True, "op": "define_static", "name": name, "topology_version": tree.topology_version,
                 "frame": frame, "persisted": self.store is not None}
        return Result(reply, [ev], persisted=self.store is not None,
                      log=[(logging.INFO, "static_" + event, {"by": cid, "name": name, "parent": parent})])

    def remove_static(self, name: str, cid: str) -> Result:
        """Op ``remove_static`` (caller holds the lock, the request authorised): remove the static
        frame ``name`` (defined with ``define_static``; it must have no frames below it).

        Raises
        ------
        UnknownFrameError
            No such frame (field ``name``, with the closest names).
        NotOwnerError
            A frame owned by a client (its owner removes it, op ``remove`` on
            ``P/define/<owner>``), or one of the configuration's frames (field ``name``).
        InvalidDefinitionError
            Frames are defined below it (field ``name``).
        InternalError
            The snapshot could not be written (the removal was undone).
        """
        tree = self.tree
        if name not in tree:
            raise self._unknown_frame(name, "name")
        f = tree.frame(name)
        if not is_static(f):
            why = (f"it is owned by {f.owner!r}, who removes it (op 'remove' on {self.prefix}/define/{f.owner})"
                   if f.owner is not None else "it is one of the server configuration's frames")
            raise errors.NotOwnerError(
                f"frame {name!r} is not a static frame (op 'define_static'): {why}", "name")
        below = tree.subtree(name)[1:]
        if below:
            raise errors.InvalidDefinitionError(
                f"static frame {name!r} has {len(below)} frames defined below it ({', '.join(below[:6])}"
                f"{'...' if len(below) > 6 else ''}); remove them first", "name")
        self._transaction("remove_static", name, [name], lambda: tree.remove(name))
        ev = self._event("removed", name, frame=None, stale=False, global_frame=tree.global_frame)
        reply = {"v": 1, "ok": True, "op": "remove_static", "name": name, "topology_version": tree.topology_version,
                 "frame": None, "persisted": self.store is not None}
        return Result(reply, [ev], persisted=self.store is not None,
                      log=[(logging.INFO, "static_removed", {"by": cid, "name": name})])

    def define(self, msg: dict[str, Any]) -> Result:
        """``define_request`` on ``P/define/<client_id>``: define, upsert, redefine or remove a
        frame owned by ``client_id`` (the operators' ops of :data:`ADMIN_OPS` are refused: they
        go on ``P/admin/<client_id>``, :meth:`admin`).

        A sampled motion without ``max_samples`` gets the server's cap
        (:attr:`codec.Limits.max_samples`); the window then slides (the oldest sample goes for
        each new one) and the reply's ``frame.motion.max_samples`` says so.

        Raises
        ------
        DuplicateFrameError
            ``define`` of a name already taken by another definition.
        AccessDeniedError
            An op of :data:`ADMIN_OPS` (field ``key``, naming ``P/admin/<client_id>``).
        NotOwnerError
            A change of a frame the client does not own (field ``client_id``).
        InvalidDefinitionError, InvalidMessageError
            A definition without parent or motion, a redefine naming neither.
        LimitExceededError
            Metadata deeper or larger than the limits (field ``frame.metadata``), ``max_samples``
            above the server's cap (``frame.motion.max_samples``), a client's frame count at its
            limit (``client_id``). The message names the ``rfm-server`` option that raises it.
        InternalError
            The snapshot could not be written (the change was undone).
        """
        op, cid = msg["op"], msg["client_id"]
        if op in ADMIN_OPS:
            raise errors.AccessDeniedError(
                f"op {op!r} is an operator request: send it on {self.prefix}/admin/{cid} "
                f"({self.prefix}/define/{cid} takes define, upsert, redefine and remove)", "key")
        with self.lock:
            tree = self.tree
            if op in ("define", "upsert"):
                fd = msg["frame"]
                name = fd["name"]
                if fd.get("parent") is None:
                    raise errors.InvalidDefinitionError(
                        f"frame {name!r} needs a definition frame (parent); only the root has none", "frame.parent")
                if fd.get("motion") is None:
                    raise errors.InvalidDefinitionError(f"frame {name!r} needs a motion", "frame.motion")
                self._check_metadata(fd.get("metadata"), "frame.metadata")
                fd = {**fd, "motion": self._capped(fd["motion"], "frame.motion")}
                if name in tree:
                    f = tree.frame(name)
                    if f.owner == cid and _same_definition(tree, name, fd):
                        return self._same_again(op, name)
                    if op == "define":
                        raise errors.DuplicateFrameError(
                            f"frame {name!r} already exists (parent {f.parent!r}, owner {f.owner!r}); "
                            "its owner may redefine it with op 'redefine' or 'upsert'", "frame.name")
                    self._owned(name, cid, "replace")
                    event = "redefined"

                    def apply() -> None:
                        tree.redefine(name, motion=motion_from_dict(fd["motion"]), parent=fd["parent"],
                                      length_unit=fd.get("length_unit"), time_unit=fd.get("time_unit"))
                        f.metadata = dict(fd.get("metadata") or {})
                        f.stale = False
                else:
                    event = "defined"
                    self._check_frame_count(cid, name)

                    def apply() -> None:
                        tree.add(name, fd["parent"], motion_from_dict(fd["motion"]), fd.get("length_unit"),
                                 fd.get("time_unit"), owner=cid, metadata=fd.get("metadata"))
            elif op == "redefine":
                name = msg["name"]
                self._owned(name, cid, "redefine")
                if "motion" not in msg and "parent" not in msg:
                    raise errors.InvalidMessageError(
                        f"redefine of {name!r} names neither a motion nor a parent", "motion")
                event = "redefined"

                def apply() -> None:
                    if "motion" in msg:
                        tree.redefine(name, motion=self._motion(msg["motion"], "motion"), parent=msg.get("parent"))
                    else:
                        tree.reparent(name, msg["parent"])
            else:  # remove (the schema's enum refuses any other op)
                name = msg["name"]
                self._owned(name, cid, "remove")
                event = "removed"

                def apply() -> None:
                    tree.remove(name)
            key_before = (tree.topology_version, len(tree))
            self._transaction(op, name, [name], apply)
            if event == "defined":
                self._counted(cid, key_before)
            self.stale_since.pop(name, None)
            frame = None if event == "removed" else self.frame_dict(name)
            ev = self._event(event, name, frame=frame, stale=False, global_frame=tree.global_frame)
            reply = {"v": 1, "ok": True, "op": op, "name": name, "topology_version": tree.topology_version,
                     "frame": frame, "persisted": self.store is not None}
            out = Result(reply, [ev], persisted=self.store is not None)
            if event != "removed" and cid not in self.alive:
                out.log.append((logging.WARNING, "no_liveliness_token", {
                    "client_id": cid, "name": name,
                    "message": f"client {cid!r} holds no token {self.prefix}/alive/{cid}: its frames cannot be "
                               "flagged stale if it dies"}))
            out.log.append((logging.INFO, event, {"client_id": cid, "name": name, "op": op}))
            return out

    # ------------------------------------------------------------------ limits
    def _capped(self, d: dict[str, Any], field: str) -> dict[str, Any]:
        """A motion map with the server's sample cap: a sampled motion without ``max_samples``
        gets :attr:`codec.Limits.max_samples`; one asking for more is refused."""
        if not isinstance(d, dict) or d.get("kind") != "sampled":
            return d
        cap = self.limits.max_samples
        want = d.get("max_samples")
        if want is None:
            return {**d, "max_samples": cap}
        if isinstance(want, (int, float)) and not isinstance(want, bool) and want > cap:
            raise errors.LimitExceededError(
                f"{field}.max_samples is {want}; the server's limit is {cap} samples per frame "
                "(rfm-server --max-samples)", f"{field}.max_samples")
        return d

    def _motion(self, d: dict[str, Any], field: str) -> Any:
        return motion_from_dict(self._capped(d, field))

    def _cap_samples(self) -> None:
        """Give every sampled frame of the tree (e.g. restored from a snapshot) the server's cap
        if it has none (its oldest samples beyond the cap go at its next update)."""
        for n in self.tree.frames():
            m = self.tree.frame(n).motion
            edges = getattr(m, "edges", None)
            for mm in [m] + [e.motion for e in edges or ()]:
                if getattr(mm, "kind", None) == "sampled" and mm.max_samples is None:
                    mm.max_samples = self.limits.max_samples

    def _check_metadata(self, meta: Any, field: str) -> None:
        if not meta:
            return
        depth = codec.metadata_depth(meta)
        if depth > self.limits.max_metadata_depth:
            raise errors.LimitExceededError(
                f"{field} is nested {depth} levels deep; the server's limit is {self.limits.max_metadata_depth} "
                "(rfm-server --max-metadata-depth)", field)
        size = len(codec.encode(meta))
        if size > self.limits.max_metadata_bytes:
            raise errors.LimitExceededError(
                f"{field} is {size} bytes of msgpack; the server's limit is {self.limits.max_metadata_bytes} "
                "(rfm-server --max-metadata-bytes)", field)

    def _owner_counts(self) -> dict[Any, int]:
        """Frames per owner, recounted only when the tree changed otherwise than by
        :meth:`_counted` (its key: topology version and frame count)."""
        key = (self.tree.topology_version, len(self.tree))
        if self._counts_key != key:
            counts: dict[Any, int] = {}
            for n in self.tree.frames():
                o = self.tree.frame(n).owner
                counts[o] = counts.get(o, 0) + 1
            self._counts, self._counts_key = counts, key
        return self._counts

    def _counted(self, cid: str | None, key_before: tuple[int, int]) -> None:
        """One frame of ``cid`` was added since ``key_before``: keep the counts current."""
        if self._counts_key == key_before:
            self._counts[cid] = self._counts.get(cid, 0) + 1
            self._counts_key = (self.tree.topology_version, len(self.tree))

    def _check_frame_count(self, cid: str | None, name: str) -> None:
        """Refuse a new frame of ``cid`` if it owns as many frames as the limit allows."""
        if cid is None:
            return
        cap = self.limits.max_frames_per_client
        owned = self._owner_counts().get(cid, 0)
        if owned >= cap:
            raise errors.LimitExceededError(
                f"client {cid!r} owns {owned} frames; the server's limit is {cap} frames per client "
                f"(rfm-server --max-frames-per-client), so {name!r} was not defined", "client_id")

    # ------------------------------------------------------------------ stale frames
    def _removable_stale(self, name: str) -> list[str]:
        """The frames at and below stale frame ``name`` (children first), if every one is stale."""
        doomed = self.tree.subtree(name)
        live = [n for n in doomed if not self.tree.frame(n).stale]
        if live:
            raise errors.InvalidDefinitionError(
                f"frame {name!r} has frames below it that are not stale ({', '.join(live[:6])}"
                f"{'...' if len(live) > 6 else ''}); their owners must remove them first (a static frame: an "
                "operator, op 'remove_static')", "name")
        return doomed

    def _remove_frames(self, op: str, name: str, doomed: list[str]) -> list[dict[str, Any]]:
        """Remove ``name`` and the frames below it in one persisted transaction; the ``removed``
        events, children first."""
        self._transaction(op, name, [name], lambda: self.tree.remove(name, recursive=True))
        events = []
        for n in reversed(doomed):
            self.stale_since.pop(n, None)
            events.append(self._event("removed", n, frame=None, stale=False, global_frame=self.tree.global_frame))
        return events

    def _remove_stale_request(self, name: str, cid: str) -> Result:
        f = self.tree.frame(name)
        if not f.stale:
            raise errors.NotOwnerError(
                f"frame {name!r} is not stale (its owner {f.owner!r} is alive, or it is the server's); "
                "only stale frames can be removed with op 'remove_stale'", "name")
        doomed = self._removable_stale(name)
        events = self._remove_frames("remove_stale", name, doomed)
        reply = {"v": 1, "ok": True, "op": "remove_stale", "name": name, "topology_version": self.tree.topology_version,
                 "frame": None, "persisted": self.store is not None}
        return Result(reply, events, persisted=self.store is not None,
                      log=[(logging.WARNING, "stale_removed", {"by": cid, "name": name, "owner": f.owner,
                                                              "frames": doomed})])

    def _mark_stale(self, name: str, stale: bool) -> None:
        self.tree.set_stale(name, stale)
        if stale:
            self.stale_since.setdefault(name, self.clock())
        else:
            self.stale_since.pop(name, None)

    def expire_stale(self) -> Result:
        """Remove the frames stale for ``stale_expiry_s`` or longer (with the frames below them,
        if those are stale too), persisted like a removal; ``removed`` events, children first.
        A no-op without an expiry. The daemon calls it periodically.

        Returns
        -------
        Result
            The events and a log record per frame removed; ``error`` if the snapshot could not
            be written (nothing removed, tried again at the next call).
        """
        out = Result()
        if self.stale_expiry_s is None:
            return out
        with self.lock:
            now = self.clock()
            due = sorted(n for n, t0 in self.stale_since.items()
                         if now - t0 >= self.stale_expiry_s and n in self.tree and self.tree.frame(n).stale)
            for n in due:
                if n not in self.tree:  # removed with an expired parent
                    continue
                t0 = self.stale_since.get(n, now)
                try:
                    doomed = self._removable_stale(n)
                    out.events += self._remove_frames("stale expiry", n, doomed)
                except errors.FrameError as exc:
                    out.error = exc
                    out.log.append((logging.WARNING, "stale_expiry_failed", {"name": n, "error": exc.message}))
                    continue
                out.log.append((logging.WARNING, "stale_expired", {
                    "name": n, "frames": doomed, "stale_for_s": now - t0,
                    "stale_expiry_s": self.stale_expiry_s}))
        out.persisted = bool(out.events) and self.store is not None
        return out

    def _same_again(self, op: str, name: str) -> Result:
        """The owner defined a frame exactly as it is: accepted, and fresh again if stale."""
        events = []
        if self.tree.frame(name).stale:
            self._mark_stale(name, False)
            self.dirty = True
            self._touch([name])
            events.append(self._event("fresh", name, stale=False, frame=self.frame_dict(name)))
        reply = {"v": 1, "ok": True, "op": op, "name": name, "topology_version": self.tree.topology_version,
                 "frame": self.frame_dict(name), "persisted": self.store is not None}
        return Result(reply, events, dirty=bool(events))

    def transform(self, msg: dict[str, Any]) -> Result:
        """``transform_request``: ``T_source2target`` at ``t`` (tree time), applied to ``states``
        (shape ``(n, 3|6|9)`` or ``(3|6|9,)``) or returned as a matrix and offset.

        Raises
        ------
        InvalidMessageError
            States of another width (field ``states``), an order too low for them (``order``).
        StaleFrameError
            A stale frame on the path under the ``refuse`` policy.
        """
        target, source, t = msg["target"], msg["source"], float(msg["t"])
        states = msg.get("states")
        order = msg.get("order")
        if states is not None:
            width = states.shape[-1]
            if width not in (3, 6, 9):
                raise errors.InvalidMessageError(
                    f"states must have 3, 6 or 9 columns, got shape {list(states.shape)}", "states")
            need = width // 3
            if order is None:
                order = need
            elif order < need:
                raise errors.InvalidMessageError(
                    f"states of width {width} need order {need}, the request asks order {order}", "order")
        elif order is None:
            order = 2
        with self.lock:
            frames = self.tree.path_frames(target, source)
            stale = self._stale_on(frames)
            T = self.tree.transform(target, source, t, order)
            topo = self.tree.topology_version
        out: dict[str, Any] = {"v": 1, "target": target, "source": source, "t": t,
                               "path": [f.name for f in frames], "stale": stale, "topology_version": topo}
        if states is not None:
            keep = bool(msg.get("keep_dtype", False))
            with np.errstate(over="ignore", invalid="ignore"):  # an overflow is refused just below
                out["states"] = res = T.apply(states, keep_dtype=keep)
            self._check_finite(target, source, t, T, res, keep)
        if states is None or msg.get("want_matrix"):
            out["matrix"] = T.matrix
            out["offset"] = T.offset
            self._check_finite(target, source, t, T)
        return Result(out)

    def _check_finite(self, target: str, source: str, t: float, T: Any, states: Any = None,
                      keep_dtype: bool = False) -> None:
        """:func:`codec.check_transform_finite`, the tree read under the lock (only when a value
        is not finite: the cause is looked for then)."""
        if states is not None and np.isfinite(states).all():
            return
        if states is None and np.isfinite(T.offset).all() and np.isfinite(T.matrix).all():
            return
        with self.lock:
            codec.check_transform_finite(self.tree, target, source, t, T, states, keep_dtype)

    def path(self, msg: dict[str, Any]) -> Result:
        """``path_request``: the frames from ``source`` to ``target`` and the stale ones among them."""
        with self.lock:
            frames = self.tree.path_frames(msg["target"], msg["source"])
            stale = [f.name for f in frames if f.stale]
            topo = self.tree.topology_version
        return Result({"v": 1, "target": msg["target"], "source": msg["source"], "path": [f.name for f in frames],
                       "stale": stale, "topology_version": topo})

    def list_frames(self, msg: dict[str, Any]) -> Result:
        """``list_request``: the names (and definitions unless ``names_only``) of the tree or of
        the subtree at ``root``."""
        with self.lock:
            root = msg.get("root")
            names = self.tree.subtree(root) if root else self.tree.frames()
            rd = self.tree.root_dict()
            out: dict[str, Any] = {
                "v": 1, "global_frame": self.tree.global_frame, "length_unit": rd["length_unit"],
                "time_unit": rd["time_unit"], "topology_version": self.tree.topology_version,
                "server_id": self.server_id, "seq": self.seq, "names": names,
                "stale": [n for n in names if self.tree.frame(n).stale],
            }
            if not msg.get("names_only"):
                out["frames"] = [self.frame_dict(n) for n in names]
        return Result(out)

    def status(self, msg: dict[str, Any]) -> Result:
        """``status_request``: counters, stale frames, live clients, policy, limits and the
        server's wall clock (``server_time``); with ``updates`` also ``frame_updates``, each
        frame's :meth:`UpdateRecord.summary` over the last :data:`UPDATE_WINDOW_S` seconds."""
        with self.lock:
            now = self.clock()
            stale = [n for n in self.tree.frames() if self.tree.frame(n).stale]
            out = {
                "v": 1, "server_id": self.server_id, "version": SERVICE_VERSION, "server_time": now,
                "uptime_s": max(0.0, now - self.started_s), "global_frame": self.tree.global_frame,
                "frame_count": len(self.tree), "stale_frames": stale, "clients_alive": sorted(self.alive),
                "topology_version": self.tree.topology_version,
                "updates_applied": self.stats.updates_applied, "stale_policy": self.stale_policy,
                "snapshot": self.snapshot_where,
                "limits": {"max_batch": self.limits.max_batch, "max_message_bytes": self.limits.max_message_bytes,
                           "max_samples": self.limits.max_samples,
                           "max_frames_per_client": self.limits.max_frames_per_client,
                           "max_metadata_depth": self.limits.max_metadata_depth,
                           "max_metadata_bytes": self.limits.max_metadata_bytes},
            }
            if self.update_queue is not None:  # the adapter queues updates and acknowledges them
                out["limits"]["update_queue"] = self.update_queue
            # copies under the lock (C speed), their figures computed after it: updates go on meanwhile
            records = [(n, r.snapshot()) for n, r in self.update_records.items() if n in self.tree] \
                if msg.get("updates") else None
        if records is not None:
            out["update_window_s"] = UPDATE_WINDOW_S
            out["frame_updates"] = {n: UpdateRecord.summarise(snap, now) for n, snap in records}
        out["requests_served"], out["errors"] = self.stats.counts()
        out["latency_us"] = self.stats.percentiles()
        return Result(out)

    def intermediate_request(self, msg: dict[str, Any]) -> Result:
        """``intermediate_request``: create, jump or release an intermediate frame through the
        :class:`~rfm_server.protocol.intermediate.IntermediateFrameManager`.

        Creations, releases and jumps are persisted before the reply and undone if that fails
        (a jump as one small journal record of the new segment, or the whole snapshot with a
        store that does not journal). Events: ``defined`` (motion = the newest
        :data:`~rfm_server.protocol.intermediate.PUBLISHED_SEGMENTS` segments), ``updated`` for
        a jump that changed the motion, ``removed`` per frame released (children first).
        """
        op, cid = msg["op"], msg.get("client_id")
        with self.lock:
            tree = self.tree
            if op == "jump":
                reply = self._durable_jump(msg, cid)
                events = []
                if reply.get("changed"):
                    name = reply["name"]
                    events.append(self._event("updated", name,
                                              motion=self.intermediate.motion(name).to_dict(last=PUBLISHED_SEGMENTS),
                                              stale=tree.frame(name).stale))
                return Result(reply, events, dirty=bool(events))
            if op == "create" and msg.get("name") is None and isinstance(msg.get("vehicle"), str):
                msg = {**msg, "name": self.intermediate.free_name(msg["vehicle"])}
            name = str(msg.get("name"))
            if op == "create" and name not in tree:
                self._check_frame_count(cid, name)
            def apply() -> dict[str, Any]:
                r = handle_intermediate_request(tree, self.intermediate, msg, cid)
                codec.check_finite(r, "intermediate")
                return r

            reply = self._transaction(op, name, [name] if msg.get("name") is not None else [], apply)
            name = reply["name"]
            if op == "create":
                events = [self._event("defined", name, frame=frame_dict(tree, name, PUBLISHED_SEGMENTS),
                                      stale=False, global_frame=tree.global_frame)]
            else:
                events = [self._event("removed", n, frame=None, stale=False, global_frame=tree.global_frame)
                          for n in reversed(reply.pop("removed", [name]))]
            return Result(reply, events, persisted=self.store is not None)

    def _durable_jump(self, msg: dict[str, Any], cid: str | None) -> dict[str, Any]:
        """A jump, its reply checked finite (its times are checked before the change by
        :func:`~rfm_server.protocol.intermediate.handle_intermediate_request`), durable before
        the reply: one journal record of the new segment (or the whole snapshot without a
        journal). On a refusal or a failed write the frame's history is put back.

        Raises
        ------
        InternalError
            The record could not be written; the jump was undone.
        """
        name = msg.get("name")
        motion = self.tree.frame(name).motion if isinstance(name, str) and name in self.tree else None
        if not isinstance(motion, IntermediateMotion):
            motion = None  # the handler says what is wrong with the request
        before = None if motion is None else motion.history()
        try:
            reply = handle_intermediate_request(self.tree, self.intermediate, msg, cid)
            codec.check_finite(reply, "intermediate")
        except BaseException:
            if motion is not None:
                motion.restore_history(before)  # type: ignore[arg-type]
            raise
        if not reply.get("changed"):
            return reply
        if self.store is None:
            self._replicate_frames([name])
            return reply
        try:
            if getattr(self.store, "append", None) is None:
                self.persist()
            else:
                t0, e, p, v = motion.last  # type: ignore[union-attr]
                seg = {"t": t0, "epoch": e.tolist(), "position": p.tolist(), "velocity": v.tolist(),
                       "jumps_position": motion.jumps_position.tolist(),  # type: ignore[union-attr]
                       "jumps_velocity": motion.jumps_velocity.tolist()}  # type: ignore[union-attr]
                rec = {"seq": self.journal_seq + 1, "frames": {}, "stale_since": {}, "jumps": {name: [seg]}}
                self.store.append(rec)  # type: ignore[union-attr]
                self.journal_seq = rec["seq"]  # the next full snapshot (compaction) holds it too
        except OSError as exc:
            motion.restore_history(before)  # type: ignore[union-attr,arg-type]
            raise errors.InternalError(
                f"could not write the snapshot {self.snapshot_where!r} ({exc}); the jump of {name!r} was undone"
            ) from None
        self._replicate_frames([name])
        return reply

    def kinematics(self, msg: dict[str, Any]) -> Result:
        """``kinematics_request``: the motion of ``nav`` relative to ``inertial``
        (:func:`~rfm_server.protocol.kinematics.handle_kinematics_request`). The reply has no
        stale list: stale frames on the path are answered unless the policy refuses them."""
        with self.lock:
            self._stale_on(self.tree.path_frames(msg["inertial"], msg["nav"]))
            reply = handle_kinematics_request(self.tree, msg)
        codec.check_finite(reply, "kinematics")
        return Result(reply)

    # ------------------------------------------------------------------ owners' updates
    def _refused_unkeyed(self, key: str, payload: bytes | bytearray | None, rule: str, base: str,
                         suffix: str, chunk: str) -> Result:
        """The refusal of an update on a key that names no client (or no frame): ``rule`` says
        where updates go, the key to publish on is ``base`` + the payload's client id (read
        defensively) + ``suffix``; counted for nobody, told to ``chunk`` only if it is a client id."""
        cid = codec.peek_client_id(payload, self.limits)
        exc = errors.AccessDeniedError(
            f"{key} takes no updates: {rule}; publish on "
            f"{base}{cid if cid is not None else '<client_id>'}{suffix}", "key")
        out = self._refused("update", exc, None)
        out.counted = False
        out.refused_to = chunk if codec.is_client_id(chunk) else None
        return out

    def update(self, key: str, payload: bytes | None) -> Result:
        """A ``frame_update`` published by an owner on ``key`` (``P/update/<client_id>/<name>``):
        new samples or a new motion for its frame, published again as an ``updated`` event.

        Returns
        -------
        Result
            ``reply`` None when applied. Refused (not decodable, an unscoped key, a key owner
            that is not the message's client, key and name disagree, a role or session refused,
            not the owner, not applicable): ``error`` and the ``error_reply`` map, to be sent to
            ``P/refused/<refused_to>``: the key's owner. A key without a frame chunk
            (``P/update/<chunk>`` or ``P/update`` itself, which zenoh's ``P/update/**`` matches)
            is refused whatever it holds, counted in no client's acknowledgements
            (``counted`` False), its refusal sent to ``<chunk>`` only (the publisher's own key
            under the access rules), or to nobody but the log without a chunk: never to a client
            the payload names, which anyone could write.
        """
        msg: dict[str, Any] | None = None
        base = self._update_base
        rest = key[len(base):] if key.startswith(base) else None
        if rest is None or "/" not in rest:  # no frame chunk: refused whatever it holds
            return self._refused_unkeyed(key, payload, "updates go on the key that names their client and frame",
                                         base, "/<frame name>", rest or "")
        try:
            msg = codec.decode(payload, "frame_update", self.limits)
            return self._apply_update(key, msg)
        except Exception as exc:  # noqa: BLE001 -- every failure becomes the one error reply
            out = self._refused("update", exc, msg)
            cid = self.key_owner(key)
            out.refused_to = cid if codec.is_client_id(cid) else None
            return out

    def key_owner(self, key: str) -> str | None:
        """The owner chunk of an update key (``P/update/<owner>/<name>`` or ``P/updates/<owner>``),
        None for another key."""
        if key.startswith(self._batch_base):
            owner = key[len(self._batch_base):]
            return owner if codec.is_client_id(owner) else None
        if not key.startswith(self._update_base):
            return None
        owner, sep, _ = key[len(self._update_base):].partition("/")
        return owner if sep and codec.is_client_id(owner) else None

    def is_batch_key(self, key: str) -> bool:
        """Whether ``key`` is under ``P/updates`` (batches) rather than ``P/update`` (one frame)."""
        return key.startswith(self._batch_base) or key == self._batch_base[:-1]

    def _apply_update(self, key: str, msg: dict[str, Any]) -> Result:
        name, cid = msg["name"], msg["client_id"]
        base = self._update_base
        if key != f"{base}{cid}/{name}":  # not the client's own key for this frame: say why
            rest = key[len(base):] if key.startswith(base) else ""
            owner, sep, _ = rest.partition("/")
            if rest == name:  # (a key without any frame chunk was refused by update())
                raise errors.AccessDeniedError(
                    f"{key} takes no updates: updates go on the key that names their client; publish on "
                    f"{base}{cid}/{name}", "key")
            if owner != cid:
                raise errors.AccessDeniedError(
                    f"{key} is the key of client {owner!r}, but the update names client_id {cid!r}: a client "
                    f"publishes only on its own keys ({base}{cid}/{name} for {cid!r})", "client_id")
            raise errors.InvalidMessageError(
                f"update for frame {name!r} published on {key!r}; expected {base}{cid}/{name}", "name")
        if self.policy is not None:
            self._check_role(cid, "write", key)
        with self.lock:
            bound = self._check_session(cid, msg.get("session"))
            if "sent" in msg:  # (not the owner is said first)
                self._owned(name, cid, "update")
                self._check_sent(msg["sent"])
            ev = self._apply_entry(msg, cid, msg.get("sent"))
        out = Result(None, [ev] if ev is not None else [], request=msg, dirty=ev is not None)
        if bound is not None:
            out.log.append(bound)
        return out

    def _check_sent(self, sent: float | None) -> None:
        """Refuse an update's ``sent`` more than :data:`SENT_SKEW_MAX_S` from the server's clock."""
        if sent is None:
            return
        skew = float(sent) - self.clock()
        if abs(skew) > SENT_SKEW_MAX_S:
            raise errors.InvalidMessageError(
                f"sent is {sent!r:.40}, {abs(skew):.6g} s {'ahead of' if skew > 0 else 'behind'} the server's clock; "
                f"a send time is accepted within {SENT_SKEW_MAX_S:g} s of it (check the owner's clock, or publish "
                "without sent)", "sent")

    def _apply_entry(self, entry: dict[str, Any], cid: str, sent: float | None) -> dict[str, Any] | None:
        """Apply one frame's samples or motion (``entry``: ``name`` and ``samples`` or ``motion``)
        for its owner ``cid`` (caller holds the lock, the message's checks done); its event, or
        None for samples all held already (applied, nothing changed, no event)."""
        name = entry["name"]
        self._owned(name, cid, "update")
        if "samples" in entry:
            # samples the frame holds already, exactly (its owner's re-announcement after a
            # failover carried them before this update, queued, came): applied without a
            # change; only the ones after them are appended
            s = self.tree.unheld(name, entry["samples"])
            if s is None:
                self.stats.updates_applied += 1
                return None
            self.tree.add_samples(name, s["t"], s["position"], s.get("velocity"), s.get("orientation"),
                                  s.get("angular_velocity"))
            ev = self._event("updated", name, samples=s, stale=self.tree.frame(name).stale)
            self._pending(name, s)
        else:
            self.tree.update_motion(name, self._motion(entry["motion"], "motion"))
            ev = self._event("updated", name, motion=entry["motion"], stale=self.tree.frame(name).stale)
            self._touch([name])
        # when it was applied (server wall clock), and the owner's publication time if given
        now = ev["received"] = self.clock()
        rec = self.update_records.get(name)
        if rec is None:
            rec = self.update_records[name] = UpdateRecord()
        if sent is None:
            rec.add(now, None)
        else:
            ev["sent"] = sent
            rec.add(now, now - sent)
        self.dirty = True
        self.stats.updates_applied += 1
        return ev

    def update_batch(self, key: str, payload: bytes | None) -> list[Result]:
        """A ``frame_update_batch`` published by an owner on ``key`` (``P/updates/<client_id>``):
        many frames' samples or motions, applied in list order under one acquisition of the
        lock, each published as its own ``updated`` event.

        Returns
        -------
        list of Result
            One per entry, in order: applied (its event), or refused alone (``error``, the
            ``error_reply`` whose field starts with ``updates[<index>]`` and whose message names
            the frame: not the owner, an unknown frame, samples refused, an entry that fails its
            schema or holds a non-finite value). Or one result for the whole message, refused
            with :attr:`Result.count` the number of its entries: it does not decode, its envelope
            fails the schema, the key's owner is not its ``client_id``, a role or session refused.
            A key that names no client (``P/updates``, ``P/updates/<a>/<b>``) is refused whatever
            it holds, counted for nobody (``counted`` False) and told to its first chunk only if
            that is a client id, as for :meth:`update`. ``refused_to`` is the key's owner.
        """
        base = self._batch_base
        rest = key[len(base):] if key.startswith(base) else ""
        owner = rest if codec.is_client_id(rest) else None
        if owner is None:
            return [self._refused_unkeyed(key, payload, "a batch of updates goes on the key that names its client",
                                          base, "", rest.partition("/")[0])]
        msg: dict[str, Any] | None = None
        try:
            msg, entries = codec.decode_update_batch(payload, self.limits)
            cid = msg["client_id"]
            if cid != owner:
                raise errors.AccessDeniedError(
                    f"{key} is the key of client {owner!r}, but the batch names client_id {cid!r}: a client "
                    f"publishes only on its own keys ({base}{cid} for {cid!r})", "client_id")
            if self.policy is not None:
                self._check_role(cid, "write", key)
            sent = msg.get("sent")
            self._check_sent(sent)
            results: list[Result] = []
            with self.lock:
                bound = self._check_session(cid, msg.get("session"))
                for be in entries:
                    if be.error is not None:
                        results.append(self._entry_refused(be.index, None, be.error, cid))
                        continue
                    try:
                        ev = self._apply_entry(be.entry, cid, sent)  # type: ignore[arg-type]
                    except Exception as exc:  # noqa: BLE001 -- one entry refused, the others go on
                        results.append(self._entry_refused(be.index, be.entry, exc, cid))  # type: ignore[arg-type]
                        continue
                    results.append(Result(None, [ev] if ev is not None else [],
                                          request={"client_id": cid, "name": be.entry["name"],  # type: ignore[index]
                                                   "entry": be.index}, dirty=ev is not None))
            if bound is not None and results:
                results[0].log.append(bound)
            return results
        except Exception as exc:  # noqa: BLE001 -- every failure becomes the one error reply
            out = self._refused("update", exc, msg)
            out.refused_to = owner
            out.count = codec.peek_entry_count(payload, self.limits)
            return [out]

    def _entry_refused(self, index: int, entry: dict[str, Any] | None, exc: BaseException, cid: str) -> Result:
        """The refusal of entry ``index`` of a batch alone: its field under ``updates[<index>]``
        (a refusal of the frame itself, such as not the owner or unknown, names ``.name``;
        a refusal of the samples names ``.samples.<what>``), its message naming the frame."""
        if entry is None:  # refused while decoding: the field and message already name the entry
            out = self._refused("update", exc, None)
            out.refused_to = cid
            return out
        name = entry.get("name")
        err = errors.as_frame_error(exc, "update")
        at = f"updates[{index}]"
        f = err.field
        if isinstance(err, (errors.NotOwnerError, errors.UnknownFrameError)):
            f = "name"
        elif f is not None and f.startswith("sampled."):
            f = "samples." + f[len("sampled."):]
        wrapped = type(err)(f"{at} (frame {name!r}): {err.message}", f"{at}.{f}" if f else at)
        out = self._refused("update", exc, {"client_id": cid, "name": name, "entry": index})  # logs an internal one
        out.error, out.reply = wrapped, codec.error_to_wire(wrapped)
        out.refused_to = cid
        return out

    # ------------------------------------------------------------------ liveliness
    def start(self, alive: Iterable[str], stale_since: dict[str, float] | None = None) -> None:
        """At startup: the clients whose tokens are up; frames of every other owner are stale
        (no events: nobody has subscribed yet). ``stale_since``: when restored frames became
        stale (the snapshot's ``stale_since``); the others stale from now on."""
        with self.lock:
            self.alive.update(alive)
            now = self.clock()
            known = stale_since or {}
            for name in self.tree.frames():
                f = self.tree.frame(name)
                if f.owner is not None and f.owner not in self.alive:
                    f.stale = True
                if f.stale:
                    t0 = known.get(name)
                    self.stale_since[name] = float(t0) if isinstance(t0, (int, float)) and math.isfinite(t0) else now

    def client_up(self, cid: str, announce: bool = True) -> Result:
        """Client ``cid``'s liveliness token appeared: its stale frames are fresh again
        (``fresh`` events if ``announce``)."""
        with self.lock:
            self.alive.add(cid)
            fresh = [n for n in self.tree.frames() if self.tree.frame(n).owner == cid and self.tree.frame(n).stale]
            events = self._set_stale(fresh, False, "fresh" if announce else None)
        return Result(None, events, dirty=bool(fresh),
                      log=[(logging.INFO, "client_up", {"client_id": cid, "frames_fresh": fresh})])

    def client_down(self, cid: str) -> Result:
        """Client ``cid``'s token disappeared: every frame it owns is stale (``stale`` events),
        and its session binding ends."""
        with self.lock:
            self.alive.discard(cid)
            self.sessions.pop(cid, None)
            owned = [n for n in self.tree.frames() if self.tree.frame(n).owner == cid]
            events = self._set_stale(owned, True, "stale")
        return Result(None, events, dirty=bool(owned),
                      log=[(logging.WARNING, "client_down", {"client_id": cid, "frames_stale": owned})])

    def _set_stale(self, names: list[str], stale: bool, event: str | None) -> list[dict[str, Any]]:
        """Flag ``names`` stale or fresh (to be saved), with one ``event`` each unless None."""
        events = []
        for n in names:
            self._mark_stale(n, stale)
            if event is not None:
                events.append(self._event(event, n, stale=stale, frame=self.frame_dict(n)))
        if names:
            self.dirty = True
            self._touch(names)
        return events

    # ------------------------------------------------------------------ late joiners
    def frames_query(self, selector: str, matches: Callable[[str], bool], ancestors: bool = False) -> Result:
        """The late joiners' query on ``P/frames/<selector>``: one ``snapshot`` event per frame.

        Each snapshot carries ``last``, the ``seq`` of the frame's last published event (0 if
        none since this server started): a partial mirror applies the events of that frame
        whose ``prev`` continues from it.

        Parameters
        ----------
        selector : str
            The key expression after ``P/frames/`` (a frame name or a pattern such as ``**``).
        matches : callable
            ``matches(name)``: the query's key expression intersects ``P/frames/<name>``.
        ancestors : bool
            With a plain frame name: also one snapshot of each of its ancestors up to the root
            of the definitions, parent first (zenoh may deliver them in another order), all
            taken under one hold of the lock (one consistent cut). The adapter replies them on
            their own keys (the querier must accept replies on any key).

        Returns
        -------
        Result
            ``replies``: ``(name, frame_definition)`` per matching frame (then its ancestors);
            refused with ``UnknownFrameError`` if ``selector`` is a plain name that matches no frame.
        """
        out = Result()
        with self.lock:
            tree = self.tree
            for name in tree.frames():
                if matches(name):
                    out.replies.append((name, self._snapshot(name)))
            plain = "*" not in selector and "$" not in selector
            if ancestors and plain and len(out.replies) == 1:
                parent = tree.frame(out.replies[0][0]).parent
                while parent is not None:
                    out.replies.append((parent, self._snapshot(parent)))
                    parent = tree.frame(parent).parent
            n_known = len(tree)
        if not out.replies and plain:
            return self._refused("frames", errors.UnknownFrameError(
                f"unknown frame {selector!r} ({n_known} frames known)"), None)
        return out

    def _snapshot(self, name: str) -> dict[str, Any]:
        """The ``snapshot`` event of frame ``name`` (caller holds the lock)."""
        tree = self.tree
        return {"v": 1, "event": "snapshot", "name": name, "seq": self.seq, "server_id": self.server_id,
                "topology_version": tree.topology_version, "frame": self.frame_dict(name),
                "stale": tree.frame(name).stale, "global_frame": tree.global_frame,
                "last": self.frame_seq.get(name, 0)}
