"""The RFM client library: talk to the RFM server over zenoh.

>>> with connect("tcp/127.0.0.1:7447") as rfm:                      # doctest: +SKIP
...     rfm.define("probe", "earth", FixedMotion([7000.0, 0.0, 0.0]))
...     rfm.transform("sun", "probe", 0.0, [[0.0, 0.0, 0.0]])
...     with rfm.listener() as tf:                                   # local mirror, in-process lookups
...         tf.transform("sun", "probe", 0.0, [[0.0, 0.0, 0.0]])

:class:`RfmClient` and its local mirror (:class:`~clients.mirror.TreeListener`) both implement
:class:`~clients.lookup.FrameLookup`: ``lookup(target, source, t, order)`` and
``transform(target, source, t, states)``. Argument order is always ``(target, source)``: states
given in ``source`` come back in ``target``. Errors are the core's exception types
(:mod:`rfm_server.frames.errors`), rebuilt from the wire code; no server answering is
:class:`~rfm_server.frames.errors.ServerUnavailableError`, a server that does not answer in time
:class:`~rfm_server.frames.errors.RequestTimeoutError`, a write the deployment does not allow
:class:`~rfm_server.frames.errors.AccessDeniedError`.

Keys (``P`` is the prefix, default ``rfm``; ``<id>`` is :attr:`RfmClient.client_id`):

==================================  ======================================================
``P/define/<id>``                   query: define, upsert, redefine, remove own frames
``P/intermediate/<id>``             query: intermediate-frame requests
``P/admin/<id>``                    query: operators' requests (:meth:`RfmClient.remove_stale`,
                                    :meth:`RfmClient.define_static`, :meth:`RfmClient.remove_static`)
``P/update/<id>/<frame>``           put: samples and motion parameters of an own frame
``P/alive/<id>``                    liveliness token of the client
``P/ack/<id>``, ``P/refused/<id>``  subscriptions: the server's acknowledgements and refusals
``P/<kind>``                        read queries: transform, path, list, status, kinematics,
                                    access (the identity's role), sync (mirror checks)
``P/frames/**``                     frame definitions (query) and events (subscription)
``P/server/*``                      liveliness of the server (a new id: a restarted server)
==================================  ======================================================

Every write key names the client id: where the deployment authenticates (zenoh user/password
or mutual TLS) its access control lets a login send only on keys that name it, so the client id
must be the login: the default of :func:`connect` is the configuration's usrpwd user or the
common name of its mutual-TLS client certificate (:func:`login_identity`). Every write also
carries ``session``, a random id made once per client: the server binds a live client id to the
first session that writes for it and refuses another (the embedded default, where nobody
authenticates).

At connect the client asks ``P/access`` which role its identity has. A write that role does not
allow raises :class:`~rfm_server.frames.errors.AccessDeniedError` at once, without sending; a
write query that gets no reply while the server is alive and answers reads raises it too (zenoh's
access control drops a refused message without a word).

A client holds a liveliness token ``P/alive/<client_id>``: when it dies, the server marks
the frames it owns stale. When the server restarts (a new ``P/server/<id>`` token), the
client re-announces the frames it owns (op ``upsert``, with the samples it has published;
its role asked again before the first of them), and listeners resynchronise their mirror;
until then listeners keep answering from the mirror.
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
import struct
import threading
import time
import uuid
from collections import deque
from typing import Any, Callable, Iterable

import numpy as np
import zenoh

from clients.lookup import FrameLookup, TransformResult, check_order, states_order
from clients.mirror import TreeListener
from rfm_server.access import REQUEST_ACTIONS
from rfm_server.frames import errors
from rfm_server.frames.motion import Motion
from rfm_server.frames.transforms import StateTransform
from rfm_server.liveliness import track as track_tokens
from rfm_server.netconfig import DEFAULT_ENDPOINT, make_zenoh_config
from rfm_server.protocol import codec

__all__ = ["connect", "RfmClient", "batch_entries", "DEFAULT_ENDPOINT", "check_locator", "zenoh_message", "login_identity", "Interrupted"]

_LOG = logging.getLogger("rfm.client")
#: most samples kept per owned sampled frame for re-announcement after a server restart.
REANNOUNCE_MAX_SAMPLES = 10_000
#: how long re-announcement keeps retrying frames whose parent is not (yet) known to the server.
REANNOUNCE_PATIENCE_S = 10.0
#: a request that found no server because the server's token went while a standby server was
#: live (a primary gone: the standby takes over within a second) waits this long at most for
#: the next server, then is sent again
FAILOVER_WAIT_S = 3.0
#: most updates published and not yet acknowledged by the server (``P/ack/<client_id>``):
#: :meth:`RfmClient.update` waits beyond it (back-pressure instead of zenoh's queue filling)
UPDATE_WINDOW = 256
#: most entries in one message of :meth:`RfmClient.update_many` (a call with more sends several)
UPDATE_BATCH_MAX = 64
#: refusals of updates kept in :attr:`RfmClient.refusals` (the newest); all are counted
REFUSALS_KEPT = 1024
#: refusals of updates logged one line each; after them one summary line at most every
#: :data:`REFUSAL_SUMMARY_S` seconds (a flood of refusals must not flood the log)
REFUSALS_LOGGED = 10
REFUSAL_SUMMARY_S = 10.0
#: pause between attempts to open a zenoh session while the router is not listening yet
SESSION_RETRY_S = 0.1
#: the reply schema of each write query kind (served on ``P/<kind>/<client_id>``)
_WRITE_REPLIES = {"define": "define_reply", "intermediate": "intermediate_reply", "admin": "define_reply"}
#: the replies a client ignores when they carry a lower term than the highest it has seen
_TERM_CHECKED = frozenset(_WRITE_REPLIES.values())
_UNPACK_1 = struct.Struct("<d").unpack
_UNPACK_3 = struct.Struct("<3d").unpack
#: seconds :meth:`RfmClient.flush` still waits for acknowledgements on their way after the
#: server's token went (a stopping server acknowledges first; the token may be seen first)
ACK_GRACE_S = 0.5
_NOT_CHECKED = object()  # (no access answer found to allow writes yet)
_SAMPLE_DEFAULTS = {"velocity": [0.0, 0.0, 0.0], "orientation": [1.0, 0.0, 0.0, 0.0], "angular_velocity": [0.0, 0.0, 0.0]}


def _client_id() -> str:
    host = re.sub(r"[^A-Za-z0-9_.:-]", "-", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


def login_identity(conf: zenoh.Config) -> str | None:
    """The identity a zenoh configuration authenticates with: its ``transport/auth/usrpwd/user``,
    else, with mutual TLS (``transport/link/tls/enable_mtls``), the common name of its
    ``connect_certificate``; None when it has neither (or the certificate cannot be read)."""
    def get(key: str) -> Any:
        try:
            return json.loads(conf.get_json(key))
        except (zenoh.ZError, ValueError):
            return None

    user = get("transport/auth/usrpwd/user")
    if isinstance(user, str) and user:
        return user
    cert = get("transport/link/tls/connect_certificate")
    if get("transport/link/tls/enable_mtls") is not True or not isinstance(cert, str) or not cert:
        return None
    import ssl

    try:  # the standard library's certificate decoder (no third-party dependency)
        subject = ssl._ssl._test_decode_cert(cert)["subject"]  # type: ignore[attr-defined]
    except (AttributeError, KeyError, OSError, ssl.SSLError):
        return None
    names = [v for rdn in subject for k, v in rdn if k == "commonName"]
    return names[0] if names else None


def _motion_dict(motion: Motion | dict[str, Any]) -> dict[str, Any]:
    return motion.to_dict() if isinstance(motion, Motion) else dict(motion)


def _definition(name: str, parent: str, motion: dict[str, Any], length_unit: str | None, time_unit: str | None,
                metadata: dict[str, Any] | None) -> dict[str, Any]:
    """A frame definition of the wire: the optional fields only when given (the parent's units)."""
    fd: dict[str, Any] = {"name": name, "parent": parent, "motion": motion}
    for key, value in (("length_unit", length_unit), ("time_unit", time_unit), ("metadata", metadata)):
        if value is not None:
            fd[key] = value
    return fd


def _zenoh_config(endpoint: str | Iterable[str] | None, mode: str | None, zenoh_config: str | None) -> zenoh.Config:
    """From ``zenoh_config`` if given (then only explicit ``endpoint``/``mode`` override it);
    else mode ``client`` to ``DEFAULT_ENDPOINT`` (a peer listens on an ephemeral loopback port)."""
    return make_zenoh_config(mode, None, endpoint, zenoh_config, default_mode="client",
                             default_listen=["tcp/127.0.0.1:0"], default_connect=[DEFAULT_ENDPOINT])


#: a zenoh locator ``<protocol>/<address>[?<metadata>][#<config>]``; for the IP protocols the
#: address is ``host:port`` (``[v6]:port`` for IPv6)
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_LOCATOR = re.compile(r"(?P<proto>[a-z][a-z0-9-]*)/(?P<addr>[^?#]+)(\?[^#]*)?(#.*)?")
_IP_ADDR = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[^:\[\]/]+):(?P<port>[0-9]{1,5})")
_RUST_PLACE = re.compile(r"\s*\bat\s+/\S+?\.rs:\d+(:\d+)?\.?")


