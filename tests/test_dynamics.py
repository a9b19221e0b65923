"""Frame-aware dynamics: the RFM supplies the navigation frame's motion, one 6-DOF
model flies in any frame.

Tiers: (1) outside authority: Coriolis deflections of falling and projected bodies, textbook
closed forms; (2) the same body integrated in an inertial frame and in rotating, accelerating
navigation frames agrees to the integrator's truncation error (checked by its 4th-order
convergence), conservation of angular momentum and energy; (3) faults.
"""

from __future__ import annotations

import math

import jsonschema
import numpy as np
import pytest

from rfm_server.protocol import codec
from rfm_server.frames import kepler
from rfm_server.dynamics import (
    NavKinematics,
    RigidBody6DOF,
    apparent_acceleration,
    body_apparent_acceleration,
    combine_forces,
    frame_kinematics,
    point_mass_gravity,
    translational_acceleration_body,
)
from rfm_server.protocol.kinematics import handle_kinematics_request, kinematics_from_reply
from rfm_server.frames.errors import (
    ExtrapolationError,
    FutureExtrapolationError,
    InvalidMessageError,
    NotConnectedError,
    UnknownFrameError,
)
from rfm_server.frames.motion import FixedMotion, KeplerMotion, SampledMotion, UniformMotion
from rfm_server.frames.rotations import matrix_to_quat, quat_multiply, quat_to_matrix, quat_to_rotvec, rotvec_to_quat
from rfm_server.frames.tree import FrameTree
from rfm_server.frames.units import AU_M, MU_EARTH_M3_PER_S2, MU_SUN_M3_PER_S2
from rfm_server.dynamics.aircraft import OMEGA_EARTH_RAD_S  # IERS nominal, rad/s

MM = 1e-3
UM = 1e-6


def q_mat(axis, angle):
    return rotvec_to_quat(np.asarray(axis, dtype=float) / np.linalg.norm(axis) * angle)


# ---------------------------------------------------------------------------- trees
def wild_tree() -> FrameTree:
    """i (inertial) -> orb (Kepler: accelerating) -> spin (uniform spin about z, drifting)
    -> n (spin about its parent's x: omega_ni changes direction, so alpha_ni != 0).
    Every term of eq. 15 is non-zero in ``n``."""
    tree = FrameTree("i")
    tree.add("orb", "i", KeplerMotion(mu=4.0e5, a=100.0, e=0.3, i=0.4, raan=0.2, argp=0.1))
    tree.add("spin", "orb", UniformMotion(position=[1, 2, 3], velocity=[0.1, 0, 0.2], angular_velocity=[0, 0, 0.3]))
    tree.add(
        "n",
        "spin",
        UniformMotion(position=[-2, 0, 1], velocity=[0, 0.05, 0], orientation=[0.5, 0.5, 0.5, 0.5], angular_velocity=[0.2, 0, 0]),
    )
    return tree


def earth_tree() -> FrameTree:
    tree = FrameTree("eci")
    tree.add("ecef", "eci", UniformMotion(angular_velocity=[0.0, 0.0, OMEGA_EARTH_RAD_S]))
    return tree


def local_enu(tree: FrameTree, lat_rad: float, radius_m: float = 6371008.8) -> str:
    """An east-north-up frame fixed to the Earth at latitude ``lat_rad`` (longitude 0)."""
    cl, sl = math.cos(lat_rad), math.sin(lat_rad)
    east, north, up = np.array([0.0, 1.0, 0.0]), np.array([-sl, 0.0, cl]), np.array([cl, 0.0, sl])
    R_enu2ecef = np.column_stack([east, north, up])
    tree.add("enu", "ecef", FixedMotion(radius_m * up, matrix_to_quat(R_enu2ecef)))
    return "enu"


# ---------------------------------------------------------------------------- kinematics
def rel_err(exact, approx):
    return float(np.linalg.norm(np.asarray(exact) - approx) / np.linalg.norm(exact))


def _fd_kinematics(tree, nav, inertial, t, h):
    """Central finite differences of the tree's order-1 transforms (a check only)."""
    P = [tree.transform(inertial, nav, t + k * h, order=1) for k in (-2, -1, 0, 1, 2)]
    p = [T.offset[0:3] for T in P]
    R = [T.rotation for T in P]
    v = (p[3] - p[1]) / (2 * h)
    a = (p[3] - 2 * p[2] + p[1]) / (h * h)

    def omega_at(k):  # rotation rate at t + k*h from R(t+(k+1)h) R(t+(k-1)h)^T
        return quat_to_rotvec(matrix_to_quat(R[k + 1] @ R[k - 1].T)) / (2 * h)

    w = omega_at(2)
    alpha = (omega_at(3) - omega_at(1)) / (2 * h)
    return v, a, w, alpha, R[2]


@pytest.mark.parametrize("t", [0.0, 3.7, 41.0])
def test_frame_kinematics_agrees_with_finite_differences_of_tree_transforms(t):
    tree = wild_tree()
    kin = frame_kinematics(tree, "n", "i", t)
    v, a, w, alpha, R = _fd_kinematics(tree, "n", "i", t, 1e-3)
    assert np.allclose(kin.R_nav2inertial, R, atol=1e-14)
    # central differences with h = 1e-3: relative truncation ~ h^2 * (rate)^2 ~ 1e-6
    assert rel_err(kin.velocity_inertial, v) < 1e-6
    assert rel_err(kin.acceleration_inertial, a) < 1e-5
    assert rel_err(kin.angular_velocity_inertial, w) < 1e-6
    assert rel_err(kin.angular_acceleration_inertial, alpha) < 1e-5
    assert np.linalg.norm(kin.angular_acceleration_inertial) > 0.05  # the check has teeth
    # nav-axes fields are the same vectors rotated
    Rt = kin.R_nav2inertial.T
    assert np.allclose(kin.angular_velocity_nav, Rt @ kin.angular_velocity_inertial, atol=1e-15)
    assert np.allclose(kin.acceleration_nav, Rt @ kin.acceleration_inertial, atol=1e-13)
    assert np.allclose(kin.position_nav, Rt @ kin.position_inertial, atol=1e-12)


