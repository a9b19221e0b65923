"""The frame tree: enumerated shapes x query times x frame pairs, error cases, path cache
invalidation, re-parenting and re-rooting.

Every transform is checked against an independent oracle: the 6x6 state matrices of the
definitions, built here from the motion states (``Motion.state``) with the unit factors written
out, composed from each frame up to the root, and inverted with ``numpy.linalg.inv``.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from rfm_server import (
    CycleError,
    DuplicateFrameError,
    FixedMotion,
    FrameTree,
    FutureExtrapolationError,
    InvalidDefinitionError,
    InvalidNameError,
    KeplerMotion,
    PastExtrapolationError,
    SampledMotion,
    UniformMotion,
    UnknownFrameError,
    validate_frame_name,
)
from rfm_server.frames.errors import InvalidMessageError
from rfm_server.frames.units import LENGTH_UNITS_M, TIME_UNITS_S

TIMES = (0.0, 0.75, 3.5, 9.0)


# ---------------------------------------------------------------------- oracle
def _skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _ancestors(tree: FrameTree, name: str) -> list[str]:
    out = [name]
    while tree.frame(out[-1]).parent is not None:
        out.append(tree.frame(out[-1]).parent)
    return out


def oracle_to_ancestor(tree: FrameTree, name: str, ancestor: str, t: float):
    """(M, c) of T_name2ancestor from the definitions alone, following parents."""
    M, c = np.eye(6), np.zeros(6)
    root_tu_s = TIME_UNITS_S[tree.frame(tree.root).time_unit]
    f = tree.frame(name)
    while f.name != ancestor:
        par = tree.frame(f.parent)
        sx = LENGTH_UNITS_M[f.length_unit] / LENGTH_UNITS_M[par.length_unit]
        sv = sx * TIME_UNITS_S[par.time_unit] / TIME_UNITS_S[f.time_unit]
        s = f.motion.state(t * root_tu_s / TIME_UNITS_S[par.time_unit])
        E = np.zeros((6, 6))
        E[:3, :3] = sx * s.R
        E[3:, :3] = sx * _skew(s.omega) @ s.R
        E[3:, 3:] = sv * s.R
        e = np.concatenate([s.p, s.v])
        M, c = E @ M, E @ c + e
        f = par
    return M, c


def oracle(tree: FrameTree, target: str, source: str, t: float):
    """T_source2target via the lowest common ancestor of the definitions, general inverse."""
    up_t = _ancestors(tree, target)
    lca = next(n for n in _ancestors(tree, source) if n in up_t)
    Ms, cs = oracle_to_ancestor(tree, source, lca, t)
    Mt, ct = oracle_to_ancestor(tree, target, lca, t)
    Mti = np.linalg.inv(Mt)
    return Mti @ Ms, Mti @ (cs - ct)


def assert_matches_oracle(tree, target, source, t, rtol=1e-10):
    T = tree.transform(target, source, t)
    M, c = oracle(tree, target, source, t)
    np.testing.assert_allclose(T.matrix, M, rtol=rtol, atol=rtol * (1.0 + np.abs(M).max()))
    np.testing.assert_allclose(T.offset, c, rtol=rtol, atol=rtol * (1.0 + np.abs(c).max()))


# ---------------------------------------------------------------------- shapes
def _motion(k: int):
    """A time-varying or fixed motion, chosen by k, with every field non-trivial."""
    rv = np.array([0.3 * k + 0.1, -0.2, 0.5 - 0.1 * k])
    ang = np.linalg.norm(rv)
    q = np.concatenate([[math.cos(ang / 2)], math.sin(ang / 2) * rv / ang])
    p = np.array([1.0 + k, -2.0 * k, 0.5])
    kind = k % 4
    if kind == 0:
        return FixedMotion(p, q)
    if kind == 1:
        return UniformMotion(p, [0.1 * k, 0.2, -0.3], q, [0.01, -0.02 * k, 0.03])
    if kind == 2:
        ts = np.array([-1.0, 2.0, 5.0, 10.0])
        qs = [q, [1.0, 0.0, 0.0, 0.0], q[[0, 2, 1, 3]] * [1, -1, 1, 1], [0.0, 1.0, 0.0, 0.0]]
        return SampledMotion(ts, p + np.outer(ts, [0.3, -0.1, 0.2]), np.tile([0.3, -0.1, 0.2], (4, 1)), qs)
    return KeplerMotion(mu=50.0, a=3.0 + k, e=0.3, i=0.4, raan=0.1 * k, argp=1.0, mean_anomaly=0.2 * k)


SHAPES = {
    # name: list of (frame, parent)
    "chain": [("a", "w"), ("b", "a"), ("c", "b"), ("d", "c")],
    "V": [("a", "w"), ("b", "w")],
    "Y": [("s", "w"), ("a", "s"), ("b", "s")],
    "star": [(f"p{k}", "w") for k in range(6)],
    "deep": [("n1", "w")] + [(f"n{k + 1}", f"n{k}") for k in range(1, 25)] + [("side", "n12")],
}

UNITS = [("m", "s"), ("km", "s"), ("AU", "TU"), ("m", "h")]


def build(shape: str, mixed_units: bool = False) -> FrameTree:
    tree = FrameTree("w")
    for k, (name, parent) in enumerate(SHAPES[shape]):
        lu, tu = UNITS[k % 4] if mixed_units else (None, None)
        if mixed_units and lu == "AU":
            lu, tu = "km", "min"  # keep Kepler magnitudes sane in every unit
        tree.add(name, parent, _motion(k), lu, tu)
    return tree


EXPECTED_PATHS = {
    ("chain", "d", "a"): ["a", "b", "c", "d"],
    ("chain", "a", "d"): ["d", "c", "b", "a"],
    ("chain", "w", "d"): ["d", "c", "b", "a", "w"],
    ("V", "b", "a"): ["a", "w", "b"],
    ("Y", "b", "a"): ["a", "s", "b"],
    ("Y", "w", "b"): ["b", "s", "w"],
    ("star", "p5", "p0"): ["p0", "w", "p5"],
    ("deep", "side", "n25"): ["n25"] + [f"n{k}" for k in range(24, 11, -1)] + ["side"],
    ("deep", "n1", "n1"): ["n1"],
}


@pytest.mark.parametrize("shape", list(SHAPES))
@pytest.mark.parametrize("mixed_units", [False, True])
def test_shapes_times_pairs_match_oracle(shape, mixed_units):
    tree = build(shape, mixed_units)
    names = list(tree)
    pairs = list(itertools.product(names, names))
    if len(pairs) > 120:  # deep: every pair with an end at a leaf, the root or the middle
        keep = {"w", "n1", "n12", "n25", "side", "n7"}
        pairs = [(a, b) for a, b in pairs if a in keep or b in keep]
    for t in TIMES:
        for target, source in pairs:
            assert_matches_oracle(tree, target, source, t)


@pytest.mark.parametrize("key", list(EXPECTED_PATHS))
def test_shapes_expected_paths(key):
    shape, target, source = key
    tree = build(shape)
    assert tree.path(target, source) == EXPECTED_PATHS[key]
    assert tree.path(source, target) == EXPECTED_PATHS[key][::-1]


def test_depths_of_shapes():
    tree = build("deep")
    assert tree.depth("w") == 0 and tree.depth("n25") == 25 and tree.depth("side") == 13
    tree = build("Y")
    assert [tree.depth(n) for n in ("w", "s", "a", "b")] == [0, 1, 2, 2]


def test_same_frame_is_identity_and_direction_is_target_source():
    tree = build("V")
    T = tree.transform("a", "a", 1.0)
    np.testing.assert_array_equal(T.matrix, np.eye(6))
    np.testing.assert_array_equal(T.offset, np.zeros(6))
    # a's origin, expressed in w, is a's position parameter
    np.testing.assert_allclose(tree.transform_states("w", "a", 0.0, [0.0, 0.0, 0.0]), [1.0, 0.0, 0.5])


def test_matrix4_is_position_part():
    tree = build("chain")
    H = tree.matrix4("w", "d", 3.5)
    T = tree.transform("w", "d", 3.5)
    x = np.array([0.3, -0.4, 2.0])
    np.testing.assert_allclose(H @ np.append(x, 1.0), np.append(T.apply(np.r_[x, 0, 0, 0])[:3], 1.0), rtol=1e-14)
    assert H.shape == (4, 4) and list(H[3]) == [0.0, 0.0, 0.0, 1.0]


# ---------------------------------------------------------------------- errors
def test_unknown_frame():
    tree = build("V")
    with pytest.raises(UnknownFrameError, match="'nope'") as ei:
        tree.transform("nope", "a", 0.0)
    assert ei.value.code == 2
    with pytest.raises(UnknownFrameError, match="'nope'"):
        tree.transform("a", "nope", 0.0)
    with pytest.raises(UnknownFrameError):
        tree.path("a", "nope")
    with pytest.raises(UnknownFrameError):
        tree.depth("nope")


def test_duplicate_name():
    tree = build("V")
    with pytest.raises(DuplicateFrameError, match="'a' already exists") as ei:
        tree.add("a", "b", FixedMotion())
    assert ei.value.code == 8
    with pytest.raises(DuplicateFrameError):
        tree.add("w", "a", FixedMotion())
    assert tree.frame("a").parent == "w"


def test_unknown_parent():
    tree = build("V")
    with pytest.raises(UnknownFrameError, match="'ghost'"):
        tree.add("c", "ghost", FixedMotion())
    assert "c" not in tree


def test_self_parent():
    tree = build("V")
    with pytest.raises(CycleError) as ei:
        tree.add("c", "c", FixedMotion())
    assert ei.value.code == 9 and "c" not in tree
    with pytest.raises(CycleError):
        tree.reparent("a", "a")
    with pytest.raises(CycleError):
        tree.redefine("a", FixedMotion(), parent="a")


@pytest.mark.parametrize("op", ["reparent", "redefine"])
def test_cycle_on_redefine_and_reparent(op):
    tree = build("chain")
    version = tree.topology_version
    for descendant in ("b", "d"):
        with pytest.raises(CycleError, match="cycle"):
            if op == "reparent":
                tree.reparent("a", descendant)
            else:
                tree.redefine("a", FixedMotion(), parent=descendant)
    assert tree.frame("a").parent == "w" and tree.topology_version == version
    assert tree.path("w", "d") == ["d", "c", "b", "a", "w"]


UNSAFE_NAMES = ["a*", "a$b", "?", "#x", "a//b", "/a", "a/", "", " ", "a b", "tab\t", "x\n", "**", "a@b"]


@pytest.mark.parametrize("name", UNSAFE_NAMES)
def test_unsafe_zenoh_names_refused(name):
    tree = build("V")
    with pytest.raises(InvalidNameError) as ei:
        tree.add(name, "w", FixedMotion())
    assert ei.value.code == 10 and name not in tree
    with pytest.raises(InvalidNameError):
        validate_frame_name(name)
    with pytest.raises(InvalidNameError):
        FrameTree(name)


@pytest.mark.parametrize("name", ["a", "earth/itrf", "sat-1_body.v2", "x:y", "A~b+c=d", "a" * 200])
def test_safe_names_accepted(name):
    tree = FrameTree("w")
    tree.add(name, "w", FixedMotion())
    assert tree.path("w", name) == [name, "w"]


def test_non_string_and_too_long_names_refused():
    with pytest.raises(InvalidNameError):
        validate_frame_name(3)
    with pytest.raises(InvalidNameError, match="200"):
        validate_frame_name("a" * 201)


@pytest.mark.parametrize(
    "make",
    [
        lambda: FixedMotion(orientation=[1.0, 0.1, 0.0, 0.0]),
        lambda: FixedMotion(orientation=[0.0, 0.0, 0.0, 0.0]),
        lambda: UniformMotion(orientation=[2.0, 0.0, 0.0, 0.0]),
        lambda: SampledMotion([0.0, 1.0], [[0, 0, 0]] * 2, None, [[1, 0, 0, 0], [0.5, 0.5, 0.5, 0.6]]),
    ],
)
def test_non_unit_quaternions_refused(make):
    with pytest.raises(InvalidDefinitionError, match="unit quaternion|norm"):
        make()


NAN = float("nan")


@pytest.mark.parametrize(
    "make",
    [
        lambda: FixedMotion([NAN, 0, 0]),
        lambda: FixedMotion(orientation=[NAN, 0, 0, 1]),
        lambda: UniformMotion(velocity=[0, math.inf, 0]),
        lambda: UniformMotion(angular_velocity=[0, 0, NAN]),
        lambda: UniformMotion(epoch=NAN),
        lambda: SampledMotion([0.0, NAN], [[0, 0, 0]] * 2),
        lambda: SampledMotion([0.0, 1.0], [[0, 0, 0], [NAN, 0, 0]]),
        lambda: SampledMotion([0.0, 1.0], [[0, 0, 0]] * 2, [[0, 0, 0], [0, NAN, 0]]),
        lambda: SampledMotion([0.0, 1.0], [[0, 0, 0]] * 2, max_extrapolation=NAN),
        lambda: KeplerMotion(mu=1.0, a=NAN, e=0.1),
        lambda: KeplerMotion(mu=NAN, a=1.0, e=0.1),
        lambda: KeplerMotion(mu=1.0, a=1.0, e=0.1, mean_anomaly=NAN),
    ],
)
def test_nan_definitions_refused(make):
    with pytest.raises(InvalidDefinitionError):
        make()


def test_nan_samples_refused_and_nothing_kept():
    tree = FrameTree("w")
    tree.add("s", "w", SampledMotion([0.0, 1.0], [[0, 0, 0], [1, 0, 0]]))
    with pytest.raises(InvalidDefinitionError):
        tree.add_samples("s", [2.0, 3.0], [[2, 0, 0], [NAN, 0, 0]])
    assert tree.frame("s").motion.window == (0.0, 1.0)


def test_non_finite_query_time_refused():
    """A NaN time must not fall through the window checks of a sampled frame into NaN states."""
    tree = FrameTree("w")
    tree.add("s", "w", SampledMotion([0.0, 1.0, 2.0], [[0, 0, 0], [1, 0, 0], [2, 0, 0]]))
    tree.add("f", "w", FixedMotion([1.0, 0, 0]))
    for t in (NAN, math.inf, -math.inf):
        with pytest.raises(InvalidDefinitionError, match="finite") as info:
            tree.transform_states("s", "w", t, [0.0, 0.0, 0.0])
        assert info.value.field == "t" and not isinstance(info.value, InvalidMessageError)
        with pytest.raises(InvalidDefinitionError):
            tree.transform("w", "f", t)


def test_sampled_outside_window_names_time_and_window():
    tree = FrameTree("w")
    tree.add("s", "w", SampledMotion([1.0, 2.0, 4.0], [[0, 0, 0], [1, 0, 0], [3, 0, 0]], [[1, 0, 0]] * 3))
    with pytest.raises(PastExtrapolationError) as ei:
        tree.transform("w", "s", 0.5)
    msg = str(ei.value)
    assert ei.value.code == 5 and "0.5" in msg and "[1.0, 4.0]" in msg
    with pytest.raises(FutureExtrapolationError) as ei:
        tree.transform("s", "w", 4.25)
    msg = str(ei.value)
    assert ei.value.code == 6 and "4.25" in msg and "[1.0, 4.0]" in msg
    # the error reaches any path through the frame
    tree.add("child", "s", FixedMotion())
    tree.add("other", "w", FixedMotion())
    with pytest.raises(FutureExtrapolationError):
        tree.transform("other", "child", 10.0)
    # but a path not through it does not care
    tree.transform("other", "w", 10.0)


def test_sampled_within_allowance_extrapolates():
    tree = FrameTree("w")
    m = SampledMotion([1.0, 2.0], [[0, 0, 0], [1, 0, 0]], [[1, 0, 0], [2, 0, 0]], max_extrapolation=0.5)
    tree.add("s", "w", m)
    # constant velocity from the nearest end
    np.testing.assert_allclose(tree.transform_states("w", "s", 2.5, np.zeros(6)), [2.0, 0, 0, 2.0, 0, 0])
    np.testing.assert_allclose(tree.transform_states("w", "s", 0.5, np.zeros(6)), [-0.5, 0, 0, 1.0, 0, 0])
    with pytest.raises(FutureExtrapolationError, match="allowance 0.5"):
        tree.transform("w", "s", 2.5000001)
    with pytest.raises(PastExtrapolationError):
        tree.transform("w", "s", 0.49)


def test_remove_rules():
    tree = build("Y")
    with pytest.raises(InvalidDefinitionError, match="defined below"):
        tree.remove("s")
    with pytest.raises(InvalidDefinitionError, match="root"):
        tree.remove("w")
    tree.set_global("a")
    with pytest.raises(InvalidDefinitionError, match="global"):
        tree.remove("s", recursive=True)
    assert tree.remove("b") == ["b"]
    assert "b" not in tree
    with pytest.raises(UnknownFrameError):
        tree.transform("b", "a", 0.0)


# ---------------------------------------------------------------------- cache invalidation
def _warm(tree, pairs):
    for target, source in pairs:
        tree.transform(target, source, 1.0)


def _cache_state(tree, pairs):
    """(topology_version, number of the pairs answered from the path cache)."""
    _warm(tree, pairs)
    hits = tree.path_cache_hits
    _warm(tree, pairs)
    return tree.topology_version, tree.path_cache_hits - hits


PAIRS = [("b", "a"), ("w", "b"), ("a", "w")]


@pytest.mark.parametrize(
    "op",
    [
        lambda t: t.reparent("b", "a"),
        lambda t: t.redefine("b", FixedMotion(), parent="a"),
        lambda t: t.redefine("b", FixedMotion(), length_unit="km"),
        lambda t: t.remove("x"),
        lambda t: t.set_global("a"),
    ],
    ids=["reparent", "redefine-parent", "redefine-units", "remove", "set_global"],
)
def test_topology_change_bumps_version_and_clears_path_cache(op):
    tree = build("V")
    tree.add("x", "w", FixedMotion())
    _warm(tree, PAIRS)
    v0 = tree.topology_version
    misses0 = tree.path_cache_misses
    op(tree)
    assert tree.topology_version == v0 + 1
    _warm(tree, PAIRS)
    assert tree.path_cache_misses == misses0 + len(PAIRS)  # every path recomputed


@pytest.mark.parametrize(
    "op",
    [
        lambda t: t.update_motion("b", UniformMotion(velocity=[1.0, 0, 0])),
        lambda t: t.redefine("b", FixedMotion([5.0, 0, 0])),
        lambda t: t.add_samples("s", [20.0], [[1.0, 2.0, 3.0]]),
        lambda t: t.add("new", "a", FixedMotion()),
        lambda t: t.set_global("w"),  # already global: nothing happens
        lambda t: t.reparent("b", "w"),  # already its parent
    ],
    ids=["update_motion", "redefine-same-parent", "add_samples", "add", "set_global-same", "reparent-same"],
)
def test_motion_updates_keep_version_and_path_cache(op):
    tree = build("V")
    tree.add("s", "w", SampledMotion([0.0, 10.0], [[0, 0, 0], [1, 0, 0]]))
    _warm(tree, PAIRS + [("s", "a")])
    v0, misses0 = tree.topology_version, tree.path_cache_misses
    op(tree)
    assert tree.topology_version == v0
    _warm(tree, PAIRS + [("s", "a")])
    assert tree.path_cache_misses == misses0


def test_motion_update_is_seen_through_cached_paths():
    """The path cache keeps topology only: new motions and samples show at once."""
    tree = build("V")
    tree.add("s", "w", SampledMotion([0.0, 1.0], [[0, 0, 0], [1, 0, 0]], [[1, 0, 0]] * 2))
    before = tree.transform_states("w", "b", 0.0, [0.0, 0.0, 0.0])
    tree.update_motion("b", FixedMotion([7.0, 0.0, 0.0]))
    np.testing.assert_array_equal(tree.transform_states("w", "b", 0.0, [0.0, 0.0, 0.0]), [7.0, 0, 0])
    assert not np.array_equal(before, [7.0, 0, 0])
    with pytest.raises(FutureExtrapolationError):
        tree.transform("w", "s", 2.0)
    tree.add_samples("s", [2.0], [[2.0, 0.0, 0.0]], [[1.0, 0, 0]])
    np.testing.assert_allclose(tree.transform_states("w", "s", 2.0, [0.0, 0.0, 0.0]), [2.0, 0, 0])
    # a static edge cached, then redefined as a static one at a new place
    tree.transform("a", "w", 0.0)
    tree.redefine("a", FixedMotion([0.0, 3.0, 0.0]))
    np.testing.assert_allclose(tree.transform_states("w", "a", 0.0, [0.0, 0.0, 0.0]), [0.0, 3.0, 0.0])


# ---------------------------------------------------------------------- re-parenting
def _global_states(tree, names, times):
    return {(n, t): tree.transform_states(tree.global_frame, n, t, [0.1, -0.2, 0.3, 0.01, 0.02, -0.03]) for n in names for t in times}


@pytest.mark.parametrize("mixed_units", [False, True])
@pytest.mark.parametrize(
    "frame, new_parent",
    [("d", "w"), ("c", "a"), ("b", "x"), ("d", "y"), ("a", "y")],
)
def test_reparent_keeps_motion_in_space(frame, new_parent, mixed_units):
    """Time-varying chains: every frame's state in the global frame is unchanged."""
    tree = build("chain", mixed_units)
    tree.add("x", "w", _motion(5), "km" if mixed_units else None, "min" if mixed_units else None)
    tree.add("y", "x", _motion(6))
    names = list(tree)
    times = (0.0, 1.25, 4.0, 8.5)
    before = _global_states(tree, names, times)
    tree.reparent(frame, new_parent)
    assert tree.frame(frame).parent == new_parent
    assert tree.path(new_parent, frame) == [frame, new_parent]
    after = _global_states(tree, names, times)
    for key in before:
        np.testing.assert_allclose(after[key], before[key], rtol=1e-11, atol=1e-11 * np.abs(before[key]).max(), err_msg=str(key))


