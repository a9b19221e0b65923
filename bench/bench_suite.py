"""Time the default test tier of this checkout beside the same tier of another revision.

The two suites run in turn (base, this, base, this, ...) on the same machine, so a drift of the
machine's speed falls on both; each pair gives a ratio base/this, and the medians and ranges of
the wall times and of the ratios are printed as a markdown table.

The base revision is checked out into a temporary git worktree with a virtual environment of
its own (``pip install -e '.[test]'``, from pip's cache after the first time); this checkout
runs in ``.venv``. Each run is ``python -m pytest -q -p no:cacheprovider`` in the checkout's
folder, as the README's test command runs it.

Usage::

    .venv/bin/python bench/bench_suite.py --base REV [--runs 3] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_SUMMARY = re.compile(r"(\d+) passed")


def _run_suite(folder: Path, python: Path, timeout_s: float) -> tuple[float, int, str]:
    """Wall seconds, tests passed and the last line of one default-tier run in ``folder``."""
    env = dict(os.environ, CI="1")
    env.pop("PYTHONPATH", None)
    t0 = time.perf_counter()
    out = subprocess.run([str(python), "-m", "pytest", "-q", "-rf", "-p", "no:cacheprovider"], cwd=folder,
                         capture_output=True, text=True, timeout=timeout_s, env=env)
    wall = time.perf_counter() - t0
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    last = lines[-1] if lines else out.stderr.strip()[-200:]
    if out.returncode != 0:
        failed = "; ".join(ln for ln in lines if ln.startswith("FAILED"))
        raise SystemExit(f"bench_suite: the suite in {folder} failed (exit {out.returncode}): {last} {failed}")
    m = _SUMMARY.search(last)
    return wall, int(m.group(1)) if m else 0, last


def _base_checkout(rev: str, where: Path) -> Path:
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(where), rev],
                   check=True, capture_output=True, text=True)
    venv = where / ".venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([str(venv / "bin" / "pip"), "install", "-q", "-e", ".[test]"], cwd=where, check=True)
    return venv / "bin" / "python"


def _stats(xs: list[float]) -> str:
    return f"{statistics.median(xs):.1f} ({min(xs):.1f}-{max(xs):.1f})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the revision to compare with (a commit, tag or branch)")
    ap.add_argument("--runs", type=int, default=3, help="pairs of runs (default 3)")
    ap.add_argument("--timeout-s", type=float, default=900.0, help="bound on one suite run (default 900)")
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args(argv)
    if args.runs < 1:
        print("bench_suite: --runs must be at least 1", file=sys.stderr)
        return 2
    this_python = ROOT / ".venv" / "bin" / "python"
    if not this_python.exists():
        print(f"bench_suite: no {this_python.relative_to(ROOT)}; run the README's test command first", file=sys.stderr)
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="rfm-bench-suite-"))
    base = tmp / "base"
    try:
        base_python = _base_checkout(args.base, base)
        rows: list[dict[str, float]] = []
        for k in range(args.runs):
            wb, nb, _ = _run_suite(base, base_python, args.timeout_s)
            wt, nt, _ = _run_suite(ROOT, this_python, args.timeout_s)
            rows.append({"base_s": wb, "this_s": wt, "ratio": wb / wt, "base_passed": nb, "this_passed": nt})
            print(f"pair {k + 1}: base {wb:.1f} s ({nb} passed), this {wt:.1f} s ({nt} passed), "
                  f"ratio {wb / wt:.2f}", file=sys.stderr)
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"| suite | tests passed | wall s, median (min-max) of {args.runs} |")
    print("|---|---|---|")
    print(f"| base {args.base} | {rows[0]['base_passed']} | {_stats([r['base_s'] for r in rows])} |")
    print(f"| this checkout | {rows[0]['this_passed']} | {_stats([r['this_s'] for r in rows])} |")
    ratios = [r["ratio"] for r in rows]
    print(f"\nratio base/this, pair by pair: median {statistics.median(ratios):.2f} "
          f"(range {min(ratios):.2f}-{max(ratios):.2f})")
    if args.json:
        Path(args.json).write_text(json.dumps({"base": args.base, "pairs": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
