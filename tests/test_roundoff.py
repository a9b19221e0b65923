"""Tests of rfm_server.precision.roundoff against hand-computed cases (paper's 8-bit examples)."""

from fractions import Fraction

import numpy as np
import pytest

from rfm_server.precision import roundoff as R


def test_paper_example_115_to_112():
    # 8-bit float, 4-bit mantissa: 115 = 1110011b stores 1110b x 2**3 = 112
    assert R.round_bits(115, 4, "chop") == 112
    assert R.lsb_bound(115, 4) == 8.0  # max round-off: LSB exponent 3
    assert 115 - R.round_bits(115, 4, "chop") == 3  # actual round-off <= bound


def test_paper_example_44_plus_7():
    s = R.add_bits(44, 7, 4, "chop")
    assert s == 48
    assert R.lsb_bound(44, 4) == 4.0
    assert abs(Fraction(51) - s) == 3 <= R.lsb_bound(44, 4)


def test_lsb_bound_float32_float64_hand_cases():
    assert R.lsb_bound(1.0, np.float32) == 2.0**-23
    assert R.lsb_bound(40.0, np.float32) == 2.0**(5 - 23)
    assert R.lsb_bound(0.75, np.float64) == 2.0**(-1 - 52)
    assert R.lsb_bound(-3.0, 24) == 2.0**(1 - 23)
    assert R.lsb_bound(0.0, 24) == 0.0
    # it is the float32 spacing at X
    for x in (1e-7, 0.3, 40.0, 1.5e11):
        assert R.lsb_bound(x, np.float32) == float(np.spacing(np.float32(x)))


def test_approx_bound_eq10():
    assert R.approx_bound(40.0, np.float32) == pytest.approx(40 * 1.1920929e-7)
    assert R.approx_bound(40.0) >= R.lsb_bound(40.0, np.float32)
    assert R.machine_eps(np.float64) == np.finfo(np.float64).eps


def test_nearest_emulator_matches_float32():
    rng = np.random.default_rng(0)
    for x in rng.uniform(-100, 100, 200):
        assert float(R.round_bits(float(x), 24, "nearest")) == float(np.float32(x))
    for a, b in rng.uniform(-10, 10, (100, 2)):
        a32, b32 = np.float32(a), np.float32(b)
        assert float(R.add_bits(float(a32), float(b32), 24, "nearest")) == float(a32 + b32)


def test_chopped_sum_error_below_lsb_bound():
    rng = np.random.default_rng(1)
    for a, b in rng.integers(1, 2000, (200, 2)):
        a_, b_ = R.round_bits(int(a), 6), R.round_bits(int(b), 6)
        err = abs(a_ + b_ - R.add_bits(a_, b_, 6))
        assert err <= 2 * R.lsb_bound(float(max(a_, b_)), 6) + 1e-12


def test_terms_and_totals():
    cr = 2.0**-17
    assert R.per_step_term(cr, 24) == 2.0**(-17 - 23)
    # eq. 27: zero when the level is a single bit at or above the frame LSB
    assert R.update_term(40.0, 2.0**-17, 24) == 0.0
    assert R.update_term(40.0, 2.0**-20, 24) == R.lsb_bound(40.0, 24)  # below the LSB: lossy
    assert R.update_term(40.0, 3 * 2.0**-17, 24) == R.lsb_bound(40.0, 24)  # two bits: lossy
    assert R.update_term(40.0, None, 24) == R.lsb_bound(40.0, 24)
    assert R.propagation_term(40.0, 24) == R.lsb_bound(40.0, 24)
    assert R.position_total(1.0, 10, 2.0, 3, 4.0, 5) == 10 + 6 + 20
    assert R.velocity_total(1.0, 10, 2.0, 3) == 16
    vals = np.array([[1.0, 40.0], [3.0, 0.5]])
    np.testing.assert_array_equal(R.conventional_total(vals, 24),
                                  R.lsb_bound(vals[0], 24) + R.lsb_bound(vals[1], 24))


