"""The local mirrors of the server's tree: :class:`TreeListener` (the whole tree, like a tf2
listener) and :class:`PartialMirror` (named frames and their ancestors only; see its docstring).

Both answer :class:`~clients.lookup.FrameLookup` in-process, with the same arguments, results
and errors as the server client, so callers switch between them without edits.

Keys the full mirror uses (``P`` is the prefix): one ``P/list`` query for the whole tree, the
subscription ``P/frames/**`` for the server's frame events, ``P/sync`` to check the mirror, and
the liveliness of ``P/server/*``. A partial mirror uses ``P/frames/<name>?ancestors`` queries
and one subscription ``P/frames/<name>`` per frame it holds instead of ``list`` and
``P/frames/**``.

Integrity (the full mirror; the partial mirror's per-frame version is in its docstring): frame
events carry the server's id and a server-wide sequence number. The mirror
applies an event only if it has the current server's id and the next sequence number (a gap or
another server id -> resync), and it keeps the fingerprint (blake2b, 8 bytes, of the event's
exact bytes) of the last :data:`FINGERPRINT_RING` events it applied. A second event with an
applied sequence number and other bytes, an event that does not fit the mirror's tree, or a
``P/sync`` answer (asked every :attr:`TreeListener.VERIFY_INTERVAL_S` while synced) saying the
server is behind the mirror or has another fingerprint for the mirror's last event, is a
*divergence*: counted in :attr:`TreeListener.divergences`, logged as one warning line, and
followed by a resync from the server's ``list``. So a forged event (from a session that is not
the server, where the deployment does not stop it) is undone within a verification interval.

Direct samples (a full mirror made with ``direct=True``): the mirror also subscribes to the
owners' updates, by exact keys: ``P/update/<owner>/<name>`` for each owned frame it holds and
``P/updates/<owner>`` for each owner, kept to the tree by a thread of their own (zenoh
delivers to a wildcard subscriber later), plus ``P/direct``, on which nothing is published,
whose matching status tells the server a direct mirror follows. It applies the samples of an
update the moment it arrives, before the server's event of it, when it holds the frame, the
subscription's owner and frame, the message's ``client_id`` and name and the frame's owner
agree, the update is samples (not a motion) that the frame takes, and the message's
``session`` is the owner's session that the server's events confirmed. The mirror
learns that session from the server: every update is remembered (its session and its samples'
exact bytes, :data:`DIRECT_CANDIDATES` per frame; one of a session not yet confirmed is not
applied), and the server's event carrying exactly those samples confirms the one session that
sent them (the confirmed session's own update keeps it; a replay by two sessions confirms
neither); a frame defined or removed again forgets it. Every sample applied so is *provisional* until the server's event of it arrives:
that event then finds the samples held (the same bits) and changes nothing. A provisional
sample that the server's events pass over (the server refused or never received it), an event
whose samples differ from the provisional ones, another event of a frame holding provisional
samples (a redefinition, a removal, a motion), or a provisional sample older than
:data:`DIRECT_CONFIRM_S` while the mirror follows a live server, is a *rollback*: counted in
:attr:`TreeListener.direct_rollbacks`, logged as one warning line, and followed by a resync. So
the mirror never keeps a sample the server did not take, and what it shows ahead of the
server's event is the owner's own update, checked by the same tree rules the server applies.
After an update of the confirmed session that it did not take (a batch on
``P/updates/<client_id>``, a motion, samples it could not take, or an update that came before
an earlier message of its session: the session's ``seq`` has a gap, which may be a batch still
on its way, as zenoh does not keep the order across two subscriptions; see
:data:`DIRECT_GAP_S`), a frame takes no direct sample until the server's events reach that
update, or for :data:`DIRECT_CONFIRM_S` at most; batches are applied from the server's events
only. The generated access control (``rfm_server.access``) lets every identity subscribe to
the owners' exact update keys and ``P/direct``; under rules that do not, a direct mirror
receives nothing there and follows the server's events alone.
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
import time
from collections import deque
from functools import partial
from typing import Any, Callable, Protocol

import numpy as np
import zenoh

from clients.lookup import FrameLookup, TransformResult, check_order, owned_transform, states_order
from rfm_server.frames import errors
from rfm_server.frames.motion import motion_from_dict
from rfm_server.frames.tree import FrameTree
from rfm_server.protocol import codec

__all__ = ["TreeListener", "PartialMirror", "closest_frames"]


def closest_frames(name: str, known: list[str], most: int = 5) -> list[str]:
    """The known frame names closest to an unknown ``name``, for the message that refuses it:
    the three most similar (:func:`difflib.get_close_matches`, cutoff 0.6), then those under
    ``name/`` (a vehicle's ``v1/nav`` for ``v1``); at most ``most``.

    >>> closest_frames("v1", ["earth", "v1/nav", "v1/body", "v2/nav"])
    ['v1/nav', 'v1/body']
    >>> closest_frames("eartj", ["earth", "moon"])
    ['earth']
    """
    import difflib

    return list(dict.fromkeys(difflib.get_close_matches(name, known, n=3, cutoff=0.6)
                              + [k for k in known if k.startswith(name + "/")]))[:most]


def _add_samples(tree: FrameTree, name: str, s: dict[str, Any]) -> None:
    """:meth:`FrameTree.add_samples` of a samples map as the wire carries it."""
    tree.add_samples(name, s["t"], s["position"], s.get("velocity"), s.get("orientation"), s.get("angular_velocity"))


def _samples_key(samples: dict[str, Any]) -> bytes:
    """The exact bytes of a samples map's arrays (absent ones marked), to compare two sets of
    samples bit for bit."""
    return b"|".join(b"-" if samples.get(k) is None else np.ascontiguousarray(samples[k], dtype=np.float64).tobytes()
                     for k in ("t", "position", "velocity", "orientation", "angular_velocity"))


#: :func:`_samples_key` of one sample of a time and a position given as their float64 bytes
_ONE_SAMPLE_KEY = b"%s|%s|-|-|-"
#: a batch's entry among a frame's remembered updates: no event's samples have these bytes, so
#: it never confirms a session (it makes the frame wait when its session is confirmed)
_BATCH_KEY = b""


def apply_event(tree: FrameTree, ev: dict[str, Any]) -> None:
    """Apply one frame event (``defined``, ``redefined``, ``updated``, ``removed``, ``stale``,
    ``fresh``) to ``tree``; the tree's ``FrameError`` if it does not fit (its sequence is the
    caller's to check)."""
    name = ev["name"]
    kind = ev["event"]
    if kind == "defined":
        tree.add_from_dict(ev["frame"])
    elif kind == "redefined":
        fd = ev["frame"]
        tree.redefine(name, motion=motion_from_dict(fd["motion"]), parent=fd["parent"],
                      length_unit=fd.get("length_unit"), time_unit=fd.get("time_unit"))
        tree.frame(name).metadata = dict(fd.get("metadata") or {})
        tree.set_stale(name, bool(fd.get("stale", False)))
    elif kind == "updated":
        if "samples" in ev:
            _add_samples(tree, name, ev["samples"])
        else:
            tree.update_motion(name, motion_from_dict(ev["motion"]))
    elif kind == "removed":
        tree.remove(name)
    elif kind in ("stale", "fresh"):
        tree.set_stale(name, kind == "stale")


class _ServerLink(Protocol):
    """What the mirror needs of its connection (an :class:`~clients.client.RfmClient`): the
    session it subscribes on, the key prefix, the request path, and the notice that it closed."""

    session: zenoh.Session
    prefix: str

    def request(self, kind: str, msg: dict[str, Any], timeout_s: float | None = None) -> dict[str, Any]: ...

    def _forget_listener(self, lst: "TreeListener") -> None: ...

_LOG = logging.getLogger("rfm.client")
#: pause between attempts to resynchronise while no server answers, and how many attempts are
#: made before waiting for the next server liveliness token (which asks for a resync again)
RESYNC_RETRY_S = 0.1
RESYNC_ATTEMPTS = 100
#: answers a partial mirror asks for again, in one load, when an ancestor they named is gone
#: by the time its subscription is confirmed (a tree changing that fast: after them the worker
#: fetches the frame again)
CONFIRM_REFETCHES = 8
#: events whose fingerprints the mirror keeps (the server keeps as many for ``P/sync``)
FINGERPRINT_RING = 4096
#: seconds a direct sample may stay provisional (no server event of it) while the mirror
#: follows a live server; past it the mirror resynchronises (a rollback)
DIRECT_CONFIRM_S = 2.0
#: direct updates of a session not yet confirmed by the server, remembered per frame (their
#: session and sample times), from which the server's events confirm the owner's session
DIRECT_CANDIDATES = 8
#: a direct mirror takes an owner session's single update on arrival only when every earlier
#: message of the session has come (its ``seq``: one counter for the session's updates and
#: batches, which arrive on separate subscriptions and may be delivered out of order); a gap
#: this old, or of this many messages, counts as filled (a message on a key the mirror does not
#: subscribe, e.g. of a frame it does not hold yet)
DIRECT_GAP_S = 0.5
DIRECT_GAP_MAX = 256
#: owner sessions whose message order a direct mirror follows (the oldest forgotten beyond;
#: with DIRECT_GAP_MAX, at most 262,144 seqs held ahead of gaps in all)
DIRECT_SESSIONS_MAX = 1024
_blake2b = hashlib.blake2b


class TreeListener(FrameLookup):
    """A local copy of the server's tree kept current by subscription.

    One ``list`` query takes the whole tree, then ``<prefix>/frames/**`` events keep it current
    (events carry a server-wide sequence number: a gap or a new server id triggers a resync).
    Divergences from the server (see the module docstring) are detected from the events'
    fingerprints and a ``P/sync`` check every :attr:`VERIFY_INTERVAL_S`, and resynchronised.
    When the server is gone it keeps answering from the mirror; when a server (re)appears it
    resynchronises. :attr:`synced` is set while the mirror follows a live server. Every change
    of the mirror notifies a condition variable, so :meth:`wait_for` returns the moment its
    predicate holds.

    Parameters
    ----------
    client : RfmClient
        The connection whose session and queries the mirror uses (usually made by
        :meth:`RfmClient.listener`).
    direct : bool
        Also apply owners' updates as they arrive, ahead of the server's events (see the module
        docstring, "Direct samples"). Default False: the server's events alone.

    Attributes
    ----------
    direct_applied, direct_rollbacks : int
        Updates applied on arrival (direct), and rollbacks of direct samples (each followed by
        a resync).
    resyncs : int
        Whole-tree loads so far (the first included).
    divergences : int
        Divergences from the server detected (each followed by a resync).
    received_events, received_bytes : int
        Frame events received on the mirror's subscriptions and their payload bytes (its
        update traffic, counted at the subscriber).
    worker_errors : int
        Unexpected exceptions (a bug, not a missing server) in the worker or an event
        callback; each is followed by a resync and the worker goes on (the first since the
        last good resync is logged as an error with its traceback).
    VERIFY_INTERVAL_S : float
        Seconds between two ``P/sync`` checks while synced (settable per listener).
    """

    VERIFY_INTERVAL_S = 1.0

    def __init__(self, client: _ServerLink, direct: bool = False) -> None:
        self.client = client
        self.direct = bool(direct)
        self.direct_applied = 0
        self.direct_rollbacks = 0
        #: per frame: the owner's session the server confirmed; the provisional samples' times
        #: and arrival (monotonic); candidates (session, sample times) not yet confirmed
        self._trusted: dict[str, str] = {}
        #: per frame: the layout of its confirmed session's one-sample updates (decoded by
        #: matching their bytes, codec.OneSampleUpdate)
        self._one_forms: dict[str, codec.OneSampleUpdate] = {}
        self._provisional: dict[str, deque[tuple[float, float]]] = {}
        self._candidates: dict[str, deque[tuple[Any, bytes, float]]] = {}
        self._rollback_pending = False  # a rollback's resync not done yet: events wait for it
        #: per frame: the newest time of an update of the confirmed session not applied on
        #: arrival (inf: a motion), and when it was noted; later direct updates of the frame
        #: wait (take the server's route) until its events reach that time, or for at most
        #: DIRECT_CONFIRM_S
        self._behind: dict[str, tuple[float, float]] = {}
        self.prefix = client.prefix
        self._update_base, self._batch_base = f"{self.prefix}/update/", f"{self.prefix}/updates/"
        #: per owner session: [the seq after its last message in order, the later seqs come
        #: ahead of a gap, when the gap opened (monotonic; 0: none)] (see DIRECT_GAP_S)
        self._seqs: dict[str, list[Any]] = {}
        #: the direct subscriptions (one per owned frame: P/update/<owner>/<name>, and one per
        #: owner: P/updates/<owner>), kept to the tree by a thread of their own; the frames to
        #: look at again (None: all of them)
        self._direct_subs: dict[str, tuple[str, str, Any]] = {}  # name -> (key, owner, subscriber)
        self._direct_owners: dict[str, list[Any]] = {}  # owner -> [frames subscribed, its batch subscriber]
        self._keys_dirty: set[str] | None = None
        self._keys_busy = False
        self._keys_wake = threading.Event()
        self._keys_thread: threading.Thread | None = None
        self.tree: FrameTree | None = None
        self.server_id: str | None = None
        self.last_seq = 0
        self.synced = threading.Event()
        self.resyncs = 0
        self.divergences = 0
        # fingerprints of applied events: slot seq % FINGERPRINT_RING holds (seq, blake2b-8)
        self._ring_seq = [0] * FINGERPRINT_RING
        self._ring_fp = [b""] * FINGERPRINT_RING
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._pending: list[tuple[dict[str, Any], bytes]] = []
        self._syncing = False
        self._closed = False
        self._stop = threading.Event()
        self._resync_lock = threading.Lock()
        self._wake = threading.Event()
        #: frame events received on the mirror's subscriptions (every sample, applied or not)
        #: and their payload bytes: the mirror's update traffic, counted at the subscriber
        self.received_events = 0
        self.received_bytes = 0
        #: events of a term below the client's (``RfmClient.term``, learned from the replies and
        #: acknowledgements of the primary): a deposed primary still publishing, e.g. across a
        #: partition; ignored and counted here. The term of events themselves is not trusted for
        #: this (a forged event of a huge term would make the mirror deaf to the real primary)
        self.lower_term_events = 0
        self._lower_term_warned: set[str] = set()
        #: called (without the lock, from zenoh's or the resync thread) after each change of the
        #: mirror; must be quick and must not block (e.g. put a wake-up on a queue)
        self.on_change: list[Callable[[], None]] = []
        self._decls = self._declarations(client.session)
        #: unexpected exceptions (a bug, not a missing server) in the worker or in an event
        #: callback: each is followed by a resync; the first after a good resync is logged
        #: with its traceback, the repeats before the next good resync at debug level
        self.worker_errors = 0
        self._error_resyncs = -1
        self._worker = threading.Thread(target=self._work, name="rfm-listener", daemon=True)
        if self.direct:
            self._keys_thread = threading.Thread(target=self._keys_loop, name="rfm-direct-keys", daemon=True)
            self._keys_thread.start()
        try:
            self.resync()
        except errors.FrameError:
            self.close()
            raise
        self._worker.start()

    def _declarations(self, s: zenoh.Session) -> list[Any]:
        """The subscriptions of a full mirror: every frame's events and the server's token (and,
        ``direct``, ``P/direct``, on which nothing is published: the server's matching status of
        it tells the server a direct mirror follows; the owners' updates are subscribed frame by
        frame, :meth:`_keys_loop`)."""
        decls = [
            s.declare_subscriber(f"{self.prefix}/frames/**", self._on_event),
            s.liveliness().declare_subscriber(f"{self.prefix}/server/*", self._on_server, history=False),
        ]
        if self.direct:
            decls.append(s.declare_subscriber(f"{self.prefix}/direct", lambda sample: None))
        return decls

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Undeclare the subscriptions and end the resync worker (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._wake.set()
        for d in self._decls:
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        if self._keys_thread is not None:
            self._keys_wake.set()
            if self._keys_thread.is_alive():  # (it stops at its next frame; what it declares after, it ends)
                self._keys_thread.join(timeout=5)
            with self._lock:
                subs = [sub for _, _, sub in self._direct_subs.values()] + [o[1] for o in self._direct_owners.values()]
                self._direct_subs, self._direct_owners = {}, {}
            for d in subs:
                try:
                    d.undeclare()
                except zenoh.ZError:
                    pass
        if self._worker.is_alive():
            self._worker.join(timeout=5)
        with self._changed:
            self._changed.notify_all()
        self.client._forget_listener(self)

    def __enter__(self) -> "TreeListener":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ synchronisation
    def resync(self) -> None:
        """Take the whole tree from the server and replay the events that came meanwhile."""
        with self._resync_lock:
            with self._lock:
                self._syncing = True
                self._pending = []
            try:
                listing = self.client.request("list", {"v": 1})
            except errors.FrameError:
                with self._lock:
                    self._syncing = False
                    self._pending = []
                raise
            frames = listing["frames"]
            root = frames[0]
            tree = FrameTree.from_dicts(
                {"name": root["name"], "length_unit": root["length_unit"], "time_unit": root["time_unit"],
                 "global_frame": listing["global_frame"]},
                frames[1:],
            )
            for d in frames:
                if d.get("stale"):
                    tree.set_stale(d["name"], True)
            with self._changed:
                self.tree = tree
                self.server_id = listing.get("server_id")
                self.last_seq = listing.get("seq", 0)
                pending, self._pending, self._syncing = self._pending, [], False
                self.resyncs += 1
                self._ring_seq = [0] * FINGERPRINT_RING  # what the listing holds has no fingerprint
                self._provisional.clear()  # the listing holds what the server took, nothing else
                self._candidates.clear()
                self._behind.clear()
                self._rollback_pending = False
                if self.direct:  # another tree: its owned frames' subscriptions looked at again
                    self._keys_dirty = None
                    self._keys_wake.set()
                for ev, fp in pending:
                    self._apply(ev, fp)
                self.synced.set()
                self._changed.notify_all()
            self._notify()

    def _work(self) -> None:
        """The worker thread: :meth:`_run`, started again after an unexpected exception (logged,
        then a resync), so a bug never leaves a mirror without its worker; the pause before
        the next attempt doubles while the exceptions repeat (at most 5 s)."""
        pause = RESYNC_RETRY_S
        while not self._closed:
            try:
                self._run()
                return
            except Exception as exc:  # noqa: BLE001 - a bug in the mirror: resync rather than die
                if self._unexpected("worker", exc):
                    pause = RESYNC_RETRY_S
                else:
                    pause = min(pause * 2, 5.0)
                self._stop.wait(pause)

    def _unexpected(self, where: str, exc: BaseException) -> bool:
        """An unexpected exception in the worker or an event callback: counted, the mirror
        resynchronised; logged with its traceback if it is the first since the last good
        resync (returns True then), else at debug level."""
        with self._changed:
            self.worker_errors += 1
            first = self._error_resyncs != self.resyncs
            self._error_resyncs = self.resyncs
            if where == "worker":  # its load unwound: no resync under way (a callback's may be)
                self._syncing = False
            self._request_resync()
            self._changed.notify_all()
        if first:
            _LOG.error("mirror %s failed (%s: %s): resynchronising from the server", where,
                       type(exc).__name__, exc, exc_info=exc)
        else:
            _LOG.debug("mirror %s failed again (%s: %s)", where, type(exc).__name__, exc)
        return first

    def _run(self) -> None:
        next_check = time.monotonic() + self.VERIFY_INTERVAL_S
        while not self._closed:
            if not self._wake.wait(max(next_check - time.monotonic(), 0.0)):
                next_check = time.monotonic() + self.VERIFY_INTERVAL_S
                if self.direct:
                    self._check_provisional()
                try:
                    self.verify()
                except errors.FrameError as exc:  # no answer: the server's token tells if it went
                    _LOG.debug("mirror check skipped: %s", exc)
                except zenoh.ZError:  # the session is closing under us
                    return
                continue
            self._wake.clear()
            for _ in range(RESYNC_ATTEMPTS):
                if self._closed:
                    return
                try:
                    self.resync()
                    break
                except errors.FrameError:  # no server yet: try again (close() interrupts the pause)
                    self._stop.wait(RESYNC_RETRY_S)
                except zenoh.ZError:  # the session is closing under us
                    return

    def verify(self) -> bool:
        """Check the mirror against the server once (``P/sync`` with the mirror's last sequence
        number): a server behind the mirror, or another fingerprint for the mirror's last event,
        is a divergence (counted, logged, resynchronised). Returns whether the mirror agreed (or
        could not be checked: not synced, or a resync came meanwhile). Called every
        :attr:`VERIFY_INTERVAL_S` by the listener's worker; its errors are the query's."""
        with self._lock:
            if self._syncing or not self.synced.is_set() or self.tree is None:
                return True
            sid, seq, gen = self.server_id, self.last_seq, self.resyncs
            slot = seq % FINGERPRINT_RING
            fp = self._ring_fp[slot] if seq and self._ring_seq[slot] == seq else None
        reply = self.client.request("sync", {"v": 1, "seq": seq}, timeout_s=max(self.VERIFY_INTERVAL_S, 1.0))
        with self._changed:
            if gen != self.resyncs or sid != self.server_id or self._syncing:
                return True  # the mirror was reloaded meanwhile
            if reply["server_id"] != sid:
                self._request_resync()  # another server: as for its events
                return True
            if seq > reply["seq"]:
                self._diverged(f"the mirror is at event {seq}, the server at {reply['seq']}")
                return False
            theirs = reply.get("fingerprint")
            if fp is not None and theirs is not None and theirs != fp.hex():
                self._diverged(f"event {seq} applied by the mirror is not the server's")
                return False
        return True

    def _diverged(self, why: str) -> None:
        """A divergence from the server (lock held): count it, say it, resync."""
        self.divergences += 1
        _LOG.warning("mirror diverged from the server (%s): resynchronising", why)
        self._request_resync()
        self._changed.notify_all()

    def _request_resync(self) -> None:
        self.synced.clear()
        self._wake.set()

    def _on_server(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            sid = str(sample.key_expr).rsplit("/", 1)[-1]
            if sid != self.server_id:
                self._request_resync()
        else:
            self.synced.clear()

    def _received(self, sample: zenoh.Sample) -> tuple[dict[str, Any], bytes] | None:
        """A frame event received: counted, decoded, with its fingerprint; None for a malformed
        one (a warning) or a snapshot (another querier's answer)."""
        raw = sample.payload.to_bytes()
        with self._lock:
            self.received_events += 1
            self.received_bytes += len(raw)
        try:
            ev = codec.decode(raw, "frame_definition")
        except errors.FrameError as exc:
            _LOG.warning("ignored a malformed frame event on %s: %s", sample.key_expr, exc)
            return None
        if ev["event"] == "snapshot":
            return None
        term = ev.get("term")
        if term is not None:
            with self._lock:
                known = getattr(self.client, "term", 0) or 0
                if term < known:  # a deposed primary's event: not the state this mirror follows
                    self.lower_term_events += 1
                    sid = str(ev.get("server_id"))
                    if sid not in self._lower_term_warned and len(self._lower_term_warned) < 64:
                        self._lower_term_warned.add(sid)
                        _LOG.warning("ignoring frame events of server %s: its term %d is below term %d, that of "
                                     "the primary this mirror follows", sid, term, known)
                    return None
        return ev, _blake2b(raw, digest_size=8).digest()

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            got = self._received(sample)
            if got is None:
                return
            ev, fp = got
            with self._changed:
                if self._syncing:
                    self._pending.append((ev, fp))
                    return
                self._apply(ev, fp)
                self._changed.notify_all()
        except Exception as exc:  # noqa: BLE001 - a bug in the mirror: resync rather than drift
            self._unexpected("event callback", exc)
            return
        self._notify()

    def _notify(self) -> None:
        for hook in list(self.on_change):
            hook()

    def _apply(self, ev: dict[str, Any], fp: bytes) -> None:
        """Apply one event (``fp``: the fingerprint of its bytes) to the mirror (lock held);
        another server id or a gap -> resync; a divergence -> counted, resync."""
        if ev["server_id"] != self.server_id:
            self._request_resync()
            return
        seq = ev["seq"]
        slot = seq % FINGERPRINT_RING
        if seq <= self.last_seq:  # seen already: the same bytes, or one of the two is not the server's
            if self._ring_seq[slot] == seq and self._ring_fp[slot] != fp:
                self._diverged(f"two different events {seq}")
            return
        if seq != self.last_seq + 1:
            self._request_resync()
            return
        self.last_seq = seq
        self._ring_seq[slot] = seq
        self._ring_fp[slot] = fp
        tree = self.tree
        assert tree is not None
        if self.direct and ev["event"] in ("defined", "redefined", "removed"):
            self._frame_keys_changed(ev["name"], ev["event"] == "removed")
        try:
            if self.direct and self._direct_event(tree, ev):
                return
            apply_event(tree, ev)
        except errors.FrameError as exc:
            self._diverged(f"event {seq} ({ev['event']} {ev['name']!r}) does not fit the mirror: {exc}")

    # ------------------------------------------------------------------ direct subscriptions
    def _frame_keys_changed(self, name: str, removed: bool) -> None:
        """The frame ``name`` was defined, redefined or removed (lock held): its direct
        subscription is looked at again (a removal may take frames below it: all of them)."""
        if removed:
            self._keys_dirty = None
        elif self._keys_dirty is not None:
            self._keys_dirty.add(name)
        self._keys_wake.set()

    def _keys_loop(self) -> None:
        """The direct mirror's subscriptions thread: one exact key per owned frame the tree
        holds (``P/update/<owner>/<name>``) and one per owner (``P/updates/<owner>``, its
        batches), declared and undeclared as the tree changes, never on zenoh's callbacks nor
        under the mirror's lock. Exact keys, not one ``P/update$*/**``: zenoh delivers a sample
        to a wildcard subscriber tens of microseconds later (``bench/bench_latency.py``, route
        bare wildcard against bare session)."""
        while True:
            self._keys_wake.wait()
            self._keys_wake.clear()
            if self._closed:
                return
            try:
                self._reconcile_keys()
            except zenoh.ZError as exc:
                if self._closed:
                    return
                _LOG.warning("direct subscriptions not updated (%s): trying again at the next change", exc)
                with self._changed:
                    self._keys_dirty, self._keys_busy = None, False
                    self._changed.notify_all()
            except Exception as exc:  # noqa: BLE001 - a bug in the mirror: resync rather than die
                with self._changed:
                    self._keys_busy = False
                self._unexpected("direct subscriptions", exc)

    def _reconcile_keys(self) -> None:
        s = self.client.session
        with self._lock:
            tree, dirty = self.tree, self._keys_dirty
            self._keys_dirty, self._keys_busy = set(), True
            names = (set(tree.frames()) | set(self._direct_subs)) if tree is not None and dirty is None \
                else (dirty or set())
            wanted = {}
            for n in names:
                owner = tree.frame(n).owner if tree is not None and n in tree else None
                wanted[n] = (f"{self._update_base}{owner}/{n}", owner) if owner else None
        for n, want in wanted.items():
            if self._closed:
                return  # (close() undeclares what is declared; nothing more is)
            cur = self._direct_subs.get(n)
            if want is not None and cur is not None and cur[0] == want[0]:
                continue
            if cur is not None:
                with self._lock:
                    self._direct_subs.pop(n, None)
                self._undeclare_quietly(cur[2])
                self._owner_key(cur[1], -1)
            if want is not None:
                sub = s.declare_subscriber(want[0], partial(self._on_direct, want[1], n))
                with self._lock:
                    closed = self._closed
                    if not closed:
                        self._direct_subs[n] = (want[0], want[1], sub)
                if closed:  # close() collected the subscriptions meanwhile: this one is the thread's to end
                    self._undeclare_quietly(sub)
                    return
                self._owner_key(want[1], +1)
        with self._changed:
            self._keys_busy = False
            self._changed.notify_all()

    def _owner_key(self, owner: str, change: int) -> None:
        """One frame of ``owner`` more (+1) or fewer (-1) subscribed: its batch key
        subscribed with its first frame, undeclared with its last."""
        got = self._direct_owners.get(owner)
        if got is None:
            if change > 0:
                sub = self.client.session.declare_subscriber(f"{self._batch_base}{owner}",
                                                             partial(self._on_direct_batch, owner))
                with self._lock:
                    closed = self._closed
                    if not closed:
                        self._direct_owners[owner] = [change, sub]
                if closed:
                    self._undeclare_quietly(sub)
            return
        got[0] += change
        if got[0] <= 0:
            with self._lock:
                self._direct_owners.pop(owner, None)
            self._undeclare_quietly(got[1])

    @staticmethod
    def _undeclare_quietly(decl: Any) -> None:
        try:
            decl.undeclare()
        except zenoh.ZError:
            pass

    @property
    def direct_keys(self) -> list[str]:
        """The owners' update keys a direct mirror subscribes now, sorted."""
        with self._lock:
            return sorted([k for k, _, _ in self._direct_subs.values()]
                          + [f"{self._batch_base}{o}" for o in self._direct_owners])

    def wait_direct_keys(self, timeout_s: float = 5.0) -> bool:
        """Wait until a direct mirror's subscriptions follow its tree as it is now (every
        owned frame's key declared, those of frames gone undeclared); False at the deadline."""
        with self._changed:
            return self._changed.wait_for(
                lambda: self._closed or (self._keys_dirty == set() and not self._keys_busy), timeout_s)

    def _in_order(self, session: Any, seq: Any) -> bool:
        """Note message ``seq`` of an owner ``session`` (lock held); whether every earlier one
        of the session has come (each session's first message counts as in order; a gap older
        than :data:`DIRECT_GAP_S`, or of more than :data:`DIRECT_GAP_MAX` messages, as
        filled). A message of no session, or of a ``seq`` that is not an integer, is never
        taken on arrival (it is not trusted either)."""
        if not isinstance(session, str) or type(seq) is not int:
            return False
        st = self._seqs.get(session)
        if st is None:
            if len(self._seqs) >= DIRECT_SESSIONS_MAX:
                del self._seqs[next(iter(self._seqs))]
            self._seqs[session] = [seq + 1, set(), 0.0]
            return True
        nxt, ahead = st[0], st[1]
        if seq == nxt:
            nxt += 1
            while nxt in ahead:
                ahead.discard(nxt)
                nxt += 1
            st[0] = nxt
            if not ahead:
                st[2] = 0.0
            return True
        if seq < nxt:
            return True  # (its earlier ones came before the ones it follows)
        ahead.add(seq)
        now = time.monotonic()
        if not st[2]:
            st[2] = now
        if now - st[2] >= DIRECT_GAP_S or len(ahead) > DIRECT_GAP_MAX:
            st[0], st[1], st[2] = max(ahead) + 1, set(), 0.0
            return True
        return False

    # ------------------------------------------------------------------ direct samples
    def _on_direct(self, cid: str, name: str, sample: zenoh.Sample) -> None:
        """An update of owner ``cid``'s frame ``name``, on ``P/update/<cid>/<name>``, the
        frame's own subscription (``direct``; the subscription gives both, so nothing here
        reads the key): its samples applied now when the mirror may (module docstring), else
        left to the server's event."""
        try:
            if self._direct_update(cid, name, sample.payload.to_bytes()):
                self._notify()
        except Exception as exc:  # noqa: BLE001 - a bug in the mirror: resync rather than drift
            self._unexpected("direct update callback", exc)

    def _on_direct_batch(self, cid: str, sample: zenoh.Sample) -> None:
        """A batch of owner ``cid``'s updates, on ``P/updates/<cid>``: see :meth:`_direct_batch`."""
        try:
            self._direct_batch(cid, sample.payload.to_bytes())
        except Exception as exc:  # noqa: BLE001 - a bug in the mirror: resync rather than drift
            self._unexpected("direct batch callback", exc)

    def _direct_update(self, cid: str, name: str, raw: bytes) -> bool:
        """Apply one update of owner ``cid``'s frame ``name`` if the mirror may; True if it
        changed the mirror. One sample of a time and a position (what ``update()`` sends for one
        sample) takes a path without numpy calls; anything else, or that sample where it does
        not simply follow the frame's last one, the general path."""
        # one sample of a time and a position: read from the bytes of the confirmed session's
        # layout, else decoded without numpy; anything else decoded in full
        form = self._one_forms.get(name)
        got = form.match(raw) if form is not None and form.client_id == cid else None
        s: dict[str, Any] | None = None
        if got is not None:
            one, session, (seq, t, t_data, p_data) = True, form.session, got
        else:
            decoded = codec.decode_one_sample_update(raw)
            one = decoded is not None
            if decoded is not None:
                msg, t, t_data, p_data = decoded
            else:
                try:
                    msg = codec.decode(raw, "frame_update")
                except errors.FrameError:
                    return False  # the server refuses it and tells its sender
                s = msg.get("samples")
            if msg["client_id"] != cid or msg["name"] != name:
                return False
            session, seq = msg.get("session"), msg.get("seq")
        with self._lock:  # (the lock of self._changed, entered without the Condition's Python frames)
            st = self._seqs.get(session) if got is not None else None
            if st is not None and seq == st[0] and not st[1]:  # (_in_order's common case, inline: the
                st[0] = seq + 1                                # next message, none ahead of a gap)
                in_order = True
            else:
                in_order = self._in_order(session, seq)
            tree = self.tree
            if tree is None or self._syncing or self._rollback_pending or not self.synced.is_set():
                return False
            target = tree.sampled_frame(name)
            if target is None:  # unknown, or takes no samples as the mirror holds it
                if name not in tree or tree.frame(name).owner != cid:
                    return False
            elif target[0].owner != cid:
                return False
            trusted = session is not None and self._trusted.get(name) == session
            if not one and s is None:  # a motion: the frame's samples wait for its event
                if trusted:
                    self._behind[name] = (math.inf, time.monotonic())
                return False
            if one:
                last, held_key = t, _ONE_SAMPLE_KEY % (t_data, p_data)
            else:
                last, held_key = s["t"].tolist()[-1], _samples_key(s)
            # remembered (the confirmed session's too): the server's event may confirm a session
            cands = self._candidates.get(name)
            if cands is None:
                cands = self._candidates[name] = deque(maxlen=DIRECT_CANDIDATES)
            cands.append((session, held_key, last))
            if not trusted:
                return False
            if not in_order:  # an earlier message of the session (a batch?) has not come yet: events first
                self._wait_for_event(name, last)
                return False
            if one:
                if got is None and (form is None or form.session != session or form.client_id != cid
                                    or form.sent != ("sent" in msg)):  # the layout of its next ones
                    self._one_forms[name] = codec.OneSampleUpdate(name, cid, session, "sent" in msg)
                row = np.frombuffer(p_data)  # (t and row finite: checked by the layout or the decoder)
                if target is not None and name not in self._behind:  # (_may_apply, inline)
                    motion, prov = target[1], self._provisional.get(name)
                    if prov is None:
                        prov = self._provisional_of(name)
                    if (motion.max_samples is None or len(prov) < motion.max_samples // 2) and \
                            tree.append_checked_sample_to(motion, t, row) is not None:
                        prov.append((t, time.monotonic()))
                        self.direct_applied += 1  # (_applied_direct, inline)
                        self._direct_applied(name, (t,))
                        self._changed.notify_all()
                        return True
                s = {"t": np.frombuffer(t_data), "position": row.reshape(1, 3)}
            rest = tree.unheld(name, s)
            if rest is None:
                return False  # held already (the server's event came first)
            cap = target[1].max_samples if target is not None else None
            if not self._may_apply(cap, name, len(rest["t"])):
                self._wait_for_event(name, last)  # this frame's later updates wait for its event
                return False
            try:
                _add_samples(tree, name, rest)
            except errors.FrameError:  # not for this frame as the mirror holds it: the server decides
                self._wait_for_event(name, last)
                return False
            ts = rest["t"].tolist()
            now = time.monotonic()
            self._provisional_of(name).extend((t, now) for t in ts)
            self._applied_direct(name, ts)
        return True

    def _provisional_of(self, name: str) -> deque[tuple[float, float]]:
        """The provisional samples of ``name`` (times and arrival), made on first use (lock held)."""
        prov = self._provisional.get(name)
        if prov is None:
            prov = self._provisional[name] = deque()
        return prov

    def _applied_direct(self, name: str, ts: Any) -> None:
        """Direct samples at times ``ts`` were applied to ``name`` and noted provisional (lock
        held): counted, the hook called, waiters woken."""
        self.direct_applied += 1
        self._direct_applied(name, ts)
        self._changed.notify_all()

    def _direct_batch(self, cid: str, raw: bytes) -> None:
        """A batch of owner ``cid``'s updates: not applied on arrival, but the frames it names
        take no direct sample until the server's events of it arrive (so a later single update
        never goes ahead of it)."""
        try:
            msg, entries = codec.decode_update_batch(raw)
        except errors.FrameError:
            return
        if msg["client_id"] != cid:
            return
        session = msg.get("session")
        with self._changed:
            self._in_order(session, msg.get("seq"))
            for be in entries:
                e = be.entry
                if be.error is not None or e is None or session is None:
                    continue
                name, last = e["name"], float(e["samples"]["t"][-1]) if "samples" in e else math.inf
                if self._trusted.get(name) == session:
                    self._wait_for_event(name, last)
                else:  # remembered: if its session is confirmed before its event, the frame waits for it
                    cands = self._candidates.get(name)
                    if cands is None:
                        cands = self._candidates[name] = deque(maxlen=DIRECT_CANDIDATES)
                    cands.append((session, _BATCH_KEY, last))

    def _wait_for_event(self, name: str, t: float) -> None:
        """Direct samples of ``name`` wait until the server's events reach time ``t`` (lock held)."""
        old = self._behind.get(name)
        self._behind[name] = (max(t, old[0]) if old else t, time.monotonic())

    def _may_apply(self, cap: int | None, name: str, n: int) -> bool:
        """Whether ``n`` direct samples of ``name`` (not held, of the confirmed session; ``cap``
        the ``max_samples`` of its sampled motion) may be applied now (lock held): no earlier
        update of the frame waits for the server's event, and the provisional samples stay
        within half the frame's window (so the window never drops one before its event comes)."""
        if name in self._behind:
            return False
        prov = self._provisional.get(name)
        return cap is None or (len(prov) if prov else 0) + n <= cap // 2

    def _direct_applied(self, name: str, ts: Any) -> None:
        """Called (lock held) after direct samples of ``name`` at times ``ts`` (a sequence of
        floats) were applied: a hook for instrumentation; must be quick."""

    def _direct_event(self, tree: FrameTree, ev: dict[str, Any]) -> bool:
        """The server's event ``ev`` seen against the direct samples (lock held): True if it was
        dealt with here (its samples held already, the rest appended; or a rollback), False to
        apply it as usual. Confirms an owner's session from the candidates."""
        if self._rollback_pending:
            return True  # the resync on its way reloads the tree
        name, kind = ev["name"], ev["event"]
        prov = self._provisional.get(name)
        samples = ev.get("samples") if kind == "updated" else None
        if samples is None:
            if kind != "updated":
                # defined, removed or redefined, or its owner gone or back (stale, fresh: perhaps
                # in a new session): the owner's session is learnt again from an event of its own
                # update, so an old session's id, which anyone may have read, is trusted no more
                self._trusted.pop(name, None)
                self._one_forms.pop(name, None)
            if kind in ("defined", "removed"):
                self._behind.pop(name, None)
            elif kind == "updated":  # the motion its owner published: samples may go direct again
                self._behind.pop(name, None)
            self._candidates.pop(name, None)
            if prov and kind not in ("stale", "fresh"):
                self._rollback(f"{kind} event of {name!r} while it holds direct samples")
                return True
            return False
        ts = samples["t"].tolist()
        cands = self._candidates.get(name)
        if cands:
            self._confirm_session(name, samples, ts, cands)
        if prov:
            last, given = ts[-1], set(ts)
            while prov and prov[0][0] <= last:
                t, _ = prov.popleft()
                if t not in given:
                    self._rollback(f"direct sample of {name!r} at {t!r} not taken by the server")
                    return True
        rest = tree.unheld(name, samples)
        if rest is not None:
            try:
                _add_samples(tree, name, rest)
            except errors.FrameError as exc:
                if prov is not None:  # the direct samples held differ from the server's
                    self._rollback(f"event of {name!r} does not fit its direct samples ({exc})")
                    return True
                raise
        behind = self._behind.get(name)
        if behind is not None and ts[-1] >= behind[0]:
            del self._behind[name]
        return True

    def _confirm_session(self, name: str, samples: dict[str, Any], ts: list[float],
                         cands: deque[tuple[Any, bytes, float]]) -> None:
        """The server's event of ``name`` carries ``samples``: the one session whose remembered
        update held exactly those samples (every array, bit for bit) is the frame's confirmed
        session; two sessions that sent them (a replay by another session) confirm neither.
        An event matching the confirmed session's own update keeps it, whoever else sent the
        same samples. The newly confirmed session's remembered updates after the event wait for
        their own events."""
        key = _samples_key(samples)
        sessions = {sess for sess, k, _ in cands if k == key}
        if self._trusted.get(name) in sessions or len(sessions) != 1:
            return  # the confirmed session's own update (whoever replayed it), or ambiguous
        (session,) = sessions
        self._trusted[name] = session
        later = [t for sess, _, t in cands if sess == session and t > ts[-1]]
        cands.clear()
        if later:
            self._wait_for_event(name, max(later))

    def _rollback(self, why: str) -> None:
        """Direct samples the server did not take (lock held): count, say, resync."""
        self.direct_rollbacks += 1
        _LOG.warning("mirror rolls back direct samples (%s): resynchronising", why)
        self._provisional.clear()
        self._rollback_pending = True
        self._request_resync()
        self._changed.notify_all()

    def _check_provisional(self) -> None:
        """Roll back if a direct sample waited more than :data:`DIRECT_CONFIRM_S` for the
        server's event while the mirror follows a live server."""
        with self._changed:
            if self._syncing or not self.synced.is_set():
                return
            now = time.monotonic()
            for name in [n for n, (_, since) in self._behind.items() if now - since > DIRECT_CONFIRM_S]:
                del self._behind[name]  # an update the server never published (refused): wait no more
            for name, prov in self._provisional.items():
                if prov and now - prov[0][1] > DIRECT_CONFIRM_S:
                    self._rollback(f"direct sample of {name!r} at {prov[0][0]!r} not confirmed by the server "
                                   f"within {DIRECT_CONFIRM_S:g} s")
                    return

    def wait_synced(self, timeout_s: float = 10.0) -> bool:
        """Wait until the mirror follows a live server; False at the deadline."""
        return self.synced.wait(timeout_s)

    def wait_for(self, predicate: Callable[[FrameTree], Any], timeout_s: float = 5.0) -> bool:
        """Wait until ``predicate(tree)`` is true on the mirror, for at most ``timeout_s`` seconds.

        The predicate runs under the mirror's lock, once now and again after each change of the
        mirror (an applied event or a resync); it must not block. Returns whether it held.
        """
        with self._changed:
            return self._changed.wait_for(
                lambda: self._closed or (self.tree is not None and bool(predicate(self.tree))), timeout_s
            ) and not self._closed

    # ------------------------------------------------------------------ lookups (in-process)
    def _hold(self, *named: tuple[str, Any]) -> None:
        """Make sure the mirror holds the frames a lookup names (``(field, name)`` pairs): a
        full mirror holds every frame; a :class:`PartialMirror` widens itself."""

    def _current(self) -> FrameTree:
        if self.tree is None:
            raise errors.ServerUnavailableError("the mirror holds no tree yet (no server answered)")
        return self.tree

    def lookup(self, target: str, source: str, t: float, order: int = 2) -> TransformResult:
        """Like :meth:`RfmClient.lookup <clients.client.RfmClient.lookup>`, answered from the
        mirror (see :meth:`clients.lookup.FrameLookup.lookup`)."""
        order = check_order(order)
        self._hold(("target", target), ("source", source))
        with self._lock:
            tree = self._current()
            frames = tree.path_frames(target, source)
            T = tree.transform(target, source, t, order)
            if not (np.isfinite(T.offset).all() and np.isfinite(T.matrix).all()):
                codec.check_transform_finite(tree, target, source, float(t), T)  # refused as the server does
            return TransformResult(owned_transform(T), [f.name for f in frames],
                                   [f.name for f in frames if f.stale], tree.topology_version)

    def transform(self, target: str, source: str, t: float, states: Any, *, keep_dtype: bool = False) -> np.ndarray:
        """Like :meth:`RfmClient.transform <clients.client.RfmClient.transform>`, answered from
        the mirror (see :meth:`clients.lookup.FrameLookup.transform`)."""
        x, order = states_order(states)
        self._hold(("target", target), ("source", source))
        with self._lock:
            tree = self._current()
            T = tree.transform(target, source, t, order)
            with np.errstate(over="ignore", invalid="ignore"):  # a non-finite result is refused just below
                out = T.apply(x, keep_dtype=keep_dtype)
                finite = math.isfinite(out.sum())  # a sum that overflows is checked exactly below
            if not finite:
                codec.check_transform_finite(tree, target, source, float(t), T, out, keep_dtype)  # as the server
            return out

    def path(self, target: str, source: str) -> list[str]:
        """Frame names from ``source`` to ``target`` through their shared node."""
        self._hold(("target", target), ("source", source))
        with self._lock:
            return self._current().path(target, source)

    def kinematics(self, nav: str, inertial: str, t: float) -> Any:
        """Like :meth:`RfmClient.kinematics <clients.client.RfmClient.kinematics>`, computed from
        the mirror (:func:`~rfm_server.dynamics.frame_kinematics` on the local tree: both sides
        in their own frame's units)."""
        from rfm_server.dynamics import frame_kinematics

        self._hold(("nav", nav), ("inertial", inertial))
        with self._lock:
            return frame_kinematics(self._current(), nav, inertial, t)

    def kinematics_as_served(self, nav: str, inertial: str, t: float) -> Any:
        """What :meth:`RfmClient.kinematics <clients.client.RfmClient.kinematics>` returns (both
        sides in ``nav``'s units), computed from the mirror by the server's own code
        (:func:`~rfm_server.protocol.kinematics.handle_kinematics_request`): the same numbers
        as the server's answer on the same tree."""
        from rfm_server.protocol.kinematics import handle_kinematics_request, kinematics_from_reply

        self._hold(("nav", nav), ("inertial", inertial))
        with self._lock:
            reply = handle_kinematics_request(self._current(), {"v": 1, "nav": nav, "inertial": inertial, "t": float(t)})
        codec.check_finite(reply, "kinematics")  # refused as the server does
        return kinematics_from_reply(reply)

    def frames(self) -> list[str]:
        """Names of the mirrored tree, parents first."""
        with self._lock:
            return self._current().frames()

    def definition(self, name: str) -> dict[str, Any]:
        """The mirrored definition of ``name`` (``name``, ``parent``, ``motion``, units,
        ``metadata``...), as the server lists it; ``UnknownFrameError`` if the mirror lacks it."""
        self._hold(("name", name))
        with self._lock:
            return self._current().frame_to_dict(name)

    def is_stale(self, name: str) -> bool:
        """Whether the mirror holds ``name`` as stale (its owner has gone)."""
        self._hold(("name", name))
        with self._lock:
            return bool(self._current().frame(name).stale)

    def __contains__(self, name: object) -> bool:
        with self._lock:
            return self.tree is not None and name in self.tree


#: most frames a :class:`PartialMirror` holds (its named frames, their ancestors and the global
#: frame's), so most subscriptions it declares: one per frame held; a follow or a widening
#: beyond it is refused (``LimitExceededError``, field ``follow``)
PARTIAL_MAX_FRAMES = 1000


class PartialMirror(TreeListener):
    """A local mirror of the frames it names and their ancestors only (usually made by
    :meth:`RfmClient.listener(frames=[...]) <clients.client.RfmClient.listener>`).

    It subscribes to ``P/frames/<name>`` exactly, one subscription per frame held, so the
    events of other frames never reach it (a frame named ``v1/nav`` below a followed ``v1``
    is not received: the key is not a wildcard). It loads them with one query
    ``P/frames/<name>?ancestors`` per named frame (the frame and its ancestors, one consistent
    cut, each snapshot with ``last``: the seq of the frame's last event), subscribing before it
    asks: zenoh carries a session's declaration ahead of its later query on the same route, so
    every event published after the snapshot's cut reaches the subscription (an ancestor learnt
    from the answer is subscribed after it, then fetched once more). The global frame's ancestry
    is held too: it orients every path, so lookups are the full mirror's code on the same
    definitions and the same orientation, and the answers are the same bits.

    Per-frame chains: every event carries ``prev``, the seq of the server's previous event for
    that name. An event is applied only if ``prev`` is the seq of the last event the mirror
    holds for the frame; otherwise (an event lost, or a forged one applied before) the mirror
    fetches that frame again (its events buffered meanwhile, then replayed in the server's order
    across the frames fetched, dropping no frame until all are replayed), counted in
    :attr:`refetches`. An ancestor that the first answer named and that is gone when its
    subscription is confirmed makes the mirror ask for the whole set again (that answer's cut
    predates the ancestor's subscription). An event with a seq already held is ignored, or a divergence if its bytes
    differ from those applied (the fingerprints of the full mirror, per seq). The periodic
    ``P/sync`` check of the full mirror runs on the newest event applied (a mirror ahead of the
    server, or another fingerprint: divergence, then the followed set is loaded again).

    Structure: a followed frame re-parented under a frame not held, or defined again under one,
    widens the mirror to the new ancestors (the frame fetched again with them); frames no longer
    an ancestor of a followed frame (or of the global frame) are dropped with their
    subscriptions. A followed frame that is removed stays followed (its key subscribed): the
    mirror lacks it (``UnknownFrameError``) until it is defined again. A new server id (a
    restarted server) loads the followed set again.

    Widening: :meth:`follow` adds names; a lookup naming a frame the mirror does not hold
    follows it first (one query round trip; when it brings a branch not held, the new
    ancestors' subscriptions are confirmed by the worker with one more fetch, their events
    buffered meanwhile), then answers locally. A name the server does not know is refused with
    ``UnknownFrameError`` (nothing followed): a mirror does not wait for frames that do not
    exist; follow them once they do.

    Parameters
    ----------
    client : RfmClient
        The connection whose session and queries the mirror uses.
    follow : iterable of str
        The frames to follow (may be empty: the mirror then holds the global frame's ancestry
        and widens on demand).
    max_frames : int
        Most frames held (:data:`PARTIAL_MAX_FRAMES`).

    Attributes
    ----------
    followed : list of str
        The names followed (given or widened to), in order.
    refetches : int
        Frames fetched again because their chain broke or an event did not fit.
    widenings : int
        Follows after the first load (explicit or by a lookup).
    """

    def __init__(self, client: _ServerLink, follow: Any = (), max_frames: int = PARTIAL_MAX_FRAMES) -> None:
        from rfm_server.frames.names import validate_frame_name

        if isinstance(follow, str):
            follow = [follow]
        names = [validate_frame_name(n, "follow") for n in follow]
        if isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1:
            raise errors.InvalidMessageError(f"max_frames must be a positive integer, got {max_frames!r}", "max_frames")
        self.max_frames = max_frames
        self._followed: dict[str, None] = dict.fromkeys(names)
        self._subs: dict[str, Any] = {}  # name -> its subscriber (None while being declared)
        self._loading: dict[str, list[tuple[dict[str, Any], bytes]]] = {}  # name -> events buffered
        self._refetch: set[str] = set()
        self._undeclare: list[Any] = []
        self._want_resync = False
        self._fetch_lock = threading.RLock()
        #: name -> seq of the last event the mirror holds for it (a snapshot's ``last`` or an event's seq)
        self.frame_seq: dict[str, int] = {}
        self.global_frame: str | None = None
        self.refetches = 0
        self.widenings = 0
        self._warned_no_prev = False
        self._replaying = False  # replaying buffered events in _merge: no prune until its end
        super().__init__(client)

    @property
    def followed(self) -> list[str]:
        with self._lock:
            return list(self._followed)

    @property
    def subscriptions(self) -> int:
        """Frame keys subscribed now (one per frame held, and per followed frame absent)."""
        with self._lock:
            return len(self._subs)

    def _declarations(self, s: zenoh.Session) -> list[Any]:
        return [s.liveliness().declare_subscriber(f"{self.prefix}/server/*", self._on_server, history=False)]

    def close(self) -> None:
        if self._closed:
            return
        super().close()
        with self._lock:
            subs = [d for d in self._subs.values() if d is not None] + self._undeclare
            self._subs, self._undeclare = {}, []
        for d in subs:
            try:
                d.undeclare()
            except zenoh.ZError:
                pass

    # ------------------------------------------------------------------ following
    def follow(self, names: Any) -> list[str]:
        """Follow ``names`` too (with their ancestors); returns the names newly followed.

        Raises
        ------
        InvalidNameError
            A name that is not a frame name (field ``follow``).
        UnknownFrameError
            The server knows no frame of a name (nothing of this call is followed).
        LimitExceededError
            The mirror would hold more than :attr:`max_frames` frames (field ``follow``).
        ServerUnavailableError, RequestTimeoutError
            No answer (nothing of this call is followed).
        """
        from rfm_server.frames.names import validate_frame_name

        if isinstance(names, str):
            names = [names]
        names = [validate_frame_name(n, "follow") for n in names]
        self._follow(names, confirm=True)
        return names

    def _follow(self, names: list[str], confirm: bool) -> None:
        with self._fetch_lock:
            with self._lock:
                new = [n for n in dict.fromkeys(names) if n not in self._followed]
                if not new:
                    return
                for n in new:
                    self._followed[n] = None
            try:
                self._load(new, confirm=confirm, fresh=new)
            except BaseException:
                with self._changed:
                    for n in new:
                        self._followed.pop(n, None)
                    self._prune()
                self._flush_undeclare()
                raise
            self.widenings += 1

    def unfollow(self, names: Any) -> None:
        """Stop following ``names``: frames no longer needed are dropped with their subscriptions."""
        if isinstance(names, str):
            names = [names]
        with self._changed:
            for n in names:
                self._followed.pop(n, None)
            self._prune()
            self._changed.notify_all()
        self._flush_undeclare()

    def _hold(self, *named: tuple[str, Any]) -> None:
        tree = self.tree  # the common case without the lock: every name held
        if tree is None:
            return
        for _, n in named:
            if n not in tree:
                break
        else:
            return
        with self._fetch_lock:  # a widening or fetch under way (maybe of these names) ends first
            with self._lock:
                tree = self.tree
                missing = [(field, n) for field, n in named if tree is not None and isinstance(n, str)
                           and n not in tree and n not in self._followed]
        if not missing:
            return
        from rfm_server.frames.names import is_frame_name

        for field, n in missing:
            if not is_frame_name(n):
                return  # the lookup refuses it as the full mirror does
        try:
            self._follow([n for _, n in missing], confirm=False)
        except errors.UnknownFrameError as exc:
            field = next((f for f, n in missing if repr(n) in exc.message), missing[0][0])
            raise errors.UnknownFrameError(exc.message, field) from None

    # ------------------------------------------------------------------ loading
    def resync(self) -> None:
        """Load the followed frames, their ancestors and the global frame's again (a new tree)."""
        with self._fetch_lock:
            with self._lock:
                self._want_resync = False
                self._syncing = True
                self._refetch.clear()
                first = self.tree is None
                names = list(self._followed)
                if self.global_frame is not None:
                    names.append(self.global_frame)
            try:
                if not names:  # nothing named yet: the global frame's ancestry, named by the server
                    g = self.client.request("status", {"v": 1})["global_frame"]
                    names = [g]
                self._load(names, confirm=True, resync=True, fresh=names if first else ())
            except BaseException:
                with self._lock:
                    self._syncing = False
                raise

    def _subscribe(self, names: list[str]) -> None:
        """Declare the subscriptions of ``names`` not subscribed yet (their events buffered
        until their snapshots are merged)."""
        s = self.client.session
        for n in names:
            with self._lock:
                if n in self._subs:
                    continue
                self._subs[n] = None
                self._loading.setdefault(n, [])
            sub = s.declare_subscriber(f"{self.prefix}/frames/{n}", lambda sample, n=n: self._on_frame_event(n, sample))
            with self._lock:
                if n in self._subs and self._subs[n] is None:
                    self._subs[n] = sub
                    sub = None
            if sub is not None:  # dropped meanwhile
                sub.undeclare()

    def _fetch(self, names: list[str]) -> tuple[dict[str, dict[str, Any]], dict[str, errors.FrameError]]:
        """Snapshots of ``names`` and their ancestors (the newest per name), and the names the
        server does not know. Raises what a query raises (no server, a timeout)."""
        base = f"{self.prefix}/frames/"
        timeout = getattr(self.client, "timeout_s", 5.0)
        try:
            handles = [(n, self.client.session.get(f"{base}{n}?ancestors", accept_replies=zenoh.ReplyKeyExpr.ANY,
                                                   timeout=timeout)) for n in names]
        except zenoh.ZError as exc:
            raise errors.ServerUnavailableError(f"cannot query {base}<name>: {exc}") from None
        snaps: dict[str, dict[str, Any]] = {}
        unknown: dict[str, errors.FrameError] = {}
        for n, h in handles:
            got = False
            for reply in h:
                got = True
                if reply.ok is None:
                    err = codec.error_from_wire(reply.err.payload.to_bytes())
                    if not isinstance(err, errors.UnknownFrameError):
                        raise err
                    unknown[n] = err
                    continue
                snap = codec.decode(reply.ok.payload.to_bytes(), "frame_definition")
                if snap["event"] != "snapshot" or "last" not in snap or "frame" not in snap:
                    raise errors.InvalidMessageError(
                        f"the server's answer to {base}{n}?ancestors is not a snapshot with 'last': a server older "
                        "than partial mirrors (schemas revision 6); use a full mirror (listener() without frames)",
                        "last")
                old = snaps.get(snap["name"])
                if old is None or snap["last"] > old["last"] or snap["seq"] > old["seq"]:
                    snaps[snap["name"]] = snap
            if not got:
                raise errors.ServerUnavailableError(
                    f"no RFM server answered {base}{n} (is rfm-server running with prefix {self.prefix!r}?)")
        sids = {sn["server_id"] for sn in snaps.values()}
        if len(sids) > 1:
            raise errors.ServerUnavailableError(f"answers from several servers ({sorted(sids)}): the server changed")
        return snaps, unknown

    def _load(self, names: list[str], confirm: bool, resync: bool = False, fresh: list[str] = ()) -> None:
        """Fetch ``names`` with their ancestors and merge them (subscriptions declared first).

        ``confirm``: fetch again the ancestors that were not subscribed when their snapshot was
        taken (an event between the two would be missed), now; else the worker does.
        ``fresh``: names being followed by this call (their unknown names raise).
        """
        with self._fetch_lock:
            if resync:
                with self._lock:
                    for n in self._subs:
                        self._loading.setdefault(n, [])
            self._subscribe(names)
            with self._lock:
                subscribed = set(self._subs)
            snaps, unknown = self._fetch(names)
            bad = [unknown[n] for n in fresh if n in unknown]
            if bad:
                raise bad[0]
            if not resync:
                with self._lock:
                    held = set(self._subs) | set(snaps)
                if len(held) > self.max_frames:
                    raise errors.LimitExceededError(
                        f"following {', '.join(map(repr, fresh or names))} would make this partial mirror hold "
                        f"{len(held)} frames (subscriptions), more than its max_frames={self.max_frames}; unfollow "
                        "frames, raise max_frames or use a full mirror (listener() without frames)", "follow")
            asked = list(names)
            g = next(iter(snaps.values()))["global_frame"] if snaps else None
            if g is not None and g not in snaps and (resync or self.tree is None or g not in self.tree):
                self._subscribe([g])
                asked.append(g)
                more, _ = self._fetch([g])
                snaps.update({k: v for k, v in more.items() if k not in snaps})
            later: set[str] = set()
            again = 0
            while True:
                new = [n for n in snaps if n not in subscribed]
                if not new:
                    break
                self._subscribe(new)
                subscribed.update(new)
                if not confirm:
                    later.update(new)
                    break
                more, gone = self._fetch(new)
                if any(k in gone for k in new) and again < CONFIRM_REFETCHES:
                    # an ancestor of the first answer is gone: that answer's cut is older than
                    # its events (taken before the ancestor's subscription), so ask for the
                    # whole set again, everything it named now subscribed
                    again += 1
                    snaps, unknown = self._fetch(asked)
                    continue
                for k in new:
                    if k in gone:  # still gone after CONFIRM_REFETCHES answers: the worker asks again
                        later.add(k)
                for k, v in more.items():
                    if k not in snaps or v["last"] >= snaps[k]["last"]:
                        snaps[k] = v
            with self._changed:
                self._merge(snaps, unknown, resync, later)
                self._changed.notify_all()
            if later:
                with self._lock:
                    self._refetch.update(later)
                self._wake.set()
        self._flush_undeclare()
        self._notify()

    def _merge(self, snaps: dict[str, dict[str, Any]], unknown: dict[str, Any], resync: bool,
               later: set[str]) -> None:
        """Merge fetched snapshots into the mirror (lock held), replay the buffered events of
        the frames fetched, drop the frames no longer needed."""
        if snaps:
            sid = next(iter(snaps.values()))["server_id"]
            if not resync and sid != self.server_id:
                self._want_resync = True  # another server answered: load everything from it
                self._request_resync()
                return
        tree = self.tree
        if resync or tree is None:
            root = next((sn for sn in snaps.values() if sn["frame"]["parent"] is None), None)
            if root is None:
                raise errors.ServerUnavailableError("no snapshot of the root frame came: the tree changed meanwhile")
            rf = root["frame"]
            tree = FrameTree(rf["name"], rf["length_unit"], rf["time_unit"])
            self.frame_seq = {}
            self.server_id = root["server_id"]
            self.global_frame = root["global_frame"]
            self.last_seq = 0
            self._ring_seq = [0] * FINGERPRINT_RING
        pending = [sn for sn in snaps.values() if sn["frame"]["parent"] is not None
                   and sn["last"] >= self.frame_seq.get(sn["name"], -1) and not (
                       sn["name"] in tree and sn["last"] == self.frame_seq.get(sn["name"], -1))]
        try:
            while pending:
                ready = [sn for sn in pending if sn["frame"]["parent"] in tree]
                if not ready:
                    raise errors.NotConnectedError(
                        f"snapshots whose parents are missing: {[sn['name'] for sn in pending][:5]}")
                for sn in ready:
                    self._put(tree, sn)
                    self.frame_seq[sn["name"]] = sn["last"]
                pending = [sn for sn in pending if sn not in ready]
            for sn in snaps.values():  # the root's chain, and frames whose snapshot was not newer
                self.frame_seq[sn["name"]] = max(self.frame_seq.get(sn["name"], 0), sn["last"])
            for n in unknown:
                if n in tree:  # removed on the server (its chain broke before its removal came)
                    tree.remove(n, recursive=True)
            if resync or self.tree is None:
                if self.global_frame != tree.global_frame:
                    tree.set_global(self.global_frame)
                self.tree = tree
        except errors.FrameError as exc:
            self._diverged(f"the frames fetched do not fit the mirror: {exc}")
            return
        if resync:
            self.resyncs += 1
            self._syncing = False
        # The buffers of the frames fetched are taken out first and replayed together in the
        # server's order (seq): an event of one frame may need another's (a definition under a
        # parent defined just before), and nothing replayed prunes until every buffer is replayed
        # (a frame dropped midway would lose the buffered events that bring it back).
        replay: list[tuple[int, str, dict[str, Any], bytes]] = []
        for n in list(self._loading):
            if n in later or n in self._refetch:
                continue
            if n not in snaps and n not in unknown:
                if resync:  # not held after the load: the prune below drops it
                    del self._loading[n]
                continue
            buf = [x for x in self._loading.pop(n) if x[0]["server_id"] == self.server_id]
            # (a previous server's events: superseded by the load)
            if n in snaps:  # the events up to the snapshot's cut are in it
                cut = snaps[n]["seq"]
                buf = [x for x in buf if x[0]["seq"] > cut]
            elif n in unknown:
                # the frame is gone: its removal (if buffered) is the chain's last link; only a
                # definition can follow it, anything else is older than the answer
                gone = max([ev["seq"] for ev, _ in buf if ev["event"] == "removed"], default=0)
                self.frame_seq[n] = max(self.frame_seq.get(n, 0), gone)
                buf = [x for x in buf if x[0]["event"] == "defined" and x[0]["seq"] > gone]
            replay.extend((ev["seq"], n, ev, fp) for ev, fp in buf)
        replay.sort(key=lambda x: x[0])
        self._replaying = True
        try:
            for _, n, ev, fp in replay:
                again = self._loading.get(n)
                if again is not None:  # a replayed event of n asked for n again: the rest waits for it
                    again.append((ev, fp))
                else:
                    self._chain(n, ev, fp, replay=True)
        finally:
            self._replaying = False
        self._prune()
        if not self._want_resync:
            self.synced.set()

    def _put(self, tree: FrameTree, snap: dict[str, Any]) -> None:
        """Make ``tree``'s frame what ``snap`` says (lock held; its parent is in ``tree``)."""
        fd = snap["frame"]
        name = snap["name"]
        if name in tree:
            f = tree.frame(name)
            tree.redefine(name, motion=motion_from_dict(fd["motion"]), parent=fd["parent"],
                          length_unit=fd.get("length_unit"), time_unit=fd.get("time_unit"))
            f.metadata = dict(fd.get("metadata") or {})
            f.owner = fd.get("owner")
        else:
            tree.add_from_dict(fd)
        tree.set_stale(name, bool(snap.get("stale", fd.get("stale", False))))

    def _needed(self) -> set[str]:
        """The frames to hold: the followed frames the tree has, the global frame, and every
        ancestor of those (lock held)."""
        tree = self.tree
        need: set[str] = set()
        if tree is None:
            return need
        for n in [*self._followed, self.global_frame]:
            while n is not None and n in tree and n not in need:
                need.add(n)
                n = tree.frame(n).parent
        return need

    def _prune(self) -> None:
        """Drop the frames no longer needed, and their subscriptions (lock held; the
        subscribers are undeclared by :meth:`_flush_undeclare`, outside the lock)."""
        tree = self.tree
        if tree is None or self._syncing:
            return
        need = self._needed()
        for n in reversed(tree.frames()):
            if n not in need and n != tree.root:
                tree.remove(n, recursive=True)
        for n in [n for n in self._subs if n not in need and n not in self._followed]:
            sub = self._subs.pop(n)
            if sub is not None:
                self._undeclare.append(sub)
            self._loading.pop(n, None)
            self._refetch.discard(n)
            self.frame_seq.pop(n, None)

    def _flush_undeclare(self) -> None:
        with self._lock:
            subs, self._undeclare = self._undeclare, []
        for d in subs:
            try:
                d.undeclare()
            except zenoh.ZError:
                pass

    # ------------------------------------------------------------------ events
    def _on_frame_event(self, name: str, sample: zenoh.Sample) -> None:
        try:
            got = self._received(sample)
            if got is None:
                return
            ev, fp = got
            if ev["name"] != name:
                _LOG.warning("ignored a frame event naming %r on the key of %r", ev["name"], name)
                return
            with self._changed:
                if name not in self._subs:
                    return  # dropped meanwhile
                buf = self._loading.get(name)
                if buf is not None:
                    buf.append((ev, fp))
                    return
                self._chain(name, ev, fp)
                self._changed.notify_all()
        except Exception as exc:  # noqa: BLE001 - a bug in the mirror: resync rather than drift
            self._unexpected("event callback", exc)
            return
        if self._undeclare or self._refetch:
            self._wake.set()
        self._notify()

    def _refetch_later(self, name: str, ev: dict[str, Any] | None = None, fp: bytes = b"") -> None:
        """Fetch ``name`` again (worker); its events are buffered until then (lock held)."""
        buf = self._loading.setdefault(name, [])
        if ev is not None:
            buf.append((ev, fp))
        if name not in self._refetch:
            self._refetch.add(name)
            self.refetches += 1
        self._wake.set()

    def _chain(self, name: str, ev: dict[str, Any], fp: bytes, replay: bool = False) -> None:
        """Apply one event of ``name`` if it continues the frame's chain (lock held).

        ``replay``: a buffered event after the frame's snapshot: it was published after the
        snapshot's cut, to a subscription that existed then, so one that does not continue the
        chain is not the server's (forged, or another publisher's): a divergence, dropped."""
        if ev["server_id"] != self.server_id:
            self._want_resync = True
            self._request_resync()
            return
        seq = ev["seq"]
        slot = seq % FINGERPRINT_RING
        last = self.frame_seq.get(name, 0)
        if seq <= last:  # held already: the same bytes, or one of the two is not the server's
            if self._ring_seq[slot] == seq and self._ring_fp[slot] != fp:
                self._diverged(f"two different events {seq}")
            return
        prev = ev.get("prev")
        if prev != last:
            if prev is None and not self._warned_no_prev:
                self._warned_no_prev = True
                _LOG.warning("frame events carry no 'prev' (a server older than partial mirrors): every event "
                             "of a followed frame is fetched again; use a full mirror with this server")
            if replay and prev is not None:
                self.divergences += 1
                _LOG.warning("mirror diverged from the server (event %s of %r continues no chain after its snapshot, "
                             "prev %s, last %s): dropped", seq, name, prev, last)
                return
            self._refetch_later(name, ev, fp)
            return
        tree = self.tree
        assert tree is not None
        kind = ev["event"]
        if kind == "defined" or kind == "redefined":
            if ev["frame"]["parent"] not in tree or (kind == "redefined") != (name in tree):
                self._refetch_later(name, ev, fp)  # a parent not held: widen to it
                return
        elif name not in tree:
            if kind != "removed":  # a frame the mirror lacks: fetch it
                self._refetch_later(name, ev, fp)
                return
        elif kind == "removed" and tree.frame(name).children:
            self._refetch_later(name, ev, fp)  # its children's removals have not come yet
            return
        try:
            if name in tree or kind != "removed":
                apply_event(tree, ev)
        except errors.FrameError as exc:
            self.divergences += 1
            _LOG.warning("mirror diverged from the server (event %s (%s %r) does not fit: %s): fetching %r again",
                         seq, kind, name, exc, name)
            self._refetch_later(name, ev, fp)
            return
        self.frame_seq[name] = seq
        self._ring_seq[slot] = seq
        self._ring_fp[slot] = fp
        if seq > self.last_seq:
            self.last_seq = seq
        if kind in ("defined", "redefined", "removed") and not self._replaying:
            self._prune()

    # ------------------------------------------------------------------ worker
    def _request_resync(self) -> None:
        self._want_resync = True
        super()._request_resync()

    def _run(self) -> None:
        """The worker: loads again on request (a new server, a divergence), fetches the frames
        whose chain broke, undeclares dropped subscriptions, checks the mirror every
        :attr:`VERIFY_INTERVAL_S`. Without a server it tries :data:`RESYNC_ATTEMPTS` times,
        :data:`RESYNC_RETRY_S` apart, then waits for the next wake-up (a server's token)."""
        next_check = time.monotonic() + self.VERIFY_INTERVAL_S
        failures = 0
        while not self._closed:
            if not self._wake.wait(max(next_check - time.monotonic(), 0.0)):
                next_check = time.monotonic() + self.VERIFY_INTERVAL_S
                try:
                    self.verify()
                except errors.FrameError as exc:
                    _LOG.debug("mirror check skipped: %s", exc)
                except zenoh.ZError:
                    return
                continue
            self._wake.clear()
            self._flush_undeclare()
            try:
                if self._want_resync:
                    self.resync()
                else:
                    with self._lock:
                        names, self._refetch = sorted(self._refetch), set()
                    if names:
                        try:
                            self._load(names, confirm=True)
                        except BaseException:
                            with self._lock:
                                self._refetch.update(n for n in names if n in self._subs)
                            raise
                failures = 0
            except errors.FrameError as exc:  # no server now: try again, then wait for its token
                failures += 1
                _LOG.debug("partial mirror fetch failed (%d): %s", failures, exc)
                if failures < RESYNC_ATTEMPTS:
                    self._stop.wait(RESYNC_RETRY_S)
                    self._wake.set()
                else:
                    failures = 0
            except zenoh.ZError:
                return
