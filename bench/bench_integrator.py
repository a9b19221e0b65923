"""Benchmark of the float32 Cash-Karp RK5 two-body integrator.

Reports lane-steps per second, single core, side by side in one run:

* numba kernel vectorised over lanes (``backend="numba"``, the default), plain, with the
  analytic intermediate frame (the study's ``f32_if_x64``), with the float32-only offset frame
  (``f32_if``, ``kernel_if32``), the ``floor`` reference (``kernel_floor``, lanes one at a
  time), and the one-lane-at-a-time kernel (``backend="numba_scalar"``), all from
  ``rfm_server.precision._kernels`` (numba: ``pip install 'rfm[study]'``);
* numpy path (``backend="numpy"``, vectorised over lanes);
* a C loop of the same arithmetic (``bench/rk5_twobody.c``), compiled now with
  ``gcc -O2 -fno-fast-math -ffp-contract=off`` if gcc is available: the baseline ratio.

Usage::

    .venv/bin/python bench/bench_integrator.py [--steps 200000] [--lanes 64] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from rfm_server.precision import integrators as I  # noqa: E402
from rfm_server.precision import levels as IM  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
C_SRC = os.path.join(HERE, "rk5_twobody.c")
C_FLAGS = ["-O2", "-fno-fast-math", "-ffp-contract=off"]


def _lanes(L):
    ang = 0.1 * np.arange(L)
    r = np.c_[40 * np.cos(ang), 40 * np.sin(ang)]
    v = np.c_[-0.158 * np.sin(ang), 0.158 * np.cos(ang)]
    return r, v


def bench_python(backend, L, N, use_if=False, repeat=3, frame="analytic", floor=False):
    dt = float(np.float32(0.0155))
    r, v = _lanes(L)
    cp = cv = None
    if use_if:
        cp, cv = IM.select_levels_for_orbit(40.0, 0.2583, 1.0, dt, frame=frame)
    dtype = np.float64 if floor else np.float32
    kw = dict(crit_pos=cp, crit_vel=cv, backend=backend, track_trunc=False, floor=floor)
    best = 0.0
    warm = I.make_lanes(r, v, dtype, cp, cv, frame=frame)
    I.integrate(warm, dt, 5, 1.0, **kw)
    for _ in range(repeat):
        ln = I.make_lanes(r, v, dtype, cp, cv, frame=frame)
        t0 = time.perf_counter()
        I.integrate(ln, dt, N, 1.0, **kw)
        best = max(best, L * N / (time.perf_counter() - t0))
    return best


def bench_c(L, N, repeat=3):
    gcc = shutil.which("gcc")
    if gcc is None:
        return None, "gcc not found"
    T = I.tableau(np.float32)
    coef = [repr(float(x)) for x in T["a"].ravel()] + [repr(float(x)) for x in T["b"]]
    with tempfile.TemporaryDirectory() as d:
        exe = os.path.join(d, "rk5")
        subprocess.run([gcc, *C_FLAGS, "-o", exe, C_SRC, "-lm"], check=True)
        best = 0.0
        for _ in range(repeat):
            out = subprocess.run([exe, str(L), str(N), repr(float(np.float32(0.0155))), *coef],
                                 check=True, capture_output=True, text=True).stdout.split()
            best = max(best, float(out[1]))
    return best, " ".join([gcc, *C_FLAGS])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=200000, help="steps per lane (numba and C)")
    p.add_argument("--lanes", type=int, default=64, help="lanes (numba and C)")
    p.add_argument("--numpy-lanes", type=int, default=4096, help="lanes for the numpy path")
    p.add_argument("--numpy-steps", type=int, default=300, help="steps for the numpy path")
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    a = p.parse_args(argv)
    res = {}
    res["numba_plain"] = bench_python("numba", a.lanes, a.steps)
    res["numba_if"] = bench_python("numba", a.lanes, a.steps, use_if=True)
    res["numba_if32"] = bench_python("numba", a.lanes, a.steps, use_if=True, frame="offset")
    res["numba_floor"] = bench_python("numba", a.lanes, a.steps // 4, floor=True)
    res["numba_scalar_plain"] = bench_python("numba_scalar", a.lanes, a.steps)
    res["numpy_plain"] = bench_python("numpy", a.numpy_lanes, a.numpy_steps, repeat=2)
    res["numpy_if"] = bench_python("numpy", a.numpy_lanes, a.numpy_steps, use_if=True, repeat=2)
    c, how = bench_c(a.lanes, a.steps)
    res["c_plain"] = c
    res["c_build"] = how
    res["machine"] = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus, python {platform.python_version()}"
    print("float32 Cash-Karp RK5 two-body, D = 2, lane-steps per second, one core")
    print(f"  {'numba kernel, plain':32s} {res['numba_plain']:12.3e}")
    print(f"  {'numba kernel, interm. frames':32s} {res['numba_if']:12.3e}")
    print(f"  {'numba kernel, float32-only frame':32s} {res['numba_if32']:12.3e}")
    print(f"  {'numba kernel, floor (float64)':32s} {res['numba_floor']:12.3e}")
    print(f"  {'numba scalar kernel, plain':32s} {res['numba_scalar_plain']:12.3e}")
    print(f"  {'numpy path, plain':32s} {res['numpy_plain']:12.3e}")
    print(f"  {'numpy path, interm. frames':32s} {res['numpy_if']:12.3e}")
    if c is not None:
        print(f"  {'C loop, plain':32s} {c:12.3e}   ({how})")
        print(f"  numba / C = {res['numba_plain'] / c:.2f}   numba scalar / C = {res['numba_scalar_plain'] / c:.2f}")
    else:
        print(f"  C loop: skipped ({how})")
    print(f"  numba / numpy = {res['numba_plain'] / res['numpy_plain']:.1f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
