"""End to end, in a browser: the rerun web viewer in headless Chromium shows the demo's trajectories.

1. ``rfm demo`` (short: 4 vehicles, one orbit each) writes a recording;
2. the ``rerun`` binary serves it: ``--serve-web --bind 127.0.0.1`` on two free ports;
3. Debian's Chromium, headless, software WebGL (swiftshader), opens the web viewer with
   ``&renderer=webgl``; the test drives it over the DevTools protocol on a pipe
   (``--remote-debugging-pipe``: no extra package, no TCP port) and takes screenshots until the
   trajectories have rendered and stopped changing (a deadline, no fixed sleep);
4. the last screenshot is kept in ``results/screenshot/viewer.png`` (git-ignored; the folder can
   be changed with ``RFM_SCREENSHOT_DIR``) and checked: not blank, each vehicle's trajectory
   colour (read back from the recording) covers many pixels, in the right 3D view (heliocentric
   vehicles above the Earth-centred ones), while palette colours no vehicle uses are absent.

Skipped when ``/usr/bin/chromium`` is absent (``.ci/run`` installs it). Loopback only: every
server is bound to 127.0.0.1, and Chromium runs with background networking off and every host
name but 127.0.0.1 unresolvable.
"""

from __future__ import annotations

import base64
import fcntl
import io
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest

from clients.processes import Child, child_env, free_port

REPO = Path(__file__).resolve().parent.parent
CHROMIUM = "/usr/bin/chromium"
WIDTH, HEIGHT = 1280, 800
TOL = 12  # max per-channel difference from a palette colour (the UI has none of them within 12)
MIN_PIXELS = 300  # per vehicle trajectory, at WIDTH x HEIGHT (seen: 1000-1800 at 1600 x 1000)
DEADLINE_S = 75.0  # whole test budget for the browser part

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} is absent (apt-get install chromium)"),
    pytest.mark.timeout(170),
]


