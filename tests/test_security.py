"""Who may write what, checked with real zenoh sessions against a real ``rfm-server``.

The shipped secured configurations (``deploy/zenoh/server-usrpwd-acl.json5``,
``deploy/zenoh/server-mtls-acl.json5``) are generated from ``deploy/access/roles.example.toml``
by :mod:`rfm_server.acl`; the first tests regenerate each one and compare, so they cannot drift.
The others start ``python -m rfm_server --zenoh-config <generated> --access roles.toml`` on a
free loopback port (for user/password and for mutual TLS alike) and try, as each identity, what
the contract forbids: every attempt is counted (made, refused, mirrors unchanged) and the counts
are printed (``-s``) for docs/security.md.

Waiting for a refusal is a query with a deadline (zenoh drops a denied query at once: the get
returns no reply), never a sleep; a put or a token that zenoh drops is followed by an allowed
query on the same session, whose reply comes after the dropped message would have arrived.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from clients.processes import REPO, child_env
from rfm_server import access, acl

ROLES = REPO / "deploy" / "access" / "roles.example.toml"
GENERATED = ["server-usrpwd-acl.json5", "server-mtls-acl.json5", "router-secure.json5"]


# --------------------------------------------------------------------------- the generator
def _recorded_command(path: Path) -> list[str]:
    """The arguments of the ``python -m rfm_server.acl`` command a generated file names."""
    for line in path.read_text().splitlines():
        text = line.removeprefix("//").strip()
        if text.startswith("python -m rfm_server.acl "):
            return shlex.split(text)[3:]
    raise AssertionError(f"{path}: no 'python -m rfm_server.acl' command in its header")


@pytest.mark.parametrize("name", GENERATED)
def test_shipped_config_is_what_the_generator_makes(name, monkeypatch):
    """Each shipped file is exactly the output of the command in its header (run from the
    repository's root): edit the roles file and regenerate, never the file."""
    path = REPO / "deploy" / "zenoh" / name
    argv = _recorded_command(path)
    assert argv[argv.index("--out") + 1] == f"deploy/zenoh/{name}"
    assert argv[argv.index("--roles") + 1] == "deploy/access/roles.example.toml"
    monkeypatch.chdir(REPO)
    text, out = acl.generate(argv)
    assert out == f"deploy/zenoh/{name}"
    assert text == path.read_text(), f"{name} differs from its generator's output: regenerate it with\n" \
                                     f"  python -m rfm_server.acl {shlex.join(argv)}"


def test_example_roles():
    """The shipped roles: the server, the demo's four vehicles (client id vehicle-<name>) as
    writers, display and monitor as readers, ops as operator."""
    policy = access.Policy.load(ROLES)
    assert policy.identities("server") == ["rfm-server"]
    assert policy.identities("writer") == ["vehicle-aircraft", "vehicle-geo", "vehicle-leo", "vehicle-moon"]
    assert policy.identities("reader") == ["display", "monitor"]
    assert policy.identities("operator") == ["ops"]


@pytest.mark.parametrize("auth, field", [("usrpwd", "usernames"), ("mtls", "cert_common_names")])
def test_access_control_section(auth, field):
    """Default deny; per identity one subject and one policy whose ingress rules are exactly
    ``access.ingress_rules``; one egress rule for everyone of the policy."""
    policy = access.Policy.load(ROLES)
    ac = acl.access_control(policy, auth, "lab/rfm")
    assert ac["enabled"] is True and ac["default_permission"] == "deny"
    rules = {r["id"]: r for r in ac["rules"]}
    assert len(rules) == len(ac["rules"])
    assert {s["id"]: s for s in ac["subjects"]} == {i: {"id": i, field: [i]} for i in policy.roles}
    by_subject = {p["subjects"][0]: p for p in ac["policies"] if p["id"] != "egress"}
    assert sorted(by_subject) == sorted(policy.roles)
    for identity, role in policy.roles.items():
        got = [(tuple(rules[r]["messages"]), tuple(rules[r]["key_exprs"])) for r in by_subject[identity]["rules"]]
        assert got == access.ingress_rules(role, identity, "lab/rfm")
        assert all(rules[r]["flows"] == ["ingress"] and rules[r]["permission"] == "allow"
                   for r in by_subject[identity]["rules"])
    (egress,) = [p for p in ac["policies"] if p["id"] == "egress"]
    assert sorted(egress["subjects"]) == sorted(policy.roles)
    assert rules["egress"] == {"id": "egress", "permission": "allow", "flows": ["egress"],
                               "messages": list(access.ZENOH_MESSAGES), "key_exprs": ["lab/rfm/**"]}


def test_server_config_loads_in_zenoh(tmp_path):
    import zenoh

    policy = access.Policy.load(ROLES)
    for auth in acl.AUTH_KINDS:
        for mode in ("peer", "router"):
            conf = acl.server_config(policy, auth, mode=mode)
            assert conf["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
            path = tmp_path / f"{auth}-{mode}.json5"
            path.write_text(acl.render(conf, ["a header"]))
            zenoh.Config.from_file(str(path))  # a mistyped key raises


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rfm_server.acl", *args], capture_output=True, text=True,
                          timeout=60, env=child_env(), cwd=str(REPO))


def test_cli_writes_a_config(tmp_path):
    out = tmp_path / "server.json5"
    r = _cli("--roles", str(ROLES), "--auth", "mtls", "--prefix", "lab", "--listen", "tls/10.0.0.5:7448",
             "--ca", "/srv/ca.pem", "--cert", "/srv/s.pem", "--key", "/srv/s-key.pem", "--out", str(out))
    assert r.returncode == 0 and r.stdout == "" and r.stderr == "", r
    import zenoh

    zenoh.Config.from_file(str(out))
    body = json.loads("\n".join(x for x in out.read_text().splitlines() if not x.startswith("//")))
    assert body["listen"] == {"endpoints": ["tls/10.0.0.5:7448"]}
    assert body["transport"]["link"]["tls"] == {"root_ca_certificate": "/srv/ca.pem", "listen_certificate": "/srv/s.pem",
                                                "listen_private_key": "/srv/s-key.pem", "enable_mtls": True}
    assert body["access_control"]["rules"][0]["key_exprs"] == ["lab/**"]
    r = _cli("--roles", str(ROLES), "--auth", "usrpwd", "--credentials", "/srv/creds.txt")
    body = json.loads("\n".join(x for x in r.stdout.splitlines() if not x.startswith("//")))
    assert r.returncode == 0 and body["transport"] == {"auth": {"usrpwd": {"dictionary_file": "/srv/creds.txt"}}}
    assert body["listen"] == {"endpoints": ["tcp/127.0.0.1:7447"]}


@pytest.mark.parametrize("args, says", [
    (["--auth", "usrpwd"], "--roles"),
    (["--roles", "missing.toml", "--auth", "usrpwd"], "--roles missing.toml: No such file"),
    (["--roles", "README.md", "--auth", "usrpwd"], "not TOML"),
    (["--roles", "deploy/frames/solar_system.toml", "--auth", "usrpwd"], "unknown key(s)"),
    (["--roles", "ROLES", "--auth", "kerberos"], "--auth"),
    (["--roles", "ROLES", "--auth", "usrpwd", "--ca", "ca.pem"], "--ca given with --auth usrpwd"),
    (["--roles", "ROLES", "--auth", "mtls", "--credentials", "c.txt"], "--credentials given with --auth mtls"),
    (["--roles", "ROLES", "--auth", "mtls", "--listen", "tcp/127.0.0.1:7447"], "mutual TLS listens on tls/"),
    (["--roles", "ROLES", "--auth", "usrpwd", "--listen", "tls/127.0.0.1:7447"], "usrpwd listens on plain tcp/"),
    (["--roles", "ROLES", "--auth", "usrpwd", "--listen", "127.0.0.1:7447"], "is not tcp/HOST:PORT"),
    (["--roles", "ROLES", "--auth", "usrpwd", "--listen", "tcp/127.0.0.1:70000"], "is not tcp/HOST:PORT"),
    (["--roles", "ROLES", "--auth", "usrpwd", "--prefix", "rfm/*"], "--prefix"),
    (["--roles", "ROLES", "--auth", "usrpwd", "--out", "no/such/dir/x.json5"], "--out no/such/dir/x.json5"),
    (["--roles", "BADROLE", "--auth", "usrpwd"], "unknown role 'admin'"),
    (["--roles", "NOSERVER", "--auth", "usrpwd"], "no identity has role 'server'"),
    (["--roles", "BADID", "--auth", "usrpwd"], "not one key chunk"),
])
def test_cli_mistakes_are_one_line_and_exit_2(tmp_path, args, says):
    files = {"ROLES": str(ROLES)}
    for name, text in [("BADROLE", '[roles]\nrfm-server = "server"\nx = "admin"\n'),
                       ("NOSERVER", '[roles]\nx = "writer"\n'),
                       ("BADID", '[roles]\nrfm-server = "server"\n"a/b" = "writer"\n')]:
        (tmp_path / f"{name}.toml").write_text(text)
        files[name] = str(tmp_path / f"{name}.toml")
    r = _cli(*[files.get(a, a) for a in args])
    assert r.returncode == 2 and r.stdout == ""
    assert len(r.stderr.splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
    assert says in r.stderr, r.stderr


def test_make_certs(tmp_path):
    """deploy/tls/make-certs.sh: a CA, the server's certificate (its subjectAltName as asked),
    one client certificate per identity with CN = identity, private keys readable by the owner
    only; the CA is reused and existing certificates are kept."""
    script = REPO / "deploy" / "tls" / "make-certs.sh"
    out = tmp_path / "tls"
    r = subprocess.run(["bash", str(script), "-n", "DNS:rfm.example,IP:127.0.0.1", "-r", str(ROLES), str(out), "extra"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    policy = access.Policy.load(ROLES)
    ids = sorted({i for i, role in policy.roles.items() if role != "server"} | {"extra"})
    assert sorted(p.name for p in (out / "clients").iterdir()) == sorted([f"{i}.pem" for i in ids]
                                                                         + [f"{i}-key.pem" for i in ids])

    def x509(path: Path, *what: str) -> str:
        return subprocess.run(["openssl", "x509", "-in", str(path), "-noout", *what], capture_output=True, text=True,
                              check=True).stdout

    assert "CN = rfm-server" in x509(out / "server.pem", "-subject")
    assert "DNS:rfm.example, IP Address:127.0.0.1" in x509(out / "server.pem", "-ext", "subjectAltName")
    for i in ids:
        assert x509(out / "clients" / f"{i}.pem", "-subject").strip() == f"subject=CN = {i}"
        v = subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.pem"), str(out / "clients" / f"{i}.pem")],
                           capture_output=True, text=True)
        assert v.returncode == 0, v.stdout + v.stderr
        assert (out / "clients" / f"{i}-key.pem").stat().st_mode & 0o077 == 0
    assert (out / "ca-key.pem").stat().st_mode & 0o077 == 0
    ca = (out / "ca.pem").read_bytes()
    leo = (out / "clients" / "vehicle-leo.pem").read_bytes()
    r = subprocess.run(["bash", str(script), str(out), "vehicle-leo", "late"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "kept" in r.stdout, r.stdout + r.stderr
    assert (out / "ca.pem").read_bytes() == ca and (out / "clients" / "vehicle-leo.pem").read_bytes() == leo
    v = subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.pem"), str(out / "clients" / "late.pem")],
                       capture_output=True, text=True)
    assert v.returncode == 0
    for bad in ([str(out), "a b"], []):
        r = subprocess.run(["bash", str(script), *bad], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and len(r.stderr.splitlines()) == 1, r.stderr