def check_locator(text: str) -> str:
    """``text`` if it is a zenoh locator (``tcp/127.0.0.1:7447``), else ``InvalidMessageError``
    (field ``endpoint``) naming it and the form expected. IP protocols (tcp, udp, tls, quic,
    ws) need ``host:port`` with a port in 1-65535.

    >>> check_locator("tcp/127.0.0.1:7447")
    'tcp/127.0.0.1:7447'
    >>> check_locator("127.0.0.1:7447")
    Traceback (most recent call last):
    ...
    rfm_server.frames.errors.InvalidMessageError: endpoint '127.0.0.1:7447' is not a zenoh locator: use PROTOCOL/HOST:PORT, e.g. tcp/127.0.0.1:7447
    """
    m = _LOCATOR.fullmatch(text or "")
    if m is None:
        raise errors.InvalidMessageError(
            f"endpoint {text!r} is not a zenoh locator: use PROTOCOL/HOST:PORT, e.g. tcp/{text or '127.0.0.1:7447'}"
            if text and "/" not in text else
            f"endpoint {text!r} is not a zenoh locator: use PROTOCOL/HOST:PORT, e.g. tcp/127.0.0.1:7447", "endpoint")
    if m["proto"] in _IP_PROTOCOLS:
        a = _IP_ADDR.fullmatch(m["addr"])
        if a is None or not 1 <= int(a["port"]) <= 65535:
            raise errors.InvalidMessageError(
                f"endpoint {text!r}: {m['proto']} needs HOST:PORT with a port in 1-65535, e.g. "
                f"{m['proto']}/127.0.0.1:7447", "endpoint")
    return text


def zenoh_message(exc: BaseException) -> str:
    """A zenoh error's text without the Rust source places (``at <cargo home>/...rs:86.``)."""
    return _RUST_PLACE.sub("", str(exc)).strip()


class Interrupted(Exception):
    """The wait for the server was interrupted (``stop`` set, e.g. by Ctrl-C)."""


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
    stop: threading.Event | None = None,
    announce: Callable[[str], None] | None = None,
) -> "RfmClient":
    """Open a zenoh session to the RFM server and return a client (a context manager).

    ``endpoint``: zenoh locator(s) of the server or of a router in front of it (default
    ``tcp/127.0.0.1:7447``), checked with :func:`check_locator` before anything is opened;
    ``mode``: zenoh mode of this process (default ``client``); ``zenoh_config``: a JSON5 file
    (``deploy/zenoh/client.json5``) whose endpoints and mode are kept unless ``endpoint`` /
    ``mode`` are given.
    Waits up to ``wait_s`` in all for a session to open and the server to answer a status query
    (0: do not wait). ``stop``: an event that ends the wait at once (:class:`Interrupted`), so a
    Ctrl-C is honoured at every moment; ``announce(text)``: told once, at the start, what is
    waited for and for how long, and once if the wait is longer than a moment.
    ``session``: use an existing session (the client does not close it).
    ``client_id``: the identity the client writes as; default the identity the configuration
    authenticates with (:func:`login_identity`: its usrpwd user, or its mutual-TLS certificate's
    common name), so identity and login agree, else ``<host>-<pid>-<random>``. Once the server
    answers, the client asks ``P/access`` for the identity's role (:attr:`RfmClient.access`).

    Raises
    ------
    InvalidMessageError
        ``endpoint`` is not a locator (field ``endpoint``).
    ServerUnavailableError
        No session or no server within ``wait_s``.
    Interrupted
        ``stop`` was set while waiting.
    """
    if endpoint is not None:
        for ep in [endpoint] if isinstance(endpoint, str) else list(endpoint):
            check_locator(ep)
    where = endpoint if isinstance(endpoint, str) or endpoint is None else ", ".join(endpoint)
    where = where or (f"the endpoints of {zenoh_config}" if zenoh_config else DEFAULT_ENDPOINT)
    stop = stop or threading.Event()
    wait_s = max(wait_s, 0.0)
    deadline = time.monotonic() + wait_s
    owns = session is None
    login = None
    if session is None:
        try:
            conf = _zenoh_config(endpoint, mode, zenoh_config)
        except zenoh.ZError as exc:
            raise errors.InvalidMessageError(f"zenoh configuration: {zenoh_message(exc)}", "zenoh_config") from None
        told = False
        while True:
            try:
                session = zenoh.open(conf)
                break
            except zenoh.ZError as exc:
                if time.monotonic() >= deadline:
                    raise errors.ServerUnavailableError(
                        f"cannot open a zenoh session to {where} within {wait_s:g} s: {zenoh_message(exc)}") from None
                if not told and announce is not None:
                    announce(f"waiting up to {wait_s:g} s for a zenoh router at {where} (Ctrl-C to stop)")
                    told = True
                # no event to wait on: a client-mode session refuses to open until the router listens
                if stop.wait(SESSION_RETRY_S):
                    raise Interrupted(f"interrupted while waiting for a zenoh router at {where}") from None
                conf = _zenoh_config(endpoint, mode, zenoh_config)
        login = login_identity(conf)
        if client_id is None:
            client_id = login
    client = RfmClient(session, prefix=prefix, client_id=client_id, timeout_s=timeout_s, owns_session=owns)
    if wait_s > 0:
        try:
            if not client._server_seen.is_set() and announce is not None:
                client._server_seen.wait(min(0.5, wait_s))  # the usual case: the token is there at once
                if not client._server_seen.is_set():
                    announce(f"waiting up to {max(deadline - time.monotonic(), 0.0):.0f} s for an RFM server "
                             f"(prefix {prefix!r}) at {where} (Ctrl-C to stop)")
            try:
                client.wait_for_server(max(deadline - time.monotonic(), 0.5), stop=stop)
            except errors.ServerUnavailableError as exc:
                text = f"no RFM server with prefix {prefix!r} answered at {where} within {wait_s:g} s"
                if login is None:
                    raise errors.ServerUnavailableError(text, exc.field) from None
                # zenoh's access control shows nothing, not even the server, to a login it does not name
                raise errors.ServerUnavailableError(
                    f"{text} (you log in as {login!r}: where the deployment has access control, an identity "
                    "its policy does not name sees no server)", exc.field) from None
            client.fetch_access()
        except BaseException:
            client.close()
            raise
    return client