def test_frame_kinematics_of_a_sampled_frame_are_the_interpolant_derivatives():
    """A sampled frame: Hermite position (acceleration = its 2nd derivative) and slerp attitude
    (angular velocity = the slerp rate); finite differences of the transform inside one sample
    interval agree."""
    tree = FrameTree("i")
    ts = np.arange(0.0, 11.0, 1.0)
    pos = np.stack([np.sin(0.3 * ts), ts**2 * 0.01, np.cos(0.2 * ts)], axis=1)
    vel = np.stack([0.3 * np.cos(0.3 * ts), 0.02 * ts, -0.2 * np.sin(0.2 * ts)], axis=1)
    quats = np.array([q_mat([0.2, 0.3, 1.0], 0.1 * t + 0.01 * t * t) for t in ts])
    tree.add("s", "i", SampledMotion(ts, pos, vel, quats))
    for t in (2.3, 7.61):
        kin = frame_kinematics(tree, "s", "i", t)
        v, a, w, alpha, _ = _fd_kinematics(tree, "s", "i", t, 1e-3)
        assert np.allclose(kin.velocity_inertial, v, atol=1e-6)
        assert np.allclose(kin.acceleration_inertial, a, atol=1e-4)
        assert np.allclose(kin.angular_velocity_inertial, w, atol=1e-8)
        assert np.allclose(kin.angular_acceleration_inertial, 0.0)  # slerp: constant rate per interval
        assert np.allclose(alpha, 0.0, atol=1e-6)


def test_frame_kinematics_in_other_units():
    """nav in km and minutes, inertial in m and s: the nav-side fields are in km and min."""
    tree = FrameTree("i", "m", "s")
    tree.add("n", "i", UniformMotion(position=[1000.0, 0, 0], velocity=[10.0, 0, 0], angular_velocity=[0, 0, 0.01]), "km", "min")
    kin = frame_kinematics(tree, "n", "i", 0.0)
    assert kin.length_ratio == pytest.approx(1000.0)
    assert kin.time_ratio == pytest.approx(1.0 / 60.0)
    assert np.allclose(kin.angular_velocity_nav, [0, 0, 0.6])  # rad/min
    assert np.allclose(kin.position_nav, [1.0, 0, 0])  # km
    assert np.allclose(kin.velocity_nav, [0.6, 0, 0])  # km/min


def test_apparent_acceleration_is_what_the_tree_order3_transform_implies():
    """A point whose acceleration seen in n is -a_app (eq. 15) has zero inertial acceleration,
    by the tree's own order-3 transform (eq. 12 composition)."""
    tree = wild_tree()
    rng = np.random.default_rng(6)
    for t in (0.0, 12.5):
        kin = frame_kinematics(tree, "n", "i", t)
        T = tree.transform("i", "n", t, order=3)
        for _ in range(5):
            r, v = rng.normal(size=3) * 10, rng.normal(size=3)
            app = apparent_acceleration(kin, r, v)
            assert np.allclose(app.total, app.frame + app.euler + app.centripetal + app.coriolis)
            a_i = T.apply(np.concatenate([r, v, -app.total]))[6:9]
            assert np.linalg.norm(a_i) < 1e-12 * (1 + np.linalg.norm(app.total))
            # and each term is really there
            for term in (app.frame, app.euler, app.centripetal, app.coriolis):
                assert np.linalg.norm(term) > 1e-4


def test_body_axis_form_of_eq13_equals_nav_axis_form():
    """dv_b/dt|_b = R_n2b dv_n/dt - omega_bn x v_b (eq. 16 is the transport term)."""
    tree = wild_tree()
    kin = frame_kinematics(tree, "n", "i", 1.0)
    rng = np.random.default_rng(1)
    r, v, F, w_bn = rng.normal(size=(4, 3))
    R_b2n = quat_to_matrix(q_mat([1, 2, 3], 0.7))
    app = apparent_acceleration(kin, r, v)
    dv_nav = R_b2n @ F / 2.0 - app.total
    v_b = R_b2n.T @ v
    lhs = translational_acceleration_body(F, 2.0, R_b2n.T, app, w_bn, v_b)
    assert np.allclose(lhs, R_b2n.T @ dv_nav - body_apparent_acceleration(w_bn, v_b), atol=1e-14)
    assert np.allclose(body_apparent_acceleration(w_bn, v_b), np.cross(w_bn, v_b))


# ---------------------------------------------------------------------------- equivalence
def _free_particle_error(dt):
    tree = wild_tree()
    r0, v0 = np.array([1.0, 2.0, 3.0]), np.array([0.5, -0.2, 0.1])
    body = RigidBody6DOF(tree, "i", "i", 1.0, [1, 1, 1], position=r0, velocity=v0)
    body.switch_frames(nav="n")  # state now relative to the rotating, accelerating frame
    errs = []
    body.run(10.0, dt, on_step=lambda b: errs.append(np.linalg.norm(b.state_in("i").position - (r0 + v0 * b.t))))
    return max(errs)