class Children:
    """The test's child processes (:class:`clients.processes.Child`, each in its own process
    group), with rerun's and Chromium's files kept in the test's folder; all ended at close."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[Child] = []
        # rerun's and chromium's files stay in tmp
        self.env = child_env(**{var: str(tmp / "xdg" / var.lower()) for var in
                                ("XDG_CONFIG_HOME", "XDG_CACHE_HOME", "XDG_DATA_HOME", "XDG_STATE_HOME")})

    def start(self, name: str, cmd: list[str], **kw: Any) -> Child:
        p = Child(name, cmd, self.tmp / f"{name}.log", env=self.env, **kw)
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in reversed(self.procs):
            p.stop(signal.SIGTERM, 10.0)


@pytest.fixture
def children(tmp_path: Path) -> Iterator[Children]:
    ch = Children(tmp_path)
    try:
        yield ch
    finally:
        ch.close()


class DevTools:
    """The Chrome DevTools protocol over ``--remote-debugging-pipe`` (fd 3 in, fd 4 out, NUL-framed JSON)."""

    def __init__(self, wr: int, rd: int) -> None:
        self.wr = os.fdopen(wr, "wb", buffering=0)
        self.rd = os.fdopen(rd, "rb", buffering=0)
        self.n = 0
        self.buf = b""

    def call(self, method: str, params: dict[str, Any] | None = None, session: str | None = None) -> dict[str, Any]:
        self.n += 1
        msg: dict[str, Any] = {"id": self.n, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        self.wr.write(json.dumps(msg).encode() + b"\0")
        while True:  # events in between are skipped
            while b"\0" not in self.buf:
                chunk = self.rd.read(1 << 20)
                if not chunk:
                    raise EOFError(f"chromium closed the DevTools pipe during {method}")
                self.buf += chunk
            raw, self.buf = self.buf.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("id") == self.n:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]

    def close(self) -> None:
        self.wr.close()
        self.rd.close()


def _start_chromium(children: Children) -> tuple[Child, DevTools]:
    to_chrome_r, to_chrome_w = os.pipe()
    from_chrome_r, from_chrome_w = os.pipe()

    def fds_3_4() -> None:  # in the child: the pipe ends as fds 3 and 4, inheritable
        a = fcntl.fcntl(to_chrome_r, fcntl.F_DUPFD, 10)
        b = fcntl.fcntl(from_chrome_w, fcntl.F_DUPFD, 10)
        os.dup2(a, 3)
        os.dup2(b, 4)

    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--no-first-run", "--disable-quic",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--disable-default-apps", "--disable-extensions", "--mute-audio",
           "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
           "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
           f"--user-data-dir={children.tmp / 'chromium-profile'}", f"--window-size={WIDTH},{HEIGHT}",
           "--remote-debugging-pipe", "about:blank"]
    p = children.start("chromium", cmd, preexec_fn=fds_3_4, close_fds=False)
    os.close(to_chrome_r)
    os.close(from_chrome_w)
    return p, DevTools(to_chrome_w, from_chrome_r)


def _rgb(packed: int) -> tuple[int, int, int]:
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255


def _trajectory_colours(rrd: Path) -> dict[str, tuple[set[str], tuple[int, int, int]]]:
    """vehicle -> (views it has a trajectory in, its colour), as the display logged them."""
    from rerun.chunk import RrdReader

    out: dict[str, tuple[set[str], tuple[int, int, int]]] = {}
    for ch in RrdReader(str(rrd)).stream():
        parts = ch.entity_path.strip("/").split("/")
        if len(parts) == 4 and parts[1] == "vehicles" and parts[3] == "trajectory":
            colour = _rgb(int(ch.to_record_batch().column("LineStrips3D:colors")[0].as_py()[0]))
            views, seen = out.setdefault(parts[2], (set(), colour))
            assert seen == colour, f"{parts[2]}: two colours {seen} and {colour}"
            views.add(parts[0])
    return out


def _mask(img: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    return np.abs(img - np.asarray(colour)).max(axis=2) <= TOL


def test_web_viewer_screenshot_shows_trajectories(children: Children, tmp_path: Path) -> None:
    from PIL import Image

    from clients.programs.display import _COLORS

    t_start = time.monotonic()
    rrd = tmp_path / "demo.rrd"
    demo = children.start("demo", [sys.executable, "-m", "clients.programs.cli", "demo", "--duration", "6",
                                   "--rate", "10", "--quiet", "--recording", str(rrd),
                                   "--results", str(tmp_path / "demo")])
    assert demo.wait(90) == 0, demo.tail()
    colours = _trajectory_colours(rrd)
    assert set(colours) == {"helio-plain", "helio-if", "earth-sat", "earth-plain"}, colours
    assert len({c for _, c in colours.values()}) == 4, colours
    unused = [c for c in _COLORS if c not in {c for _, c in colours.values()}]

    grpc_port, web_port = free_port(), free_port()
    rerun_bin = Path(sys.executable).with_name("rerun")
    viewer = children.start("rerun", [str(rerun_bin if rerun_bin.exists() else "rerun"), "--serve-web",
                                      "--bind", "127.0.0.1", "--port", str(grpc_port),
                                      "--web-viewer-port", str(web_port), "--hide-welcome-screen", str(rrd)])
    viewer.wait_line("Hosting a web-viewer", 30)
    url = (f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"
           f"&renderer=webgl")

    chrome, cdp = _start_chromium(children)
    try:
        target = cdp.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        sid = cdp.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        cdp.call("Emulation.setDeviceMetricsOverride",
                 {"width": WIDTH, "height": HEIGHT, "deviceScaleFactor": 1, "mobile": False}, sid)
        cdp.call("Page.navigate", {"url": url}, sid)
        # no event says the rendering has settled: the wasm viewer loads, then ingests the
        # recording over a few (software-rendered) frames. Screenshots are taken back to back
        # (each a CDP reply, about 1.5 s apart under software GL); done when every trajectory is
        # drawn and the counts stop growing between two of them
        png, img, prev, history = b"", None, None, []

        def drawn_and_settled() -> bool:
            nonlocal png, img, prev
            try:
                shot = cdp.call("Page.captureScreenshot", {"format": "png"}, sid)
            except RuntimeError as exc:  # the navigated page is not attached yet
                if "Not attached to an active page" not in str(exc):
                    raise
                return False
            png = base64.b64decode(shot["data"])
            img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)
            counts = {v: int(_mask(img, c).sum()) for v, (_, c) in colours.items()}
            history.append((round(time.monotonic() - t_start, 1), counts))
            done = prev is not None and min(counts.values()) >= MIN_PIXELS and all(
                abs(counts[v] - prev[v]) <= 0.02 * counts[v] for v in counts)
            prev = counts
            return done

        deadline = time.monotonic() + DEADLINE_S  # then the assertions below say what was missing
        while not drawn_and_settled() and time.monotonic() < deadline:
            pass
    finally:
        cdp.close()
        chrome.stop(signal.SIGTERM, 10.0)
    out_dir = Path(os.environ.get("RFM_SCREENSHOT_DIR", REPO / "results" / "screenshot"))
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "viewer.png").write_bytes(png)
    (out_dir / "viewer.json").write_text(json.dumps(
        {"url": url, "colours": {v: [sorted(vs), c] for v, (vs, c) in colours.items()}, "history": history}, indent=2))
    assert img is not None, "no screenshot taken"
    where = f"screenshot {out_dir / 'viewer.png'}; pixel counts over time: {history}"

    assert img.std() > 10, f"the screenshot is blank; {where}"
    assert img.shape[:2] == (HEIGHT, WIDTH)
    centroid_y = {}
    for v, (views, c) in colours.items():
        m = _mask(img, c)
        assert m.sum() >= MIN_PIXELS, f"{v}'s trajectory ({c}) has {m.sum()} pixels (< {MIN_PIXELS}); {where}"
        ys, xs = np.nonzero(m)
        assert xs.max() - xs.min() > 40 and ys.max() - ys.min() > 20, f"{v}: its pixels are not a curve; {where}"
        centroid_y[v] = (sorted(views), float(ys.mean()))
    for c in unused:  # the control: colours of the palette no vehicle was given
        assert _mask(img, c).sum() < 50, f"unused palette colour {c} found in the screenshot; {where}"
    # the heliocentric vehicles are only in the upper view; the LEOs fill the lower one (and are a
    # few pixels at 1 AU in the upper one)
    helio = [y for views, y in centroid_y.values() if views == ["helio"]]
    earth = [y for views, y in centroid_y.values() if "earth" in views]
    assert len(helio) == 2 and len(earth) == 2, centroid_y
    assert max(helio) < min(earth), f"helio trajectories should be drawn above the earth ones: {centroid_y}"
    assert time.monotonic() - t_start < 150