def test_reparent_static_chain_becomes_fixed_motion():
    tree = FrameTree("w")
    tree.add("a", "w", FixedMotion([1.0, 0, 0], [math.cos(0.4), 0, 0, math.sin(0.4)]))
    tree.add("b", "w", FixedMotion([0.0, 2.0, 0], [math.cos(0.1), math.sin(0.1), 0, 0]), "km")
    before = tree.transform("w", "b", 0.0)
    tree.reparent("b", "a")
    assert tree.frame("b").motion.kind == "fixed"
    after = tree.transform("w", "b", 0.0)
    np.testing.assert_allclose(after.matrix, before.matrix, atol=1e-13)
    np.testing.assert_allclose(after.offset, before.offset, atol=1e-13)


def test_reparent_then_remove_old_parent_keeps_motion():
    tree = build("chain")
    before = tree.transform_states("w", "d", 2.0, np.zeros(6))
    tree.reparent("d", "w")
    tree.remove("c")
    np.testing.assert_allclose(tree.transform_states("w", "d", 2.0, np.zeros(6)), before, rtol=1e-12)


def test_reparent_under_an_inverted_link_after_rerooting():
    tree = build("chain")
    tree.add("x", "w", _motion(5))
    tree.set_global("d")
    before = _global_states(tree, list(tree), (0.5, 6.0))
    tree.reparent("x", "c")
    after = _global_states(tree, list(tree), (0.5, 6.0))
    for key in before:
        np.testing.assert_allclose(after[key], before[key], rtol=1e-11, atol=1e-12)


