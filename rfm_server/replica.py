"""Replication between RFM servers: one primary, standbys that follow it and take over.

Only zenoh is used: liveliness tokens say who is primary and who stands by, a queryable hands
over the whole state, a publication carries every change after it. ``P`` is the prefix.

==================================  ===========  ===============================================
key                                 kind         what
==================================  ===========  ===============================================
``P/term/<term>/<server_id>``       liveliness   the primary's token with its term (declared
                                                 before ``P/server/<server_id>``)
``P/standby/<server_id>``           liveliness   a standby's token
``P/replica/state``                 queryable    the primary's whole state: ``snapshot_data()``,
                                                 the ``rseq`` it includes, its event ``seq``, term
``P/replica/log``                   publication  the primary's changes: records numbered ``rseq``
``P/replica/ack/<standby_id>``      publication  a standby's confirmation: the last ``rseq`` applied
==================================  ===========  ===============================================

Records. :class:`~rfm_server.protocol.handlers.FrameService` hands every change of its state,
as it is made and under its lock, to ``replica`` (a record shaped like a journal record: the
frames a change touched as they are after it, with their stale times, or an owner's sample
batch). :class:`Replicator` numbers them (``rseq``, one counter per primary) and publishes them
in order, batched: one message per request, per batch of owners' updates. A standby applies
them in order (:func:`apply_record`); a gap in ``rseq``, or a message of a primary it does not
follow, makes it ask for the whole state again.

A primary records changes from the first state transfer it serves on (until then it has
nobody to send them to, and pays nothing for replication).

Acknowledged means replicated. While a standby is in sync, the primary sends the reply to a
write (define, intermediate, admin) and the update acknowledgements that count an update only
once the standby has confirmed the ``rseq`` that holds the change (:meth:`Replicator.after`);
the events go out at once, as before. A standby that does not confirm within
``replica_timeout_s`` is dropped from the wait (one ``standby_dropped`` line, the status says
``replicated: false``) and is in sync again once it confirms what was published when it was
dropped. A standby joining is in sync once it has confirmed the state transfer.

Takeover. A standby follows the live primary of highest ``(term, server_id)``. When that
primary's term token goes (a SIGKILL ends its session: the token goes within milliseconds) and
no other primary is live, the standby with the smallest id among the live standbys takes over,
if it had synchronised with that primary: term + 1, the snapshot written, then every queryable
and token of a primary declared (:meth:`rfm_server.service.RfmService.take_over`). A primary
that sees the term token of a higher ``(term, server_id)`` steps down to standby and follows the
other one. A write naming a higher term than a primary's (a client of the other side of a
partition) is refused (``NotPrimaryError``) but deposes nobody: a client's term is a message
field any writer can set.

A standby learns that the primary counts it in sync from the ``in_sync`` list of each log
message; the primary publishes a message without records whenever that list changes (a standby
admitted or dropped), so an idle standby knows it too and takes over as in sync.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any, Callable

import zenoh

from rfm_server.frames import errors
from rfm_server.liveliness import track as track_tokens
from rfm_server.logs import log as _log
from rfm_server.protocol import codec
from rfm_server.protocol.handlers import FrameService, apply_journal_record


__all__ = ["Replicator", "Follower", "apply_record", "REPLICA_TIMEOUT_S", "TRANSFER_TIMEOUT_S"]

#: how long a primary waits for a standby's confirmation before it drops the standby from the wait
REPLICA_TIMEOUT_S = 0.5
#: how long a standby waits for the primary's state transfer before asking again
TRANSFER_TIMEOUT_S = 10.0
#: the limits a standby decodes the primary's messages with (a whole state is one message)
_BIG = codec.Limits(max_message_bytes=1 << 31)




def apply_record(state: FrameService, rec: dict[str, Any]) -> None:
    """Apply one replication record on a standby's ``state`` (caller holds its lock), and mark
    what it changed for the standby's own snapshot and journal.

    Raises
    ------
    FrameError, KeyError, TypeError, ValueError
        A record that cannot be applied (the standby then asks for the whole state).
    """
    frames = rec.get("frames") or {}
    samples: dict[str, list[dict[str, Any]]] = {}
    for n, batches in (rec.get("samples") or {}).items():
        samples[n] = [{k: codec.array_from_wire(v, "samples") if isinstance(v, dict) else v for k, v in b.items()}
                      for b in batches]
    apply_journal_record(state.tree, {"frames": frames, "samples": samples})
    for n, t in (rec.get("stale_since") or {}).items():
        if t is None:
            state.stale_since.pop(n, None)
        else:
            state.stale_since[n] = float(t)
    if frames:
        state._touch(list(frames))  # a standby's state has no replica: nothing is sent on
    for n, batches in samples.items():
        for b in batches:
            state._pending(n, b)
    state.dirty = True


# --------------------------------------------------------------------------------------------
# the primary's side

def _undeclare(decls: list[Any]) -> None:
    """Undeclare each of ``decls`` (None passed over); one already gone with its session is no error."""
    for d in decls:
        if d is None:
            continue
        try:
            d.undeclare()
        except zenoh.ZError:
            pass


class Replicator:
    """The primary's replication: publishes the records of :attr:`FrameService.replica`,
    serves the state transfer, tracks the standbys' confirmations and holds back what waits
    for them.

    Parameters
    ----------
    service : rfm_server.service.RfmService
        The daemon (its session, prefix, server id and state).
    timeout_s : float
        How long to wait for a standby's confirmation before dropping it from the wait.
    """

    def __init__(self, service: Any, timeout_s: float = REPLICA_TIMEOUT_S) -> None:
        self.svc = service
        self.timeout_s = timeout_s
        self._lock = threading.Lock()  # the buffer, rseq and the order of publication
        self._buf: list[dict[str, Any]] = []
        self.rseq = 0
        self._cond = threading.Condition()  # standbys and waiters
        #: standby id -> {"acked": last rseq confirmed, "in_sync": bool, "readmit": rseq to confirm to be in sync}
        self.standbys: dict[str, dict[str, Any]] = {}
        self._waiters: deque[tuple[int, float, Callable[[], None]]] = deque()
        self.dropped = 0
        self._stop = False
        self._decls: list[Any] = []
        self._pub: Any = None
        self._thread: threading.Thread | None = None

    # ---------------------------------------------------------------- lifecycle
    def open(self) -> None:
        s, p = self.svc.session, self.svc.prefix
        assert s is not None
        self._pub = s.declare_publisher(f"{p}/replica/log", congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        self._decls.append(s.declare_subscriber(f"{p}/replica/ack/*", self._on_ack))
        self._decls.append(s.liveliness().declare_subscriber(f"{p}/standby/*", self._on_standby, history=True))
        self._decls.append(s.declare_queryable(f"{p}/replica/state", self._on_state_query))
        self._thread = threading.Thread(target=self._loop, name="rfm-replica", daemon=True)
        self._thread.start()

    def close(self, run_pending: bool) -> None:
        """Stop; what still waits for a confirmation is sent now (``run_pending``: a primary
        stopping, its changes on its own disk) or dropped (a primary stepping down: the writes
        get no reply and are sent again to the new primary)."""
        with self._cond:
            self._stop = True
            pending, self._waiters = list(self._waiters), deque()
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5)
        self._thread = None
        if run_pending:
            self.flush()
            self._run([fn for _, _, fn in pending])
        _undeclare([self._pub, *reversed(self._decls)])
        self._decls.clear()
        self._pub = None

    # ---------------------------------------------------------------- records
    def record(self, rec: dict[str, Any]) -> None:
        """:attr:`FrameService.replica`: keep ``rec`` for the next publication (called under the
        state lock, so records are kept in the order of the changes)."""
        with self._lock:
            self._buf.append(rec)

    def flush(self, announce: bool = False) -> int:
        """Publish the records kept, numbered, as one message; the last rseq published.
        ``announce``: publish even without a record (the standbys in sync changed)."""
        with self._lock:
            if (not self._buf and not announce) or self._pub is None:
                return self.rseq
            recs, self._buf = self._buf, []
            for r in recs:
                self.rseq += 1
                r["rseq"] = self.rseq
            with self._cond:
                in_sync = sorted(k for k, v in self.standbys.items() if v["in_sync"])
            msg = {"v": 1, "primary": self.svc.server_id, "term": self.svc.state.term, "in_sync": in_sync,
                   "records": recs}
            try:
                self._pub.put(codec.encode(msg))
            except zenoh.ZError as exc:  # a closing session
                _log("replica_publish_failed", logging.ERROR, rseq=self.rseq, error=str(exc))
            return self.rseq

    def after(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` once every change made so far is confirmed by the standbys in sync (at
        once without one; at the latest after :attr:`timeout_s`, the late standbys dropped)."""
        r = self.flush()
        with self._cond:
            if not self._stop and any(v["in_sync"] and v["acked"] < r for v in self.standbys.values()):
                self._waiters.append((r, time.monotonic() + self.timeout_s, fn))
                self._cond.notify()
                return
        self._run([fn])

    @property
    def replicated(self) -> bool:
        """Whether a standby is in sync (writes wait for it)."""
        with self._cond:
            return any(v["in_sync"] for v in self.standbys.values())

    def status(self) -> dict[str, Any]:
        """The status reply's ``replication`` map."""
        with self._cond:
            return {"role": "primary", "term": self.svc.state.term,
                    "replicated": any(v["in_sync"] for v in self.standbys.values()),
                    "standbys": sorted(self.standbys), "in_sync": sorted(k for k, v in self.standbys.items()
                                                                         if v["in_sync"]),
                    "dropped": self.dropped, "replica_timeout_s": self.timeout_s, "rseq": self.rseq}

    # ---------------------------------------------------------------- zenoh callbacks
    def _on_standby(self, sample: zenoh.Sample) -> None:
        sid = str(sample.key_expr).rsplit("/", 1)[-1]
        ready: list[Callable[[], None]] = []
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.standbys.setdefault(sid, {"acked": 0, "in_sync": False, "readmit": 0})
                _log("standby_seen", standby=sid)
            else:
                st = self.standbys.pop(sid, None)
                if st is not None:
                    _log("standby_gone", logging.WARNING, standby=sid, was_in_sync=st["in_sync"],
                         replicated=any(v["in_sync"] for v in self.standbys.values()))
                ready = self._confirmed()  # nobody else to wait for: released now
            self._cond.notify()
        self._run(ready)

    def _on_ack(self, sample: zenoh.Sample) -> None:
        sid = str(sample.key_expr).rsplit("/", 1)[-1]
        try:
            msg = codec.unpack(sample.payload.to_bytes())
            r = int(msg["rseq"])
            if msg.get("primary") != self.svc.server_id:
                return  # a confirmation meant for another primary
        except (errors.FrameError, KeyError, TypeError, ValueError) as exc:
            _log("replica_ack_refused", logging.WARNING, standby=sid, error=str(exc))
            return
        with self._cond:
            st = self.standbys.setdefault(sid, {"acked": 0, "in_sync": False, "readmit": 0})
            st["acked"] = max(st["acked"], r)
            admitted = False
            if not st["in_sync"] and st["acked"] >= st["readmit"]:
                st["in_sync"] = admitted = True
                _log("standby_in_sync", standby=sid, rseq=st["acked"])
            ready = self._confirmed()
            if self._waiters:
                self._cond.notify()
        self._run(ready)  # at once, on this thread: no wake-up of the waiting thread in between
        if admitted:
            self.flush(announce=True)  # the standby learns it is counted, even with no write to come

    def _confirmed(self) -> list[Callable[[], None]]:
        """Take the waiters every standby in sync has confirmed (caller holds the condition)."""
        ready = []
        while self._waiters:
            r = self._waiters[0][0]
            if any(v["in_sync"] and v["acked"] < r for v in self.standbys.values()):
                break
            ready.append(self._waiters.popleft()[2])
        return ready

    def _on_state_query(self, query: zenoh.Query) -> None:
        with query:
            try:
                st = self.svc.state
                with st.lock:
                    # from now on every change is recorded (a primary that never had a standby pays nothing)
                    st.replica = self.record
                    st.deposable = True  # a standby holds this state: it may take over from here on
                    r = self.flush()  # every record up to r is in the snapshot, the next ones after it
                    data = st.snapshot_data()
                    msg = {"v": 1, "primary": self.svc.server_id, "term": st.term, "rseq": r, "seq": st.seq,
                           "snapshot": data}
                    raw = codec.encode(msg)
                query.reply(query.key_expr, raw)
                _log("state_transferred", rseq=r, frames=len(data["frames"]), bytes=len(raw))
            except Exception as exc:  # noqa: BLE001 -- zenoh's thread must survive anything
                _log("state_transfer_failed", logging.ERROR, error=repr(exc))

    # ---------------------------------------------------------------- the waiting
    def _loop(self) -> None:
        while True:
            with self._cond:
                if self._stop:
                    return
                ready, now, dropped = [], time.monotonic(), False
                sync = [v for v in self.standbys.values() if v["in_sync"]]
                while self._waiters:
                    r, deadline, fn = self._waiters[0]
                    late = [k for k, v in self.standbys.items() if v["in_sync"] and v["acked"] < r]
                    if late and now >= deadline:
                        for k in late:
                            v = self.standbys[k]
                            v["in_sync"] = False
                            v["readmit"] = self.rseq
                            self.dropped += 1
                            dropped = True
                            _log("standby_dropped", logging.WARNING, standby=k, waited_s=self.timeout_s, rseq=r,
                                 acked=v["acked"], message=f"standby {k} did not confirm change {r} within "
                                 f"{self.timeout_s:g} s: the primary acknowledges writes without it until it "
                                 f"confirms change {self.rseq}",
                                 replicated=any(x["in_sync"] for x in self.standbys.values()))
                        late = []
                    if late:
                        break
                    ready.append(fn)
                    self._waiters.popleft()
                if not ready:
                    wait = self._waiters[0][1] - now if self._waiters else 0.05
                    self._cond.wait(max(min(wait, 0.05), 0.0005))
                del sync
            if ready:
                self._run(ready)
            if self._buf or dropped:
                self.flush(announce=dropped)  # changes no reply waits for (liveliness, expiry): published within 50 ms

    @staticmethod
    def _run(fns: list[Callable[[], None]]) -> None:
        for fn in fns:
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 -- one failed send must not stop the others
                _log("replica_release_failed", logging.ERROR, error=repr(exc))


