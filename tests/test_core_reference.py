"""Reference data from outside authorities.

Provenance of each reference:

- **NAIF SPICE** through SpiceyPy (``spiceypy`` 8.x, wrapping the N0067 CSPICE toolkit):
  ``rav2xf`` / ``xf2rav`` / ``invstm`` / ``eul2xf`` / ``eul2m`` / ``q2m`` / ``qxq``.
  Conventions checked against the CSPICE headers (naif.jpl.nasa.gov/pub/naif/toolkit_docs/C/
  cspice/rav2xf_c.html): ``rav2xf(rot, av)`` takes ``rot``, the rotation that maps coordinates
  in FRAME1 into FRAME2, and ``av``, the angular velocity of FRAME2 relative to FRAME1 *in
  FRAME1 axes*, and returns the 6x6 state transformation FRAME1 -> FRAME2 (the ``sxform``
  shape ``[[R, 0], [dR/dt, R]]``). With an RFM child frame rotating relative to its parent,
  FRAME1 = parent and FRAME2 = child: ``rot = R_child2parent.T``, ``av = omega`` (parent axes,
  the RFM definition), so ``rav2xf(rot, av) == tree.transform(child, parent, t).matrix``.
  ``eul2xf(eulang, a3, a2, a1)`` returns the state transformation from the base frame to the
  frame ``[ang3]_a3 [ang2]_a2 [ang1]_a1`` where ``[x]_i`` is a *frame* rotation (the transpose
  of the active rotation about axis i). SPICE quaternions (``q2m``) are scalar first, like RFM's.
- **SciPy** ``scipy.spatial.transform.Rotation`` (SciPy 1.11+): quaternions are scalar *last*
  ``[x, y, z, w]``; ``as_matrix`` is the active rotation; ``Slerp`` is the reference slerp.
- **Two-body motion**: an independent numerical integration of ``r'' = -mu r / |r|^3`` by
  ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-12), not the closed-form Kepler solution.
- **Units**: values computed by hand from the IAU constants: 1 au = 149 597 870 700 m exactly
  (IAU 2012 Resolution B2); GM_sun = 1.32712440018e20 m^3 s^-2 (IAU 2015 Resolution B3 nominal);
  TU = sqrt(au^3 / GM_sun) = 5 022 642.891 4 s; 1 au/TU = 29 784.691 8 m/s.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rfm_server import FixedMotion, FrameTree, KeplerMotion, SampledMotion, UniformMotion
from rfm_server.frames.rotations import (
    matrix_to_quat,
    quat_multiply,
    quat_to_matrix,
    quat_to_rotvec,
    rotvec_to_quat,
    slerp,
)
from rfm_server.frames.units import AU_M, MU_SUN_M3_PER_S2, TU_S

#: SciPy and SPICE are imported in the tests that use them (about 0.6 s per process, not paid at every
#: worker's collection), and these tests run on one xdist worker with the other SciPy user
pytestmark = pytest.mark.shares("scipy")

EPS = np.finfo(float).eps


def _scalar_first(q_xyzw: np.ndarray) -> np.ndarray:
    """SciPy quaternion [x, y, z, w] -> RFM [w, x, y, z]."""
    return np.concatenate([q_xyzw[..., 3:], q_xyzw[..., :3]], axis=-1)


def _scalar_last(q_wxyz: np.ndarray) -> np.ndarray:
    return np.concatenate([q_wxyz[..., 1:], q_wxyz[..., :1]], axis=-1)


# ---------------------------------------------------------------------- SPICE
ROTATING_CASES = [
    # (orientation at epoch as a rotation vector (rad), omega in parent axes (rad/s), t (s))
    ((0.0, 0.0, 0.0), (0.0, 0.0, 7.2921150e-5), 3600.0),  # Earth's rotation about z
    ((0.3, -1.2, 0.7), (0.01, -0.02, 0.03), 12.5),
    ((2.0, 1.0, -0.5), (-1.5, 0.4, 2.2), -3.75),
    ((0.0, math.pi, 0.0), (0.0, 0.0, 0.0), 1.0),  # static 180 degrees
]


@pytest.mark.parametrize("rv0, omega, t", ROTATING_CASES)
def test_rotating_frame_state_transform_equals_spice_rav2xf(rv0, omega, t):
    import spiceypy as sp
    from scipy.spatial.transform import Rotation

    q0 = rotvec_to_quat(np.array(rv0))
    tree = FrameTree("inertial")
    tree.add("rot", "inertial", UniformMotion(orientation=q0, angular_velocity=omega))
    T_inertial2rot = tree.transform("rot", "inertial", t)
    # R_rot2inertial at t, from SciPy: Exp(omega t) R0
    R = (Rotation.from_rotvec(np.array(omega) * t) * Rotation.from_rotvec(rv0)).as_matrix()
    xf = np.array(sp.rav2xf(np.ascontiguousarray(R.T), list(omega)))
    np.testing.assert_allclose(T_inertial2rot.matrix, xf, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(T_inertial2rot.offset, np.zeros(6))
    # and the other way: xf2rav reads back the rotation and the angular velocity (a copy:
    # a static transform comes from the tree's cache with read-only arrays, which ctypes refuses)
    rot, av = sp.xf2rav(T_inertial2rot.matrix.copy())
    np.testing.assert_allclose(rot, R.T, atol=1e-14)
    np.testing.assert_allclose(av, omega, rtol=1e-13, atol=1e-16)
    # the inverse equals SPICE's invstm
    T_rot2inertial = tree.transform("inertial", "rot", t)
    np.testing.assert_allclose(T_rot2inertial.matrix, np.array(sp.invstm(xf)), atol=1e-14)


def test_rotating_and_translating_frame_equals_spice_state_then_rotate():
    """SPICE composes an origin shift and a rotation like spkezr: subtract the origin's state,
    then apply the 6x6 ``sxform`` matrix."""
    import spiceypy as sp
    from scipy.spatial.transform import Rotation

    p0 = np.array([1.0e6, -2.0e5, 3.0e4])
    v = np.array([10.0, 20.0, -5.0])
    omega = np.array([1e-3, -2e-3, 5e-4])
    rv0 = np.array([0.4, 0.1, -0.9])
    tree = FrameTree("inertial")
    tree.add("body", "inertial", UniformMotion(p0, v, rotvec_to_quat(rv0), omega, epoch=100.0))
    rng = np.random.default_rng(0)
    states = rng.normal(size=(20, 6)) * np.array([1e5] * 3 + [1e2] * 3)
    for t in (100.0, 250.0, -400.0):
        dt = t - 100.0
        R = (Rotation.from_rotvec(omega * dt) * Rotation.from_rotvec(rv0)).as_matrix()
        xf = np.array(sp.rav2xf(np.ascontiguousarray(R.T), omega.tolist()))
        origin = np.concatenate([p0 + v * dt, v])
        expected = (states - origin) @ xf.T
        got = tree.transform_states("body", "inertial", t, states)
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("t", [0.0, 1.5, 40.0, -7.25])
def test_chain_of_rotating_frames_equals_spice_eul2xf(t):
    """A 3-1-3 Euler chain, each link rotating at a constant rate about its own axis,
    against SPICE's eul2xf (angles and rates) for the base -> rotating frame state transform."""
    import spiceypy as sp

    a1_0, a2_0, a3_0 = 0.3, -0.8, 1.9  # rad at t = 0
    r1, r2, r3 = 0.02, -0.05, 0.11  # rad/s
    z, x = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    tree = FrameTree("base")
    tree.add("f1", "base", UniformMotion(orientation=rotvec_to_quat(z * a1_0), angular_velocity=z * r1))
    tree.add("f2", "f1", UniformMotion(orientation=rotvec_to_quat(x * a2_0), angular_velocity=x * r2))
    tree.add("f3", "f2", UniformMotion(orientation=rotvec_to_quat(z * a3_0), angular_velocity=z * r3))
    eul = [a3_0 + r3 * t, a2_0 + r2 * t, a1_0 + r1 * t, r3, r2, r1]
    xf = np.array(sp.eul2xf(eul, 3, 1, 3))
    T = tree.transform("f3", "base", t)
    np.testing.assert_allclose(T.matrix, xf, rtol=0, atol=1e-14)
    np.testing.assert_allclose(tree.transform("base", "f3", t).matrix, np.array(sp.invstm(xf)), atol=1e-14)
    np.testing.assert_allclose(
        tree.matrix4("f3", "base", t)[:3, :3], np.array(sp.eul2m(*eul[:3], 3, 1, 3)), atol=1e-14
    )


