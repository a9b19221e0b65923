"""Benchmark of the RFM core: cached lookups, depth sweep, batch transforms.

Not a test. Run from the repository root::

    python bench/bench_core.py            # full run (about 2 minutes, 2 GB for pytransform3d at 10,000 frames)
    python bench/bench_core.py --quick    # small sizes, seconds

Prints markdown tables (recorded in docs/BENCHMARKS.md, section "Core: lookups, depth, batches").

1. **Single cached lookup + apply**: one state through ``FrameTree.transform_states`` on random
   static trees of 10, 1,000 and 10,000 frames, side by side with pytransform3d's
   ``TransformManager.get_transform`` (``check=False, strict_check=False``: its fastest mode) on
   the same tree and the same frame pairs, applied to one homogeneous point. Both answers are
   compared before timing.
2. **Depth sweep**: lookup + compose + apply through chains of time-varying (uniform) frames of
   depth 1..50 hung in trees of 10 and 10,000 frames: the cost follows the depth, not the size.
3. **Batch**: 100,000 states (N, 6) through a depth-5 path of time-varying frames (a new time
   at each call, so nothing is cached but the path), against a plain numpy ``X @ M.T + c`` of
   the same size.

pytransform3d's ``add_transform`` recomputes all-pairs shortest paths (scipy Dijkstra, an N x N
matrix) on every call, so adding 1,000 frames one by one takes about 40 s and 10,000 frames would
take hours. The benchmark fills the same fields in bulk and recomputes once
(:func:`p3d_manager`): the resulting state, and so ``get_transform``, is the one ``add_transform``
would leave. Its N x N float64 and int32 matrices take 1.2 GB at 10,000 frames.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import numpy as np

from rfm_server import FixedMotion, FrameTree, SampledMotion, UniformMotion
from rfm_server.frames.rotations import quat_to_matrix


# ---------------------------------------------------------------------- trees
def random_static_tree(n_frames: int, seed: int = 0):
    """A random recursive tree of fixed frames: frame k hangs on a uniformly drawn earlier frame
    (expected depth about ln N). Returns the RFM tree and the list of (child, parent, H_child2parent)."""
    rng = np.random.default_rng(seed)
    tree = FrameTree("f0")
    edges = []
    for k in range(1, n_frames):
        parent = f"f{int(rng.integers(0, k))}"
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        p = rng.normal(size=3) * 10.0
        tree.add(f"f{k}", parent, FixedMotion(p, q))
        H = np.eye(4)
        H[:3, :3] = quat_to_matrix(q)
        H[:3, 3] = p
        edges.append((f"f{k}", parent, H))
    return tree, edges


def p3d_manager(edges):
    """A pytransform3d TransformManager holding ``edges``, built in bulk (see module doc)."""
    from pytransform3d.transform_manager import TransformManager

    tm = TransformManager(strict_check=False, check=False)
    index: dict[str, int] = {}
    for child, parent, _ in edges:
        for name in (child, parent):
            if name not in index:
                index[name] = len(tm.nodes)
                tm.nodes.append(name)
    for child, parent, H in edges:
        key = (child, parent)
        tm.transform_to_ij_index[key] = len(tm.i)
        tm.i.append(index[child])
        tm.j.append(index[parent])
        tm._set_transform(key, H)
    tm._recompute_shortest_path()
    return tm


def _per_call_s(fn, calls: int, repeat: int) -> float:
    """Median over ``repeat`` runs of the time per call of ``fn`` (which makes ``calls`` calls)."""
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        runs.append((time.perf_counter() - t0) / calls)
    return statistics.median(runs)


# ---------------------------------------------------------------------- 1. cached lookups
def bench_lookup(sizes, n_pairs, repeat, p3d_max):
    rows = []
    state6 = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    point3 = state6[:3].copy()
    point_h = np.array([1.0, 2.0, 3.0, 1.0])
    for n in sizes:
        t0 = time.perf_counter()
        tree, edges = random_static_tree(n)
        build_rfm = time.perf_counter() - t0
        rng = np.random.default_rng(1)
        pairs = [(f"f{a}", f"f{b}") for a, b in rng.integers(0, n, size=(n_pairs, 2))]
        links = [len(tree.path(b, a)) - 1 for a, b in pairs]
        for a, b in pairs:  # warm: paths and static compositions cached
            tree.transform_states(b, a, 0.0, state6)

        def rfm6():
            for a, b in pairs:
                tree.transform_states(b, a, 0.0, state6)

        def rfm3():
            for a, b in pairs:
                tree.transform_states(b, a, 0.0, point3)

        t_rfm6 = _per_call_s(rfm6, len(pairs), repeat)
        t_rfm3 = _per_call_s(rfm3, len(pairs), repeat)
        row = dict(n=n, mean_links=float(np.mean(links)), max_links=int(max(links)),
                   max_depth=max(tree.depth(x) for x in tree), rfm6_us=t_rfm6 * 1e6, rfm3_us=t_rfm3 * 1e6,
                   build_rfm_s=build_rfm, p3d_us=None, build_p3d_s=None)
        if n <= p3d_max:
            t0 = time.perf_counter()
            tm = p3d_manager(edges)
            row["build_p3d_s"] = time.perf_counter() - t0
            for a, b in pairs:  # same answers (and warm its path cache)
                ours = tree.transform_states(b, a, 0.0, point3)
                theirs = tm.get_transform(a, b) @ point_h
                np.testing.assert_allclose(theirs[:3], ours, rtol=1e-9, atol=1e-9)

            def p3d():
                for a, b in pairs:
                    tm.get_transform(a, b) @ point_h

            row["p3d_us"] = _per_call_s(p3d, len(pairs), repeat) * 1e6
            del tm
        rows.append(row)
        print(f"  lookup n={n}: rfm {row['rfm6_us']:.2f} us, p3d {row['p3d_us']}", file=sys.stderr, flush=True)
    return rows


# ---------------------------------------------------------------------- 2. depth sweep
def bench_depth(sizes, depths, repeat, calls=200):
    """Time-varying chain of max(depths) uniform frames under the root of a static tree of n frames."""
    rows = []
    for n in sizes:
        tree, _ = random_static_tree(n, seed=2)
        rng = np.random.default_rng(3)
        parent = "f0"
        for k in range(1, max(depths) + 1):
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            tree.add(f"c{k}", parent, UniformMotion(rng.normal(size=3), rng.normal(size=3) * 0.1, q, rng.normal(size=3) * 0.01))
            parent = f"c{k}"
        state6 = np.ones(6)
        times = np.linspace(0.0, 10.0, calls)
        for d in depths:
            src = f"c{d}"
            tree.transform_states("f0", src, 0.0, state6)

            def run():
                for t in times:
                    tree.transform_states("f0", src, t, state6)

            rows.append(dict(n=len(tree), depth=d, us=_per_call_s(run, calls, repeat) * 1e6))
    return rows


# ---------------------------------------------------------------------- 3. batch
def depth5_tree():
    """A depth-5 path of time-varying frames: uniform (rotating, moving), sampled, uniform in km."""
    rng = np.random.default_rng(4)
    tree = FrameTree("w")

    def q():
        v = rng.normal(size=4)
        return v / np.linalg.norm(v)

    tree.add("c1", "w", UniformMotion(rng.normal(size=3) * 1e3, rng.normal(size=3), q(), [0, 0, 7.29e-5]))
    tree.add("c2", "c1", UniformMotion(rng.normal(size=3), rng.normal(size=3), q(), rng.normal(size=3) * 1e-2))
    ts = np.linspace(-10.0, 1000.0, 50)
    tree.add("c3", "c2", SampledMotion(ts, rng.normal(size=(50, 3)), rng.normal(size=(50, 3)),
                                       [q() for _ in ts], None))
    tree.add("c4", "c3", UniformMotion(rng.normal(size=3), rng.normal(size=3), q(), rng.normal(size=3) * 1e-2), "km")
    tree.add("c5", "c4", UniformMotion(rng.normal(size=3), rng.normal(size=3), q(), rng.normal(size=3) * 1e-2))
    return tree


def bench_batch(n_states, repeat):
    tree = depth5_tree()
    assert len(tree.path("w", "c5")) - 1 == 5
    X = np.random.default_rng(5).normal(size=(n_states, 6))
    times = iter(np.linspace(0.0, 900.0, 10 * repeat + 10))
    tree.transform_states("w", "c5", 0.0, X)

    def rfm():
        tree.transform_states("w", "c5", float(next(times)), X)

    T = tree.transform("w", "c5", 1.0)
    M, c = T.matrix.copy(), T.offset.copy()

    def plain():
        Y = X @ M.T
        Y += c

    def plain_expr():
        X @ M.T + c

    def compose_only():
        tree.transform("w", "c5", float(next(times)))

    X32 = X.astype(np.float32)

    def rfm32():
        tree.transform_states("w", "c5", float(next(times)), X32, keep_dtype=True)

    out = {}
    for name, fn in [("rfm", rfm), ("rfm_float32_keep", rfm32), ("numpy_inplace", plain), ("numpy_expr", plain_expr)]:
        out[name] = n_states / _per_call_s(fn, 1, repeat)
    out["compose_us"] = _per_call_s(compose_only, 1, repeat) * 1e6
    return out


# ---------------------------------------------------------------------- 4. one time-varying edge
def bench_edges(repeat, calls=2000):
    """One state through 1-2 links of each motion model, at a new time at each call (nothing
    cached but the path): ``up`` follows the link's definition, ``down`` inverts it."""
    from rfm_server.frames.motion import KeplerMotion

    tree = FrameTree("sun", "km", "s")
    tree.add("earth", "sun", KeplerMotion(1.32712440018e11, 1.496e8, 0.0167, 0.1, 0.2, 0.3, 0.4))
    tree.add("moon", "earth", KeplerMotion(398600.4418, 384400.0, 0.0549, 0.09, 0.5, 0.6, 0.7))
    q = [0.9238795325112867, 0.0, 0.0, 0.3826834323650898]
    tree.add("fix", "earth", FixedMotion([1.0, 2.0, 3.0], q))
    tree.add("uni", "earth", UniformMotion([1.0, 2.0, 3.0], [0.1, 0.0, 0.0], q, [1e-4, 0.0, 7.29e-5]))
    cases = [("fixed, 1 link", "earth", "fix"), ("uniform, 1 link up", "earth", "uni"),
             ("uniform, 1 link down", "uni", "earth"), ("Kepler, 1 link up", "sun", "earth"),
             ("Kepler, 1 link down", "earth", "sun"), ("Kepler, 2 links up (moon -> sun)", "sun", "moon"),
             ("uniform up + Kepler up (uni -> sun)", "sun", "uni")]
    state6 = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    times = np.linspace(0.0, 1e5, calls).tolist()
    rows = []
    for label, target, source in cases:
        tree.transform_states(target, source, 0.0, state6)

        def run():
            for t in times:
                tree.transform_states(target, source, t, state6)

        rows.append(dict(label=label, target=target, source=source, us=_per_call_s(run, calls, repeat) * 1e6))
    return rows


