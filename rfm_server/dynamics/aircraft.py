"""An aircraft-like vehicle flying over a rotating Earth, on the RFM's frame-aware 6-DOF model.

Frames (added to a :class:`~rfm_server.frames.tree.FrameTree` by :func:`earth_frames`)::

    eci   Earth-centred inertial (the inertial frame), m, s
    ecef  Earth-centred Earth-fixed: uniform rotation at 7.2921159e-5 rad/s about eci's z
    ned   north-east-down, fixed to the WGS 84 ellipsoid at geodetic (lat, lon), height 0

The vehicle (:class:`~rfm_server.dynamics.RigidBody6DOF`, model units m, s, kg) integrates in
whatever navigation frame it is given (``ned`` by default) with ``eci`` as inertial frame; the
RFM supplies the centripetal and Coriolis terms of the rotating Earth. Its force model only
computes external forces and moments, through the tree and independently of the navigation
frame: gravity of the Earth with its J2 term (in ecef); thrust along body x; a linear aerodynamic model
on the velocity relative to the air (the air moves with ``ecef``: no wind) and the body rates
relative to it. Body axes: x forward, y right, z down.

With J2 and the centrifugal term the effective gravity is normal to the WGS 84 ellipsoid to
6e-6 rad and within 1.2e-5 of Somigliana's normal gravity (tested), so level flight is level.
Simplifications, all deliberate: gravity to J2 only, ISA troposphere density, linear
aerodynamics with constant thrust set at trim, no controls.

:func:`simulate` is pure (no network) and is what the vehicle simulator runs.

>>> out = simulate(lat_deg=45.0, lon_deg=7.0, altitude_m=1000.0, duration_s=2.0, dt_s=0.05)
>>> round(float(out.altitude_m[-1]))
1000
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from rfm_server.dynamics import ForceContext, RigidBody6DOF
from rfm_server.frames.motion import FixedMotion, UniformMotion
from rfm_server.frames.rotations import matrix_to_quat
from rfm_server.frames.tree import FrameTree
from rfm_server.frames.units import MU_EARTH_M3_PER_S2

__all__ = [
    "OMEGA_EARTH_RAD_S",
    "WGS84_A_M",
    "WGS84_F",
    "J2_EARTH",
    "gravity_ecef_m_s2",
    "geodetic_to_ecef_m",
    "ecef_to_geodetic",
    "AircraftParams",
    "AircraftResult",
    "earth_frames",
    "effective_gravity_ecef_m_s2",
    "air_density_kg_m3",
    "aircraft_forces",
    "trim_level_flight",
    "make_aircraft",
    "simulate",
]

#: IERS nominal mean angular velocity of the Earth, rad/s.
OMEGA_EARTH_RAD_S = 7.2921159e-5
#: WGS 84 semi-major axis (m) and flattening (NIMA TR8350.2).
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
_E2 = WGS84_F * (2.0 - WGS84_F)
#: Earth's second zonal harmonic (EGM96 / WGS 84, unnormalised), with MU_EARTH_M3_PER_S2.
J2_EARTH = 1.08262668e-3


def gravity_ecef_m_s2(r_ecef_m: np.ndarray, mu_m3_s2: float = MU_EARTH_M3_PER_S2) -> np.ndarray:
    """Gravitational acceleration (point mass + J2), ECEF axes, m/s^2; ``r_ecef_m`` shape (3,)."""
    x, y, z = float(r_ecef_m[0]), float(r_ecef_m[1]), float(r_ecef_m[2])
    r2 = x * x + y * y + z * z
    rn = math.sqrt(r2)
    k = 1.5 * J2_EARTH * WGS84_A_M**2 / r2
    zz = z * z / r2
    c = -mu_m3_s2 / (r2 * rn)
    return np.array([c * x * (1.0 - k * (5.0 * zz - 1.0)), c * y * (1.0 - k * (5.0 * zz - 1.0)), c * z * (1.0 - k * (5.0 * zz - 3.0))])


def _height_m(x: float, y: float, z: float) -> float:
    """Ellipsoidal height of one ECEF point (scalar :func:`ecef_to_geodetic`), m."""
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - _E2))
    h = 0.0
    for _ in range(5):
        N = WGS84_A_M / math.sqrt(1.0 - _E2 * math.sin(lat) ** 2)
        h = p / math.cos(lat) - N
        lat = math.atan2(z, p * (1.0 - _E2 * N / (N + h)))
    return h


def geodetic_to_ecef_m(lat_deg: float, lon_deg: float, height_m: float = 0.0) -> np.ndarray:
    """ECEF position (m) of a geodetic latitude, longitude and ellipsoidal height (WGS 84)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    N = WGS84_A_M / math.sqrt(1.0 - _E2 * math.sin(lat) ** 2)
    return np.array(
        [(N + height_m) * math.cos(lat) * math.cos(lon), (N + height_m) * math.cos(lat) * math.sin(lon), (N * (1.0 - _E2) + height_m) * math.sin(lat)]
    )


