"""Tests of rfm_server.frames.kepler: round trips, conservation, period closure, outside check."""

import numpy as np
import pytest

from rfm_server.frames import kepler

MU = 1.0  # DU^3/TU^2, canonical units


def _random_elements(rng, n):
    return dict(
        a=rng.uniform(0.5, 50.0, n),
        e=rng.uniform(0.0, 0.95, n),
        i=rng.uniform(0.01, np.pi - 0.01, n),
        raan=rng.uniform(0, 2 * np.pi, n),
        argp=rng.uniform(0, 2 * np.pi, n),
        M=rng.uniform(0, 2 * np.pi, n),
    )


def test_solve_kepler_residual_full_precision():
    rng = np.random.default_rng(1)
    M = rng.uniform(-20, 20, 2000)
    e = rng.uniform(0, 0.999, 2000)
    E = kepler.solve_kepler(M, e)
    resid = E - e * np.sin(E) - M
    assert np.max(np.abs(resid) / np.maximum(1, np.abs(M))) < 1e-15
    assert np.all(np.abs(E - M) <= e + 1e-12)


@pytest.mark.parametrize("bad", [1.0, 1.5, np.nan, -0.1])
def test_solve_kepler_refuses_non_elliptic(bad):
    with pytest.raises(ValueError, match="e ="):
        kepler.solve_kepler(0.3, bad)


def test_elements_round_trip():
    rng = np.random.default_rng(2)
    el = _random_elements(rng, 500)
    r, v = kepler.elements_to_state(**el, mu=MU)
    back = kepler.state_to_elements(r, v, MU)
    assert np.allclose(back["a"], el["a"], rtol=1e-12)
    assert np.allclose(back["e"], el["e"], atol=1e-12)
    assert np.allclose(back["i"], el["i"], atol=1e-12)
    for key in ("raan", "argp", "M"):
        d = np.angle(np.exp(1j * (back[key] - el[key])))
        assert np.max(np.abs(d)) < 1e-9, key
    r2, v2 = kepler.elements_to_state(**back, mu=MU)
    assert np.max(np.abs(r2 - r) / np.linalg.norm(r, axis=-1)[:, None]) < 1e-12


def test_propagate_period_closure_and_conservation():
    rng = np.random.default_rng(3)
    el = _random_elements(rng, 200)
    r, v = kepler.elements_to_state(**el, mu=MU)
    P = kepler.period(el["a"], MU)
    r1, v1 = kepler.propagate(r, v, 7 * P, MU)
    rel = np.linalg.norm(r1 - r, axis=-1) / np.linalg.norm(r, axis=-1)
    assert np.max(rel) < 5e-12
    # energy and angular momentum conserved at an arbitrary time
    dt = rng.uniform(-3, 3, 200) * P
    r2, v2 = kepler.propagate(r, v, dt, MU)
    en = lambda r, v: 0.5 * np.sum(v * v, -1) - MU / np.linalg.norm(r, axis=-1)
    assert np.max(np.abs(en(r2, v2) / en(r, v) - 1)) < 1e-12
    h0, h2 = np.cross(r, v), np.cross(r2, v2)
    assert np.max(np.linalg.norm(h2 - h0, axis=-1) / np.linalg.norm(h0, axis=-1)) < 1e-12
    # back and forth
    r3, v3 = kepler.propagate(r2, v2, -dt, MU)
    assert np.max(np.linalg.norm(r3 - r, axis=-1) / np.linalg.norm(r, axis=-1)) < 1e-11


@pytest.mark.shares("scipy")  # imported here, on one worker with test_core_reference (~0.45 s per process)
def test_propagate_against_scipy_dop853():
    from scipy.integrate import solve_ivp

    r, v = kepler.elements_to_state(40.0, 0.2583, 0.2, 0.4, 1.3, 0.7, MU)

    def rhs(t, y):
        return np.r_[y[3:], -MU * y[:3] / np.linalg.norm(y[:3]) ** 3]

    t_end = 700.0
    sol = solve_ivp(rhs, (0, t_end), np.r_[r, v], method="DOP853", rtol=1e-13, atol=1e-14)
    r1, v1 = kepler.propagate(r, v, t_end, MU)
    assert np.linalg.norm(sol.y[:3, -1] - r1) < 1e-9 * 40
    assert np.linalg.norm(sol.y[3:, -1] - v1) < 1e-9


def test_propagate_matches_elements_mean_anomaly_advance():
    el = dict(a=40.0, e=0.2583, i=0.0, raan=0.0, argp=0.9, M=0.3)
    r, v = kepler.elements_to_state(**el, mu=MU)
    dt = 321.0
    r1, v1 = kepler.propagate(r, v, dt, MU)
    n = np.sqrt(MU / 40.0**3)
    r2, v2 = kepler.elements_to_state(**{**el, "M": 0.3 + n * dt}, mu=MU)
    assert np.allclose(r1, r2, atol=1e-12 * 40)
    assert np.allclose(v1, v2, atol=1e-13)


def test_acceleration_and_period():
    r = np.array([[3.0, 4.0, 0.0]])
    a = kepler.acceleration(r, 2.0)
    assert np.allclose(a, -2.0 * r / 125.0)
    assert kepler.period(40.0, 1.0) == pytest.approx(2 * np.pi * 40**1.5, rel=1e-15)
