"""Shared fixtures: free loopback ports, RFM server processes, zenoh sessions, client processes.

Every process comes from :mod:`clients.processes` (its own process group, output in a log file,
readiness waited for as a line with a deadline, always ended at teardown). A server runs as
``python -m rfm_server`` on 127.0.0.1 and a free port; it is ready when it has logged its
``ready`` event. ``shared_server`` is one server per test module, for tests that only add
frames of their own names; ``server`` is a fresh one per test.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import sys
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

import pytest

from clients.processes import REPO, Child, ServerProcess, child_env, free_port, start_server

__all__ = ["REPO", "TESTS", "free_port", "child_env", "zenoh_client_config", "ServerProcess", "Agent"]

TESTS = Path(__file__).resolve().parent
T = TypeVar("T")


def _bytecode_cache() -> None:
    """Where the environment forbids writing bytecode next to the sources
    (``PYTHONDONTWRITEBYTECODE``), the suite keeps it in a cache folder outside the tree instead
    (``PYTHONPYCACHEPREFIX``, ``$XDG_CACHE_HOME/rfm/pycache``, default ``~/.cache``): this
    process, the xdist workers and every child process (servers, programs, agents; they inherit
    the environment) then load the repository's modules compiled, about 0.1 s of CPU less per
    process start (bench/bench_startup.py) and 2.7 s less per worker's collection. Nothing is
    written into the tree. An explicit ``PYTHONPYCACHEPREFIX`` is kept as it is."""
    if not os.environ.get("PYTHONDONTWRITEBYTECODE") or os.environ.get("PYTHONPYCACHEPREFIX"):
        return
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "rfm" / "pycache"
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    del os.environ["PYTHONDONTWRITEBYTECODE"]
    os.environ["PYTHONPYCACHEPREFIX"] = str(cache)
    sys.pycache_prefix = str(cache)
    sys.dont_write_bytecode = False


def _single_threaded_blas() -> None:
    """numpy's OpenBLAS starts a thread per core at import, which costs about 0.07 s of CPU per
    process for nothing here (the tests' matrices are 3x3 to 6x6 and batches of a few
    thousand rows; the workers already fill the cores): one BLAS thread for this process's
    workers and every child, unless the environment chose a number."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


_bytecode_cache()
_single_threaded_blas()


def _tracked(make: Callable[..., T], end: Callable[[T], Any]) -> Iterator[Callable[..., T]]:
    """The body of a factory fixture: yields ``make``, remembering what it made, and ends every
    one with ``end`` at teardown (the last made first)."""
    made: list[T] = []

    def tracked(*args: Any, **kw: Any) -> T:
        made.append(make(*args, **kw))
        return made[-1]

    try:
        yield tracked
    finally:
        for x in reversed(made):
            end(x)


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


def _shared_fixture_keys(item: pytest.Item) -> list[tuple[str, ...]]:
    """One key per instance of a module-, class-, package- or session-scoped fixture of this
    suite (``tests/`` and its modules, not pytest's or a plugin's) that ``item`` uses, and one
    per ``@pytest.mark.shares(name)`` (a per-process cost such as numba's import and kernel
    loads, about 0.8 s, paid once per worker that runs such a test)."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return []
    module = item.nodeid.split("::")[0]
    keys: list[tuple[str, ...]] = [("shares", str(m.args[0])) for m in item.iter_markers("shares")]
    for name in item.fixturenames:
        defs = info.name2fixturedefs.get(name)
        if not defs or not str(defs[-1].baseid).startswith("tests"):
            continue
        scope = defs[-1].scope
        if scope == "module":
            keys.append((name, module))
        elif scope == "class" and item.cls is not None:
            keys.append((name, module, item.cls.__name__))
        elif scope in ("package", "session"):
            keys.append((name,))
    return keys


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The tests that share an instance of a module- or session-scoped fixture (a server, the
    system run, the quick study) are one ``xdist_group``, so that ``--dist loadgroup`` (in
    addopts) runs them on one worker and the fixture is set up once, not once per worker that
    happens to get one of them; the same for the tests marked ``shares`` with one name. Groups are
    the connected sets of tests and fixture instances (or names)."""
    parent: dict[Any, Any] = {}

    def find(x: Any) -> Any:
        parent.setdefault(x, x)
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    item_keys = [_shared_fixture_keys(item) for item in items]
    for keys in item_keys:
        for k in keys[1:]:
            parent[find(k)] = find(keys[0])
    for item, keys in zip(items, item_keys):
        if keys:
            root = find(keys[0])
            item.add_marker(pytest.mark.xdist_group("shared-" + "-".join(root).replace("/", ".")))


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def server_factory(tmp_path: Path) -> Iterator[Any]:
    """``start(*args, port=None, prefix="rfm", timeout_s=20, auth=None)`` -> a ready
    :class:`~clients.processes.ServerProcess`; all ended at teardown. (``auth`` is accepted for
    servers that require zenoh user/password: readiness is the server's own log line.)"""
    n = itertools.count()

    def start(*args: str, port: int | None = None, prefix: str = "rfm", timeout_s: float = 20.0,
              auth: tuple[str, str] | None = None) -> ServerProcess:
        p = port or free_port()
        return start_server(*args, port=p, prefix=prefix, timeout_s=timeout_s,
                            log_path=tmp_path / f"server-{p}-{next(n)}.log")

    yield from _tracked(start, ServerProcess.kill)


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

    yield from _tracked(lambda port: zenoh.open(zenoh_client_config(port)), lambda s: s.close())