# ---------------------------------------------------------------------------- the per-step budget (eqs. 26-30)
def test_roundoff_budget_in_an_intermediate_frame_by_hand():
    """float32 (N = 24): levels 2**-3 and 2**-10, 1000 steps, frame position 40 (LSB 2**-18,
    below the level: exact jumps, eq. 27 = 0); re-anchoring into 1.5 x 2**-3 (LSB 2**-26)."""
    cp, cv = np.full(2, 2.0**-3), np.full(2, 2.0**-10)
    kp, kv = np.array([4, 6]), np.array([2, 3])
    pos, vel = R.roundoff_budget(24, 1000, crit_position=cp, crit_velocity=cv, jumps_position=kp,
                                 jumps_velocity=kv, frame_position=40.0, frame_velocity=0.2)
    per_pos = 2.0**-26 * 1000 + 2.0**-26 * kv  # eq. 26 x k_dt + eq. 28 x k_V (the LSB of 0.1875 is 2**-26)
    per_vel = np.full(2, 2.0**-33 * 1000)
    assert pos == pytest.approx(np.linalg.norm(per_pos), rel=1e-15)
    assert vel == pytest.approx(np.linalg.norm(per_vel), rel=1e-15)
    # a frame parameter whose LSB is above the level: each jump loses that LSB (eq. 27)
    pos_big, _ = R.roundoff_budget(24, 1000, crit_position=cp, crit_velocity=cv, jumps_position=kp,
                                   jumps_velocity=kv, frame_position=2.0**30, frame_velocity=0.2)
    assert pos_big == pytest.approx(np.linalg.norm(per_pos + 2.0**7 * kp), rel=1e-15)


def test_roundoff_budget_without_an_intermediate_frame_is_eq11_summed():
    lsb = np.array([[2.0**-20, 2.0**-21], [2.0**-19, 2.0**-22]])  # two runs, two elements
    pos, vel = R.roundoff_budget(24, 500, mean_lsb_position=lsb, mean_lsb_velocity=lsb / 8)
    assert pos.shape == (2,)
    np.testing.assert_allclose(pos, np.linalg.norm(500 * lsb, axis=1), rtol=1e-15)
    np.testing.assert_allclose(vel, pos / 8, rtol=1e-15)
    with pytest.raises(ValueError, match="mean_lsb"):
        R.roundoff_budget(24, 500)
    with pytest.raises(ValueError, match="frame_position"):
        R.roundoff_budget(24, 500, crit_position=1.0, crit_velocity=1.0)


# ---------------------------------------------------------------------------- the bound, two users
def test_roundoff_bound_by_hand_without_growth():
    """One sample, identity growth, plain float32: the variance is n_steps times the state's
    rounding (LSB**2 / 12), the weighted sum's (SUM_ROUNDINGS of the increment) and the
    derivative's (STAGE_WEIGHT2 of the position derivative and of GRAVITY_ROUNDINGS relative
    roundings of the acceleration), times dt."""
    r = np.array([[[40.0, 0.0]]])
    v = np.array([[[0.0, 0.15]]])
    a = np.array([[[-1.0 / 1600, 0.0]]])
    dt, n = 0.5, 1000
    pos, vel = R.roundoff_bound(24, n, dt, r, v, a)
    var = lambda X: R.lsb_bound(X, 24) ** 2 / 12
    vx = var(np.array([40.0, 0.0])) + R.SUM_ROUNDINGS * var(np.array([0.0, 0.15 * dt])) \
        + R.STAGE_WEIGHT2 * dt**2 * var(np.array([0.0, 0.15]))
    vu = var(np.array([0.0, 0.15])) + R.SUM_ROUNDINGS * var(np.array([dt / 1600, 0.0])) \
        + R.STAGE_WEIGHT2 * (dt / 1600) ** 2 * R.GRAVITY_ROUNDINGS * 2.0**-48 / 3
    assert pos[0] == pytest.approx(R.BOUND_K * np.sqrt(n * vx.sum()), rel=1e-12)
    assert vel[0] == pytest.approx(R.BOUND_K * np.sqrt(n * vu.sum()), rel=1e-12)
    # with Kahan the state's rounding is replaced by two of the increment's: far smaller
    pk, _ = R.roundoff_bound(24, n, dt, r, v, a, kahan=True)
    assert pk[0] < pos[0] / 100
    with pytest.raises(ValueError, match="scheme"):
        R.roundoff_bound(24, n, dt, r, v, a, scheme="nonsense")


