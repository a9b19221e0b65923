"""Who may do what: the roles of a deployment's identities and the key space each role may use.

An *identity* is what the deployment authenticates: a zenoh user name (``transport/auth/usrpwd``)
or the common name of a client certificate (mutual TLS). In a secured deployment a client's
``client_id`` is its identity, and every key it may write names it: ``P/define/<id>``,
``P/intermediate/<id>``, ``P/update/<id>/<frame>``, ``P/updates/<id>``, ``P/alive/<id>``, ``P/admin/<id>``, and the
application data ``P/state/<id>`` and ``P/error/<id>/<vehicle>``. zenoh's
access control (rules generated from the same policy by :mod:`rfm_server.acl`) lets an identity
send only on its own keys, and the server refuses a message whose ``client_id`` is not the key's
owner, so a writer can change only the frames its identity owns, whatever the message says.

This module is that table, written once: the roles, the actions each role may take, the keys
of each action, and the policy file that assigns roles. It imports no zenoh.

Roles
-----
``reader``
    Queries (transform, path, list, status, kinematics, access, sync, frame definitions) and
    subscriptions (frame events, its own acknowledgements and refusals, liveliness), and receives
    the application data with recovery: vehicle states ``P/state/*`` and errors ``P/error/*/*``
    through zenoh.ext's advanced subscriber (its subscriptions and recovery queries on the
    verbatim ``@adv`` keys below them, the publishers' liveliness, its own ``@adv/sub`` token).
``monitor``
    A reader that also reports errors under its own identity (action ``report``): error reports
    on ``P/error/<id>/<vehicle>``. It owns no frames, defines nothing and publishes no states.
``writer``
    A reader that also defines, updates and removes its own frames, asks for intermediate frames
    and holds its own liveliness token ``P/alive/<id>`` (action ``write``), and publishes its
    vehicle's states on ``P/state/<id>`` (action ``publish``). It reports no errors.
``operator``
    A writer that also sends administration requests on ``P/admin/<id>`` (removal of stale
    frames whatever their owner).
``server``
    The RFM server: declares the queryables, publishes frame events, acknowledgements and
    refusals, holds ``P/server/<server_id>``.

Actions ``publish`` (states) and ``report`` (errors) (:data:`APP_KEYS`): puts on
``P/state/<id>``, respectively ``P/error/<id>/*``, and zenoh.ext's advanced publisher's own keys
below them: the heartbeat puts, the cache's queryable
and the publisher's token on ``.../@adv/pub/**``, the cache's replies (which carry the samples'
keys). ``**`` never matches a verbatim ``@adv`` chunk, so these keys are listed as such. The
rules are those zenoh 1.10 was seen to need (docs/security.md, "zenoh facts").

Policy file (TOML)::

    [roles]
    rfm-server = "server"
    vehicle-leo = "writer"
    display = "reader"
    monitor = "monitor"
    ops = "operator"
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from rfm_server.frames import errors

__all__ = [
    "ROLES",
    "ROLE_ACTIONS",
    "APP_KEYS",
    "APP_ACTIONS",
    "REQUEST_ACTIONS",
    "READ_QUERIES",
    "IDENTITY_PATTERN",
    "ZENOH_MESSAGES",
    "Policy",
    "ingress_rules",
]

ROLES = ("reader", "monitor", "writer", "operator", "server")
#: the actions each role may take: ``read``; ``publish``: states ``P/state/<id>`` (writers);
#: ``report``: error reports ``P/error/<id>/*`` (monitors); ``write``: own frames; ``admin``; ``serve``
ROLE_ACTIONS: Mapping[str, frozenset[str]] = {
    "reader": frozenset({"read"}),
    "monitor": frozenset({"read", "report"}),
    "writer": frozenset({"read", "publish", "write"}),
    "operator": frozenset({"read", "publish", "write", "admin"}),
    "server": frozenset({"read", "publish", "report", "write", "admin", "serve"}),
}
#: the application keys each publishing action sends on (:data:`APP_KEYS` by index)
APP_ACTIONS = ("publish", "report")
#: the read-only query kinds, each served on ``P/<kind>``
READ_QUERIES = ("transform", "path", "list", "status", "kinematics", "access", "sync")
#: the action of each request kind (writes are served on ``P/<kind>/<client_id>``)
REQUEST_ACTIONS: Mapping[str, str] = {**{k: "read" for k in READ_QUERIES},
                                      "define": "write", "intermediate": "write", "update": "write",
                                      "admin": "admin"}
#: an identity is one key chunk: the characters of a client id but ``:`` (zenoh's usrpwd dictionary
#: splits each ``identity:password`` line at its first ``:``, so an identity with one would set another
#: identity's password; client ids in general may hold ``:``)
IDENTITY_PATTERN = r"[A-Za-z0-9_.-]{1,128}"
#: every message kind of zenoh's access control (zenoh 1.x ``access_control.rules[].messages``)
ZENOH_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                  "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


def ingress_rules(role: str, identity: str, prefix: str = "rfm") -> list[tuple[tuple[str, ...], tuple[str, ...]]]:
    """The messages ``identity`` with ``role`` may send, as ``(zenoh message kinds, key expressions)``
    pairs: what zenoh's access control allows on ingress from that identity's links.

    Parameters
    ----------
    role : str
        One of :data:`ROLES`.
    identity : str
        The authenticated identity (user name or certificate common name), one key chunk.
    prefix : str
        The key prefix ``P`` of the RFM network.

    Returns
    -------
    list of (tuple of str, tuple of str)
        Message kinds (:data:`ZENOH_MESSAGES`) and the key expressions they are allowed on.

    Raises
    ------
    InvalidDefinitionError
        An unknown role (field ``role``) or an identity that is not one key chunk (``identity``).
    """
    _check_role(role, "role")
    _check_identity(identity, "identity")
    p = prefix.rstrip("/")
    actions = ROLE_ACTIONS[role]
    if "serve" in actions:  # P/** holds no verbatim @adv chunk: the application keys' recovery added
        return [(ZENOH_MESSAGES, (f"{p}/**",)), *_app_read_rules(p), *_publish_rules(p, identity, APP_KEYS)]
    rules: list[tuple[tuple[str, ...], tuple[str, ...]]] = [
        (("query",), tuple(f"{p}/{k}" for k in READ_QUERIES) + (f"{p}/frames/**",)),
        (("declare_subscriber",), (f"{p}/frames/**", f"{p}/refused/{identity}", f"{p}/ack/{identity}",
                                   # a direct mirror's: the owners' updates, frame by frame and their
                                   # batches, and the marker telling the server one follows
                                   f"{p}/update/*/*/**", f"{p}/updates/*", f"{p}/direct")),
        # the servers' tokens: the primary's (server, term) and the standbys' (a client that saw
        # a standby waits for its takeover instead of failing at once)
        (("declare_liveliness_subscriber", "liveliness_query"),
         (f"{p}/alive/**", f"{p}/server/**", f"{p}/term/**", f"{p}/standby/**")),
        *_app_read_rules(p),
    ]
    mine = tuple(k for k, a in zip(APP_KEYS, APP_ACTIONS) if a in actions)
    if mine:
        rules += _publish_rules(p, identity, mine)
    if "write" in actions:
        rules += [
            # */**: at least one frame chunk (``**`` alone matches zero chunks, so P/update/<id> itself);
            # P/updates/<id>: its batches of updates (many frames in one message)
            (("put",), (f"{p}/update/{identity}/*/**", f"{p}/updates/{identity}")),
            (("query",), (f"{p}/define/{identity}", f"{p}/intermediate/{identity}")),
            (("liveliness_token",), (f"{p}/alive/{identity}",)),
        ]
    if "admin" in actions:
        rules.append((("query",), (f"{p}/admin/{identity}",)))
    return rules


#: the application keys below ``P``, each as (what subscribers subscribe to, the keys identity
#: ``{id}`` publishes on): vehicle states ``P/state/<id>`` (action ``publish``), a monitor's errors
#: ``P/error/<id>/<vehicle>`` (action ``report``; :data:`APP_ACTIONS`)
APP_KEYS = (("state/*", "state/{id}"), ("error/*/*", "error/{id}/*"))


def _app_read_rules(p: str) -> list[tuple[tuple[str, ...], tuple[str, ...]]]:
    """Receiving states and errors with zenoh.ext's advanced subscriber (history of late
    publishers, heartbeat-based recovery): the subscriptions, the recovery queries and
    liveliness under the verbatim ``@adv`` chunk (which ``**`` never matches), and the
    subscriber's own ``@adv/sub`` token."""
    subs = [f"{p}/{s}" for s, _ in APP_KEYS]
    return [
        (("declare_subscriber",), (*subs, *(f"{k}/@adv/pub/**" for k in subs))),
        (("query",), tuple(f"{k}/@adv/**" for k in subs)),
        (("declare_liveliness_subscriber",), tuple(f"{k}/@adv/pub/**" for k in subs)),
        (("liveliness_token",), tuple(f"{k}/@adv/sub/**" for k in subs)),
    ]


