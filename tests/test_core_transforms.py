"""StateTransform algebra and application: orders 1-3, inverse, composition,
the omega x r terms, unit scales, shapes and dtypes."""

from __future__ import annotations

import numpy as np
import pytest

from rfm_server import InvalidDefinitionError, StateTransform
from rfm_server.frames.rotations import quat_to_matrix, skew


def _random_edge(rng, order, sx=1.0, sv=1.0, sa=1.0):
    q = rng.normal(size=4)
    R = quat_to_matrix(q / np.linalg.norm(q))
    return StateTransform.from_kinematics(
        R, rng.normal(size=3), rng.normal(size=3), rng.normal(size=3), rng.normal(size=3), rng.normal(size=3),
        sx, sv, sa, order,
    ), R


def test_from_kinematics_blocks_are_sxform_shaped():
    rng = np.random.default_rng(0)
    T, R = _random_edge(rng, 3, 2.0, 3.0, 5.0)
    M = T.matrix
    w = T.matrix[3:6, 0:3] @ R.T / 2.0  # [omega]x
    np.testing.assert_allclose(w, -w.T, atol=1e-15)  # antisymmetric
    np.testing.assert_allclose(M[0:3, 0:3], 2.0 * R)
    np.testing.assert_allclose(M[3:6, 3:6], 3.0 * R)
    np.testing.assert_allclose(M[6:9, 6:9], 5.0 * R)
    np.testing.assert_array_equal(M[0:3, 3:9], 0.0)
    np.testing.assert_array_equal(M[3:6, 6:9], 0.0)
    np.testing.assert_allclose(M[6:9, 3:6], 2 * 3.0 * w @ R)


def test_rigid_rotation_velocity_has_omega_cross_r():
    omega = np.array([0.0, 0.0, 2.0])
    T = StateTransform.from_kinematics(np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), omega, np.zeros(3))
    # a point at rest at x = 1 in the rotating frame moves at omega x r = (0, 2, 0) in the parent
    np.testing.assert_allclose(T.apply([1.0, 0, 0, 0, 0, 0]), [1.0, 0, 0, 0, 2.0, 0])
    T3 = StateTransform.from_kinematics(np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), omega, np.zeros(3), order=3)
    # centripetal acceleration -|omega|^2 r, and Coriolis 2 omega x v
    np.testing.assert_allclose(T3.apply([1.0, 0, 0, 0, 0, 0, 0, 0, 0])[6:], [-4.0, 0, 0])
    np.testing.assert_allclose(T3.apply([0.0, 0, 0, 1.0, 0, 0, 0, 0, 0])[6:], [0, 4.0, 0])


@pytest.mark.parametrize("order", [1, 2, 3])
def test_inverse_and_composition(order):
    rng = np.random.default_rng(order)
    for _ in range(20):
        A, _ = _random_edge(rng, order, 1e3, 1e3 / 60.0, 1e3 / 3600.0)
        B, _ = _random_edge(rng, order, 1e-3, 1e-3 * 3600, 1e-3 * 3600**2)
        n = 3 * order
        I = A.inverse() @ A
        scale = np.abs(A.inverse().matrix).max() * max(np.abs(A.matrix).max(), np.abs(A.offset).max())
        np.testing.assert_allclose(I.matrix, np.eye(n), atol=1e-14 * scale)
        np.testing.assert_allclose(I.offset, 0.0, atol=1e-14 * scale)
        np.testing.assert_allclose(A.inverse().matrix, np.linalg.inv(A.matrix), rtol=1e-10, atol=1e-12)
        x = rng.normal(size=(4, n))
        np.testing.assert_allclose((B @ A).apply(x), B.apply(A.apply(x)), rtol=1e-12, atol=1e-12)


