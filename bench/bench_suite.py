"""Time the default test tier of this checkout beside the same tier of another revision.

The two suites run in turn (base, this, base, this, ...) on the same machine, so a drift of the
machine's speed falls on both; each pair gives a ratio base/this, and the medians and ranges of
the wall times, of the CPU seconds (user + system of the suite and every process it started)
and of the ratios are printed as a markdown table, with the load average before and after.
Before the timed pairs each suite is collected once (``--collect-only``), so that whatever
bytecode a suite may cache is written before, not during, its first timed run.

``--bytecode cached`` runs both suites with bytecode written to a fresh cache folder
(``PYTHONPYCACHEPREFIX``, ``PYTHONDONTWRITEBYTECODE`` removed), as on a machine that caches
bytecode by default; the default (``env``) runs them in this process's environment.

The base revision is checked out into a temporary git worktree with a virtual environment of
its own (``pip install -e '.[test]'``, from pip's cache after the first time); this checkout
runs in ``.venv``. Each run is ``python -m pytest -q -p no:cacheprovider`` in the checkout's
folder, as the README's test command runs it.

``--same-files`` adds a third suite to each pair: this checkout's tier restricted to the test
files the base's tier has (as they are in this checkout, with the tests added to them since) and
the files named by ``--also`` (those that took over tests the base had elsewhere, e.g. its
server-process protocol tests moved to in-process handlers): the base's behaviours, at least,
measured on both revisions; the ratio base/that suite is printed beside the whole tier's.

Usage::

    .venv/bin/python bench/bench_suite.py --base REV [--runs 3] [--bytecode env|cached] [--json OUT]
        [--same-files [--also tests/test_x.py ...]]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_SUMMARY = re.compile(r"(\d+) passed")


def _cpu_children() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _run_suite(folder: Path, python: Path, timeout_s: float, env: dict[str, str],
               extra: tuple[str, ...] = ()) -> tuple[float, float, int, str]:
    """Wall seconds, CPU seconds, tests passed and the last line of one default-tier run in ``folder``."""
    cpu0 = _cpu_children()
    t0 = time.perf_counter()
    out = subprocess.run([str(python), "-m", "pytest", "-q", "-rf", "-p", "no:cacheprovider", *extra], cwd=folder,
                         capture_output=True, text=True, timeout=timeout_s, env=env)
    wall = time.perf_counter() - t0
    cpu = _cpu_children() - cpu0
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    last = lines[-1] if lines else out.stderr.strip()[-200:]
    if out.returncode != 0:
        failed = "; ".join(ln for ln in lines if ln.startswith("FAILED"))
        raise SystemExit(f"bench_suite: the suite in {folder} failed (exit {out.returncode}): {last} {failed}")
    m = _SUMMARY.search(last)
    return wall, cpu, int(m.group(1)) if m else 0, last


def _suite_env(bytecode: str, cache: Path) -> dict[str, str]:
    env = dict(os.environ, CI="1")
    env.pop("PYTHONPATH", None)
    if bytecode == "cached":
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = str(cache)
    return env


def _load() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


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
    ap.add_argument("--bytecode", choices=["env", "cached"], default="env",
                    help="env: the environment as it is (default); cached: both suites cache bytecode in a fresh folder")
    ap.add_argument("--python", default=None,
                    help="the interpreter of this checkout's suite (default: .venv/bin/python of the checkout)")
    ap.add_argument("--json", help="also write the figures to this file")
    ap.add_argument("--same-files", action="store_true",
                    help="also run this checkout's tests in the base's test files (plus --also) in each pair")
    ap.add_argument("--also", nargs="*", default=[], metavar="FILE",
                    help="with --same-files: more test files of this checkout that took over tests of the base")
    args = ap.parse_args(argv)
    if args.runs < 1:
        print("bench_suite: --runs must be at least 1", file=sys.stderr)
        return 2
    this_python = Path(args.python) if args.python else ROOT / ".venv" / "bin" / "python"
    if not this_python.exists():
        print(f"bench_suite: no {this_python}; run the README's install command first, or name one with --python",
              file=sys.stderr)
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="rfm-bench-suite-"))
    base = tmp / "base"
    try:
        base_python = _base_checkout(args.base, base)
        same: tuple[str, ...] = ()
        if args.same_files:
            kept = sorted(str(f.relative_to(base)) for f in (base / "tests").glob("test_*.py"))
            missing = [f for f in kept + list(args.also) if not (ROOT / f).is_file()]
            if missing:
                print(f"bench_suite: not in this checkout: {' '.join(missing)} (name their successors with --also)",
                      file=sys.stderr)
                return 2
            same = tuple(dict.fromkeys(kept + list(args.also)))
        env = _suite_env(args.bytecode, tmp / "pycache")
        for folder, python in ((base, base_python), (ROOT, this_python)):
            subprocess.run([str(python), "-m", "pytest", "-q", "-p", "no:cacheprovider", "--collect-only", "-n", "0"],
                           cwd=folder, capture_output=True, timeout=args.timeout_s, env=env)
        load_before = _load()
        rows: list[dict[str, float]] = []
        for k in range(args.runs):
            wb, cb, nb, _ = _run_suite(base, base_python, args.timeout_s, env)
            wt, ct, nt, _ = _run_suite(ROOT, this_python, args.timeout_s, env)
            row = {"base_s": wb, "this_s": wt, "ratio": wb / wt, "base_cpu_s": cb, "this_cpu_s": ct,
                   "cpu_ratio": cb / ct, "base_passed": nb, "this_passed": nt}
            more = ""
            if same:
                ws, cs, ns, _ = _run_suite(ROOT, this_python, args.timeout_s, env, same)
                row.update({"same_s": ws, "same_cpu_s": cs, "same_passed": ns, "same_ratio": wb / ws,
                            "same_cpu_ratio": cb / cs})
                more = f"; the base's files here {ws:.1f} s, {cs:.1f} CPU s ({ns} passed), ratio {wb / ws:.2f} wall"
            rows.append(row)
            print(f"pair {k + 1}: base {wb:.1f} s, {cb:.1f} CPU s ({nb} passed), this {wt:.1f} s, {ct:.1f} CPU s "
                  f"({nt} passed), ratio {wb / wt:.2f} wall, {cb / ct:.2f} CPU{more}; load {_load()}", file=sys.stderr)
        load_after = _load()
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"bytecode: {args.bytecode}; load average (1, 5, 15 min) before {load_before}, after {load_after}\n")
    print(f"| suite | tests passed | wall s, median (min-max) of {args.runs} | CPU s, median (min-max) |")
    print("|---|---|---|---|")
    print(f"| base {args.base} | {rows[0]['base_passed']} | {_stats([r['base_s'] for r in rows])} | "
          f"{_stats([r['base_cpu_s'] for r in rows])} |")
    print(f"| this checkout | {rows[0]['this_passed']} | {_stats([r['this_s'] for r in rows])} | "
          f"{_stats([r['this_cpu_s'] for r in rows])} |")
    if same:
        print(f"| this checkout, the base's {len(same) - len(args.also)} test files + {' '.join(args.also) or 'none'} "
              f"| {rows[0]['same_passed']} | {_stats([r['same_s'] for r in rows])} | "
              f"{_stats([r['same_cpu_s'] for r in rows])} |")
    pairs = [("ratio", "wall", "this"), ("cpu_ratio", "CPU", "this")]
    if same:
        pairs += [("same_ratio", "wall", "the base's files here"), ("same_cpu_ratio", "CPU", "the base's files here")]
    for key, what, who in pairs:
        xs = [r[key] for r in rows]
        print(f"\nratio base/{who} in {what}, pair by pair: median {statistics.median(xs):.2f} "
              f"(range {min(xs):.2f}-{max(xs):.2f})")
    if args.json:
        Path(args.json).write_text(json.dumps({"base": args.base, "bytecode": args.bytecode, "same_files": list(same),
                                               "load_before": load_before,
                                               "load_after": load_after, "pairs": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
