"""zenoh access control generated from an RFM access policy: who may send what, enforced by zenoh.

:mod:`rfm_server.access` says which role each identity has and which keys each role may send
on (:func:`~rfm_server.access.ingress_rules`). This module turns a
:class:`~rfm_server.access.Policy` into zenoh's ``access_control`` section and into a whole
server configuration, so that the rules zenoh enforces and the rules the server checks come
from one table:

- ``default_permission: "deny"``: an identity the policy does not name, or a message no rule
  allows, is dropped by zenoh before the server sees it;
- per identity one *subject* (its user name for ``usrpwd``, its certificate's common name for
  mutual TLS) and one *policy* whose rules are exactly that identity's ingress rules (the
  messages it may send, on the keys it may send them on: its own ``P/update/<id>/**``,
  ``P/define/<id>``, ``P/alive/<id>`` ...);
- egress (what the server's zenoh sends to an identity): every message kind on ``P/**`` (and on
  the ``@adv`` recovery keys of the vehicle states and errors, which ``**`` does not match) for
  every identity of the policy. Integrity is protected, confidentiality is not: any authenticated
  identity may read everything under ``P``.

The server is a zenoh peer listening on one endpoint, scouting off (no multicast, no gossip), with
either ``usrpwd`` authentication (a dictionary file of ``user:password`` lines) or mutual TLS
(``enable_mtls``: every client presents a certificate signed by the CA; its common name is the
identity). See ``docs/security.md``.

Command line::

    python -m rfm_server.acl --roles deploy/access/roles.example.toml --auth usrpwd \\
        --out deploy/zenoh/server-usrpwd-acl.json5

Every mistake is one line naming it and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import sys
import textwrap
from pathlib import Path
from typing import Any, NoReturn, Sequence

from rfm_server import access
from rfm_server.frames import errors

__all__ = [
    "AUTH_KINDS",
    "DEFAULT_CREDENTIALS",
    "DEFAULT_TLS",
    "DEFAULT_LISTEN",
    "access_control",
    "egress_key_exprs",
    "server_config",
    "render",
    "build_parser",
    "generate",
    "main",
]

#: the authentication kinds a generated configuration uses
AUTH_KINDS = ("usrpwd", "mtls")
#: the dictionary file of ``user:password`` lines (usrpwd)
DEFAULT_CREDENTIALS = "/etc/rfm/credentials.txt"
#: the CA, the server's certificate and its private key (mutual TLS; ``deploy/tls/make-certs.sh``)
DEFAULT_TLS = {"ca": "/etc/rfm/tls/ca.pem", "cert": "/etc/rfm/tls/server.pem", "key": "/etc/rfm/tls/server-key.pem"}
#: where the server listens by default (loopback: choose the interface the clients reach)
DEFAULT_LISTEN = {"usrpwd": "tcp/127.0.0.1:7447", "mtls": "tls/127.0.0.1:7447"}
_ENDPOINT = re.compile(r"(tcp|tls)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):([0-9]{1,5})")


def _subject_field(auth: str) -> str:
    if auth not in AUTH_KINDS:
        raise errors.InvalidDefinitionError(f"unknown authentication {auth!r}; use one of {', '.join(AUTH_KINDS)}",
                                            "auth")
    return "usernames" if auth == "usrpwd" else "cert_common_names"


def access_control(policy: access.Policy, auth: str, prefix: str = "rfm") -> dict[str, Any]:
    """zenoh's ``access_control`` section for ``policy``.

    Parameters
    ----------
    policy : rfm_server.access.Policy
        The identities and their roles.
    auth : ``"usrpwd"`` or ``"mtls"``
        How identities are authenticated: subjects by ``usernames`` or by ``cert_common_names``.
    prefix : str
        The key prefix ``P`` of the RFM network.

    Returns
    -------
    dict
        ``{"enabled": true, "default_permission": "deny", "rules": [...], "subjects": [...],
        "policies": [...]}``: per identity (sorted) one subject and one policy of ingress rules,
        ``access.ingress_rules(role, identity, prefix)`` one zenoh rule each; one egress rule
        (every message kind on :func:`egress_key_exprs`: ``P/**`` and the ``@adv`` recovery keys
        of states and errors) for all of them.

    Raises
    ------
    InvalidDefinitionError
        An unknown ``auth`` (field ``auth``) or a prefix that is not a key expression (``prefix``).
    """
    field = _subject_field(auth)
    p = _check_prefix(prefix)
    identities = sorted(policy.roles)
    rules: list[dict[str, Any]] = [
        {"id": "egress", "permission": "allow", "flows": ["egress"], "messages": list(access.ZENOH_MESSAGES),
         "key_exprs": egress_key_exprs(p)},
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for identity in identities:
        role = policy.roles[identity]
        ids = []
        for n, (messages, key_exprs) in enumerate(access.ingress_rules(role, identity, p)):
            rule_id = f"{identity}:{n}"
            ids.append(rule_id)
            rules.append({"id": rule_id, "permission": "allow", "flows": ["ingress"], "messages": list(messages),
                          "key_exprs": list(key_exprs)})
        subjects.append({"id": identity, field: [identity]})
        policies.append({"id": f"{identity} ({role})", "rules": ids, "subjects": [identity]})
    policies.append({"id": "egress", "rules": ["egress"], "subjects": identities})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def egress_key_exprs(prefix: str = "rfm") -> list[str]:
    """What every identity of a policy may receive: ``P/**`` and, since ``**`` never matches the
    verbatim ``@adv`` chunk, the advanced publishers' and subscribers' recovery keys of the
    application keys (``P/state/*/@adv/**``, ``P/error/*/*/@adv/**``; :data:`access.APP_KEYS`)."""
    p = prefix.rstrip("/")
    return [f"{p}/**", *(f"{p}/{sub}/@adv/**" for sub, _ in access.APP_KEYS)]


def server_config(policy: access.Policy, auth: str, prefix: str = "rfm", listen: str | None = None,
                  mode: str = "peer", credentials: str = DEFAULT_CREDENTIALS, ca: str = DEFAULT_TLS["ca"],
                  cert: str = DEFAULT_TLS["cert"], key: str = DEFAULT_TLS["key"]) -> dict[str, Any]:
    """The whole zenoh configuration of an RFM server enforcing ``policy``.

    Parameters
    ----------
    policy, auth, prefix
        As :func:`access_control`.
    listen : str, optional
        The one endpoint the server listens on: ``tcp/HOST:PORT`` for usrpwd, ``tls/HOST:PORT``
        for mutual TLS (default :data:`DEFAULT_LISTEN`, loopback).
    mode : ``"peer"`` or ``"router"``
        The server's zenoh mode (peer: clients connect to it; router: the server routes for
        several hosts).
    credentials : str
        usrpwd: the dictionary file (``user:password`` lines, one per identity).
    ca, cert, key : str
        mutual TLS: the CA certificate that signs every client's certificate, the server's
        certificate and its private key (PEM files).

    Returns
    -------
    dict
        A zenoh configuration (JSON-able): mode, listen, no connect, scouting off, the auth
        section, ``access_control``.

    Raises
    ------
    InvalidDefinitionError
        An unknown ``auth`` or ``mode``, or an endpoint that is not ``tcp/HOST:PORT`` (usrpwd)
        or ``tls/HOST:PORT`` (mtls) (field ``listen``).
    """
    _subject_field(auth)
    if mode not in ("peer", "router"):
        raise errors.InvalidDefinitionError(f"unknown mode {mode!r}; use peer or router", "mode")
    endpoint = listen or DEFAULT_LISTEN[auth]
    m = _ENDPOINT.fullmatch(endpoint)
    want = "tcp" if auth == "usrpwd" else "tls"
    if m is None or not 0 < int(m.group(3)) < 65536:
        raise errors.InvalidDefinitionError(f"endpoint {endpoint!r} is not {want}/HOST:PORT", "listen")
    if m.group(1) != want:
        why = ("usrpwd listens on plain tcp/ (for TLS use --auth mtls)" if auth == "usrpwd"
               else "mutual TLS listens on tls/")
        raise errors.InvalidDefinitionError(f"endpoint {endpoint!r}: {why}", "listen")
    conf: dict[str, Any] = {
        "mode": mode,
        "listen": {"endpoints": [endpoint]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    if auth == "usrpwd":
        conf["transport"] = {"auth": {"usrpwd": {"dictionary_file": credentials}}}
    else:
        conf["transport"] = {"link": {"tls": {"root_ca_certificate": ca, "listen_certificate": cert,
                                              "listen_private_key": key, "enable_mtls": True}}}
    conf["access_control"] = access_control(policy, auth, prefix)
    return conf


def render(conf: dict[str, Any], header: Sequence[str] = ()) -> str:
    """``conf`` as a JSON5 file: ``header`` as ``//`` comment lines, then JSON (valid JSON5),
    one line per object that fits in :data:`_WIDTH` characters."""
    lines = [f"// {h}".rstrip() for h in header]
    return "\n".join(lines + [_dump(conf, 0)]) + "\n"


_WIDTH = 110


def _dump(obj: Any, indent: int, lead: int = 0) -> str:
    """``obj`` as JSON whose first line starts ``lead`` characters after the ``indent``."""
    flat = json.dumps(obj)
    if not isinstance(obj, (dict, list)) or indent + lead + len(flat) <= _WIDTH:
        return flat
    pad = " " * (indent + 2)
    if isinstance(obj, list):
        if all(not isinstance(x, (dict, list)) for x in obj):  # scalars: wrapped, several a line
            rows, row = [], ""
            for x in map(json.dumps, obj):
                if row and len(pad) + len(row) + len(x) + 2 > _WIDTH:
                    rows.append(row)
                    row = ""
                row = f"{row} {x}," if row else f"{x},"
            rows.append(row)
            body = [pad + r.rstrip(",") if i == len(rows) - 1 else pad + r for i, r in enumerate(rows)]
        else:
            body = [pad + _dump(x, indent + 2) + ("," if i < len(obj) - 1 else "") for i, x in enumerate(obj)]
        return "[\n" + "\n".join(body) + "\n" + " " * indent + "]"
    items = list(obj.items())
    body = [f"{pad}{json.dumps(k)}: {_dump(v, indent + 2, len(json.dumps(k)) + 2)}"
            + ("," if i < len(items) - 1 else "") for i, (k, v) in enumerate(items)]
    return "{\n" + "\n".join(body) + "\n" + " " * indent + "}"


def _check_prefix(prefix: str) -> str:
    p = prefix.rstrip("/") if isinstance(prefix, str) else ""
    if not p or any(c in p for c in "*$?#") or "//" in p or p.startswith("/"):
        raise errors.InvalidDefinitionError(f"prefix {prefix!r} is not a key expression without wildcards",
                                            "prefix")
    return p


class _Parser(argparse.ArgumentParser):
    """An argument parser whose refusal is one line (no usage block), exit code 2."""

    def error(self, message: str) -> NoReturn:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``python -m rfm_server.acl`` command line."""
    p = _Parser(prog="python -m rfm_server.acl",
                description="Write the zenoh configuration of an RFM server whose access control follows a "
                            "roles file (rfm_server.access): default deny, each identity sending only on its "
                            "own keys, everyone authenticated reading everything.")
    p.add_argument("--roles", required=True, metavar="FILE.toml", help="the policy file: [roles] identity = role")
    p.add_argument("--auth", required=True, choices=AUTH_KINDS,
                   help="usrpwd: identities are zenoh user names; mtls: common names of client certificates")
    p.add_argument("--prefix", default="rfm", help="key prefix of the RFM network (default: rfm)")
    p.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help=f"the endpoint to listen on (default: {DEFAULT_LISTEN['usrpwd']} for usrpwd, "
                        f"{DEFAULT_LISTEN['mtls']} for mtls)")
    p.add_argument("--mode", default="peer", choices=("peer", "router"), help="zenoh mode (default: peer)")
    p.add_argument("--credentials", default=None, metavar="PATH",
                   help=f"usrpwd: the user:password dictionary file (default: {DEFAULT_CREDENTIALS})")
    for name, what in (("ca", "the CA certificate"), ("cert", "the server's certificate"),
                       ("key", "the server's private key")):
        p.add_argument(f"--{name}", default=None, metavar="PATH",
                       help=f"mtls: {what} (default: {DEFAULT_TLS[name]})")
    p.add_argument("--out", default=None, metavar="FILE", help="write here (default: standard output)")
    return p


def generate(argv: Sequence[str]) -> tuple[str, str | None]:
    """The configuration file the command line ``argv`` asks for, and where to write it.

    Returns
    -------
    (str, str or None)
        The file's text (a header naming the command that made it, then the configuration) and
        the ``--out`` path (None: standard output).

    Raises
    ------
    SystemExit
        Code 2 after one line on stderr naming the mistake.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    tls_given = [f"--{n}" for n in ("ca", "cert", "key") if getattr(args, n) is not None]
    if args.auth == "usrpwd" and tls_given:
        parser.error(f"{', '.join(tls_given)} given with --auth usrpwd (certificates are for --auth mtls)")
    if args.auth == "mtls" and args.credentials is not None:
        parser.error("--credentials given with --auth mtls (a dictionary file is for --auth usrpwd)")
    try:
        policy = access.Policy.load(args.roles)
    except OSError as exc:
        parser.error(f"--roles {args.roles}: {exc.strerror or exc}")
    except UnicodeDecodeError:
        parser.error(f"--roles {args.roles}: not a UTF-8 text file")
    except errors.FrameError as exc:
        parser.error(f"--roles: {exc.message}")
    paths = {n: getattr(args, n) or DEFAULT_TLS[n] for n in ("ca", "cert", "key")}
    credentials = args.credentials or DEFAULT_CREDENTIALS
    try:
        conf = server_config(policy, args.auth, args.prefix, args.listen, args.mode, credentials=credentials,
                             **paths)
    except errors.FrameError as exc:
        parser.error(f"--{exc.field}: {exc.message}")
    roles = ", ".join(f"{i} ({policy.roles[i]})" for i in sorted(policy.roles))
    servers = ", ".join(policy.identities("server"))
    if args.auth == "usrpwd":
        how = textwrap.wrap(
            f"Passwords: {credentials}, one line identity:password per client identity (readable by the server "
            f"only). The RFM server is this listening zenoh instance and its session is local (not filtered): "
            f"give {servers} no password line; a client logged in as {servers} would be a superuser.", 100,
            break_on_hyphens=False)
    else:
        how = textwrap.wrap(f"Certificates: {paths['ca']} signs every client's certificate, whose common name is "
                            f"its identity (deploy/tls/make-certs.sh); the server's own certificate and key are "
                            f"{paths['cert']} and {paths['key']} (serverAuth only). The RFM server is this listening "
                            f"zenoh instance and its session is local (not filtered): issue no client certificate "
                            f"for {servers}; a client presenting one would be a superuser.", 100,
                            break_on_hyphens=False)
    how += textwrap.wrap(f"(The rules of {servers} matter only where the server's session connects to a separate "
                         "zenoh router running these rules.)", 100, break_on_hyphens=False)
    header = [
        f"RFM server, {args.mode}, {'user/password' if args.auth == 'usrpwd' else 'mutual TLS'} authentication, "
        f"access control from {args.roles}.",
        "Generated: do not edit; change the roles file and regenerate with",
        f"  {shlex.join(['python', '-m', 'rfm_server.acl', *argv])}",
        *textwrap.wrap(f"Identities: {roles}.", 100, subsequent_indent="  ", break_on_hyphens=False),
        *how,
        "Each identity sends only on its own keys (rfm_server.access.ingress_rules); every authenticated",
        "identity receives everything under the prefix. See docs/security.md.",
    ]
    return render(conf, header), args.out


def main(argv: Sequence[str] | None = None) -> int:
    """Write the server configuration; 0, or 2 with one line on stderr naming the mistake."""
    argv = list(sys.argv[1:] if argv is None else argv)
    text, out = generate(argv)
    if out is None:
        sys.stdout.write(text)
        return 0
    try:
        Path(out).write_text(text, encoding="utf-8")
    except OSError as exc:
        build_parser().error(f"--out {out}: {exc.strerror or exc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