def test_order_mismatch_refused_and_truncation():
    rng = np.random.default_rng(5)
    A, _ = _random_edge(rng, 3)
    B, _ = _random_edge(rng, 2)
    with pytest.raises(ValueError, match="order"):
        A @ B
    T2 = A.truncated(2)
    assert T2.order == 2 and T2.matrix.shape == (6, 6)
    x = rng.normal(size=6)
    np.testing.assert_allclose(T2.apply(x), A.apply(np.r_[x, 0, 0, 0])[:6])


def test_apply_shapes_and_width_checks():
    T = StateTransform.identity(2)
    assert T.apply(np.zeros(3)).shape == (3,)
    assert T.apply(np.zeros((5, 6))).shape == (5, 6)
    assert T.apply(np.zeros((0, 6))).shape == (0, 6)
    for bad in (np.zeros(4), np.zeros((2, 7)), np.zeros((2, 2, 6)), np.float64(1.0)):
        with pytest.raises(InvalidDefinitionError, match="shape"):
            T.apply(bad)
    with pytest.raises(InvalidDefinitionError, match="order"):
        T.apply(np.zeros(9))


def test_apply_dtypes():
    rng = np.random.default_rng(6)
    T, _ = _random_edge(rng, 2)
    x32 = rng.normal(size=(3, 6)).astype(np.float32)
    assert T.apply(x32).dtype == np.float64
    assert T.apply(x32, keep_dtype=True).dtype == np.float32
    np.testing.assert_array_equal(T.apply(x32, keep_dtype=True), T.apply(x32).astype(np.float32))
    assert T.apply(x32.tolist()).dtype == np.float64
    assert T.apply(np.arange(6)).dtype == np.float64  # integers are promoted


def test_rotation_scale_translation_and_matrix4():
    R = quat_to_matrix(np.array([0.5, 0.5, 0.5, 0.5]))
    T = StateTransform.from_kinematics(R, np.array([1.0, 2, 3]), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), sx=1e-3)
    assert T.scale == pytest.approx(1e-3, rel=1e-15)
    np.testing.assert_allclose(T.rotation, R, atol=1e-15)
    np.testing.assert_array_equal(T.translation, [1.0, 2, 3])
    H = T.as_matrix4()
    np.testing.assert_allclose(H[:3, :3], 1e-3 * R)
    np.testing.assert_array_equal(H[:3, 3], [1.0, 2, 3])
    np.testing.assert_array_equal(H[3], [0, 0, 0, 1.0])
    assert "order=2" in repr(T)


def test_identity():
    for order in (1, 2, 3):
        T = StateTransform.identity(order)
        x = np.arange(3 * order, dtype=float)
        np.testing.assert_array_equal(T.apply(x), x)
        np.testing.assert_array_equal(T.inverse().matrix, np.eye(3 * order))


def test_skew_matches_cross():
    rng = np.random.default_rng(7)
    a, b = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-15)


def test_large_batches_are_applied_in_blocks_with_the_same_result():
    """Batches above the block size (16,384 rows) go through blocked GEMMs: same values."""
    from rfm_server.frames import transforms

    rng = np.random.default_rng(8)
    T, _ = _random_edge(rng, 2, 1e-3, 1e-3, 1e-3)
    n = 2 * transforms._CHUNK_ROWS + 7
    x = rng.normal(size=(n, 6)) * 1e3
    got = T.apply(x)
    pieces = np.concatenate([T.apply(x[s : s + 1000]) for s in range(0, n, 1000)])
    bound = np.abs(x) @ np.abs(T.matrix).T + np.abs(T.offset)
    assert got.shape == (n, 6) and got.dtype == np.float64
    assert np.all(np.abs(got - pieces) <= 8 * np.finfo(float).eps * bound)
    # the last, partial block is there too
    np.testing.assert_allclose(got[-7:], x[-7:] @ T.matrix.T + T.offset, rtol=1e-14, atol=1e-12)
    x32 = x[: transforms._CHUNK_ROWS + 1].astype(np.float32)
    assert T.apply(x32, keep_dtype=True).dtype == np.float32
    pos = T.apply(x[:, :3])
    np.testing.assert_allclose(pos, got[:, :3], rtol=0, atol=1e-9)