# ---------------------------------------------------------------------- re-rooting
@pytest.mark.parametrize("shape, new_global", [("chain", "d"), ("Y", "b"), ("deep", "side"), ("star", "p3")])
def test_set_global_changes_depths_not_transforms(shape, new_global):
    tree = build(shape, mixed_units=True)
    names = list(tree)
    pairs = [(a, b) for a in names[:8] for b in names[-8:]]
    before = {(a, b, t): tree.transform(a, b, t) for a, b in pairs for t in (0.0, 3.5)}
    depth_before = {n: tree.depth(n) for n in names}
    tree.set_global(new_global)
    assert tree.global_frame == new_global and tree.depth(new_global) == 0
    assert tree.depth("w") == depth_before[new_global]
    assert any(tree.depth(n) != depth_before[n] for n in names)
    for (a, b, t), T in before.items():
        T2 = tree.transform(a, b, t)
        np.testing.assert_allclose(T2.matrix, T.matrix, rtol=1e-12, atol=1e-12 * np.abs(T.matrix).max())
        np.testing.assert_allclose(T2.offset, T.offset, rtol=1e-12, atol=1e-12 * (1 + np.abs(T.offset).max()))
    # and the definitions did not change
    assert all(tree.frame(n).parent == p for n, p in SHAPES[shape])


