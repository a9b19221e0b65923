"""The RFM daemon: one zenoh session serving one :class:`~rfm_server.frames.tree.FrameTree`.

Key expressions (``P`` is the configurable prefix, default ``rfm``):

=============================  ===========  ====================================================
key                            kind         message (``schemas/``)
=============================  ===========  ====================================================
``P/define``                   queryable    define_request -> define_reply
``P/transform``                queryable    transform_request -> transform_reply
``P/path``                     queryable    path_request -> path_reply
``P/list``                     queryable    list_request -> list_reply
``P/status``                   queryable    status_request -> status_reply
``P/intermediate``             queryable    intermediate_request -> intermediate_reply
``P/kinematics``               queryable    kinematics_request -> kinematics_reply (issue 6)
``P/frames/<name>``            publication  frame_definition (every accepted change, by the server)
``P/frames/**``                queryable    frame_definition per frame (late joiners)
``P/update/<name>``            subscriber   frame_update (owners' samples and parameters)
``P/refused/<client_id>``      publication  error_reply for a refused update (no reply channel)
``P/alive/<client_id>``        liveliness   clients' tokens (owner gone -> its frames stale)
``P/server/<server_id>``       liveliness   the server's token (a new id = a restarted server)
=============================  ===========  ====================================================

Errors are ``reply_err`` with an ``error_reply`` payload. Every refusal is logged as a JSON line
on stderr saying what was refused and why.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import threading
import time
import traceback
import uuid
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import zenoh

from rfm_server.netconfig import DEFAULT_ENDPOINT, make_zenoh_config
from rfm_server.protocol import codec
from rfm_server.frames import errors
from rfm_server.frames.motion import motion_from_dict
from rfm_server.frames.tree import FrameTree

__all__ = ["ServiceConfig", "RfmService", "load_frames_file", "JsonFormatter", "log"]

SERVICE_VERSION = "0.1.0"
_LOG = logging.getLogger("rfm.server")


# --------------------------------------------------------------------------------------------
# logging


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, event and the record's structured fields."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": round(record.created, 6),
            "level": record.levelname.lower(),
            "logger": record.name,
            "event": record.getMessage(),
        }
        extra = getattr(record, "fields", None)
        if extra:
            out.update(extra)
        if record.exc_info:
            out["traceback"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def log(event: str, level: int = logging.INFO, **fields: Any) -> None:
    """Log a structured event (fields become JSON keys)."""
    if _LOG.isEnabledFor(level):
        _LOG.log(level, event, extra={"fields": fields})


# --------------------------------------------------------------------------------------------
# configuration


@dataclass
class ServiceConfig:
    """Everything the daemon needs; the command line fills one of these."""

    prefix: str = "rfm"
    mode: str = "peer"
    listen: list[str] | None = None  # None: tcp/127.0.0.1:7447 unless a config file says
    connect: list[str] | None = None
    zenoh_config: str | None = None
    frames: str | None = None  # TOML initial network; None: empty tree
    snapshot: str | None = None
    stale_policy: str = "answer"  # or "refuse"
    limits: codec.Limits = field(default_factory=codec.Limits)
    server_id: str | None = None
    snapshot_interval_s: float = 0.5
    root: str = "ssb"
    length_unit: str = "AU"
    time_unit: str = "s"


DEFAULT_LISTEN = [DEFAULT_ENDPOINT]


_DEG = math.pi / 180.0


def load_frames_file(path: str | os.PathLike[str]) -> FrameTree:
    """Build a tree from a TOML network description (see ``deploy/frames/solar_system.toml``).

    ``[tree]`` gives ``root``, ``length_unit``, ``time_unit`` (and optionally ``global_frame``);
    each ``[[frames]]`` table gives ``name``, ``parent``, ``motion`` (a motion map, Kepler angles
    in radians or as ``i_deg``, ``raan_deg``, ``argp_deg``, ``mean_anomaly_deg``), and optional
    ``length_unit``, ``time_unit``, ``metadata``. Frames may appear in any order.
    """
    import tomllib

    with open(path, "rb") as fh:
        doc = tomllib.load(fh)
    head = doc.get("tree", {})
    root = {
        "name": head.get("root", "ssb"),
        "length_unit": head.get("length_unit", "AU"),
        "time_unit": head.get("time_unit", "s"),
        "global_frame": head.get("global_frame"),
    }
    frames = []
    for i, d in enumerate(doc.get("frames", [])):
        d = dict(d)
        m = dict(d.get("motion", {"kind": "fixed"}))
        for k in ("i", "raan", "argp", "mean_anomaly"):
            if k + "_deg" in m:
                m[k] = float(m.pop(k + "_deg")) * _DEG
        d["motion"] = m
        d.setdefault("owner", None)
        try:
            codec.schemas().check("frame_definition", {"v": 1, "event": "snapshot", "name": d.get("name", "?"),
                                                       "seq": 0, "server_id": "file", "frame": d})
        except errors.InvalidMessageError as exc:
            raise errors.InvalidDefinitionError(f"{path}: frames[{i}]: {exc.message}") from None
        frames.append(d)
    return FrameTree.from_dicts(root, frames)


# --------------------------------------------------------------------------------------------
# statistics


class _Stats:
    def __init__(self) -> None:
        self.started = time.time()
        self.requests: dict[str, int] = {}
        self.errors: dict[str, int] = {}
        self.latency: dict[str, deque[float]] = {}
        self.updates_applied = 0
        self.lock = threading.Lock()

    def served(self, kind: str, dt_us: float) -> None:
        with self.lock:
            self.requests[kind] = self.requests.get(kind, 0) + 1
            q = self.latency.get(kind)
            if q is None:
                q = self.latency[kind] = deque(maxlen=4096)
            q.append(dt_us)

    def error(self, name: str) -> None:
        with self.lock:
            self.errors[name] = self.errors.get(name, 0) + 1

    def percentiles(self) -> dict[str, dict[str, float]]:
        with self.lock:
            items = [(k, np.asarray(v)) for k, v in self.latency.items() if v]
        out = {}
        for k, a in items:
            p50, p90, p99 = np.percentile(a, [50, 90, 99])
            out[k] = {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(a.max()), "n": float(a.size)}
        return out


# --------------------------------------------------------------------------------------------
# the service


def _same_definition(tree: FrameTree, name: str, fd: dict[str, Any]) -> bool:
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


class RfmService:
    """The daemon. ``open()`` declares everything; ``close()`` undeclares it and closes the session."""

    def __init__(self, cfg: ServiceConfig, tree: FrameTree | None = None) -> None:
        if cfg.stale_policy not in ("answer", "refuse"):
            raise ValueError(f"stale_policy must be 'answer' or 'refuse', got {cfg.stale_policy!r}")
        self.cfg = cfg
        self.prefix = cfg.prefix.rstrip("/")
        self.server_id = cfg.server_id or uuid.uuid4().hex[:12]
        self.lock = threading.RLock()
        self.stats = _Stats()
        self.alive: set[str] = set()
        self.seq = 0
        self._dirty = False
        self._stop = threading.Event()
        self._decls: list[Any] = []
        self._event_pubs: dict[str, Any] = {}  # one publisher per frame key, declared on first event
        self.session: zenoh.Session | None = None
        self._snap_thread: threading.Thread | None = None
        self.loaded_from = "argument"
        self.tree = tree if tree is not None else self._load_tree()
        #: the intermediate-frame manager's handler ``fn(service, msg) -> reply dict``, set by
        #: :func:`rfm_server.protocol.intermediate.install` (the paper's IFM, commanded by the RFM)
        self.intermediate_handler: Callable[["RfmService", dict[str, Any]], dict[str, Any]]
        from rfm_server.protocol.intermediate import install as _install_intermediate

        self.intermediate_manager = _install_intermediate(self)

    # ---------------------------------------------------------------- start / stop
    def _load_tree(self) -> FrameTree:
        snap = self.cfg.snapshot
        if snap and os.path.exists(snap):
            with open(snap, "rb") as fh:
                data = codec.unpack(fh.read())
            tree = FrameTree.from_dicts(data["root"], data["frames"])
            for d in data["frames"]:
                if d.get("stale"):
                    tree.set_stale(d["name"], True)
            self.loaded_from = "snapshot"
            log("snapshot_loaded", path=snap, frames=len(tree), saved_by=data.get("server_id"))
            return tree
        if self.cfg.frames:
            tree = load_frames_file(self.cfg.frames)
            self.loaded_from = "frames"
            log("frames_loaded", path=self.cfg.frames, frames=len(tree))
            return tree
        self.loaded_from = "empty"
        return FrameTree(self.cfg.root, self.cfg.length_unit, self.cfg.time_unit)

    def open(self) -> "RfmService":
        conf = make_zenoh_config(self.cfg.mode, self.cfg.listen, self.cfg.connect, self.cfg.zenoh_config,
                                 default_listen=DEFAULT_LISTEN)
        self.session = zenoh.open(conf)
        s = self.session
        p = self.prefix
        try:
            live = s.liveliness()
            self._decls.append(
                live.declare_subscriber(f"{p}/alive/*", self._on_liveliness, history=True)
            )
            # seed the set of live clients before deciding which restored frames are stale
            for reply in live.get(f"{p}/alive/*", timeout=0.3):
                if reply.ok is not None:
                    self._client_up(self._client_of(str(reply.ok.key_expr)), announce=False)
            with self.lock:
                for name in self.tree.frames():
                    f = self.tree.frame(name)
                    if f.owner is not None and f.owner not in self.alive:
                        f.stale = True
            q = s.declare_queryable
            self._decls += [
                q(f"{p}/define", lambda qr: self._serve(qr, "define", self._define, "define_request")),
                q(f"{p}/transform", lambda qr: self._serve(qr, "transform", self._transform, "transform_request")),
                q(f"{p}/path", lambda qr: self._serve(qr, "path", self._path, "path_request")),
                q(f"{p}/list", lambda qr: self._serve(qr, "list", self._list, "list_request")),
                q(f"{p}/status", lambda qr: self._serve(qr, "status", self._status, "status_request")),
                q(f"{p}/intermediate", lambda qr: self._serve(qr, "intermediate", self._intermediate, "intermediate_request")),
                q(f"{p}/kinematics", lambda qr: self._serve(qr, "kinematics", self._kinematics, "kinematics_request")),
                q(f"{p}/frames/**", self._on_frames_query),
                s.declare_subscriber(f"{p}/update/**", self._on_update),
            ]
            if self.cfg.snapshot and self.loaded_from != "snapshot":
                with self.lock:
                    self._persist()
            self._decls.append(live.declare_token(f"{p}/server/{self.server_id}"))
        except BaseException:
            self.close()
            raise
        if self.cfg.snapshot:
            self._snap_thread = threading.Thread(target=self._snapshot_loop, name="rfm-snapshot", daemon=True)
            self._snap_thread.start()
        log("ready", prefix=p, server_id=self.server_id, frames=len(self.tree), loaded_from=self.loaded_from,
            stale_policy=self.cfg.stale_policy, snapshot=self.cfg.snapshot,
            listen=self.cfg.listen or (None if self.cfg.zenoh_config else DEFAULT_LISTEN))
        return self

    def close(self) -> None:
        """Undeclare every zenoh object, write a last snapshot, close the session (idempotent)."""
        self._stop.set()
        if self._snap_thread is not None:
            self._snap_thread.join(timeout=5)
            self._snap_thread = None
        with self.lock:
            pubs, self._event_pubs = list(self._event_pubs.values()), {}
        for d in pubs + list(reversed(self._decls)):
            try:
                d.undeclare()
            except zenoh.ZError as exc:  # already gone with a closing session
                log("undeclare_failed", logging.DEBUG, error=str(exc))
        self._decls.clear()
        if self.cfg.snapshot and self._dirty:
            with self.lock:
                self._persist()
        if self.session is not None:
            self.session.close()
            self.session = None
            log("closed", server_id=self.server_id)

    def __enter__(self) -> "RfmService":
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---------------------------------------------------------------- persistence
    def _persist(self) -> None:
        """Write the snapshot atomically: temporary file, fsync, rename, fsync of the folder."""
        path = self.cfg.snapshot
        if not path:
            return
        frames = []
        for d in self.tree.to_dicts():
            d["stale"] = self.tree.frame(d["name"]).stale
            frames.append(d)
        data = codec.encode({"v": 1, "kind": "rfm-snapshot", "server_id": self.server_id, "saved_at": time.time(),
                             "root": self.tree.root_dict(), "frames": frames})
        folder = os.path.dirname(os.path.abspath(path))
        tmp = os.path.join(folder, f".{os.path.basename(path)}.tmp-{os.getpid()}")
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
        self._dirty = False

    def _snapshot_loop(self) -> None:
        while not self._stop.wait(self.cfg.snapshot_interval_s):
            if self._dirty:
                try:
                    with self.lock:
                        self._persist()
                except OSError as exc:
                    log("snapshot_failed", logging.ERROR, path=self.cfg.snapshot, error=str(exc))

    # ---------------------------------------------------------------- events
    def _publish(self, event: str, name: str, **extra: Any) -> None:
        """Publish one frame event (caller holds the lock, so seq order = publication order)."""
        self.seq += 1
        msg: dict[str, Any] = {"v": 1, "event": event, "name": name, "seq": self.seq, "server_id": self.server_id,
                               "topology_version": self.tree.topology_version}
        msg.update(extra)
        if self.session is None:
            return
        pub = self._event_pubs.get(name)
        if pub is None:
            if len(self._event_pubs) >= 10_000:  # bound the cache (frames come and go)
                for old in self._event_pubs.values():
                    old.undeclare()
                self._event_pubs.clear()
            pub = self._event_pubs[name] = self.session.declare_publisher(
                f"{self.prefix}/frames/{name}", congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE)
        pub.put(codec.encode(msg))
        if event == "removed":
            self._event_pubs.pop(name).undeclare()

    def _frame_dict(self, name: str) -> dict[str, Any]:
        d = self.tree.frame_to_dict(name)
        f = self.tree.frame(name)
        d["stale"] = f.stale
        d["depth"] = f.depth
        return d

    # ---------------------------------------------------------------- liveliness
    def _client_of(self, key: str) -> str:
        return key[len(self.prefix) + len("/alive/"):]

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        cid = self._client_of(str(sample.key_expr))
        if sample.kind == zenoh.SampleKind.PUT:
            self._client_up(cid, announce=True)
        else:
            self._client_down(cid)

    def _client_up(self, cid: str, announce: bool) -> None:
        with self.lock:
            self.alive.add(cid)
            fresh = [n for n in self.tree.frames() if self.tree.frame(n).owner == cid and self.tree.frame(n).stale]
            for n in fresh:
                self.tree.set_stale(n, False)
                if announce:
                    self._publish("fresh", n, stale=False, frame=self._frame_dict(n))
            if fresh:
                self._dirty = True
        log("client_up", client_id=cid, frames_fresh=fresh)

    def _client_down(self, cid: str) -> None:
        with self.lock:
            self.alive.discard(cid)
            owned = [n for n in self.tree.frames() if self.tree.frame(n).owner == cid]
            for n in owned:
                self.tree.set_stale(n, True)
                self._publish("stale", n, stale=True, frame=self._frame_dict(n))
            if owned:
                self._dirty = True
        log("client_down", logging.WARNING, client_id=cid, frames_stale=owned)

    # ---------------------------------------------------------------- query plumbing
    def _serve(self, query: zenoh.Query, kind: str, fn: Callable[[dict[str, Any]], dict[str, Any]],
               schema: str | None = None) -> None:
        """Decode, validate, answer; counters and latency are recorded before the reply leaves,
        so a status query sent after a reply always counts that request."""
        t0 = time.perf_counter()
        with query:
            msg: dict[str, Any] | None = None
            try:
                payload = query.payload
                raw = payload.to_bytes() if payload is not None else b""
                msg = codec.decode(raw, schema or f"{kind}_request", self.cfg.limits)
                out = codec.encode(fn(msg))
                self.stats.served(kind, (time.perf_counter() - t0) * 1e6)
                query.reply(query.key_expr, out)
            except errors.FrameError as exc:
                self._refuse(kind, exc, msg)
                self.stats.served(kind, (time.perf_counter() - t0) * 1e6)
                query.reply_err(codec.encode(codec.error_to_wire(exc)))
            except Exception as exc:  # noqa: BLE001 -- a bug must not kill the server; it is logged
                err = errors.InternalError(f"{kind}: {type(exc).__name__}: {exc}")
                log("internal_error", logging.ERROR, request=kind, error=str(exc), traceback=traceback.format_exc())
                self.stats.error(err.name)
                self.stats.served(kind, (time.perf_counter() - t0) * 1e6)
                query.reply_err(codec.encode(codec.error_to_wire(err)))

    def _refuse(self, kind: str, exc: errors.FrameError, msg: dict[str, Any] | None) -> None:
        self.stats.error(exc.name)
        fields: dict[str, Any] = {"request": kind, "code": exc.code, "error": exc.name, "message": exc.message}
        if getattr(exc, "field", None):
            fields["field"] = exc.field  # type: ignore[attr-defined]
        if msg:
            for k in ("client_id", "op", "target", "source"):
                if k in msg:
                    fields[k] = msg[k]
            if "name" in msg:
                fields["frame_name"] = msg["name"]
            if "frame" in msg and isinstance(msg["frame"], dict):
                fields["frame_name"] = msg["frame"].get("name")
        log("refused", logging.WARNING, **fields)

    # ---------------------------------------------------------------- handlers
    def _stale_on(self, frames: list[Any]) -> list[str]:
        stale = [f.name for f in frames if f.stale]
        if stale and self.cfg.stale_policy == "refuse":
            owners = sorted({str(self.tree.frame(n).owner) for n in stale})
            raise errors.StaleFrameError(
                f"frames {stale} on the path are stale (owner(s) {owners} gone); "
                "this server refuses stale frames (--stale-policy refuse)"
            )
        return stale

    def _transform(self, msg: dict[str, Any]) -> dict[str, Any]:
        target, source, t = msg["target"], msg["source"], float(msg["t"])
        states = msg.get("states")
        order = msg.get("order")
        if states is not None:
            width = states.shape[-1]
            if width not in (3, 6, 9):
                raise self._field_error(
                    errors.InvalidMessageError(f"states must have 3, 6 or 9 columns, got shape {list(states.shape)}"),
                    "states")
            need = width // 3
            if order is None:
                order = need
            elif order < need:
                raise self._field_error(errors.InvalidMessageError(
                    f"states of width {width} need order {need}, the request asks order {order}"), "order")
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
            out["states"] = T.apply(states, keep_dtype=bool(msg.get("keep_dtype", False)))
        if states is None or msg.get("want_matrix"):
            out["matrix"] = T.matrix
            out["offset"] = T.offset
        return out

    @staticmethod
    def _field_error(exc: errors.FrameError, fieldname: str) -> errors.FrameError:
        exc.field = fieldname  # type: ignore[attr-defined]
        return exc

    def _path(self, msg: dict[str, Any]) -> dict[str, Any]:
        with self.lock:
            frames = self.tree.path_frames(msg["target"], msg["source"])
            stale = [f.name for f in frames if f.stale]
            topo = self.tree.topology_version
        return {"v": 1, "target": msg["target"], "source": msg["source"], "path": [f.name for f in frames],
                "stale": stale, "topology_version": topo}

    def _list(self, msg: dict[str, Any]) -> dict[str, Any]:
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
                out["frames"] = [self._frame_dict(n) for n in names]
        return out

    def _status(self, msg: dict[str, Any]) -> dict[str, Any]:
        with self.lock:
            stale = [n for n in self.tree.frames() if self.tree.frame(n).stale]
            out = {
                "v": 1, "server_id": self.server_id, "version": SERVICE_VERSION,
                "uptime_s": time.time() - self.stats.started, "global_frame": self.tree.global_frame,
                "frame_count": len(self.tree), "stale_frames": stale, "clients_alive": sorted(self.alive),
                "topology_version": self.tree.topology_version,
                "updates_applied": self.stats.updates_applied, "stale_policy": self.cfg.stale_policy,
                "snapshot": self.cfg.snapshot,
                "limits": {"max_batch": self.cfg.limits.max_batch, "max_message_bytes": self.cfg.limits.max_message_bytes},
            }
        with self.stats.lock:
            out["requests_served"] = dict(self.stats.requests)
            out["errors"] = dict(self.stats.errors)
        out["latency_us"] = self.stats.percentiles()
        return out

    def _intermediate(self, msg: dict[str, Any]) -> dict[str, Any]:
        return self.intermediate_handler(self, msg)

    # --- frame kinematics for dynamic models (rfm_server.dynamics, issue 6) ---
    def _kinematics(self, msg: dict[str, Any]) -> dict[str, Any]:
        """Kinematics of ``nav`` relative to ``inertial`` (``handle_kinematics_request``); the
        reply schema has no stale list, so stale frames on the path are answered unless the
        server refuses them (``--stale-policy refuse``)."""
        from rfm_server.protocol.kinematics import handle_kinematics_request

        with self.lock:
            self._stale_on(self.tree.path_frames(msg["inertial"], msg["nav"]))
            return handle_kinematics_request(self.tree, msg)
    # --- end frame kinematics ---

    def _owned(self, name: str, cid: str, what: str) -> Any:
        f = self.tree.frame(name)
        if f.owner != cid:
            raise errors.NotOwnerError(
                f"client {cid!r} cannot {what} frame {name!r}: it is owned by "
                f"{'the server configuration' if f.owner is None else repr(f.owner)}"
            )
        return f

    def _define(self, msg: dict[str, Any]) -> dict[str, Any]:
        op, cid = msg["op"], msg["client_id"]
        with self.lock:
            tree = self.tree
            undo: Callable[[], None] | None = None
            event = "defined"
            if op in ("define", "upsert"):
                fd = msg["frame"]
                name = fd["name"]
                if fd.get("parent") is None:
                    raise self._field_error(errors.InvalidDefinitionError(
                        f"frame {name!r} needs a definition frame (parent); only the root has none"), "frame.parent")
                if fd.get("motion") is None:
                    raise self._field_error(errors.InvalidDefinitionError(
                        f"frame {name!r} needs a motion"), "frame.motion")
                if name in tree:
                    f = tree.frame(name)
                    if f.owner == cid and _same_definition(tree, name, fd):
                        if f.stale:
                            tree.set_stale(name, False)
                            self._publish("fresh", name, stale=False, frame=self._frame_dict(name))
                        return {"v": 1, "ok": True, "op": op, "name": name, "topology_version": tree.topology_version,
                                "frame": self._frame_dict(name), "persisted": bool(self.cfg.snapshot)}
                    if op == "define":
                        raise errors.DuplicateFrameError(
                            f"frame {name!r} already exists (parent {f.parent!r}, owner {f.owner!r}); "
                            "its owner may redefine it with op 'redefine' or 'upsert'")
                    self._owned(name, cid, "replace")
                    old = tree.frame_to_dict(name)
                    motion = motion_from_dict(fd["motion"])
                    tree.redefine(name, motion=motion, parent=fd["parent"],
                                  length_unit=fd.get("length_unit"), time_unit=fd.get("time_unit"))
                    f.metadata = dict(fd.get("metadata") or {})
                    was_stale = f.stale
                    f.stale = False

                    def undo(old: dict[str, Any] = old, f: Any = f, was_stale: bool = was_stale) -> None:
                        tree.redefine(old["name"], motion=motion_from_dict(old["motion"]), parent=old["parent"],
                                      length_unit=old["length_unit"], time_unit=old["time_unit"])
                        f.metadata = old["metadata"]
                        f.stale = was_stale
                    event = "redefined"
                else:
                    tree.add(name, fd["parent"], motion_from_dict(fd["motion"]), fd.get("length_unit"),
                             fd.get("time_unit"), owner=cid, metadata=fd.get("metadata"))

                    def undo(name: str = name) -> None:
                        tree.remove(name)
            elif op == "redefine":
                name = msg["name"]
                f = self._owned(name, cid, "redefine")
                if "motion" not in msg and "parent" not in msg:
                    raise self._field_error(errors.InvalidMessageError(
                        f"redefine of {name!r} names neither a motion nor a parent"), "motion")
                old = tree.frame_to_dict(name)
                motion = motion_from_dict(msg["motion"]) if "motion" in msg else None
                if motion is None:
                    tree.reparent(name, msg["parent"])
                else:
                    tree.redefine(name, motion=motion, parent=msg.get("parent"))

                def undo(old: dict[str, Any] = old) -> None:
                    tree.redefine(old["name"], motion=motion_from_dict(old["motion"]), parent=old["parent"])
                event = "redefined"
            else:  # remove
                name = msg["name"]
                self._owned(name, cid, "remove")
                old = tree.frame_to_dict(name)
                was_stale = tree.frame(name).stale
                tree.remove(name)

                def undo(old: dict[str, Any] = old, was_stale: bool = was_stale) -> None:
                    tree.add_from_dict(old)
                    tree.set_stale(old["name"], was_stale)
                event = "removed"
            try:
                self._persist()
            except OSError as exc:
                undo()
                raise errors.InternalError(
                    f"could not write the snapshot {self.cfg.snapshot!r} ({exc}); the {op} of {name!r} was undone"
                ) from None
            frame = None if event == "removed" else self._frame_dict(name)
            self._publish(event, name, frame=frame, stale=False, global_frame=tree.global_frame)
            reply = {"v": 1, "ok": True, "op": op, "name": name, "topology_version": tree.topology_version,
                     "frame": frame, "persisted": bool(self.cfg.snapshot)}
        if event != "removed" and cid not in self.alive:
            log("no_liveliness_token", logging.WARNING, client_id=cid, name=name,
                message=f"client {cid!r} holds no token {self.prefix}/alive/{cid}: its frames cannot be "
                        "flagged stale if it dies")
        log(event, client_id=cid, name=name, op=op)
        return reply

    # ---------------------------------------------------------------- updates
    def _on_update(self, sample: zenoh.Sample) -> None:
        msg: dict[str, Any] | None = None
        key = str(sample.key_expr)
        try:
            msg = codec.decode(sample.payload.to_bytes(), "frame_update", self.cfg.limits)
            name = msg["name"]
            if key != f"{self.prefix}/update/{name}":
                raise self._field_error(errors.InvalidMessageError(
                    f"update for frame {name!r} published on {key!r}; expected {self.prefix}/update/{name}"), "name")
            with self.lock:
                self._owned(name, msg["client_id"], "update")
                if "samples" in msg:
                    s = msg["samples"]
                    self.tree.add_samples(name, s["t"], s["position"], s.get("velocity"), s.get("orientation"),
                                          s.get("angular_velocity"))
                    self._publish("updated", name, samples=s, stale=self.tree.frame(name).stale)
                else:
                    motion = motion_from_dict(msg["motion"])
                    self.tree.update_motion(name, motion)
                    self._publish("updated", name, motion=msg["motion"], stale=self.tree.frame(name).stale)
                self._dirty = True
                self.stats.updates_applied += 1
        except errors.FrameError as exc:
            self._refuse("update", exc, msg)
            cid = msg.get("client_id") if msg else None
            if cid and self.session is not None:
                self.session.put(f"{self.prefix}/refused/{cid}", codec.encode(codec.error_to_wire(exc)))
        except Exception as exc:  # noqa: BLE001 -- logged; the subscriber must keep running
            self.stats.error("InternalError")
            log("internal_error", logging.ERROR, request="update", key=key, error=str(exc),
                traceback=traceback.format_exc())

    def _on_frames_query(self, query: zenoh.Query) -> None:
        t0 = time.perf_counter()
        with query:
            ke = query.key_expr
            base = f"{self.prefix}/frames/"
            n = 0
            with self.lock:
                for name in self.tree.frames():
                    k = zenoh.KeyExpr(base + name)
                    if ke.intersects(k):
                        n += 1
                        msg = {"v": 1, "event": "snapshot", "name": name, "seq": self.seq, "server_id": self.server_id,
                               "topology_version": self.tree.topology_version, "frame": self._frame_dict(name),
                               "stale": self.tree.frame(name).stale, "global_frame": self.tree.global_frame}
                        query.reply(k, codec.encode(msg))
            self.stats.served("frames", (time.perf_counter() - t0) * 1e6)
            sel = str(ke)
            if n == 0 and "*" not in sel and "$" not in sel:
                exc = errors.UnknownFrameError(f"unknown frame {sel[len(base):]!r} ({len(self.tree)} frames known)")
                self._refuse("frames", exc, None)
                query.reply_err(codec.encode(codec.error_to_wire(exc)))

    # ---------------------------------------------------------------- running
    def wait(self, stop: threading.Event) -> None:
        while not stop.wait(0.2):
            pass


def setup_logging(level: str = "INFO") -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    root = logging.getLogger("rfm")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False
