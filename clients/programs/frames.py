"""``rfm frames``: the live frame tree, as text, JSON or a picture (like tf2's ``view_frames``).

    rfm frames                          # indented tree, updates counted for 1 s
    rfm frames --watch --interval 2     # refreshed in place until Ctrl-C
    rfm frames --json                   # one JSON document for scripts
    rfm frames --graph tree.svg         # a picture: SVG (no dependency) or PNG (matplotlib)

The tree is the local mirror's (:class:`~clients.mirror.TreeListener`: one ``P/list`` query,
then the server's frame events on ``P/frames/**``). Per frame: name, parent, depth, motion kind,
units, owner (none: defined by the server's own frame file), stale flag, and from the
``updated`` events this program receives on ``P/frames/**`` during the last ``--window``
seconds: how many came, seconds since the newest, and the update rate ((n - 1) updates over the
time between the first and the last of the n seen, n >= 2). These are what this listener saw;
the server's own per-frame figures (its update rate and the owner->server delays, from a status
request with ``updates``) are ``rfm stat``'s. A frame with no update in the window shows ``-``
(JSON ``null``). For sampled frames the JSON also gives the newest sample time the mirror holds
(``newest_sample_t``, tree time unit).

Exit codes are those of :mod:`clients.programs._run`: 0 done, 2 a bad argument or frame name
(one line), 3 no server answered within ``--wait``, 130 interrupted (``--watch`` ends so).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any
from xml.sax.saxutils import escape

from clients.programs._run import (EXIT_USAGE, add_connection_args, check_frame, connect_program, number_arg, plain,
                                   program_parser, run_program, safe_name, stopped_code, undeclare)
from rfm_server.frames import errors
from rfm_server.frames.units import time_unit_s

#: default seconds of frame events counted for rates and ages
WINDOW_S = 1.0
#: default seconds between two screens of ``--watch``
INTERVAL_S = 1.0


def build_parser() -> argparse.ArgumentParser:
    p = program_parser(
        "rfm frames", "The live frame tree of the RFM server: as an indented tree (default), "
        "JSON or a picture. Update counts, ages and rates are those of the frame events this program receives "
        "during --window (the server's own per-frame rates and delays: rfm stat).")
    add_connection_args(p, wait_s=10.0, client_id="frames-<pid>")
    p.add_argument("--subtree", default=None, metavar="NAME", help="show only the subtree under NAME (default: the "
                   "whole tree)")
    p.add_argument("--window", type=number_arg("a number of seconds >= 0", lambda x: x >= 0), default=WINDOW_S, metavar="S",
                   help=f"seconds of frame events counted for update counts, ages and rates (default: {WINDOW_S:g}; "
                        "0: print at once, without them); with --watch the sliding window of each screen")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="one JSON document (every frame with its fields) "
                     "instead of the text tree (default: text)")
    out.add_argument("--graph", default=None, metavar="FILE", help="write the tree as a picture to FILE: SVG "
                     "(FILE ending in .svg, no dependency) or PNG (.png, needs matplotlib: the 'study' extra); "
                     "stale frames dashed red (default: no picture)")
    p.add_argument("--watch", action="store_true", help="refresh at every --interval until Ctrl-C (exit 130): the "
                   "screen in place on a terminal, one screen (or JSON line) after another otherwise, the --graph "
                   "file rewritten (default: once)")
    p.add_argument("--interval", type=number_arg("a positive number of seconds", lambda x: x > 0), default=INTERVAL_S, metavar="S",
                   help=f"seconds between two refreshes of --watch (default: {INTERVAL_S:g})")
    return p


# ------------------------------------------------------------------ what is shown
class UpdateCounter:
    """Arrival times (monotonic seconds) of the ``updated`` events of each frame, kept for the
    last ``window_s`` seconds; fed from zenoh's callback thread."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._times: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def on_sample(self, sample: Any) -> None:
        from rfm_server.protocol import codec

        try:
            ev = codec.decode(sample.payload.to_bytes(), "frame_definition")
        except errors.FrameError:
            return  # the mirror says so (one warning); nothing to count
        if ev["event"] != "updated":
            return
        now = time.monotonic()
        with self._lock:
            q = self._times.setdefault(ev["name"], deque())
            q.append(now)
            self._trim(q, now)

    def _trim(self, q: deque[float], now: float) -> None:
        while q and q[0] < now - self.window_s:
            q.popleft()

    def stats(self, name: str, now: float) -> tuple[int, float | None, float | None]:
        """``(updates, age_s, rate_hz)`` of ``name`` over the window ending at ``now``: how many
        updates came, seconds since the newest (None: none), (n - 1) / (last - first) (None: n < 2)."""
        with self._lock:
            q = self._times.get(name)
            if not q:
                return 0, None, None
            self._trim(q, now)
            n = len(q)
            if n == 0:
                return 0, None, None
            age = now - q[-1]
            span = q[-1] - q[0]
            return n, age, ((n - 1) / span if n >= 2 and span > 0 else None)


