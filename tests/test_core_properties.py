"""Property tests of the frame tree on seeded random trees.

Trees of up to 1,000 frames and depth 20 mix the four public motion models (fixed, uniform,
sampled, Kepler) and the length units m / km / AU and time units s / TU. Properties:

- round trip A -> B -> A is the identity within 1e-12 relative;
- A -> C equals (B -> C) @ (A -> B) within 1e-12 relative;
- ``T.inverse() @ T`` is the identity within 1e-12 relative;
- the path found equals a brute-force breadth-first search on the undirected tree;
- a cache hit is bit-identical to a fresh computation (a second tree built from the same seed);
- ``keep_dtype`` keeps float32; an (N, 6) batch equals the row-by-row result.

"Relative" is made precise with the componentwise forward-error bound of an affine chain:
for ``y = M x + c`` composed along a path, the rounding error of each component is at most
a small multiple of ``eps`` times ``(|M_1| ... |M_k|) |x| + ...`` (the same composition done on
absolute values, :func:`magnitude`). A tolerance of ``1e-12`` times that bound (about 4,500
ulps) is what "1e-12 relative" means here: it does not depend on how far from the global frame
the frames sit, nor on the units, and an error in a formula (wrong sign, wrong unit factor)
exceeds it by many orders of magnitude.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from rfm_server import (
    ComposedMotion,
    FixedMotion,
    FrameTree,
    KeplerMotion,
    SampledMotion,
    StateTransform,
    UniformMotion,
)
from rfm_server.frames.units import LENGTH_UNITS_M, MU_SUN_M3_PER_S2, TIME_UNITS_S

REL = 1e-12
LENGTH_UNITS = ("m", "km", "AU")
TIME_UNITS = ("s", "TU")
#: query times of the tree (tree time unit: s), all inside every sampled window
QUERY_TIMES_S = (0.0, 13.25, 57.5, 99.0)


# ---------------------------------------------------------------------- random trees
def _random_quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _random_motion(rng: np.random.Generator, kind: str, parent_lu: str, parent_tu: str):
    """A motion in the parent's units with magnitudes that are physical in metres/seconds."""
    L = LENGTH_UNITS_M[parent_lu]
    T = TIME_UNITS_S[parent_tu]
    pos = rng.normal(size=3) * 10.0 ** rng.uniform(0, 8) / L  # 1 m .. 1e8 m
    if kind == "fixed":
        return FixedMotion(pos, _random_quat(rng))
    if kind == "uniform":
        return UniformMotion(
            pos,
            rng.normal(size=3) * 10.0 ** rng.uniform(-1, 3) * T / L,  # 0.1 .. 1000 m/s
            _random_quat(rng),
            rng.normal(size=3) * 1e-3 * T,  # ~1e-3 rad/s
            epoch=float(rng.uniform(-50, 50)) / T,
            angular_velocity_in=str(rng.choice(["parent", "self"])),
        )
    if kind == "sampled":
        n = int(rng.integers(2, 7))
        ts_s = np.sort(np.concatenate([[-5.0, 105.0], rng.uniform(-5, 105, size=n - 2)]))
        ts_s = np.unique(ts_s)
        m = ts_s.size
        return SampledMotion(
            ts_s / T,
            pos + rng.normal(size=(m, 3)) * 100.0 / L,
            rng.normal(size=(m, 3)) * 10.0 * T / L,
            np.array([_random_quat(rng) for _ in range(m)]),
            rng.normal(size=(m, 3)) * 1e-3 * T,
        )
    if kind == "kepler":
        a_m = 10.0 ** rng.uniform(6.5, 11.5)
        return KeplerMotion(
            mu=MU_SUN_M3_PER_S2 * T**2 / L**3,
            a=a_m / L,
            e=float(rng.uniform(0, 0.9)),
            i=float(rng.uniform(0, math.pi)),
            raan=float(rng.uniform(0, 2 * math.pi)),
            argp=float(rng.uniform(0, 2 * math.pi)),
            mean_anomaly=float(rng.uniform(0, 2 * math.pi)),
            epoch=float(rng.uniform(-100, 100)) / T,
        )
    raise AssertionError(kind)


