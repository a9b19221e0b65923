"""The operator tools ``rfm frames`` and ``rfm echo``, end to end against a real server.

One server for the module (``shared_server``, the default example network) and frames of this
module's own names under it: ``tools/veh``, sampled under ``earth`` and published by a client
of the test at :data:`RATE_HZ` for the whole module; ``tools/veh/body``, fixed under it with a
known offset and a 30 degree yaw; ``tools/ghost``, whose owner has gone (stale). Every program
runs as a real process (``python -m clients.programs.cli ...``) on 127.0.0.1; each is waited for
with a deadline and always ended. What the programs print is compared with what the server
reports (its ``list``) and with in-process lookups of the same pair and time.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest

from clients.processes import REPO, Child, child_env, free_port

CLI = [sys.executable, "-m", "clients.programs.cli"]
#: updates per second of the sampled frame, and its sample spacing in tree time (s)
RATE_HZ = 20.0
DT_S = 1.0 / RATE_HZ
VEH, BODY, GHOST = "tools/veh", "tools/veh/body", "tools/ghost"
BODY_POS_KM = [0.001, 0.002, 0.003]
BODY_YAW_DEG = 30.0
SVG = "{http://www.w3.org/2000/svg}"


def _run(tmp_path: Path, name: str, *args: str, timeout_s: float = 40.0, env: dict[str, str] | None = None
         ) -> tuple[int, str]:
    """Run ``rfm *args`` to its end; (exit code, output: stdout and stderr merged)."""
    p = Child(name, [*CLI, *args], tmp_path / f"{name}.log", env=env)
    try:
        rc = p.wait(timeout_s)
    finally:
        p.stop(signal.SIGKILL, 5.0)
    return rc, p.text()


def _one_line_error(text: str) -> str:
    """The last line of a refusal, which must come without a traceback, zenoh's Rust source
    places or numpy scalar reprs."""
    assert "Traceback" not in text, text
    assert ".rs:" not in text and "np.float64(" not in text, text
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith(("usage:", " "))]
    assert lines, text
    return lines[-1]


def _until_ctrl_c(tmp_path: Path, name: str, args: list[str], start: str, count: int) -> tuple[int, str]:
    """Run ``rfm *args`` until ``count`` lines starting with ``start`` are out, then SIGINT it;
    (exit code, output)."""
    p = Child(name, [*CLI, *args], tmp_path / f"{name}.log")
    try:
        p.wait_line(lambda ln: sum(1 for x in p.lines if x.startswith(start)) >= count, 30,
                    f"{count} lines starting {start!r}")
        p.send_signal(signal.SIGINT)
        rc = p.wait(15)
    finally:
        p.stop(signal.SIGKILL, 5.0)
    return rc, p.text()


def _json_lines(text: str) -> list[dict[str, Any]]:
    return [json.loads(ln) for ln in text.splitlines() if ln.startswith("{")]


class Network:
    """The module's frames on the shared server, the client publishing ``tools/veh`` and a
    listener of its own (to wait on the tree)."""

    def __init__(self, server: Any) -> None:
        from clients import connect
        from rfm_server.frames.motion import FixedMotion, SampledMotion

        self.server = server
        self.ep = ["--endpoint", server.endpoint]
        self.client = connect(server.endpoint, client_id="tools-publisher")
        self.times: list[float] = [0.0]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        try:
            self.client.define(VEH, "earth", SampledMotion([0.0], [[7000.0, 0.0, 0.0]], [[0.0, 7.5, 0.0]],
                                                           max_samples=400), length_unit="km")
            half = math.radians(BODY_YAW_DEG) / 2
            self.q_body = [math.cos(half), 0.0, 0.0, math.sin(half)]
            self.client.define(BODY, VEH, FixedMotion(BODY_POS_KM, self.q_body), length_unit="m")
            with connect(server.endpoint, client_id="tools-gone") as gone:
                gone.define(GHOST, "sun", FixedMotion([1.0, 0.0, 0.0]))
            self.listener = self.client.listener()
            assert self.listener.wait_for(lambda tree: GHOST in tree and tree.frame(GHOST).stale, 15.0), \
                "tools/ghost did not go stale"
            self._thread = threading.Thread(target=self._publish, name="tools-publisher", daemon=True)
            self._thread.start()
            # the publication runs: the mirror holds a few samples past the definition's
            assert self.listener.wait_for(lambda tree: len(tree.frame(VEH).motion) >= 3, 15.0)
        except BaseException:
            self.close()
            raise

    def _publish(self) -> None:
        """One sample every 1 / RATE_HZ s of wall time (deadlines from the start, no drift),
        sample k at tree time k * DT_S: a circular orbit's position and velocity."""
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            k += 1
            t = k * DT_S
            w = 7.5 / 7000.0
            self.client.update(VEH, t, [7000.0 * math.cos(w * t), 7000.0 * math.sin(w * t), 0.0],
                               [-7.5 * math.sin(w * t), 7.5 * math.cos(w * t), 0.0])
            self.times.append(t)
            self._stop.wait(max(t0 + k / RATE_HZ - time.monotonic(), 0.0))

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10)
        self.client.close()


    def __enter__(self) -> "Network":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