def test_free_particle_seen_from_a_rotating_accelerating_frame_is_a_straight_line():
    """Integrated in n with the RFM's apparent accelerations (all four terms non-zero), the free
    particle's path, transformed to i, is the straight line x0 + v0 t, to 4th-order
    truncation error."""
    e1, e2 = _free_particle_error(0.05), _free_particle_error(0.025)
    assert e1 < 5e-5  # (1.2e-5 seen)
    assert 12.0 < e1 / e2 < 20.0  # RK4: error ~ dt^4 (ratio 16): pure truncation error


def _satellite(nav, dt, duration):
    tree = earth_tree()
    a_m, e, inc = 7.0e6, 0.01, math.radians(51.6)
    r0, v0 = kepler.elements_to_state(a_m, e, inc, 0.3, 0.5, 0.0, MU_EARTH_M3_PER_S2)
    body = RigidBody6DOF(
        tree, "eci", "eci", 500.0, [100.0, 120.0, 80.0], point_mass_gravity(MU_EARTH_M3_PER_S2, "eci"),
        position=r0, velocity=v0, omega_body=[0.0, 0.0, 0.01],
    )
    body.switch_frames(nav=nav)
    out = []
    body.run(duration, dt, on_step=lambda b: out.append(b.state_in("eci")))
    return np.array(r0), np.array(v0), out


def test_satellite_integrated_in_ecef_matches_eci_and_kepler():
    """One orbit (~97 min) of a LEO satellite: integrated in the rotating Earth-fixed frame
    (centripetal + Coriolis from the RFM) and in ECI; both agree with each other and with the
    two-body closed form (Lagrange f and g) to RK4 truncation error."""
    duration = kepler.period(7.0e6, MU_EARTH_M3_PER_S2)
    r0, v0, eci = _satellite("eci", 10.0, duration)
    _, _, ecef = _satellite("ecef", 10.0, duration)
    d_frames = max(np.linalg.norm(a.position - b.position) for a, b in zip(eci, ecef))
    rk, vk = kepler.propagate(r0, v0, ecef[-1].t, MU_EARTH_M3_PER_S2)
    d_kepler = np.linalg.norm(ecef[-1].position - np.asarray(rk))
    assert d_frames < 0.02  # m, over 4.2e7 m travelled (6 mm seen)
    assert d_kepler < 0.02  # (8 mm seen)
    # attitude too: the ECEF run's attitude, expressed in ECI, is the ECI run's
    dq = quat_multiply(eci[-1].q_body2nav, ecef[-1].q_body2nav * [1, -1, -1, -1])
    assert np.linalg.norm(quat_to_rotvec(dq)) < 1e-6  # rad; RK4 on q at 0.1 rad per step
    assert np.allclose(eci[-1].omega_body, ecef[-1].omega_body, atol=1e-12)
    # and the difference is truncation error: halving dt divides it by ~16
    _, _, ecef2 = _satellite("ecef", 5.0, duration)
    rk2, _ = kepler.propagate(r0, v0, ecef2[-1].t, MU_EARTH_M3_PER_S2)
    assert d_kepler / np.linalg.norm(ecef2[-1].position - np.asarray(rk2)) > 10.0


def _tumbler(nav_tree_frame, dt, duration=10.0):
    tree = wild_tree()
    I = np.array([[2.0, 0.1, 0.0], [0.1, 3.0, 0.2], [0.0, 0.2, 5.0]])
    body = RigidBody6DOF(
        tree, "i", "i", 3.0, I, position=[0.3, 0.1, 0.0], velocity=[0.0, 0.1, 0.0],
        q_body2nav=q_mat([1, 1, 0], 0.4), omega_body=[0.3, 0.4, 1.5],
    )
    body.switch_frames(nav=nav_tree_frame)
    rows = []

    def record(b):
        s = b.state_in("i")
        R = quat_to_matrix(s.q_body2nav)
        H = R @ (I @ s.omega_body)
        E = 0.5 * s.omega_body @ I @ s.omega_body
        rows.append((s, H, E))

    record(body)
    body.run(duration, dt, on_step=record)
    return rows


def test_torque_free_tumbling_body_conserves_momentum_and_energy_in_any_frame():
    """Torque-free asymmetric body (non-principal inertia), integrated in i and in the rotating,
    accelerating n (its Euler equation then carries omega_ni and alpha_ni, eqs. 14, 19-21):
    same attitude and inertial angular velocity, angular momentum (inertial axes) and kinetic
    energy conserved to RK4 accuracy."""
    a = _tumbler("i", 0.01)
    b = _tumbler("n", 0.01)
    H0, E0 = a[0][1], a[0][2]
    dH_n = max(np.linalg.norm(H - H0) for _, H, _ in b) / np.linalg.norm(H0)
    dE_n = max(abs(E - E0) for _, _, E in b) / E0
    assert dH_n < 1e-9 and dE_n < 1e-9  # (2e-10 and 5e-11 seen)
    att = max(
        np.linalg.norm(quat_to_rotvec(quat_multiply(sa.q_body2nav, sb.q_body2nav * [1, -1, -1, -1])))
        for (sa, _, _), (sb, _, _) in zip(a, b)
    )
    dw = max(np.linalg.norm(sa.omega_body - sb.omega_body) for (sa, _, _), (sb, _, _) in zip(a, b))
    dr = max(np.linalg.norm(sa.position - sb.position) for (sa, _, _), (sb, _, _) in zip(a, b))
    assert att < 1e-8 and dw < 1e-8 and dr < 1e-7  # rad, rad/s, m


