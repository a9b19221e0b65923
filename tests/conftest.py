"""Shared fixtures: free loopback ports, RFM server processes, zenoh sessions.

Every server runs as a separate process (``python -m rfm_server``) on 127.0.0.1 and a port
chosen free for the test; readiness is a ``<prefix>/status`` reply, waited for with a deadline.
Teardown ends every child process started here and closes every session opened here.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any, Iterator

import pytest

REPO = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("RFM_LOG_LEVEL", "INFO")
    return env


def zenoh_client_config(port: int, auth: tuple[str, str] | None = None) -> Any:
    import zenoh

    conf = zenoh.Config()
    if auth is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": auth[0], "password": auth[1]}))
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


class ServerProcess:
    """One ``python -m rfm_server`` child on 127.0.0.1:``port``; logs go to ``log_path``."""

    def __init__(self, port: int, log_path: Path, args: list[str], prefix: str = "rfm",
                 auth: tuple[str, str] | None = None) -> None:
        self.auth = auth
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.log_path = log_path
        self.args = args
        self.prefix = prefix
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, timeout_s: float = 20.0) -> "ServerProcess":
        cmd = [sys.executable, "-m", "rfm_server", "--listen", self.endpoint, "--prefix", self.prefix, *self.args]
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=self._log, env=child_env(), cwd=str(REPO))
        self.wait_ready(timeout_s)
        return self

    def wait_ready(self, timeout_s: float = 20.0) -> dict[str, Any]:
        """Query ``<prefix>/status`` until it answers (deadline ``timeout_s``)."""
        import zenoh

        from rfm_server.protocol import codec

        from _wait import poll_until

        last = ["no attempt"]

        def attempt() -> dict[str, Any] | None:
            assert self.proc is not None
            if self.proc.poll() is not None:
                raise RuntimeError(f"rfm server exited with {self.proc.returncode}; log:\n{self.log_text()[-3000:]}")
            try:  # a client session refuses to open until the server listens: no event to wait on
                with zenoh.open(zenoh_client_config(self.port, self.auth)) as s:
                    for r in s.get(f"{self.prefix}/status", payload=codec.encode({"v": 1}), timeout=1.0):
                        if r.ok is not None:
                            return codec.unpack(r.ok.payload.to_bytes())
            except zenoh.ZError as exc:  # the server is not listening yet
                last[0] = str(exc)
            return None

        try:
            return poll_until(attempt, timeout_s, f"rfm server on {self.endpoint}", 0.05)
        except AssertionError:
            raise TimeoutError(f"rfm server on {self.endpoint} not ready after {timeout_s} s ({last[0]})") from None

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def log_events(self) -> list[dict[str, Any]]:
        out = []
        for line in self.log_text().splitlines():
            line = line.strip()
            if line.startswith("{"):
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    pass
        return out

    def terminate(self, sig: int = signal.SIGTERM, timeout_s: float = 15.0) -> int:
        """Send ``sig`` and wait; returns the exit code."""
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL (no cleanup at all)."""
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self._log.close()

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def server_factory(tmp_path: Path) -> Iterator[Any]:
    """``start(*args, port=None, prefix="rfm", auth=None)`` -> a ready :class:`ServerProcess`
    (``auth``: zenoh user/password for the readiness query); all ended at teardown."""
    started: list[ServerProcess] = []

    def start(*args: str, port: int | None = None, prefix: str = "rfm", timeout_s: float = 20.0,
              auth: tuple[str, str] | None = None) -> ServerProcess:
        p = port or free_port()
        sp = ServerProcess(p, tmp_path / f"server-{p}-{len(started)}.log", list(args), prefix, auth)
        started.append(sp)
        return sp.start(timeout_s)

    yield start
    for sp in started:
        if sp.alive:
            sp.kill()


@pytest.fixture
def server(server_factory: Any) -> ServerProcess:
    """A server with the default example network (deploy/frames/solar_system.toml)."""
    return server_factory()


@pytest.fixture
def session_factory() -> Iterator[Any]:
    """``open(port)`` -> a zenoh client session to 127.0.0.1:port, closed at teardown."""
    import zenoh

    opened: list[Any] = []

    def open_(port: int) -> Any:
        s = zenoh.open(zenoh_client_config(port))
        opened.append(s)
        return s

    yield open_
    for s in opened:
        s.close()


@pytest.fixture
def client_factory() -> Iterator[Any]:
    """``make(server, **kw)`` -> a connected :class:`clients.RfmClient`, closed at teardown."""
    from clients import connect

    made: list[Any] = []

    def make(server: ServerProcess, **kw: Any) -> Any:
        c = connect(server.endpoint, prefix=server.prefix, **kw)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


class Agent:
    """A client process (``tests/agent.py``) driven by JSON lines on stdin/stdout."""

    def __init__(self, endpoint: str, client_id: str, prefix: str = "rfm") -> None:
        self.proc = subprocess.Popen(
            [sys.executable, str(TESTS / "agent.py"), endpoint, client_id, prefix],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None, env=child_env(), cwd=str(REPO),
        )
        self.client_id = client_id
        hello = self.read()
        assert hello.get("ready"), hello

    def read(self) -> dict[str, Any]:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"agent {self.client_id} ended (rc={self.proc.poll()})")
        return json.loads(line)

    def call(self, op: str, **kw: Any) -> Any:
        assert self.proc.stdin is not None
        self.proc.stdin.write((json.dumps({"op": op, **kw}) + "\n").encode())
        self.proc.stdin.flush()
        reply = self.read()
        if "error" in reply:
            raise RuntimeError(f"agent {self.client_id}: {reply['error']}")
        return reply.get("result")

    def close(self) -> int:
        if self.proc.poll() is None:
            try:
                self.call("exit")
            except (RuntimeError, BrokenPipeError, json.JSONDecodeError):
                pass
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


@pytest.fixture
def agent_factory() -> Iterator[Any]:
    made: list[Agent] = []

    def make(server: ServerProcess, client_id: str) -> Agent:
        a = Agent(server.endpoint, client_id, server.prefix)
        made.append(a)
        return a

    yield make
    for a in made:
        a.close() if a.proc.poll() is None else None
        a.kill()
