"""Child processes that always end: the one harness of the demo and the tests.

A :class:`Child` runs in its own process group (a session leader), copies its output line by
line into a log file, and lets the parent wait for a line (readiness) or for its exit with a
deadline; :meth:`Child.stop` ends it in every case (the given signal, then SIGTERM, then SIGKILL
to the whole group). :func:`start_server` starts ``python -m rfm_server`` on 127.0.0.1 and
returns once the server has logged its ``ready`` event. Waits are on a condition variable fed
by the reader thread: nothing here sleeps to wait for the network.

>>> with start_server(log_path=Path("server.log")) as srv:          # doctest: +SKIP
...     with connect(srv.endpoint) as rfm:
...         rfm.path("sun", "moon")
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any, Callable

from rfm_server.logs import parse_line as parse_log_line

__all__ = ["port_taken", "free_port", "child_env", "log_event", "parse_log_line", "Child", "ServerProcess", "start_server", "REPO"]

#: the repository's root (the folder holding ``clients`` and ``rfm_server``)
REPO = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (the kernel's choice of an ephemeral port)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child_env(**extra: str) -> dict[str, str]:
    """This process's environment with the repository first on ``PYTHONPATH``, unbuffered
    Python output, ``CI=1`` (no rerun analytics files) and ``extra`` on top."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("CI", "1")
    env.update(extra)
    return env


class Child:
    """One child process in its own process group, its output in ``log_path``.

    Parameters
    ----------
    name : str
        A label for messages.
    cmd : list of str
        The command line.
    log_path : Path or None
        File receiving the output (appended to); None: the output is read and dropped.
    env : dict, optional
        Environment (default :func:`child_env`).
    cwd : Path, optional
        Working directory (default the repository).
    stdin : bool
        Give the child a pipe on stdin (:meth:`send`); otherwise ``/dev/null``.
    split_stderr : bool
        Only stdout is read as lines (:meth:`read_line`, :meth:`wait_line`); stderr goes
        straight to the log file. Default: stderr is merged into stdout.
    **popen : Any
        More :class:`subprocess.Popen` arguments (``preexec_fn``, ``close_fds`` ...).
    """

    def __init__(self, name: str, cmd: list[str], log_path: Path | None, env: dict[str, str] | None = None,
                 cwd: Path | None = None, stdin: bool = False, split_stderr: bool = False, **popen: Any) -> None:
        self.name = name
        self.cmd = list(cmd)
        self.log_path = Path(os.devnull if log_path is None else log_path)
        self._keep = log_path is not None
        self.lines: list[str] = []
        self._taken = 0
        self._cond = threading.Condition()
        self._eof = False
        self._log: IO[bytes] = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            self.cmd, stdin=subprocess.PIPE if stdin else subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=self._log if split_stderr else subprocess.STDOUT, env=env or child_env(),
            cwd=str(cwd or REPO), start_new_session=True, **popen)
        self._reader = threading.Thread(target=self._read, name=f"child-{name}", daemon=True)
        self._reader.start()

    # ------------------------------------------------------------------ output
    def _read(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            self._log.write(raw)
            self._log.flush()
            if not self._keep:
                continue
            with self._cond:
                self.lines.append(raw.decode("utf-8", "replace").rstrip("\r\n"))
                self._cond.notify_all()
        with self._cond:
            self._eof = True
            self._cond.notify_all()

    def text(self) -> str:
        """Everything read from the child so far."""
        with self._cond:
            return "\n".join(self.lines)

    def tail(self, n_chars: int = 3000) -> str:
        return self.text()[-n_chars:]

    def wait_line(self, match: str | Callable[[str], bool], timeout_s: float, what: str | None = None) -> str:
        """The first line (from the start) containing ``match`` (or for which ``match(line)``
        is true), waiting up to ``timeout_s`` seconds; ``what`` names it in the error.

        Raises
        ------
        TimeoutError
            At the deadline, or when the child ended without printing it (with its log tail).
        """
        test = match if callable(match) else (lambda line: match in line)
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._cond:
            while True:
                for line in self.lines[seen:]:
                    if test(line):
                        return line
                seen = len(self.lines)
                left = deadline - time.monotonic()
                if self._eof or left <= 0:
                    why = f"exited with {self.proc.poll()}" if self._eof else f"still running after {timeout_s:g} s"
                    raise TimeoutError(f"{self.name}: {what or repr(match)} not printed ({why}); output:\n"
                                       f"{self._tail_locked()}")
                self._cond.wait(left)

    def _tail_locked(self, n_chars: int = 3000) -> str:
        return "\n".join(self.lines)[-n_chars:]

    def read_line(self, timeout_s: float = 30.0) -> str:
        """The next line not yet returned by :meth:`read_line` (a line protocol on stdout)."""
        with self._cond:
            if not self._cond.wait_for(lambda: len(self.lines) > self._taken or self._eof, timeout_s):
                raise TimeoutError(f"{self.name}: no line within {timeout_s:g} s")
            if len(self.lines) <= self._taken:
                raise EOFError(f"{self.name} ended (rc={self.proc.poll()}); output:\n{self._tail_locked()}")
            self._taken += 1
            return self.lines[self._taken - 1]

    def send(self, line: str) -> None:
        """Write one line to the child's stdin (``stdin=True``)."""
        assert self.proc.stdin is not None, f"{self.name} has no stdin pipe"
        self.proc.stdin.write(line.encode() + b"\n")
        self.proc.stdin.flush()

    def close_stdin(self) -> None:
        """Close the child's stdin (end of input for a child reading it)."""
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            try:
                self.proc.stdin.close()
            except (BrokenPipeError, OSError):
                pass

    # ------------------------------------------------------------------ lifetime
    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def wait(self, timeout_s: float) -> int:
        """The exit code, waiting up to ``timeout_s`` seconds (``TimeoutError`` with the log)."""
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            raise TimeoutError(f"{self.name} still running after {timeout_s:g} s; output:\n{self.tail()}") from None
        self._reader.join(5)
        return rc

    def send_signal(self, sig: int) -> None:
        """Send ``sig`` to the child (not its group)."""
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 15.0, escalate_s: float = 5.0) -> int:
        """End the child: ``sig`` and up to ``timeout_s`` seconds, then SIGTERM, then SIGKILL,
        ``escalate_s`` seconds each; then SIGKILL to whatever is left of its process group.
        Returns the exit code."""
        steps = [(sig, timeout_s)] + [(s, escalate_s) for s in (signal.SIGTERM, signal.SIGKILL) if s != sig]
        for s, wait in steps:
            if self.proc.poll() is not None:
                break
            self.send_signal(s)
            try:
                self.proc.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        rc = self.proc.wait()
        try:  # grandchildren (a wrapper's real binary) must not outlive it
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        self._close_files()
        return rc

    def kill(self) -> int:
        """SIGKILL the child and its group at once (no cleanup at all); the exit code."""
        return self.stop(signal.SIGKILL, 10.0)

    def _close_files(self) -> None:
        self._reader.join(5)
        self.close_stdin()
        if self.proc.stdout is not None and not self._reader.is_alive():
            self.proc.stdout.close()
        self._log.close()

    def __enter__(self) -> "Child":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def log_event(line: str) -> str | None:
    """The ``event`` of a server log line, JSON or text (``rfm-server --log-format``), or None."""
    rec = parse_log_line(line)
    return None if rec is None else rec.get("event")