def test_tumbling_errors_are_truncation_errors():
    b1 = _tumbler("n", 0.04, 5.0)
    b2 = _tumbler("n", 0.02, 5.0)
    H0 = b1[0][1]
    e1 = np.linalg.norm(b1[-1][1] - H0)
    e2 = np.linalg.norm(b2[-1][1] - H0)
    assert e1 > 0 and e1 / max(e2, 1e-300) > 8.0


# ---------------------------------------------------------------------------- frame switches
def helio_tree() -> FrameTree:
    """Sun-centred inertial frame in AU and days; Earth-centred frame on a Kepler orbit, in km and
    seconds; a second inertial frame drifting and tilted relative to the Sun's."""
    tree = FrameTree("sun", "AU", "day")
    mu_sun_au3_day2 = MU_SUN_M3_PER_S2 / AU_M**3 * 86400.0**2
    tree.add("earth", "sun", KeplerMotion(mu=mu_sun_au3_day2, a=1.0, e=0.0167, i=0.0, mean_anomaly=0.3), "km", "s")
    tree.add("sun2", "sun", UniformMotion(position=[0.1, 0, 0], velocity=[1e-3, 2e-3, 0], orientation=q_mat([0, 1, 1], 1.0)))
    return tree


def _cislunar(switch_day=None, nav0="sun", inertial_switch=None, dt_day=0.02):
    tree = helio_tree()
    T = tree.transform("sun", "earth", 0.0, order=2)
    # 384 000 km from the Earth, on a near-circular geocentric orbit, expressed in the sun frame (m, s)
    r_e = np.array([3.84e8, 0.0, 0.0])
    v_e = np.array([0.0, math.sqrt(MU_EARTH_M3_PER_S2 / 3.84e8), 0.0])
    x = T.apply(np.concatenate([r_e / 1e3, v_e / 1e3]))  # earth units km, s -> sun units AU, AU/day
    r_s, v_s = x[0:3] * AU_M, x[3:6] * AU_M / 86400.0
    gravity = combine_forces(point_mass_gravity(MU_SUN_M3_PER_S2, "sun"), point_mass_gravity(MU_EARTH_M3_PER_S2, "earth"))
    body = RigidBody6DOF(tree, "sun", "sun", 1000.0, [10, 20, 30], gravity, position=r_s, velocity=v_s, omega_body=[0, 0.001, 0])
    if nav0 != "sun":
        body.switch_frames(nav=nav0)

    def on_step(b):
        if switch_day is not None and abs(b.t - switch_day) < 1e-9:
            b.switch_frames(nav="earth", t=b.t)
        if inertial_switch is not None and abs(b.t - inertial_switch) < 1e-9:
            b.switch_frames(inertial="sun2")

    tr = body.run(4.0, dt_day, on_step=on_step)  # days (0.02 day = 28.8 min)
    return body, tr


def test_switch_from_heliocentric_to_earth_centred_changes_nothing():
    """Heliocentric navigation frame (AU, day) switched to the Earth-centred one (km, s) halfway
    through 4 days of a cislunar orbit: the final state, expressed in the Earth frame, equals the
    run without a switch and the run done in the Earth frame throughout."""
    b_none, _ = _cislunar(None)
    b_sw, tr = _cislunar(2.0)
    b_earth, _ = _cislunar(None, nav0="earth")
    assert tr.nav[0] == "sun" and tr.nav[-1] == "earth"
    s_none, s_sw, s_e = b_none.state_in("earth"), b_sw.state, b_earth.state
    assert s_sw.nav == "earth"
    d_none = np.linalg.norm(s_sw.position - s_none.position)
    d_earth = np.linalg.norm(s_sw.position - s_e.position)
    assert d_none < 2e-2 and d_earth < 2e-2  # m, after 4 days and ~1e9 m travelled
    assert np.linalg.norm(s_sw.velocity - s_e.velocity) < 1e-7
    assert np.linalg.norm(s_e.position) == pytest.approx(3.84e8, rel=0.05)  # still in orbit
    dq = quat_multiply(s_sw.q_body2nav, s_e.q_body2nav * [1, -1, -1, -1])
    assert np.linalg.norm(quat_to_rotvec(dq)) < 1e-10
    # the difference is the integrator's truncation error: halving the step divides it by ~16
    b_sw2, _ = _cislunar(2.0, dt_day=0.01)
    b_earth2, _ = _cislunar(None, nav0="earth", dt_day=0.01)
    assert d_earth / np.linalg.norm(b_sw2.state.position - b_earth2.state.position) > 8.0


def test_switch_between_two_inertial_frames_changes_nothing():
    b_none, _ = _cislunar(None, nav0="earth")
    b_sw, _ = _cislunar(None, nav0="earth", inertial_switch=1.0)
    assert b_sw.inertial == "sun2"
    assert np.linalg.norm(b_sw.state.position - b_none.state.position) < 1e-4


# ---------------------------------------------------------------------------- outside authority
def _coriolis_run(lat_deg, v0_enu, duration_s, g=9.81, dt=0.01):
    """A point mass in an east-north-up frame fixed to the rotating Earth (inertial frame: ECI),
    under a uniform gravitational field chosen so that the effective gravity (gravity minus the
    frame's centripetal acceleration) at the origin is exactly g downwards, as in the textbooks."""
    tree = earth_tree()
    nav = local_enu(tree, math.radians(lat_deg))
    kin0 = frame_kinematics(tree, nav, "eci", 0.0)
    g_nav = np.array([0.0, 0.0, -g]) + kin0.acceleration_nav  # gravitational field, Earth-fixed

    def field(ctx):
        return ctx.to_body(ctx.mass * g_nav, nav), np.zeros(3)

    body = RigidBody6DOF(tree, nav, "eci", 1.0, [1, 1, 1], field, velocity=v0_enu)
    body.run(duration_s, dt)
    return body.state.position