# ---------------------------------------------------------------------- report
def environment() -> list[str]:
    lines = [
        f"- Python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}, "
        f"{os.cpu_count()} cores ({_cpu_name()})",
        "- OPENBLAS_CORETYPE=" + os.environ.get("OPENBLAS_CORETYPE", "(unset)")
        + ", OPENBLAS_L2_SIZE=" + os.environ.get("OPENBLAS_L2_SIZE", "(unset)"),
    ]
    try:
        import threadpoolctl

        for info in threadpoolctl.threadpool_info():
            lines.append(
                f"- BLAS: {info.get('internal_api')} {info.get('version')}, kernel {info.get('architecture')}, "
                f"{info.get('num_threads')} threads"
            )
    except ImportError:
        lines.append("- BLAS kernel: unknown (threadpoolctl not installed)")
    try:
        import pytransform3d

        lines.append(f"- pytransform3d {pytransform3d.__version__}")
    except ImportError:
        pass
    return lines


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes and few repeats")
    ap.add_argument("--pairs", type=int, default=500, help="frame pairs per tree size")
    ap.add_argument("--repeat", type=int, default=15, help="timed runs; the median is reported")
    ap.add_argument("--p3d-max-frames", type=int, default=10_000,
                    help="largest tree given to pytransform3d (its N x N matrices: 12 bytes x N^2)")
    ap.add_argument("--json", metavar="PATH", help="also write the figures as JSON to PATH")
    args = ap.parse_args(argv)
    if args.quick:
        sizes, depth_sizes, depths, n_states, pairs, repeat = (10, 1000), (10, 1000), (1, 5, 20), 100_000, 100, 5
    else:
        sizes, depth_sizes, depths, n_states, pairs, repeat = (
            (10, 1000, 10_000), (10, 10_000), (1, 2, 5, 10, 20, 50), 100_000, args.pairs, args.repeat)

    lookup = bench_lookup(sizes, pairs, repeat, args.p3d_max_frames)
    depth = bench_depth(depth_sizes, depths, repeat)
    batch = bench_batch(n_states, max(repeat, 20))
    edges = bench_edges(repeat)

    print("### Single cached lookup + apply (one state), static random trees\n")
    print("| frames | max depth | links per pair (mean / max) | RFM, (6,) state | RFM, (3,) position | "
          "pytransform3d get_transform @ point | speed-up | build RFM / p3d |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in lookup:
        p3d = "not run (bounded)" if r["p3d_us"] is None else f"{r['p3d_us']:.2f} us"
        ratio = "" if r["p3d_us"] is None else f"{r['p3d_us'] / r['rfm6_us']:.1f}x"
        build = f"{r['build_rfm_s']:.2f} s / " + ("-" if r["build_p3d_s"] is None else f"{r['build_p3d_s']:.1f} s (bulk)")
        print(f"| {r['n']:,} | {r['max_depth']} | {r['mean_links']:.1f} / {r['max_links']} | {r['rfm6_us']:.2f} us | "
              f"{r['rfm3_us']:.2f} us | {p3d} | {ratio} | {build} |")
    print(f"\nMedian of {repeat} runs over {pairs} random frame pairs each (same pairs for both libraries).\n")

    print("### Depth sweep: lookup + compose + apply, time-varying chain (uniform frames)\n")
    ns = sorted({r["n"] for r in depth})
    print("| path depth | " + " | ".join(f"tree of {n:,} frames" for n in ns) + " |")
    print("|---:|" + "---:|" * len(ns))
    for d in depths:
        cells = [next(r["us"] for r in depth if r["n"] == n and r["depth"] == d) for n in ns]
        print(f"| {d} | " + " | ".join(f"{c:.1f} us" for c in cells) + " |")
    print()

    print(f"### Batch: {n_states:,} states (N, 6) through a depth-5 time-varying path\n")
    print("| what | states per second |")
    print("|---|---:|")
    print(f"| RFM `transform_states` (compose at a new time + apply), float64 | {batch['rfm'] / 1e6:.1f} M/s |")
    print(f"| RFM, float32 in, `keep_dtype=True` | {batch['rfm_float32_keep'] / 1e6:.1f} M/s |")
    print(f"| baseline: plain numpy `Y = X @ M.T; Y += c`, same size | {batch['numpy_inplace'] / 1e6:.1f} M/s |")
    print(f"| baseline: plain numpy `X @ M.T + c` | {batch['numpy_expr'] / 1e6:.1f} M/s |")
    print(f"\nComposing the depth-5 transform alone: {batch['compose_us']:.1f} us.\n")
    print("### One state through time-varying links (lookup + compose at a new time + apply)\n")
    print("| links | per call |")
    print("|---|---:|")
    for r in edges:
        print(f"| {r['label']} (`{r['target']} <- {r['source']}`) | {r['us']:.1f} us |")
    print()
    print("Environment:\n")
    print("\n".join(environment()))
    if args.json:
        import json

        with open(args.json, "w") as fh:
            json.dump({"lookup": lookup, "depth": depth, "batch": batch, "edges": edges, "environment": environment()}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