class ServerProcess(Child):
    """A ``python -m rfm_server`` child listening on ``tcp/127.0.0.1:<port>`` (see
    :func:`start_server`)."""

    def __init__(self, port: int, log_path: Path, args: list[str], prefix: str = "rfm",
                 env: dict[str, str] | None = None) -> None:
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.prefix = prefix
        self.args = list(args)
        cmd = [sys.executable, "-m", "rfm_server", "--listen", self.endpoint, "--prefix", prefix, *self.args]
        super().__init__(f"rfm-server:{port}", cmd, log_path, env=env or child_env(RFM_LOG_LEVEL="INFO"))

    def wait_ready(self, timeout_s: float = 20.0) -> dict[str, Any]:
        """The server's ``ready`` log event (JSON), waiting up to ``timeout_s`` seconds: it is
        logged once every queryable is declared and the server's liveliness token is up."""
        rec = parse_log_line(self.wait_line(lambda line: log_event(line) == "ready", timeout_s, "the 'ready' log event"))
        assert rec is not None
        return rec

    def log_text(self) -> str:
        return self.text()

    def log_events(self) -> list[dict[str, Any]]:
        """The structured log lines so far (JSON or text), each as the JSON format's dict."""
        out = []
        for line in list(self.lines):
            rec = parse_log_line(line)
            if rec is not None:
                out.append(rec)
        return out

    def terminate(self, sig: int = signal.SIGTERM, timeout_s: float = 15.0) -> int:
        """Send ``sig`` and wait (then escalate, see :meth:`Child.stop`); the exit code."""
        return self.stop(sig, timeout_s)


def start_server(*args: str, log_path: Path, port: int | None = None, prefix: str = "rfm",
                 timeout_s: float = 20.0, env: dict[str, str] | None = None) -> ServerProcess:
    """Start ``python -m rfm_server --listen tcp/127.0.0.1:<port> --prefix <prefix> *args`` and
    return it ready (its ``ready`` event logged); a free port unless ``port``.

    Raises
    ------
    TimeoutError
        The server exited or was not ready within ``timeout_s`` seconds (it is then ended).
    """
    srv = ServerProcess(port or free_port(), log_path, list(args), prefix, env)
    try:
        srv.wait_ready(timeout_s)
    except BaseException:
        srv.kill()
        raise
    return srv


def port_taken(port: int) -> bool:
    """Whether TCP ``port`` on 127.0.0.1 cannot be bound now (something listens there)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the viewer binds: TIME_WAIT is no obstacle
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


def write_grid_network(path: Path, groups: int, per_group: int, first: int = 0) -> None:
    """Write a network file for the tests and benchmarks: the default solar system plus ``groups``
    fixed frames ``gNNN`` under the Earth (at ``1e-6 * (g + first)`` along x) with ``per_group``
    fixed frames ``gNNN/sNNN`` each (at ``1e-9 * (s + first)`` along y)."""
    rows = [(REPO / "deploy/frames/solar_system.toml").read_text()]
    for g in range(groups):
        rows.append(f'[[frames]]\nname = "g{g:03d}"\nparent = "earth"\n'
                    f'motion = {{ kind = "fixed", position = [{1e-6 * (g + first)}, 0.0, 0.0] }}\n')
        for s in range(per_group):
            rows.append(f'[[frames]]\nname = "g{g:03d}/s{s:03d}"\nparent = "g{g:03d}"\n'
                        f'motion = {{ kind = "fixed", position = [0.0, {1e-9 * (s + first)}, 0.0] }}\n')
    Path(path).write_text("\n".join(rows))