def test_quaternion_conventions_equal_spice():
    import spiceypy as sp

    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        p = rng.normal(size=4)
        p /= np.linalg.norm(p)
        np.testing.assert_allclose(quat_to_matrix(q), np.array(sp.q2m(q)), atol=4 * EPS)
        np.testing.assert_allclose(quat_multiply(q, p), np.array(sp.qxq(q, p)), atol=4 * EPS)


# ---------------------------------------------------------------------- SciPy Rotation
def test_quaternion_helpers_equal_scipy_rotation():
    from scipy.spatial.transform import Rotation

    rots = Rotation.random(200, random_state=2)
    q = _scalar_first(rots.as_quat())
    np.testing.assert_allclose(quat_to_matrix(q), rots.as_matrix(), atol=4 * EPS)
    for qi, m in zip(q, rots.as_matrix()):
        got = matrix_to_quat(m)
        assert got[0] >= 0.0
        ref = qi if qi[0] >= 0 else -qi
        np.testing.assert_allclose(got, ref, atol=1e-15)
    rv = rots.as_rotvec()
    np.testing.assert_allclose(quat_to_rotvec(q), rv, atol=1e-14)
    np.testing.assert_allclose(
        quat_to_matrix(rotvec_to_quat(rv)), Rotation.from_rotvec(rv).as_matrix(), atol=1e-15
    )
    a, b = rots[:100], rots[100:]
    np.testing.assert_allclose(
        quat_to_matrix(quat_multiply(q[:100], q[100:])), (a * b).as_matrix(), atol=1e-15
    )