@pytest.fixture(scope="module")
def net(shared_server: Any) -> Iterator[Network]:
    with Network(shared_server) as n:
        yield n


def _server_tree(net: Network) -> dict[str, dict[str, Any]]:
    """The server's listing, by name, each with its depth below the root (parent chain)."""
    listing = net.client.frames()
    by_name = {f["name"]: f for f in listing["frames"]}
    for f in listing["frames"]:  # parents first
        f["level"] = 0 if f["parent"] is None else by_name[f["parent"]]["level"] + 1
    assert set(listing["stale"]) == {f["name"] for f in listing["frames"] if f.get("stale")}
    return by_name


# ------------------------------------------------------------------ rfm frames
def test_frames_json_is_the_servers_tree_with_update_rates(net, tmp_path):
    rc, out = _run(tmp_path, "frames-json", "frames", *net.ep, "--json", "--window", "2")
    assert rc == 0, out
    doc = json.loads(out[out.index("{"):])
    server = _server_tree(net)
    mine = {f["name"]: f for f in doc["frames"]}
    assert set(mine) == set(server), (set(mine) ^ set(server))
    for name, s in server.items():
        m = mine[name]
        assert m["parent"] == s["parent"] and m["owner"] == s.get("owner"), (m, s)
        assert m["motion"] == (s["motion"] or {}).get("kind"), (m, s)
        assert m["stale"] == bool(s.get("stale")), (m, s)
        assert m["depth"] == s["level"] and (m["length_unit"], m["time_unit"]) == (s["length_unit"], s["time_unit"])
    assert mine[GHOST]["stale"] and mine[GHOST]["owner"] == "tools-gone"
    assert doc["global_frame"] == "ssb" and doc["window_s"] == 2.0
    veh = mine[VEH]
    assert veh["owner"] == "tools-publisher" and veh["motion"] == "sampled"
    assert veh["updates"] >= 10 and 0.0 <= veh["age_s"] < 2.0, veh
    assert 0.5 * RATE_HZ < veh["rate_hz"] < 1.5 * RATE_HZ, veh  # loose: 2 shared cores; a unit slip is 20x
    assert veh["newest_sample_t"] in net.times, veh
    for name in ("sun", "earth", BODY, GHOST):  # nobody updates these
        assert (mine[name]["updates"], mine[name]["age_s"], mine[name]["rate_hz"]) == (0, None, None)


def test_frames_text_holds_every_frame_at_its_depth(net, tmp_path):
    rc, out = _run(tmp_path, "frames-text", "frames", *net.ep, "--window", "0")
    assert rc == 0, out
    lines = out.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("FRAME"))
    assert "global frame 'ssb'" in lines[head - 1]
    server = _server_tree(net)
    rows = {}
    seen: list[str] = []
    for ln in lines[head + 1:]:
        name = ln.split()[0]
        rows[name] = ln
        depth = (len(ln) - len(ln.lstrip(" "))) // 2
        assert depth == server[name]["level"], ln
        parent = server[name]["parent"]
        assert parent is None or parent in seen, f"{name} printed before its parent {parent}"
        # the nearest row above with one level less is the parent: the tree reads as drawn
        if parent is not None:
            above = [n for n in seen if server[n]["level"] == depth - 1]
            assert above[-1] == parent, (name, above[-1], parent)
        seen.append(name)
    assert set(rows) == set(server)
    assert "STALE" in rows[GHOST] and "tools-gone" in rows[GHOST]
    assert "sampled" in rows[VEH] and "km, s" in rows[VEH] and "tools-publisher" in rows[VEH]
    assert "STALE" not in rows[VEH]