def _snapshot(listener: Any, root: str | None) -> dict[str, Any]:
    """The mirrored tree (or the subtree under ``root``) as plain data, depth first (``depth``:
    links below the first frame shown), read under the mirror's lock
    (:meth:`~clients.mirror.TreeListener.wait_for` runs its predicate so)."""
    out: dict[str, Any] = {}

    def take(tree: Any) -> bool:
        top = root if root is not None else tree.root
        tree.frame(top)  # UnknownFrameError if --subtree went away
        frames = []
        todo = [(top, 0)]
        while todo:  # depth first, children sorted: each frame right below its parent
            name, level = todo.pop()
            f = tree.frame(name)
            todo.extend((c, level + 1) for c in sorted(f.children, reverse=True))
            kind = None if f.motion is None else f.motion.kind
            newest = None
            if kind == "sampled" and len(f.motion):
                newest = f.motion.window[1] * time_unit_s(tree.frame(f.parent).time_unit) / time_unit_s(tree.time_unit)
            frames.append({"name": name, "parent": f.parent, "depth": level, "motion": kind,
                           "length_unit": f.length_unit, "time_unit": f.time_unit, "owner": f.owner,
                           "stale": bool(f.stale), "newest_sample_t": newest})
        out.update(global_frame=tree.global_frame, root=top, length_unit=tree.frame(tree.root).length_unit,
                   time_unit=tree.time_unit, frames=frames)
        return True

    listener.wait_for(take, 0.0)
    return out


def collect(listener: Any, counter: UpdateCounter, root: str | None, server_id: str | None) -> dict[str, Any]:
    """The JSON document of ``--json``: the tree and each frame's update statistics."""
    snap = _snapshot(listener, root)
    now = time.monotonic()
    for f in snap["frames"]:
        n, age, rate = counter.stats(f["name"], now)
        f.update(updates=n, age_s=age, rate_hz=rate)
    return {"v": 1, "server_id": server_id, "window_s": counter.window_s, **snap}


def _num(x: float | None, fmt: str, unit: str = "") -> str:
    return "-" if x is None else f"{x:{fmt}}{unit}"


def _owner(f: dict[str, Any]) -> str:
    return f["owner"] if f["owner"] is not None else "-"


def render_text(doc: dict[str, Any]) -> str:
    """The indented tree (two spaces per level below the first frame shown) and its columns."""
    frames = doc["frames"]
    rows = [("FRAME", "MOTION", "UNITS", "OWNER", "STALE", "UPDATES", "LAST (s ago)", "RATE (Hz)")]
    for f in frames:
        rows.append(("  " * f["depth"] + f["name"], f["motion"] or "(root)",
                     f"{f['length_unit']}, {f['time_unit']}", _owner(f), "STALE" if f["stale"] else "no",
                     str(f["updates"]), _num(f["age_s"], ".2f"), _num(f["rate_hz"], ".1f")))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = [f"{len(frames)} frames, global frame {doc['global_frame']!r} ({doc['length_unit']}, {doc['time_unit']}); "
             f"updates seen in the last {doc['window_s']:g} s"]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    return "\n".join(lines)


# ------------------------------------------------------------------ the picture
_BOX_H = 66.0
_LAYER_H = 110.0
_GAP = 16.0
_CHAR_W = 7.0  # monospace 12 px
_MARGIN = 20.0