def test_set_global_depths_chain():
    tree = build("chain")
    tree.set_global("b")
    assert {n: tree.depth(n) for n in tree} == {"w": 2, "a": 1, "b": 0, "c": 1, "d": 2}
    tree.add("e", "w", FixedMotion())  # a new leaf below the old root
    assert tree.depth("e") == 3
    assert tree.path("e", "d") == ["d", "c", "b", "a", "w", "e"]
    assert_matches_oracle(tree, "e", "d", 1.0)


def test_from_dicts_rebuilds_the_same_tree():
    tree = build("Y", mixed_units=True)
    tree.set_global("a")
    copy = FrameTree.from_dicts(tree.root_dict(), tree.to_dicts())
    assert copy.global_frame == "a" and sorted(copy) == sorted(tree)
    for a, b in itertools.product(list(tree), repeat=2):
        T1, T2 = tree.transform(a, b, 3.5), copy.transform(a, b, 3.5)
        np.testing.assert_allclose(T2.matrix, T1.matrix, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(T2.offset, T1.offset, rtol=1e-13, atol=1e-13)


# ---------------------------------------------------------------------- static path cache
def _static_chain_tree():
    tree = FrameTree("w")
    tree.add("a", "w", FixedMotion([1.0, 0, 0]))
    tree.add("b", "a", FixedMotion([0, 2.0, 0], [math.cos(0.3), 0, 0, math.sin(0.3)]))
    tree.add("c", "b", FixedMotion([0, 0, 3.0]))
    tree.add("d", "w", FixedMotion([-1.0, 0, 0]))
    return tree


@pytest.mark.parametrize(
    "op",
    [
        lambda t: t.update_motion("b", FixedMotion([0, 5.0, 0])),
        lambda t: t.redefine("b", FixedMotion([0, 5.0, 0])),
        lambda t: t.update_motion("b", UniformMotion([0, 5.0, 0], [1.0, 0, 0])),
        lambda t: t.update_motion("d", FixedMotion([-4.0, 0, 0])),
    ],
    ids=["update_motion", "redefine", "to-time-varying", "other-side"],
)
def test_composed_static_paths_follow_motion_updates(op):
    """A path of static links is composed once and cached; a motion update of any static
    link on it must show at once (and still keep the path cache)."""
    tree = _static_chain_tree()
    first = tree.transform("d", "c", 0.0)
    assert tree.transform("d", "c", 0.0) is first  # cached composition
    misses = tree.path_cache_misses
    op(tree)
    after = tree.transform("d", "c", 2.0)
    assert tree.path_cache_misses == misses
    assert not np.allclose(after.offset, first.offset)
    assert_matches_oracle(tree, "d", "c", 2.0)
    assert_matches_oracle(tree, "c", "d", 2.0)


def test_composed_static_paths_follow_topology_and_time_varying_paths_are_not_cached():
    tree = _static_chain_tree()
    tree.transform("w", "c", 0.0)
    tree.reparent("b", "d")
    assert_matches_oracle(tree, "w", "c", 0.0)
    tree.remove("c")
    tree.add("c", "a", FixedMotion([7.0, 0, 0]))  # same name, new place
    assert_matches_oracle(tree, "w", "c", 0.0)
    np.testing.assert_allclose(tree.transform_states("w", "c", 0.0, [0.0, 0, 0]), [8.0, 0, 0])
    tree.add("u", "c", UniformMotion(velocity=[1.0, 0, 0]))
    np.testing.assert_allclose(tree.transform_states("w", "u", 3.0, [0.0, 0, 0]), [11.0, 0, 0])
    np.testing.assert_allclose(tree.transform_states("w", "u", 4.0, [0.0, 0, 0]), [12.0, 0, 0])
    for order in (1, 2, 3):  # each order composed and cached on its own
        T = tree.transform("d", "c", 0.0, order)
        assert T.order == order and tree.transform("d", "c", 0.0, order) is T


@pytest.mark.parametrize("warm", [True, False])
def test_redefine_units_rescales_cached_static_links(warm):
    """A static link cached before a change of units is recomputed with the new unit factors
    (its own and its children's): the frame moves to where its new units put it."""
    tree = FrameTree("w")
    tree.add("b", "w", FixedMotion([1.0, 0, 0]))
    tree.add("c", "b", FixedMotion([1.0, 0, 0]))
    if warm:
        for target, source in (("w", "b"), ("w", "c"), ("b", "c"), ("c", "w")):
            tree.transform(target, source, 0.0)
    tree.redefine("b", length_unit="km")  # b's offset stays 1 m; c is now 1 km from b
    np.testing.assert_allclose(tree.transform_states("w", "b", 0.0, [1.0, 0, 0]), [1001.0, 0, 0])
    np.testing.assert_allclose(tree.transform_states("w", "c", 0.0, [0.0, 0, 0]), [1001.0, 0, 0])
    np.testing.assert_allclose(tree.transform_states("c", "w", 0.0, [0.0, 0, 0]), [-1001.0, 0, 0])  # c in m
    assert_matches_oracle(tree, "w", "c", 0.0)


def test_reparented_sampled_frame_keeps_taking_samples():
    """Samples sent after a re-parenting stay relative to the frame's original definition frame."""
    tree = FrameTree("w")
    tree.add("a", "w", FixedMotion([10.0, 0.0, 0.0]))
    tree.add("b", "w", FixedMotion([0.0, 5.0, 0.0]))
    tree.add("s", "a", SampledMotion([0.0, 1.0], [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], [[1.0, 0, 0], [1.0, 0, 0]]))
    tree.reparent("s", "b")
    assert tree.frame("s").parent == "b"
    tree.add_samples("s", [2.0], [[3.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]])
    # at t = 2 the frame is 3 m along x from a, wherever it is defined now
    np.testing.assert_allclose(tree.transform_states("w", "s", 2.0, [0.0, 0.0, 0.0]), [13.0, 0.0, 0.0], atol=1e-12)
    with pytest.raises(FutureExtrapolationError):
        tree.transform_states("w", "s", 2.5, [0.0, 0.0, 0.0])


@pytest.mark.parametrize("leaves", ["sampled", "re-parented sampled"])
def test_a_link_a_reparenting_captures_keeps_the_samples_it_held_then_as_its_wire_form_does(leaves):
    """A frame fixed on a sampled frame ``s`` (or on a sampled frame that was itself re-parented),
    re-parented to the root: the link it leaves is captured as it is then. Later samples of
    ``s`` move it neither in the tree nor in a tree built from the frames' wire forms (what a
    mirror and a restarted server hold): both give the same bits inside the captured window and
    the same refusal beyond it; ``s`` itself takes the new samples."""

    def build(tree):
        tree.add("b", "w", FixedMotion([0.0, 5.0, 0.0]))
        tree.add("s", "w", SampledMotion([0.0, 1.0], [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
        if leaves == "re-parented sampled":
            tree.reparent("s", "b")

    tree = FrameTree("w")
    build(tree)
    tree.add("f", "s", FixedMotion([0.0, 1.0, 0.0]))
    tree.reparent("f", "w")
    copy = FrameTree("w")
    for name in ("b", "s", "f"):
        copy.add_from_dict(tree.frame_to_dict(name))
    for tr in (tree, copy):
        tr.add_samples("s", [2.0], [[5.0, 0.0, 0.0]])
    x = np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.0])
    a, b = tree.transform_states("w", "f", 0.5, x), copy.transform_states("w", "f", 0.5, x)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a[:3], [0.6, 1.2, 0.3], atol=1e-12)
    for tr in (tree, copy):
        with pytest.raises(FutureExtrapolationError, match="after the latest sample at 1.0"):
            tr.transform_states("w", "f", 2.0, x)
        np.testing.assert_allclose(tr.transform_states("w", "s", 2.0, x)[:3], [5.1, 0.2, 0.3], atol=1e-12)


@pytest.mark.parametrize("own", ["fixed", "sampled"])
def test_a_frame_re_parented_back_across_a_sampled_frame_gets_its_own_motion_back(own):
    """Re-parented off a sampled frame ``s`` and back onto it: the captured copy of ``s``'s link
    and the link itself cancel, the frame's own motion object is restored, and it follows
    ``s``'s later samples again (a tree built from the frames' wire forms alike)."""
    tree = FrameTree("w")
    tree.add("s", "w", SampledMotion([0.0, 1.0], [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    motion = FixedMotion([0.0, 1.0, 0.0]) if own == "fixed" else SampledMotion([0.0, 2.0], [[0.0, 1.0, 0.0]] * 2)
    tree.add("f", "s", motion)
    tree.reparent("f", "w")
    tree.reparent("f", "s")
    assert tree.frame("f").motion is motion
    copy = FrameTree("w")
    for name in ("s", "f"):
        copy.add_from_dict(tree.frame_to_dict(name))
    x = np.zeros(6)
    for tr in (tree, copy):
        tr.add_samples("s", [2.0], [[5.0, 0.0, 0.0]])
    np.testing.assert_array_equal(tree.transform_states("w", "f", 2.0, x), copy.transform_states("w", "f", 2.0, x))
    np.testing.assert_allclose(tree.transform_states("w", "f", 2.0, x)[:3], [5.0, 1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("pair", [("w", "a"), ("a", "w"), ("d", "c"), ("c", "c")], ids=["link", "inverted-link", "path", "same"])
@pytest.mark.parametrize("order", [1, 2, 3])
def test_cached_static_transforms_cannot_be_edited_through_what_transform_returns(pair, order):
    """A static transform is cached and handed to every caller: editing the returned arrays in
    place raises, and the next lookup gives the same numbers."""
    tree = _static_chain_tree()
    target, source = pair
    T = tree.transform(target, source, 0.0, order)
    matrix, offset = T.matrix.copy(), T.offset.copy()
    with pytest.raises(ValueError, match="read-only"):
        T.matrix[0, 0] = 5.0
    with pytest.raises(ValueError, match="read-only"):
        T.offset[:] = 0.0
    with pytest.raises(ValueError, match="read-only"):
        T.truncated(1).offset[0] += 1.0
    again = tree.transform(target, source, 0.0, order)
    np.testing.assert_array_equal(again.matrix, matrix)
    np.testing.assert_array_equal(again.offset, offset)
    # what is built from a cached transform is the caller's own
    U = T @ T.inverse()
    U.offset[:] = 0.0
    np.testing.assert_array_equal(tree.transform(target, source, 0.0, order).offset, offset)


def test_sampled_frame_reparented_many_times_keeps_taking_samples():
    """Re-parented four times (to a moving frame, to a frame in other units, back to its own
    definition frame, elsewhere again) and re-rooted, with samples added after each step: it is
    where the same samples put a frame that never moved, and the new samples are used."""

    def tree_with_sampled():
        tree = FrameTree("w")
        tree.add("a", "w", UniformMotion([10.0, 0, 0], [0.5, 0, 0], angular_velocity=[0, 0, 0.2]))
        tree.add("b", "w", UniformMotion([0, 5.0, 0], [0, -0.25, 0.1], [math.cos(0.3), 0, math.sin(0.3), 0]))
        tree.add("k", "b", UniformMotion([0, 0, 2.0], angular_velocity=[0.1, 0, 0]), "km", "min")
        tree.add("s", "a", SampledMotion([0.0, 1.0], [[1.0, 0, 0], [2.0, 0, 0]], [[1.0, 0, 0], [1.0, 0, 0]]))
        return tree

    tree, reference = tree_with_sampled(), tree_with_sampled()
    rng = np.random.default_rng(7)
    x = np.array([0.1, -0.2, 0.3, 0.01, 0.02, -0.03])
    steps = [
        lambda t: t.reparent("s", "b"),
        lambda t: t.reparent("s", "k"),
        lambda t: t.reparent("s", "a"),
        lambda t: t.set_global("k"),
        lambda t: t.reparent("s", "w"),
        lambda t: t.reparent("s", "k"),
    ]
    t_last = 1.0
    for step in steps:
        step(tree)
        t_new = t_last + 1.0
        p_new, v_new = rng.normal(size=3), rng.normal(size=3)
        for tr in (tree, reference):
            tr.add_samples("s", [t_new], [p_new], [v_new])
        for t in np.linspace(0.0, t_new, 9):
            np.testing.assert_allclose(
                tree.transform_states("w", "s", t, x), reference.transform_states("w", "s", t, x),
                rtol=1e-11, atol=1e-11, err_msg=f"t={t}, parent {tree.frame('s').parent}",
            )
        # the new sample is used: at its time the frame is at the sampled offset from a
        np.testing.assert_allclose(
            tree.transform_states("a", "s", t_new, [0.0, 0, 0, 0, 0, 0]), np.concatenate([p_new, v_new]), atol=1e-11
        )
        with pytest.raises(FutureExtrapolationError):
            tree.transform_states("w", "s", t_new + 0.5, [0.0, 0, 0])
        t_last = t_new
    # back at its definition frame the owner's motion itself is restored, not wrapped
    tree.reparent("s", "a")
    assert tree.frame("s").motion.kind == "sampled" and len(tree.frame("s").motion) == len(steps) + 2


def test_extrapolation_error_names_the_frame_its_time_unit_and_the_tree_time():
    """A sampled frame's times are in its parent's time unit (here minutes, the tree's is the
    second): the error says which frame, which unit, and the query with its tree time."""
    tree = FrameTree("i", "m", "s")
    tree.add("p", "i", FixedMotion([0.0, 0, 0]), time_unit="min")
    ts = np.arange(0.0, 5.5, 0.5)
    tree.add("s", "p", SampledMotion(ts, np.stack([ts, 0 * ts, 0 * ts], 1), np.tile([1.0, 0, 0], (len(ts), 1))))
    with pytest.raises(FutureExtrapolationError) as info:
        tree.transform("i", "s", 600.0)
    msg = str(info.value)
    assert "'s' -> 'i'" in msg and "tree time 600.0 s" in msg, msg
    assert "frame 's'" in msg and "times in min" in msg and "'p'" in msg and "10.0" in msg, msg
    with pytest.raises(PastExtrapolationError):  # the other direction, the other class
        tree.transform("s", "i", -600.0)
