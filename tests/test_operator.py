"""Operator mistakes caught at once: one line naming the problem, a non-zero exit, no traceback.

Every program runs as a real process (``python -m clients.programs.cli ...``) on 127.0.0.1 and
free ports; each test asserts a stable part of the message (the option or the name at fault)
and the exit code (``clients/programs/_run.py``: 2 usage, 3 no server, 130 interrupted, 1 a run
that did not do what was asked).
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import time
from typing import Iterator

import pytest

from clients.processes import Child, free_port
from test_tools import _one_line_error, _run  # the programs run as processes, their refusals read alike

CLI = [sys.executable, "-m", "clients.programs.cli"]




@pytest.fixture
def listening() -> Iterator[int]:
    """A port on 127.0.0.1 held by a listening socket (another program)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


# ------------------------------------------------------------------ arguments refused at once
@pytest.mark.parametrize("prog", [["vehicle", "--name", "x"], ["monitor"], ["display", "--save", "x.rrd"]])
def test_endpoint_without_protocol_is_refused_in_one_line(prog, tmp_path):
    rc, out = _run(tmp_path, prog[0], *prog, "--endpoint", "127.0.0.1:7447")
    line = _one_line_error(out)
    assert rc == 2, out
    assert "--endpoint" in line and "'127.0.0.1:7447' is not a zenoh locator" in line and "tcp/127.0.0.1:7447" in line