def random_tree(
    seed: int,
    n_frames: int,
    max_depth: int = 20,
    kinds: tuple[str, ...] = ("fixed", "uniform", "sampled", "kepler"),
) -> tuple[FrameTree, dict[str, str | None]]:
    """A tree of ``n_frames`` frames (root included) whose deepest frame is at ``max_depth``
    (when ``n_frames > max_depth``). Returns the tree and the parent of each frame."""
    rng = np.random.default_rng(seed)
    tree = FrameTree("f0", "m", "s")
    parents: dict[str, str | None] = {"f0": None}
    depth = {"f0": 0}
    names = ["f0"]
    for k in range(1, n_frames):
        name = f"f{k}"
        if k <= max_depth:  # a spine that reaches max_depth
            parent = names[k - 1]
        else:
            while True:
                parent = names[int(rng.integers(0, len(names)))]
                if depth[parent] < max_depth:
                    break
        pf = tree.frame(parent)
        kind = str(rng.choice(kinds))
        lu = str(rng.choice(LENGTH_UNITS))
        tu = str(rng.choice(TIME_UNITS))
        tree.add(name, parent, _random_motion(rng, kind, pf.length_unit, pf.time_unit), lu, tu)
        parents[name] = parent
        depth[name] = depth[parent] + 1
        names.append(name)
    return tree, parents


def bfs_path(parents: dict[str, str | None], source: str, target: str) -> list[str]:
    """Brute-force breadth-first search on the undirected tree: source ... target."""
    adj: dict[str, list[str]] = {n: [] for n in parents}
    for n, p in parents.items():
        if p is not None:
            adj[n].append(p)
            adj[p].append(n)
    prev: dict[str, str | None] = {source: None}
    todo = deque([source])
    while todo:
        x = todo.popleft()
        if x == target:
            break
        for y in adj[x]:
            if y not in prev:
                prev[y] = x
                todo.append(y)
    out = [target]
    while out[-1] != source:
        out.append(prev[out[-1]])  # type: ignore[arg-type]
    return out[::-1]