def test_eastward_deflection_of_a_dropped_body_landau_lifshitz():
    """Landau & Lifshitz, *Mechanics*, 3rd ed. (1976), §39 Problem 1: a body falling from rest is
    deflected east by x = (1/3) g Omega cos(lat) t^3 (first order in Omega; next order is
    relatively O((Omega t)^2) ~ 1e-7 here). 100 m drop at 45 deg: 15.5 mm."""
    lat, g, h = 45.0, 9.81, 100.0
    t = math.sqrt(2 * h / g)
    x_ll = g * OMEGA_EARTH_RAD_S * math.cos(math.radians(lat)) * t**3 / 3.0
    assert x_ll == pytest.approx(math.sqrt(8 * h**3 / g) * OMEGA_EARTH_RAD_S * math.cos(math.radians(lat)) / 3.0)
    p = _coriolis_run(lat, [0.0, 0.0, 0.0], t, g)
    assert p[2] == pytest.approx(-h, abs=1 * MM)
    assert p[0] == pytest.approx(x_ll, rel=1e-6)  # (1e-8 seen)
    # towards the equator: second order in Omega, L&L's (2/3)(h^2/g) Omega^2 sin cos = 1.8 um
    # (theirs without the centrifugal variation Omega^2 r kept here)
    assert -5 * UM < p[1] < 0.0


def test_westward_landing_of_a_body_thrown_up_thornton_marion():
    """Thornton & Marion, *Classical Dynamics of Particles and Systems*, ch. 10 (problem of a
    particle projected vertically upwards): it lands (4/3) Omega cos(lat) v0^3 / g^2 to the
    west, i.e. (4/3) Omega cos(lat) sqrt(8 h^3 / g) with h = v0^2 / 2g."""
    lat, g, v0 = 30.0, 9.81, 50.0
    T = 2 * v0 / g
    x_tm = -4.0 / 3.0 * OMEGA_EARTH_RAD_S * math.cos(math.radians(lat)) * v0**3 / g**2
    p = _coriolis_run(lat, [0.0, 0.0, v0], T, g)
    assert abs(p[2]) < 1 * MM
    assert p[0] == pytest.approx(x_tm, rel=2e-6)  # -0.109 m (1.7e-7 relative seen)


def test_lateral_deflection_of_a_projectile_fired_east_thornton_marion_10_9():
    """Thornton & Marion, *Classical Dynamics*, Problem 10-9: a projectile fired due east at
    speed V0 and elevation a, at northern latitude lat, is deflected south by
    4 V0^3 Omega sin(lat) sin(a)^2 cos(a) / g^2 at the end of its flight (2 V0 sin a / g).
    The second-order terms (Coriolis lift 2 Omega cos(lat) V0 cos(a) changing the flight,
    centrifugal Omega^2 x over the 1 km range) are relatively ~1e-3 here."""
    lat, g, V0, elev = 45.0, 9.81, 100.0, math.radians(45.0)
    T = 2 * V0 * math.sin(elev) / g
    d_tm = 4 * V0**3 * OMEGA_EARTH_RAD_S * math.sin(math.radians(lat)) * math.sin(elev) ** 2 * math.cos(elev) / g**2
    p = _coriolis_run(lat, [V0 * math.cos(elev), 0.0, V0 * math.sin(elev)], T, g)
    assert -p[1] == pytest.approx(d_tm, rel=1e-3)  # 0.758 m south (1.9e-4 relative seen)


# ---------------------------------------------------------------------------- faults
def test_unknown_frames_are_refused_at_the_edge():
    tree = earth_tree()
    with pytest.raises(UnknownFrameError, match="nope"):
        RigidBody6DOF(tree, "ecef", "nope", 1.0, [1, 1, 1])
    body = RigidBody6DOF(tree, "ecef", "eci", 1.0, [1, 1, 1], position=[1.0, 0, 0])
    before = body.state
    with pytest.raises(UnknownFrameError):
        body.switch_frames(nav="missing")
    assert body.nav == "ecef" and np.array_equal(body.state.position, before.position)


def test_navigation_frame_removed_mid_run_raises_and_keeps_the_state():
    tree = earth_tree()
    tree.add("pad", "ecef", FixedMotion([6.4e6, 0, 0]))
    body = RigidBody6DOF(tree, "pad", "eci", 1.0, [1, 1, 1], velocity=[1.0, 0, 0])
    body.run(1.0, 0.1)
    t_ok, r_ok = body.t, body.state.position
    tree.remove("pad")
    with pytest.raises(UnknownFrameError, match="pad"):
        body.step(0.1)
    assert body.t == t_ok and np.array_equal(body.state.position, r_ok)


class _Forest:
    """Two trees side by side, as a client may see two RFM servers: no path between them."""

    def __init__(self, a: FrameTree, b: FrameTree):
        self.a, self.b = a, b
        self.time_unit = a.time_unit

    def _which(self, name):
        for tr in (self.a, self.b):
            if name in tr:
                return tr
        raise UnknownFrameError(f"unknown frame {name!r}")

    def frame(self, name):
        return self._which(name).frame(name)

    def transform(self, target, source, t, order=2):
        ta, tb = self._which(target), self._which(source)
        if ta is not tb:
            raise NotConnectedError(f"no path between {source!r} and {target!r}")
        return ta.transform(target, source, t, order)