def test_frames_graph_svg_holds_every_frame_and_marks_the_stale(net, tmp_path):
    path = tmp_path / "tree.svg"
    rc, out = _run(tmp_path, "frames-svg", "frames", *net.ep, "--window", "0.5", "--graph", str(path))
    assert rc == 0 and f"wrote {path}" in out, out
    root = ET.parse(path).getroot()
    assert root.tag == f"{SVG}svg"
    groups = root.findall(f"{SVG}g")
    names = {g.find(f"{SVG}title").text: g for g in groups}
    server = _server_tree(net)
    assert set(names) == set(server)
    for name, g in names.items():
        texts = [t.text for t in g.findall(f"{SVG}text")]
        assert texts[0] == name
        stale = "stale" in g.get("class", "").split()
        assert stale == bool(server[name].get("stale")), name
        rect = g.find(f"{SVG}rect")
        assert (rect.get("stroke-dasharray") is not None) == stale, name
    assert "STALE" in " ".join(t.text for t in names[GHOST].findall(f"{SVG}text"))
    assert any("owner tools-publisher" in (t.text or "") for t in names[VEH].findall(f"{SVG}text"))
    assert len(root.findall(f"{SVG}line")) == len(server) - 1  # one edge per parent -> child


def test_frames_graph_png_or_one_line_without_matplotlib(net, tmp_path):
    pytest.importorskip("matplotlib")
    path = tmp_path / "tree.png"
    rc, out = _run(tmp_path, "frames-png", "frames", *net.ep, "--window", "0", "--graph", str(path))
    assert rc == 0, out
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # without matplotlib (a package of that name that fails to import, first on the path)
    shim = tmp_path / "shim" / "matplotlib"
    shim.mkdir(parents=True)
    (shim / "__init__.py").write_text("raise ImportError('matplotlib hidden by the test')\n")
    env = child_env(PYTHONPATH=f"{shim.parent}{os.pathsep}{REPO}")
    rc, out = _run(tmp_path, "frames-nopng", "frames", *net.ep, "--graph", str(tmp_path / "x.png"), env=env)
    line = _one_line_error(out)
    assert rc == 2 and "PNG needs matplotlib" in line and ".svg" in line, out


def test_frames_watch_refreshes_until_ctrl_c(net, tmp_path):
    rc, text = _until_ctrl_c(tmp_path, "frames-watch", ["frames", *net.ep, "--watch", "--json", "--interval", "0.3",
                                                        "--window", "1"], "{", 3)
    docs = _json_lines(text)
    assert rc == 130, text
    assert len(docs) >= 3 and all(GHOST in {f["name"] for f in d["frames"]} for d in docs)
    newest = [next(f for f in d["frames"] if f["name"] == VEH)["newest_sample_t"] for d in docs]
    assert newest == sorted(newest) and newest[-1] > newest[0], newest  # each screen is the tree of its moment


# ------------------------------------------------------------------ rfm echo
def _assert_same_transform(rec: dict[str, Any], T: Any) -> None:
    """Equal to float64 rounding (a few ulps of the largest entry)."""
    for got, want in ((np.array(rec["matrix"]), T.matrix), (np.array(rec["offset"]), T.offset)):
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=8 * np.finfo(float).eps * float(np.max(np.abs(want))))


@pytest.mark.parametrize("via", ["mirror", "server"])
def test_echo_json_is_the_in_process_lookup_at_the_current_time(net, tmp_path, via):
    rc, out = _run(tmp_path, f"echo-{via}", "echo", "sun", BODY, *net.ep, "--json", "--count", "3",
                   "--rate", "20", "--via", via)
    assert rc == 0, out
    recs = _json_lines(out)
    assert len(recs) == 3, out
    for rec in recs:
        assert rec["path"] == [BODY, VEH, "earth", "sun"] and rec["stale"] == []
        assert rec["t"] in net.times and f"{VEH!r}" in rec["time_from"], rec  # the newest sample of tools/veh
        assert (rec["length_unit"], rec["time_unit"], rec["tree_time_unit"]) == ("AU", "day", "s")
        r = net.client.lookup("sun", BODY, rec["t"], 2)  # the server's answer for the same pair and time
        _assert_same_transform(rec, r.transform)
        assert rec["position"] == rec["offset"][:3] and rec["velocity"] == rec["offset"][3:6]
    assert [r["t"] for r in recs] == sorted(r["t"] for r in recs)


