"""The RFM daemon: one zenoh session serving one :class:`~rfm_server.frames.tree.FrameTree`.

Key expressions (``P`` is the configurable prefix, default ``rfm``):

==================================  ===========  ===============================================
key                                 kind         message (``schemas/``)
==================================  ===========  ===============================================
``P/transform``                     queryable    transform_request -> transform_reply
``P/path``                          queryable    path_request -> path_reply
``P/list``                          queryable    list_request -> list_reply
``P/status``                        queryable    status_request -> status_reply
``P/kinematics``                    queryable    kinematics_request -> kinematics_reply
``P/access``                        queryable    access_request -> access_reply (roles)
``P/sync``                          queryable    sync_request -> sync_reply (event fingerprints)
``P/frames/**``                     queryable    frame_definition per frame (late joiners); ``?ancestors``:
                                                 a frame and its ancestors (partial mirrors)
``P/define/<client_id>``            queryable    define_request -> define_reply (the client's frames)
``P/intermediate/<client_id>``      queryable    intermediate_request -> intermediate_reply
``P/admin/<client_id>``             queryable    define_request op remove_stale -> define_reply
``P/update/<client_id>/<name>``     subscriber   frame_update (owners' samples and parameters)
``P/updates/<client_id>``           subscriber   frame_update_batch (many frames' updates, one message;
                                                 the same subscriber as P/update, ``P/update$*/**``)
``P/define``, ``P/intermediate``    queryable    refused: AccessDeniedError naming the scoped key
``P/frames/<name>``                 publication  frame_definition (every accepted change, by the server)
``P/refused/<client_id>``           publication  error_reply for a refused update (no reply channel)
``P/ack/<client_id>``               publication  update_ack: how many of a client's updates were handled
``P/alive/<client_id>``             liveliness   clients' tokens (owner gone -> its frames stale)
``P/server/<server_id>``            liveliness   the server's token (a new id = a restarted server)
``P/term/<term>/<server_id>``       liveliness   the primary's term (replication: rfm_server.replica)
``P/replica/**``, ``P/standby/*``   (several)    replication to standbys (rfm_server.replica)
==================================  ===========  ===============================================

Roles. A server starts as primary (the above) unless it is started with ``standby`` or finds a
live primary (a ``P/term/*/*`` token); then it serves nothing clients use and follows the
primary (:class:`rfm_server.replica.Follower`) until it takes over. A primary replicates every
change to its standbys and acknowledges a write once a standby in sync has it
(:class:`rfm_server.replica.Replicator`); replies, events and acknowledgements carry its
``term``. See docs/design.md, "Standby servers".

Writes are owner-scoped: the key names the client, and the server refuses a message whose
``client_id`` is not the key's owner (``AccessDeniedError``); see
:class:`~rfm_server.protocol.handlers.FrameService`, "Who may write". With ``access`` (a policy
file, :class:`rfm_server.access.Policy`) the owner's role must allow the action too.

Errors are ``reply_err`` with an ``error_reply`` payload. Every refusal is logged as a JSON line
on stderr saying what was refused and why.

This module is the zenoh adapter only: every rule (definitions, ownership, who may write, stale
policy, events, what to persist) is :class:`rfm_server.protocol.handlers.FrameService`'s. Each
queryable callback decodes nothing itself: it hands the payload (and for a write the key's owner
chunk) to the service, publishes the events returned (encoded by the service, which records
their fingerprints), and replies with the reply or the error returned. The snapshot file is :class:`rfm_server.store.FileStore`.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import zenoh

from rfm_server.access import Policy
from rfm_server.frames import errors
from rfm_server.frames.tree import FrameTree
from rfm_server.netconfig import DEFAULT_ENDPOINT, make_zenoh_config
from rfm_server.protocol import codec
from rfm_server.protocol.handlers import (
    EVENT_KINDS,
    READ_KINDS,
    SCOPED_KINDS,
    SERVICE_VERSION,
    UNSCOPED_KINDS,
    FrameService,
    Result,
)
from rfm_server.protocol.handlers import tree_from_snapshot
from rfm_server.replica import REPLICA_TIMEOUT_S, Follower, Replicator
from rfm_server.store import FileStore

__all__ = ["ServiceConfig", "RfmService", "load_frames_file", "JsonFormatter", "TextFormatter", "log", "setup_logging",
           "SERVICE_VERSION"]


# --------------------------------------------------------------------------------------------
# logging


# the formatters (JSON lines, or text for a terminal), their setup and ``log`` (a structured event on
# the ``rfm.server`` logger): rfm_server.logs, re-exported here
from rfm_server.logs import JsonFormatter, TextFormatter, log, setup_logging  # noqa: E402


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
    #: remove frames stale for this long (seconds); None: never (operators use op remove_stale)
    stale_expiry_s: float | None = None
    #: most owners' updates waiting to be applied (count and bytes); beyond, refused (code 13)
    update_queue: int = 20_000
    update_queue_bytes: int = 64 << 20
    #: most updates applied per acquisition of the state lock
    update_batch: int = 256
    #: while another session takes owners' updates directly (a direct mirror,
    #: ``listener(direct=True)``), the server takes them from zenoh's channel every this many
    #: seconds (no Python runs at their arrival; the first after a quiet time gathers this long):
    #: the mirror applies an update before the server's work on it competes with it for the CPU,
    #: and the server's events and acknowledgements come up to that much later. Without such a
    #: session each update is taken from the channel as it comes. 0: no channel; each one taken
    #: as it comes, at a quiet moment applied at once on zenoh's thread. The default, 2 ms, is
    #: what the latency benchmark measures (docs/BENCHMARKS.md)
    update_coalesce_s: float = 0.002
    root: str = "ssb"
    length_unit: str = "AU"
    time_unit: str = "s"
    #: access policy file (TOML, :class:`rfm_server.access.Policy`); None: everyone may do everything
    access: str | None = None
    #: start as a standby: follow the primary, serve nothing clients use, take over when it goes
    #: (a server started without it is a standby too when it finds a live primary)
    standby: bool = False
    #: how long a primary waits for a standby's confirmation of a change before it drops the
    #: standby from the wait (and runs unreplicated until it catches up)
    replica_timeout_s: float = REPLICA_TIMEOUT_S


DEFAULT_LISTEN = [DEFAULT_ENDPOINT]
#: an update arriving this long after the last one was handled, with none queued, is applied at
#: once on zenoh's thread (low latency at low rates); otherwise it is queued for the worker.
#: ``RFM_INLINE_IDLE_S`` overrides it (a measurement knob: 1e9 turns the inline path off)
INLINE_IDLE_S = float(os.environ.get("RFM_INLINE_IDLE_S", "0.001"))
#: while a direct mirror follows, the update receiver takes what its channel holds every
#: ``update_coalesce_s`` (a tick) until no update came for this long, then waits on the channel
GATHER_TICKING_S = 0.25
#: updates the subscriber's channel holds while they gather (``update_coalesce_s``); beyond,
#: zenoh holds the next ones back (its congestion control) until the receiver takes them
GATHER_CHANNEL = 65_536


_DEG = math.pi / 180.0


#: values of ``?ancestors`` on a ``P/frames`` query that ask for the ancestors, and that do not
_ANCESTORS_ON = frozenset(("", "1", "true", "yes", "on"))
_ANCESTORS_OFF = frozenset(("0", "false", "no", "off"))


def load_frames_file(path: str | os.PathLike[str]) -> FrameTree:
    """Build a tree from a TOML network description (see ``deploy/frames/solar_system.toml``).

    ``[tree]`` gives ``root``, ``length_unit``, ``time_unit`` (and optionally ``global_frame``);
    each ``[[frames]]`` table gives ``name``, ``parent``, ``motion`` (a motion map, Kepler angles
    in radians or as ``i_deg``, ``raan_deg``, ``argp_deg``, ``mean_anomaly_deg``), and optional
    ``length_unit``, ``time_unit``, ``metadata``. Frames may appear in any order.

    Parameters
    ----------
    path : str or os.PathLike
        The TOML file.

    Returns
    -------
    FrameTree
        The tree it describes (no owners: the server configuration owns these frames).

    Raises
    ------
    OSError
        The file cannot be read.
    InvalidDefinitionError
        A frame table that is not a valid definition (its index and the reason in the message).
    FrameError
        Frames that do not form a tree (unknown parents, cycles).
    """
    doc = _read_network(path)
    head = doc.get("tree", {})
    root = {
        "name": head.get("root", "ssb"),
        "length_unit": head.get("length_unit", "AU"),
        "time_unit": head.get("time_unit", "s"),
        "global_frame": head.get("global_frame"),
    }
    frames = []
    tables = [t for t in doc.get("frames", []) if isinstance(t, dict)]
    for i, d in enumerate(doc.get("frames", [])):
        d = dict(d)
        m = dict(d.get("motion", {"kind": "fixed"}))
        for k in ("i", "raan", "argp", "mean_anomaly"):
            if k + "_deg" in m:
                m[k] = float(m.pop(k + "_deg")) * _DEG
        if m.get("kind") in ("spk", "pck"):  # cut from the kernels now: the tree holds the numbers
            from rfm_server.frames import ephemeris_kernels

            lu, tu = _parent_units(tables, root, d)
            try:
                m = ephemeris_kernels.resolve_file_motion(m, doc.get("ephemeris", {}), lu, tu, f"frames[{i}].motion")
            except errors.FrameError as exc:
                raise type(exc)(f"{path}: frames[{i}] ({d.get('name', '?')}): {exc.message}", exc.field) from None
        if isinstance(m.get("epoch"), str):  # a calendar time: TDB past J2000 in the parent's time unit
            from rfm_server.frames import timescales
            from rfm_server.frames.units import time_unit_s

            try:
                secs = timescales.parse_time(m["epoch"], f"frames[{i}].motion.epoch")
                m["epoch"] = secs / time_unit_s(_parent_units(tables, root, d)[1], f"frames[{i}].time_unit")
            except errors.FrameError as exc:
                raise errors.InvalidDefinitionError(f"{path}: frames[{i}]: {exc.message}", exc.field) from None
        d["motion"] = m
        d.setdefault("owner", None)
        try:
            codec.schemas().check("frame_definition", {"v": 1, "event": "snapshot", "name": d.get("name", "?"),
                                                       "seq": 0, "server_id": "file", "frame": d})
        except errors.InvalidMessageError as exc:
            raise errors.InvalidDefinitionError(f"{path}: frames[{i}]: {exc.message}") from None
        frames.append(d)
    return FrameTree.from_dicts(root, frames)


def _read_network(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The TOML document of a frames file; with a top-level ``base = "OTHER.toml"`` (a file in
    the same folder, itself without a base), OTHER's document with this file's frames replacing
    OTHER's frames of the same name (in place) or added after them, and this file's ``[tree]``
    and ``[ephemeris]`` keys over OTHER's."""
    import tomllib

    with open(path, "rb") as fh:
        doc = tomllib.load(fh)
    base = doc.pop("base", None)
    if base is None:
        return doc
    if not isinstance(base, str) or not base or os.path.basename(base) != base:
        raise errors.InvalidDefinitionError(f"{path}: base must be the name of a frames file in the same folder, "
                                            f"got {base!r}", "base")
    bpath = os.path.join(os.path.dirname(os.fspath(path)), base)
    if os.path.isdir(bpath):
        raise errors.InvalidDefinitionError(f"{path}: base {base!r} is a folder, not a frames file", "base")
    if os.path.exists(bpath) and os.path.samefile(bpath, path):
        raise errors.InvalidDefinitionError(f"{path}: base {base!r} names this file itself; a base is another "
                                            "frames file in the same folder", "base")
    try:
        with open(bpath, "rb") as fh:
            bdoc = tomllib.load(fh)
    except FileNotFoundError:
        raise errors.InvalidDefinitionError(f"{path}: base {base!r}: no such file next to it", "base") from None
    except OSError as exc:
        raise errors.InvalidDefinitionError(f"{path}: base {base!r} cannot be read: {exc.strerror or exc}",
                                            "base") from None
    except tomllib.TOMLDecodeError as exc:
        raise errors.InvalidDefinitionError(f"{path}: base {base!r} is not valid TOML: {exc}", "base") from None
    if "base" in bdoc:
        raise errors.InvalidDefinitionError(f"{path}: base {base!r} has a base itself (one level only)", "base")
    frames = [dict(f) for f in bdoc.get("frames", [])]
    index = {f.get("name"): i for i, f in enumerate(frames)}
    for f in doc.get("frames", []):
        if isinstance(f, dict) and f.get("name") in index:
            frames[index[f["name"]]] = f
        else:
            frames.append(f)
    out = {**bdoc, **{k: v for k, v in doc.items() if k not in ("tree", "ephemeris", "frames")}}
    for k in ("tree", "ephemeris"):
        if k in bdoc or k in doc:
            out[k] = {**bdoc.get(k, {}), **doc.get(k, {})}
    out["frames"] = frames
    return out


