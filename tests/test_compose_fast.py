"""StateTransform composition shortcuts: np.dot for the products, Translation links."""

from __future__ import annotations

import numpy as np
import pytest

from rfm_server.frames.motion import KeplerMotion
from rfm_server.frames.transforms import StateTransform, Translation


@pytest.mark.parametrize("order", [1, 2, 3])
def test_composition_is_bit_identical_to_the_matmul_products(order):
    rng = np.random.default_rng(order)
    n = 3 * order
    for _ in range(2000):
        s = 10.0 ** rng.uniform(-8, 8, size=2)
        A = StateTransform(rng.normal(size=(n, n)) * s[0], rng.normal(size=n) * s[1])
        B = StateTransform(rng.normal(size=(n, n)) * s[1], rng.normal(size=n) * s[0])
        if rng.random() < 0.3:  # block-triangular zeros, as in real transforms
            A.matrix[np.triu_indices(n, 1)] = 0.0
        C = A @ B
        assert C.matrix.tobytes() == (A.matrix @ B.matrix).tobytes()
        assert C.offset.tobytes() == (A.matrix @ B.offset + A.offset).tobytes()


@pytest.mark.parametrize("order", [1, 2, 3])
def test_translation_composition_equals_the_products(order):
    rng = np.random.default_rng(10 + order)
    n = 3 * order
    for _ in range(500):
        M = StateTransform(rng.normal(size=(n, n)), rng.normal(size=n))
        P = Translation(np.eye(n), rng.normal(size=n) * 1e8)
        Q = Translation(np.eye(n), rng.normal(size=n))
        for X, Y in ((P, M), (M, P), (P, Q)):
            Z = X @ Y
            # the same numbers as the matrix products (np.array_equal: -0.0 == 0.0)
            assert np.array_equal(Z.matrix, X.matrix @ Y.matrix)
            assert np.array_equal(Z.offset, X.matrix @ Y.offset + X.offset)
            assert Z.matrix is not X.matrix and Z.matrix is not Y.matrix  # never shared
        assert type(P @ Q) is Translation and type(P @ M) is StateTransform and type(M @ P) is StateTransform


def test_kepler_links_are_translations_only_with_unit_factors_of_one():
    k = KeplerMotion(398600.4418, 384400.0, 0.0549, 0.09, 0.5, 0.6, 0.7)
    for order in (1, 2, 3):
        T = k.transform(10.0, order, 1.0, 1.0, 1.0)
        assert type(T) is Translation and np.array_equal(T.matrix, np.eye(3 * order))
        Ti = k.inverse_transform(10.0, order, 1.0, 1.0, 1.0)
        assert type(Ti) is Translation and np.array_equal(Ti.matrix, np.eye(3 * order))
        np.testing.assert_array_equal(Ti.offset, -T.offset)
        S = k.transform(10.0, order, 1e-3, 1e-3, 1e-3)
        assert type(S) is StateTransform
        # the offsets are those of the full evaluation (position, velocity, acceleration)
        rv, acc = k._pva(10.0)
        np.testing.assert_array_equal(T.offset, np.array((rv + acc)[: 3 * order] if order == 3 else rv[: 3 * order]))