# --------------------------------------------------------------------------------------------
# the standby's side


class Follower:
    """A standby's replication: follows the live primary of highest ``(term, id)``, takes its
    state, applies its records, confirms them, and takes over when it goes.

    Parameters
    ----------
    service : rfm_server.service.RfmService
        The daemon; :meth:`RfmService.install_state` and :meth:`RfmService.take_over` are called
        from this object's thread.
    """

    def __init__(self, service: Any) -> None:
        self.svc = service
        self._cond = threading.Condition()
        self.primaries: dict[str, int] = {}  # live primary id -> its term
        self.standbys: set[str] = set()
        self.following: tuple[str, int] | None = None
        self.synced_with: str | None = None  # the primary whose state this standby holds
        self.applied = 0
        self.in_sync = False  # the primary counts this standby among those it waits for
        self.term_seen = 0
        self._transfer = False  # a state transfer is due
        self._transferring = False
        self._held: list[dict[str, Any]] = []  # log messages received during a transfer
        self._lost: tuple[str, int, float] | None = None  # (primary, term, monotonic time its token went)
        self._stop = False
        self._decls: list[Any] = []
        self._ack_pub: Any = None
        self._thread: threading.Thread | None = None
        self.took_over = threading.Event()

    def open(self) -> None:
        s, p, sid = self.svc.session, self.svc.prefix, self.svc.server_id
        assert s is not None
        live = s.liveliness()
        self._ack_pub = s.declare_publisher(f"{p}/replica/ack/{sid}", congestion_control=zenoh.CongestionControl.BLOCK)
        self._decls.append(s.declare_subscriber(f"{p}/replica/log", self._on_log))
        self._decls.append(live.declare_subscriber(f"{p}/standby/*", self._on_standby, history=True))
        self._decls.append(live.declare_subscriber(f"{p}/term/*/*", self._on_term, history=True))
        self._decls.append(live.declare_token(f"{p}/standby/{sid}"))
        self._thread = threading.Thread(target=self._loop, name="rfm-standby", daemon=True)
        self._thread.start()

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=TRANSFER_TIMEOUT_S + 5)
        self._thread = None
        _undeclare([self._ack_pub, *reversed(self._decls)])
        self._decls.clear()
        self._ack_pub = None

    def status(self) -> dict[str, Any]:
        with self._cond:
            return {"role": "standby", "following": self.following[0] if self.following else None,
                    "term": self.following[1] if self.following else None, "rseq": self.applied,
                    "in_sync": self.in_sync, "synced_with": self.synced_with}

    # ---------------------------------------------------------------- zenoh callbacks
    def _on_standby(self, sample: zenoh.Sample) -> None:
        with self._cond:
            track_tokens(self.standbys, sample)
            self._cond.notify()

    def _on_term(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).rsplit("/", 2)
        try:
            term, sid = int(parts[-2]), parts[-1]
        except (ValueError, IndexError):
            _log("term_token_refused", logging.WARNING, key=str(sample.key_expr))
            return
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.primaries[sid] = term
                self.term_seen = max(self.term_seen, term)
            elif self.primaries.get(sid) == term:
                del self.primaries[sid]
                if self.following is not None and self.following[0] == sid:
                    self._lost = (sid, term, time.monotonic())
                    _log("primary_gone", logging.WARNING, primary=sid, term=term, rseq=self.applied,
                         in_sync=self.in_sync, holds_its_state=self.synced_with == sid,
                         message="taking over if no other primary is live and this is the live standby of "
                                 "smallest id" if self.synced_with == sid else
                                 "this standby never received that primary's state: it does not take over")
            self._choose()
            self._cond.notify()

    def _choose(self) -> None:
        """Follow the live primary of highest (term, id) (caller holds the condition)."""
        if not self.primaries:
            return
        best = max(self.primaries.items(), key=lambda kv: (kv[1], kv[0]))
        if best != self.following:
            self.following = best
            self._lost = None
            self.in_sync = False
            self._transfer = True
            _log("standby_following", primary=best[0], term=best[1])

    def _on_log(self, sample: zenoh.Sample) -> None:
        try:
            msg = codec.unpack(sample.payload.to_bytes(), _BIG)
            primary, recs = msg["primary"], msg["records"]
        except (errors.FrameError, KeyError, TypeError) as exc:
            _log("replica_record_refused", logging.WARNING, error=str(exc))
            return
        with self._cond:
            if self.following is None or primary != self.following[0]:
                return
            if self._transferring or self._transfer:
                self._held.append(msg)
                return
            self._apply(msg)

    def _apply(self, msg: dict[str, Any]) -> None:
        """Apply a log message's records in order and confirm (caller holds the condition)."""
        st = self.svc.state
        was, self.in_sync = self.in_sync, self.svc.server_id in (msg.get("in_sync") or ())
        if self.in_sync != was:
            _log("standby_counted", primary=msg.get("primary"), in_sync=self.in_sync)
        with st.lock:
            try:
                st.term = max(st.term, int(msg.get("term") or 0))
            except (TypeError, ValueError):
                pass
            for rec in msg["records"]:
                r = rec.get("rseq")
                if not isinstance(r, int) or r <= self.applied:
                    continue
                if r != self.applied + 1:
                    _log("replica_gap", logging.WARNING, expected=self.applied + 1, got=r,
                         message="records missed: the whole state is asked for again")
                    self._transfer = True
                    self._cond.notify()
                    return
                try:
                    apply_record(st, rec)
                except Exception as exc:  # noqa: BLE001 -- a record that does not apply: start again
                    _log("replica_record_failed", logging.ERROR, rseq=r, error=repr(exc))
                    self._transfer = True
                    self._cond.notify()
                    return
                self.applied = r
        self._confirm()

    def _confirm(self) -> None:
        if self._ack_pub is None or self.following is None:
            return
        try:
            self._ack_pub.put(codec.encode({"v": 1, "primary": self.following[0], "rseq": self.applied}))
        except zenoh.ZError as exc:
            _log("replica_ack_failed", logging.ERROR, error=str(exc))

    # ---------------------------------------------------------------- the standby's thread
    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._stop and not self._transfer and not self._takeover_due():
                    self._cond.wait(0.5 if self._lost else None)
                if self._stop:
                    return
                if self._takeover_due():
                    lost = self._lost
                    self._stop = True
                    term = max(self.term_seen, lost[1], self.svc.state.term) + 1  # type: ignore[index]
                    break
                primary = self.following
                self._transfer = False
                self._transferring = True
                self._held = []
            ok = self._transfer_from(primary)  # type: ignore[arg-type]
            with self._cond:
                self._transferring = False
                if not ok:
                    if self.following == primary and not self._stop:
                        self._transfer = True
                        self._cond.wait(0.5)  # the primary may not serve yet: ask again shortly
                    continue
                held, self._held = self._held, []
                for msg in held:
                    if self.following is not None and msg["primary"] == self.following[0] and not self._transfer:
                        self._apply(msg)
                self._confirm()
        self.svc.take_over(term, lost[0], lost[2], self.synced_with == lost[0] and self.in_sync)  # type: ignore[index]
        self.took_over.set()

    def _takeover_due(self) -> bool:
        """The followed primary is gone, none is live, and this standby is the one to take over:
        it holds that primary's state, and its id is the smallest of the live standbys but that
        primary (caller holds the condition)."""
        if self._lost is None or self.primaries:
            return False
        if self.synced_with != self._lost[0]:
            return False  # it never held the state of the primary that went: not a candidate
        # (the primary that went may be back as a standby already: it stepped down; not a candidate)
        return self.svc.server_id <= min((self.standbys - {self._lost[0]}) | {self.svc.server_id})

    def _transfer_from(self, primary: tuple[str, int]) -> bool:
        s, p = self.svc.session, self.svc.prefix
        assert s is not None
        t0 = time.perf_counter()
        try:
            for reply in s.get(f"{p}/replica/state", timeout=TRANSFER_TIMEOUT_S):
                if reply.ok is None:
                    continue
                msg = codec.unpack(reply.ok.payload.to_bytes(), _BIG)
                if msg.get("primary") != primary[0]:
                    continue
                with self._cond:
                    self.applied = int(msg["rseq"])
                self.svc.install_state(msg["snapshot"], int(msg.get("term") or primary[1]), int(msg.get("seq") or 0))
                with self._cond:
                    self.synced_with = primary[0]
                _log("standby_synced", primary=primary[0], term=msg.get("term"), rseq=self.applied,
                     frames=len(self.svc.state.tree), transfer_ms=round((time.perf_counter() - t0) * 1e3, 2))
                return True
        except Exception as exc:  # noqa: BLE001 -- a failed transfer is tried again
            _log("state_transfer_failed", logging.WARNING, primary=primary[0], error=repr(exc))
            return False
        _log("state_transfer_failed", logging.WARNING, primary=primary[0], error="no state reply from the primary")
        return False
