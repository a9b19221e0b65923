"""The scalar fast paths of the motion models agree with the vectorised reference arithmetic.

``KeplerMotion`` evaluates its orbit with :func:`rfm_server.frames.kepler.elements_to_state_scalar`
(``math`` floats) and builds its transform and inverse directly; ``UniformMotion`` builds its
transform and inverse as linear combinations of precomputed matrices. The references below are
the previous implementations: the vectorised :mod:`rfm_server.frames.kepler` functions, then
:meth:`StateTransform.from_kinematics` and :meth:`StateTransform.inverse`. Agreement is asked
within 1e-15 relative to the size of each block (state vectors: their norms), except the
uniform model's inverse: the reference inverts ``sx R`` as ``R^T / s2`` with ``s2`` read off the
rounded block, which is itself up to ~10 ulps from the exact inverse, while the closed form is
within ~4 ulps of it (checked against long double below); the two agree within 16 ulps.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rfm_server.frames import kepler
from rfm_server.frames.motion import KeplerMotion, UniformMotion
from rfm_server.frames.rotations import skew
from rfm_server.frames.transforms import StateTransform

REL = 1e-15
EPS = np.finfo(np.float64).eps  # 2.2e-16


def _random_elements(rng):
    a = 10 ** rng.uniform(-3, 12)
    e = [0.0, rng.uniform(0, 0.1), rng.uniform(0, 0.999999), 1 - 10 ** rng.uniform(-12, -1)][rng.integers(4)]
    M = [rng.uniform(-1e4, 1e4), rng.uniform(-4, 4), 0.0, math.pi, -math.pi][rng.integers(5)]
    return a, e, rng.uniform(0, math.pi), rng.uniform(-10, 10), rng.uniform(-10, 10), M, 10 ** rng.uniform(-5, 21)


def _close_vec(x, ref):
    x, ref = np.asarray(x), np.asarray(ref)
    scale = np.linalg.norm(ref)
    assert np.max(np.abs(x - ref)) <= REL * scale, (x, ref)


def _close_blocks(A, B, order, rel=REL):
    for i in range(order):
        for j in range(order):
            a, b = A[3 * i:3 * i + 3, 3 * j:3 * j + 3], B[3 * i:3 * i + 3, 3 * j:3 * j + 3]
            scale = np.max(np.abs(b))
            assert np.max(np.abs(a - b)) <= rel * scale, (i, j, a, b)


def test_scalar_elements_to_state_matches_vectorised():
    rng = np.random.default_rng(20240611)
    for _ in range(5000):
        a, e, i, raan, argp, M, mu = _random_elements(rng)
        r, v = kepler.elements_to_state(a, e, i, raan, argp, M, mu)
        s = kepler.elements_to_state_scalar(a, e, M, mu, kepler.perifocal_rotation_scalar(i, raan, argp))
        _close_vec(s[:3], r)
        _close_vec(s[3:], v)
        assert kepler.solve_kepler_scalar(M, e) == pytest.approx(float(kepler.solve_kepler(M, e)), rel=REL, abs=REL)


def _kepler_reference(m: KeplerMotion, t: float, order: int, sx: float, sv: float, sa: float) -> StateTransform:
    M = m.mean_anomaly + m._n * (t - m.epoch)
    r, v = kepler.elements_to_state(m.a, m.e, m.i, m.raan, m.argp, M, m.mu)
    acc = -m.mu * r / float(np.dot(r, r)) ** 1.5
    z = np.zeros(3)
    return StateTransform.from_kinematics(np.eye(3), r, v, acc, z, z, sx, sv, sa, order)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_kepler_motion_transform_and_inverse_match_reference(order):
    rng = np.random.default_rng(order)
    for _ in range(600):
        a, e, i, raan, argp, M, mu = _random_elements(rng)
        m = KeplerMotion(mu, a, e, i, raan, argp, M, rng.uniform(-100, 100))
        sx = [1.0, 1000.0, 1e-3, 1.495978707e8][rng.integers(4)]
        tr = [1.0, 60.0, 1 / 86400.0][rng.integers(3)]
        sv, sa = sx * tr, sx * tr * tr
        t = rng.uniform(-1e6, 1e6)
        ref = _kepler_reference(m, t, order, sx, sv, sa)
        T = m.transform(t, order, sx, sv, sa)
        np.testing.assert_array_equal(T.matrix, ref.matrix)
        for k in range(order):
            _close_vec(T.offset[3 * k:3 * k + 3], ref.offset[3 * k:3 * k + 3])
        inv_ref = ref.inverse()
        inv = m.inverse_transform(t, order, sx, sv, sa)
        np.testing.assert_array_equal(inv.matrix, inv_ref.matrix)
        for k in range(order):
            _close_vec(inv.offset[3 * k:3 * k + 3], inv_ref.offset[3 * k:3 * k + 3])
        st = m.state(t)
        _close_vec(st.p, ref.offset[0:3])
        np.testing.assert_array_equal(st.R, np.eye(3))


def _uniform_reference(m: UniformMotion, t: float, order: int, sx: float, sv: float, sa: float) -> StateTransform:
    dt = t - m.epoch
    if m._rate > 0.0:
        angle = m._rate * dt
        h = math.sin(0.5 * angle)
        R = m._R0 + math.sin(angle) * m._KR0 + (2.0 * h * h) * m._K2R0
    else:
        R = m._R0
    z = np.zeros(3)
    return StateTransform.from_kinematics(R, m.position + m.velocity * dt, m.velocity, z, m._omega_parent, z,
                                          sx, sv, sa, order)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_uniform_motion_transform_and_inverse_match_reference(order):
    rng = np.random.default_rng(10 + order)
    for k in range(600):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w = rng.normal(size=3) * 10 ** rng.uniform(-6, 1) if k % 7 else np.zeros(3)
        m = UniformMotion(rng.normal(size=3) * 10 ** rng.uniform(-3, 9), rng.normal(size=3) * 10 ** rng.uniform(-3, 4),
                          q, w, rng.uniform(-100, 100), ["parent", "self"][k % 2])
        sx = [1.0, 1000.0, 1e-3][rng.integers(3)]
        tr = [1.0, 60.0, 1 / 86400.0][rng.integers(3)]
        sv, sa = sx * tr, sx * tr * tr
        t = rng.uniform(-1e5, 1e5)
        ref = _uniform_reference(m, t, order, sx, sv, sa)
        T = m.transform(t, order, sx, sv, sa)
        _close_blocks(T.matrix, ref.matrix, order, 8 * EPS)
        np.testing.assert_array_equal(T.offset, ref.offset)
        inv_ref = ref.inverse()
        inv = m.inverse_transform(t, order, sx, sv, sa)
        _close_blocks(inv.matrix, inv_ref.matrix, order, 16 * EPS)
        for j in range(order):
            # the inverse offset -(B @ c) is a sum of products of blocks of different sizes:
            # compared relative to the largest term of that sum
            terms = np.abs(inv_ref.matrix[3 * j:3 * j + 3]) @ np.abs(ref.offset)
            assert np.all(np.abs(inv.offset[3 * j:3 * j + 3] - inv_ref.offset[3 * j:3 * j + 3]) <= 32 * EPS * terms.max())
        # the closed-form inverse is an inverse (diagonal blocks; the others scale with omega)
        I = (inv @ T).matrix
        for j in range(order):
            np.testing.assert_allclose(I[3 * j:3 * j + 3, 3 * j:3 * j + 3], np.eye(3), atol=1e-14)


def test_uniform_sx_one_keeps_the_rotation_block_bit_identical():
    rng = np.random.default_rng(7)
    for _ in range(100):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        m = UniformMotion(rng.normal(size=3), rng.normal(size=3), q, rng.normal(size=3))
        t = rng.uniform(-100, 100)
        ref = _uniform_reference(m, t, 2, 1.0, 1.0, 1.0)
        T = m.transform(t, 2, 1.0, 1.0, 1.0)
        np.testing.assert_array_equal(T.matrix[0:3, 0:3], ref.matrix[0:3, 0:3])
        np.testing.assert_array_equal(T.matrix[3:6, 3:6], ref.matrix[3:6, 3:6])
        assert np.allclose(T.matrix[3:6, 0:3], skew(m._omega_parent) @ ref.matrix[0:3, 0:3], rtol=0, atol=1e-15)


def test_uniform_closed_form_inverse_is_within_a_few_ulps_of_long_double():
    L = np.longdouble
    if np.finfo(L).eps >= 1e-17:  # pragma: no cover - platforms without an extended long double
        pytest.skip("long double is not extended precision here")
    rng = np.random.default_rng(99)
    for _ in range(500):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        m = UniformMotion(rng.normal(size=3), rng.normal(size=3), q, rng.normal(size=3) * 10 ** rng.uniform(-6, 1))
        sx, sv = [(1.0, 1.0), (1000.0, 60000.0), (1e-3, 1e-3)][rng.integers(3)]
        t = rng.uniform(-1e5, 1e5)
        s1, c1 = m._angle_terms(t - m.epoch)
        K = skew(m._omega_parent / m._rate).astype(L)
        R0 = m._R0.astype(L)
        R = R0 + L(s1) * (K @ R0) + L(c1) * (K @ K @ R0)
        B10 = -(R.T @ skew(m._omega_parent).astype(L)) / L(sv)
        inv = m.inverse_transform(t, 2, sx, sv, sv).matrix
        assert np.max(np.abs(inv[0:3, 0:3] - R.T / L(sx))) <= 4 * EPS / sx
        assert np.max(np.abs(inv[3:6, 0:3] - B10)) <= 6 * EPS * np.max(np.abs(B10))