def test_no_path_to_the_inertial_frame_raises_not_connected():
    forest = _Forest(earth_tree(), FrameTree("mars"))
    body = RigidBody6DOF(forest, "ecef", "eci", 1.0, [1, 1, 1])  # duck-typed tree works
    with pytest.raises(NotConnectedError, match="mars"):
        body.switch_frames(inertial="mars")
    with pytest.raises(NotConnectedError):
        frame_kinematics(forest, "ecef", "mars", 0.0)
    assert body.inertial == "eci"


def test_sampled_navigation_frame_beyond_its_window_raises_extrapolation():
    tree = FrameTree("i")
    ts = np.arange(0.0, 5.5, 0.5)
    tree.add("s", "i", SampledMotion(ts, np.stack([ts, 0 * ts, 0 * ts], 1), np.tile([1.0, 0, 0], (len(ts), 1))))
    body = RigidBody6DOF(tree, "s", "i", 1.0, [1, 1, 1], position=[0, 1, 0])
    body.run(5.0, 0.5)  # to the last sample: fine
    assert body.t == pytest.approx(5.0)
    assert np.allclose(body.state.position, [0, 1, 0], atol=1e-12)  # frame moves uniformly: no apparent force
    r_before = body.state.position
    with pytest.raises(FutureExtrapolationError) as info:
        body.step(0.5)
    assert isinstance(info.value, ExtrapolationError) and "5.25" in str(info.value)
    assert body.t == pytest.approx(5.0) and np.array_equal(body.state.position, r_before)


# ---------------------------------------------------------------------------- network adapter
def _jsonschema_validator(name):
    ss = codec.SchemaSet()
    return jsonschema.Draft202012Validator(ss.by_name[name], registry=ss.registry())


def test_kinematics_request_reply_validate_and_match_the_core():
    tree = wild_tree()
    req = {"v": 1, "nav": "n", "inertial": "i", "t": 2.5}
    _jsonschema_validator("kinematics_request").validate(req)
    reply = handle_kinematics_request(tree, req)
    _jsonschema_validator("kinematics_reply").validate(reply)
    codec.SchemaSet().check("kinematics_reply", reply)  # the server's compiled validator agrees
    assert codec.decode(codec.encode(reply), "kinematics_reply")["expressed_in"] == "nav"
    kin = frame_kinematics(tree, "n", "i", 2.5)
    assert reply["expressed_in"] == "nav" and reply["nav"] == "n" and reply["t"] == 2.5
    assert np.allclose(reply["angular_acceleration"], kin.angular_acceleration_nav, rtol=0, atol=0)
    assert np.allclose(reply["acceleration"], kin.acceleration_nav, rtol=0, atol=0)
    assert np.allclose(reply["rotation_nav2inertial"], kin.R_nav2inertial, rtol=0, atol=0)
    back = kinematics_from_reply(reply)
    assert isinstance(back, NavKinematics)
    assert np.allclose(back.angular_velocity_inertial, kin.angular_velocity_inertial, atol=1e-15)
    # the apparent acceleration a client computes from the reply is the core's
    r, v = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.0, -0.1])
    assert np.allclose(apparent_acceleration(back, r, v).total, apparent_acceleration(kin, r, v).total, atol=1e-14)
    rep_i = handle_kinematics_request(tree, dict(req, expressed_in="inertial"))
    _jsonschema_validator("kinematics_reply").validate(rep_i)
    assert np.allclose(rep_i["acceleration"], kin.acceleration_inertial)
    assert np.allclose(kinematics_from_reply(rep_i).acceleration_nav, kin.acceleration_nav, atol=1e-12)


def test_kinematics_reply_carries_the_nav_units():
    tree = helio_tree()
    reply = handle_kinematics_request(tree, {"v": 1, "nav": "earth", "inertial": "sun", "t": 0.0})
    assert (reply["length_unit"], reply["time_unit"]) == ("km", "s")
    # Earth's heliocentric acceleration mu_sun / r^2, in km/s^2
    r_km = np.linalg.norm(reply["position"])
    assert r_km == pytest.approx(AU_M / 1e3, rel=0.02)
    assert np.linalg.norm(reply["acceleration"]) == pytest.approx(MU_SUN_M3_PER_S2 / 1e9 / r_km**2, rel=1e-9)


@pytest.mark.parametrize(
    "bad",
    [
        {"v": 1, "nav": "n", "t": 0.0},
        {"v": 2, "nav": "n", "inertial": "i", "t": 0.0},
        {"v": 1, "nav": "n*", "inertial": "i", "t": 0.0},
        {"v": 1, "nav": "n", "inertial": "i", "t": "now"},
        {"v": 1, "nav": "n", "inertial": "i", "t": 0.0, "extra": 1},
        {"v": 1, "nav": "n", "inertial": "i", "t": float("nan")},
    ],
)
def test_malformed_kinematics_requests_are_refused(bad):
    """Refused at the edge, by the codec, before any handler sees them."""
    with pytest.raises(InvalidMessageError):
        codec.decode(codec.encode(bad), "kinematics_request")


def test_kinematics_request_for_unknown_frame_raises_the_tree_error():
    with pytest.raises(UnknownFrameError, match="ghost"):
        handle_kinematics_request(wild_tree(), {"v": 1, "nav": "ghost", "inertial": "i", "t": 0.0})


