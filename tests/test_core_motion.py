"""Motion models in isolation: sampled (Hermite, slerp, window), uniform, fixed, Kepler,
composed, and their dict forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rfm_server import (
    FixedMotion,
    FrameTree,
    FutureExtrapolationError,
    InvalidDefinitionError,
    KeplerMotion,
    PastExtrapolationError,
    SampledMotion,
    UniformMotion,
    motion_from_dict,
)
from rfm_server.frames.rotations import quat_to_matrix, rotvec_to_quat


def _cubic(t):
    """p(t) = c0 + c1 t + c2 t^2 + c3 t^3 per axis, and its two derivatives."""
    c = np.array([[1.0, -2.0, 0.5], [0.3, 1.0, -4.0], [-0.7, 0.25, 2.0], [0.05, -0.1, 0.3]])
    p = c[0] + c[1] * t + c[2] * t**2 + c[3] * t**3
    v = c[1] + 2 * c[2] * t + 3 * c[3] * t**2
    a = 2 * c[2] + 6 * c[3] * t
    return p, v, a


def test_hermite_reproduces_a_cubic_exactly():
    ts = np.array([-2.0, -0.5, 1.0, 1.7, 4.0])
    m = SampledMotion(ts, [_cubic(t)[0] for t in ts], [_cubic(t)[1] for t in ts])
    for t in np.linspace(-2.0, 4.0, 37):
        s = m.state(float(t))
        p, v, a = _cubic(t)
        np.testing.assert_allclose(s.p, p, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(s.v, v, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(s.a, a, rtol=1e-11, atol=1e-11)


def test_hermite_velocity_is_derivative_of_position():
    rng = np.random.default_rng(3)
    ts = np.cumsum(rng.uniform(0.5, 2.0, size=6))
    m = SampledMotion(ts, rng.normal(size=(6, 3)), rng.normal(size=(6, 3)))
    h = 1e-6
    for t in np.linspace(ts[0] + 1e-3, ts[-1] - 1e-3, 23):
        fd = (m.state(t + h).p - m.state(t - h).p) / (2 * h)
        np.testing.assert_allclose(m.state(t).v, fd, rtol=1e-6, atol=1e-7)
        fda = (m.state(t + h).v - m.state(t - h).v) / (2 * h)
        if not np.any(np.isclose(t, ts, atol=2 * h)):  # acceleration jumps at samples
            np.testing.assert_allclose(m.state(t).a, fda, rtol=1e-5, atol=1e-5)


def test_hermite_passes_through_samples():
    ts = [0.0, 1.0, 3.0]
    ps = [[0.0, 0, 0], [1.0, 2, 3], [-1.0, 0, 5]]
    vs = [[1.0, 0, 0], [0.0, 1, 0], [0.0, 0, 1]]
    m = SampledMotion(ts, ps, vs)
    for t, p, v in zip(ts, ps, vs):
        np.testing.assert_allclose(m.state(t).p, p, atol=1e-15)
        np.testing.assert_allclose(m.state(t).v, v, atol=1e-15)


def test_slerp_halfway_and_angular_velocity():
    angle = 1.2  # rad about z between the two samples, 2 s apart
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    q1 = np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])
    m = SampledMotion([0.0, 2.0], np.zeros((2, 3)), None, [q0, q1])
    half = m.state(1.0)
    ref = quat_to_matrix(np.array([math.cos(angle / 4), 0.0, 0.0, math.sin(angle / 4)]))
    np.testing.assert_allclose(half.R, ref, atol=1e-15)
    np.testing.assert_allclose(half.omega, [0.0, 0.0, angle / 2.0], atol=1e-15)
    # the orientation's finite difference agrees with omega: Rdot = [omega]x R
    h = 1e-6
    Rdot = (m.state(1.0 + h).R - m.state(1.0 - h).R) / (2 * h)
    W = Rdot @ half.R.T
    np.testing.assert_allclose([W[2, 1], W[0, 2], W[1, 0]], half.omega, atol=1e-8)


def test_slerp_takes_the_short_way():
    q0 = np.array([1.0, 0.0, 0.0, 0.0])
    q1 = -np.array([math.cos(0.1), math.sin(0.1), 0.0, 0.0])  # same rotation as +q, sign flipped
    m = SampledMotion([0.0, 1.0], np.zeros((2, 3)), None, [q0, q1])
    np.testing.assert_allclose(m.state(0.5).omega, [0.2, 0.0, 0.0], atol=1e-14)


def test_window_errors_and_allowance():
    m = SampledMotion([10.0, 11.0], [[0, 0, 0], [1, 0, 0]], [[1, 0, 0]] * 2, max_extrapolation=0.25)
    assert m.window == (10.0, 11.0) and len(m) == 2
    m.state(9.75)
    m.state(11.25)
    with pytest.raises(PastExtrapolationError, match=r"9\.5.*\[10\.0, 11\.0\]"):
        m.state(9.5)
    with pytest.raises(FutureExtrapolationError, match=r"11\.5.*\[10\.0, 11\.0\]"):
        m.state(11.5)
    with pytest.raises(PastExtrapolationError, match="no samples"):
        SampledMotion().state(0.0)


def test_single_sample_and_extrapolated_rotation():
    w = np.array([0.0, 0.5, 0.0])
    m = SampledMotion([1.0], [[1.0, 2.0, 3.0]], [[0.1, 0, 0]], [[1.0, 0, 0, 0]], [w], max_extrapolation=2.0)
    s = m.state(1.0)
    np.testing.assert_array_equal(s.p, [1.0, 2.0, 3.0])
    s = m.state(3.0)
    np.testing.assert_allclose(s.p, [1.2, 2.0, 3.0])
    np.testing.assert_allclose(s.R, quat_to_matrix(rotvec_to_quat(w * 2.0)), atol=1e-15)
    np.testing.assert_array_equal(s.omega, w)


def test_samples_must_increase_and_sliding_window():
    m = SampledMotion([0.0, 1.0], [[0, 0, 0]] * 2, max_samples=3)
    with pytest.raises(InvalidDefinitionError, match="increase strictly"):
        m.add_samples([1.0], [[0, 0, 0]])
    with pytest.raises(InvalidDefinitionError, match="increase strictly"):
        m.add_samples([3.0, 2.0], [[0, 0, 0]] * 2)
    assert len(m) == 2  # nothing of a refused batch is kept
    assert m.add_samples([2.0, 3.0], [[0, 0, 0]] * 2) == 3
    assert m.window == (1.0, 3.0)
    with pytest.raises(PastExtrapolationError, match=r"\[1\.0, 3\.0\]"):
        m.state(0.5)
    with pytest.raises(InvalidDefinitionError, match="shape"):
        m.add_samples([4.0, 5.0], [[0, 0, 0]])
    with pytest.raises(InvalidDefinitionError):
        SampledMotion([0.0], [[0, 0, 0]], max_samples=1)
    with pytest.raises(InvalidDefinitionError):
        SampledMotion([0.0], [[0, 0, 0]], max_extrapolation=-1.0)


def test_uniform_motion_closed_form():
    q0 = rotvec_to_quat(np.array([0.0, 0.0, 0.3]))
    m = UniformMotion([1.0, 2.0, 3.0], [0.5, 0.0, -1.0], q0, [0.0, 0.0, 0.2], epoch=10.0)
    s = m.state(15.0)
    np.testing.assert_allclose(s.p, [3.5, 2.0, -2.0])
    np.testing.assert_allclose(s.R, quat_to_matrix(rotvec_to_quat(np.array([0.0, 0.0, 1.3]))), atol=1e-15)
    assert not m.is_static and UniformMotion().is_static


def test_uniform_angular_velocity_in_self_axes():
    q0 = rotvec_to_quat(np.array([math.pi / 2, 0.0, 0.0]))  # child z axis = parent -y
    m_self = UniformMotion(orientation=q0, angular_velocity=[0.0, 0.0, 1.0], angular_velocity_in="self")
    m_par = UniformMotion(orientation=q0, angular_velocity=[0.0, -1.0, 0.0])
    for t in (0.0, 0.7, 2.0):
        np.testing.assert_allclose(m_self.state(t).R, m_par.state(t).R, atol=1e-15)
        np.testing.assert_allclose(m_self.state(t).omega, [0.0, -1.0, 0.0], atol=1e-15)
    with pytest.raises(InvalidDefinitionError):
        UniformMotion(angular_velocity_in="body")


def test_fixed_motion_is_static_and_normalises_float32_quaternions():
    q = np.array([0.5, 0.5, 0.5, 0.5], dtype=np.float32) * np.float32(1.0000001)
    m = FixedMotion([1.0, 0.0, 0.0], q)
    assert m.is_static
    assert abs(np.linalg.norm(m.orientation) - 1.0) < 1e-15
    assert m.state(0.0) is m.state(1e9)


def test_kepler_period_and_energy():
    m = KeplerMotion(mu=4.0, a=2.0, e=0.5, i=0.3, raan=1.0, argp=2.0, mean_anomaly=0.4, epoch=1.0)
    period = 2 * math.pi * math.sqrt(2.0**3 / 4.0)
    s0, s1 = m.state(1.0), m.state(1.0 + period)
    np.testing.assert_allclose(s1.p, s0.p, atol=1e-12)
    for t in np.linspace(0.0, period, 7):
        s = m.state(float(t))
        energy = 0.5 * s.v @ s.v - 4.0 / np.linalg.norm(s.p)
        assert energy == pytest.approx(-4.0 / (2 * 2.0), rel=1e-13)
        np.testing.assert_array_equal(s.R, np.eye(3))
    for bad in (dict(mu=-1.0, a=1.0, e=0.1), dict(mu=1.0, a=-1.0, e=0.1), dict(mu=1.0, a=1.0, e=1.0)):
        with pytest.raises(InvalidDefinitionError):
            KeplerMotion(**bad)


@pytest.mark.parametrize(
    "motion",
    [
        FixedMotion([1.0, 2.0, 3.0], [0.0, 1.0, 0.0, 0.0]),
        UniformMotion([1.0, 0, 0], [0, 1.0, 0], [1.0, 0, 0, 0], [0, 0, 0.1], epoch=3.0, angular_velocity_in="self"),
        SampledMotion([0.0, 1.0], [[0, 0, 0], [1, 0, 0]], [[1, 0, 0]] * 2, max_extrapolation=0.5, max_samples=10),
        KeplerMotion(mu=1.0, a=1.0, e=0.2, i=0.1, raan=0.2, argp=0.3, mean_anomaly=0.4, epoch=5.0),
    ],
    ids=lambda m: m.kind,
)
def test_motion_dict_round_trip(motion):
    back = motion_from_dict(motion.to_dict())
    assert type(back) is type(motion) and back == motion
    for t in (0.25, 0.75):
        np.testing.assert_array_equal(back.state(t).p, motion.state(t).p)
        np.testing.assert_array_equal(back.state(t).R, motion.state(t).R)


def test_motion_from_dict_refuses_unknown_kind_and_fields():
    with pytest.raises(InvalidDefinitionError, match="unknown motion kind"):
        motion_from_dict({"kind": "teleport"})
    with pytest.raises(InvalidDefinitionError, match="bad fields"):
        motion_from_dict({"kind": "fixed", "speed": 3})
    with pytest.raises(InvalidDefinitionError):
        motion_from_dict([1, 2])


def test_composed_motion_round_trips_through_dict():
    tree = FrameTree("w")
    tree.add("a", "w", UniformMotion([1.0, 0, 0], [0, 1.0, 0], angular_velocity=[0, 0, 0.1]))
    tree.add("b", "a", UniformMotion([0, 2.0, 0], angular_velocity=[0.1, 0, 0]), "km")
    tree.add("c", "w", FixedMotion([0, 0, 5.0]))
    before = tree.transform_states("w", "b", 2.0, np.zeros(9))
    tree.reparent("b", "c")
    m = tree.frame("b").motion
    assert m.kind == "composed" and not m.is_static
    rebuilt = FrameTree.from_dicts(tree.root_dict(), tree.to_dicts())
    np.testing.assert_allclose(rebuilt.transform_states("w", "b", 2.0, np.zeros(9)), before, rtol=1e-12, atol=1e-12)
    # acceleration (order 3) is carried through the composed chain
    np.testing.assert_allclose(tree.transform_states("w", "b", 2.0, np.zeros(9)), before, rtol=1e-12, atol=1e-12)


def test_register_kind_refuses_a_kind_taken_by_another_model():
    """The kind registry of motion_from_dict: a kind is one model; the ephemeris models are
    registered by their module (imported by the tree), not imported by motion.py."""
    from rfm_server.frames import motion as motion_mod
    from rfm_server.frames.ephemeris import ChebyshevMotion

    for kind, other in (("fixed", motion_mod.UniformMotion), ("composed", motion_mod.FixedMotion),
                        ("chebyshev", motion_mod.FixedMotion)):
        with pytest.raises(InvalidDefinitionError) as exc:
            motion_mod.register_kind(kind, other)
        assert exc.value.field == "kind" and repr(kind) in exc.value.message
    motion_mod.register_kind("chebyshev", ChebyshevMotion)  # the same class again: no change
    assert motion_mod._KINDS["chebyshev"] is ChebyshevMotion
