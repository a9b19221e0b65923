"""Aircraft over a rotating Earth (rfm_server/dynamics/aircraft.py): one force model, any navigation frame."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rfm_server.dynamics.aircraft import (
    OMEGA_EARTH_RAD_S,
    WGS84_A_M,
    ecef_to_geodetic,
    effective_gravity_ecef_m_s2,
    geodetic_to_ecef_m,
    AircraftParams,
    earth_frames,
    simulate,
    trim_level_flight,
)
from rfm_server.dynamics import frame_kinematics
from rfm_server.frames.errors import UnknownFrameError

FLIGHT = dict(lat_deg=45.0, lon_deg=10.0, altitude_m=1500.0, airspeed_m_s=60.0, heading_deg=90.0, duration_s=30.0, dt_s=0.05)


@pytest.fixture(scope="module")
def reference():
    return simulate(**FLIGHT)


def test_trimmed_level_flight_stays_level_and_on_speed(reference):
    out = reference
    assert out.t_s[-1] == pytest.approx(30.0)
    assert np.max(np.abs(out.altitude_m - 1500.0)) < 3.0  # m, phugoid of a trim on a round Earth
    assert np.max(np.abs(out.airspeed_m_s - 60.0)) < 0.2
    east = out.position_ned_m[-1, 1]
    assert east == pytest.approx(60.0 * 30.0, rel=2e-3)  # flew east
    assert out.lon_deg[-1] > 10.0 and out.lat_deg[-1] == pytest.approx(45.0, abs=1e-3)
    # the trim balances the forces: alpha of a light aircraft, thrust a fraction of the weight
    alpha, thrust, _ = trim_level_flight(AircraftParams(), 60.0, 1500.0, 45.0)
    assert 0.0 < alpha < math.radians(8.0) and 0.02 < thrust / (1100.0 * 9.8) < 0.2


@pytest.mark.parametrize("nav", ["ecef", "eci"])
def test_same_flight_integrated_in_any_navigation_frame(reference, nav):
    """Integrated relative to ECEF (rotating) or ECI (then the aircraft carries the Earth's
    rotation in its own velocity: 330 m/s at 45 deg), the flight, seen in NED, is the NED one."""
    out = simulate(**dict(FLIGHT, nav=nav))
    assert set(out.nav) == {nav}
    d = np.max(np.linalg.norm(out.position_ned_m - reference.position_ned_m, axis=1))
    assert d < 1e-6  # m, over 1.8 km: truncation (~1e-9) and round-off of 6.4e6 m ECEF coordinates
    dq = np.minimum(
        np.linalg.norm(out.q_body2ned - reference.q_body2ned, axis=1),
        np.linalg.norm(out.q_body2ned + reference.q_body2ned, axis=1),
    )
    assert np.max(dq) < 1e-9


def test_frame_switch_mid_flight_changes_nothing(reference):
    out = simulate(**dict(FLIGHT, switch_to=(15.0, "eci", None)))
    assert out.nav[0] == "ned" and out.nav[-1] == "eci"
    assert np.max(np.linalg.norm(out.position_ned_m - reference.position_ned_m, axis=1)) < 1e-6
    assert np.max(np.abs(out.airspeed_m_s - reference.airspeed_m_s)) < 1e-9


def test_neglecting_the_earth_rotation_is_a_fidelity_choice_of_the_inertial_frame(reference):
    """inertial='ecef' drops the Coriolis and centrifugal terms without touching the equations.
    The flights then differ by the order of those accelerations over 30 s:
    Omega V t^2 ~ 4 m (Coriolis) and Omega^2 R t^2 / 2 ~ 15 m (centrifugal)."""
    out = simulate(**dict(FLIGHT, inertial="ecef"))
    d = np.linalg.norm(out.position_ned_m[-1] - reference.position_ned_m[-1])
    t = 30.0
    scale = OMEGA_EARTH_RAD_S * 60.0 * t**2 + 0.5 * OMEGA_EARTH_RAD_S**2 * WGS84_A_M * t**2
    assert 0.05 * scale < d < 3.0 * scale


def test_integration_error_is_truncation(reference):
    fine = simulate(**dict(FLIGHT, dt_s=0.025, record_every=2))
    assert fine.t_s.shape == reference.t_s.shape
    assert np.max(np.linalg.norm(fine.position_ned_m - reference.position_ned_m, axis=1)) < 1e-6


def test_earth_frames_kinematics():
    tree = earth_frames(45.0, 0.0)
    kin = frame_kinematics(tree, "ned", "eci", 0.0)
    # omega in NED at geodetic latitude 45: (Omega cos lat, 0, -Omega sin lat)
    c = OMEGA_EARTH_RAD_S * math.cos(math.radians(45.0))
    assert np.allclose(kin.angular_velocity_nav, [c, 0.0, -c], atol=1e-18)
    r0 = geodetic_to_ecef_m(45.0, 0.0)
    assert np.linalg.norm(kin.position_nav) == pytest.approx(np.linalg.norm(r0), rel=1e-15)
    # the surface point's centripetal acceleration, Omega^2 times its distance to the axis
    assert np.linalg.norm(kin.acceleration_nav) == pytest.approx(OMEGA_EARTH_RAD_S**2 * r0[0], rel=1e-12)


@pytest.mark.parametrize("lat_deg", [0.0, 30.0, 45.0, 60.0, 89.0])
def test_effective_gravity_is_wgs84_normal_gravity(lat_deg):
    """Outside authority: WGS 84 normal gravity on the ellipsoid, Somigliana's closed form
    (NIMA TR8350.2, 3rd ed., eq. 4-1: gamma_e = 9.7803253359 m/s^2, k = 0.00193185265241).
    J2 gravity plus the centrifugal term matches it to 1.5e-5 relative (the rest is J4 and
    higher, O(f^2)), and the plumb line is the ellipsoid normal (NED 'down') to 1e-5 rad."""
    e2 = 6.69437999014e-3
    s2 = math.sin(math.radians(lat_deg)) ** 2
    gamma = 9.7803253359 * (1 + 0.00193185265241 * s2) / math.sqrt(1 - e2 * s2)
    g = effective_gravity_ecef_m_s2(geodetic_to_ecef_m(lat_deg, 20.0))
    assert np.linalg.norm(g) == pytest.approx(gamma, rel=1.5e-5)
    tree = earth_frames(lat_deg, 20.0)
    R_ned2ecef = tree.transform("ecef", "ned", 0.0, order=1).rotation
    down = R_ned2ecef[:, 2]
    assert math.acos(min(1.0, float(g @ down) / np.linalg.norm(g))) < 1e-5


def test_geodetic_round_trip():
    for lat, lon, h in [(45.0, 10.0, 1500.0), (-33.9, 151.2, 10.0), (0.0, -75.0, 11000.0), (80.0, 0.0, 0.0)]:
        la, lo, hh = ecef_to_geodetic(geodetic_to_ecef_m(lat, lon, h))
        assert (la, lo) == (pytest.approx(lat, abs=1e-10), pytest.approx(lon, abs=1e-10))
        assert hh == pytest.approx(h, abs=1e-6)


def test_unknown_navigation_frame_is_refused():
    with pytest.raises(UnknownFrameError):
        simulate(**dict(FLIGHT, nav="moon", duration_s=1.0))


@pytest.mark.parametrize("lat_deg, side", [(45.0, +1.0), (-45.0, -1.0)])
def test_coriolis_deflects_the_flight_to_the_right_in_the_north_and_left_in_the_south(lat_deg, side):
    """Heading north, the Coriolis acceleration 2 Omega V sin(lat) pushes the aircraft east in
    the northern hemisphere and west in the southern. Free of other forces it would drift
    Omega V sin|lat| t^2; the aircraft's side force on the resulting sideslip resists part of it."""
    out = simulate(**dict(FLIGHT, lat_deg=lat_deg, heading_deg=0.0))
    drift_east = out.position_ned_m[-1, 1]
    free = OMEGA_EARTH_RAD_S * 60.0 * math.sin(math.radians(abs(lat_deg))) * 30.0**2
    assert 0.2 * free < side * drift_east < 1.2 * free
    assert out.position_ned_m[-1, 0] == pytest.approx(60.0 * 30.0, rel=2e-3)