def test_echo_orientation_rpy_and_angular_velocity(net, tmp_path):
    rc, out = _run(tmp_path, "echo-body", "echo", VEH, BODY, *net.ep, "--json", "--count", "1", "--time", "0")
    assert rc == 0, out
    (rec,) = _json_lines(out)
    assert rec["t"] == 0.0 and rec["time_from"] == "given" and rec["path"] == [BODY, VEH]
    np.testing.assert_allclose(rec["position"], BODY_POS_KM, rtol=1e-15)
    np.testing.assert_allclose(rec["quaternion_wxyz"], net.q_body, atol=1e-15)
    np.testing.assert_allclose(rec["rpy_deg"], [0.0, 0.0, BODY_YAW_DEG], atol=1e-12)
    np.testing.assert_allclose(rec["angular_velocity"], [0.0, 0.0, 0.0], atol=1e-18)
    # earth_fixed turns at the sidereal rate about a tilted axis: |omega| is the definition's
    w = np.array(net.client.frame("earth_fixed")["motion"]["angular_velocity"])
    rc, out = _run(tmp_path, "echo-spin", "echo", "earth", "earth_fixed", *net.ep, "--json", "--count", "1",
                   "--time", "3600", "--order", "3")
    assert rc == 0, out
    (rec,) = _json_lines(out)
    assert math.isclose(np.linalg.norm(rec["angular_velocity"]), np.linalg.norm(w), rel_tol=1e-12), (rec, w)
    assert len(rec["offset"]) == 9 and rec["acceleration"] == rec["offset"][6:9]


def test_echo_text_block(net, tmp_path):
    rc, out = _run(tmp_path, "echo-text", "echo", VEH, BODY, *net.ep, "--count", "2", "--rate", "50")
    assert rc == 0, out
    assert out.count("- Translation: [0.001, 0.002, 0.003] km") == 2, out
    assert "in RPY (degree) [0, 0, 30]" in out and f"- Path: {BODY} -> {VEH}" in out
    assert "- Angular velocity: [0, 0, 0] rad/s" in out


def test_echo_without_count_runs_until_ctrl_c(net, tmp_path):
    rc, text = _until_ctrl_c(tmp_path, "echo-run", ["echo", "earth", VEH, *net.ep, "--rate", "10"], "- Path:", 2)
    assert rc == 130 and "Traceback" not in text, text


# ------------------------------------------------------------------ refusals: one line, non-zero exit
def test_unknown_frames_are_named_with_the_closest(net, tmp_path):
    rc, out = _run(tmp_path, "echo-unknown", "echo", "sun", "tools/veh/bodx", *net.ep, "--count", "1")
    line = _one_line_error(out)
    assert rc == 2 and "unknown frame 'tools/veh/bodx'" in line and f"closest: {BODY}" in line, out
    rc, out = _run(tmp_path, "echo-prefix", "echo", "tools", "sun", *net.ep, "--count", "1")
    line = _one_line_error(out)
    assert rc == 2 and "unknown frame 'tools' (TARGET; closest:" in line and VEH in line and GHOST in line, out
    rc, out = _run(tmp_path, "frames-unknown", "frames", *net.ep, "--subtree", "eartj")
    line = _one_line_error(out)
    assert rc == 2 and "unknown frame 'eartj'" in line and "closest: earth" in line, out


def test_a_time_outside_the_samples_is_refused(net, tmp_path):
    rc, out = _run(tmp_path, "echo-future", "echo", "sun", BODY, *net.ep, "--count", "1", "--time", "1e9")
    line = _one_line_error(out)
    assert rc == 2 and "FutureExtrapolationError" in line and "1000000000" in line, out