def test_slerp_equals_scipy_slerp():
    from scipy.spatial.transform import Rotation, Slerp

    rots = Rotation.random(2, random_state=3)
    q0, q1 = _scalar_first(rots.as_quat())
    ref = Slerp([0.0, 1.0], rots)
    for u in (0.0, 0.25, 0.5, 0.9, 1.0):
        q, _ = slerp(q0, q1, u)
        np.testing.assert_allclose(quat_to_matrix(q), ref([u]).as_matrix()[0], atol=1e-15)


def test_fixed_chain_rotation_equals_scipy_composition():
    from scipy.spatial.transform import Rotation

    rots = Rotation.random(6, random_state=4)
    offsets = np.random.default_rng(4).normal(size=(6, 3))
    tree = FrameTree("f0")
    for k in range(6):
        tree.add(f"f{k + 1}", f"f{k}", FixedMotion(offsets[k], _scalar_first(rots[k].as_quat())))
    # R_f6->f0 = R_f1->f0 R_f2->f1 ... R_f6->f5 ; origin of f6 = sum of rotated offsets
    R = Rotation.identity()
    p = np.zeros(3)
    for k in range(6):
        p = p + R.apply(offsets[k])
        R = R * rots[k]
    H = tree.matrix4("f0", "f6", 0.0)
    np.testing.assert_allclose(H[:3, :3], R.as_matrix(), atol=1e-14)
    np.testing.assert_allclose(H[:3, 3], p, atol=1e-14)
    np.testing.assert_allclose(H[3], [0.0, 0.0, 0.0, 1.0], atol=0)


def test_uniform_rotation_equals_scipy_and_slerp_samples():
    """A uniform rotation sampled at its own rate is reproduced exactly by slerp between samples."""
    from scipy.spatial.transform import Rotation, Slerp

    rv0 = np.array([0.2, 0.4, -0.1])
    omega = np.array([0.3, -0.1, 0.2])  # rad/s, parent axes; |omega| * 1 s < pi
    tree = FrameTree("p")
    tree.add("u", "p", UniformMotion(orientation=rotvec_to_quat(rv0), angular_velocity=omega))
    ts = np.arange(0.0, 5.0, 1.0)
    qs = _scalar_first((Rotation.from_rotvec(omega[None, :] * ts[:, None]) * Rotation.from_rotvec(rv0)).as_quat())
    tree.add("s", "p", SampledMotion(ts, np.zeros((5, 3)), None, qs, None))
    for t in (0.0, 0.5, 1.3, 3.99, 4.0):
        ref = (Rotation.from_rotvec(omega * t) * Rotation.from_rotvec(rv0)).as_matrix()
        np.testing.assert_allclose(tree.transform("p", "u", t).rotation, ref, atol=1e-14)
        np.testing.assert_allclose(tree.transform("p", "s", t).rotation, ref, atol=1e-14)
        # slerp's rate is the same angular velocity (lower-left block = [omega]x R)
        np.testing.assert_allclose(
            tree.transform("p", "s", t).matrix[3:6, 0:3], tree.transform("p", "u", t).matrix[3:6, 0:3], atol=1e-14
        )