_OPTIONAL_SAMPLES = ("velocity", "orientation", "angular_velocity")


def batch_entries(updates: Iterable[tuple[Any, ...]], merge: bool = True) -> list[dict[str, Any]]:
    """The ``frame_update_batch`` entries of :meth:`RfmClient.update_many`'s items: ``{"name",
    "samples"}`` maps with float64 arrays. With ``merge``, the consecutive items of one frame
    that give the same optional fields are one entry (their samples concatenated in order);
    entries are grouped by frame in the order the frames first appear. Without ``merge``, one
    entry per item, in the items' order.

    Raises
    ------
    InvalidMessageError
        An item that is not a tuple of 3 or 6 values (field ``updates[<index>]``).
    """
    runs: list[tuple[str, tuple[str, ...], dict[str, list[Any]]]] = []  # (name, fields, arrays)
    last_run: dict[str, int] = {}  # frame name -> index of its newest run in runs
    order: dict[str, list[int]] = {}  # frame name -> its runs, in order
    for i, item in enumerate(updates):
        if not isinstance(item, (tuple, list)) or len(item) not in (3, 6):
            raise errors.InvalidMessageError(
                f"update_many: item {i} must be (name, t, position) or (name, t, position, velocity, "
                f"orientation, angular_velocity), got {type(item).__name__} of "
                f"{len(item) if hasattr(item, '__len__') else '?'} values", f"updates[{i}]")
        arrays = {"t": np.atleast_1d(np.asarray(item[1], dtype=np.float64)),
                  "position": np.atleast_2d(np.asarray(item[2], dtype=np.float64))}
        if len(item) == 6:
            for key, val in zip(_OPTIONAL_SAMPLES, item[3:]):
                if val is not None:
                    arrays[key] = np.atleast_2d(np.asarray(val, dtype=np.float64))
        name, keys = item[0], tuple(arrays)
        k = last_run.get(name) if merge else None
        if k is not None and runs[k][1] == keys:
            for key, arr in arrays.items():
                runs[k][2][key].append(arr)
            continue
        last_run[name] = len(runs)
        order.setdefault(name, []).append(len(runs))
        runs.append((name, keys, {key: [arr] for key, arr in arrays.items()}))
    sequence = [k for ks in order.values() for k in ks] if merge else range(len(runs))
    return [{"name": runs[k][0], "samples": {key: a[0] if len(a) == 1 else np.concatenate(a)
                                             for key, a in runs[k][2].items()}} for k in sequence]


