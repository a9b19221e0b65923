"""Who may write what, checked with real zenoh sessions against a real ``rfm-server``.

The shipped secured configurations (``deploy/zenoh/server-usrpwd-acl.json5``,
``deploy/zenoh/server-mtls-acl.json5``) are generated from ``deploy/access/roles.example.toml``
by :mod:`rfm_server.acl`; the first tests regenerate each one and compare, so they cannot drift.
The others start ``python -m rfm_server --zenoh-config <generated> --access roles.toml`` on a
free loopback port (for user/password and for mutual TLS alike) and try, as each identity, what
the contract forbids: every attempt is counted (made, refused, mirrors unchanged) and the counts
are printed (``-s``) for docs/security.md. The embedded default (no authentication) is checked
for what it promises: a second session cannot write as a live client id.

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
    import zenoh

    zenoh.Config.from_file(str(path))  # a mistyped key raises


def test_example_roles():
    """The shipped roles: the server, the vehicles of ``rfm demo`` (client id vehicle-<name>, the
    optional aircraft included) and one started by hand as writers, the display as reader, the
    monitor as monitor, ops as operator."""
    from clients.programs.demo import OPTIONAL_VEHICLES, VEHICLES

    policy = access.Policy.load(ROLES)
    assert policy.identities("server") == ["rfm-server"]
    demo = {f"vehicle-{name}" for name, _ in VEHICLES + OPTIONAL_VEHICLES}
    assert set(policy.identities("writer")) == demo | {"vehicle-leo"}
    assert policy.identities("reader") == ["display"]
    assert policy.identities("monitor") == ["monitor"]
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
                               "messages": list(access.ZENOH_MESSAGES),
                               "key_exprs": ["lab/rfm/**", "lab/rfm/state/*/@adv/**", "lab/rfm/error/*/*/@adv/**"]}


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
    assert body["access_control"]["rules"][0]["key_exprs"] == ["lab/**", "lab/state/*/@adv/**",
                                                               "lab/error/*/*/@adv/**"]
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
    (["--roles", "COLON", "--auth", "usrpwd"], "identity 'ops:x' contains ':'"),
    (["--roles", "DOTTED", "--auth", "usrpwd"], "roles.vehicle is a table, not a role"),
    (["--roles", "NUMBER", "--auth", "mtls"], "roles.x is not a role string"),
])
def test_cli_mistakes_are_one_line_and_exit_2(tmp_path, monkeypatch, capsys, args, says):
    files = {"ROLES": str(ROLES)}
    for name, text in [("BADROLE", '[roles]\nrfm-server = "server"\nx = "admin"\n'),
                       ("NOSERVER", '[roles]\nx = "writer"\n'),
                       ("BADID", '[roles]\nrfm-server = "server"\n"a/b" = "writer"\n'),
                       ("COLON", '[roles]\nrfm-server = "server"\nops = "operator"\n"ops:x" = "reader"\n'),
                       ("DOTTED", '[roles]\nrfm-server = "server"\nvehicle.leo = "writer"\n'),
                       ("NUMBER", '[roles]\nrfm-server = "server"\nx = 3\n')]:
        (tmp_path / f"{name}.toml").write_text(text)
        files[name] = str(tmp_path / f"{name}.toml")
    monkeypatch.chdir(REPO)
    with pytest.raises(SystemExit) as exc:
        acl.main([files.get(a, a) for a in args])
    out, err = capsys.readouterr()
    assert exc.value.code == 2 and out == ""
    assert len(err.splitlines()) == 1 and says in err, err


def test_cli_mistake_in_a_real_process_has_no_traceback():
    r = _cli("--roles", "missing.toml", "--auth", "mtls")
    assert r.returncode == 2 and r.stdout == "" and len(r.stderr.splitlines()) == 1, r.stderr
    assert r.stderr.startswith("python -m rfm_server.acl: error: --roles missing.toml: No such file")


def _server_start(*args: str) -> subprocess.CompletedProcess:
    from clients.processes import free_port
    return subprocess.run([sys.executable, "-m", "rfm_server", "--listen", f"tcp/127.0.0.1:{free_port()}", *args],
                          capture_output=True, text=True, timeout=60, env=child_env(), cwd=str(REPO))


def test_updates_need_a_frame_chunk():
    """zenoh's ``**`` matches zero chunks: the update rule is ``P/update/<id>/*/**`` (canonical as
    zenoh writes it), which allows the frame keys, names with '/', and not the bare ``P/update/<id>``;
    batches of updates go on ``P/updates/<id>`` exactly (no other client's, nothing below it)."""
    import zenoh

    [(_, (rule, batch))] = [r for r in access.ingress_rules("writer", "vehicle-leo")
                            if r[0] == ("put",) and "update" in r[1][0]]
    assert rule == "rfm/update/vehicle-leo/*/**" == str(zenoh.KeyExpr.autocanonize(rule))
    assert batch == "rfm/updates/vehicle-leo" == str(zenoh.KeyExpr.autocanonize(batch))
    for allow, key, allowed in [(rule, "rfm/update/vehicle-leo/leo-a", True),
                                (rule, "rfm/update/vehicle-leo/sat/cam/ir", True),
                                (rule, "rfm/update/vehicle-leo", False), (rule, "rfm/update/vehicle-geo/x", False),
                                (batch, "rfm/updates/vehicle-leo", True), (batch, "rfm/updates/vehicle-geo", False),
                                (batch, "rfm/updates/vehicle-leo/x", False), (batch, "rfm/updates", False),
                                (rule, "rfm/updates/vehicle-leo", False)]:
        ke = zenoh.KeyExpr(allow)
        assert ke.includes(zenoh.KeyExpr(key)) is allowed and ke.intersects(zenoh.KeyExpr(key)) is allowed, key


def test_server_with_access_refuses_to_start_without_a_snapshot():
    """Without a snapshot a restarted server has forgotten who owns which name, so any writer could
    claim the names of other owners' frames first (and their children's re-announcements would hang
    under them): one line naming why, exit 2."""
    r = _server_start("--access", str(ROLES))
    assert r.returncode == 2 and r.stdout == "" and "Traceback" not in r.stderr
    assert len(r.stderr.splitlines()) == 1, r.stderr
    assert "--access needs --snapshot" in r.stderr and "other owners' frames" in r.stderr


@pytest.mark.parametrize("text, says", [
    ('[roles]\nrfm-server = "server"\nvehicle.leo = "writer"\n', "roles.vehicle is a table, not a role"),
    ('[roles]\nrfm-server = "server"\n"ops:x" = "reader"\n', "identity 'ops:x' contains ':'"),
])
def test_server_refuses_a_bad_policy_in_one_line(tmp_path, text, says):
    roles = tmp_path / "roles.toml"
    roles.write_text(text)
    r = _server_start("--access", str(roles), "--snapshot", str(tmp_path / "snapshot.json"))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    [line] = [ln for ln in r.stderr.splitlines() if "startup_failed" in ln]
    assert says in line and str(roles) in line
    assert not (tmp_path / "snapshot.json").exists()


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
    # the listening server needs no client certificate: serverAuth only, unless asked for router mode (-R)
    eku = x509(out / "server.pem", "-ext", "extendedKeyUsage")
    assert "TLS Web Server Authentication" in eku and "Client Authentication" not in eku, eku
    r = subprocess.run(["bash", str(script), "-R", str(tmp_path / "router"), "extra"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    eku = x509(tmp_path / "router" / "server.pem", "-ext", "extendedKeyUsage")
    assert "TLS Web Server Authentication" in eku and "TLS Web Client Authentication" in eku, eku
    r = subprocess.run(["bash", str(script), str(tmp_path / "colon"), "ops:x"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "without ':'" in r.stderr, r.stderr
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


# --------------------------------------------------------------------------- real deployments
# Every attempt below is one message a session sends that the contract forbids; it is refused
# when zenoh drops it (a query gets no reply; a put or a token never arrives) or the server or
# the client library refuses it with an error; a mirror check compares a writer's and a
# reader's TreeListener and the server's list before and after.
FIGURES: dict[str, dict[str, int]] = {}
MAKE_CERTS = REPO / "deploy" / "tls" / "make-certs.sh"
KEYS = ("name", "parent", "motion", "length_unit", "time_unit", "metadata")
STRANGER = "stranger"  # authenticated (password / certificate) but not in the policy


def _figures(auth: str) -> dict[str, int]:
    return FIGURES.setdefault(auth, {"attempts": 0, "refused": 0, "mirror_checks": 0, "mirrors_unchanged": 0})


@pytest.fixture(scope="module", autouse=True)
def _print_figures():
    yield
    if FIGURES:
        print("\nsecurity figures (tests/test_security.py):")
        print(f"{'configuration':<36} {'attempts':>8} {'refused':>8} {'mirror checks':>14} {'unchanged':>10}")
        for auth, f in sorted(FIGURES.items()):
            label = {"default": "embedded default", "mtls-router": "router-secure.json5 (mtls, router)"}.get(
                auth, f"server-{auth}-acl.json5")
            print(f"{label:<36} {f['attempts']:>8} {f['refused']:>8} {f['mirror_checks']:>14} "
                  f"{f['mirrors_unchanged']:>10}")


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pki") / "tls"
    r = subprocess.run(["bash", str(MAKE_CERTS), "-r", str(ROLES), str(out), STRANGER], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return out


class Deployment:
    """A real ``rfm-server`` with a generated secured configuration on a free loopback port,
    and the sessions and clients of the identities of the example roles (all ended by
    :meth:`close`)."""

    def __init__(self, kind: str, tmp: Path, certs: Path) -> None:
        from clients.processes import Child, free_port, log_event

        # "usrpwd", "mtls" (the server a zenoh peer) or "mtls-router" (router-secure.json5's mode)
        auth, _, mode = kind.partition("-")
        self.auth = auth
        self.kind = kind
        self.tmp = tmp
        self.certs = certs
        self.figures = _figures(kind)
        self.endpoint = f"{'tcp' if auth == 'usrpwd' else 'tls'}/127.0.0.1:{free_port()}"
        self.policy = access.Policy.load(ROLES)
        self.passwords = {i: f"pw-{i}-{n}" for n, i in enumerate([*self.policy.roles, STRANGER])}
        conf = tmp / f"server-{kind}.json5"
        argv = ["--roles", str(ROLES), "--auth", auth, "--listen", self.endpoint, "--out", str(conf)]
        if mode:
            argv += ["--mode", mode]
        if auth == "usrpwd":
            creds = tmp / "credentials.txt"
            # the server is the listening instance (its session local): no password line for it
            creds.write_text("".join(f"{i}:{p}\n" for i, p in self.passwords.items()
                                     if self.policy.role(i) != "server"))
            argv += ["--credentials", str(creds)]
        else:
            argv += ["--ca", str(certs / "ca.pem"), "--cert", str(certs / "server.pem"),
                     "--key", str(certs / "server-key.pem")]
        assert acl.main(argv) == 0
        self.sessions: list = []
        self.clients: list = []
        self.server = Child(f"rfm-server-{kind}", [sys.executable, "-m", "rfm_server", "--zenoh-config", str(conf),
                                                    "--access", str(ROLES), "--snapshot", str(tmp / f"snapshot-{kind}.json")],
                            tmp / f"server-{kind}.log")
        try:
            self.ready = json.loads(self.server.wait_line(lambda line: log_event(line) == "ready", 30.0, "ready"))
        except BaseException:
            self.server.kill()
            raise
        self.server_id = self.ready["server_id"]

    # ------------------------------------------------------------------ sessions
    def zenoh_config(self, identity: str) -> dict:
        conf: dict = {"mode": "client", "connect": {"endpoints": [self.endpoint]},
                      "scouting": {"multicast": {"enabled": False}}}
        if self.auth == "usrpwd":
            conf["transport"] = {"auth": {"usrpwd": {"user": identity, "password": self.passwords[identity]}}}
        else:
            conf["transport"] = {"link": {"tls": {
                "root_ca_certificate": str(self.certs / "ca.pem"),
                "connect_certificate": str(self.certs / "clients" / f"{identity}.pem"),
                "connect_private_key": str(self.certs / "clients" / f"{identity}-key.pem"),
                "enable_mtls": True}}}
        return conf

    def session(self, identity: str):
        """A raw zenoh session authenticated as ``identity``."""
        import zenoh

        s = zenoh.open(zenoh.Config.from_json5(json.dumps(self.zenoh_config(identity))))
        self.sessions.append(s)
        return s

    def client(self, identity: str, **kw):
        """An :class:`~clients.RfmClient` whose login and client id are ``identity``."""
        from clients import connect

        path = self.tmp / f"client-{self.auth}-{identity}.json5"
        path.write_text(json.dumps(self.zenoh_config(identity)))
        c = connect(zenoh_config=str(path), client_id=identity, wait_s=20.0, **kw)
        self.clients.append(c)
        return c

    def end_sessions(self) -> None:
        """Close every client and session made so far (the last made first)."""
        while self.clients:
            self.clients.pop().close()
        while self.sessions:
            self.sessions.pop().close()

    def close(self) -> None:
        try:
            self.end_sessions()
        finally:
            assert self.server.stop() == 0, self.server.tail()

    # ------------------------------------------------------------------ attempts
    def attempt(self, what: str, refused: bool) -> None:
        """Count one forbidden attempt; it must have been refused."""
        self.figures["attempts"] += 1
        self.figures["refused"] += bool(refused)
        assert refused, f"{self.auth}: not refused: {what}"

    def mirrors_unchanged(self, before: dict, listeners: list, client, what: str) -> None:
        """Every listener equals the server's list and ``before`` (one check per listener)."""
        server = server_tree(client)
        assert server == before, f"{self.auth}: the server's tree changed: {what}"
        for lst in listeners:
            self.figures["mirror_checks"] += 1
            assert lst.divergences == 0
            same = mirror_tree(lst) == server
            self.figures["mirrors_unchanged"] += same
            assert same, f"{self.auth}: a mirror differs from the server after: {what}"


def _canon(fd: dict, stale: bool) -> str:
    return json.dumps({**{k: fd.get(k) for k in KEYS}, "stale": bool(stale)}, sort_keys=True,
                      default=lambda x: x.tolist())


def server_tree(client) -> dict[str, str]:
    """The server's tree as listed (name -> canonical definition and stale flag)."""
    return {fd["name"]: _canon(fd, fd.get("stale", False)) for fd in client.frames()["frames"]}


def mirror_tree(lst) -> dict[str, str]:
    with lst._lock:
        return {n: _canon(lst.definition(n), lst.is_stale(n)) for n in lst.frames()}


def synced(lst, client) -> None:
    """Wait until ``lst`` has applied every event the server has published."""
    seq = client.frames()["seq"]
    assert lst.wait_for(lambda _tree: lst.last_seq >= seq, 10.0), (lst.last_seq, seq)


def samples_of(tree, name: str) -> int:
    """How many samples a mirrored sampled frame holds (0 when absent)."""
    return len(tree.frame_to_dict(name)["motion"]["t"]) if name in tree else 0


def ask(session, key: str, msg: dict | None, timeout_s: float = 5.0) -> tuple[str, dict | None]:
    """One get: ``("dropped", None)`` without a reply (zenoh's access control drops a denied
    query at once), ``("error", error_reply)`` or ``("ok", reply)``."""
    from rfm_server.protocol import codec

    for r in session.get(key, payload=None if msg is None else codec.encode(msg), timeout=timeout_s):
        if r.ok is not None:
            return "ok", codec.unpack(r.ok.payload.to_bytes())
        return "error", codec.unpack(r.err.payload.to_bytes())
    return "dropped", None


def barrier(session) -> None:
    """An allowed query on ``session``: its reply comes after everything sent before it arrived."""
    assert ask(session, "rfm/status", {"v": 1})[0] == "ok"


def refused_reply(outcome: tuple[str, dict | None], code: int | None = None) -> bool:
    """Dropped by zenoh, or an error reply (with ``code`` if given)."""
    kind, body = outcome
    if kind == "dropped":
        return True
    return kind == "error" and (code is None or body.get("code") == code)


def visible_tokens(session, key: str) -> list[str]:
    return sorted(str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=5.0) if r.ok is not None)


@pytest.fixture(scope="module", params=["usrpwd", "mtls", "mtls-router"])
def secured(request, tmp_path_factory, certs) -> Deployment:
    """One server per configuration for the module (tests use frame names of their own)."""
    dep = Deployment(request.param, tmp_path_factory.mktemp(f"secured-{request.param}"), certs)
    try:
        yield dep
    finally:
        dep.close()


@pytest.fixture
def deployment(secured: Deployment) -> Deployment:
    """The module's server; the test's clients and sessions closed at its end."""
    try:
        yield secured
    finally:
        secured.end_sessions()


def _sampled(x: float) -> dict:
    return {"kind": "sampled", "t": [0.0, 1.0], "position": [[x, 0.0, 0.0], [x + 1.0, 0.0, 0.0]]}


def test_roles_reported_and_strangers_refused(deployment):
    """Each identity's role is what the policy says (P/access); an authenticated identity the
    policy does not name gets nothing at all (zenoh's default deny)."""
    dep = deployment
    leo = dep.client("vehicle-leo")
    assert leo.access == {"v": 1, "enforced": True, "identity": "vehicle-leo", "role": "writer",
                          "actions": ["publish", "read", "write"]}
    for identity, role in dep.policy.roles.items():
        assert leo.request("access", {"v": 1, "identity": identity})["role"] == role
    s = dep.session(STRANGER)
    for key, msg in [("rfm/status", {"v": 1}), ("rfm/list", {"v": 1}),
                     ("rfm/define/stranger", {"v": 1, "op": "define", "client_id": STRANGER,
                                              "frame": {"name": "stranger-f", "parent": "earth",
                                                        "motion": {"kind": "fixed"}}})]:
        dep.attempt(f"stranger query {key}", ask(s, key, msg) == ("dropped", None))
    assert "stranger-f" not in leo.list_frames()


def _victim(dep, name: str, x: float):
    """vehicle-earth-plain's client and a sampled frame ``name`` it defines under earth at ``x`` km."""
    geo = dep.client("vehicle-earth-plain")
    geo.define(name, "earth", _sampled(x))
    return geo, name


def _victim_and_leo(dep, name: str, x: float, own: str, own_x: float):
    """:func:`_victim`'s client and frame ``name`` at ``x`` km, and vehicle-leo's client with a
    sampled frame ``own`` of its own under earth at ``own_x`` km: geo, name, leo, own."""
    geo, victim = _victim(dep, name, x)
    leo = dep.client("vehicle-leo")
    leo.define(own, "earth", _sampled(own_x))
    return geo, victim, leo, own


def test_writer_claiming_another_writers_id_is_refused(deployment):
    """vehicle-leo tries to update, redefine and remove vehicle-earth-plain's frame, naming geo in the
    key (zenoh drops it) or in the message only (the server refuses it, code 18), and to change
    it under its own id (not the owner): every attempt refused, the frames unchanged."""
    from rfm_server.frames import errors
    from rfm_server.protocol import codec

    dep = deployment
    a = dep.auth
    geo, victim, leo, probe = _victim_and_leo(dep, f"geo-sat-{a}", 7000.0, f"barrier-leo-{a}", 1.0)
    reader = dep.client("display")
    listeners = [geo.listener(), reader.listener(), reader.listener(direct=True)]
    for lst in listeners:
        synced(lst, geo)
    assert listeners[2].wait_direct_keys(10.0)
    before = {k: v for k, v in server_tree(geo).items() if k != probe}
    s = leo.session  # the attacker's own login, the session its client writes on
    sid = leo.session_id
    motion = {"kind": "fixed", "position": [1.0, 2.0, 3.0]}
    queries = [
        ("rfm/define/vehicle-earth-plain", {"op": "redefine", "client_id": "vehicle-earth-plain", "name": victim, "motion": motion}, None),
        ("rfm/define/vehicle-earth-plain", {"op": "remove", "client_id": "vehicle-earth-plain", "name": victim}, None),
        ("rfm/define/vehicle-earth-plain", {"op": "upsert", "client_id": "vehicle-earth-plain",
                                    "frame": {"name": victim, "parent": "earth", "motion": motion}}, None),
        ("rfm/define/vehicle-leo", {"op": "redefine", "client_id": "vehicle-earth-plain", "name": victim, "motion": motion}, 18),
        ("rfm/define/vehicle-leo", {"op": "remove", "client_id": "vehicle-earth-plain", "name": victim}, 18),
        ("rfm/define/vehicle-leo", {"op": "redefine", "client_id": "vehicle-leo", "name": victim, "motion": motion}, None),
        ("rfm/define/vehicle-leo", {"op": "remove", "client_id": "vehicle-leo", "name": victim}, None),
        ("rfm/define", {"op": "remove", "client_id": "vehicle-earth-plain", "name": victim}, None),
    ]
    for key, msg, code in queries:
        outcome = ask(s, key, {"v": 1, "session": sid, **msg})
        dep.attempt(f"leo {msg['op']} on {key} as {msg['client_id']}: {outcome}", refused_reply(outcome, code))
    upd = {"v": 1, "name": victim, "seq": 1, "samples": {"t": [5.0], "position": [[0.0, 0.0, 0.0]]}}
    puts = [(f"rfm/update/vehicle-earth-plain/{victim}", "vehicle-earth-plain"), (f"rfm/update/vehicle-leo/{victim}", "vehicle-earth-plain"),
            (f"rfm/update/vehicle-leo/{victim}", "vehicle-leo"), (f"rfm/update/{victim}", "vehicle-earth-plain"),
            # leo's own key without a frame chunk (P/update/<id>/** would match it): dropped by zenoh
            # (P/update/<id>/*/**), and the server would count it for nobody and tell only leo
            ("rfm/update/vehicle-leo", "vehicle-earth-plain"),
            # wildcard keys covering geo's frame key, which a direct mirror's exact subscription
            # of it would receive: dropped by zenoh (a put's key must lie within leo's own keys)
            (f"rfm/update/*/{victim}", "vehicle-earth-plain"), ("rfm/update/**", "vehicle-earth-plain")]
    geo_flow = geo.flow()
    for key, cid in puts:
        s.put(key, codec.encode({**upd, "client_id": cid, "session": sid}))
    # the barrier: leo's own update, on the same session after the forged ones, applied in order
    leo.update(probe, [2.0], [[3.0, 0.0, 0.0]])
    for lst in listeners:
        assert lst.wait_for(lambda tree: samples_of(tree, probe) == 3, 10.0)
    after = {k: v for k, v in server_tree(geo).items() if k != probe}
    for lst in listeners:
        synced(lst, geo)
    for key, cid in puts:
        dep.attempt(f"leo update on {key} as {cid}", after == before)
    dep.mirrors_unchanged({**before, probe: server_tree(geo)[probe]}, listeners, geo, "leo acting as geo")
    # the two that reached the server were refused in words, on the key owner's refusal channel:
    # geo's id claimed on leo's key (AccessDeniedError) and geo's frame updated as leo (NotOwnerError)
    assert leo.wait_refusals(2, 10.0), leo.refusals
    assert sorted(e.code for e in leo.refusals) == [errors.NotOwnerError.code, errors.AccessDeniedError.code]
    assert geo.refusals == [] and geo.flow()["refused"] == geo_flow["refused"]  # nothing injected into geo's counts
    # the direct mirror follows the owners' updates under the access control: leo's own next
    # samples are applied on arrival (each one's direct copy may lose the race to its event,
    # so up to 20, one at a time), and it rolled nothing back (no forged sample was applied)
    direct = listeners[2]
    for k in range(20):
        t = 3.0 + k
        leo.update(probe, [t], [[t, 0.0, 0.0]])
        assert direct.wait_for(lambda tree: tree.frame(probe).motion.window[1] >= t, 10.0)
        if direct.direct_applied:
            break
    assert direct.direct_applied >= 1, f"{a}: the direct mirror applied none of leo's updates on arrival"
    assert direct.direct_rollbacks == 0 and direct.divergences == 0
    # the library refuses to start a client for an id a live session holds
    with pytest.raises(errors.FrameError):
        _client_as(dep, "vehicle-leo", "vehicle-earth-plain")
    dep.attempt("a client with leo's login and geo's client id", True)


def test_batches_of_updates_go_only_on_the_writers_own_key(deployment):
    """Under the generated access control a writer's update_many (``rfm/updates/<id>``) is
    applied; leo's batch on geo's key is dropped by zenoh; on leo's own key naming geo it is
    refused as a whole (code 18), and leo's entry for geo's frame alone (code 11), the entry for
    its own frame beside it applied."""
    from rfm_server.frames import errors
    from rfm_server.protocol import codec

    dep = deployment
    a = dep.auth
    geo, victim, leo, mine = _victim_and_leo(dep, f"geo-batch-{a}", 7100.0, f"leo-batch-{a}", 2.0)
    assert leo.update_many([(mine, 2.0, [[3.0, 0.0, 0.0]]), (mine, 3.0, [[4.0, 0.0, 0.0]])]) == 1
    assert leo.flush(10.0)["applied"] >= 1
    lst = geo.listener()
    synced(lst, geo)
    before = server_tree(geo)[victim]
    s, sid = leo.session, leo.session_id
    entry = {"name": victim, "samples": {"t": [9.0], "position": [[0.0, 0.0, 0.0]]}}
    own = {"name": mine, "samples": {"t": [4.0], "position": [[5.0, 0.0, 0.0]]}}
    s.put("rfm/updates/vehicle-earth-plain", codec.encode(
        {"v": 1, "client_id": "vehicle-earth-plain", "session": sid, "updates": [entry]}))  # dropped by zenoh
    s.put("rfm/updates/vehicle-leo", codec.encode(
        {"v": 1, "client_id": "vehicle-earth-plain", "session": sid, "updates": [entry]}))  # refused: code 18
    s.put("rfm/updates/vehicle-leo", codec.encode(
        {"v": 1, "client_id": "vehicle-leo", "session": sid, "updates": [entry, own]}))  # entry 0: code 11
    leo.update(mine, [5.0], [[6.0, 0.0, 0.0]])  # the barrier, after the batches on the same session
    assert lst.wait_for(lambda tree: samples_of(tree, mine) == 6, 10.0)
    dep.attempt("leo batch on geo's key", server_tree(geo)[victim] == before)
    dep.attempt("leo batch as geo on its own key", server_tree(geo)[victim] == before)
    assert leo.wait_refusals(2, 10.0), leo.refusals
    got = sorted((e.code, e.field) for e in leo.refusals[-2:])
    assert got == [(errors.NotOwnerError.code, "updates[0].name"), (errors.AccessDeniedError.code, "client_id")], got
    assert geo.refusals == []


def _client_as(dep: Deployment, login: str, client_id: str):
    from clients import connect

    path = dep.tmp / f"client-{dep.auth}-{login}-as-{client_id}.json5"
    path.write_text(json.dumps(dep.zenoh_config(login)))
    c = connect(zenoh_config=str(path), client_id=client_id, wait_s=20.0)
    dep.clients.append(c)
    return c


def _forged_event(dep: Deployment, client, event: str, name: str, frame: dict | None = None) -> bytes:
    """A frame event as the server would publish it next (its server id, the next seq)."""
    from rfm_server.protocol import codec

    seq = client.frames()["seq"] + 1
    ev = {"v": 1, "event": event, "name": name, "seq": seq, "server_id": dep.server_id}
    if frame is not None:
        ev["frame"] = frame
    return codec.encode(ev)


def test_reader_cannot_write_and_is_told_why(deployment):
    """display (reader): define, update, remove, intermediate create, frame-event publication,
    liveliness tokens on alive/** and server/**, all refused; everyone's mirror unchanged; the
    library tells the reader why (AccessDeniedError, code 18), before sending or after zenoh
    dropped the request."""
    from rfm_server.frames import errors
    from rfm_server.protocol import codec

    dep = deployment
    a = dep.auth
    geo, victim = _victim(dep, f"geo-track-{a}", 8000.0)
    reader = dep.client("display")
    assert reader.role == "reader"
    listeners = [geo.listener(), reader.listener()]
    for lst in listeners:
        synced(lst, geo)
    before = server_tree(geo)
    new = {"name": f"reader-f-{a}", "parent": "earth", "motion": {"kind": "fixed", "position": [1.0, 0.0, 0.0]}}
    create = {"v": 1, "op": "create", "client_id": "display", "parent": "earth", "vehicle": victim, "t": 0.0,
              "position": [7000.0, 0.0, 0.0]}
    # through the library: refused before sending, with the reason
    calls = [("define", lambda: reader.define(new["name"], "earth", new["motion"])),
             ("redefine", lambda: reader.redefine(victim, {"kind": "fixed"})),
             ("update", lambda: reader.update(victim, [9.0], [[0.0, 0.0, 0.0]])),
             ("remove", lambda: reader.remove(victim)),
             ("intermediate create", lambda: reader.intermediate(create)),
             ("remove_stale", lambda: reader.remove_stale(victim))]
    for what, call in calls:
        with pytest.raises(errors.AccessDeniedError) as exc:
            call()
        assert exc.value.code == 18 and "reader" in str(exc.value), exc.value
        dep.attempt(f"reader library {what}", True)
    # the library not knowing its role: the request goes out, zenoh drops it, the client says why
    reader.access = None
    with pytest.raises(errors.AccessDeniedError) as exc:
        reader.define(new["name"], "earth", new["motion"])
    assert "access control" in str(exc.value)
    dep.attempt("reader define sent (role not known to the library)", True)
    # raw messages on the wire, from the reader's own login
    s = dep.session("display")
    queries = [("rfm/define/display", {"op": "define", "client_id": "display", "frame": new}),
               ("rfm/define/display", {"op": "remove", "client_id": "display", "name": victim}),
               ("rfm/define/vehicle-earth-plain", {"op": "remove", "client_id": "vehicle-earth-plain", "name": victim}),
               ("rfm/define", {"op": "define", "client_id": "display", "frame": new}),
               ("rfm/intermediate/display", create),
               ("rfm/admin/display", {"op": "remove_stale", "client_id": "display", "name": victim})]
    for key, msg in queries:
        outcome = ask(s, key, {"v": 1, **msg})
        dep.attempt(f"reader {msg['op']} on {key}: {outcome}", outcome == ("dropped", None))
    upd = {"v": 1, "name": victim, "seq": 1, "client_id": "display", "samples": {"t": [9.0], "position": [[0.0] * 3]}}
    s.put(f"rfm/update/display/{victim}", codec.encode(upd))
    s.put(f"rfm/update/vehicle-earth-plain/{victim}", codec.encode({**upd, "client_id": "vehicle-earth-plain"}))
    s.put(f"rfm/frames/{victim}", _forged_event(dep, geo, "removed", victim))
    s.put(f"rfm/frames/{new['name']}", _forged_event(dep, geo, "defined", new["name"], {**new, "owner": "display"}))
    tokens = [s.liveliness().declare_token(k) for k in
              ("rfm/alive/display", "rfm/alive/vehicle-helio-plain", f"rfm/server/forged{a}")]
    barrier(s)
    # the barrier for the server's update queue: geo's own update after everything above
    geo.update(victim, [2.0], [[8002.0, 0.0, 0.0]])
    for lst in listeners:
        assert lst.wait_for(lambda tree: samples_of(tree, victim) == 3, 10.0)
    after = server_tree(geo)
    changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k)}
    assert changed == {victim}, changed  # geo's own update, nothing else
    expected = {**before, victim: after[victim]}
    for what in ("update on own key", "update on geo's key", "forged 'removed' event", "forged 'defined' event"):
        dep.attempt(f"reader {what}", after == expected)
    observer = dep.session("monitor")
    assert visible_tokens(observer, "rfm/alive/display") == []
    assert visible_tokens(observer, "rfm/alive/vehicle-helio-plain") == []
    assert visible_tokens(observer, "rfm/server/*") == [f"rfm/server/{dep.server_id}"]
    for what in ("alive/display", "alive/vehicle-helio-plain", "server/forged"):
        dep.attempt(f"reader token {what}", True)
    for t in tokens:
        t.undeclare()
    dep.mirrors_unchanged(expected, listeners, geo, "the reader's attempts")


def test_nobody_logs_in_as_the_server(deployment):
    """The server's own session is local to the zenoh instance that applies the rules: it needs no
    password line and no client certificate, so a client cannot log in as the server (whose rules
    allow everything): usrpwd has no password for it, and the server's certificate is serverAuth
    only, which TLS refuses as a client certificate."""
    import zenoh

    dep = deployment
    conf = dep.zenoh_config("rfm-server")
    if dep.auth == "usrpwd":
        conf["transport"]["auth"]["usrpwd"]["password"] = dep.passwords["rfm-server"]
    else:
        conf["transport"]["link"]["tls"].update(connect_certificate=str(dep.certs / "server.pem"),
                                                connect_private_key=str(dep.certs / "server-key.pem"))
    try:
        s = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    except zenoh.ZError:
        refused = True
    else:
        dep.sessions.append(s)
        refused = ask(s, "rfm/status", {"v": 1}) == ("dropped", None)
    dep.attempt("a client logged in as the server's identity", refused)
    assert refused


@pytest.mark.parametrize("forger", ["vehicle-leo", "ops", STRANGER])
def test_forged_frame_events_are_applied_by_no_mirror(deployment, forger):
    """A frame event from any session but the server's (a writer, an operator, an identity not
    in the policy), made to look like the server's next one: no mirror applies it."""
    dep = deployment
    a = dep.auth
    geo = dep.client("vehicle-earth-plain")
    victim = f"geo-fixed-{a}-{forger}"
    geo.define(victim, "earth", {"kind": "fixed", "position": [7000.0, 0.0, 0.0]})
    listeners = [geo.listener(), dep.client("display").listener()]
    for lst in listeners:
        synced(lst, geo)
    before = server_tree(geo)
    s = dep.session(forger)
    fake = {"name": f"fake-{a}-{forger}", "parent": "sun", "motion": {"kind": "fixed"}, "owner": forger}
    moved = {"name": victim, "parent": "earth", "motion": {"kind": "fixed", "position": [1.0, 2.0, 3.0]},
             "owner": "vehicle-earth-plain"}
    for event, name, frame in [("removed", victim, None), ("defined", fake["name"], fake),
                               ("redefined", victim, moved), ("stale", victim, None)]:
        s.put(f"rfm/frames/{name}", _forged_event(dep, geo, event, name, frame))
    # the barrier: a real event after the forged ones, seen by every mirror
    mark = f"barrier-{a}-{forger}"
    geo.define(mark, "earth", {"kind": "fixed"})
    for lst in listeners:
        assert lst.wait_for(lambda tree: mark in tree, 10.0)
    geo.remove(mark)
    for lst in listeners:
        assert lst.wait_for(lambda tree: mark not in tree, 10.0)
        synced(lst, geo)
    for _ in range(4):
        dep.attempt(f"forged event from {forger}", server_tree(geo) == before)
    dep.mirrors_unchanged(before, listeners, geo, f"events forged by {forger}")


def test_stale_frames_removed_by_an_operator_not_by_a_writer(deployment):
    """vehicle-helio-plain's session ends: its frames go stale. Nobody else can hold its liveliness
    token to make them fresh; a writer's remove_stale is refused (by the library, by zenoh on
    P/admin/<id>, by the server on the define key, code 18); the operator's is allowed."""
    from rfm_server.frames import errors

    dep = deployment
    a = dep.auth
    moon = dep.client("vehicle-helio-plain")
    base = f"moon-base-{a}"
    moon.define(base, "moon", {"kind": "fixed", "position": [1737.0, 0.0, 0.0]})
    moon.define(f"{base}-mast", base, {"kind": "fixed", "position": [0.0, 0.0, 0.01]})
    ops = dep.client("ops")
    leo = dep.client("vehicle-leo")
    listeners = [ops.listener(), dep.client("display").listener()]
    for lst in listeners:
        synced(lst, ops)
    dep.clients.remove(moon)
    moon.close()  # its token goes: the server marks its frames stale
    for lst in listeners:
        assert lst.wait_for(lambda tree: base in tree and tree.frame(base).stale, 10.0)
        synced(lst, ops)
    before = server_tree(ops)
    assert json.loads(before[base])["stale"] is True
    # someone else holding the dead writer's token
    held = []
    for who in ("display", "vehicle-leo"):
        s = dep.session(who)
        held.append(s.liveliness().declare_token("rfm/alive/vehicle-helio-plain"))
        barrier(s)
    assert visible_tokens(dep.session("monitor"), "rfm/alive/vehicle-helio-plain") == []
    for who in ("display", "vehicle-leo"):
        dep.attempt(f"{who} holds vehicle-helio-plain's token", server_tree(ops) == before)
    for t in held:
        t.undeclare()
    # a writer's remove_stale
    with pytest.raises(errors.AccessDeniedError):
        leo.remove_stale(base)
    dep.attempt("writer remove_stale through the library", True)
    s = leo.session
    msg = {"v": 1, "op": "remove_stale", "client_id": "vehicle-leo", "name": base, "session": leo.session_id}
    for key, expect in [("rfm/admin/vehicle-leo", "dropped"), ("rfm/admin/ops", "dropped"),
                        ("rfm/define/vehicle-leo", "error")]:
        outcome = ask(s, key, msg if key != "rfm/admin/ops" else {**msg, "client_id": "ops"})
        ok = outcome[0] == expect and (expect == "dropped" or outcome[1]["code"] == 18)
        if expect == "error":
            assert "rfm/admin/vehicle-leo" in outcome[1]["message"], outcome
        dep.attempt(f"writer remove_stale on {key}: {outcome}", ok)
    for lst in listeners:
        synced(lst, ops)
    dep.mirrors_unchanged(before, listeners, ops, "writers' remove_stale")
    # the operator's
    reply = ops.remove_stale(base)
    assert set(reply.get("removed", [base, f"{base}-mast"])) == {base, f"{base}-mast"}, reply
    for lst in listeners:
        assert lst.wait_for(lambda tree: base not in tree and f"{base}-mast" not in tree, 10.0)
    assert base not in ops.list_frames() and f"{base}-mast" not in ops.list_frames()


_WRITER_SCRIPT = """
import sys
from clients import connect
with connect(zenoh_config=sys.argv[1], client_id=sys.argv[2], wait_s=20.0) as c:
    c.define(sys.argv[3], "moon", {"kind": "fixed", "position": [1737.0, 0.0, 0.0]})
    print("defined", flush=True)
    sys.stdin.read()
"""


@pytest.mark.slow
def test_sigkilled_writer_frames_stay_stale_until_an_operator_removes_them(deployment):
    """A writer process SIGKILLed (no goodbye): its frames go stale, no other identity can hold
    its token to make them fresh again, and only the operator removes them."""
    from clients.processes import Child

    dep = deployment
    a = dep.auth
    name = f"moon-lander-{a}"
    path = dep.tmp / f"client-{a}-vehicle-helio-plain.json5"
    path.write_text(json.dumps(dep.zenoh_config("vehicle-helio-plain")))
    ops = dep.client("ops")
    lst = ops.listener()
    writer = Child(f"writer-{a}", [sys.executable, "-c", _WRITER_SCRIPT, str(path), "vehicle-helio-plain", name],
                   dep.tmp / f"writer-{a}.log", stdin=True)
    try:
        writer.wait_line("defined", 30.0)
        assert lst.wait_for(lambda tree: name in tree and not tree.frame(name).stale, 10.0)
    finally:
        writer.kill()  # SIGKILL: the process says no goodbye, its session's token goes with it
    assert lst.wait_for(lambda tree: name in tree and tree.frame(name).stale, 15.0)
    synced(lst, ops)
    before = server_tree(ops)
    for who in ("display", "vehicle-leo", "vehicle-earth-plain"):
        s = dep.session(who)
        token = s.liveliness().declare_token("rfm/alive/vehicle-helio-plain")
        barrier(s)
        synced(lst, ops)
        dep.attempt(f"{who} holds the SIGKILLed writer's token", server_tree(ops) == before and lst.is_stale(name))
        token.undeclare()
    dep.mirrors_unchanged(before, [lst], ops, "tokens of a SIGKILLed writer")
    leo = dep.client("vehicle-leo")
    outcome = ask(leo.session, "rfm/admin/vehicle-leo", {"v": 1, "op": "remove_stale", "client_id": "vehicle-leo",
                                                           "name": name, "session": leo.session_id})
    dep.attempt(f"writer remove_stale of a SIGKILLed writer's frame: {outcome}", outcome == ("dropped", None))
    assert name in ops.list_frames()
    ops.remove_stale(name)
    assert lst.wait_for(lambda tree: name not in tree, 10.0)


def test_embedded_default_refuses_a_second_session_on_a_live_client_id(server_factory):
    """No authentication: a second session writing as a live client id (another session id, or
    none) is refused with AccessDeniedError, field ``session``; the frames and the mirrors
    unchanged. (The default trusts everyone on the machine otherwise: see docs/security.md.)"""
    import zenoh

    from clients import connect
    from rfm_server.protocol import codec
    from tests.conftest import zenoh_client_config

    figures = _figures("default")
    srv = server_factory()
    owner = connect(srv.endpoint, client_id="vehicle-x")
    other = zenoh.open(zenoh_client_config(srv.port))
    try:
        owner.define("x-sat", "earth", _sampled(7000.0))
        lst = owner.listener()
        synced(lst, owner)
        before = server_tree(owner)
        motion = {"kind": "fixed", "position": [1.0, 2.0, 3.0]}
        intruder = "0123456789abcdef0123456789abcdef"
        for extra in ({"session": intruder}, {}):
            for msg in ({"op": "redefine", "name": "x-sat", "motion": motion}, {"op": "remove", "name": "x-sat"}):
                outcome = ask(other, "rfm/define/vehicle-x", {"v": 1, "client_id": "vehicle-x", **msg, **extra})
                refused = outcome[0] == "error" and outcome[1]["code"] == 18 and outcome[1].get("field") == "session"
                figures["attempts"] += 1
                figures["refused"] += refused
                assert refused, outcome
            other.put("rfm/update/vehicle-x/x-sat", codec.encode(
                {"v": 1, "name": "x-sat", "client_id": "vehicle-x", "seq": 1, **extra,
                 "samples": {"t": [5.0], "position": [[0.0, 0.0, 0.0]]}}))
        owner.update("x-sat", [2.0], [[7002.0, 0.0, 0.0]])  # the barrier: after the intruder's updates
        assert lst.wait_for(lambda tree: samples_of(tree, "x-sat") == 3, 10.0)
        after = server_tree(owner)
        expected = {**before, "x-sat": after["x-sat"]}
        assert json.loads(after["x-sat"])["motion"]["t"] == [0.0, 1.0, 2.0]
        for _ in range(2):
            figures["attempts"] += 1
            figures["refused"] += after == expected
        assert owner.wait_refusals(2, 10.0) and all(e.code == 18 for e in owner.refusals), owner.refusals
        synced(lst, owner)
        figures["mirror_checks"] += 1
        figures["mirrors_unchanged"] += mirror_tree(lst) == after and lst.divergences == 0
        assert mirror_tree(lst) == after and lst.divergences == 0
    finally:
        other.close()
        owner.close()


# --------------------------------------------------------------------------- application keys
# Vehicle states and the monitor's errors: each key names its publisher (P/state/<client id>,
# P/error/<monitor id>/<vehicle>), zenoh.ext's advanced publisher and subscriber carry them with
# recovery (their @adv keys are allowed by rfm_server.access's read and publish actions).
class Taken:
    """The items of a :class:`~clients.feed.StateFeed` taken off its queue, waited on with deadlines."""

    def __init__(self, feed) -> None:
        self.feed = feed
        self.items: list[tuple[str, dict]] = []

    def until(self, predicate, timeout_s: float, what: str) -> None:
        """Take items until ``predicate(items)`` holds; AssertionError naming ``what`` at the deadline."""
        import queue
        import time

        deadline = time.monotonic() + timeout_s
        while not predicate(self.items):
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; "
                                     f"{len(self.items)} items, malformed {self.feed.malformed}")
            try:
                self.items.append(self.feed.queue.get(timeout=left))
            except queue.Empty:
                pass

    def of(self, kind: str, vehicle: str | None = None) -> list[dict]:
        return [m for k, m in self.items if k == kind and (vehicle is None or m.get("vehicle") == vehicle)]


def _state(vehicle: str, client_id: str, seq: int) -> dict:
    """A vehicle_state message (valid under the schema)."""
    ini = {"t": 0.0, "frame": "earth", "position": [7000.0, 0.0, 0.0], "velocity": [0.0, 7.5, 0.0],
           "mu": 398600.4418, "length_unit": "km", "time_unit": "s"}
    return {"v": 1, "vehicle": vehicle, "client_id": client_id, "seq": seq, "t": float(seq), "frame": "earth",
            "position": [7000.0, 0.0, 0.0], "velocity": [0.0, 7.5, 0.0], "length_unit": "km", "time_unit": "s",
            "setting": "plain", "initial": ini}


def _error(vehicle: str, seq: int) -> dict:
    return {"v": 1, "vehicle": vehicle, "seq": seq, "t": float(seq), "truth_frame": "earth", "position_error": 0.0,
            "velocity_error": 0.0, "length_unit": "km", "time_unit": "s", "setting": "plain", "status": "live"}


def test_states_and_errors_recovered_through_the_access_control(deployment):
    """Raw sessions with zenoh.ext's advanced publisher and subscriber (clients.feed): a writer's
    states and a monitor's errors published before a reader's StateFeed exists reach it (history
    of a late joiner), later ones live; a subscriber with heartbeat recovery only gets what was
    published before it subscribed from the publisher's cache; a state whose client_id is not
    its key's owner is refused by the feed."""
    import zenoh.ext as zext

    from clients.feed import StateFeed, declare_state_publisher
    from rfm_server.protocol import codec

    dep = deployment
    a = dep.auth
    leo = dep.session("vehicle-leo")
    states = declare_state_publisher(leo, "rfm/state/vehicle-leo")
    mon = dep.session("monitor")
    errors_pub = declare_state_publisher(mon, f"rfm/error/monitor/leo-{a}")
    for n in range(5):
        states.put(codec.encode(_state(f"leo-{a}", "vehicle-leo", n)))
        errors_pub.put(codec.encode(_error(f"leo-{a}", n)))
    barrier(leo)
    barrier(mon)
    reader = dep.session("display")
    feed = StateFeed(reader, errors_too=True)
    got = Taken(feed)
    try:
        got.until(lambda _: len(got.of("state", f"leo-{a}")) >= 5 and len(got.of("error", f"leo-{a}")) >= 5, 15.0,
                  "the history of the writer's states and the monitor's errors")
        # a subscriber with heartbeat recovery only (no history): the states published before it
        # subscribed come from the publisher's cache, asked for when a heartbeat shows them missed
        import queue

        heard: "queue.Queue[int]" = queue.Queue()
        hb = zext.declare_advanced_subscriber(
            reader, "rfm/state/vehicle-leo",
            lambda s: heard.put(codec.decode(s.payload.to_bytes(), "vehicle_state")["seq"]),
            recovery=zext.RecoveryConfig(heartbeat=True))
        try:
            seqs = {heard.get(timeout=15.0) for _ in range(5)}
            assert seqs == set(range(5)), seqs
            states.put(codec.encode(_state(f"leo-{a}", "vehicle-leo", 5)))
            # on a state claiming another id, on the writer's own key: zenoh lets it through, the feed refuses it
            states.put(codec.encode(_state(f"forged-{a}", "vehicle-earth-sat", 6)))
            states.put(codec.encode(_state(f"leo-{a}", "vehicle-leo", 7)))
            errors_pub.put(codec.encode(_error(f"leo-{a}", 5)))
            got.until(lambda _: {m["seq"] for m in got.of("state", f"leo-{a}")} >= set(range(6)) | {7}
                      and len(got.of("error", f"leo-{a}")) >= 6, 15.0, "the live states and errors")
            assert got.of("state", f"forged-{a}") == [] and feed.malformed == 1
            dep.attempt("a writer's state claiming another client id on its own key (the feed)", True)
            assert {heard.get(timeout=15.0) for _ in range(3)} == {5, 6, 7}
        finally:
            hb.undeclare()
    finally:
        feed.close()
        states.undeclare()
        errors_pub.undeclare()


def _vehicle_and_monitor(dep: Deployment) -> None:
    """A real ``rfm monitor`` and a real ``rfm vehicle`` with their logins (monitor; the demo's
    vehicle-earth-sat): the monitor receives the vehicle's states and publishes errors that a
    reader's StateFeed receives; then the refusals: a reader publishing states and errors, a
    writer on another's state key, a monitor publishing another's state or error, defining a
    frame (raw and through the library)."""
    import signal

    from clients.feed import StateFeed, declare_state_publisher
    from clients.processes import Child
    from rfm_server.frames import errors
    from rfm_server.protocol import codec

    a = dep.auth
    paths = {}
    for identity in ("monitor", "vehicle-earth-sat"):
        paths[identity] = dep.tmp / f"program-{a}-{identity}.json5"
        paths[identity].write_text(json.dumps(dep.zenoh_config(identity)))
    reader = dep.session("display")
    feed = StateFeed(reader, errors_too=True)
    got = Taken(feed)
    summary = dep.tmp / f"monitor-{a}.json"
    cli = [sys.executable, "-m", "clients.programs.cli"]
    procs: list[Child] = []
    try:
        mon = Child(f"monitor-{a}", [*cli, "monitor", "--endpoint", dep.endpoint,
                                     "--zenoh-config", str(paths["monitor"]), "--client-id", "monitor",
                                     "--exit-when-done", "1", "--table-every", "0", "--summary", str(summary)],
                    dep.tmp / f"monitor-{a}.log")
        procs.append(mon)
        mon.wait_line("[monitor] ready", 60)
        veh = Child(f"vehicle-{a}", [*cli, "vehicle", "--name", "earth-sat", "--preset", "earth", "--frames", "plain",
                                     "--endpoint", dep.endpoint, "--zenoh-config", str(paths["vehicle-earth-sat"]),
                                     "--wall-duration", "2",
                                     "--rate", "15", "--quiet"], dep.tmp / f"vehicle-{a}.log")
        procs.append(veh)
        got.until(lambda _: any(m.get("done") for m in got.of("state", "earth-sat"))
                  and any(m["status"] == "done" for m in got.of("error", "earth-sat")), 90.0,
                  "the vehicle's last state and the monitor's error for it")
        assert veh.wait(60) == 0, veh.tail()
        assert mon.wait(60) == 0, mon.tail()
        states = got.of("state", "earth-sat")
        assert {m["client_id"] for m in states} == {"vehicle-earth-sat"} and feed.malformed == 0
        out = json.loads(summary.read_text())
        assert out["vehicles"]["earth-sat"]["states"] >= len(states) > 0 and out["malformed"] == 0, out
        assert out["errors_published"] >= len(got.of("error", "earth-sat")) > 0, out
        last = next(m for m in states if m.get("done"))
        # the refusals, each a message the feed would have queued had zenoh let it through
        forged = [("display", "rfm/state/display", "state", _state(f"forged-r-{a}", "display", 0)),
                  ("display", "rfm/error/display/earth-sat", "error", _error(f"forged-re-{a}", 0)),
                  ("vehicle-leo", "rfm/state/vehicle-earth-sat", "state",
                   {**last, "vehicle": f"forged-w-{a}", "client_id": "vehicle-earth-sat"}),
                  ("monitor", "rfm/state/vehicle-earth-sat", "state",
                   {**last, "vehicle": f"forged-m-{a}", "client_id": "vehicle-earth-sat"}),
                  ("monitor", "rfm/error/display/earth-sat", "error", _error(f"forged-me-{a}", 0)),
                  # action publish (states) is a writer's, report (errors) a monitor's: neither has the other
                  ("monitor", "rfm/state/monitor", "state", _state(f"forged-ms-{a}", "monitor", 0)),
                  ("vehicle-leo", "rfm/error/vehicle-leo/earth-sat", "error", _error(f"forged-we-{a}", 0))]
        senders = {who: dep.session(who) for who in ("display", "vehicle-leo", "monitor")}
        for who, key, _, msg in forged:
            senders[who].put(key, codec.encode(msg))
        adv = declare_state_publisher(senders["display"], "rfm/state/display")  # the advanced publisher too
        adv.put(codec.encode(_state(f"forged-ra-{a}", "display", 0)))
        for s in senders.values():
            barrier(s)
        # what comes after them on every route: the monitor's and the writer's own messages
        own_state = declare_state_publisher(senders["vehicle-leo"], "rfm/state/vehicle-leo")
        own_error = declare_state_publisher(senders["monitor"], f"rfm/error/monitor/after-{a}")
        own_state.put(codec.encode(_state(f"after-{a}", "vehicle-leo", 0)))
        own_error.put(codec.encode(_error(f"after-{a}", 0)))
        got.until(lambda _: got.of("state", f"after-{a}") and got.of("error", f"after-{a}"), 15.0,
                  "the writer's and the monitor's own messages after the forged ones")
        barrier(reader)
        adv.undeclare()
        own_state.undeclare()
        own_error.undeclare()
        for who, key, kind, msg in forged + [("display", "rfm/state/display (advanced publisher)", "state",
                                             {"vehicle": f"forged-ra-{a}"})]:
            dep.attempt(f"{who} {kind} on {key}", got.of(kind, msg["vehicle"]) == [])
        # the monitor defines nothing: zenoh drops the query, the library refuses before sending
        outcome = ask(senders["monitor"], "rfm/define/monitor",
                      {"v": 1, "op": "define", "client_id": "monitor",
                       "frame": {"name": f"monitor-f-{a}", "parent": "earth", "motion": {"kind": "fixed"}}})
        dep.attempt(f"monitor define on rfm/define/monitor: {outcome}", outcome == ("dropped", None))
        monitor = dep.client("monitor")
        assert monitor.role == "monitor" and monitor.access["actions"] == ["read", "report"]
        with pytest.raises(errors.AccessDeniedError):
            monitor.define(f"monitor-f-{a}", "earth", {"kind": "fixed"})
        dep.attempt("monitor define through the library", True)
        assert f"monitor-f-{a}" not in monitor.list_frames()
    finally:
        feed.close()
        for p in reversed(procs):
            p.stop(signal.SIGINT, 20.0)


def test_vehicle_and_monitor_programs_under_usrpwd(deployment):
    """The demo's programs under the user/password configuration (mutual TLS: the slow tier)."""
    if deployment.auth != "usrpwd":
        pytest.skip("mutual TLS: test_vehicle_and_monitor_programs_under_mtls (slow tier)")
    _vehicle_and_monitor(deployment)


@pytest.mark.slow
def test_vehicle_and_monitor_programs_under_mtls(deployment):
    """The demo's programs under the mutual TLS configuration, certificates from make-certs.sh."""
    if deployment.auth != "mtls":
        pytest.skip("user/password: test_vehicle_and_monitor_programs_under_usrpwd")
    _vehicle_and_monitor(deployment)


def test_embedded_default_feed_refuses_a_state_claiming_another_client_id(server_factory, caplog):
    """No authentication: a session may put on any state key, but a StateFeed takes a state only
    from the key of the client id it names (``P/state/<client_id>``): one claiming another id is
    counted as malformed, with one warning line, and not queued."""
    import logging

    import zenoh

    from clients.feed import StateFeed
    from rfm_server.protocol import codec
    from tests.conftest import zenoh_client_config

    figures = _figures("default")
    srv = server_factory()
    reader = zenoh.open(zenoh_client_config(srv.port))
    writer = zenoh.open(zenoh_client_config(srv.port))
    feed = StateFeed(reader)
    try:
        got = Taken(feed)
        barrier(reader)
        writer.put("rfm/state/vehicle-x", codec.encode(_state("x", "vehicle-x", 0)))
        for n in (1, 2):  # the same forged pair twice: counted twice, logged once
            writer.put("rfm/state/vehicle-x", codec.encode(_state("y", "vehicle-y", n)))
        writer.put("rfm/state/vehicle-y", codec.encode(_state("y", "vehicle-y", 3)))
        got.until(lambda _: got.of("state", "y"), 10.0, "vehicle-y's own state")
        got.until(lambda _: got.of("state", "x"), 10.0, "vehicle-x's own state")
        assert [m["seq"] for m in got.of("state", "y")] == [3] and feed.malformed == 2
        warned = [r for r in caplog.records if r.levelno == logging.WARNING and "claims client id" in r.getMessage()]
        assert len(warned) == 1 and "rfm/state/vehicle-x" in warned[0].getMessage(), warned
        for _ in range(2):
            figures["attempts"] += 1
            figures["refused"] += 1
    finally:
        feed.close()
        writer.close()
        reader.close()
