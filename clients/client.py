"""The RFM client library: talk to the RFM server over zenoh.

>>> with connect("tcp/127.0.0.1:7447") as rfm:                      # doctest: +SKIP
...     rfm.define("probe", "earth", FixedMotion([7000.0, 0.0, 0.0]))
...     rfm.transform("sun", "probe", 0.0, [[0.0, 0.0, 0.0]])
...     with rfm.listener() as tf:                                   # local mirror, in-process lookups
...         tf.transform("sun", "probe", 0.0, [[0.0, 0.0, 0.0]])

Argument order is always ``(target, source)``: states given in ``source`` come back in ``target``.
Errors are the core's exception types (:mod:`rfm_server.frames.errors`), rebuilt from the wire code;
no answer before the deadline is :class:`~rfm_server.frames.errors.ServerUnavailableError`.

A client holds a liveliness token ``<prefix>/alive/<client_id>``: when it dies, the server marks
the frames it owns stale. When the server restarts (a new ``<prefix>/server/<id>`` token), the
client re-announces the frames it owns (op ``upsert``, with the samples it has published), and
listeners resynchronise their mirror; until then listeners keep answering from the mirror.
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np
import zenoh

from rfm_server.netconfig import DEFAULT_ENDPOINT, make_zenoh_config
from rfm_server.protocol import codec
from rfm_server.frames import errors
from rfm_server.frames.motion import Motion
from rfm_server.frames.transforms import StateTransform
from rfm_server.frames.tree import FrameTree

__all__ = ["connect", "RfmClient", "TreeListener", "TransformResult", "DEFAULT_ENDPOINT"]

_LOG = logging.getLogger("rfm.client")
#: most samples kept per owned sampled frame for re-announcement after a server restart.
REANNOUNCE_MAX_SAMPLES = 10_000
_F64 = np.dtype(np.float64)
#: how long re-announcement keeps retrying frames whose parent is not (yet) known to the server.
REANNOUNCE_PATIENCE_S = 10.0
_SAMPLE_DEFAULTS = {"velocity": [0.0, 0.0, 0.0], "orientation": [1.0, 0.0, 0.0, 0.0], "angular_velocity": [0.0, 0.0, 0.0]}


@dataclass
class TransformResult:
    """A transform answer: ``states`` (None when none were sent), ``transform`` (None unless
    asked or no states were sent), the ``path`` used and the ``stale`` frames on it."""

    states: np.ndarray | None
    transform: StateTransform | None
    path: list[str]
    stale: list[str]
    topology_version: int | None = None


def _client_id() -> str:
    host = re.sub(r"[^A-Za-z0-9_.:-]", "-", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


def _motion_dict(motion: Motion | dict[str, Any]) -> dict[str, Any]:
    return motion.to_dict() if isinstance(motion, Motion) else dict(motion)


def _zenoh_config(endpoint: str | Iterable[str] | None, mode: str | None, zenoh_config: str | None) -> zenoh.Config:
    """From ``zenoh_config`` if given (then only explicit ``endpoint``/``mode`` override it);
    else mode ``client`` to ``DEFAULT_ENDPOINT`` (a peer listens on an ephemeral loopback port)."""
    return make_zenoh_config(mode, None, endpoint, zenoh_config, default_mode="client",
                             default_listen=["tcp/127.0.0.1:0"], default_connect=[DEFAULT_ENDPOINT])


def connect(
    endpoint: str | Iterable[str] | None = None,
    *,
    prefix: str = "rfm",
    client_id: str | None = None,
    mode: str | None = None,
    zenoh_config: str | None = None,
    timeout_s: float = 5.0,
    wait_s: float = 10.0,
    session: zenoh.Session | None = None,
) -> "RfmClient":
    """Open a zenoh session to the RFM server and return a client (a context manager).

    ``endpoint``: zenoh locator(s) of the server or of a router in front of it (default
    ``tcp/127.0.0.1:7447``); ``mode``: zenoh mode of this process (default ``client``);
    ``zenoh_config``: a JSON5 file (``deploy/zenoh/client.json5``) whose endpoints and mode are
    kept unless ``endpoint`` / ``mode`` are given.
    Waits up to ``wait_s`` for the server to answer a status query (0: do not wait).
    ``session``: use an existing session (the client does not close it).
    """
    owns = session is None
    if session is None:
        conf = _zenoh_config(endpoint, mode, zenoh_config)
        deadline = time.monotonic() + max(wait_s, 0.0)
        while True:
            try:
                session = zenoh.open(conf)
                break
            except zenoh.ZError as exc:
                if time.monotonic() >= deadline:
                    raise errors.ServerUnavailableError(
                        f"cannot open a zenoh session to {endpoint!r}: {exc}") from None
                time.sleep(0.1)
                conf = _zenoh_config(endpoint, mode, zenoh_config)
    client = RfmClient(session, prefix=prefix, client_id=client_id, timeout_s=timeout_s, owns_session=owns)
    if wait_s > 0:
        try:
            client.wait_for_server(wait_s)
        except BaseException:
            client.close()
            raise
    return client


class RfmClient:
    """A connection to the RFM server (see :func:`connect`)."""

    def __init__(
        self,
        session: zenoh.Session,
        prefix: str = "rfm",
        client_id: str | None = None,
        timeout_s: float = 5.0,
        owns_session: bool = False,
    ) -> None:
        self.session = session
        self.prefix = prefix.rstrip("/")
        self._request_names: dict[str, tuple[str, str]] = {}
        self.client_id = client_id or _client_id()
        if not re.fullmatch(r"[A-Za-z0-9_.:-]{1,128}", self.client_id):
            raise errors.InvalidNameError(f"client id {self.client_id!r}: use 1-128 of A-Z a-z 0-9 _ . : -")
        self.timeout_s = timeout_s
        self._owns = owns_session
        self._lock = threading.RLock()
        self._owned: dict[str, dict[str, Any]] = {}  # last acknowledged definitions, in definition order
        self._kept: dict[str, dict[str, deque[Any]]] = {}  # samples published since, per sampled frame
        self._publishers: dict[str, Any] = {}
        self._seq = 0
        self._listeners: list[TreeListener] = []
        self._closed = False
        self.server_id: str | None = None
        self.reannounced = threading.Event()
        self.refusals: list[errors.FrameError] = []
        self._decls: list[Any] = []
        self._token = session.liveliness().declare_token(f"{self.prefix}/alive/{self.client_id}")
        self._decls.append(
            session.declare_subscriber(f"{self.prefix}/refused/{self.client_id}", self._on_refused))
        self._decls.append(
            session.liveliness().declare_subscriber(f"{self.prefix}/server/*", self._on_server, history=True))

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Undeclare everything (token first: the server marks owned frames stale) and close."""
        if self._closed:
            return
        self._closed = True
        for lst in list(self._listeners):
            lst.close()
        for d in list(self._publishers.values()) + self._decls:
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._publishers.clear()
        self._decls.clear()
        try:
            self._token.undeclare()
        except zenoh.ZError:
            pass
        if self._owns:
            self.session.close()

    def __enter__(self) -> "RfmClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ plumbing
    def request(self, kind: str, msg: dict[str, Any], timeout_s: float | None = None) -> dict[str, Any]:
        """Send one query to ``<prefix>/<kind>``; the validated reply, or the error raised."""
        payload = codec.encode(msg)
        names = self._request_names.get(kind)
        if names is None:  # the key expression and reply schema of each kind, built once
            names = self._request_names[kind] = (f"{self.prefix}/{kind}", f"{kind}_reply")
        replies = self.session.get(names[0], payload=payload,
                                   timeout=self.timeout_s if timeout_s is None else timeout_s)
        for reply in replies:
            ok = reply.ok
            if ok is not None:
                return codec.decode(ok.payload.to_bytes(), names[1])
            raise codec.error_from_wire(reply.err.payload.to_bytes())
        raise errors.ServerUnavailableError(
            f"no RFM server answered {self.prefix}/{kind} (is rfm-server running with prefix {self.prefix!r}?)")

    def wait_for_server(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """Block until the server answers a status query (or raise ServerUnavailableError)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self.status(timeout_s=min(1.0, max(deadline - time.monotonic(), 0.05)))
            except errors.ServerUnavailableError:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.05)

    def _on_refused(self, sample: zenoh.Sample) -> None:
        exc = codec.error_from_wire(sample.payload.to_bytes())
        self.refusals.append(exc)
        _LOG.warning("update refused by the server: %s", exc)

    def _on_server(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        sid = str(sample.key_expr).rsplit("/", 1)[-1]
        previous, self.server_id = self.server_id, sid
        if previous is not None and previous != sid:
            # a restarted server: re-announce owned frames (in a thread: no queries in a callback)
            threading.Thread(target=self._reannounce, name="rfm-reannounce", daemon=True).start()

    def _reannounce(self) -> None:
        """Upsert every owned frame, parents first. A parent owned by another client may not be
        back yet (a server restarted without a snapshot): such frames are retried for a while.

        Each frame's announcement is built and sent under the client lock, so no update of that
        frame is published between the two: an update published meanwhile would otherwise reach
        the server first and be overwritten by an announcement that lacks it.
        """
        self.reannounced.clear()
        with self._lock:
            pending = list(self._owned)
        deadline = time.monotonic() + REANNOUNCE_PATIENCE_S
        while pending and not self._closed:
            waiting = []
            for name in pending:
                with self._lock:
                    if name not in self._owned:
                        continue
                    fd = self._announcement(name)
                    try:
                        self.request("define", {"v": 1, "op": "upsert", "client_id": self.client_id, "frame": fd})
                    except (errors.ServerUnavailableError, errors.UnknownFrameError):
                        waiting.append(name)
                    except errors.FrameError as exc:
                        _LOG.warning("re-announcement of %r refused: %s", name, exc)
                    except zenoh.ZError:  # the session is closing under us
                        return
            pending = waiting
            if pending:
                if time.monotonic() > deadline:
                    _LOG.warning("could not re-announce %s", pending)
                    break
                time.sleep(0.1)
        self.reannounced.set()

    # ------------------------------------------------------------------ definitions
    def define(
        self,
        name: str,
        parent: str,
        motion: Motion | dict[str, Any],
        length_unit: str | None = None,
        time_unit: str | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Define a new frame owned by this client; returns the definition the server holds.

        Motion parameters are in the parent's units and axes; units default to the parent's.
        """
        fd: dict[str, Any] = {"name": name, "parent": parent, "motion": _motion_dict(motion)}
        if length_unit is not None:
            fd["length_unit"] = length_unit
        if time_unit is not None:
            fd["time_unit"] = time_unit
        if metadata is not None:
            fd["metadata"] = metadata
        reply = self.request("define", {"v": 1, "op": "define", "client_id": self.client_id, "frame": fd})
        self._remember(reply["frame"])
        return reply["frame"]

    def _remember(self, frame: dict[str, Any]) -> None:
        keep = {k: frame[k] for k in ("name", "parent", "motion", "length_unit", "time_unit", "metadata") if k in frame}
        with self._lock:
            self._owned[frame["name"]] = keep
            self._kept.pop(frame["name"], None)

    def redefine(self, name: str, motion: Motion | dict[str, Any] | None = None, parent: str | None = None) -> dict[str, Any]:
        """Change an owned frame's motion and/or parent (parent alone: keep its motion in space)."""
        msg: dict[str, Any] = {"v": 1, "op": "redefine", "client_id": self.client_id, "name": name}
        if motion is not None:
            msg["motion"] = _motion_dict(motion)
        if parent is not None:
            msg["parent"] = parent
        reply = self.request("define", msg)
        self._remember(reply["frame"])
        return reply["frame"]

    def remove(self, name: str) -> None:
        """Remove an owned frame (it must have no children)."""
        self.request("define", {"v": 1, "op": "remove", "client_id": self.client_id, "name": name})
        with self._lock:
            self._owned.pop(name, None)
            self._kept.pop(name, None)
            pub = self._publishers.pop(name, None)
        if pub is not None:
            pub.undeclare()

    @property
    def owned(self) -> list[str]:
        """Names of the frames this client owns, in definition order."""
        with self._lock:
            return list(self._owned)

    def _publisher(self, name: str) -> Any:
        pub = self._publishers.get(name)
        if pub is None:
            pub = self.session.declare_publisher(
                f"{self.prefix}/update/{name}",
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._publishers[name] = pub
        return pub

    def update(
        self,
        name: str,
        t: Any,
        position: Any,
        velocity: Any = None,
        orientation: Any = None,
        angular_velocity: Any = None,
    ) -> None:
        """Publish samples of an owned sampled frame (times in its parent's time unit).

        Fire-and-forget (reliable, blocking congestion control): the server applies and
        re-publishes them; a refusal arrives on ``<prefix>/refused/<client_id>`` and is kept in
        :attr:`refusals`.
        """
        t_arr = np.atleast_1d(np.asarray(t, dtype=np.float64))
        samples: dict[str, Any] = {"t": t_arr, "position": np.atleast_2d(np.asarray(position, dtype=np.float64))}
        for key, val in (("velocity", velocity), ("orientation", orientation), ("angular_velocity", angular_velocity)):
            if val is not None:
                samples[key] = np.atleast_2d(np.asarray(val, dtype=np.float64))
        with self._lock:
            self._seq += 1
            msg = {"v": 1, "name": name, "client_id": self.client_id, "seq": self._seq, "samples": samples}
            self._publisher(name).put(codec.encode(msg))
            self._keep_samples(name, samples)

    def _keep_samples(self, name: str, samples: dict[str, Any]) -> None:
        """Append published samples to the owned definition kept for re-announcement (bounded)."""
        fd = self._owned.get(name)
        if fd is None or fd.get("motion", {}).get("kind") != "sampled":
            return
        kept = self._kept.get(name)
        if kept is None:
            m = fd["motion"]
            cap = min(int(m.get("max_samples") or REANNOUNCE_MAX_SAMPLES), REANNOUNCE_MAX_SAMPLES)
            n0 = len(m.get("t") or [])
            kept = {"t": deque(m.get("t") or [], maxlen=cap),
                    "position": deque(m.get("position") or [], maxlen=cap)}
            for key, d in _SAMPLE_DEFAULTS.items():
                kept[key] = deque(m.get(key) or [d] * n0, maxlen=cap)
            self._kept[name] = kept
        n = len(samples["t"])
        kept["t"].extend(samples["t"].tolist())
        kept["position"].extend(samples["position"].tolist())
        for key, d in _SAMPLE_DEFAULTS.items():
            kept[key].extend(samples[key].tolist() if key in samples else [d] * n)

    def _announcement(self, name: str) -> dict[str, Any]:
        fd = dict(self._owned[name])
        kept = self._kept.get(name)
        if kept is not None:
            m = dict(fd["motion"])
            for key, q in kept.items():
                m[key] = list(q)
            fd["motion"] = m
        return fd

    def update_motion(self, name: str, motion: Motion | dict[str, Any]) -> None:
        """Publish new motion parameters of an owned frame (same parent)."""
        md = _motion_dict(motion)
        with self._lock:
            self._seq += 1
            msg = {"v": 1, "name": name, "client_id": self.client_id, "seq": self._seq, "motion": md}
            self._publisher(name).put(codec.encode(msg))
            if name in self._owned:
                self._owned[name]["motion"] = md

    # ------------------------------------------------------------------ queries
    def lookup(
        self,
        target: str,
        source: str,
        t: float,
        states: Any = None,
        keep_dtype: bool = False,
        want_transform: bool = False,
        order: int | None = None,
    ) -> TransformResult:
        """Transform ``states`` given in ``source`` into ``target`` at time ``t`` (server side)."""
        msg: dict[str, Any] = {"v": 1, "target": target, "source": source, "t": float(t)}
        if states is not None:
            x = states if type(states) is np.ndarray else np.asarray(states)
            if x.dtype is not _F64 and x.dtype != np.float32:
                x = x.astype(np.float64, copy=False)
            msg["states"] = x
            if keep_dtype:
                msg["keep_dtype"] = True
        if want_transform:
            msg["want_matrix"] = True
        if order is not None:
            msg["order"] = order
        r = self.request("transform", msg)
        T = StateTransform(r["matrix"], r["offset"]) if "matrix" in r else None
        return TransformResult(r.get("states"), T, r["path"], r["stale"], r.get("topology_version"))

    def transform(self, target: str, source: str, t: float, states: Any = None, keep_dtype: bool = False) -> Any:
        """States in ``target`` (same shape as given); with no states, the StateTransform."""
        if states is None:
            return self.lookup(target, source, t).transform
        # lookup() without building its TransformResult: the same request, the same reply
        x = states if type(states) is np.ndarray else np.asarray(states)
        if x.dtype is not _F64 and x.dtype != np.float32:
            x = x.astype(np.float64, copy=False)
        msg: dict[str, Any] = {"v": 1, "target": target, "source": source, "t": float(t), "states": x}
        if keep_dtype:
            msg["keep_dtype"] = True
        return self.request("transform", msg).get("states")

    def path(self, target: str, source: str) -> list[str]:
        """Frame names from ``source`` to ``target`` through their shared node."""
        return self.request("path", {"v": 1, "target": target, "source": source})["path"]

    def list_frames(self, root: str | None = None) -> list[str]:
        """Names of the whole tree (or the subtree under ``root``), parents first."""
        msg: dict[str, Any] = {"v": 1, "names_only": True}
        if root is not None:
            msg["root"] = root
        return self.request("list", msg)["names"]

    def frames(self, root: str | None = None) -> dict[str, Any]:
        """The full listing: ``global_frame``, units, ``frames`` (definitions), ``stale``..."""
        msg: dict[str, Any] = {"v": 1}
        if root is not None:
            msg["root"] = root
        return self.request("list", msg)

    def frame(self, name: str) -> dict[str, Any]:
        """The definition of one frame (from ``<prefix>/frames/<name>``)."""
        # the name becomes a key expression: refuse wildcards here, as the server would
        codec.schemas().check("path_request", {"v": 1, "target": name, "source": name})
        for reply in self.session.get(f"{self.prefix}/frames/{name}", timeout=self.timeout_s):
            if reply.ok is not None:
                return codec.decode(reply.ok.payload.to_bytes(), "frame_definition")["frame"]
            raise codec.error_from_wire(reply.err.payload.to_bytes())
        raise errors.ServerUnavailableError(f"no RFM server answered {self.prefix}/frames/{name}")

    def status(self, timeout_s: float | None = None) -> dict[str, Any]:
        """Server status: frame count, clients alive, requests served, errors, latencies (us)."""
        return self.request("status", {"v": 1}, timeout_s=timeout_s)

    def kinematics(self, nav: str, inertial: str, t: float, expressed_in: str = "nav",
                   timeout_s: float | None = None) -> Any:
        """Kinematics of navigation frame ``nav`` relative to ``inertial`` at tree time ``t``,
        computed by the server (``<prefix>/kinematics``), as a
        :class:`~rfm_server.dynamics.NavKinematics` like :func:`~rfm_server.dynamics.frame_kinematics`.

        The ``_nav`` fields (and ``R_nav2inertial``) are the server's own values, exactly; the
        ``_inertial`` fields are rotated from them, so they are in ``nav``'s units (they equal
        ``frame_kinematics``'s when both frames share units; ask ``expressed_in="inertial"`` for
        the inertial side in the inertial frame's units). ``length_ratio`` / ``time_ratio`` are 1.
        Errors are the core's (unknown frame, not connected, extrapolation, stale with
        ``--stale-policy refuse``).
        """
        from rfm_server.protocol.kinematics import kinematics_from_reply

        msg: dict[str, Any] = {"v": 1, "nav": nav, "inertial": inertial, "t": float(t)}
        if expressed_in != "nav":
            msg["expressed_in"] = expressed_in
        return kinematics_from_reply(self.request("kinematics", msg, timeout_s=timeout_s))

    def intermediate(self, msg: dict[str, Any]) -> dict[str, Any]:
        """Raw intermediate-frame request (``schemas/intermediate_request.json``)."""
        full = {"v": 1, "client_id": self.client_id, **msg}
        return self.request("intermediate", full)

    def listener(self) -> "TreeListener":
        """A local mirror of the tree kept current by subscription (see :class:`TreeListener`)."""
        lst = TreeListener(self)
        self._listeners.append(lst)
        return lst


class TreeListener:
    """A local copy of the server's tree that answers transforms in-process (like a tf2 listener).

    One ``list`` query takes the whole tree, then ``<prefix>/frames/**`` events keep it current
    (events carry a server-wide sequence number: a gap or a new server id triggers a resync).
    When the server is gone it keeps answering from the mirror; when a server (re)appears it
    resynchronises. :attr:`synced` is set while the mirror follows a live server.
    """

    def __init__(self, client: RfmClient, sync_timeout_s: float | None = None) -> None:
        self.client = client
        self.prefix = client.prefix
        self.tree: FrameTree | None = None
        self.server_id: str | None = None
        self.last_seq = 0
        self.synced = threading.Event()
        self.resyncs = 0
        self._lock = threading.RLock()
        self._pending: list[dict[str, Any]] = []
        self._syncing = False
        self._closed = False
        self._resync_lock = threading.Lock()
        self._wake = threading.Event()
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
        if self._closed:
            return
        self._closed = True
        self._wake.set()
        for d in self._decls:
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        if self._worker.is_alive():
            self._worker.join(timeout=5)
        if self in self.client._listeners:
            self.client._listeners.remove(self)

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
            with self._lock:
                self.tree = tree
                self.server_id = listing.get("server_id")
                self.last_seq = listing.get("seq", 0)
                pending, self._pending, self._syncing = self._pending, [], False
                self.resyncs += 1
                for ev in pending:
                    self._apply(ev)
                self.synced.set()

    def _run(self) -> None:
        while not self._closed:
            self._wake.wait()
            self._wake.clear()
            if self._closed:
                return
            for attempt in range(100):
                if self._closed:
                    return
                try:
                    self.resync()
                    break
                except errors.FrameError:
                    time.sleep(0.1)
                except zenoh.ZError:  # the session is closing under us
                    return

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
        try:
            ev = codec.decode(sample.payload.to_bytes(), "frame_definition")
        except errors.FrameError as exc:
            _LOG.warning("ignored a malformed frame event on %s: %s", sample.key_expr, exc)
            return
        if ev["event"] == "snapshot":
            return
        with self._lock:
            if self._syncing:
                self._pending.append(ev)
                return
            self._apply(ev)

    def _apply(self, ev: dict[str, Any]) -> None:
        """Apply one event to the mirror (lock held); anything odd -> resync."""
        if ev["server_id"] != self.server_id:
            self._request_resync()
            return
        seq = ev["seq"]
        if seq <= self.last_seq:
            return
        if seq != self.last_seq + 1:
            self._request_resync()
            return
        self.last_seq = seq
        tree = self.tree
        assert tree is not None
        name = ev["name"]
        kind = ev["event"]
        try:
            if kind == "defined":
                tree.add_from_dict(ev["frame"])
            elif kind == "redefined":
                fd = ev["frame"]
                from rfm_server.frames.motion import motion_from_dict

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
                    from rfm_server.frames.motion import motion_from_dict

                    tree.update_motion(name, motion_from_dict(ev["motion"]))
            elif kind == "removed":
                tree.remove(name)
            elif kind in ("stale", "fresh"):
                tree.set_stale(name, kind == "stale")
        except errors.FrameError as exc:
            _LOG.warning("mirror out of step at event %s (%s %r): %s; resynchronising", seq, kind, name, exc)
            self._request_resync()

    def wait_synced(self, timeout_s: float = 10.0) -> bool:
        return self.synced.wait(timeout_s)

    def wait_for(self, predicate: Any, timeout_s: float = 5.0) -> bool:
        """Wait until ``predicate(tree)`` is true on the mirror (polls every millisecond)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if self.tree is not None and predicate(self.tree):
                    return True
            time.sleep(0.001)
        return False

    # ------------------------------------------------------------------ lookups (in-process)
    def transform(self, target: str, source: str, t: float, states: Any = None, keep_dtype: bool = False) -> Any:
        """Like :meth:`RfmClient.transform`, answered from the mirror."""
        with self._lock:
            tree = self.tree
            assert tree is not None
            if states is None:
                return tree.transform(target, source, t)
            return tree.transform_states(target, source, t, states, keep_dtype=keep_dtype)

    def lookup_transform(self, target: str, source: str, t: float, order: int = 2) -> StateTransform:
        with self._lock:
            return self.tree.transform(target, source, t, order)  # type: ignore[union-attr]

    def lookup(self, target: str, source: str, t: float, states: Any = None) -> TransformResult:
        with self._lock:
            tree = self.tree
            assert tree is not None
            frames = tree.path_frames(target, source)
            x = None
            T = tree.transform(target, source, t)
            if states is not None:
                x = np.asarray(states)
                T = tree.transform(target, source, t, order=max(x.shape[-1] // 3, 1))
                x = T.apply(x)
            return TransformResult(x, T, [f.name for f in frames], [f.name for f in frames if f.stale],
                                   tree.topology_version)

    def path(self, target: str, source: str) -> list[str]:
        with self._lock:
            return self.tree.path(target, source)  # type: ignore[union-attr]

    def kinematics(self, nav: str, inertial: str, t: float) -> Any:
        """Like :meth:`RfmClient.kinematics`, computed from the mirror
        (:func:`~rfm_server.dynamics.frame_kinematics` on the local tree: both sides in their
        own frame's units)."""
        from rfm_server.dynamics import frame_kinematics

        with self._lock:
            return frame_kinematics(self.tree, nav, inertial, t)

    def frames(self) -> list[str]:
        with self._lock:
            return self.tree.frames()  # type: ignore[union-attr]

    def is_stale(self, name: str) -> bool:
        with self._lock:
            return bool(self.tree.frame(name).stale)  # type: ignore[union-attr]

    def __contains__(self, name: object) -> bool:
        with self._lock:
            return self.tree is not None and name in self.tree