class RfmClient(FrameLookup):
    """A connection to the RFM server (see :func:`connect`); its lookups are server round trips.

    Attributes
    ----------
    client_id : str
        The identity the client writes as: the owner chunk of its write keys and the owner of
        the frames it defines.
    session_id : str
        32 hex characters made once per client, sent as ``session`` with every write.
    access : dict or None
        The server's ``P/access`` answer for :attr:`client_id` (``enforced``, ``role``,
        ``actions``), None while not known (no server answered it yet, or an older server).
    """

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
        if not codec.is_client_id(self.client_id):
            if owns_session:
                session.close()
            raise errors.InvalidNameError(f"client id {self.client_id!r}: use 1-128 of A-Z a-z 0-9 _ . : -",
                                          "client_id")
        self.session_id = uuid.uuid4().hex
        self.access: dict[str, Any] | None = None
        self._access_for: str | None = None  # the server id whose P/access answer (or silence) is kept
        #: the access answer (:attr:`access`) check_allowed found to allow writes, for that server
        self._writes_allowed_by: Any = _NOT_CHECKED
        self.timeout_s = timeout_s
        self._owns = owns_session
        self._lock = threading.RLock()
        self._owned: dict[str, dict[str, Any]] = {}  # last acknowledged definitions, in definition order
        self._kept: dict[str, dict[str, deque[Any]]] = {}  # samples published since, per sampled frame
        self._publishers: dict[str, Any] = {}
        #: per owned frame: the layout of its one-sample updates (``update()`` of one sample)
        self._one_forms: dict[str, codec.OneSampleUpdate] = {}
        self._batch_pub: Any = None  # the publisher of P/updates/<client_id>, declared on first use
        #: most entries in one batch message of :meth:`update_many` (larger calls are split)
        self.batch_max = UPDATE_BATCH_MAX
        self._seq = 0
        #: updates carry ``sent`` (the publication's wall time, schemas revision 5); turned off for
        #: a server that refuses the field (an older one: ``InvalidMessageError``, field ``sent``)
        self.send_time = True
        self._listeners: list[TreeListener] = []
        self._closed = False
        self.server_id: str | None = None
        #: the highest primary term seen in a reply or acknowledgement (0: none, a server without
        #: replication terms); sent with every write, and replies and acknowledgements of a lower
        #: term (a deposed primary) are ignored
        self.term = 0
        self._server_change = threading.Condition()
        #: live standby servers (``P/standby/*`` tokens) and when the last one went: a request
        #: that lost its server waits for a successor only where a standby could take over
        self._standbys: set[str] = set()
        self._standby_gone_at = float("-inf")
        self._server_seen = threading.Event()
        #: set while a server's liveliness token is seen (cleared when it goes: restart, outage)
        self.server_alive = threading.Event()
        self.reannounced = threading.Event()
        #: frames whose re-announcement to a restarted server was refused, by name: the refusal
        #: (e.g. ``NotOwnerError``: another client defined the name first). Such a frame is not
        #: this client's on that server: its updates are refused. Its own frames below it are not
        #: re-announced either (they would hang under the other client's frame), and are listed
        #: here too. A later re-announcement that succeeds removes a name.
        self.reannounce_refused: dict[str, errors.FrameError] = {}
        #: how many re-announcements were refused in all (every restart counted)
        self.reannounce_refusals = 0
        #: the newest refusals of this client's updates (at most :data:`REFUSALS_KEPT`, oldest first)
        self.refusals: list[errors.FrameError] = []
        #: every refusal received, those no longer kept in :attr:`refusals` included
        self.refusal_count = 0
        self._refused = threading.Condition()
        self._refusal_log = (0.0, 0)  # (monotonic time of the last summary line, refusals counted then)
        # flow control of updates (see flush and docs/design.md, "Updates")
        #: most updates unacknowledged before update() waits; None: no flow control (a server
        #: that never acknowledges)
        self.window: int | None = UPDATE_WINDOW
        #: why the flush at close failed (None: everything published was handled, or nothing was)
        self.unflushed: str | None = None
        self._flow_lock = threading.RLock()  # (self._flow's lock: entered without the Condition's Python frames)
        self._flow = threading.Condition(self._flow_lock)
        self._sent = 0  # updates published by this client
        self._base = 0  # ... of them before the acknowledging server came (a restart forgives them)
        self._acked = (0, 0)  # (applied, refused) by the acknowledging server
        self._prior = (0, 0)  # (applied, refused) by earlier servers
        self._base_floor = 0  # what _base cannot go below: the updates earlier servers handled
        #: servers that acknowledged before the current one -> the term of their last count: a
        #: late count of theirs (no higher term: not a new life of that server) is ignored
        self._left: dict[str, int] = {}
        self._ack_term = 0  # the term of the current server's last count
        self._ack_server: str | None = None
        self._acks_seen = False
        self._decls: list[Any] = []
        token = f"{self.prefix}/alive/{self.client_id}"
        # one live session per client id: zenoh merges identical liveliness tokens, so neither the
        # server nor the first holder could tell that a second one took over its frames
        if any(r.ok is not None for r in session.liveliness().get(token, timeout=min(timeout_s, 1.0))):
            if owns_session:
                session.close()
            raise errors.InvalidNameError(
                f"client id {self.client_id!r} is in use by a live session (token {token} exists); "
                "choose another id or name, or stop the other process first", "client_id")
        self._token = session.liveliness().declare_token(token)
        self._decls.append(
            session.declare_subscriber(f"{self.prefix}/refused/{self.client_id}", self._on_refused))
        self._decls.append(session.declare_subscriber(f"{self.prefix}/ack/{self.client_id}", self._on_ack))
        self._decls.append(
            session.liveliness().declare_subscriber(f"{self.prefix}/server/*", self._on_server, history=True))
        self._decls.append(
            session.liveliness().declare_subscriber(f"{self.prefix}/standby/*", self._on_standby, history=True))

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Flush (:meth:`flush`: wait until every update published is applied or refused), then
        undeclare everything (token first: the server marks owned frames stale) and close.

        A flush that fails (no server, or no acknowledgement within ``timeout_s``) is logged and
        kept in :attr:`unflushed`; the session is closed all the same.
        """
        if self._closed:
            return
        if self._sent and self.window is not None:
            try:
                self.flush()
            except errors.FrameError as exc:
                self.unflushed = str(exc)
                _LOG.warning("closing with updates not acknowledged: %s", exc)
        self._closed = True
        with self._flow:
            self._flow.notify_all()
        with self._server_change:
            self._server_change.notify_all()
        for lst in list(self._listeners):
            lst.close()
        if self._batch_pub is not None:
            self._decls.append(self._batch_pub)
            self._batch_pub = None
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
        """Send one query of ``kind``; the validated reply, or the error raised.

        Reads go to ``P/<kind>``; writes (``define``, ``intermediate``, ``admin``) to
        ``P/<kind>/<client_id>`` with ``session`` (and the highest ``term`` seen) added, after
        :meth:`check_allowed`.

        Failover: a request that no server answered because the server's liveliness token went
        while a standby server was live (or that a deposed primary refused, ``NotPrimaryError``)
        waits up to
        :data:`FAILOVER_WAIT_S` for the next server's token and is sent once more to it. A write
        sent again may find its change already there (replicated before the old primary went):
        a define or upsert of the same definition is accepted as it is.
        """
        before = self.server_id
        try:
            return self._request(kind, msg, timeout_s)
        except errors.ServerUnavailableError as exc:
            if isinstance(exc, errors.RequestTimeoutError) or self._closed or not self._failed_over(before, exc):
                raise
        # the new server's token came: sent again. Its queryables may not be routed to yet from
        # here (zenoh learns them on another link than the old server's end): a few more tries
        # within FAILOVER_WAIT_S while no server answers at all
        deadline = time.monotonic() + FAILOVER_WAIT_S
        while True:
            try:
                return self._request(kind, msg, timeout_s, silent_refusal=False)
            except errors.ServerUnavailableError as exc:
                if isinstance(exc, errors.RequestTimeoutError) or self._closed or time.monotonic() > deadline:
                    raise
            with self._server_change:
                self._server_change.wait(0.05)

    def _failed_over(self, before: str | None, exc: errors.FrameError) -> bool:
        """After a request to server ``before`` found no server (or a deposed one): whether a new
        server's token came within :data:`FAILOVER_WAIT_S` (True: send it again)."""
        if before is None:
            return False
        if not isinstance(exc, errors.NotPrimaryError):
            with self._server_change:
                standby = bool(self._standbys) or time.monotonic() - self._standby_gone_at < FAILOVER_WAIT_S
            if not standby:
                return False  # no standby to take over: the server is simply down (raised at once)
            # the server's token and its queryables go together: give the token's end a moment
            if self.server_alive.is_set() and self.server_id == before:
                with self._server_change:
                    self._server_change.wait_for(lambda: not self.server_alive.is_set() or self.server_id != before,
                                                 0.1)
            if self.server_alive.is_set() and self.server_id == before:
                return False  # the same server is up: it did not answer (access control); not a failover
        with self._server_change:
            return self._server_change.wait_for(
                lambda: self._closed or (self.server_alive.is_set() and self.server_id != before), FAILOVER_WAIT_S
            ) and not self._closed

    def _request(self, kind: str, msg: dict[str, Any], timeout_s: float | None = None,
                 silent_refusal: bool = True) -> dict[str, Any]:
        names = self._request_names.get(kind)
        if names is None:  # the key expression, reply schema and action of each kind, built once
            action = REQUEST_ACTIONS.get(kind, "read")
            if kind in _WRITE_REPLIES:
                names = (f"{self.prefix}/{kind}/{self.client_id}", _WRITE_REPLIES[kind], action)
            else:
                names = (f"{self.prefix}/{kind}", f"{kind}_reply", action)
            self._request_names[kind] = names
        key, schema, action = names
        if action == "read":
            return self._query(key, schema, codec.encode(msg), timeout_s)
        op = msg.get("op")
        self.check_allowed(action, f"{kind} request (op {op!r})" if op else f"{kind} request")
        out = {**msg, "session": self.session_id}
        if self.term:
            out["term"] = self.term
        try:
            return self._query(key, schema, codec.encode(out), timeout_s)
        except errors.ServerUnavailableError as exc:
            if (isinstance(exc, (errors.RequestTimeoutError, errors.NotPrimaryError)) or not silent_refusal
                    or not self._reads_answered()):
                raise
            raise errors.AccessDeniedError(
                f"no reply to {key} while the RFM server is up and answers reads: the {kind} request was refused "
                f"by the deployment's access control, or the client id {self.client_id!r} is not your login "
                "(give the identity you authenticate with as the client id; a server older than this client "
                "does not serve the key at all)", "client_id") from None

    def _reads_answered(self) -> bool:
        """Whether a server is up (its token seen) and answers a status query now."""
        if not self.server_alive.is_set():
            return False
        try:
            self.request("status", {"v": 1}, timeout_s=min(self.timeout_s, 2.0))
        except errors.FrameError:
            return False
        return True

    def fetch_access(self) -> dict[str, Any] | None:
        """Ask the server (``P/access``) which role :attr:`client_id` has and keep the answer in
        :attr:`access`; None (and nothing checked before writes) when no server answers it.
        Called at connect and again at the first write to a new server."""
        self._access_for = self.server_id
        try:
            self.access = self.request("access", {"v": 1, "identity": self.client_id},
                                       timeout_s=min(self.timeout_s, 2.0))
        except errors.FrameError as exc:
            _LOG.debug("no access answer for %r: %s", self.client_id, exc)
            self.access = None
        return self.access

    @property
    def role(self) -> str | None:
        """The role of :attr:`client_id` in the server's access policy (None: no policy enforced,
        or not known)."""
        return None if self.access is None else self.access.get("role")

    def check_allowed(self, action: str, operation: str) -> dict[str, Any] | None:
        """Raise :class:`~rfm_server.frames.errors.AccessDeniedError` (field ``client_id``) if the
        server's policy does not let :attr:`client_id` take ``action`` (``write``, ``admin``;
        see :mod:`rfm_server.access`); ``operation`` names what was asked, for the message.
        Nothing is sent for a refused call. A policy not known allows everything. Returns the
        access answer that allowed it (:attr:`access` as it was read; None: no policy known)."""
        if self._access_for != self.server_id and self.server_alive.is_set():
            self.fetch_access()  # a server not asked yet (connect without waiting, a restart)
        a = self.access
        if a is None or not a.get("enforced") or action in a.get("actions", ()):
            return a
        role = a.get("role")
        has = (f"has role {role!r}, which may {', '.join(a.get('actions') or ['nothing'])} only"
               if role is not None else "has no role in the server's access policy (it may do nothing)")
        raise errors.AccessDeniedError(
            f"{operation} refused before sending: identity {self.client_id!r} {has}; {action!r} is needed "
            f"(ask the deployment's operator for a role that allows it, or use another identity)", "client_id")

    def _query(self, key: str, schema: str, payload: bytes | None, timeout_s: float | None) -> dict[str, Any]:
        """One get on ``key``: its first reply decoded with ``schema``, or the error it carries.

        No reply at all is ``ServerUnavailableError``; a reply that is not an RFM error (zenoh's
        own timeout) is ``RequestTimeoutError``; a session that cannot send is
        ``ServerUnavailableError`` too. None of them is a statement about the frames.
        """
        deposed = None
        try:
            replies = self.session.get(key, payload=payload, timeout=self.timeout_s if timeout_s is None else timeout_s)
            for reply in replies:
                ok = reply.ok
                if ok is not None:
                    out = codec.decode(ok.payload.to_bytes(), schema)
                    term = out.get("term")
                    if term is not None:
                        if term < self.term:
                            if schema in _TERM_CHECKED:  # a deposed primary's answer to a write: ignored
                                deposed = term
                                continue
                            return out  # a status: informational, the term not taken
                        self.term = term
                    return out
                raise codec.error_from_wire(reply.err.payload.to_bytes())
        except zenoh.ZError as exc:
            raise errors.ServerUnavailableError(f"cannot query {key}: {zenoh_message(exc)}") from None
        if deposed is not None:
            raise errors.NotPrimaryError(
                f"only a server of term {deposed} answered {key}, but this client has seen term {self.term}: a "
                "deposed primary (a server of the current term is not reachable)", "term")
        raise errors.ServerUnavailableError(
            f"no RFM server answered {key} (is rfm-server running with prefix {self.prefix!r}?)")

    def wait_for_server(self, timeout_s: float = 10.0, stop: threading.Event | None = None) -> dict[str, Any]:
        """Block until a server's liveliness token is there (not one that went away), then
        return its status.

        The token (``<prefix>/server/<id>``) is declared once the server serves every request,
        so no query is sent before. Raises ``ServerUnavailableError`` at the deadline, and
        :class:`Interrupted` as soon as ``stop`` is set.
        """
        deadline = time.monotonic() + timeout_s
        while not self.server_alive.is_set():  # the current server: not one that has gone
            left = deadline - time.monotonic()
            if left <= 0:
                raise errors.ServerUnavailableError(
                    f"no RFM server with prefix {self.prefix!r} appeared within {timeout_s:g} s")
            if stop is not None and stop.is_set():
                raise Interrupted(f"interrupted while waiting for an RFM server with prefix {self.prefix!r}")
            # the token's arrival sets server_alive; the slice only bounds how late a stop is seen
            self.server_alive.wait(min(left, 0.1) if stop is not None else left)
        return self.status(timeout_s=max(deadline - time.monotonic(), 1.0))

    def _on_refused(self, sample: zenoh.Sample) -> None:
        exc = codec.error_from_wire(sample.payload.to_bytes())
        if self.send_time and isinstance(exc, errors.InvalidMessageError) and exc.field == "sent":
            self.send_time = False  # a server older than revision 5: the next updates go without it
            _LOG.warning("the server does not take the updates' send time ('sent'): updates are sent without it")
        with self._refused:
            self.refusals.append(exc)
            if len(self.refusals) > REFUSALS_KEPT:
                del self.refusals[0]
            self.refusal_count += 1
            count = self.refusal_count
            self._refused.notify_all()
            if count <= REFUSALS_LOGGED:
                _LOG.warning("update refused by the server: %s%s", exc, " (further refusals: a summary line at "
                             f"most every {REFUSAL_SUMMARY_S:g} s)" if count == REFUSALS_LOGGED else "")
                self._refusal_log = (time.monotonic(), count)
                return
            now = time.monotonic()
            t_last, n_last = self._refusal_log
            if now - t_last < REFUSAL_SUMMARY_S:
                return
            self._refusal_log = (now, count)
        _LOG.warning("%d more updates refused by the server in %.0f s (%d in all; last: %s)", count - n_last,
                     now - t_last, count, exc)

    # ------------------------------------------------------------------ flow control of updates
    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            ack = codec.decode(sample.payload.to_bytes(), "update_ack")
        except errors.FrameError as exc:
            _LOG.warning("bad update acknowledgement: %s", exc)
            return
        term = ack.get("term")
        if term is not None:
            if term < self.term:
                return  # a deposed primary's count: the current one's acknowledgements count
            self.term = term
        with self._flow:
            sid = ack["server_id"]
            if sid != self._ack_server:
                if sid in self._left and (term or 0) <= self._left[sid]:
                    return  # a late count of a server this client has left: its updates were forgiven
                self._rebase(sid)
            self._ack_term = term or 0
            self._acks_seen = True
            self._acked = (ack["applied"], ack["refused"])
            over = self._handled() - self._sent
            if over > 0:
                # the new server counts updates sent before the switch, which _rebase forgave:
                # fewer were forgiven than assumed (never below what earlier servers handled)
                self._base = max(self._base_floor, self._base - over)
            self._flow.notify_all()

    def _rebase(self, server_id: str) -> None:
        """A new acknowledging server (caller holds ``_flow``): updates not acknowledged by the
        previous one are forgiven (re-announcement sends the samples kept); counts go on. Those
        the new server counts all the same are taken back from the forgiven ones (:meth:`_on_ack`),
        so the unacknowledged count never goes below 0; the servers left never count again."""
        if self._ack_server is not None:
            a, r = self._acked
            self._prior = (self._prior[0] + a, self._prior[1] + r)
            self._base_floor = self._base + a + r
            self._base = self._sent
            self._left[self._ack_server] = self._ack_term
        self._left.pop(server_id, None)
        self._ack_term = 0
        self._acked = (0, 0)
        self._ack_server = server_id

    def _handled(self) -> int:
        return self._base + self._acked[0] + self._acked[1]

    def flow(self) -> dict[str, Any]:
        """Counts of this client's updates: ``sent``, ``applied`` and ``refused`` (told by the
        server's acknowledgements), ``unacknowledged`` (sent, not yet handled), ``window``."""
        with self._flow:
            return {"sent": self._sent, "applied": self._prior[0] + self._acked[0],
                    "refused": self._prior[1] + self._acked[1], "unacknowledged": self._sent - self._handled(),
                    "window": self.window}

    def flush(self, timeout_s: float | None = None) -> dict[str, Any]:
        """Wait until every update published so far is applied or refused by the server; the
        counts (:meth:`flow`). Refusals themselves are in :attr:`refusals`.

        Raises
        ------
        RequestTimeoutError
            Some are still not acknowledged after ``timeout_s`` (default the client's timeout):
            the server is overloaded or unreachable.
        ServerUnavailableError
            Some are not acknowledged and no server is up (they are kept for re-announcement).
        """
        t = self.timeout_s if timeout_s is None else timeout_s
        with self._flow:
            target = self._sent
            end = time.monotonic() + t
            done = self._flow.wait_for(lambda: self._handled() >= target or not self.server_alive.is_set(), t)
            if self._handled() < target and not self.server_alive.is_set():
                # a stopping server acknowledges what it applied before its token goes, but zenoh
                # runs the two subscribers' callbacks apart: the token may be seen first
                self._flow.wait_for(lambda: self._handled() >= target,
                                    min(ACK_GRACE_S, max(end - time.monotonic(), 0.0)))
            if self._handled() < target and not self.server_alive.is_set():
                raise errors.ServerUnavailableError(
                    f"{target - self._handled()} of the {target} updates published are not acknowledged and no server "
                    "is up; they are kept for the re-announcement to the next server")
            done = self._handled() >= target
        if not done and not self._acks_seen and self._server_acks() is False:
            _LOG.warning("the server does not acknowledge updates: nothing to wait for (flow control off)")
            self.window = None
            return self.flow()
        with self._flow:
            if self._handled() < target:
                left = target - self._handled()
                raise errors.RequestTimeoutError(
                    f"{left} of the {target} updates published are not acknowledged by the server after {t:g} s "
                    f"(applied {self._prior[0] + self._acked[0]}, refused {self._prior[1] + self._acked[1]})"
                    f"{self._silence_hint()}")
        return self.flow()

    def _room(self, n: int) -> bool:
        """Whether ``n`` more updates fit the window (caller holds ``_flow``): ``n`` more than
        unacknowledged stay within it, or nothing is unacknowledged (a batch larger than the
        window goes alone)."""
        pending = self._sent - self._handled()
        return self.window is None or pending + n <= self.window or pending <= 0

    def _admit(self, n: int = 1) -> None:
        """Wait while the window cannot take ``n`` more updates (back-pressure from the server),
        then count them sent: the room seen and the count taken in one step under the flow
        lock, so that threads publishing at once never take the window beyond its size. The
        caller publishes them next, or takes the count back (:meth:`_unsent`) if it does not.

        While no server is up (its token gone) nothing waits: the samples are kept for the
        re-announcement to the next server (bounded, :data:`REANNOUNCE_MAX_SAMPLES` per frame),
        which forgives what the old one did not acknowledge."""
        with self._flow_lock:
            if self.window is None or not self.server_alive.is_set() or self._room(n):
                self._sent += n
                return
        with self._flow:
            if self._flow.wait_for(lambda: self._closed or not self.server_alive.is_set() or self._room(n),
                                   self.timeout_s):
                if self._closed:
                    raise errors.ServerUnavailableError("the client is closed")
                self._sent += n
                return
        if not self._acks_seen and self._server_acks() is False:
            # a server older than this library: it never acknowledges, so no window
            _LOG.warning("the server does not acknowledge updates: flow control is off for this client")
            with self._flow_lock:
                self.window = None
                self._sent += n
            return
        with self._flow:
            if self._room(n):
                self._sent += n
                return
            raise errors.RequestTimeoutError(
                f"{self._sent - self._handled()} updates published are not acknowledged by the server after "
                f"{self.timeout_s:g} s; this update was not sent (server gone or overloaded){self._silence_hint()}")

    def _unsent(self, n: int = 1) -> None:
        """Take back the count of ``n`` updates :meth:`_admit` counted sent that were not."""
        with self._flow_lock:
            self._sent -= n

    def _silence_hint(self) -> str:
        """What to add to a missing acknowledgement's message when none ever came (caller holds
        ``_flow``): zenoh's access control drops updates and acknowledgements of a client id that
        is not the login without a word."""
        if self._acks_seen:
            return ""
        return (f"; no acknowledgement ever came on {self.prefix}/ack/{self.client_id}: where the deployment "
                f"authenticates, zenoh drops the updates of a client id that is not your login")

    def _server_acks(self) -> bool | None:
        """Whether the server acknowledges updates (its status lists the ``update_queue`` limit);
        None if it does not answer."""
        try:
            return "update_queue" in self.status(timeout_s=self.timeout_s).get("limits", {})
        except errors.FrameError:
            return None

    def _put_update(self, name: str | None, msg: dict[str, Any], n: int = 1) -> None:
        """Publish one update message counting for ``n`` updates (caller holds ``_lock``; the
        ``n`` counted sent by :meth:`_admit`, taken back if it is not published): on the
        frame's key, or (``name`` None) a batch on ``P/updates/<id>``."""
        try:
            pub = (self._publishers.get(name) or self._publisher(name)) if name is not None \
                else self._batch_publisher()
            pub.put(codec.encode(msg))
        except BaseException:
            self._unsent(n)
            raise

    def wait_refusals(self, count: int = 1, timeout_s: float = 5.0) -> bool:
        """Wait until at least ``count`` refusals were received in all (:attr:`refusal_count`;
        :attr:`refusals` keeps only the newest); False at the deadline."""
        with self._refused:
            return self._refused.wait_for(lambda: self.refusal_count >= count, timeout_s)

    def _on_standby(self, sample: zenoh.Sample) -> None:
        with self._server_change:
            if not track_tokens(self._standbys, sample):
                self._standby_gone_at = time.monotonic()  # (a standby taking over ends its standby token)

    def _on_server(self, sample: zenoh.Sample) -> None:
        try:
            self._on_server_token(sample)
        finally:
            with self._server_change:  # requests waiting for a failover look again
                self._server_change.notify_all()

    def _on_server_token(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            if str(sample.key_expr).rsplit("/", 1)[-1] != self.server_id:
                return  # an old server's token, gone after its successor's came
            self.server_alive.clear()
            with self._flow:  # with the server gone, update() stops waiting for acknowledgements (see _admit)
                self._flow.notify_all()
            return
        sid = str(sample.key_expr).rsplit("/", 1)[-1]
        previous, self.server_id = self.server_id, sid
        if previous is not None and previous != sid:
            with self._flow:  # updates in flight to the old server: re-announced, not waited for
                if self._ack_server != sid:
                    self._rebase(sid)
                self._flow.notify_all()
        self._server_seen.set()
        self.server_alive.set()
        if previous is not None and previous != sid:
            # a restarted server: re-announce owned frames (in a thread: no queries in a callback)
            threading.Thread(target=self._reannounce, name="rfm-reannounce", daemon=True).start()

    def _reannounce(self) -> None:
        """Upsert every owned frame, parents first. A parent owned by another client may not be
        back yet (a server restarted without a snapshot): such frames are retried whenever a frame
        event of their parent arrives, for up to :data:`REANNOUNCE_PATIENCE_S`.

        Each frame's announcement is built and sent under the client lock, so no update of that
        frame is published between the two: an update published meanwhile would otherwise reach
        the server first and be overwritten by an announcement that lacks it.
        """
        self.reannounced.clear()
        with self._lock:
            pending = list(self._owned)
        deadline = time.monotonic() + REANNOUNCE_PATIENCE_S
        arrived = threading.Event()  # a frame event of a parent waited for
        watched: dict[str, Any] = {}
        try:
            while pending and not self._closed:
                arrived.clear()
                waiting = []
                for name in pending:
                    with self._lock:
                        if name not in self._owned:
                            continue
                        fd = self._announcement(name)
                        parent = fd.get("parent")
                        if parent in self.reannounce_refused and parent in self._owned:
                            self._refuse_reannouncement(name, errors.NotOwnerError(
                                f"not re-announced: its parent {parent!r} (a frame of this client) was refused "
                                f"({self.reannounce_refused[parent]})", "parent"))
                            continue
                        try:
                            self.request("define", {"v": 1, "op": "upsert", "client_id": self.client_id, "frame": fd})
                        except (errors.ServerUnavailableError, errors.UnknownFrameError):
                            waiting.append(name)
                        except errors.FrameError as exc:
                            self._refuse_reannouncement(name, exc)
                        except zenoh.ZError:  # the session is closing under us
                            return
                        else:
                            self.reannounce_refused.pop(name, None)
                pending = waiting
                if not pending:
                    break
                parents = {self._owned[n]["parent"] for n in pending if n in self._owned} - set(watched)
                try:
                    for parent in parents:
                        watched[parent] = self.session.declare_subscriber(
                            f"{self.prefix}/frames/{parent}", lambda _sample: arrived.set())
                except zenoh.ZError:  # the session is closing under us
                    return
                if parents:  # a parent may have come back before its subscription: try again now
                    continue
                if time.monotonic() > deadline:
                    _LOG.warning("could not re-announce %s", pending)
                    break
                arrived.wait(max(deadline - time.monotonic(), 0.0))
        finally:
            for sub in watched.values():
                try:
                    sub.undeclare()
                except zenoh.ZError:
                    pass
        self.reannounced.set()

    def _refuse_reannouncement(self, name: str, exc: errors.FrameError) -> None:
        """Keep a refused re-announcement (:attr:`reannounce_refused`) and say it: one error line."""
        self.reannounce_refused[name] = exc
        self.reannounce_refusals += 1
        _LOG.error("re-announcement of %r to the restarted server %s refused: %s: %s (the frame is not this "
                   "client's there; its updates will be refused)", name, self.server_id, type(exc).__name__, exc)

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
        fd = _definition(name, parent, _motion_dict(motion), length_unit, time_unit, metadata)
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
            self._one_forms.pop(name, None)
        if pub is not None:
            pub.undeclare()

    def remove_stale(self, name: str) -> dict[str, Any]:
        """Operators: remove the stale frame ``name`` and the stale frames below it, whatever their
        owner (the way to clear frames whose owner is gone for good); the server's reply.

        Sent on ``<prefix>/admin/<client_id>``; a role without ``admin`` (writer, reader) raises
        :class:`~rfm_server.frames.errors.AccessDeniedError` before sending when the policy is
        known, and is refused by the server otherwise.
        """
        return self.request("admin", {"v": 1, "op": "remove_stale", "client_id": self.client_id, "name": name})

    def define_static(
        self,
        name: str,
        parent: str,
        position: Any = (0.0, 0.0, 0.0),
        orientation: Any = (1.0, 0.0, 0.0, 0.0),
        length_unit: str | None = None,
        time_unit: str | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Operators: define (or replace) the static frame ``name`` under ``parent``, owned by the
        server itself (owner None, like the configuration's frames): persisted in the server's
        snapshot, never stale, so it stays when this client goes (``rfm static``). ``position``
        in the parent's length unit, ``orientation`` ``q_child2parent`` ``[w, x, y, z]``; units
        default to the parent's. Returns the definition the server holds.

        Sent on ``<prefix>/admin/<client_id>`` (op ``define_static``); a role without ``admin``
        raises :class:`~rfm_server.frames.errors.AccessDeniedError` before sending when the policy
        is known. The client does not own the frame: nothing is re-announced after a restart (the
        server's snapshot holds it).
        """
        fd = _definition(name, parent, {"kind": "fixed", "position": [float(x) for x in position],
                                        "orientation": [float(x) for x in orientation]}, length_unit, time_unit, metadata)
        reply = self.request("admin", {"v": 1, "op": "define_static", "client_id": self.client_id, "frame": fd})
        return reply["frame"]

    def remove_static(self, name: str) -> dict[str, Any]:
        """Operators: remove the static frame ``name`` (one defined with :meth:`define_static`,
        with no frames below it); the server's reply. On ``<prefix>/admin/<client_id>``."""
        return self.request("admin", {"v": 1, "op": "remove_static", "client_id": self.client_id, "name": name})

    @property
    def owned(self) -> list[str]:
        """Names of the frames this client owns, in definition order."""
        with self._lock:
            return list(self._owned)

    def _batch_publisher(self) -> Any:
        pub = self._batch_pub
        if pub is None:
            pub = self._batch_pub = self.session.declare_publisher(
                f"{self.prefix}/updates/{self.client_id}", congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE)
        return pub

    def _publisher(self, name: str) -> Any:
        pub = self._publishers.get(name)
        if pub is None:
            pub = self.session.declare_publisher(
                f"{self.prefix}/update/{self.client_id}/{name}",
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

        The message carries ``sent``, this machine's wall clock (``time.time()``) at publication,
        from which the server measures the owner->server delay (``rfm stat``; across machines
        only as good as the clocks' synchronisation); a server that refuses the field (older than
        schemas revision 5) turns it off (:attr:`send_time`).

        Asynchronous with a window: the server applies and re-publishes them, and acknowledges
        on ``<prefix>/ack/<client_id>``; a refusal arrives on ``<prefix>/refused/<client_id>`` and
        is kept in :attr:`refusals`. With :attr:`window` updates unacknowledged this call waits
        (back-pressure); :meth:`flush` waits for all; :meth:`flow` counts them. Published on
        ``<prefix>/update/<client_id>/<name>``.

        Raises
        ------
        RequestTimeoutError
            The window stayed full for ``timeout_s`` (nothing was sent).
        AccessDeniedError
            The client's role does not allow writes (nothing was sent).
        """
        if velocity is None and orientation is None and angular_velocity is None:
            one = codec.one_sample_bytes(t, position)
            if one is not None and self._publish_one(name, *one):  # the same message, joined from its bytes
                return
        t_arr = np.atleast_1d(np.asarray(t, dtype=np.float64))
        samples: dict[str, Any] = {"t": t_arr, "position": np.atleast_2d(np.asarray(position, dtype=np.float64))}
        for key, val in (("velocity", velocity), ("orientation", orientation), ("angular_velocity", angular_velocity)):
            if val is not None:
                samples[key] = np.atleast_2d(np.asarray(val, dtype=np.float64))
        self._publish_update(name, "samples", samples, self._keep_samples)

    def update_many(self, updates: Iterable[tuple[Any, ...]], merge: bool = True) -> int:
        """Publish samples of many owned sampled frames in few messages (``frame_update_batch``
        on ``<prefix>/updates/<client_id>``, at most :attr:`batch_max` entries each).

        Each item is ``(name, t, position)`` or ``(name, t, position, velocity, orientation,
        angular_velocity)`` (None for the ones not given), as the arguments of :meth:`update`;
        one frame may appear many times. With ``merge`` (the default) the items of one frame
        become one entry holding all their samples in order (:func:`batch_entries`; items giving
        different optional fields start a new entry), so the server publishes one event per
        frame per call; the entries of one frame keep the order of the items. Each entry is one
        update for flow control (:meth:`flow`, :meth:`flush`, the window) and one ``updated``
        event; a refused entry is refused alone (its refusal, in :attr:`refusals`, names it:
        field ``updates[<index>]...``, the index within its message, and the frame in the
        message), the others are applied; the samples merged into one entry are refused together.
        The messages carry ``sent`` like :meth:`update`.

        Returns
        -------
        int
            The number of entries published (the updates counted by :meth:`flow`).

        Raises
        ------
        RequestTimeoutError
            The window stayed full for ``timeout_s``: the entries of that message and the ones
            after it were not sent (those before were).
        AccessDeniedError
            The client's role does not allow writes (nothing was sent).
        InvalidMessageError
            An item that is not a tuple of 3 or 6 values (field ``updates[<index>]``; nothing sent).
        """
        self.check_allowed("write", "batch of updates")
        entries = batch_entries(updates, merge)
        step = max(1, int(self.batch_max))
        for k in range(0, len(entries), step):
            chunk = entries[k:k + step]
            self._admit(len(chunk))
            with self._lock:
                self._seq += 1
                msg = {"v": 1, "client_id": self.client_id, "session": self.session_id, "seq": self._seq,
                       "updates": chunk}
                if self.send_time:
                    msg["sent"] = time.time()
                self._put_update(None, msg, len(chunk))
                for e in chunk:
                    self._keep_samples(e["name"], e["samples"])
        return len(entries)

    def _publish_update(self, name: str, key: str, value: Any, then: Callable[[str, Any], None],
                        what: str = "update") -> None:
        """One update message of ``name`` carrying ``key: value`` (``samples`` or ``motion``), with
        the next ``seq`` and ``sent``: checked against the role, admitted by the window, then
        published and ``then(name, value)`` called under the client lock (what re-announcement
        keeps of it). ``what`` names the operation in a refusal."""
        self._admit_write(name, what)
        with self._lock:
            self._seq += 1
            msg = {"v": 1, "name": name, "client_id": self.client_id, "session": self.session_id, "seq": self._seq,
                   key: value}
            if self.send_time:
                msg["sent"] = time.time()
            self._put_update(name, msg)
            then(name, value)

    def _admit_write(self, name: str, what: str) -> None:
        """Before an update message of ``name``: checked against the role (``what`` names the
        operation in a refusal), then admitted by the window (:meth:`_admit`)."""
        if self.access is not self._writes_allowed_by or self._access_for != self.server_id:
            used = self.check_allowed("write", f"{what} of {name!r}")  # (raises if refused)
            if self._access_for == self.server_id:  # (the answer it found to allow writes)
                self._writes_allowed_by = used
        self._admit()  # (counts it sent; lets it go at once without a window)

    def _publish_one(self, name: str, t_data: bytes, p_data: bytes) -> bool:
        """:meth:`_publish_update` of one sample given as its float64 bytes: the message joined
        by the frame's :class:`~rfm_server.protocol.codec.OneSampleUpdate` (the bytes
        ``codec.encode`` would write for it). False, nothing sent, for a name the layout cannot
        hold (not a frame name), or for a frame this client did not define (no layout kept for
        it): the general path sends it.

        The common case takes one step under the flow lock: writes allowed by the access
        answer last found (:meth:`_admit_write`) and room in the window, the update counted
        sent at once; anything else goes through :meth:`_admit_write`, which checks, waits or
        raises."""
        with self._flow_lock:
            a, r = self._acked
            window = self.window
            ready = self.access is self._writes_allowed_by and self._access_for == self.server_id and (
                window is None or self._sent - self._base - a - r < window)
            if ready:
                self._sent += 1
        if not ready:
            self._admit_write(name, "update")  # (counts it sent)
        sent = False
        try:
            with self._lock:
                form = self._one_forms.get(name)
                if form is None or form.session != self.session_id or form.sent != self.send_time:
                    if name not in self._owned:  # (a layout kept per owned frame only: bounded)
                        return False
                    try:
                        form = codec.OneSampleUpdate(name, self.client_id, self.session_id, self.send_time)
                    except errors.InvalidMessageError:
                        return False
                    self._one_forms[name] = form
                self._seq += 1
                raw = form.encode(self._seq, t_data, p_data, time.time() if form.sent else None)
                (self._publishers.get(name) or self._publisher(name)).put(raw)
                sent = True
                kept = self._kept_samples(name)
                if kept is not None:
                    kept["t"].append(_UNPACK_1(t_data)[0])
                    kept["position"].append(list(_UNPACK_3(p_data)))
                    for key, d in _SAMPLE_DEFAULTS.items():
                        kept[key].append(d)
        finally:
            if not sent:  # (counted sent above: not sent after all)
                self._unsent()
        return True

    def _keep_samples(self, name: str, samples: dict[str, Any]) -> None:
        """Append published samples to the owned definition kept for re-announcement (bounded)."""
        kept = self._kept_samples(name)
        if kept is None:
            return
        n = len(samples["t"])
        kept["t"].extend(samples["t"].tolist())
        kept["position"].extend(samples["position"].tolist())
        for key, d in _SAMPLE_DEFAULTS.items():
            kept[key].extend(samples[key].tolist() if key in samples else [d] * n)

    def _kept_samples(self, name: str) -> dict[str, deque] | None:
        """The samples kept for re-announcing the owned sampled frame ``name`` (made on first
        use from its definition); None for a frame not owned or not sampled."""
        fd = self._owned.get(name)
        if fd is None or fd.get("motion", {}).get("kind") != "sampled":
            return None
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
        return kept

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
        """Publish new motion parameters of an owned frame (same parent); with ``sent`` like
        :meth:`update`."""
        self._publish_update(name, "motion", _motion_dict(motion), self._keep_motion, "motion update")

    def _keep_motion(self, name: str, motion: dict[str, Any]) -> None:
        """The owned definition kept for re-announcement takes the new motion parameters."""
        if name in self._owned:
            self._owned[name]["motion"] = motion

    # ------------------------------------------------------------------ queries
    def lookup(self, target: str, source: str, t: float, order: int = 2) -> TransformResult:
        """``T_source2target`` at time ``t``, computed by the server (one round trip).

        See :meth:`clients.lookup.FrameLookup.lookup`: the same arguments, result and errors as
        the local mirror's, plus ``ServerUnavailableError`` / ``RequestTimeoutError``.
        """
        msg = {"v": 1, "target": target, "source": source, "t": float(t), "order": check_order(order)}
        r = self.request("transform", msg)
        return TransformResult(StateTransform(r["matrix"], r["offset"]), r["path"], r["stale"],
                               r.get("topology_version"))

    def transform(self, target: str, source: str, t: float, states: Any, *, keep_dtype: bool = False) -> np.ndarray:
        """``states`` given in ``source`` expressed in ``target`` at ``t``, by the server.

        See :meth:`clients.lookup.FrameLookup.transform`; the answer has the shape of ``states``.
        """
        x, _ = states_order(states)
        msg: dict[str, Any] = {"v": 1, "target": target, "source": source, "t": float(t), "states": x}
        if keep_dtype:
            msg["keep_dtype"] = True
        return self.request("transform", msg)["states"]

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
        return self._query(f"{self.prefix}/frames/{name}", "frame_definition", None, None)["frame"]

    def status(self, timeout_s: float | None = None, updates: bool = False) -> dict[str, Any]:
        """Server status: frame count, clients alive, requests served, errors, latencies (us),
        the server's wall clock (``server_time``); with ``updates`` also ``frame_updates``: per
        frame, the owners' updates the server received (count, rate, newest receive time,
        owner->server delays over its recent window, ``update_window_s``)."""
        msg: dict[str, Any] = {"v": 1, "updates": True} if updates else {"v": 1}
        return self.request("status", msg, timeout_s=timeout_s)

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

    def listener(self, frames: Any = None, *, direct: bool = False, **kw: Any) -> TreeListener:
        """A local mirror of the tree kept current by subscription, closed with this client:
        the whole tree (:class:`~clients.mirror.TreeListener`; ``direct``: it also applies the
        owners' updates as they arrive, ahead of the server's events, see :mod:`clients.mirror`),
        or with ``frames`` (names) only those frames and their ancestors
        (:class:`~clients.mirror.PartialMirror`, which widens itself to a frame a lookup names;
        ``kw``: its ``max_frames``)."""
        if frames is not None:
            from clients.mirror import PartialMirror

            if direct:
                raise TypeError("listener(frames=...) follows the server's events only: direct is for the full mirror")
            lst: TreeListener = PartialMirror(self, frames, **kw)
        elif kw:
            raise TypeError(f"listener() without frames takes no {', '.join(kw)}")
        else:
            lst = TreeListener(self, direct=direct)
        self._listeners.append(lst)
        return lst

    def _forget_listener(self, lst: TreeListener) -> None:
        if lst in self._listeners:
            self._listeners.remove(lst)