def test_orbit_growth_is_the_state_transition_matrix():
    """phi maps a small change of the state at a sample time to the change at the end (checked
    against a direct Kepler propagation), and along-track growth is of order 3 x the time left."""
    from rfm_server.frames import kepler

    r0 = np.array([[40.0, 0.0]])
    v0 = np.array([[0.0, 1 / np.sqrt(40.0)]])
    T = kepler.period(40.0, 1.0)
    rs, vs, acc, phi = R.orbit_growth(r0, v0, 1.0, T, n_samples=4)
    assert rs.shape == (4, 1, 2) and phi.shape == (4, 1, 4, 4)
    s = 1
    t_s = (s + 0.5) / 4 * T
    d = np.array([1e-7, -2e-7, 3e-9, 1e-9])
    z = np.zeros((1, 1))
    rf, vf = kepler.propagate(np.c_[rs[s] + d[:2], z], np.c_[vs[s] + d[2:], z], T - t_s, 1.0)
    rb, vb = kepler.propagate(np.c_[rs[s], z], np.c_[vs[s], z], T - t_s, 1.0)
    got = np.r_[rf[0, :2] - rb[0, :2], vf[0, :2] - vb[0, :2]]
    np.testing.assert_allclose(phi[s, 0] @ d, got, rtol=1e-4, atol=1e-14)
    # an along-track velocity error becomes ~3 (T - t) of along-track position
    assert 2 * (T - t_s) < np.linalg.norm(phi[s, 0, :2, 3]) < 4 * (T - t_s)


def _if_message(initial_position, mu=1.0):
    return {"dtype": "float32", "step": 1000, "dt": 0.5, "position": [0.01, 0.02, 0.0], "velocity": [1e-4, 0.0, 0.0],
            "truncation": [1e-9, 1e-11],
            "initial": {"position": initial_position, "velocity": [0.0, 0.158, 0.0], "mu": mu},
            "intermediate": {"name": "v/if0", "critical_position": [0.125] * 3, "critical_velocity": [2.0**-10] * 3,
                             "jumps_position": [4, 6, 0], "jumps_velocity": [2, 3, 0]}}


def test_monitor_and_study_use_the_same_bound():
    """The monitor's bound of a vehicle's state is roundoff_bound of its orbit (the study's
    bound function), with the vehicles' analytic frame re-anchored exactly, eq. 27 included."""
    from clients.programs.monitor import roundoff_bounds

    for r0, mu in (([40.0, 0.0, 0.0], 1.0), ([2.0**30, 0.0, 0.0], 1e8)):
        msg = _if_message(r0, mu)
        got = roundoff_bounds(msg)
        rs, vs, acc, phi = R.orbit_growth(np.array([r0]), np.array([[0.0, 0.158, 0.0]]), mu, 500.0, n_samples=32)
        want = R.roundoff_bound(24, 1000, 0.5, rs, vs, acc, scheme="if_analytic", crit_position=[0.125] * 3,
                                crit_velocity=[2.0**-10] * 3, jumps_position=np.array([[4, 6, 0]]),
                                jumps_velocity=np.array([[2, 3, 0]]), growth=phi, truncation=(1e-9, 1e-11))
        assert got == (float(want[0][0]), float(want[1][0]))
    assert roundoff_bounds(_if_message([2.0**30, 0.0, 0.0], 1e8))[0] > 6 * 2.0**7  # the lost jump bits count (eq. 27)
    assert roundoff_bounds(dict(_if_message([40.0, 0.0, 0.0]), step=0)) == (None, None)