def _labels(f: dict[str, Any]) -> list[str]:
    rate = "-" if f["rate_hz"] is None else f"{f['rate_hz']:.1f} Hz"
    age = "" if f["age_s"] is None else f", {f['age_s']:.1f} s ago"
    stale = " STALE" if f["stale"] else ""
    return [f["name"], f"{f['motion'] or 'root'}, {f['length_unit']}/{f['time_unit']}{stale}",
            f"owner {_owner(f)}", f"rate {rate}{age}"]


def layout(doc: dict[str, Any]) -> tuple[dict[str, tuple[float, float]], float, float, float]:
    """A layered tree layout: ``(centres by name, box width, picture width, picture height)``.
    One layer per depth; each leaf takes the next slot from the left, a parent sits centred over
    its children."""
    frames = doc["frames"]
    box_w = max(max(len(s) for s in _labels(f)) for f in frames) * _CHAR_W + 16.0
    children: dict[str, list[str]] = {f["name"]: [] for f in frames}
    depth = {f["name"]: f["depth"] for f in frames}
    for f in frames[1:]:
        if f["parent"] in children:
            children[f["parent"]].append(f["name"])
    x: dict[str, float] = {}
    slot = [0]

    def place(name: str) -> float:
        kids = children[name]
        if not kids:
            x[name] = slot[0] * (box_w + _GAP)
            slot[0] += 1
        else:
            xs = [place(k) for k in kids]
            x[name] = (xs[0] + xs[-1]) / 2.0
        return x[name]

    place(frames[0]["name"])
    centres = {n: (_MARGIN + box_w / 2 + x[n], _MARGIN + _BOX_H / 2 + depth[n] * _LAYER_H) for n in x}
    width = 2 * _MARGIN + slot[0] * (box_w + _GAP) - _GAP
    height = 2 * _MARGIN + max(depth.values()) * _LAYER_H + _BOX_H
    return centres, box_w, width, height


def render_svg(doc: dict[str, Any]) -> str:
    """The tree as an SVG document: a box per frame (name, motion and units, owner, rate), an
    arrow from each parent to each child; a stale frame's box dashed red (group class ``stale``)."""
    centres, box_w, width, height = layout(doc)
    by_name = {f["name"]: f for f in doc["frames"]}
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0f}" height="{height:.0f}" '
           f'viewBox="0 0 {width:.0f} {height:.0f}" font-family="monospace" font-size="12">',
           f"<title>RFM frame tree, global frame {escape(doc['global_frame'])}</title>",
           '<defs><marker id="arrow" viewBox="0 0 10 10" refX="10" refY="5" markerWidth="8" markerHeight="8" '
           'orient="auto-start-reverse"><path d="M 0 0 L 10 5 L 0 10 z" fill="#555"/></marker></defs>']
    for f in doc["frames"]:
        if f["parent"] in centres:
            (px, py), (cx, cy) = centres[f["parent"]], centres[f["name"]]
            out.append(f'<line class="edge" x1="{px:.1f}" y1="{py + _BOX_H / 2:.1f}" x2="{cx:.1f}" '
                       f'y2="{cy - _BOX_H / 2:.1f}" stroke="#555" marker-end="url(#arrow)"/>')
    for name, (cx, cy) in centres.items():
        f = by_name[name]
        style = ('stroke="#d62728" stroke-width="2" stroke-dasharray="6 4" fill="#fde0e0"' if f["stale"]
                 else 'stroke="#333" stroke-width="1" fill="#eef4fb"')
        out.append(f'<g class="frame{" stale" if f["stale"] else ""}"><title>{escape(name)}</title>')
        out.append(f'<rect x="{cx - box_w / 2:.1f}" y="{cy - _BOX_H / 2:.1f}" width="{box_w:.1f}" '
                   f'height="{_BOX_H:.1f}" rx="6" {style}/>')
        for i, text in enumerate(_labels(f)):
            weight = ' font-weight="bold"' if i == 0 else ""
            out.append(f'<text x="{cx:.1f}" y="{cy - _BOX_H / 2 + 16 + 14 * i:.1f}" text-anchor="middle"{weight}>'
                       f"{escape(text)}</text>")
        out.append("</g>")
    out.append("</svg>")
    return "\n".join(out) + "\n"


