"""Two primaries in a partition, in network namespaces: the term rule that stops the old one
(a client's higher term is refused; the old primary steps down once it sees the new one's token).

Three namespaces made by the test: ``a`` and ``b`` (a server each), ``c`` (clients), and a veth
link for each pair (a-b, a-c, b-c). The servers' zenoh lease is 1 s, so a link taken down is
noticed within about a second. Skipped, with the reason, where namespaces cannot be made.
"""

from __future__ import annotations

import json
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Iterator

import pytest

from clients.processes import REPO, Child, child_env, parse_log_line
from test_netns import netns_unavailable

pytestmark = pytest.mark.slow

SUBNETS = {"ab": "10.77.1", "ac": "10.77.2", "bc": "10.77.3"}  # host .1 is the first letter's, .2 the second's


def _ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    assert r.returncode == 0, f"ip {' '.join(args)}: {r.stderr or r.stdout}"


class Net:
    """The namespaces and links of one test run (all removed by :meth:`down`)."""

    def __init__(self) -> None:
        self.rid = secrets.token_hex(3)
        self.ns = {h: f"rfm-{self.rid}-{h}" for h in "abc"}
        for n in self.ns.values():
            _ip("netns", "add", n)
            _ip("-n", n, "link", "set", "lo", "up")
        for pair, net in SUBNETS.items():
            x, y = pair
            _ip("-n", self.ns[x], "link", "add", self.dev(x, pair), "type", "veth", "peer", "name", self.dev(y, pair),
                "netns", self.ns[y])
            _ip("-n", self.ns[x], "addr", "add", f"{net}.1/24", "dev", self.dev(x, pair))
            _ip("-n", self.ns[y], "addr", "add", f"{net}.2/24", "dev", self.dev(y, pair))
            self.link(pair, True)

    def dev(self, host: str, pair: str) -> str:
        return f"v{self.rid}{pair}{host}"

    def addr(self, host: str, pair: str) -> str:
        return f"{SUBNETS[pair]}.{1 if pair[0] == host else 2}"

    def link(self, pair: str, up: bool) -> None:
        """Take the link of ``pair`` (e.g. ``"ab"``) up or down, at both ends."""
        for h in pair:
            _ip("-n", self.ns[h], "link", "set", self.dev(h, pair), "up" if up else "down")

    def exec(self, host: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host]]

    def down(self) -> None:
        for n in self.ns.values():
            subprocess.run(["ip", "netns", "del", n], capture_output=True, timeout=20)


@pytest.fixture
def net() -> Iterator[Net]:
    why = netns_unavailable()
    if why:
        pytest.skip(f"network namespaces unavailable: {why}")
    n = Net()
    yield n
    n.down()


def zconf(path: Path, mode: str, connect: list[str]) -> str:
    path.write_text(json.dumps({
        "mode": mode, "connect": {"endpoints": connect}, "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": 1000, "keep_alive": 4}}}}))
    return str(path)


class Proc(Child):
    def events(self, event: str, **fields: Any) -> list[dict[str, Any]]:
        out = []
        for line in list(self.lines):
            rec = parse_log_line(line)
            if rec is not None and rec.get("event") == event and all(rec.get(k) == v for k, v in fields.items()):
                out.append(rec)
        return out

    def wait_event(self, event: str, timeout_s: float = 20.0, **fields: Any) -> dict[str, Any]:
        def match(line: str) -> bool:
            rec = parse_log_line(line)
            return rec is not None and rec.get("event") == event and all(rec.get(k) == v for k, v in fields.items())

        rec = parse_log_line(self.wait_line(match, timeout_s, f"log event {event} {fields}"))
        assert rec is not None
        return rec


class ClientProc(Child):
    def call(self, op: str, **kw: Any) -> dict[str, Any]:
        self.send(json.dumps({"op": op, **kw}))
        return json.loads(self.read_line(30.0))