# ---------------------------------------------------------------------- error bounds
def _abs_compose(
    a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Absolute-value composition of ``b @ a`` (apply ``a`` first)."""
    return b[0] @ a[0], b[0] @ a[1] + b[1]


def _abs(T: StateTransform) -> tuple[np.ndarray, np.ndarray]:
    return np.abs(T.matrix), np.abs(T.offset)


def _composed_parts(motion, t_tree: float, order: int, inverted: bool) -> list[StateTransform]:
    """The captured links of a re-parented frame's ComposedMotion, in the order applied."""
    parts: list[StateTransform] = []
    for e in motion.edges:
        if isinstance(e.motion, ComposedMotion):
            parts.extend(_composed_parts(e.motion, t_tree, order, e.inverted))
        else:
            parts.append(e.transform(t_tree, order))
    if inverted:
        parts = [T.inverse() for T in reversed(parts)]
    return parts


def magnitude(tree: FrameTree, target: str, source: str, t: float, order: int = 2):
    """(|M|, |c|) composed step by step along the path: bounds every intermediate value.
    A re-parented link (ComposedMotion) counts with the links it was composed from."""
    names = tree.path(target, source)
    n = 3 * order
    acc = (np.eye(n), np.zeros(n))
    for a, b in zip(names[:-1], names[1:]):
        forward = tree.frame(a).parent == b
        motion = tree.frame(a if forward else b).motion
        if isinstance(motion, ComposedMotion):
            for T in _composed_parts(motion, t, order, not forward):
                acc = _abs_compose(acc, _abs(T))
        else:
            acc = _abs_compose(acc, _abs(tree.transform(b, a, t, order)))
    return acc


def assert_transform_close(A: StateTransform, B: StateTransform, mag) -> None:
    Mabs, cabs = mag
    # an entry that is exactly 0 (a rotation by a multiple of 90 degrees) is computed as
    # ~1e-16: measure matrix errors against the largest term of their row as well
    tol_M = REL * (Mabs + Mabs.max(axis=1, keepdims=True) + 1e-300)
    tol_c = REL * (cabs + 1e-300)
    errM = np.abs(A.matrix - B.matrix)
    errc = np.abs(A.offset - B.offset)
    assert np.all(errM <= tol_M), f"matrix error {np.max(errM / tol_M):.3g} x tolerance"
    assert np.all(errc <= tol_c), f"offset error {np.max(errc / tol_c):.3g} x tolerance"


# ---------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def big_tree():
    """1,000 frames, depth 20, every motion kind, mixed units."""
    tree, parents = random_tree(seed=20240611, n_frames=1000, max_depth=20)
    return tree, parents


def _pairs(seed: int, names: list[str], n: int) -> list[tuple[str, str, str]]:
    rng = np.random.default_rng(seed)
    return [tuple(str(x) for x in rng.choice(names, size=3)) for _ in range(n)]  # type: ignore[misc]


def _queries(tree: FrameTree, frames_seed: int, times_seed: int, n: int = 150):
    """``n`` seeded queries: three frames (``_pairs``) and a time from QUERY_TIMES_S each, with
    the generator of the times (the tests draw their states from it too)."""
    rng = np.random.default_rng(times_seed)
    for a, b, c in _pairs(frames_seed, list(tree), n):
        yield a, b, c, float(rng.choice(QUERY_TIMES_S)), rng


def test_big_tree_has_the_announced_shape(big_tree):
    tree, parents = big_tree
    assert len(tree) == 1000
    assert max(tree.depth(n) for n in tree) == 20
    kinds = {tree.frame(n).motion.kind for n in tree if n != "f0"}
    assert kinds == {"fixed", "uniform", "sampled", "kepler"}
    assert {tree.frame(n).length_unit for n in tree} == set(LENGTH_UNITS)
    assert {tree.frame(n).time_unit for n in tree} == set(TIME_UNITS)


# ---------------------------------------------------------------------- properties
def test_round_trip_is_identity(big_tree):
    tree, _ = big_tree
    for a, b, _, t, rng in _queries(tree, 2, 1):
        fa = tree.frame(a)
        x = np.concatenate(
            [rng.normal(size=3) * 1e3 / LENGTH_UNITS_M[fa.length_unit],
             rng.normal(size=3) * 10.0 * TIME_UNITS_S[fa.time_unit] / LENGTH_UNITS_M[fa.length_unit]]
        )
        T_a2b = tree.transform(b, a, t)
        T_b2a = tree.transform(a, b, t)
        y = T_a2b.apply(x)
        back = T_b2a.apply(y)
        Mab, cab = magnitude(tree, b, a, t)
        Mba, cba = magnitude(tree, a, b, t)
        bound = Mba @ (Mab @ np.abs(x) + cab) + cba
        err = np.abs(back - x)
        assert np.all(err <= REL * bound), (a, b, t, np.max(err / bound))


def test_composition_follows_any_intermediate_frame(big_tree):
    tree, _ = big_tree
    for a, b, c, t, rng in _queries(tree, 4, 3):
        direct = tree.transform(c, a, t)
        T_ab = tree.transform(b, a, t)
        T_bc = tree.transform(c, b, t)
        composed = T_bc @ T_ab
        mag_direct = magnitude(tree, c, a, t)
        mag_ab, mag_bc = magnitude(tree, b, a, t), magnitude(tree, c, b, t)
        mag_comp = _abs_compose(mag_ab, mag_bc)
        mag = (mag_direct[0] + mag_comp[0], mag_direct[1] + mag_comp[1])
        assert_transform_close(direct, composed, mag)


def test_inverse_composes_to_identity(big_tree):
    tree, _ = big_tree
    for a, b, _, t, rng in _queries(tree, 6, 5):
        for order in (1, 2, 3):
            T = tree.transform(b, a, t, order)
            Ti = T.inverse()
            I = Ti @ T
            n = 3 * order
            absT = (np.abs(T.matrix), np.abs(T.offset))
            absTi = (np.abs(Ti.matrix), np.abs(Ti.offset))
            mag = _abs_compose(absT, absTi)
            assert_transform_close(I, StateTransform(np.eye(n), np.zeros(n)), mag)


def test_path_equals_brute_force_bfs(big_tree):
    tree, parents = big_tree
    names = list(tree)
    for a, b, _ in _pairs(7, names, 300):
        expected = bfs_path(parents, a, b)
        assert tree.path(b, a) == expected
        # the shared node is the one of smallest depth on the path
        shared = tree.shared_node(b, a)
        assert shared in expected
        assert tree.depth(shared) == min(tree.depth(n) for n in expected)


def test_path_equals_bfs_after_rerooting():
    tree, parents = random_tree(seed=11, n_frames=300, max_depth=20)
    tree.set_global("f20")  # the bottom of the spine
    names = list(tree)
    for a, b, _ in _pairs(8, names, 200):
        assert tree.path(b, a) == bfs_path(parents, a, b)


def test_cache_hit_is_bit_identical_to_fresh_computation():
    tree1, _ = random_tree(seed=99, n_frames=400, max_depth=20)
    names = list(tree1)
    pairs = _pairs(9, names, 100)
    for a, b, _ in pairs:
        for t in QUERY_TIMES_S:
            tree1.transform(b, a, t)  # warm: paths and static edges cached
    hits_before = tree1.path_cache_hits
    tree2, _ = random_tree(seed=99, n_frames=400, max_depth=20)  # same definitions, cold caches
    for a, b, _ in pairs:
        for t in QUERY_TIMES_S:
            for order in (1, 2, 3):
                warm = tree1.transform(b, a, t, order)
                fresh = tree2.transform(b, a, t, order)
                assert np.array_equal(warm.matrix, fresh.matrix), (a, b, t, order)
                assert np.array_equal(warm.offset, fresh.offset), (a, b, t, order)
    assert tree1.path_cache_hits > hits_before  # the warm tree really answered from its cache


def test_first_answer_of_a_fresh_tree_equals_the_cached_answer():
    """Fresh = never asked before (no path or static edge cached), one query per new tree."""
    pairs = _pairs(10, [f"f{k}" for k in range(120)], 5)
    warm_tree, _ = random_tree(seed=5, n_frames=120, max_depth=20)
    for a, b, _ in pairs:
        warm_tree.transform(b, a, 57.5)
        warm_tree.transform(b, a, 57.5)
        cold, _ = random_tree(seed=5, n_frames=120, max_depth=20)
        assert cold.path_cache_misses == 0
        T_cold = cold.transform(b, a, 57.5)
        T_warm = warm_tree.transform(b, a, 57.5)
        assert np.array_equal(T_cold.matrix, T_warm.matrix)
        assert np.array_equal(T_cold.offset, T_warm.offset)


def test_keep_dtype_float32(big_tree):
    tree, _ = big_tree
    rng = np.random.default_rng(12)
    for a, b, _ in _pairs(13, list(tree), 30):
        x32 = rng.normal(size=(7, 6)).astype(np.float32)
        kept = tree.transform_states(b, a, 13.25, x32, keep_dtype=True)
        default = tree.transform_states(b, a, 13.25, x32)
        assert kept.dtype == np.float32 and kept.shape == (7, 6)
        assert default.dtype == np.float64
        # same computation in float64, rounded once at the end
        np.testing.assert_array_equal(kept, default.astype(np.float32))
        one = tree.transform_states(b, a, 13.25, x32[0], keep_dtype=True)
        assert one.dtype == np.float32 and one.shape == (6,)


def test_batch_equals_row_by_row(big_tree):
    tree, _ = big_tree
    rng = np.random.default_rng(14)
    for a, b, _ in _pairs(15, list(tree), 30):
        x = rng.normal(size=(50, 6)) * 1e3
        batch = tree.transform_states(b, a, 99.0, x)
        rows = np.stack([tree.transform_states(b, a, 99.0, r) for r in x])
        T = tree.transform(b, a, 99.0)
        bound = np.abs(x) @ np.abs(T.matrix).T + np.abs(T.offset)
        assert batch.shape == (50, 6)
        # BLAS may sum in another order for a matrix than for a vector: allow a few ulps
        assert np.all(np.abs(batch - rows) <= 8 * np.finfo(float).eps * bound)
        pos = tree.transform_states(b, a, 99.0, x[:, :3])
        # positions alone go through order-1 transforms: same values up to path round-off
        Mp, cp = magnitude(tree, b, a, 99.0, order=1)
        pbound = np.abs(x[:, :3]) @ Mp.T + cp
        assert np.all(np.abs(pos - batch[:, :3]) <= REL * pbound)


# ---------------------------------------------------------------------- hypothesis
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    n_frames=st.integers(2, 60),
    max_depth=st.integers(1, 20),
    t=st.sampled_from(QUERY_TIMES_S),
)
# pinned: inverting the composed target->shared chain would lose 5e-10 relative in velocities
# (omega x r of a rotating link cancelling against a Kepler orbit of 1.7e11 m below it)
@example(seed=8, n_frames=6, max_depth=2, t=0.0)
def test_hypothesis_small_trees_round_trip_and_path(seed, n_frames, max_depth, t):
    tree, parents = random_tree(seed, n_frames, max_depth)
    names = list(tree)
    rng = np.random.default_rng(seed)
    for _ in range(10):
        a, b, c = (str(x) for x in rng.choice(names, size=3))
        assert tree.path(b, a) == bfs_path(parents, a, b)
        T_ab = tree.transform(b, a, t)
        I = tree.transform(a, b, t) @ T_ab
        mag = _abs_compose(magnitude(tree, b, a, t), magnitude(tree, a, b, t))
        assert_transform_close(I, StateTransform.identity(2), mag)
        direct = tree.transform(c, a, t)
        comp = tree.transform(c, b, t) @ T_ab
        mc = _abs_compose(magnitude(tree, b, a, t), magnitude(tree, c, b, t))
        md = magnitude(tree, c, a, t)
        assert_transform_close(direct, comp, (mc[0] + md[0], mc[1] + md[1]))