# ---------------------------------------------------------------------- Kepler vs integration
def _two_body_rhs(mu):
    def f(_t, y):
        r = y[:3]
        return np.concatenate([y[3:], -mu * r / np.dot(r, r) ** 1.5])

    return f


@pytest.mark.parametrize(
    "elements",
    [
        dict(a=1.0, e=0.0167, i=0.0, raan=0.0, argp=1.796, mean_anomaly=6.24),  # Earth-like
        dict(a=1.5237, e=0.0934, i=0.0323, raan=0.865, argp=5.0, mean_anomaly=0.34),  # Mars-like
        dict(a=2.77, e=0.6, i=1.2, raan=3.0, argp=0.4, mean_anomaly=2.0),  # eccentric, inclined
    ],
)
def test_kepler_motion_equals_numerical_two_body_integration(elements):
    """Canonical units (DU, TU, mu = 1) against solve_ivp DOP853, rtol 1e-12, over one orbit."""
    from scipy.integrate import solve_ivp

    tree = FrameTree("sun", "AU", "TU")
    tree.add("body", "sun", KeplerMotion(mu=1.0, epoch=0.0, **elements))
    y0 = tree.transform_states("sun", "body", 0.0, np.zeros(6))
    period_tu = 2 * math.pi * elements["a"] ** 1.5
    ts = np.linspace(0.0, period_tu, 9)
    sol = solve_ivp(_two_body_rhs(1.0), (0.0, period_tu), y0, method="DOP853", rtol=1e-12, atol=1e-14, t_eval=ts)
    assert sol.success
    for k, t in enumerate(ts):
        got = tree.transform_states("sun", "body", float(t), np.zeros(6))
        np.testing.assert_allclose(got[:3], sol.y[:3, k], rtol=0, atol=1e-9 * elements["a"])
        np.testing.assert_allclose(got[3:], sol.y[3:, k], rtol=0, atol=1e-9 / math.sqrt(elements["a"]))
        # acceleration too: -mu r / |r|^3 of the integrated state
        acc = tree.transform_states("sun", "body", float(t), np.zeros(9))[6:]
        r = sol.y[:3, k]
        np.testing.assert_allclose(acc, -r / np.dot(r, r) ** 1.5, rtol=1e-8)


def test_kepler_in_canonical_units_seen_from_an_si_tree():
    """Earth on an AU/TU orbit around a Sun frame in AU/TU, queried from an m/s tree in seconds,
    against an SI integration with GM_sun in m^3/s^2."""
    from scipy.integrate import solve_ivp

    tree = FrameTree("icrf", "m", "s")
    tree.add("sun", "icrf", FixedMotion([0.0, 0.0, 0.0]), "AU", "TU")
    tree.add("earth", "sun", KeplerMotion(mu=1.0, a=1.0000010, e=0.0167086, i=0.00005, raan=-0.196, argp=1.993, mean_anomaly=6.259))
    y0 = tree.transform_states("icrf", "earth", 0.0, np.zeros(6))
    # the speed of a near-circular 1 au orbit is about 1 au/TU = 29 784.69 m/s
    assert abs(np.linalg.norm(y0[3:]) - 29784.69) < 0.02 * 29784.69
    t_end_s = 120 * 86400.0
    ts = np.linspace(0.0, t_end_s, 5)
    sol = solve_ivp(
        _two_body_rhs(MU_SUN_M3_PER_S2), (0.0, t_end_s), y0, method="DOP853", rtol=1e-12, atol=1e-3, t_eval=ts
    )
    for k, t in enumerate(ts):
        got = tree.transform_states("icrf", "earth", float(t), np.zeros(6))
        np.testing.assert_allclose(got[:3], sol.y[:3, k], rtol=0, atol=1e-9 * AU_M)  # 150 m
        np.testing.assert_allclose(got[3:], sol.y[3:, k], rtol=0, atol=1e-9 * 29784.69)


# ---------------------------------------------------------------------- units by hand
def test_canonical_constants_by_hand():
    assert AU_M == 149_597_870_700.0
    assert TU_S == pytest.approx(5_022_642.8914, abs=1e-4)  # sqrt(au^3 / GM_sun)
    assert AU_M / TU_S == pytest.approx(29_784.6918, abs=1e-4)  # m/s in 1 au/TU
    assert 2 * math.pi * TU_S / 86400.0 == pytest.approx(365.2569, abs=1e-4)  # 1 orbit of 1 au, days