@pytest.mark.parametrize("name", ["kinematics_request", "kinematics_reply"])
def test_kinematics_schemas_are_2020_12_and_versioned(name):
    doc = codec.SchemaSet().by_name[name]
    jsonschema.Draft202012Validator.check_schema(doc)
    assert doc["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert "v" in doc["required"] and doc["properties"]["v"] == {"$ref": "common.json#/$defs/version"}
    assert doc["additionalProperties"] is False and doc["description"]


def test_dynamics_surface_resolves_and_imports_no_zenoh():
    """The core module and the aircraft model are pure: no network import (``clients/__init__``
    itself imports the zenoh client library, so the aircraft module is checked by its source)."""
    import ast
    import subprocess
    import sys
    from pathlib import Path

    import rfm_server.dynamics.aircraft
    import rfm_server.dynamics as dyn

    for name in dyn.__all__:
        assert hasattr(dyn, name), name
    code = "import sys, rfm_server.dynamics; assert 'zenoh' not in sys.modules"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0
    tree = ast.parse(Path(rfm_server.dynamics.aircraft.__file__).read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not {m for m in imported if m and (m.startswith("zenoh") or m.startswith("clients"))}


def test_model_definitions_are_validated_at_the_edge():
    from rfm_server.frames.errors import InvalidDefinitionError

    tree = earth_tree()
    for kwargs in (
        dict(mass=0.0, inertia=[1, 1, 1]),
        dict(mass=float("nan"), inertia=[1, 1, 1]),
        dict(mass=1.0, inertia=[[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]),  # not symmetric
        dict(mass=1.0, inertia=[1, -1, 1]),  # not positive definite
        dict(mass=1.0, inertia=[1, 1, 1], q_body2nav=[1.0, 0.1, 0, 0]),  # not a unit quaternion
        dict(mass=1.0, inertia=[1, 1, 1], position=[0, 0, float("inf")]),
    ):
        with pytest.raises(InvalidDefinitionError):
            RigidBody6DOF(tree, "ecef", "eci", **kwargs)
    body = RigidBody6DOF(tree, "ecef", "eci", 1.0, [1, 1, 1])
    with pytest.raises(InvalidDefinitionError, match="t=5"):
        body.switch_frames(nav="eci", t=5.0)
    assert body.nav == "ecef"
    tr = body.run(0.35, 0.1)  # last step shortened: ends exactly at t0 + duration
    assert body.t == pytest.approx(0.35, abs=1e-15) and len(tr) == 5 and tr.t[-1] == body.t


# ---------------------------------------------------------------------------- time line, faults, units
J2000_SCALE_T0_S = 7.0e8  # seconds since J2000 in 2022: ulp 1.2e-7 s


def test_run_keeps_time_as_start_plus_step_count_times_step():
    """At a J2000-scale start, t0 + k dt from the step count: no drift between the recorded
    and the integrated time (accumulating t += h would drift by about 1e-4 s over these 2000
    steps, 0.1 m at 1 km/s)."""
    body = RigidBody6DOF(FrameTree("E"), "E", "E", 1.0, [1, 1, 1], velocity=[1000.0, 0, 0], t0=J2000_SCALE_T0_S)
    tr = body.run(100.0, 0.05)
    assert body.t == J2000_SCALE_T0_S + 100.0
    assert np.array_equal(tr.t, J2000_SCALE_T0_S + np.arange(2001) * 0.05)
    assert body.state.position[0] == pytest.approx(100000.0, abs=UM)


def test_steps_of_one_size_count_and_a_new_size_counts_from_the_current_time():
    body = RigidBody6DOF(FrameTree("E"), "E", "E", 1.0, [1, 1, 1], velocity=[1000.0, 0, 0], t0=J2000_SCALE_T0_S)
    for _ in range(30):
        body.step(0.1)
    assert body.t == J2000_SCALE_T0_S + 30 * 0.1
    t_switch = body.t
    for _ in range(7):
        body.step(0.25)
    assert body.t == t_switch + 7 * 0.25
    assert body.state.position[0] == pytest.approx(1000.0 * (3.0 + 1.75), abs=UM)


def test_run_with_a_shortened_last_step_ends_at_t0_plus_duration():
    body = RigidBody6DOF(FrameTree("E"), "E", "E", 1.0, [1, 1, 1], velocity=[1000.0, 0, 0], t0=J2000_SCALE_T0_S)
    tr = body.run(1.03, 0.1)
    assert len(tr) == 12 and tr.t[-1] == body.t == J2000_SCALE_T0_S + 1.03
    assert np.array_equal(tr.t[:-1], J2000_SCALE_T0_S + np.arange(11) * 0.1)
    assert body.state.position[0] == pytest.approx(1030.0, abs=UM)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_switch_frames_at_a_non_finite_time_is_refused(bad):
    from rfm_server.frames.errors import InvalidDefinitionError

    body = RigidBody6DOF(earth_tree(), "ecef", "eci", 1.0, [1, 1, 1], position=[1.0, 0, 0])
    with pytest.raises(InvalidDefinitionError, match=str(bad)) as info:
        body.switch_frames(nav="eci", t=bad)
    assert info.value.field == "t" and body.nav == "ecef"


@pytest.mark.parametrize("field,args", [
    ("duration", (float("nan"), 0.05)),
    ("duration", (float("inf"), 0.05)),
    ("duration", (-1.0, 0.05)),
    ("dt", (1.0, float("nan"))),
    ("dt", (1.0, 0.0)),
    ("record_every", (1.0, 0.1, 0)),
])
def test_run_refuses_bad_durations_and_steps_naming_the_field(field, args):
    from rfm_server.frames.errors import InvalidDefinitionError

    body = RigidBody6DOF(earth_tree(), "ecef", "eci", 1.0, [1, 1, 1], position=[1.0, 0, 0])
    with pytest.raises(InvalidDefinitionError, match=field) as info:
        body.run(*args)
    assert info.value.field == field and body.t == 0.0


@pytest.mark.parametrize("which,bad", [("force", float("nan")), ("force", float("inf")), ("moment", float("nan"))])
def test_a_force_model_returning_non_finite_values_is_refused_and_the_state_kept(which, bad):
    from rfm_server.frames.errors import InvalidDefinitionError

    calls = {"n": 0}

    def forces(ctx):
        calls["n"] += 1
        v = np.array([0.0, bad, 0.0]) if calls["n"] > 4 else np.zeros(3)  # fine for one step
        return (v, np.zeros(3)) if which == "force" else (np.zeros(3), v)

    body = RigidBody6DOF(earth_tree(), "ecef", "eci", 1.0, [1, 1, 1], forces, position=[1.0, 0, 0])
    body.step(0.1)
    t_ok, y_ok = body.t, body.state.vector()
    with pytest.raises(InvalidDefinitionError, match=f"forces.{which}.*{bad}") as info:
        body.step(0.1)
    assert info.value.field == f"forces.{which}"
    assert body.t == t_ok and np.array_equal(body.state.vector(), y_ok)


def _assert_nav_inertial_relations(kin):
    """The relations NavKinematics' docstring states between its two sides."""
    R, L, T = kin.R_nav2inertial, kin.length_ratio, kin.time_ratio
    np.testing.assert_allclose(kin.position_inertial, R @ kin.position_nav * L, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(kin.velocity_inertial, R @ kin.velocity_nav * L * T, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(kin.acceleration_inertial, R @ kin.acceleration_nav * L * T**2, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(kin.angular_velocity_inertial, R @ kin.angular_velocity_nav * T, rtol=1e-12, atol=1e-16)
    np.testing.assert_allclose(kin.angular_acceleration_inertial, R @ kin.angular_acceleration_nav * T**2,
                               rtol=1e-12, atol=1e-18)


def _km_min_tree():
    tree = FrameTree("i", "m", "s")
    tree.add("n", "i", UniformMotion(position=[1000.0, 20, 0], velocity=[10.0, 0, 3], orientation=q_mat([1, 2, 3], 0.7),
                                     angular_velocity=[0, 0.002, 0.01]), "km", "min")
    tree.add("w", "n", UniformMotion(velocity=[0.5, 0, 0], angular_velocity=[0.3, 0, 0]))  # alpha_wi != 0
    return tree


def test_kinematics_sides_are_in_the_units_the_docstring_states():
    """Local tree: nav side in km and min, inertial side in m and s; scaled: nav side in the new
    units; a server reply: both sides in the reply frame's units, ratios 1."""
    tree = _km_min_tree()
    kin = frame_kinematics(tree, "w", "i", 2.0)
    assert (kin.length_ratio, kin.time_ratio) == (pytest.approx(1000.0), pytest.approx(1.0 / 60.0))
    T_m_s = tree.transform("i", "w", 2.0, order=3)
    np.testing.assert_allclose(kin.position_inertial, T_m_s.offset[0:3], rtol=1e-12)  # metres
    _assert_nav_inertial_relations(kin)
    in_m_s = kin.scaled(1000.0, 60.0)  # km -> m, min -> s
    np.testing.assert_allclose(in_m_s.position_nav * 1e-3, kin.position_nav, rtol=1e-12)
    assert in_m_s.length_ratio == pytest.approx(1.0) and in_m_s.time_ratio == pytest.approx(1.0)
    _assert_nav_inertial_relations(in_m_s)
    for where, frame in (("nav", "w"), ("inertial", "i")):
        reply = handle_kinematics_request(tree, {"v": 1, "nav": "w", "inertial": "i", "t": 2.0, "expressed_in": where})
        got = kinematics_from_reply(reply)
        assert (reply["length_unit"], reply["time_unit"]) == (tree.frame(frame).length_unit, tree.frame(frame).time_unit)
        assert (got.length_ratio, got.time_ratio) == (1.0, 1.0)
        _assert_nav_inertial_relations(got)
        side = kin.position_nav if where == "nav" else kin.position_inertial
        np.testing.assert_allclose(getattr(got, "position_" + where), side, rtol=1e-12)


def test_extrapolation_errors_name_the_sampled_frame_and_the_unit_of_its_times():
    """Sample times are in the definition frame's time unit (here minutes) while the tree's is
    the second: the message says which frame, which unit, and the tree time asked."""
    tree = FrameTree("i", "m", "s")
    tree.add("p", "i", FixedMotion([0.0, 0, 0]), time_unit="min")
    ts = np.arange(0.0, 5.5, 0.5)  # minutes
    tree.add("s", "p", SampledMotion(ts, np.stack([ts, 0 * ts, 0 * ts], 1), np.tile([1.0, 0, 0], (len(ts), 1))))
    body = RigidBody6DOF(tree, "s", "i", 1.0, [1, 1, 1], position=[0, 1, 0])
    body.run(300.0, 30.0)  # seconds: to the last sample at 5 min
    with pytest.raises(FutureExtrapolationError) as info:
        body.step(30.0)
    msg = str(info.value)
    assert "frame 's'" in msg and "'p'" in msg and "times in min" in msg, msg
    assert "5.25" in msg and "tree time 315.0 s" in msg, msg
    assert body.t == 300.0