def test_partitioned_primaries_the_old_term_refuses_a_client_of_the_new_and_steps_down_when_healed(net, tmp_path):
    procs: list[Child] = []

    def server(host: str, *args: str) -> Proc:
        conf = zconf(tmp_path / f"{host}.json5", "peer", [])
        p = Proc(f"server-{host}", [*net.exec(host), sys.executable, "-m", "rfm_server", "--zenoh-config", conf,
                                    "--listen", "tcp/0.0.0.0:7447", "--server-id", host,
                                    "--snapshot", str(tmp_path / f"{host}.snap"), *args],
                 tmp_path / f"server-{host}.log", env=child_env(RFM_LOG_LEVEL="INFO"))
        procs.append(p)
        return p

    def client(cid: str, *servers: tuple[str, str]) -> ClientProc:
        conf = zconf(tmp_path / f"{cid}.json5", "client", [f"tcp/{net.addr(h, pair)}:7447" for h, pair in servers])
        c = ClientProc(cid, [*net.exec("c"), sys.executable, str(REPO / "tests" / "standby_client.py"), conf, cid],
                       tmp_path / f"{cid}.log", stdin=True, split_stderr=True)
        procs.append(c)
        assert json.loads(c.read_line(30.0)).get("ready")
        return c

    try:
        net.link("ac", False)  # the mover reaches b only, at first
        a = server("a")
        a.wait_event("ready", term=1)
        b = server("b", "--connect", f"tcp/{net.addr('a', 'ab')}:7447", "--standby")
        b.wait_event("standby_synced", primary="a")
        a.wait_event("standby_in_sync", standby="b")
        mover = client("mover", ("b", "bc"), ("a", "ac"))
        r = mover.call("define", name="m1", parent="earth", position=[1.0, 0.0, 0.0])
        assert "result" in r, r
        assert mover.call("term")["result"] == {"term": 1, "server_id": "a"}

        # partition a | b: b takes over (term 2); a, alone, stays primary of term 1
        net.link("ab", False)
        took = b.wait_event("took_over", from_primary="a")
        assert took["term"] == 2
        assert not a.events("stepped_down")
        r = mover.call("define", name="m2", parent="earth", position=[2.0, 0.0, 0.0])
        assert "result" in r, r
        assert mover.call("term")["result"] == {"term": 2, "server_id": "b"}

        # a client of a's side only, that never saw term 2: a accepts its write. This is what the
        # term rule does not cover (two partitions, each with its own clients)
        net.link("ac", True)
        other = client("other", ("a", "ac"))
        r = other.call("define", name="o1", parent="earth", position=[3.0, 0.0, 0.0])
        assert "result" in r, r
        assert other.call("term")["result"]["term"] == 1

        # the mover moves to a's side: its write names term 2, a refuses it (no server of term 2
        # is live on its side) and stays primary: a client's term deposes nobody
        net.link("bc", False)
        deadline = time.monotonic() + 20
        while mover.call("term")["result"]["server_id"] != "a":  # its session back, through a
            assert time.monotonic() < deadline, "the mover did not reach a"
            mover.call("wait_server", server_id="a", timeout_s=1.0)
        # its writes there (the re-announcement of its frames at the new server id, m3) name
        # term 2: a refuses them (code 19, field term), applies nothing and stays primary
        r = mover.call("define", name="m3", parent="earth", position=[4.0, 0.0, 0.0])
        assert r.get("error", {}).get("code") == 19, r  # no server of term 2 on its side: not applied
        refusal = a.wait_event("refused", code=19, field="term", client_id="mover")
        assert refusal["error"] == "NotPrimaryError", a.tail()
        assert "no server of term 2 is live" in refusal["message"], refusal
        assert not a.events("defined", name="m3")
        assert not a.events("stepped_down")
        assert other.call("term")["result"] == {"term": 1, "server_id": "a"}  # a still serves its side

        # healed: a sees b's term-2 token and steps down

        net.link("ab", True)
        net.link("bc", True)
        down = a.wait_event("stepped_down", timeout_s=30)
        assert down["term"] == 1 and "primary b of term 2 is live" in down["reason"], down
        # a follows b, the primary of term 2, and takes its state
        a.wait_event("standby_synced", primary="b", term=2, timeout_s=30)
        r = mover.call("define", name="m4", parent="earth", position=[5.0, 0.0, 0.0])
        assert "result" in r, r
        st = mover.call("status")["result"]
        assert st["server_id"] == "b" and st["term"] == 2
        names = set(mover.call("frames")["result"])
        assert {"m1", "m2", "m4"} <= names and "m3" not in names
    finally:
        for p in procs:
            if isinstance(p, ClientProc) and p.alive:
                try:
                    p.call("exit")
                except (EOFError, TimeoutError, BrokenPipeError, json.JSONDecodeError):
                    pass
            p.stop(signal.SIGTERM, 10.0)