def _parent_units(tables: list[dict[str, Any]], root: dict[str, Any], d: dict[str, Any]) -> tuple[str, str]:
    """The length and time units of ``d``'s parent in a frames file (units default to the parent's)."""
    by_name = {t.get("name"): t for t in tables}
    out: dict[str, str] = {}
    name, seen = d.get("parent"), set()
    while name in by_name and name not in seen and len(out) < 2:
        seen.add(name)
        t = by_name[name]
        for k in ("length_unit", "time_unit"):
            if t.get(k) and k not in out:
                out[k] = str(t[k])
        name = t.get("parent")
    return out.get("length_unit", str(root["length_unit"])), out.get("time_unit", str(root["time_unit"]))


# --------------------------------------------------------------------------------------------
# the daemon


class RfmService:
    """The daemon: a :class:`FrameService` served over one zenoh session.

    ``open()`` declares everything; ``close()`` undeclares it, writes a last snapshot if the
    tree changed since the previous one, and closes the session.

    Parameters
    ----------
    cfg : ServiceConfig
        What to serve and where.
    tree : FrameTree, optional
        The tree to serve; by default the snapshot (if ``cfg.snapshot`` exists), else the frames
        file, else an empty tree.

    Startup rule for ``--network`` (the frames file) with ``--snapshot``: an existing snapshot wins (it holds every
    acknowledged change); the frames file is then not applied, and one ``frames_not_applied``
    log line says so and how to apply it (move the snapshot away and restart). Without a
    snapshot file the frames file builds the tree, which is written as the first snapshot.

    Raises
    ------
    OSError
        The snapshot, frames or access policy file cannot be read.
    rfm_server.store.SnapshotError
        The snapshot is damaged or not a snapshot (the message says how to recover).
    FrameError
        Their content is not a valid tree, the policy file is not a valid policy (the message
        names the file), or the configuration is invalid (stale policy).
    """

    def __init__(self, cfg: ServiceConfig, tree: FrameTree | None = None) -> None:
        self.cfg = cfg
        self.prefix = cfg.prefix.rstrip("/")
        self.server_id = cfg.server_id or uuid.uuid4().hex[:12]
        self.store = FileStore(cfg.snapshot) if cfg.snapshot else None
        self.loaded_from = "argument"
        self._stale_since: dict[str, float] = {}
        self._journal_seq = 0
        self._term = 0
        #: the other primaries' live term tokens (server id -> term), shared with every state
        self._live_terms: dict[str, int] = {}
        #: the last snapshot write failed (one ``snapshot_failed`` line per failing spell)
        self._snap_failing = False
        #: why the last snapshot at :meth:`close` could not be written (None: saved or nothing to save)
        self.unsaved: str | None = None
        self.policy = self._load_policy(cfg.access) if cfg.access else None
        if tree is None:
            tree = self._load_tree()
        self.state = self._new_state(tree)
        self.state.journal_seq = self._journal_seq  # new journal records follow the ones loaded
        self.state.term = self._term
        #: "primary" or "standby" once open; None before and after
        self.role: str | None = None
        self._role_lock = threading.RLock()
        self._repl: Replicator | None = None
        self._follower: Follower | None = None
        self._primary_decls: list[Any] = []
        self._term_token: Any = None
        self._token_term: int | None = None
        self.session: zenoh.Session | None = None
        self._stop = threading.Event()
        self._decls: list[Any] = []
        self._event_pubs: dict[str, Any] = {}  # one publisher per frame key, declared on first event
        self._snap_thread: threading.Thread | None = None
        # owners' updates: queued by the subscriber callback (never blocking zenoh's thread),
        # applied in batches by one worker; see docs/design.md, "Updates"
        self._uq: deque[tuple[str, bytes, int]] = deque()  # (key, payload, updates it counts for)
        self._uq_count = 0  # updates queued (a batch counts its entries)
        self._uq_bytes = 0
        self._uq_cond = threading.Condition()
        self._uq_stop = False
        self._busy = False  # an update being applied (by the worker, or inline)
        self._idle_since = 0.0  # when the last one was done (time.monotonic)
        self._overflow: dict[str, int] = {}  # client id -> updates refused for a full queue, not yet told
        self._flow: dict[str, list[int]] = {}  # client id -> [applied, refused, handled since the last ack]
        self._ack_pubs: dict[str, Any] = {}
        self._update_sub: Any = None
        self._update_thread: threading.Thread | None = None
        self._gather_thread: threading.Thread | None = None  # with update_coalesce_s
        self._gather_stop = False
        #: gathering: publishers that never send, whose matching status tells whether another
        #: session takes owners' updates directly: one on an update key of the server's own
        #: (a subscriber of every owner's updates, P/update$*/** or wider), one on P/direct (a
        #: direct mirror's marker: it subscribes owners' updates frame by frame)
        self._direct_probe: Any = None
        self._direct_marker: Any = None

    def _new_state(self, tree: FrameTree) -> FrameService:
        cfg = self.cfg
        state = FrameService(tree, self.server_id, prefix=self.prefix, stale_policy=cfg.stale_policy,
                             limits=cfg.limits, store=self.store, stale_expiry_s=cfg.stale_expiry_s,
                             policy=self.policy)
        state.update_queue = cfg.update_queue
        state.live_terms = self._live_terms
        return state

    @property
    def tree(self) -> FrameTree:
        """The tree served."""
        return self.state.tree

    # ---------------------------------------------------------------- start / stop
    @staticmethod
    def _load_policy(path: str) -> Policy:
        """The access policy of ``path``; a refusal's message names the file."""
        try:
            policy = Policy.load(path)
        except UnicodeDecodeError as exc:
            raise errors.InvalidDefinitionError(f"{path}: not a UTF-8 text file ({exc.reason} at byte {exc.start}); "
                                                "an access policy is TOML", "roles") from None
        except errors.FrameError as exc:
            if path in exc.message:
                raise
            raise type(exc)(f"{path}: {exc.message}", exc.field) from None
        log("access_policy_loaded", path=path, identities=len(policy.roles))
        return policy

    def _load_tree(self) -> FrameTree:
        if self.store is not None:
            gone = self.store.remove_leftovers()
            if gone:
                log("snapshot_leftovers_removed", logging.WARNING, files=gone)
        if self.store is not None and self.store.exists():
            tree, data = self.store.load()
            self.loaded_from = "snapshot"
            self._stale_since = data.get("stale_since") or {}
            self._journal_seq = int(data.get("journal_seq", 0))
            self._term = int(data.get("term") or 0)
            log("snapshot_loaded", path=self.store.path, frames=len(tree), saved_by=data.get("server_id"),
                format_version=self.store.loaded_version, journal_records_replayed=self.store.replayed,
                journal_seq=self._journal_seq)
            if self.store.torn_record_dropped:
                log("journal_torn_record_dropped", logging.WARNING, path=self.store.journal,
                    message="the last journal record was cut short (a crash while it was written, never "
                            "acknowledged); it was dropped")
            if self.store.loaded_version == 1:
                log("snapshot_without_checksum", logging.WARNING, path=self.store.path,
                    message="a format-1 snapshot (no checksum) was loaded; the next save writes format 2")
            if self.cfg.frames:
                log("frames_not_applied", logging.WARNING, frames=self.cfg.frames, snapshot=self.store.path,
                    message=f"the snapshot {self.store.path} holds the tree ({len(tree)} frames); the frames file "
                            f"{self.cfg.frames} was not applied. To start from the frames file, move the snapshot "
                            f"away (mv {self.store.path} {self.store.path}.old) and restart")
            return tree
        if self.cfg.frames:
            tree = load_frames_file(self.cfg.frames)
            self.loaded_from = "frames"
            log("frames_loaded", path=self.cfg.frames, frames=len(tree))
            return tree
        self.loaded_from = "empty"
        return FrameTree(self.cfg.root, self.cfg.length_unit, self.cfg.time_unit)

    def open(self) -> "RfmService":
        """Open the session and declare the queryables, subscribers and tokens.

        Returns
        -------
        RfmService
            ``self``, serving.

        Raises
        ------
        zenoh.ZError
            The session could not be opened (e.g. the endpoint is taken); nothing stays declared.
        OSError
            The first snapshot could not be written.
        """
        conf = make_zenoh_config(self.cfg.mode, self.cfg.listen, self.cfg.connect, self.cfg.zenoh_config,
                                 default_listen=DEFAULT_LISTEN)
        self.session = zenoh.open(conf)
        p = self.prefix
        try:
            self._update_thread = threading.Thread(target=self._update_loop, name="rfm-updates", daemon=True)
            self._update_thread.start()
            primaries = [str(r.ok.key_expr) for r in self.session.liveliness().get(f"{p}/term/*/*", timeout=0.5)
                         if r.ok is not None]
            with self._role_lock:
                if self.cfg.standby or primaries:
                    self._start_standby(primaries)
                else:
                    self._start_primary(self._term + 1)
        except BaseException:
            self.close()
            raise
        if self.store is not None or self.cfg.stale_expiry_s is not None:
            self._snap_thread = threading.Thread(target=self._snapshot_loop, name="rfm-housekeeping", daemon=True)
            self._snap_thread.start()
        return self

    def _start_primary(self, term: int, took_over: dict[str, Any] | None = None) -> None:
        """Declare everything a primary serves, its term token and its server token (caller
        holds the role lock). ``took_over``: the fields of the ``took_over`` line."""
        s = self.session
        assert s is not None
        p = self.prefix
        decls = self._primary_decls
        self.state.term = term
        live = s.liveliness()
        decls.append(live.declare_subscriber(f"{p}/alive/*", self._on_liveliness, history=True))
        # the set of live clients before deciding which restored frames are stale
        seen = [self._client_of(str(r.ok.key_expr)) for r in live.get(f"{p}/alive/*", timeout=0.3)
                if r.ok is not None]
        self.state.start(seen, self._stale_since)
        for kind in READ_KINDS:
            decls.append(s.declare_queryable(f"{p}/{kind}", self._server_of(kind, False)))
        for kind in SCOPED_KINDS:  # the owner is the key's last chunk
            decls.append(s.declare_queryable(f"{p}/{kind}/*", self._server_of(kind, True)))
        for kind in UNSCOPED_KINDS:  # answered with a refusal naming the scoped key
            decls.append(s.declare_queryable(f"{p}/{kind}", self._server_of(kind, False)))
        decls.append(s.declare_queryable(f"{p}/frames/**", self._on_frames_query))
        self._repl = Replicator(self, self.cfg.replica_timeout_s)
        self._repl.open()  # changes are recorded once a standby asks for the state
        # one subscriber for P/update/** and P/updates/** (and, refused, any other P/update*
        # key): zenoh runs each subscriber's callbacks on its own thread, so two subscribers
        # would not keep the order of one owner's updates across the two keys
        if self.cfg.update_coalesce_s > 0:
            # gathered on zenoh's side (a channel: no Python runs when an update arrives), then
            # taken together after the coalescing time while another session takes owners'
            # updates directly (a direct mirror): zenoh's matching status of two publishers that
            # never send tells (see _direct_followers)
            self._update_sub = s.declare_subscriber(f"{p}/update$*/**", zenoh.handlers.FifoChannel(GATHER_CHANNEL))
            self._direct_probe = s.declare_publisher(f"{p}/update/{self.server_id}/probe",
                                                     allowed_destination=zenoh.Locality.REMOTE)
            self._direct_marker = s.declare_publisher(f"{p}/direct", allowed_destination=zenoh.Locality.REMOTE)
            self._gather_stop = False
            self._gather_thread = threading.Thread(target=self._gather_updates, args=(self._update_sub,),
                                                   name="rfm-updates-in", daemon=True)
            self._gather_thread.start()
        else:
            self._update_sub = s.declare_subscriber(f"{p}/update$*/**", self._on_update)
        if self.store is not None:  # the first snapshot, or the new term's (a restart, a takeover)
            try:
                self.state.persist()
            except OSError as exc:
                if took_over is None and self.loaded_from != "snapshot":
                    raise  # a first start that cannot write its snapshot: the operator's one line, exit
                # a restart or a takeover serves all the same, as at a failing periodic save: the
                # housekeeping thread tries again (and says when it succeeds)
                self._snap_failing = True  # (before dirty: the housekeeping thread logs no second line)
                self.state.dirty = True
                log("snapshot_failed", logging.ERROR, path=self.cfg.snapshot, error=str(exc), term=term,
                    message=f"the snapshot of term {term} could not be written; serving all the same, the "
                            "snapshot is tried again every interval")
        self._live_terms.clear()
        decls.append(live.declare_subscriber(f"{p}/term/*/*", self._on_term_token, history=True))
        self._declare_term_token()
        decls.append(live.declare_token(f"{p}/server/{self.server_id}"))
        self.role = "primary"
        if took_over is not None:  # after_ms: from the old primary's token going to this one serving
            lost_at = took_over.pop("lost_at")
            log("took_over", logging.WARNING, server_id=self.server_id, term=term, frames=len(self.tree),
                after_ms=round((time.monotonic() - lost_at) * 1e3, 1), **took_over)
        log("ready", prefix=p, server_id=self.server_id, frames=len(self.tree), loaded_from=self.loaded_from,
            stale_policy=self.cfg.stale_policy, snapshot=self.cfg.snapshot, stale_expiry_s=self.cfg.stale_expiry_s,
            access=self.cfg.access, term=term,
            listen=self.cfg.listen or (None if self.cfg.zenoh_config else DEFAULT_LISTEN))

    def _declare_term_token(self) -> None:
        """(Re)declare the token ``P/term/<term>/<server_id>`` for the state's term."""
        with self._role_lock:
            term = self.state.term
            if self.session is None or term == self._token_term:
                return
            old = self._term_token
            self._term_token = self.session.liveliness().declare_token(f"{self.prefix}/term/{term}/{self.server_id}")
            self._token_term = term
            if old is not None:
                try:
                    old.undeclare()
                except zenoh.ZError:
                    pass

    def _undeclare_update_sub(self) -> None:
        """Stop taking updates: undeclare the update subscriber, if any. Gathering, the receiver
        is woken first (it queues what the channel holds and ends), then the subscriber goes
        (zenoh refuses to undeclare a channel a thread is waiting on)."""
        thread = self._gather_thread
        if thread is not None and self.session is not None:
            self._gather_stop = True
            try:
                self.session.put(f"{self.prefix}/update", b"", allowed_destination=zenoh.Locality.SESSION_LOCAL)
            except zenoh.ZError as exc:
                log("undeclare_failed", logging.WARNING, error=f"waking the update receiver: {exc}")
            thread.join(timeout=5 + self.cfg.update_coalesce_s)
            if thread.is_alive():
                log("update_receiver_stuck", logging.ERROR,
                    message="the update receiver did not end within 5 s; updates it holds are not applied")
            self._gather_thread = None
        for attr in ("_direct_marker", "_direct_probe", "_update_sub"):
            decl = getattr(self, attr)
            if decl is not None:
                try:
                    decl.undeclare()
                except (zenoh.ZError, RuntimeError) as exc:
                    log("undeclare_failed", logging.WARNING, error=str(exc))
                setattr(self, attr, None)

    def _end_update_thread(self) -> None:
        """Let the update thread apply (and acknowledge) what is queued, then end it."""
        with self._uq_cond:
            self._uq_stop = True
            self._uq_cond.notify_all()
        if self._update_thread is not None:
            self._update_thread.join(timeout=30)
            self._update_thread = None

    def _stop_primary(self, run_pending: bool) -> None:
        """Undeclare what a primary serves (caller holds the role lock). ``run_pending``: send
        the replies and acknowledgements still waiting for a standby (a stop), else drop them
        (a step-down: those writes go again to the new primary)."""
        self._undeclare_update_sub()
        if run_pending:  # the updates queued are applied (and acknowledged) before the last snapshot
            self._end_update_thread()
        self.role = "stopping"
        if self._repl is not None:
            self._repl.close(run_pending)
            self.state.replica = None
            self._repl = None
        with self.state.lock:
            pubs, self._event_pubs = list(self._event_pubs.values()), {}
            pubs += list(self._ack_pubs.values())
            self._ack_pubs = {}
            self._flow.clear()
        # in the order declared, the tokens last: a client that sees the server token go finds
        # nothing of this server served any more (its next request goes to the successor)
        decls = list(self._primary_decls)
        server_token = decls.pop() if decls else None  # declared last
        tokens = [t for t in (self._term_token, server_token) if t is not None]
        self._term_token, self._token_term = None, None
        for d in pubs + decls + tokens:
            try:
                d.undeclare()
            except zenoh.ZError as exc:  # already gone with a closing session
                log("undeclare_failed", logging.DEBUG, error=str(exc))
        self._primary_decls.clear()

    def _start_standby(self, primaries: list[str] | None = None) -> None:
        """Follow the primary (caller holds the role lock)."""
        self.role = "standby"
        self._follower = Follower(self)
        self._follower.open()
        log("standby", prefix=self.prefix, server_id=self.server_id, snapshot=self.cfg.snapshot,
            primaries=primaries or [], standby_option=self.cfg.standby,
            message="serving nothing clients use: following the primary, taking over when it goes")

    def _on_term_token(self, sample: zenoh.Sample) -> None:
        """A primary's term token: kept in :attr:`_live_terms`; one of a higher (term, id) than
        this primary's makes it step down (the only thing that does)."""
        try:
            term, sid = str(sample.key_expr).rsplit("/", 2)[-2:]
            other = (int(term), sid)
        except ValueError:
            return
        if sid == self.server_id:
            return
        if sample.kind != zenoh.SampleKind.PUT:
            if self._live_terms.get(sid) == other[0]:
                del self._live_terms[sid]
            return
        self._live_terms[sid] = other[0]
        if other > (self.state.term, self.server_id):
            self.step_down(f"primary {sid} of term {other[0]} is live (this one: term {self.state.term})")

    def step_down(self, reason: str) -> None:
        """Stop acting as primary and follow the other one (in a thread of its own: never
        on zenoh's)."""
        def run() -> None:
            with self._role_lock:
                if self.role != "primary" or self._stop.is_set():
                    return
                log("stepped_down", logging.WARNING, server_id=self.server_id, term=self.state.term, reason=reason)
                self._stop_primary(run_pending=False)
                self._start_standby()

        threading.Thread(target=run, name="rfm-step-down", daemon=True).start()

    def install_state(self, snapshot: dict[str, Any], term: int, seq: int) -> None:
        """A standby's state transfer: the primary's snapshot becomes this server's state (and
        its snapshot file). Raises FrameError for a snapshot that does not rebuild a tree."""
        new = self._new_state(tree_from_snapshot(snapshot))
        new.stale_since = {n: float(t) for n, t in (snapshot.get("stale_since") or {}).items() if n in new.tree}
        new.term, new.seq, new.journal_seq = term, seq, self.state.journal_seq
        with self._role_lock:
            self.state = new
        if self.store is not None:
            try:
                new.persist()
            except OSError as exc:
                log("snapshot_failed", logging.ERROR, path=self.cfg.snapshot, error=str(exc))

    def take_over(self, term: int, primary: str, lost_at: float, in_sync: bool) -> None:
        """The standby becomes the primary of ``term`` (from its follower's thread): its state
        rebuilt from what it replicated, written as the snapshot, then served."""
        with self._role_lock:
            if self._stop.is_set() or self.role != "standby":
                return
            if self._follower is not None:
                self._follower.close()
                self._follower = None
            data = self.state.snapshot_data()
            new = self._new_state(tree_from_snapshot(data))
            new.stale_since, new.seq, new.journal_seq = dict(data["stale_since"]), self.state.seq, self.state.journal_seq
            self._stale_since = dict(data["stale_since"])
            new.deposable = True  # its predecessor, or a standby of its own, may come back with a higher term
            self.state = new
            self.loaded_from = "standby"
            if not in_sync:
                log("took_over_unsynced", logging.WARNING, primary=primary,
                    message=f"primary {primary} went while it counted this standby out of sync: changes it "
                            "acknowledged after dropping this standby may be missing")
            self._start_primary(term, {"from_primary": primary, "lost_at": lost_at, "in_sync": in_sync})

    def replication_status(self) -> dict[str, Any]:
        """The status reply's ``replication`` map."""
        repl = self._repl
        if repl is not None:
            return repl.status()
        return {"role": "primary", "term": self.state.term, "replicated": False}

    def _ack_gate(self, pub: Any, msg: dict[str, Any]) -> None:
        """Send the update acknowledgement ``msg`` on ``pub`` once the standbys in sync hold
        every change it counts (at once without one); never from a server that is not primary."""
        if self.role != "primary":
            return
        if self.state.term:
            msg["term"] = self.state.term
        raw = codec.encode(msg)

        def send() -> None:
            try:
                pub.put(raw)
            except zenoh.ZError as exc:
                log("ack_not_sent", logging.ERROR, client_id=msg.get("client_id"), error=str(exc))

        repl = self._repl
        if repl is None:
            send()
        else:
            repl.after(send)

    def close(self) -> None:
        """Undeclare every zenoh object, write a last snapshot, close the session (idempotent).

        A last snapshot that cannot be written is logged (``snapshot_failed``) and described in
        :attr:`unsaved` (what was not saved, where, and why) for the caller's exit message.
        """
        self._stop.set()
        with self._role_lock:
            if self._follower is not None:
                self._follower.close()
                self._follower = None
            if self.role == "primary":
                self._stop_primary(run_pending=True)
            self.role = None
        # no more updates; those queued are applied (and acknowledged) before the last snapshot
        self._undeclare_update_sub()
        self._end_update_thread()
        if self._snap_thread is not None:
            self._snap_thread.join(timeout=5)
            self._snap_thread = None
        with self.state.lock:
            pubs, self._event_pubs = list(self._event_pubs.values()), {}
            pubs += list(self._ack_pubs.values())
            self._ack_pubs = {}
        for d in pubs + list(reversed(self._decls)):
            try:
                d.undeclare()
            except zenoh.ZError as exc:  # already gone with a closing session
                log("undeclare_failed", logging.DEBUG, error=str(exc))
        self._decls.clear()
        try:
            self.state.persist_if_dirty()
        except OSError as exc:
            self.unsaved = self.state.unsaved_summary(exc)
            log("snapshot_failed", logging.ERROR, path=self.cfg.snapshot, error=str(exc), message=self.unsaved)
        if self.session is not None:
            self.session.close()
            self.session = None
            log("closed", server_id=self.server_id)

    def __enter__(self) -> "RfmService":
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def wait(self, stop: threading.Event) -> None:
        """Serve until ``stop`` is set (checked every 0.2 s, so signal handlers run)."""
        while not stop.wait(0.2):
            pass

    def _snapshot_loop(self) -> None:
        """Every ``snapshot_interval_s``: expire stale frames (events published) and write the
        snapshot if the tree changed."""
        while not self._stop.wait(self.cfg.snapshot_interval_s):
            if self.cfg.stale_expiry_s is not None and self.role == "primary":
                with self.state.lock:
                    result = self.state.expire_stale()
                    self._publish_all(result.events)
                for level, event, fields in result.log:
                    log(event, level, **fields)
            if self.store is None:
                continue
            try:
                self.state.persist_if_dirty()
            except OSError as exc:
                if not self._snap_failing:  # once per failing spell, not twice a second
                    log("snapshot_failed", logging.ERROR, path=self.cfg.snapshot, error=str(exc))
                self._snap_failing = True
            else:
                if self._snap_failing:
                    log("snapshot_saved_again", logging.WARNING, path=self.cfg.snapshot)
                self._snap_failing = False

    # ---------------------------------------------------------------- output
    def _publisher(self, cache: dict[str, Any], name: str, key: str) -> Any:
        """The reliable, blocking publisher of ``key`` from ``cache`` (declared on first use; the
        cache is bounded: frames and clients come and go, 10,000 publishers at most)."""
        pub = cache.get(name)
        if pub is None:
            if len(cache) >= 10_000:
                for old in cache.values():
                    old.undeclare()
                cache.clear()
            pub = cache[name] = self.session.declare_publisher(  # type: ignore[union-attr]
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        return pub

    def _publish_all(self, events: list[dict[str, Any]]) -> None:
        """Publish frame events in order (caller holds the state lock: seq order)."""
        for ev in events:
            self._publish(ev)

    def _publish(self, ev: dict[str, Any]) -> None:
        if self.session is None:
            return
        name = ev["name"]
        try:
            pub = self._publisher(self._event_pubs, name, f"{self.prefix}/frames/{name}")
            pub.put(self.state.encode_event(ev))
            if ev["event"] == "removed":
                self._event_pubs.pop(name).undeclare()
        except zenoh.ZError as exc:  # a closing session: the event is lost with the server
            log("publish_failed", logging.ERROR, name=name, event_kind=ev["event"], seq=ev["seq"], error=str(exc))

    def _log(self, result: Result, kind: str, key: str | None = None) -> None:
        """Log the result's records and, if it is a refusal of a ``kind`` request (on ``key``), why."""
        for level, event, fields in result.log:
            log(event, level, **fields)
        exc = result.error
        if exc is None:
            return
        fields: dict[str, Any] = {"request": kind, "code": exc.code, "error": exc.name, "message": exc.message}
        if exc.field is not None:
            fields["field"] = exc.field
        if key is not None:
            fields["key"] = key
        msg = result.request
        if msg:
            for k in ("client_id", "op", "target", "source"):
                if k in msg:
                    fields[k] = msg[k]
            if "name" in msg:
                fields["frame_name"] = msg["name"]
            if isinstance(msg.get("frame"), dict):
                fields["frame_name"] = msg["frame"].get("name")
        log("refused", logging.WARNING, **fields)

    # ---------------------------------------------------------------- queryables
    def _server_of(self, kind: str, scoped: bool) -> Any:
        base = f"{self.prefix}/{kind}/"
        if scoped:
            return lambda query: self._serve(query, kind, str(query.key_expr)[len(base):])
        return lambda query: self._serve(query, kind, None)

    def _serve(self, query: zenoh.Query, kind: str, owner: str | None) -> None:
        """Hand the payload (and the key's owner chunk, for a write) to the service, publish its
        events, reply. Counters and latency are recorded before the reply leaves, so a status
        query sent after a reply counts it."""
        t0 = time.perf_counter()
        held = False
        try:
            payload = query.payload
            raw = payload.to_bytes() if payload is not None else b""
            state = self.state
            if kind in EVENT_KINDS:
                with state.lock:
                    result = state.request(kind, raw, owner)
                    self._publish_all(result.events)
            else:
                result = state.request(kind, raw, owner)
            self._log(result, kind, None if result.ok else str(query.key_expr))
            if state.term != self._token_term and kind in SCOPED_KINDS and self.role == "primary":
                self._adopt_term()  # the client's higher term, taken (term_adopted)
            if result.ok and isinstance(result.reply, dict):
                if state.term and (kind in EVENT_KINDS or kind == "status"):  # reads go without it
                    result.reply["term"] = state.term
                if kind == "status":
                    result.reply["replication"] = self.replication_status()
            try:
                out = codec.encode(result.reply)
            except Exception as exc:  # noqa: BLE001 -- an unencodable reply is an internal failure
                err = errors.as_frame_error(exc, f"{kind} reply")
                state.stats.error(err.name)
                log("internal_error", logging.ERROR, request=kind, error=err.message)
                result, out = Result(error=err), codec.encode(codec.error_to_wire(err))
            state.stats.served(kind, (time.perf_counter() - t0) * 1e6)
            ok = result.ok

            def send() -> None:
                try:
                    if ok:
                        query.reply(query.key_expr, out)
                    else:
                        query.reply_err(out)
                except zenoh.ZError as exc:  # the querier or the session is gone
                    log("reply_failed", logging.WARNING, request=kind, error=str(exc))
                finally:
                    query.drop()

            repl = self._repl
            if kind in EVENT_KINDS and ok and repl is not None:
                held = True  # acknowledged once a standby in sync holds the change
                repl.after(send)
            else:
                held = True
                send()
        finally:
            if not held:
                query.drop()

    def _adopt_term(self) -> None:
        """A term taken from a client (``term_adopted``): its token declared and the term
        written (a full snapshot) before the reply, so a restart starts above it."""
        self._declare_term_token()
        if self.store is None:
            return
        try:
            self.state.persist()
        except OSError as exc:
            self._snap_failing = True
            self.state.dirty = True
            log("snapshot_failed", logging.ERROR, path=self.cfg.snapshot, error=str(exc), term=self.state.term)

    def _on_frames_query(self, query: zenoh.Query) -> None:
        """``P/frames/<selector>``: a snapshot of each matching frame, on the frame's own key.

        ``?ancestors`` (no value, or ``1``/``true``/``yes``/``on``): with a plain frame name,
        the frame's ancestors up to the root too, replied on their own keys, so only to a
        querier that accepts replies on any key (zenoh's ``_anyke`` parameter).
        ``?ancestors=0`` (or ``false``/``no``/``off``, any case) is the frame alone, as without
        the parameter. Any other value is refused with one error reply (InvalidMessageError,
        field ``ancestors``) and no snapshot.
        """
        t0 = time.perf_counter()
        with query:
            ke = query.key_expr
            base = f"{self.prefix}/frames/"
            sel = str(ke)
            want = query.parameters.get("ancestors")
            if want is not None:
                flag = want.strip().lower()
                if flag not in _ANCESTORS_ON and flag not in _ANCESTORS_OFF:
                    exc = errors.InvalidMessageError(
                        f"?ancestors={want!r:.80}: give ?ancestors alone (or =1, true, yes, on) for the frame's "
                        "ancestors too, or =0 (false, no, off) for the frame alone", "ancestors")
                    log("refused", logging.WARNING, request="frames", code=exc.code, error=exc.name,
                        message=exc.message, field=exc.field, key=sel)
                    query.reply_err(codec.encode(codec.error_to_wire(exc)))
                    return
                want = flag if flag in _ANCESTORS_ON else None
            ancestors = want is not None and query.accepts_replies() == zenoh.ReplyKeyExpr.ANY
            result = self.state.frames_query(sel[len(base):] if sel.startswith(base) else sel,
                                             lambda name: ke.intersects(zenoh.KeyExpr(base + name)), ancestors)
            self._log(result, "frames")
            term = self.state.term
            for name, msg in result.replies:
                if term:
                    msg["term"] = term
                query.reply(zenoh.KeyExpr(base + name), codec.encode(msg))
            self.state.stats.served("frames", (time.perf_counter() - t0) * 1e6)
            if not result.ok:
                query.reply_err(codec.encode(result.reply))

    # ---------------------------------------------------------------- subscribers
    def _on_update(self, sample: zenoh.Sample) -> None:
        """Queue an owner's update or batch of updates (zenoh's thread is never held by the tree).
        A full queue refuses it: the worker tells its client (one ``LimitExceededError`` per batch
        on ``P/refused/<client_id>``, and in the ``refused`` count of ``P/ack/<client_id>``: a
        batch counts its entries)."""
        raw = sample.payload.to_bytes()
        key = str(sample.key_expr)
        with self._uq_cond:
            # a quiet moment (nothing queued or being applied, the tree free): applied at once,
            # without the worker's wake-up; zenoh's thread never waits for the state lock
            inline = (not self._uq and not self._busy and not self._overflow and not self._uq_stop
                      and self.cfg.update_coalesce_s <= 0
                      and time.monotonic() - self._idle_since >= INLINE_IDLE_S
                      and self.state.lock.acquire(blocking=False))
            if inline:
                self._busy = True
        if inline:
            try:
                self._apply_batch([(key, raw, 1)], {})
            except Exception as exc:  # noqa: BLE001 -- zenoh's thread must survive anything
                log("internal_error", logging.ERROR, request="update", error=repr(exc))
            finally:
                self.state.lock.release()
                with self._uq_cond:
                    self._busy = False
                    self._idle_since = time.monotonic()
                    if self._uq or self._overflow or self._uq_stop:  # the worker waits while busy
                        self._uq_cond.notify()
            return
        n = codec.peek_entry_count(raw, self.state.limits) if self.state.is_batch_key(key) else 1
        with self._uq_cond:
            if self._uq_count + n <= max(self.cfg.update_queue, n if not self._uq else 0) \
                    and self._uq_bytes + len(raw) <= self.cfg.update_queue_bytes:
                self._uq.append((key, raw, n))
                self._uq_count += n
                self._uq_bytes += len(raw)
                if len(self._uq) == 1:
                    self._uq_cond.notify()
                return
        cid = self.state.key_owner(key)  # the key's owner only: never a client id the payload names
        self.state.stats.error("LimitExceededError")
        with self._uq_cond:
            if cid is not None:
                self._overflow[cid] = self._overflow.get(cid, 0) + n
                self._uq_cond.notify()
            else:
                self._overflow[""] = self._overflow.get("", 0) + n

    def _direct_followers(self) -> bool:
        """Whether another session takes owners' updates directly (a direct mirror's marker
        ``P/direct``, or a subscriber of every owner's updates), as zenoh's routing knows it now
        (the probes' matching status; False once they are undeclared)."""
        try:
            return any(probe is not None and probe.matching_status.matching
                       for probe in (self._direct_marker, self._direct_probe))
        except zenoh.ZError:  # undeclared under the receiver at a stop
            return False

    def _gather_updates(self, sub: Any) -> None:
        """With ``update_coalesce_s``: take owners' updates from the subscriber's channel and
        queue them (as :meth:`_on_update` does, its limits and refusals included).

        While a direct mirror follows (:meth:`_direct_followers`) the receiver ticks: every
        coalescing time it takes what the channel holds, without waiting on the channel, so an
        update's arrival wakes no thread of the server (each update is taken at the first tick
        after it came); the first update after a quiet time wakes it, and gathers the
        coalescing time before it is taken. Ticks go on while updates come, and stop once none
        came for :data:`GATHER_TICKING_S`. With no direct mirror, each update is taken as it
        comes. Ends when :meth:`_undeclare_update_sub` wakes it (a sample on the server's own
        ``P/update`` key, local to its session): it takes from the channel until that sample
        itself, queuing every update that came before it, so nothing received is dropped."""
        pause = self.cfg.update_coalesce_s
        wake = f"{self.prefix}/update"
        quiet_ticks = max(1, math.ceil(GATHER_TICKING_S / pause))
        quiet = quiet_ticks  # ticks in a row that found nothing; from quiet_ticks on, wait on the channel
        gathering = False  # as last logged
        while True:
            following = not self._gather_stop and self._direct_followers()
            if following and quiet < quiet_ticks:
                time.sleep(pause)  # a tick: the coalescing time, not a wait for the network
                got = []
            else:
                got = [sub.recv()]  # woken by an update's arrival
                following = not self._gather_stop and self._direct_followers()
                if following:
                    time.sleep(pause)  # the coalescing time itself, not a wait for the network
            if following != gathering and not self._gather_stop:
                gathering = following
                log("update_gathering", gathering=gathering, every_ms=pause * 1e3,
                    message="a session takes owners' updates directly (a direct mirror): they are taken every "
                            f"{pause * 1e3:g} ms, events and acknowledgements come up to that much later"
                    if gathering else "no session takes owners' updates directly: each is taken as it comes")
            while (more := sub.try_recv()) is not None:
                got.append(more)
            quiet = 0 if got else quiet + 1
            woken = False
            for sample in got:
                if str(sample.key_expr) == wake and self._gather_stop:
                    woken = True  # the wake-up of the shutdown, not an update: what came before it is taken
                    continue
                try:
                    self._on_update(sample)
                except Exception as exc:  # noqa: BLE001 -- the receiver must survive anything
                    log("internal_error", logging.ERROR, request="update", error=repr(exc))
            if woken:
                return

    def _update_loop(self) -> None:
        """Apply queued updates in batches of about ``update_batch`` updates (a message's entries
        counted; one state-lock acquisition each), publish their events, send refusals and
        acknowledgements. At close, the queue is drained first."""
        batch_max = max(1, self.cfg.update_batch)
        while True:
            with self._uq_cond:
                while self._busy or (not self._uq and not self._overflow and not self._uq_stop):
                    self._uq_cond.wait()
                if not self._uq and not self._overflow and self._uq_stop:
                    return
                self._busy = True
                batch: list[tuple[str, bytes, int]] = []
                count = 0
                while self._uq and (not batch or count + self._uq[0][2] <= batch_max):
                    item = self._uq.popleft()
                    batch.append(item)
                    count += item[2]
                self._uq_count -= count
                self._uq_bytes -= sum(len(raw) for _, raw, _ in batch)
                overflow, self._overflow = self._overflow, {}
            try:
                self._apply_batch(batch, overflow)
            except Exception as exc:  # noqa: BLE001 -- the worker must survive anything
                log("internal_error", logging.ERROR, request="update", error=repr(exc))
            finally:
                with self._uq_cond:
                    self._busy = False
                    self._idle_since = time.monotonic()

    def _apply_batch(self, batch: list[tuple[str, bytes, int]], overflow: dict[str, int]) -> None:
        results: list[tuple[str, Result]] = []
        touched: set[str] = set()
        state = self.state
        with state.lock:
            for key, raw, _ in batch:
                for result in (state.update_batch(key, raw) if state.is_batch_key(key) else (state.update(key, raw),)):
                    if result.events:
                        self._publish_all(result.events)
                    results.append((key, result))
                    cid = result.refused_to if result.error is not None else (result.request or {}).get("client_id")
                    if cid is not None and result.counted:  # a key naming no client counts for nobody
                        f = self._flow.get(cid)
                        if f is None:
                            if len(self._flow) >= 10_000:  # bounded: forget the counts of clients not alive
                                for gone in [c for c in self._flow if c not in state.alive]:
                                    del self._flow[gone]
                            f = self._flow[cid] = [0, 0, 0]
                        f[0 if result.error is None else 1] += result.count
                        f[2] += result.count
                        touched.add(cid)
            for cid, count in overflow.items():
                if cid:
                    f = self._flow.setdefault(cid, [0, 0, 0])
                    f[1] += count
                    f[2] += count
                    touched.add(cid)
        for key, result in results:
            if result.log or result.error is not None:
                self._log(result, "update", None if result.error is None else key)
            if result.error is not None and result.refused_to:
                self._send_refusal(result.refused_to, result.reply)
        for cid, count in overflow.items():
            lim = self.cfg.update_queue
            msg = (f"{count} update(s) refused: the server's update queue is full ({lim} updates or "
                   f"{self.cfg.update_queue_bytes} bytes waiting); slow down, or publish with the client library, "
                   f"whose acknowledged window never overflows it")
            log("refused", logging.WARNING, request="update", code=13, error="LimitExceededError", message=msg,
                client_id=cid or None, count=count)
            if cid:
                self._send_refusal(cid, codec.error_to_wire(errors.LimitExceededError(msg, "update_queue")))
        for cid in touched:
            self._send_ack(cid)

    def _send_refusal(self, cid: str, reply: dict[str, Any] | None) -> None:
        if self.session is None:
            return
        try:
            # BLOCK, as for frame events: a refusal is never dropped by congestion control
            self.session.put(f"{self.prefix}/refused/{cid}", codec.encode(reply),
                             congestion_control=zenoh.CongestionControl.BLOCK)
        except zenoh.ZError as exc:
            log("refusal_not_sent", logging.ERROR, client_id=cid, error=str(exc))

    def _send_ack(self, cid: str) -> None:
        """``update_ack`` on ``P/ack/<cid>``: the client's updates applied and refused so far."""
        f = self._flow.get(cid)
        if f is None or self.session is None:
            return
        f[2] = 0
        msg = {"v": 1, "client_id": cid, "server_id": self.server_id, "applied": f[0], "refused": f[1]}
        try:
            pub = self._publisher(self._ack_pubs, cid, f"{self.prefix}/ack/{cid}")
            self._ack_gate(pub, msg)  # sent once the standbys in sync hold what it counts
        except zenoh.ZError as exc:
            log("ack_not_sent", logging.ERROR, client_id=cid, error=str(exc))

    def _client_of(self, key: str) -> str:
        return key[len(self.prefix) + len("/alive/"):]

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        cid = self._client_of(str(sample.key_expr))
        with self.state.lock:
            # a new session (or a reconnected one) counts its updates from 0
            self._flow.pop(cid, None)
            if sample.kind == zenoh.SampleKind.PUT:
                result = self.state.client_up(cid, announce=True)
            else:
                result = self.state.client_down(cid)
                pub = self._ack_pubs.pop(cid, None)
                if pub is not None:
                    try:
                        pub.undeclare()
                    except zenoh.ZError:
                        pass
            self._publish_all(result.events)
        self._log(result, "liveliness")
