"""CPU seconds of one process start of this checkout, in the environments the test suite can give
its child processes, side by side.

Every server, program and agent a test starts is a fresh interpreter that imports the library
and the server (``import clients, rfm_server.service``); the suite starts about 230 of them. The
start is measured, in turn and round-robin over the settings, as user + system CPU of the child
(``RUSAGE_CHILDREN``), in three environments:

- ``no bytecode written``: ``PYTHONDONTWRITEBYTECODE=1`` and no cache folder, so every module of
  the repository is compiled from source at every start;
- ``bytecode cached``: written once to a cache folder outside the tree (``PYTHONPYCACHEPREFIX``),
  as ``tests/conftest.py`` arranges where the environment forbids writing beside the sources;
- ``bytecode cached, one BLAS thread``: the same and ``OPENBLAS_NUM_THREADS=1`` (numpy's OpenBLAS
  otherwise starts a thread per core at import), as the suite sets for its children.

Usage::

    .venv/bin/python bench/bench_startup.py [--runs 15]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CMD = [sys.executable, "-c", "import clients, rfm_server.service"]


def _cpu_children() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _settings(cache: Path) -> dict[str, dict[str, str]]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPYCACHEPREFIX", "OPENBLAS_NUM_THREADS")}
    env["PYTHONPATH"] = str(ROOT)
    plain = dict(env, PYTHONDONTWRITEBYTECODE="1")
    cached = {k: v for k, v in env.items() if k != "PYTHONDONTWRITEBYTECODE"}
    cached["PYTHONPYCACHEPREFIX"] = str(cache)
    return {"no bytecode written": plain, "bytecode cached": cached,
            "bytecode cached, one BLAS thread": dict(cached, OPENBLAS_NUM_THREADS="1")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=15, help="starts per setting (default 15)")
    args = ap.parse_args(argv)
    if args.runs < 1:
        print("bench_startup: --runs must be at least 1", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="rfm-bench-startup-") as tmp:
        settings = _settings(Path(tmp))
        for env in settings.values():  # writes the cache of the cached settings; not timed
            subprocess.run(CMD, env=env, cwd=tmp, check=True)
        cpu: dict[str, list[float]] = {name: [] for name in settings}
        load_before = os.getloadavg()
        for _ in range(args.runs):
            for name, env in settings.items():
                c0 = _cpu_children()
                subprocess.run(CMD, env=env, cwd=tmp, check=True)
                cpu[name].append(_cpu_children() - c0)
        load_after = os.getloadavg()
    print(f"load average (1 min) before {load_before[0]:.1f}, after {load_after[0]:.1f}; {args.runs} starts each\n")
    print("| environment | CPU s per start, median (min-max) | ratio to the first |")
    print("|---|---|---|")
    first = statistics.median(next(iter(cpu.values())))
    for name, xs in cpu.items():
        m = statistics.median(xs)
        print(f"| {name} | {m:.3f} ({min(xs):.3f}-{max(xs):.3f}) | {m / first:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