def render_png(doc: dict[str, Any], path: Path) -> None:
    """The same picture as :func:`render_svg`, drawn with matplotlib (Agg) into ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyBboxPatch

    centres, box_w, width, height = layout(doc)
    by_name = {f["name"]: f for f in doc["frames"]}
    dpi = 100.0
    fig = plt.figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, width)
    ax.set_ylim(height, 0)
    ax.axis("off")
    for f in doc["frames"]:
        if f["parent"] in centres:
            (px, py), (cx, cy) = centres[f["parent"]], centres[f["name"]]
            ax.annotate("", xy=(cx, cy - _BOX_H / 2), xytext=(px, py + _BOX_H / 2),
                        arrowprops={"arrowstyle": "->", "color": "#555"})
    for name, (cx, cy) in centres.items():
        f = by_name[name]
        stale = f["stale"]
        ax.add_patch(FancyBboxPatch((cx - box_w / 2, cy - _BOX_H / 2), box_w, _BOX_H, boxstyle="round,pad=0,rounding_size=6",
                                    facecolor="#fde0e0" if stale else "#eef4fb", edgecolor="#d62728" if stale else "#333",
                                    linestyle="--" if stale else "-", linewidth=2 if stale else 1))
        for i, text in enumerate(_labels(f)):
            ax.text(cx, cy - _BOX_H / 2 + 12 + 14 * i, text, ha="center", va="center", family="monospace",
                    fontsize=8, fontweight="bold" if i == 0 else "normal")
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def write_graph(doc: dict[str, Any], path: Path) -> None:
    """Write the picture (SVG or PNG by the file's ending) through a temporary file, so a
    reader never sees half of it."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp{path.suffix}")
    if path.suffix.lower() == ".png":
        render_png(doc, tmp)
    else:
        tmp.write_text(render_svg(doc), encoding="utf-8")
    os.replace(tmp, path)


# ------------------------------------------------------------------ the program
def _graph_path(text: str | None) -> Path | None:
    """The ``--graph`` file, or ``InvalidMessageError`` (one line) for another ending, or PNG
    without matplotlib."""
    if text is None:
        return None
    path = Path(text)
    suffix = path.suffix.lower()
    if suffix not in (".svg", ".png"):
        raise errors.InvalidMessageError(f"--graph {text!r}: the file must end in .svg or .png", "graph")
    if suffix == ".png":
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise errors.InvalidMessageError(
                f"--graph {text!r}: PNG needs matplotlib, which is not installed (pip install -e '.[study]'), "
                "or write an .svg", "graph") from None
    if not path.parent.is_dir():
        raise errors.InvalidMessageError(f"--graph {text!r}: folder {str(path.parent)!r} does not exist", "graph")
    return path


def run(args: argparse.Namespace, stop: threading.Event) -> int:
    import zenoh

    graph = _graph_path(args.graph)
    if args.subtree is not None:
        safe_name(args.subtree, "--subtree")
    client = connect_program(args, "frames", stop)
    with client:
        counter = UpdateCounter(args.window)
        sub = client.session.declare_subscriber(f"{client.prefix}/frames/**", counter.on_sample)
        try:
            listener = client.listener()
            if args.subtree is not None:
                check_frame(listener, args.subtree, "--subtree")
            tty = sys.stdout.isatty()
            next_s = time.monotonic() + (args.window if not args.watch else min(args.window, args.interval))
            while True:
                if stop.wait(max(next_s - time.monotonic(), 0.0)):
                    return stopped_code(stop)
                try:
                    doc = collect(listener, counter, args.subtree, listener.server_id)
                except errors.UnknownFrameError:  # --subtree removed meanwhile
                    if not args.watch:
                        raise
                    doc = None
                if doc is not None:
                    if graph is not None:
                        write_graph(doc, graph)
                        text = f"wrote {graph} ({len(doc['frames'])} frames)"
                    elif args.json:
                        text = json.dumps(doc, indent=None if args.watch else 1)
                    else:
                        text = render_text(doc)
                    if args.watch and tty and not args.json:
                        sys.stdout.write("\x1b[H\x1b[2J")
                    print(text + ("\n" if args.watch and not tty and not args.json else ""), flush=True)
                if not args.watch:
                    return 0
                next_s += args.interval
        finally:
            undeclare(sub)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run_program("frames", run, args)
    except OSError as exc:  # --graph not writable
        print(f"rfm frames: {plain(str(exc))}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