def _publish_rules(p: str, identity: str, app_keys: tuple[tuple[str, str], ...]
                   ) -> list[tuple[tuple[str, ...], tuple[str, ...]]]:
    """Publishing on ``app_keys`` (states, errors: :data:`APP_KEYS`) under ``identity`` with
    zenoh.ext's advanced publisher: the puts and the heartbeat, the cache's queryable and the
    publisher's ``@adv/pub`` token, and the cache's replies (which carry the samples' own keys)."""
    own = tuple(f"{p}/{k.format(id=identity)}" for _, k in app_keys)
    adv = tuple(f"{k}/@adv/pub/**" for k in own)
    return [
        (("put",), (*own, *adv)),
        (("declare_queryable", "liveliness_token"), adv),
        (("reply",), own),
    ]


def _check_role(role: Any, field: str) -> str:
    if not isinstance(role, str):
        key, value = field, role
        while isinstance(value, Mapping) and value:  # a dotted key: roles.vehicle.leo = "writer"
            k, value = next(iter(value.items()))
            key = f"{key}.{k}"
        if isinstance(role, Mapping):
            ident = key.removeprefix("roles.")
            why = (f"a table, not a role: TOML reads the dotted key {ident} as nested tables; quote an identity "
                   f"with a '.' (\"{ident}\" = ...)")
        else:
            why = f"not a role string (TOML type {type(role).__name__})"
        raise errors.InvalidDefinitionError(f"{field} is {why}; the roles are {', '.join(ROLES)}", field)
    if role not in ROLE_ACTIONS:
        raise errors.InvalidDefinitionError(f"unknown role {role!r}; the roles are {', '.join(ROLES)}", field)
    return role