@pytest.fixture
def client_factory() -> Iterator[Any]:
    """``make(server, **kw)`` -> a connected :class:`clients.RfmClient`, closed at teardown."""
    from clients import connect

    yield from _tracked(lambda server, **kw: connect(server.endpoint, prefix=server.prefix, **kw), lambda c: c.close())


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
    yield from _tracked(lambda server, client_id: Agent(server.endpoint, client_id, tmp_path / f"agent-{client_id}.log",
                                                       server.prefix), Agent.close)


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Any]:
    """``start(name, *args)`` -> ``python -m clients.programs.cli *args`` as a
    :class:`~clients.processes.Child` (output in ``tmp_path/<name>.log``); every one ended
    (SIGINT first) at teardown."""
    yield from _tracked(lambda name, *args: Child(name, [sys.executable, "-m", "clients.programs.cli", *args],
                                                  tmp_path / f"{name}.log"), lambda p: p.stop(signal.SIGINT, 20.0))


#: the vehicles of the shared end-to-end run: name -> ``rfm vehicle`` arguments. Two heliocentric
#: vehicles on the paper's orbit (plain float32 and intermediate frame, differently rotated
#: navigation frames) and one Earth orbiter in an intermediate frame under the Kepler-moving Earth.
E2E_VEHICLES = {
    "helio-plain": ["--preset", "helio", "--frames", "plain", "--nav-rotation", "20", "--nav-tilt", "10"],
    "helio-if": ["--preset", "helio", "--frames", "intermediate", "--nav-rotation", "-35", "--M", "90"],
    "earth-sat": ["--preset", "earth", "--frames", "intermediate"],
}
#: a vehicle nobody was told about: under Mars, in an intermediate frame, with a fresh name
PROBE_ARGS = ["--preset", "helio", "--parent", "mars", "--a", "0.05", "--e", "0.1", "--mu", "3.2e-7",
              "--sim-duration", "200", "--dt", "0.0078125", "--frames", "intermediate"]


class SystemRun:
    """What one run of the whole system left: processes (ended), their exit codes, the tap's
    messages, the monitor's and display's summaries and the recording, and the server (still
    running, for independent checks)."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.codes: dict[str, int] = {}
        self.texts: dict[str, str] = {}
        self.mon_json = tmp / "mon.json"
        self.disp_json = tmp / "disp.json"
        self.rrd = tmp / "run.rrd"
        self.probe = ""
        self.frames_before: list[str] = []
        self.argv: dict[str, list[str]] = {}
        self.server: ServerProcess | None = None
        self.tap: Any = None

    def check_exit(self, *names: str) -> None:
        for n in names:
            assert self.codes.get(n) == 0, f"{n} exited with {self.codes.get(n)}:\n{self.texts.get(n, '')[-3000:]}"


@pytest.fixture(scope="session")
def system_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SystemRun]:
    """One run of server, error monitor, display and four vehicles as separate processes over
    loopback (about 6 s wall), shared by the end-to-end and discovery tests. The monitor and
    the display start before any vehicle exists, with no vehicle or frame name given; a tap
    subscribes to the same states and errors."""
    import uuid

    import zenoh

    from _wait import Tap
    from clients import connect

    run = SystemRun(tmp_path_factory.mktemp("system-run"))
    tmp = run.tmp
    srv = run.server = start_server("--snapshot", str(tmp / "snap.msgpack"), log_path=tmp / "server.log")
    children: list[Child] = []

    def start(name: str, *args: str) -> Child:
        run.argv[name] = list(args)
        p = Child(name, [sys.executable, "-m", "clients.programs.cli", *args], tmp / f"{name}.log")
        children.append(p)
        return p

    session = zenoh.open(zenoh_client_config(srv.port))
    try:
        run.tap = Tap(session)
        run.probe = f"probe-{uuid.uuid4().hex[:6]}"
        with connect(srv.endpoint, client_id="system-run-before") as c:
            run.frames_before = c.list_frames()
        ep = ["--endpoint", srv.endpoint]
        n_veh = str(len(E2E_VEHICLES) + 1)
        mon = start("monitor", "monitor", *ep, "--exit-when-done", n_veh, "--summary", str(run.mon_json),
                    "--table-every", "0")
        disp = start("display", "display", *ep, "--exit-when-done", n_veh, "--save", str(run.rrd), "--view",
                     "helio=sun:AU", "--view", "earth=earth:km:50000", "--summary", str(run.disp_json))
        mon.wait_line("[monitor] ready", 60)
        disp.wait_line("[display] ready", 60)
        vehicles = [start(n, "vehicle", "--name", n, *ep, *a, "--wall-duration", "2", "--rate", "15", "--quiet")
                    for n, a in [*E2E_VEHICLES.items(), (run.probe, PROBE_ARGS)]]
        for p in [*vehicles, mon, disp]:
            try:
                run.codes[p.name] = p.wait(120)
            except TimeoutError:
                run.codes[p.name] = p.stop(signal.SIGINT, 20.0)
            run.texts[p.name] = p.text()
        run.tap.close()
        yield run
    finally:
        for p in reversed(children):
            p.stop(signal.SIGINT, 20.0)
        session.close()
        srv.kill()