def ecef_to_geodetic(r_ecef_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lat_deg, lon_deg, height_m) of ECEF positions, shape (..., 3) (fixed-point, away from the poles)."""
    r = np.asarray(r_ecef_m, dtype=np.float64)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - _E2))
    h = np.zeros_like(p)
    for _ in range(8):
        N = WGS84_A_M / np.sqrt(1.0 - _E2 * np.sin(lat) ** 2)
        h = p / np.cos(lat) - N
        lat = np.arctan2(z, p * (1.0 - _E2 * N / (N + h)))
    return np.degrees(lat), np.degrees(np.arctan2(y, x)), h


@dataclass(frozen=True)
class AircraftParams:
    """Mass, inertia and linear aerodynamic coefficients of a light-aircraft-like vehicle.

    Angles in rad, rates non-dimensional (``p b / 2V``, ``q c / 2V``, ``r b / 2V``).
    """

    mass_kg: float = 1100.0
    inertia_kg_m2: tuple[float, float, float] = (1300.0, 1800.0, 2700.0)  # Ixx, Iyy, Izz
    wing_area_m2: float = 16.2
    span_m: float = 11.0
    chord_m: float = 1.5
    cl0: float = 0.3
    cl_alpha: float = 5.0
    cd0: float = 0.03
    k_induced: float = 0.05
    cy_beta: float = -0.4
    cm_alpha: float = -1.0
    cm_q: float = -12.0
    cl_beta: float = -0.1
    cl_p: float = -0.5
    cn_beta: float = 0.1
    cn_r: float = -0.15


def air_density_kg_m3(altitude_m: float) -> float:
    """ISA troposphere density (valid below 11 km), kg/m^3."""
    return 1.225 * (1.0 - 2.25577e-5 * altitude_m) ** 4.2559


def earth_frames(
    lat_deg: float,
    lon_deg: float,
    tree: FrameTree | None = None,
    eci: str = "eci",
    ecef: str = "ecef",
    ned: str = "ned",
) -> FrameTree:
    """Add ``ecef`` (rotating about ``eci``'s z) and ``ned`` (fixed to the WGS 84 ellipsoid at
    geodetic latitude/longitude, height 0, axes north, east, down along the ellipsoid normal) to
    ``tree`` (a new tree rooted at ``eci``, m and s, when ``None``). Frames already present are
    kept."""
    if tree is None:
        tree = FrameTree(eci, "m", "s")
    if ecef not in tree:
        tree.add(ecef, eci, UniformMotion(angular_velocity=[0.0, 0.0, OMEGA_EARTH_RAD_S]))
    if ned not in tree:
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        cl, sl, co, so = math.cos(lat), math.sin(lat), math.cos(lon), math.sin(lon)
        north = np.array([-sl * co, -sl * so, cl])
        east = np.array([-so, co, 0.0])
        down = np.array([-cl * co, -cl * so, -sl])
        R_ned2ecef = np.column_stack([north, east, down])
        tree.add(ned, ecef, FixedMotion(geodetic_to_ecef_m(lat_deg, lon_deg), matrix_to_quat(R_ned2ecef)))
    return tree


def _aero(params: AircraftParams, v_air_body: np.ndarray, omega_air_body: np.ndarray, rho: float, cm0: float):
    """Aerodynamic force and moment, body axes, from air-relative velocity and body rates."""
    u, v, w = v_air_body
    V = math.sqrt(u * u + v * v + w * w)
    if V < 1e-6:
        return np.zeros(3), np.zeros(3)
    alpha = math.atan2(w, u)
    beta = math.asin(max(-1.0, min(1.0, v / V)))
    qbar_s = 0.5 * rho * V * V * params.wing_area_m2
    CL = params.cl0 + params.cl_alpha * alpha
    CD = params.cd0 + params.k_induced * CL * CL
    CY = params.cy_beta * beta
    ca, sa = math.cos(alpha), math.sin(alpha)
    F = qbar_s * np.array([-CD * ca + CL * sa, CY, -CD * sa - CL * ca])
    p, q, r = omega_air_body
    b, c = params.span_m, params.chord_m
    M = qbar_s * np.array(
        [
            b * (params.cl_beta * beta + params.cl_p * p * b / (2 * V)),
            c * (cm0 + params.cm_alpha * alpha + params.cm_q * q * c / (2 * V)),
            b * (params.cn_beta * beta + params.cn_r * r * b / (2 * V)),
        ]
    )
    return F, M


def aircraft_forces(
    params: AircraftParams, thrust_n: float, cm0: float, ecef: str = "ecef"
) -> Callable[[ForceContext], tuple[np.ndarray, np.ndarray]]:
    """Force model: gravity (point mass + J2, in ``ecef``), thrust along body x, aerodynamics
    on the velocity and rates relative to ``ecef`` (the air). Independent of the navigation frame."""

    def forces(ctx: ForceContext) -> tuple[np.ndarray, np.ndarray]:
        r = ctx.position_in(ecef)
        g = gravity_ecef_m_s2(r)
        v_air = ctx.to_body(ctx.velocity_in(ecef), ecef)
        w_air = ctx.angular_velocity_relative_to(ecef)
        height_m = _height_m(float(r[0]), float(r[1]), float(r[2]))
        Fa, Ma = _aero(params, v_air, w_air, air_density_kg_m3(height_m), cm0)
        F = ctx.to_body(ctx.mass * g, ecef) + Fa
        F[0] += thrust_n
        return F, Ma

    return forces


def effective_gravity_ecef_m_s2(r_ecef_m: np.ndarray) -> np.ndarray:
    """Gravity plus the centrifugal acceleration of the Earth's rotation, ECEF axes, m/s^2."""
    r = np.asarray(r_ecef_m, dtype=np.float64)
    return gravity_ecef_m_s2(r) + OMEGA_EARTH_RAD_S**2 * np.array([r[0], r[1], 0.0])


