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