class _ListOnlyClient:
    """The one request AircraftVehicle makes before set-up: the tree's time unit."""

    def __init__(self, time_unit):
        self.time_unit = time_unit

    def request(self, kind, body):
        assert kind == "list"
        return {"time_unit": self.time_unit}


@pytest.mark.parametrize("tree_time_unit", ["s", "min"])
def test_aircraft_vehicle_steps_on_t0_plus_n_dt_in_tree_time(tree_time_unit):
    """The vehicle's model time is t0 + n dt from its step count, in the tree's time unit,
    at a J2000-scale start (where accumulating t += h would drift by about 1e-4 s over 2000 steps)."""
    from types import SimpleNamespace

    from clients.programs.vehicle import AircraftVehicle
    from rfm_server.dynamics import RigidBody6DOF
    from rfm_server.frames.tree import FrameTree

    t0 = 7.0e8 if tree_time_unit == "s" else 7.0e8 / 60.0
    args = SimpleNamespace(name="plane", preset="aircraft", t0=t0, dt=0.05, duration=100.0)
    veh = AircraftVehicle(args, _ListOnlyClient(tree_time_unit), log=lambda *a: None)
    veh.dt_tree = veh.dt * veh.k_tree  # what setup() computes, without a server
    veh.model = RigidBody6DOF(FrameTree("E", "m", tree_time_unit), "E", "E", 1.0, [1, 1, 1],
                              velocity=[1000.0, 0, 0], t0=t0)
    veh.advance(veh.n_total)
    assert veh.n == veh.n_total == 2000
    assert veh.model.t == veh.t_tree(2000) == t0 + 2000 * veh.dt_tree
    assert veh.t_nav(2000) == pytest.approx(7.0e8 + 100.0, abs=1e-6)  # seconds
    assert veh.model.state.position[0] == pytest.approx(100000.0, abs=1e-6)