def test_locator_check(tmp_path):
    from clients.client import check_locator
    from rfm_server.frames.errors import InvalidMessageError

    for ok in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "udp/10.0.0.1:9", "tls/host.example:7447?x=1",
               f"unixsock-stream/{tmp_path}/rfm.sock"):
        assert check_locator(ok) == ok
    for bad in ("127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "", "tcp/:7447x"):
        with pytest.raises(InvalidMessageError) as exc:
            check_locator(bad)
        assert exc.value.field == "endpoint" and repr(bad) in str(exc.value)


def test_messages_are_plain():
    from clients.programs._run import plain

    cargo = os.path.join(os.path.expanduser("~"), ".cargo", "git", "checkouts", "zenoh-9c5", "cc8", "zenoh")
    raw = (f"Unable to connect at {cargo}/src/net/runtime/orchestrator.rs:447. "
           "t = np.float64(29.125), n = np.int64(3)")
    assert plain(raw) == "Unable to connect t = 29.125, n = 3"


def test_server_log_level_unknown(tmp_path):
    rc, out = _run(tmp_path, "server", "server", "--log-level", "chatty")
    line = _one_line_error(out)
    assert rc == 2 and "--log-level" in line and "'chatty'" in line and "INFO" in line, out


def test_demo_unknown_vehicle_is_named_with_the_known_ones(tmp_path):
    rc, out = _run(tmp_path, "demo", "demo", "--vehicles", "helio-if,rocket", "--results", str(tmp_path / "r"))
    line = _one_line_error(out)
    assert rc == 2, out
    assert "unknown vehicle 'rocket'" in line and "helio-plain" in line and "aircraft" in line
    assert not (tmp_path / "r" / "logs" / "server.log").exists()  # nothing was started


def test_demo_serve_port_in_use_is_named(tmp_path, listening):
    rc, out = _run(tmp_path, "demo", "demo", "--serve", "--grpc-port", str(listening), "--web-port", str(free_port()),
                   "--results", str(tmp_path / "r"))
    line = _one_line_error(out)
    assert rc == 2 and f"--grpc-port {listening}" in line and "in use" in line, out


def test_display_serve_port_in_use_is_named(tmp_path, listening):
    rc, out = _run(tmp_path, "display", "display", "--serve", "--grpc-port", str(free_port()), "--web-port",
                   str(listening), "--endpoint", f"tcp/127.0.0.1:{free_port()}")
    line = _one_line_error(out)
    assert rc == 2 and f"--web-port {listening}" in line and "in use" in line, out
    assert "web viewer:" not in out  # no URL printed for a viewer that is not there


def test_display_connect_to_nothing_is_refused_at_start(tmp_path):
    port = free_port()
    rc, out = _run(tmp_path, "display", "display", "--viewer", f"rerun+http://127.0.0.1:{port}/proxy",
                   "--endpoint", f"tcp/127.0.0.1:{free_port()}")
    line = _one_line_error(out)
    assert rc == 2 and "--viewer" in line and f"no viewer listens at 127.0.0.1:{port}" in line and "--save" in line


# ------------------------------------------------------------------ waits: announced, bounded, interruptible
def test_wait_for_a_router_is_announced_at_once_and_bounded(tmp_path):
    t0 = time.monotonic()
    p = Child("monitor", [*CLI, "monitor", "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--wait", "1"],
              tmp_path / "monitor.log")
    try:
        first = p.wait_line("waiting up to", 10)
        assert time.monotonic() - t0 < 8 and "tcp/127.0.0.1:" in first and "1 s" in first
        rc = p.wait(15)
    finally:
        p.stop(signal.SIGKILL, 5.0)
    line = _one_line_error(p.text())
    assert rc == 3 and "cannot open a zenoh session" in line and "within 1 s" in line, p.text()
    assert time.monotonic() - t0 < 12


def _interrupt_when(p: Child, line: str, line_within_s: float, exit_within_s: float,
                    stop_with: signal.Signals = signal.SIGKILL) -> int:
    """Ctrl-C to ``p`` once it printed ``line``; its exit code, which must come within
    ``exit_within_s``. The child is always ended (``stop_with`` first, then harder)."""
    try:
        p.wait_line(line, line_within_s)
        t0 = time.monotonic()
        p.send_signal(signal.SIGINT)
        rc = p.wait(3 * exit_within_s)
        assert time.monotonic() - t0 < exit_within_s
    finally:
        p.stop(stop_with, 30.0 if stop_with == signal.SIGINT else 5.0)
    return rc


def test_ctrl_c_while_waiting_for_the_server_exits_130(tmp_path):
    p = Child("vehicle", [*CLI, "vehicle", "--name", "w", "--endpoint", f"tcp/127.0.0.1:{free_port()}"],
              tmp_path / "vehicle.log")
    rc = _interrupt_when(p, "waiting up to 20 s", 10, exit_within_s=3)
    line = _one_line_error(p.text())
    assert rc == 130 and "interrupted" in line, p.text()


def test_ctrl_c_while_the_demo_starts_exits_130(tmp_path):
    p = Child("demo", [*CLI, "demo", "--duration", "30", "--results", str(tmp_path / "r"), "--recording",
                       str(tmp_path / "d.rrd"), "--quiet"], tmp_path / "demo.log")
    rc = _interrupt_when(p, "[demo] server on", 20, exit_within_s=20, stop_with=signal.SIGINT)
    assert rc == 130, p.text()
    assert "interrupted" in p.text() and "Traceback" not in p.text()


# ------------------------------------------------------------------ with a server
def test_unknown_view_frame_announced_then_exit_2(shared_server, tmp_path):
    t0 = time.monotonic()
    rc, out = _run(tmp_path, "display", "display", "--endpoint", shared_server.endpoint, "--save",
                   str(tmp_path / "d.rrd"), "--view", "v=nosuch", "--view-wait", "0.5")
    assert "frame 'nosuch' of view 'v' is not on the server yet: waiting up to 0.5 s" in out, out
    line = _one_line_error(out)
    assert rc == 2 and "'nosuch'" in line and "sun" in line, out  # the frames there are named
    assert time.monotonic() - t0 < 15


@pytest.mark.slow
def test_unknown_view_frame_wait_respects_duration(shared_server, tmp_path):
    t0 = time.monotonic()
    rc, out = _run(tmp_path, "display", "display", "--endpoint", shared_server.endpoint, "--save",
                   str(tmp_path / "d.rrd"), "--view", "v=nosuch", "--duration", "1.5")
    assert rc == 2 and "waiting up to" in out and "'nosuch'" in _one_line_error(out), out
    assert time.monotonic() - t0 < 12  # not the default 30 s wait


def test_interrupted_vehicle_exits_130(shared_server, tmp_path):
    p = Child("vehicle", [*CLI, "vehicle", "--name", "op-int", "--endpoint", shared_server.endpoint,
                          "--wall-duration", "60"], tmp_path / "vehicle.log")
    rc = _interrupt_when(p, "[op-int] ready", 30, exit_within_s=7)
    assert rc == 130, p.text()
    assert "stopped at step" in p.text() and "interrupted at step" in p.text()


def test_second_vehicle_with_the_same_name_is_refused_first_untouched(shared_server, tmp_path):
    ep = ["--endpoint", shared_server.endpoint]
    first = Child("first", [*CLI, "vehicle", "--name", "twin", *ep, "--wall-duration", "60"], tmp_path / "first.log")
    try:
        first.wait_line("[twin] ready", 30)
        rc, out = _run(tmp_path, "second", "vehicle", "--name", "twin", *ep, "--wall-duration", "60")
        line = _one_line_error(out)
        assert rc == 2 and "a vehicle named 'twin' is already running" in line and "--name" in line, out
        assert "[twin] ready" not in out
        assert first.alive
        n = len(first.lines)
        first.send_signal(signal.SIGINT)
        assert first.wait(20) == 130
    finally:
        first.stop(signal.SIGKILL, 5.0)
    assert "refused" not in first.text() and "failed" not in first.text(), first.text()
    assert "stopped at step" in "\n".join(first.lines[n:])


def test_vehicle_whose_updates_are_all_refused_exits_1(shared_server, monkeypatch, capsys):
    """In-process: the vehicle's body updates go to a frame it does not own (``moon``), so the
    server refuses every one of them (NotOwnerError on ``rfm/refused/<id>``)."""
    from clients.programs import vehicle

    setup = vehicle.Vehicle.setup

    def setup_then_aim_at_the_moon(self):
        setup(self)
        self.body = "moon"

    monkeypatch.setattr(vehicle.Vehicle, "setup", setup_then_aim_at_the_moon)
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        rc = vehicle.main(["--name", "op-refused", "--endpoint", shared_server.endpoint, "--wall-duration", "0.6",
                           "--rate", "10", "--quiet"])
    finally:
        signal.signal(signal.SIGINT, handlers[0])
        signal.signal(signal.SIGTERM, handlers[1])
    err = capsys.readouterr().err
    assert rc == 1, err
    line = [ln for ln in err.splitlines() if ln.startswith("rfm vehicle:")][-1]
    assert "op-refused: all" in line and "updates were refused" in line and "NotOwnerError" in line
    assert len(err.splitlines()) <= 3, err  # the refusals themselves: one line, not one per update


@pytest.mark.slow
def test_display_serve_checks_its_viewer_started(shared_server, tmp_path):
    """``--serve`` on free ports: the URL is printed only once the viewer says it serves, its
    ports are then bound, and its output is in ``--viewer-log`` (not thrown away)."""
    from clients.processes import port_taken

    grpc, web = free_port(), free_port()
    log = tmp_path / "viewer.log"
    p = Child("display", [*CLI, "display", "--endpoint", shared_server.endpoint, "--serve", "--grpc-port", str(grpc),
                          "--web-port", str(web), "--viewer-log", str(log), "--save", str(tmp_path / "d.rrd")],
              tmp_path / "display.log")
    try:
        line = p.wait_line("[display] web viewer:", 40)
        assert f"http://127.0.0.1:{web}/" in line and str(log) in line
        assert port_taken(grpc) and port_taken(web)
        p.wait_line("[display] ready", 30)
        p.send_signal(signal.SIGINT)
        rc = p.wait(40)
    finally:
        p.stop(signal.SIGINT, 20.0)
    assert rc == 130, p.text()
    assert "Hosting a web-viewer" in log.read_text()


def test_ctrl_c_while_the_display_waits_for_its_view_frame_exits_130(shared_server, tmp_path):
    p = Child("display", [*CLI, "display", "--endpoint", shared_server.endpoint, "--save", str(tmp_path / "d.rrd"),
                          "--view", "v=later"], tmp_path / "display.log")
    rc = _interrupt_when(p, "waiting up to 30 s for it", 30, exit_within_s=5)
    assert rc == 130 and "interrupted while waiting for frame 'later'" in _one_line_error(p.text()), p.text()


def test_vehicle_whose_reannouncement_is_refused_after_a_restart_fails(server_factory, tmp_path):
    """The server restarts (no snapshot) with a network file that holds the vehicle's frame name
    (another owner's): its re-announcement is refused, said in one error line at once and in a
    failure line at the end, exit 1."""
    from clients.processes import REPO

    srv = server_factory()
    network = tmp_path / "network.toml"
    network.write_text((REPO / "deploy/frames/solar_system.toml").read_text() + '\n[[frames]]\nname = "op-reann/nav"\n'
                       'parent = "earth"\nmotion = { kind = "fixed", position = [0.0, 0.0, 0.0] }\n')
    veh = Child("veh", [*CLI, "vehicle", "--name", "op-reann", "--endpoint", srv.endpoint, "--wall-duration", "5",
                        "--rate", "10"], tmp_path / "veh.log")
    try:
        veh.wait_line("[op-reann] ready", 30)
        srv.kill()
        srv2 = server_factory("--network", str(network), port=srv.port)
        rc = veh.wait(40)
    finally:
        veh.stop(signal.SIGKILL, 5.0)
    out = veh.text()
    assert rc == 1, out
    said = [ln for ln in out.splitlines() if "re-announcement of 'op-reann/nav'" in ln]
    assert len(said) == 1 and "refused" in said[0], out
    line = [ln for ln in out.splitlines() if "FAILED" in ln]
    assert len(line) == 1 and line[0].startswith("rfm vehicle: op-reann: FAILED") and "op-reann/nav" in line[0], out
    assert "op-reann/body" in line[0], out  # below the refused frame: not re-announced under the other's
    assert "Traceback" not in out
    assert srv2.terminate() == 0
