"""The command lines themselves: ``--version`` everywhere, every option with help that
tells its default, one meaning per option name across commands, and the server's log format
(``--log-format text|json``, text on a terminal by default) with readiness read in both formats.

The parsers are walked in-process (``rfm X --help`` through each program's ``main``); the entry
points, the log formats and the terminal default are checked on real processes.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import pty
import re
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest

from clients.processes import REPO, child_env, free_port, log_event, parse_log_line, start_server
from clients.programs import cli
from rfm_server.__main__ import package_version
from rfm_server.logs import JsonFormatter, TextFormatter, default_format, parse_line

BIN = Path(sys.executable).parent
FLAGS = (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._CountAction, argparse._HelpAction,
         argparse._VersionAction, argparse._StoreConstAction, argparse._AppendConstAction)


def _parsers() -> list[tuple[str, argparse.ArgumentParser]]:
    """(``rfm X [SUB]``, parser) for every command of ``rfm`` and each sub-command of theirs."""
    out = []

    def walk(name: str, p: argparse.ArgumentParser) -> None:
        out.append((name, p))
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for sub, sp in a.choices.items():
                    walk(f"{name} {sub}", sp)

    for name, (module, _) in cli._COMMANDS.items():
        walk(name, importlib.import_module(module).build_parser())
    return out


def _options(p: argparse.ArgumentParser) -> list[argparse.Action]:
    """The options a user sees (not -h, not a hidden deprecated alias)."""
    return [a for a in p._actions if a.option_strings and not isinstance(a, argparse._HelpAction)
            and a.help is not argparse.SUPPRESS]


def _flat(text: str) -> str:
    return " ".join(text.split())


def _bare(text: str) -> str:
    """``text`` without white space: argparse wraps lines at spaces and after hyphens."""
    return re.sub(r"\s+", "", text)


def _main_exit(name: str, argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    module = importlib.import_module(cli._COMMANDS[name][0])
    with pytest.raises(SystemExit) as exc:
        module.main(argv)
    return exc.value.code or 0, capsys.readouterr().out


# ------------------------------------------------------------------------------------ --version


def test_version_of_the_entry_points_is_the_package_version():
    from importlib import metadata

    version = metadata.version("rfm")
    assert package_version() == version
    for cmd, prog in ([str(BIN / "rfm"), "--version"], "rfm"), ([str(BIN / "rfm-server"), "--version"], "rfm-server"), \
            ([str(BIN / "rfm"), "vehicle", "--version"], "rfm vehicle"):
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=child_env())
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip() == f"{prog} {version}", (cmd, r.stdout, r.stderr)


@pytest.mark.parametrize("name", list(cli._COMMANDS))
def test_every_command_has_version(name, capsys):
    rc, out = _main_exit(name, ["--version"], capsys)
    prog = "rfm-server" if name == "server" else f"rfm {name}"
    assert rc == 0 and out.strip() == f"{prog} {package_version()}"


def test_version_falls_back_to_the_package_constant(monkeypatch):
    from importlib import metadata

    import rfm_server

    def missing(_name):
        raise metadata.PackageNotFoundError("rfm")

    monkeypatch.setattr(metadata, "version", missing)
    assert package_version() == rfm_server.__version__


# ------------------------------------------------------------------------------------ help texts


@pytest.mark.parametrize("name", list(cli._COMMANDS))
def test_help_of_every_option_tells_its_default(name, capsys):
    """``rfm X --help`` as shown: every option has help, and an option with a default other than
    None (not a flag) shows that default."""
    rc, shown = _main_exit(name, ["--help"], capsys)
    assert rc == 0
    shown = _flat(shown)
    for cmd, p in _parsers():
        if cmd.split()[0] != name:
            continue
        if cmd != name:  # a sub-command: its own --help
            rc, sub = _main_exit(name, [*cmd.split()[1:], "--help"], capsys)
            assert rc == 0
            text = _bare(sub)
        else:
            text = _bare(shown)
        fmt = p._get_formatter()
        for a in _options(p):
            opt = "/".join(a.option_strings)
            assert a.help and a.help.strip(), f"rfm {cmd}: {opt} has no help"
            expanded = _flat(fmt._expand_help(a))
            assert _bare(expanded) in text, f"rfm {cmd}: the help of {opt} is not shown as {expanded!r}"
            if a.default is None or isinstance(a, FLAGS) or a.default is argparse.SUPPRESS:
                continue
            default = a.default if not isinstance(a.default, (list, tuple)) else " ".join(map(str, a.default))
            told = {f"{default}"} | ({f"{default:g}"} if isinstance(default, float) else set())
            assert any(t in expanded for t in told) and "default" in expanded, \
                f"rfm {cmd}: the help of {opt} does not tell its default {a.default!r}: {expanded!r}"
        for a in p._actions:
            if a.option_strings or isinstance(a, argparse._SubParsersAction):
                continue
            assert a.help, f"rfm {cmd}: the argument {a.metavar or a.dest} has no help"


def test_rfm_server_help_as_a_process_tells_defaults_and_log_levels():
    r = subprocess.run([str(BIN / "rfm-server"), "--help"], capture_output=True, text=True, timeout=60,
                       env=child_env())
    assert r.returncode == 0, r.stderr
    text = _flat(r.stdout)
    for needle in ("--network FILE.toml", "--log-format {text,json}", "(default: rfm)",
                   "DEBUG, INFO, WARNING, ERROR, CRITICAL", "(default: answer)", "--version"):
        assert needle in text, needle
    assert "--frames" not in text  # the deprecated alias is accepted, not advertised


def test_rfm_usage_lists_every_command_and_version(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(f"  {name} " in out for name in cli._COMMANDS) and "--version" in out


# ------------------------------------------------------------------------------------ option names


def _kind(a: argparse.Action) -> str:
    """What an option takes: nothing (a flag), a choice, or what its type makes of a number."""
    if isinstance(a, FLAGS):
        return "flag"
    if a.choices is not None:
        return "choice"
    if a.type is None:
        return "str"
    try:
        return type(a.type("1")).__name__
    except (argparse.ArgumentTypeError, ValueError, TypeError):
        return getattr(a.type, "__name__", str(a.type))


def test_one_meaning_per_option_name():
    """An option name used by several commands takes the same kind of value with the same metavar
    (the zenoh endpoint, a frame name, seconds...)."""
    seen: dict[str, list[tuple[str, argparse.Action]]] = {}
    for cmd, p in _parsers():
        for a in _options(p):
            for o in a.option_strings:
                if o != "--version":
                    seen.setdefault(o, []).append((cmd, a))
    for opt, uses in seen.items():
        kinds = {(_kind(a), a.metavar) for _, a in uses}
        if {k for k, _ in kinds} == {"choice"}:
            continue  # e.g. --mode: the server's zenoh modes include router
        assert len(kinds) == 1, f"{opt} takes different things: " + "; ".join(
            f"rfm {cmd}: {_kind(a)} {a.metavar} ({a.help})" for cmd, a in uses)
    # the renamed ones: each old name now has one meaning
    assert [c for c, _ in seen["--frames"]] == ["vehicle"]
    assert [c for c, _ in seen["--connect"]] == ["server"]
    assert "--network" in seen and "--viewer" in seen and "--sim-duration" in seen


def test_deprecated_aliases_still_work_with_one_line(capsys):
    from clients.programs import display, vehicle
    from rfm_server import __main__ as server

    args = server.build_parser().parse_args(["--frames", "none"])
    assert args.network == "none"
    args = vehicle.build_parser().parse_args(["--name", "v", "--duration", "12.5"])
    assert args.duration == 12.5
    args = display.build_parser().parse_args(["--connect", "rerun+http://127.0.0.1:9876/proxy"])
    assert args.connect == "rerun+http://127.0.0.1:9876/proxy"
    err = capsys.readouterr().err.splitlines()
    assert err == ["rfm-server: --frames is deprecated, use --network (same meaning)",
                   "rfm vehicle: --duration is deprecated, use --sim-duration (same meaning)",
                   "rfm display: --connect is deprecated, use --viewer (same meaning)"]


def test_connection_options_are_the_same_in_every_client_program():
    want = ["--endpoint", "--mode", "--prefix", "--zenoh-config", "--wait"]
    for cmd, p in _parsers():
        names = {o for a in p._actions for o in a.option_strings}
        if "--endpoint" in names:
            assert set(want) <= names, (cmd, sorted(names))


# ------------------------------------------------------------------------------------ log format


def _record(event: str, level: int = logging.INFO, **fields) -> logging.LogRecord:
    rec = logging.LogRecord("rfm.server", level, __file__, 1, event, None, None)
    rec.fields = fields  # type: ignore[attr-defined]
    return rec


def test_text_lines_read_back_as_the_json_lines():
    fields = {"prefix": "lab/rfm", "n": 3, "x": 0.25, "none": None, "ok": True, "msg": 'a "quoted" = text',
              "ids": ["a b", "c"], "num_text": "123", "empty": "", "nested": {"k": [1, 2]}}
    rec = _record("refused", logging.WARNING, **fields)
    text, js = TextFormatter().format(rec), json.loads(JsonFormatter().format(rec))
    assert "\n" not in text and re.match(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z WARNING refused prefix=lab/rfm n=3 ",
                                        text), text
    back = parse_line(text)
    assert back is not None and abs(back.pop("ts") - js.pop("ts")) < 1e-3
    assert back == js
    assert parse_line(JsonFormatter().format(rec))["event"] == "refused"
    assert parse_line("rfm-server: --frames is deprecated, use --network") is None and log_event("hello") is None


def test_default_format_is_text_only_on_a_terminal(monkeypatch):
    monkeypatch.delenv("RFM_LOG_FORMAT", raising=False)

    class Stream:
        def __init__(self, tty: bool) -> None:
            self.tty = tty

        def isatty(self) -> bool:
            return self.tty

    assert default_format(Stream(True)) == "text" and default_format(Stream(False)) == "json"
    monkeypatch.setenv("RFM_LOG_FORMAT", "json")
    assert default_format(Stream(True)) == "json"


def test_server_text_log_ready_line_read_and_json_by_default_on_a_pipe(tmp_path):
    """Real servers: ``--log-format text`` (given with the deprecated ``--frames``) is ready by its
    text ``ready`` line; without the option, on a pipe, the lines are JSON."""
    env = child_env(RFM_LOG_LEVEL="INFO")
    env.pop("RFM_LOG_FORMAT", None)
    text_srv = start_server("--log-format", "text", "--frames", "none", log_path=tmp_path / "text.log", env=env)
    try:
        json_srv = start_server("--network", "none", log_path=tmp_path / "json.log", env=env)
    except BaseException:
        text_srv.kill()
        raise
    try:
        ready = text_srv.wait_ready(5)
        assert ready["event"] == "ready" and ready["listen"] == [text_srv.endpoint] and ready["loaded_from"] == "empty"
        [line] = [ln for ln in text_srv.lines if log_event(ln) == "ready"]
        assert re.match(r"^\d{4}-\d\d-\d\dT[\d:.]+Z INFO +ready prefix=rfm ", line), line
        assert "rfm-server: --frames is deprecated, use --network (same meaning)" in text_srv.lines
        [line] = [ln for ln in json_srv.lines if log_event(ln) == "ready"]
        assert json.loads(line)["listen"] == [json_srv.endpoint]
    finally:
        codes = (text_srv.terminate(), json_srv.terminate())  # both ended, whatever the first says
        assert codes == (0, 0), codes
    events = [e["event"] for e in text_srv.log_events()]
    assert events[0] == "ready" and events[-1] == "stopped", events


def test_server_logs_text_on_a_terminal(tmp_path):
    env = child_env(RFM_LOG_LEVEL="INFO")
    env.pop("RFM_LOG_FORMAT", None)
    port = free_port()
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "rfm_server", "--listen", f"tcp/127.0.0.1:{port}", "--network",
                             "none"], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=slave, env=env,
                            cwd=REPO, start_new_session=True)
    os.close(slave)
    buf, deadline = b"", time.monotonic() + 20
    try:
        while b"ready" not in buf and time.monotonic() < deadline and proc.poll() is None:
            if select.select([master], [], [], 0.5)[0]:
                try:
                    buf += os.read(master, 4096)
                except OSError:
                    break
    finally:
        # keep reading the terminal while the server stops: a full pty would block its last
        # log lines, and with them its exit; a server not gone in 15 s is killed
        proc.terminate()
        stop_by = time.monotonic() + 15
        while proc.poll() is None and time.monotonic() < stop_by:
            if select.select([master], [], [], 0.2)[0]:
                try:
                    os.read(master, 65536)
                except OSError:
                    break
        if proc.poll() is None:
            proc.kill()
        proc.wait(15)
        os.close(master)
    line = next((ln for ln in buf.decode(errors="replace").splitlines() if " ready " in ln), None)
    assert line is not None, buf
    assert not line.startswith("{") and parse_log_line(line)["listen"] == [f"tcp/127.0.0.1:{port}"], line


# ------------------------------------------------------------------------------------ bad values

_BAD_VALUES = [
    ("demo", ["--port", "x"], "--port"),
    ("vehicle", ["--a", "x"], "--a"),
    ("monitor", ["--wait", "x"], "--wait"),
    ("display", ["--grpc-port", "x"], "--grpc-port"),
    ("admin", ["--wait", "x"], "--wait"),
    ("admin", ["remove-stale"], "remove-stale: the following arguments are required"),  # a sub-command's parser
    ("study", ["--runs", "x"], "--runs"),
    ("frames", ["--window", "x"], "--window"),
    ("echo", ["ssb", "earth", "--time", "nan"], "--time"),
    ("echo", ["ssb", "earth", "--rate", "0"], "--rate"),
    ("echo", ["ssb", "earth", "--bogus"], "--bogus"),
    ("stat", ["--window", "x"], "--window"),
    ("static", ["--position", "x"], "--position"),
    ("remove", ["--wait", "x"], "--wait"),
]


@pytest.mark.parametrize("name, argv, said", _BAD_VALUES, ids=[f"{n}:{' '.join(a)}" for n, a, _ in _BAD_VALUES])
def test_a_bad_option_value_is_one_line_and_exit_2_in_every_program(name, argv, said, capsys):
    """Every client program (and sub-command) refuses a bad value, an unknown option or a
    missing argument with one line naming it and exit 2: no usage block, no traceback."""
    module = importlib.import_module(cli._COMMANDS[name][0])
    with pytest.raises(SystemExit) as exc:
        module.main(argv)
    captured = capsys.readouterr()
    lines = [ln for ln in (captured.out + captured.err).splitlines() if ln.strip()]
    assert exc.value.code == 2, (exc.value.code, lines)
    assert len(lines) == 1 and lines[0].startswith(f"rfm {name}") and said in lines[0], lines
    assert "usage" not in lines[0] and "--help" in lines[0]


@pytest.mark.parametrize("value, said", [("x", "is not a number of milliseconds"), ("-1", "from 0 to 1000"),
                                         ("1e9", "from 0 to 1000"), ("nan", "from 0 to 1000")])
def test_a_bad_update_coalescing_time_is_one_line_and_exit_2(value, said, capsys):
    from rfm_server import __main__ as server

    with pytest.raises(SystemExit) as exc:
        server.build_parser().parse_args(["--update-coalesce-ms", value])
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert exc.value.code == 2 and len(lines) == 1, lines
    assert lines[0].startswith("rfm-server: error: argument --update-coalesce-ms") and said in lines[0], lines
    assert server.build_parser().parse_args(["--update-coalesce-ms", "2.5"]).update_coalesce_ms == 2.5


@pytest.mark.parametrize("argv, code, says", [
    (["echo", "--help"], 0, "usage"),
    (["echo", "--no-such-option"], 2, "the following arguments are required: TARGET, SOURCE"),
    (["no-such-command"], 2, "unknown command"),
])
def test_the_rfm_entry_ends_its_process_with_the_programs_code_and_output(argv, code, says):
    """``python -m clients.programs.cli`` (the ``rfm`` console command's entry too): the exit code
    and output of the command; a network program's process ends without the interpreter's
    finalization (``HARD_EXIT``): a thread still running, which finalization would wait for (or
    a zenoh thread it would unwind), does not hold it."""
    script = ("import sys, threading, time\n"
              "threading.Thread(target=time.sleep, args=(60,)).start()  # finalization would wait 60 s\n"
              f"sys.argv = ['rfm', *{argv!r}]\n"
              "from clients.programs.cli import entry\n"
              "entry()\n")
    if argv[0] not in cli.HARD_EXIT:  # (ended as usual: no thread left to wait for)
        script = script.replace("threading.Thread(target=time.sleep, args=(60,)).start()", "pass")
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO, env=child_env(),
                         timeout=30)
    assert out.returncode == code, (out.stdout, out.stderr)
    assert says in out.stdout + out.stderr
    assert time.monotonic() - t0 < 20.0
