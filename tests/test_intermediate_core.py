"""Tests of the numeric part of intermediate frames (rfm_server.precision.levels)."""

import numpy as np
import pytest

from rfm_server.precision import levels as IM
from rfm_server.precision import roundoff as R


def test_single_bit_jump_exact_and_sign():
    lv = np.float32(2.0**-17)
    frame = np.float32(39.123456)
    frame, rest = IM.split_exact(frame, lv)  # multiple of the level
    assert float(frame) % 2.0**-17 == 0
    for x in (np.float32(1.3 * 2.0**-17), np.float32(-1.7 * 2.0**-17)):
        s, f, k, j = IM.jump(np.array([x]), np.array([frame]), lv)
        assert j[0] and k[0] == 1
        # exact: the sum is unchanged in exact arithmetic
        assert float(s[0]) + float(f[0]) == float(x) + float(frame)
        assert np.sign(float(f[0]) - float(frame)) == np.sign(float(x))  # towards the vehicle
        assert abs(float(s[0])) < float(lv)
    # below the level: no jump, counter unchanged
    s, f, k, j = IM.jump(np.array([np.float32(0.5 * 2**-17)]), np.array([frame]), lv, np.array([4]))
    assert not j[0] and k[0] == 4 and f[0] == frame


def test_jump_exact_randomised_float32():
    rng = np.random.default_rng(0)
    lv = np.float32(2.0**-10)
    frame0 = (rng.integers(-40000, 40000, 1000) * 2.0**-10).astype(np.float32)
    x = (rng.uniform(-3, 3, 1000) * 2.0**-10).astype(np.float32)
    s, f, k, j = IM.jump(x, frame0, lv)
    np.testing.assert_array_equal(s.astype(np.float64) + f.astype(np.float64),
                                  x.astype(np.float64) + frame0.astype(np.float64))
    assert np.array_equal(j, np.abs(x) >= lv) and np.array_equal(k, j.astype(int))


def test_level_too_small_would_lose_bits():
    # contrast: a level below the frame's LSB is not exact (why eq. 25 has its lower bound)
    frame = np.float32(40.0)
    lv = np.float32(2.0**-21)  # LSB of 40 in float32 is 2**-18
    s, f, _, _ = IM.jump(np.array([lv]), np.array([frame]), lv)
    assert float(f[0]) + float(s[0]) != 40.0 + float(lv)


def test_select_level_eqs_24_25():
    eps = R.machine_eps(np.float32)
    incr = np.array([1.8e-5, 3e-9])
    frame = np.array([0.3, 50.0])
    cr = IM.select_level(incr, frame, np.float32)
    assert np.all(IM.is_single_bit(cr))
    lower = np.maximum(incr, frame * eps)
    assert np.all(cr > lower)  # eq. 25
    assert np.all(cr / 2 <= lower)  # smallest such power of two
    assert np.all(cr >= R.lsb_bound(frame, np.float32))  # jump exact
    np.testing.assert_array_equal(cr, [2.0**-15, 2.0**-17])
    # eq. 24: upper bound from the allowed round-off per step
    ok = IM.select_level(incr, frame, np.float32, max_roundoff_per_step=1e-9)
    assert np.all(ok < 1e-9 / eps)
    with pytest.raises(ValueError, match="eqs. 24-25"):
        IM.select_level(incr, frame, np.float32, max_roundoff_per_step=1e-13)


def test_select_levels_for_orbit_scale_with_dt():
    cp1, cv1 = IM.select_levels_for_orbit(40.0, 0.2583, 1.0, 0.016)
    cp2, cv2 = IM.select_levels_for_orbit(40.0, 0.2583, 1.0, 1.6)
    assert np.all(cv2 > cv1) and np.all(cp2 >= cp1)
    acc_max = 1.0 / (40 * (1 - 0.2583)) ** 2
    assert np.all(cv1 > acc_max * 0.016) and np.all(cv1 / 2 <= max(acc_max * 0.016, 0.3 * 2**-23))


def test_offset_frame_levels_cover_the_whole_velocity():
    """For the float32-only frame (its position fixed between jumps) the position level is above
    the whole velocity's increment per step, (v_p + 2 Cr_V) dt, and still a single bit at or
    above the frame position's LSB: its jumps stay exact."""
    dt = 0.016
    cp_a, cv_a = IM.select_levels_for_orbit(40.0, 0.2583, 1.0, dt)
    cp_o, cv_o = IM.select_levels_for_orbit(40.0, 0.2583, 1.0, dt, frame="offset")
    v_p = np.sqrt(1.0 / 40.0 * 1.2583 / 0.7417)
    np.testing.assert_array_equal(cv_o, cv_a)
    assert np.all(cp_o > (v_p + 2 * cv_o) * dt) and np.all(cp_o / 2 <= (v_p + 2 * cv_o) * dt)
    assert np.all(cp_o > cp_a) and np.all(IM.is_single_bit(cp_o))
    assert np.all(cp_o >= R.lsb_bound(40 * 1.2583, np.float32))


def test_frame_state_at_and_update_conserve_nav_state():
    lv_p, lv_v = 2.0**-12, 2.0**-14
    r = np.array([30.123, -20.456])
    v = np.array([0.1234, 0.0567])
    fr, x, u = IM.IntermediateFrameState.from_vehicle(r, v, 10.0, [lv_p] * 2, [lv_v] * 2)
    rn, vn = fr.to_nav(x, u, 10.0)
    np.testing.assert_array_equal(rn, r.astype(np.float32).astype(float))
    np.testing.assert_array_equal(vn, v.astype(np.float32).astype(float))
    # frame moves analytically with its velocity
    p, w = fr.state_at(12.0)
    np.testing.assert_allclose(p, fr.p_anchor.astype(float) + 2.0 * fr.v_if.astype(float))
    # push the vehicle's velocity over the level in x, and position over in y
    u = np.array([1.2 * lv_v, 0.0], dtype=np.float32)
    x = np.array([0.1 * lv_p, -1.1 * lv_p], dtype=np.float32)
    before = fr.to_nav(x, u, 13.0)
    x2, u2 = fr.update(x, u, 13.0)
    after = fr.to_nav(x2, u2, 13.0)
    np.testing.assert_allclose(after[0], before[0], atol=1e-12)
    np.testing.assert_array_equal(after[1], before[1])
    assert list(fr.k_vel) == [1, 0] and list(fr.k_pos) == [0, 1]
    assert fr.t_anchor[0] == 13.0 and fr.t_anchor[1] == 10.0
    assert float(fr.p_anchor[0]) % lv_p == 0  # anchor still exact multiple
    with pytest.raises(ValueError, match="powers of two"):
        IM.IntermediateFrameState(np.zeros(2, np.float32), np.zeros(2, np.float32), 0.0, [3.0, 1.0], [1.0, 1.0])