def trim_level_flight(params: AircraftParams, airspeed_m_s: float, altitude_m: float, lat_deg: float) -> tuple[float, float, float]:
    """(alpha_rad, thrust_n, cm0) for steady level flight: lift + thrust sin(alpha) balances the
    effective weight (:func:`effective_gravity_ecef_m_s2`), thrust cos(alpha) the drag, and
    ``cm0`` zeroes the pitching moment at that alpha."""
    g_eff = float(np.linalg.norm(effective_gravity_ecef_m_s2(geodetic_to_ecef_m(lat_deg, 0.0, altitude_m))))
    W = params.mass_kg * g_eff
    qbar_s = 0.5 * air_density_kg_m3(altitude_m) * airspeed_m_s**2 * params.wing_area_m2
    T = 0.0
    alpha = 0.0
    for _ in range(50):
        CL = (W - T * math.sin(alpha)) / qbar_s
        alpha = (CL - params.cl0) / params.cl_alpha
        D = qbar_s * (params.cd0 + params.k_induced * CL * CL)
        T = D / math.cos(alpha)
    return alpha, T, -params.cm_alpha * alpha


def make_aircraft(
    tree: FrameTree,
    airspeed_m_s: float = 60.0,
    altitude_m: float = 1000.0,
    heading_deg: float = 0.0,
    lat_deg: float = 45.0,
    params: AircraftParams = AircraftParams(),
    nav: str = "ned",
    inertial: str = "eci",
    ned: str = "ned",
    ecef: str = "ecef",
    t0_s: float = 0.0,
) -> RigidBody6DOF:
    """A trimmed aircraft at ``altitude_m`` above ``ned``'s origin, flying ``heading_deg`` (from
    north, clockwise) at ``airspeed_m_s`` relative to the air, wings level, not rotating
    relative to the Earth; then switched to ``nav`` / ``inertial``."""
    alpha, thrust, cm0 = trim_level_flight(params, airspeed_m_s, altitude_m, lat_deg)
    psi = math.radians(heading_deg)
    cp, sp, ca, sa = math.cos(psi), math.sin(psi), math.cos(alpha), math.sin(alpha)
    Rz = np.array([[cp, -sp, 0.0], [sp, cp, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[ca, 0.0, sa], [0.0, 1.0, 0.0], [-sa, 0.0, ca]])
    R_body2ned = Rz @ Ry  # pitch = alpha: flight path level
    body = RigidBody6DOF(
        tree,
        ned,
        inertial,
        params.mass_kg,
        params.inertia_kg_m2,
        aircraft_forces(params, thrust, cm0, ecef),
        position=[0.0, 0.0, -altitude_m],
        velocity=[airspeed_m_s * cp, airspeed_m_s * sp, 0.0],
        q_body2nav=matrix_to_quat(R_body2ned),
        t0=t0_s,
    )
    if nav != ned:
        body.switch_frames(nav=nav)
    return body


@dataclass
class AircraftResult:
    """Recorded flight. ``t_s`` (N,); ``position_ned_m``, ``velocity_ned_m_s`` (N, 3) relative to
    the ``ned`` frame of the start point; ``q_body2ned`` (N, 4); ``position_ecef_m`` (N, 3);
    ``lat_deg``, ``lon_deg`` (geodetic), ``altitude_m`` above the ellipsoid, ``airspeed_m_s``
    (N,); ``nav`` the navigation frame of each row; ``body`` the model at the end."""

    t_s: np.ndarray
    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    q_body2ned: np.ndarray
    position_ecef_m: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    altitude_m: np.ndarray
    airspeed_m_s: np.ndarray
    nav: list[str] = field(default_factory=list)
    body: Any = None


def simulate(
    lat_deg: float = 45.0,
    lon_deg: float = 0.0,
    altitude_m: float = 1000.0,
    airspeed_m_s: float = 60.0,
    heading_deg: float = 0.0,
    duration_s: float = 30.0,
    dt_s: float = 0.05,
    nav: str = "ned",
    inertial: str = "eci",
    switch_to: tuple[float, str | None, str | None] | None = None,
    params: AircraftParams = AircraftParams(),
    tree: FrameTree | None = None,
    record_every: int = 1,
    on_step: Callable[[RigidBody6DOF], None] | None = None,
) -> AircraftResult:
    """Fly a trimmed aircraft over the rotating Earth and record its flight.

    ``nav`` / ``inertial``: frames to integrate in (any frames of the tree: ``ned``, ``ecef``,
    ``eci``; ``inertial="ecef"`` neglects the Earth's rotation, a lower-fidelity choice).
    ``switch_to=(t_s, new_nav, new_inertial)`` switches frames mid-flight (``None`` keeps one).
    ``tree``: a tree to add the Earth frames to (for instance a local mirror of the RFM's);
    a new one is built when ``None``. Pure: no network, no clock.
    """
    tree = earth_frames(lat_deg, lon_deg, tree)
    body = make_aircraft(tree, airspeed_m_s, altitude_m, heading_deg, lat_deg, params, nav, inertial)
    rows: list[tuple] = []

    def record(b: RigidBody6DOF) -> None:
        s_ned = b.state_in("ned") if b.nav != "ned" else b.state
        s_ecef = b.state_in("ecef") if b.nav != "ecef" else b.state
        rows.append((b.t, s_ned.position, s_ned.velocity, s_ned.q_body2nav, s_ecef.position, b.nav))

    record(body)
    steps = 0
    switched = switch_to is None

    def step_hook(b: RigidBody6DOF) -> None:
        nonlocal steps, switched
        steps += 1
        if not switched and b.t >= switch_to[0] - 0.5 * dt_s:  # type: ignore[index]
            b.switch_frames(nav=switch_to[1], inertial=switch_to[2])  # type: ignore[index]
            switched = True
        if steps % record_every == 0:
            record(b)
        if on_step is not None:
            on_step(b)

    body.run(duration_s, dt_s, on_step=step_hook)
    if rows[-1][0] != body.t:
        record(body)
    t = np.array([r[0] for r in rows])
    ecef_p = np.array([r[4] for r in rows])
    lat, lon, height = ecef_to_geodetic(ecef_p)
    vel = np.array([r[2] for r in rows])
    return AircraftResult(
        t_s=t,
        position_ned_m=np.array([r[1] for r in rows]),
        velocity_ned_m_s=vel,
        q_body2ned=np.array([r[3] for r in rows]),
        position_ecef_m=ecef_p,
        lat_deg=lat,
        lon_deg=lon,
        altitude_m=height,
        airspeed_m_s=np.linalg.norm(vel, axis=1),
        nav=[r[5] for r in rows],
        body=body,
    )