def _check_identity(identity: Any, field: str) -> str:
    if isinstance(identity, str) and ":" in identity:
        raise errors.InvalidDefinitionError(
            f"identity {identity!r} contains ':', which zenoh's usrpwd dictionary file takes as the end of the user "
            "name (an 'identity:password' line would set the password of another identity): use 1-128 of "
            "A-Z a-z 0-9 _ . -", field)
    if not isinstance(identity, str) or not re.fullmatch(IDENTITY_PATTERN, identity):
        raise errors.InvalidDefinitionError(
            f"identity {identity!r} is not one key chunk: use 1-128 of A-Z a-z 0-9 _ . -", field)
    return identity


@dataclass(frozen=True)
class Policy:
    """The roles of a deployment's identities (see the module docstring for the file format).

    Attributes
    ----------
    roles : Mapping[str, str]
        Identity -> role.
    source : str or None
        Where the policy was read from (for messages), None when built in code.
    """

    roles: Mapping[str, str]
    source: str | None = None

    def __post_init__(self) -> None:
        for identity, role in self.roles.items():
            _check_identity(identity, f"roles.{identity}")
            _check_role(role, f"roles.{identity}")
        if "server" not in self.roles.values():
            raise errors.InvalidDefinitionError(
                f"{self.source or 'the policy'}: no identity has role 'server' (the RFM server's own login)", "roles")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str | None = None) -> "Policy":
        """A policy from the decoded file: a map with one key ``roles``, identity -> role.

        Raises
        ------
        InvalidDefinitionError
            Another top-level key, a missing or empty ``roles`` table, an unknown role, an
            identity that is not one key chunk, or no identity with role ``server``.
        """
        where = source or "the policy"
        extra = sorted(set(data) - {"roles"})
        if extra:
            raise errors.InvalidDefinitionError(f"{where}: unknown key(s) {extra}; the file has one table [roles]",
                                                extra[0])
        roles = data.get("roles")
        if not isinstance(roles, Mapping) or not roles:
            raise errors.InvalidDefinitionError(f"{where}: a [roles] table of identity = role lines is required",
                                                "roles")
        return cls(dict(roles), source)

    @classmethod
    def load(cls, path: str | Path) -> "Policy":
        """Read a policy file (TOML).

        Raises
        ------
        OSError
            The file cannot be read.
        InvalidDefinitionError
            The file is not TOML (field ``roles``) or does not follow :meth:`from_dict`.
        """
        text = Path(path).read_text(encoding="utf-8")
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise errors.InvalidDefinitionError(f"{path}: not TOML: {exc}", "roles") from None
        return cls.from_dict(data, str(path))

    def role(self, identity: str) -> str | None:
        """The role of ``identity``, None when the policy does not name it (it may do nothing)."""
        return self.roles.get(identity)

    def allows(self, identity: str, action: str) -> bool:
        """Whether ``identity`` may take ``action`` (one of :data:`ROLE_ACTIONS`' values)."""
        role = self.roles.get(identity)
        return role is not None and action in ROLE_ACTIONS[role]

    def identities(self, role: str) -> list[str]:
        """The identities with ``role``, sorted."""
        return sorted(i for i, r in self.roles.items() if r == role)
