"""Shared fixtures: free loopback ports, RFM server processes, zenoh sessions, client processes.

Every process comes from :mod:`clients.processes` (its own process group, output in a log file,
readiness waited for as a line with a deadline, always ended at teardown). A server runs as
``python -m rfm_server`` on 127.0.0.1 and a free port; it is ready when it has logged its
``ready`` event. ``shared_server`` is one server per test module, for tests that only add
frames of their own names; ``server`` is a fresh one per test.
"""

from __future__ import annotations

import json
import signal
import sys
from pathlib import Path
from typing import Any, Iterator

import pytest

from clients.processes import REPO, Child, ServerProcess, child_env, free_port, start_server

__all__ = ["REPO", "TESTS", "free_port", "child_env", "zenoh_client_config", "ServerProcess", "Agent"]

TESTS = Path(__file__).resolve().parent


def zenoh_client_config(port: int, auth: tuple[str, str] | None = None) -> Any:
    """A zenoh client-mode config to tcp/127.0.0.1:``port`` (no scouting), with user/password."""
    import zenoh

    conf = zenoh.Config()
    if auth is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": auth[0], "password": auth[1]}))
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def server_factory(tmp_path: Path) -> Iterator[Any]:
    """``start(*args, port=None, prefix="rfm", timeout_s=20, auth=None)`` -> a ready
    :class:`~clients.processes.ServerProcess`; all ended at teardown. (``auth`` is accepted for
    servers that require zenoh user/password: readiness is the server's own log line.)"""
    started: list[ServerProcess] = []

    def start(*args: str, port: int | None = None, prefix: str = "rfm", timeout_s: float = 20.0,
              auth: tuple[str, str] | None = None) -> ServerProcess:
        p = port or free_port()
        sp = start_server(*args, port=p, prefix=prefix, timeout_s=timeout_s,
                          log_path=tmp_path / f"server-{p}-{len(started)}.log")
        started.append(sp)
        return sp

    yield start
    for sp in started:
        sp.kill()


@pytest.fixture
def server(server_factory: Any) -> ServerProcess:
    """A fresh server with the default example network (deploy/frames/solar_system.toml)."""
    return server_factory()


@pytest.fixture(scope="module")
def shared_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """One server with the default example network for the whole test module: tests using it
    define frames under names of their own and never stop it."""
    srv = start_server(log_path=tmp_path_factory.mktemp("shared-server") / "server.log")
    try:
        yield srv
    finally:
        srv.kill()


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


class Agent(Child):
    """A client process (``tests/agent.py``) driven by JSON lines on stdin/stdout."""

    def __init__(self, endpoint: str, client_id: str, log_path: Path, prefix: str = "rfm") -> None:
        super().__init__(f"agent-{client_id}", [sys.executable, str(TESTS / "agent.py"), endpoint, client_id, prefix],
                         log_path, stdin=True, split_stderr=True)
        self.client_id = client_id
        hello = self.read()
        assert hello.get("ready"), hello

    def read(self, timeout_s: float = 30.0) -> dict[str, Any]:
        try:
            return json.loads(self.read_line(timeout_s))
        except EOFError as exc:
            raise RuntimeError(f"agent {self.client_id} ended: {exc}") from None

    def call(self, op: str, **kw: Any) -> Any:
        self.send(json.dumps({"op": op, **kw}))
        reply = self.read()
        if "error" in reply:
            raise RuntimeError(f"agent {self.client_id}: {reply['error']}")
        return reply.get("result")

    def close(self) -> int:
        """Ask the agent to exit and wait for it (ended by force past the deadline)."""
        if self.alive:
            try:
                self.call("exit")
            except (RuntimeError, BrokenPipeError, TimeoutError, json.JSONDecodeError):
                pass
            try:
                self.wait(15.0)
            except TimeoutError:
                pass
        return self.stop(signal.SIGTERM, 5.0)


@pytest.fixture
def agent_factory(tmp_path: Path) -> Iterator[Any]:
    """``make(server, client_id)`` -> a ready :class:`Agent`; all ended at teardown."""
    made: list[Agent] = []

    def make(server: ServerProcess, client_id: str) -> Agent:
        a = Agent(server.endpoint, client_id, tmp_path / f"agent-{client_id}.log", server.prefix)
        made.append(a)
        return a

    yield make
    for a in made:
        a.close()


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Any]:
    """``start(name, *args)`` -> ``python -m clients.programs.cli *args`` as a
    :class:`~clients.processes.Child` (output in ``tmp_path/<name>.log``); every one ended
    (SIGINT first) at teardown."""
    started: list[Child] = []

    def start(name: str, *args: str) -> Child:
        p = Child(name, [sys.executable, "-m", "clients.programs.cli", *args], tmp_path / f"{name}.log")
        started.append(p)
        return p

    yield start
    for p in reversed(started):
        p.stop(signal.SIGINT, 20.0)