@settings(max_examples=40, deadline=None)
@given(
    q=st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
        lambda v: np.linalg.norm(v) > 1e-3
    ),
    w=st.lists(st.floats(-10, 10, allow_nan=False), min_size=3, max_size=3),
    p=st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=3, max_size=3),
    lu=st.sampled_from(LENGTH_UNITS),
    tu=st.sampled_from(TIME_UNITS),
    t=st.floats(-1e3, 1e3, allow_nan=False),
)
def test_hypothesis_single_edge_inverse(q, w, p, lu, tu, t):
    qn = np.asarray(q) / np.linalg.norm(q)
    tree = FrameTree("root")
    tree.add("c", "root", UniformMotion(p, np.asarray(p) * 1e-3, qn, w), lu, tu)
    for order in (1, 2, 3):
        T = tree.transform("root", "c", t, order)
        Ti = tree.transform("c", "root", t, order)
        mag = _abs_compose((np.abs(T.matrix), np.abs(T.offset)), (np.abs(Ti.matrix), np.abs(Ti.offset)))
        assert_transform_close(Ti @ T, StateTransform.identity(order), mag)


# ---------------------------------------------------------------------- topology properties
def _descendants(parents: dict[str, str | None], name: str) -> set[str]:
    out = {name}
    changed = True
    while changed:
        changed = False
        for n, p in parents.items():
            if p in out and n not in out:
                out.add(n)
                changed = True
    return out


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n_frames=st.integers(3, 40), max_depth=st.integers(2, 12))
def test_hypothesis_reparent_and_reroot_move_nothing(seed, n_frames, max_depth):
    """Random re-parentings and changes of global frame: every frame's state in a fixed
    reference frame is unchanged (within the path round-off bound), paths stay BFS paths."""
    tree, parents = random_tree(seed, n_frames, max_depth)
    rng = np.random.default_rng(seed)
    names = list(tree)
    probes = [str(x) for x in rng.choice(names, size=min(8, len(names)), replace=False)]
    times = (13.25, 57.5)
    x = np.array([1.0, -2.0, 0.5, 0.01, 0.02, -0.03])

    def states():
        return {(n, t): tree.transform_states("f0", n, t, x) for n in probes for t in times}

    def bounds():
        out = {}
        for n in probes:
            for t in times:
                M, c = magnitude(tree, "f0", n, t)
                out[(n, t)] = M @ np.abs(x) + c
        return out

    before, bound_before = states(), bounds()
    for _ in range(3):
        frame = str(rng.choice(names[1:]))
        allowed = sorted(set(names) - _descendants(parents, frame))
        new_parent = str(rng.choice(allowed))
        tree.reparent(frame, new_parent)
        parents[frame] = new_parent
        tree.set_global(str(rng.choice(names)))
    after, bound_after = states(), bounds()
    for key in before:
        tol = REL * (bound_before[key] + bound_after[key])
        assert np.all(np.abs(after[key] - before[key]) <= tol), key
    for a, b in zip(probes, probes[::-1]):
        assert tree.path(b, a) == bfs_path(parents, a, b)


@pytest.mark.slow
def test_many_more_random_trees():
    """The slow tier: 150 more seeded trees of up to 60 frames through the same properties,
    and a second 1,000-frame tree."""
    rng = np.random.default_rng(20240612)
    small = test_hypothesis_small_trees_round_trip_and_path.hypothesis.inner_test
    moves = test_hypothesis_reparent_and_reroot_move_nothing.hypothesis.inner_test
    for _ in range(150):
        seed = int(rng.integers(0, 2**32 - 1))
        small(seed=seed, n_frames=int(rng.integers(2, 61)), max_depth=int(rng.integers(1, 21)),
              t=float(rng.choice(QUERY_TIMES_S)))
        moves(seed=seed, n_frames=int(rng.integers(3, 41)), max_depth=int(rng.integers(2, 13)))
    tree, parents = random_tree(seed=7, n_frames=1000, max_depth=20)
    test_round_trip_is_identity((tree, parents))
    test_composition_follows_any_intermediate_frame((tree, parents))
    test_path_equals_brute_force_bfs((tree, parents))
