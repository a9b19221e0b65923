"""The local mirror of the server's tree: :class:`TreeListener` (like a tf2 listener).

It answers :class:`~clients.lookup.FrameLookup` in-process, with the same arguments, results and
errors as the server client, so callers switch between the two without edits.

Keys it uses (``P`` is the prefix): one ``P/list`` query for the whole tree, the subscription
``P/frames/**`` for the server's frame events, ``P/sync`` to check the mirror, and the
liveliness of ``P/server/*``.

Integrity: frame events carry the server's id and a server-wide sequence number. The mirror
applies an event only if it has the current server's id and the next sequence number (a gap or
another server id -> resync), and it keeps the fingerprint (blake2b, 8 bytes, of the event's
exact bytes) of the last :data:`FINGERPRINT_RING` events it applied. A second event with an
applied sequence number and other bytes, an event that does not fit the mirror's tree, or a
``P/sync`` answer (asked every :attr:`TreeListener.VERIFY_INTERVAL_S` while synced) saying the
server is behind the mirror or has another fingerprint for the mirror's last event, is a
*divergence*: counted in :attr:`TreeListener.divergences`, logged as one warning line, and
followed by a resync from the server's ``list``. So a forged event (from a session that is not
the server, where the deployment does not stop it) is undone within a verification interval.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from typing import Any, Callable, Protocol

import numpy as np
import zenoh

from clients.lookup import FrameLookup, TransformResult, check_order, owned_transform, states_order
from rfm_server.frames import errors
from rfm_server.frames.motion import motion_from_dict
from rfm_server.frames.tree import FrameTree
from rfm_server.protocol import codec

__all__ = ["TreeListener", "closest_frames"]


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
#: events whose fingerprints the mirror keeps (the server keeps as many for ``P/sync``)
FINGERPRINT_RING = 4096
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

    Attributes
    ----------
    resyncs : int
        Whole-tree loads so far (the first included).
    divergences : int
        Divergences from the server detected (each followed by a resync).
    VERIFY_INTERVAL_S : float
        Seconds between two ``P/sync`` checks while synced (settable per listener).
    """

    VERIFY_INTERVAL_S = 1.0

    def __init__(self, client: _ServerLink) -> None:
        self.client = client
        self.prefix = client.prefix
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
        #: called (without the lock, from zenoh's or the resync thread) after each change of the
        #: mirror; must be quick and must not block (e.g. put a wake-up on a queue)
        self.on_change: list[Callable[[], None]] = []
        s = client.session
        self._decls = [
            s.declare_subscriber(f"{self.prefix}/frames/**", self._on_event),
            s.liveliness().declare_subscriber(f"{self.prefix}/server/*", self._on_server, history=False),
        ]
        self._worker = threading.Thread(target=self._run, name="rfm-listener", daemon=True)
        try:
            self.resync()
        except errors.FrameError:
            self.close()
            raise
        self._worker.start()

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
                for ev, fp in pending:
                    self._apply(ev, fp)
                self.synced.set()
                self._changed.notify_all()
            self._notify()

    def _run(self) -> None:
        next_check = time.monotonic() + self.VERIFY_INTERVAL_S
        while not self._closed:
            if not self._wake.wait(max(next_check - time.monotonic(), 0.0)):
                next_check = time.monotonic() + self.VERIFY_INTERVAL_S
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

    def _on_event(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        try:
            ev = codec.decode(raw, "frame_definition")
        except errors.FrameError as exc:
            _LOG.warning("ignored a malformed frame event on %s: %s", sample.key_expr, exc)
            return
        if ev["event"] == "snapshot":
            return
        fp = _blake2b(raw, digest_size=8).digest()
        with self._changed:
            if self._syncing:
                self._pending.append((ev, fp))
                return
            self._apply(ev, fp)
            self._changed.notify_all()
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
        name = ev["name"]
        kind = ev["event"]
        try:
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
                    s = ev["samples"]
                    tree.add_samples(name, s["t"], s["position"], s.get("velocity"), s.get("orientation"),
                                     s.get("angular_velocity"))
                else:
                    tree.update_motion(name, motion_from_dict(ev["motion"]))
            elif kind == "removed":
                tree.remove(name)
            elif kind in ("stale", "fresh"):
                tree.set_stale(name, kind == "stale")
        except errors.FrameError as exc:
            self._diverged(f"event {seq} ({kind} {name!r}) does not fit the mirror: {exc}")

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
    def _current(self) -> FrameTree:
        if self.tree is None:
            raise errors.ServerUnavailableError("the mirror holds no tree yet (no server answered)")
        return self.tree

    def lookup(self, target: str, source: str, t: float, order: int = 2) -> TransformResult:
        """Like :meth:`RfmClient.lookup <clients.client.RfmClient.lookup>`, answered from the
        mirror (see :meth:`clients.lookup.FrameLookup.lookup`)."""
        order = check_order(order)
        with self._lock:
            tree = self._current()
            frames = tree.path_frames(target, source)
            T = tree.transform(target, source, t, order)
            return TransformResult(owned_transform(T), [f.name for f in frames],
                                   [f.name for f in frames if f.stale], tree.topology_version)

    def transform(self, target: str, source: str, t: float, states: Any, *, keep_dtype: bool = False) -> np.ndarray:
        """Like :meth:`RfmClient.transform <clients.client.RfmClient.transform>`, answered from
        the mirror (see :meth:`clients.lookup.FrameLookup.transform`)."""
        x, order = states_order(states)
        with self._lock:
            return self._current().transform(target, source, t, order).apply(x, keep_dtype=keep_dtype)

    def path(self, target: str, source: str) -> list[str]:
        """Frame names from ``source`` to ``target`` through their shared node."""
        with self._lock:
            return self._current().path(target, source)

    def kinematics(self, nav: str, inertial: str, t: float) -> Any:
        """Like :meth:`RfmClient.kinematics <clients.client.RfmClient.kinematics>`, computed from
        the mirror (:func:`~rfm_server.dynamics.frame_kinematics` on the local tree: both sides
        in their own frame's units)."""
        from rfm_server.dynamics import frame_kinematics

        with self._lock:
            return frame_kinematics(self._current(), nav, inertial, t)

    def kinematics_as_served(self, nav: str, inertial: str, t: float) -> Any:
        """What :meth:`RfmClient.kinematics <clients.client.RfmClient.kinematics>` returns (both
        sides in ``nav``'s units), computed from the mirror by the server's own code
        (:func:`~rfm_server.protocol.kinematics.handle_kinematics_request`): the same numbers
        as the server's answer on the same tree."""
        from rfm_server.protocol.kinematics import handle_kinematics_request, kinematics_from_reply

        with self._lock:
            reply = handle_kinematics_request(self._current(), {"v": 1, "nav": nav, "inertial": inertial, "t": float(t)})
        return kinematics_from_reply(reply)

    def frames(self) -> list[str]:
        """Names of the mirrored tree, parents first."""
        with self._lock:
            return self._current().frames()

    def definition(self, name: str) -> dict[str, Any]:
        """The mirrored definition of ``name`` (``name``, ``parent``, ``motion``, units,
        ``metadata``...), as the server lists it; ``UnknownFrameError`` if the mirror lacks it."""
        with self._lock:
            return self._current().frame_to_dict(name)

    def is_stale(self, name: str) -> bool:
        """Whether the mirror holds ``name`` as stale (its owner has gone)."""
        with self._lock:
            return bool(self._current().frame(name).stale)

    def __contains__(self, name: object) -> bool:
        with self._lock:
            return self.tree is not None and name in self.tree