@pytest.mark.parametrize("prog", [["echo", "sun", "earth"], ["frames"]])
def test_no_server_is_named_after_the_stated_wait(prog, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    rc, out = _run(tmp_path, prog[0], *prog, "--endpoint", endpoint, "--wait", "1")
    line = _one_line_error(out)
    assert rc == 3 and endpoint in line and "within 1 s" in line, out
    assert time.monotonic() - t0 < 20


@pytest.mark.parametrize("args, option, said", [
    (["echo", "sun", "a*b"], "SOURCE", "not a safe zenoh key"),
    (["echo", "sun earth", "sun"], "TARGET", "not a safe zenoh key"),
    (["frames", "--subtree", "a//b"], "--subtree", "not a safe zenoh key"),
    (["echo", "sun", "earth", "--rate", "0"], "--rate", "positive number of Hz"),
    (["echo", "sun", "earth", "--rate", "nan"], "--rate", "positive number of Hz"),
    (["echo", "sun", "earth", "--count", "0"], "--count", "whole number >= 1"),
    (["echo", "sun", "earth", "--time", "inf"], "--time", "finite number"),
    (["echo", "sun", "earth", "--order", "4"], "--order", "invalid choice"),
    (["frames", "--window", "-1"], "--window", "seconds >= 0"),
    (["frames", "--interval", "0"], "--interval", "positive number of seconds"),
    (["frames", "--graph", "tree.pdf"], "--graph", "must end in .svg or .png"),
])
def test_bad_input_is_refused_in_one_line(args, option, said, tmp_path):
    # refused before connecting: the endpoint has nothing behind it
    rc, out = _run(tmp_path, args[0], *args, "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--wait", "5")
    line = _one_line_error(out)
    assert rc == 2 and option in line and said in line, out


@pytest.mark.parametrize("module", ["clients.programs.frames", "clients.programs.echo"])
def test_every_option_states_its_default(module):
    """Each option's help, as shown (the parser's formatter included), states its default."""
    import importlib

    parser = importlib.import_module(module).build_parser()
    formatter = parser._get_formatter()
    for action in parser._actions:
        if not action.option_strings or action.dest in ("help", "version"):
            continue
        shown = formatter._get_help_string(action) or ""
        assert "(default: " in shown, (action.option_strings, shown)


# ------------------------------------------------------------------ --zenoh-config's endpoints
def _client_file(tmp_path: Path, endpoint: str) -> Path:
    """A zenoh client configuration naming only ``endpoint`` (no scouting)."""
    path = tmp_path / "client.json5"
    path.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]},
                                "scouting": {"multicast": {"enabled": False}}}))
    return path


@pytest.mark.parametrize("prog", [["frames", "--json"], ["stat", "--window", "0.5", "--json"]])
def test_a_config_file_alone_names_the_endpoint(net, prog, tmp_path):
    """Without --endpoint a program connects where its --zenoh-config file says (the server's
    port is named nowhere else), not to tcp/127.0.0.1:7447."""
    cfg = _client_file(tmp_path, net.server.endpoint)
    rc, out = _run(tmp_path, prog[0], *prog, "--zenoh-config", str(cfg), "--wait", "10")
    assert rc == 0, out
    assert json.loads(out[out.index("{"):])["server_id"] == net.client.server_id, out


def test_an_explicit_endpoint_overrides_the_config_files(net, tmp_path):
    cfg = _client_file(tmp_path, f"tcp/127.0.0.1:{free_port()}")  # nothing listens there
    rc, out = _run(tmp_path, "frames", "frames", "--json", "--zenoh-config", str(cfg), "--endpoint",
                   net.server.endpoint, "--wait", "10")
    assert rc == 0 and json.loads(out[out.index("{"):])["server_id"] == net.client.server_id, out
    rc, out = _run(tmp_path, "frames-file", "frames", "--json", "--zenoh-config", str(cfg), "--wait", "1")
    line = _one_line_error(out)
    assert rc == 3 and str(cfg) in line and "7447" not in line, out


def test_the_endpoint_default_is_the_config_files():
    from clients.client import _zenoh_config
    from clients.programs import frames
    from clients.programs._run import connect_kwargs

    args = frames.build_parser().parse_args(["--zenoh-config", str(REPO / "deploy/zenoh/client.json5")])
    assert args.endpoint is None
    kw = connect_kwargs(args)
    conf = _zenoh_config(kw["endpoint"], kw["mode"], kw["zenoh_config"])
    file_conf = _zenoh_config(None, None, kw["zenoh_config"])
    assert conf.get_json("connect/endpoints") == file_conf.get_json("connect/endpoints")
    assert _zenoh_config(kw["endpoint"], kw["mode"], None).get_json("connect/endpoints") == '["tcp/127.0.0.1:7447"]'