def test_unit_scaling_au_km_m_by_hand():
    tree = FrameTree("m_frame", "m", "s")
    tree.add("au_frame", "m_frame", FixedMotion([1.0e3, 0.0, 0.0]), "AU", "s")
    tree.add("km_frame", "au_frame", FixedMotion([0.0, 2.0, 0.0]), "km", "s")  # 2 au along y
    # a point at (1, 0, 0) au in au_frame is at 1 au + 1 km along x in metres
    got = tree.transform_states("m_frame", "au_frame", 0.0, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(got, [149_597_871_700.0, 0.0, 0.0])
    # a point at (0, 0, 5) km in km_frame: (1000 m, 2 au, 5000 m) in m_frame
    got = tree.transform_states("m_frame", "km_frame", 0.0, [0.0, 0.0, 5.0])
    np.testing.assert_allclose(got, [1000.0, 299_195_741_400.0, 5000.0], rtol=1e-15)
    # and back: the m_frame origin is at (-1 km, -2 au, 0) = (-1, -299 195 741.4, 0) km in km_frame
    got = tree.transform_states("km_frame", "m_frame", 0.0, [0.0, 0.0, 0.0])
    np.testing.assert_allclose(got, [-1.0, -299_195_741.4, 0.0], rtol=1e-15)
    assert tree.transform("km_frame", "m_frame", 0.0).scale == pytest.approx(1e-3, rel=1e-15)


def test_unit_scaling_velocity_km_per_h_and_au_per_tu_by_hand():
    tree = FrameTree("lab", "m", "s")
    tree.add("cart", "lab", UniformMotion(velocity=[10.0, 0.0, 0.0]), "km", "h")  # 10 m/s along x
    # at t = 36 s, a point at 2 km moving at 3 km/h in cart: x = 2000 + 360 m, v = 10 + 3000/3600 m/s
    got = tree.transform_states("lab", "cart", 36.0, [2.0, 0.0, 0.0, 3.0, 0.0, 0.0])
    np.testing.assert_allclose(got, [2360.0, 0, 0, 10.0 + 3000.0 / 3600.0, 0, 0], rtol=1e-15, atol=0)
    # the lab origin seen from cart at t = 36 s: at -0.36 km, moving at -36 km/h
    got = tree.transform_states("cart", "lab", 36.0, np.zeros(6))
    np.testing.assert_allclose(got, [-0.36, 0, 0, -36.0, 0, 0], rtol=1e-15, atol=0)
    # canonical units: 1 au/TU in a DU/TU frame is 29 784.6918 m/s in the lab
    tree.add("canon", "lab", FixedMotion(), "DU", "TU")
    got = tree.transform_states("lab", "canon", 0.0, [0.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    assert got[4] == pytest.approx(29_784.6918, abs=1e-4)
    # a rotating canonical frame: omega = 1 rad/TU about z, point at 1 DU on x moves at 1 DU/TU
    tree.add("spin", "canon", UniformMotion(angular_velocity=[0.0, 0.0, 1.0]))
    got = tree.transform_states("lab", "spin", 0.0, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(got, [AU_M, 0.0, 0.0, 0.0, AU_M / TU_S, 0.0], rtol=1e-15, atol=1e-6)
    # a quarter turn takes pi/2 TU = 7 889 457 s
    got = tree.transform_states("lab", "spin", math.pi / 2 * TU_S, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(got, [0.0, AU_M, 0.0], atol=1e-4)


def test_tree_time_unit_tu_and_sampled_child_in_seconds():
    """The query time is in the root's time unit; a child in seconds gets it converted."""
    tree = FrameTree("sun", "AU", "TU")
    tree.add("probe_frame", "sun", FixedMotion(), "m", "s")
    # samples in the parent's (probe_frame's) time unit: seconds
    tree.add("probe", "probe_frame", SampledMotion([0.0, 2 * TU_S], [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]], [[1.0 / TU_S, 0, 0]] * 2))
    got = tree.transform_states("probe_frame", "probe", 1.0, np.zeros(6))  # t = 1 TU
    np.testing.assert_allclose(got, [1.0, 0.0, 0.0, 1.0 / TU_S, 0.0, 0.0], rtol=1e-12)
    got = tree.transform_states("sun", "probe", 1.0, np.zeros(6))  # 1 m in au, 1 m/TU in au/TU
    np.testing.assert_allclose(got, [1.0 / AU_M, 0, 0, 1.0 / AU_M, 0, 0], rtol=1e-12)
