"""Float64 two-body (Kepler) motion: Kepler's equation, elements <-> state, propagation.

All functions work in any consistent unit system (e.g. canonical DU, TU with ``mu = 1``
DU^3/TU^2, or metres and seconds with ``mu`` in m^3/s^2); the unit of the results is the
unit of the inputs. Everything is float64 and vectorised over leading dimensions:
scalars broadcast against arrays, state vectors have shape ``(..., 3)``.

Only elliptic orbits (``0 <= e < 1``) are supported; parabolic and hyperbolic inputs are
refused with :class:`~rfm_server.frames.errors.InvalidDefinitionError` (a ``ValueError``)
naming the offending value and, in ``field``, the argument.

Angles are in radians. Orbital elements:

``a``     semi-major axis (length unit)
``e``     eccentricity (1)
``i``     inclination (rad)
``raan``  right ascension of the ascending node (rad)
``argp``  argument of periapsis (rad)
``M``     mean anomaly (rad)
"""

from __future__ import annotations

import math

import numpy as np

from rfm_server.frames import errors

__all__ = [
    "solve_kepler",
    "elements_to_state",
    "state_to_elements",
    "propagate",
    "acceleration",
    "period",
    "solve_kepler_scalar",
    "perifocal_rotation_scalar",
    "elements_to_state_scalar",
    "mean_motion_checked",
]

_TWO_PI = 2.0 * np.pi


def _check_e(e: np.ndarray) -> None:
    bad = ~(np.isfinite(e) & (e >= 0.0) & (e < 1.0))
    if np.any(bad):
        val = np.asarray(e)[bad].ravel()[0] if np.ndim(e) else float(e)
        raise errors.InvalidDefinitionError(f"eccentricity must satisfy 0 <= e < 1 (elliptic orbit), got e = {val!r}", "e")


def solve_kepler(M, e):
    """Solve Kepler's equation ``E - e sin E = M`` for the eccentric anomaly.

    Parameters
    ----------
    M : array_like, shape (...)
        Mean anomaly (rad), any real value.
    e : array_like, shape (...)
        Eccentricity, ``0 <= e < 1`` (broadcast against ``M``).

    Returns
    -------
    E : ndarray, shape broadcast(M, e)
        Eccentric anomaly (rad), on the same revolution as ``M`` (``E - M`` is in
        ``[-e, e]``), accurate to full float64 precision.

    Raises
    ------
    InvalidDefinitionError
        If any ``e`` is outside ``[0, 1)`` or NaN, or any ``M`` is not finite.
    """
    M = np.asarray(M, dtype=np.float64)
    e = np.asarray(e, dtype=np.float64)
    _check_e(e)
    if not np.all(np.isfinite(M)):
        bad = M[~np.isfinite(M)].ravel()[0] if M.ndim else float(M)
        raise errors.InvalidDefinitionError(f"mean anomaly must be finite, got M = {bad!r}", "M")
    M, e = np.broadcast_arrays(M, e)
    # reduce M to [-pi, pi) for the iteration, add the revolutions back at the end
    n_rev = np.floor((M + np.pi) / _TWO_PI)
    Mr = M - n_rev * _TWO_PI
    # starting guess (Danby): E0 = M + 0.85 e sign(sin M)
    E = Mr + 0.85 * e * np.sign(np.sin(Mr))
    for _ in range(50):
        s = np.sin(E)
        c = np.cos(E)
        f = E - e * s - Mr
        f1 = 1.0 - e * c
        f2 = e * s
        # Halley step
        dE = -f / (f1 - 0.5 * f * f2 / f1)
        E = E + dE
        if np.all(np.abs(dE) <= 4e-16 * np.maximum(1.0, np.abs(E))):
            break
    # one final Newton polish
    E = E - (E - e * np.sin(E) - Mr) / (1.0 - e * np.cos(E))
    return E + n_rev * _TWO_PI


def solve_kepler_scalar(M: float, e: float) -> float:
    """:func:`solve_kepler` for one float ``M`` and one ``e`` (no checks: the caller has
    validated ``0 <= e < 1`` and a finite ``M``), in ``math`` floats.

    The same arithmetic as the vectorised solver, operation by operation (Danby start, Halley
    steps to the same stopping rule, one Newton polish), for the motion models' per-lookup
    evaluation where numpy's per-call overhead dominates (about 2 us instead of 40 us).
    """
    sin, cos = _sin, _cos
    n_rev = math.floor((M + math.pi) / _TWO_PI)
    Mr = M - n_rev * _TWO_PI
    sM = sin(Mr)
    E = Mr + 0.85 * e * (1.0 if sM > 0.0 else (-1.0 if sM < 0.0 else 0.0))
    for _ in range(50):
        s = sin(E)
        f = E - e * s - Mr
        f1 = 1.0 - e * cos(E)
        dE = -f / (f1 - 0.5 * f * (e * s) / f1)
        E = E + dE
        aE = abs(E)
        if abs(dE) <= 4e-16 * (aE if aE > 1.0 else 1.0):  # = max(1.0, |E|)
            break
    E = E - (E - e * sin(E) - Mr) / (1.0 - e * cos(E))
    return E + n_rev * _TWO_PI


_sin, _cos = math.sin, math.cos


def perifocal_rotation_scalar(i: float, raan: float, argp: float) -> tuple[float, ...]:
    """The first two columns of :func:`_rotation` (perifocal x and y axes in inertial axes) as
    six floats ``(R00, R10, R20, R01, R11, R21)``: all :func:`elements_to_state_scalar` needs."""
    cO, sO = math.cos(raan), math.sin(raan)
    ci, si = math.cos(i), math.sin(i)
    cw, sw = math.cos(argp), math.sin(argp)
    return (
        cO * cw - sO * sw * ci,
        sO * cw + cO * sw * ci,
        sw * si,
        -cO * sw - sO * cw * ci,
        -sO * sw + cO * cw * ci,
        cw * si,
    )


def elements_to_state_scalar(a: float, e: float, M: float, mu: float, rot: tuple[float, ...]):
    """:func:`elements_to_state` for one set of elements, in ``math`` floats (no checks).

    ``rot`` is :func:`perifocal_rotation_scalar` ``(i, raan, argp)`` (constant for a given
    orbit, so callers compute it once). Returns ``(x, y, z, vx, vy, vz)``. Same arithmetic as
    the vectorised function; ``tests/test_kepler.py`` compares the two over random elements.
    """
    x, y, vx, vy = _perifocal_state(a, e, solve_kepler_scalar(M, e), mu, math)
    r00, r10, r20, r01, r11, r21 = rot
    return (
        r00 * x + r01 * y,
        r10 * x + r11 * y,
        r20 * x + r21 * y,
        r00 * vx + r01 * vy,
        r10 * vx + r11 * vy,
        r20 * vx + r21 * vy,
    )


def _perifocal_state(a, e, E, mu, xp):
    """Position ``(x, y)`` and velocity ``(vx, vy)`` in the perifocal plane at eccentric anomaly
    ``E``, with ``xp`` the math module (floats) or numpy (arrays): one arithmetic for both."""
    cE, sE = xp.cos(E), xp.sin(E)
    b_fac = xp.sqrt((1.0 - e) * (1.0 + e))
    x = a * (cE - e)
    y = a * b_fac * sE
    rn = a * (1.0 - e * cE)
    vfac = xp.sqrt(mu * a) / rn
    return x, y, -vfac * sE, vfac * b_fac * cE


def mean_motion_checked(mu: float, a: float, e: float, field: str = "a") -> float:
    """Mean motion ``sqrt(mu / a^3)`` (rad per time unit) of an elliptic orbit whose every state
    is representable in float64, else an error naming the elements.

    Parameters
    ----------
    mu : float
        Gravitational parameter (length^3 / time^2), > 0.
    a : float
        Semi-major axis (length), > 0.
    e : float
        Eccentricity, in [0, 1).
    field : str
        Name of the semi-major axis in the caller's message, carried by the error.

    Returns
    -------
    float
        The mean motion.

    Raises
    ------
    InvalidDefinitionError
        When the mean motion, the cube of the apoapsis or periapsis radius (the acceleration's
        denominator), the periapsis speed or the periapsis acceleration overflows or underflows
        to zero (e.g. ``a = 1e200`` or ``a = 1e-110`` with ``mu = 1``).
    """
    r_p, r_a = a * (1.0 - e), a * (1.0 + e)
    try:
        extremes = (
            math.sqrt(mu / a**3),
            (r_a * r_a) ** 1.5,
            (r_p * r_p) ** 1.5,
            math.sqrt(mu * a) / r_p,
            mu / (r_p * r_p),
        )
    except (OverflowError, ZeroDivisionError):
        extremes = (math.inf,)
    if not all(0.0 < x < math.inf for x in extremes):
        raise errors.InvalidDefinitionError(
            f"elements a = {a!r}, e = {e!r} with mu = {mu!r} give an orbit beyond float64 (its mean motion, "
            "radius cubed, speed or acceleration overflows or is zero); use other units",
            field,
        )
    return extremes[0]


def _rotation(i, raan, argp):
    """Perifocal -> inertial rotation matrix, shape (..., 3, 3)."""
    cO, sO = np.cos(raan), np.sin(raan)
    ci, si = np.cos(i), np.sin(i)
    cw, sw = np.cos(argp), np.sin(argp)
    R = np.empty(np.broadcast(i, raan, argp).shape + (3, 3))
    R[..., 0, 0] = cO * cw - sO * sw * ci
    R[..., 0, 1] = -cO * sw - sO * cw * ci
    R[..., 0, 2] = sO * si
    R[..., 1, 0] = sO * cw + cO * sw * ci
    R[..., 1, 1] = -sO * sw + cO * cw * ci
    R[..., 1, 2] = -cO * si
    R[..., 2, 0] = sw * si
    R[..., 2, 1] = cw * si
    R[..., 2, 2] = ci
    return R


def elements_to_state(a, e, i, raan, argp, M, mu):
    """Position and velocity from classical orbital elements.

    Parameters
    ----------
    a, e, i, raan, argp, M : array_like, shape (...)
        Elements (see module docstring); broadcast together.
    mu : float or array_like
        Gravitational parameter (length^3 / time^2).

    Returns
    -------
    r : ndarray, shape (..., 3)
        Position (length unit).
    v : ndarray, shape (..., 3)
        Velocity (length unit / time unit).
    """
    a, e, i, raan, argp, M, mu = (np.asarray(x, dtype=np.float64) for x in (a, e, i, raan, argp, M, mu))
    _check_e(e)
    if np.any(~(a > 0.0)):
        raise errors.InvalidDefinitionError(f"semi-major axis must be positive for an elliptic orbit, got a = {a!r}", "a")
    x, y, vx, vy = _perifocal_state(a, e, solve_kepler(M, e), mu, np)
    R = _rotation(i, raan, argp)
    shape = np.broadcast(x, R[..., 0, 0]).shape
    r = np.empty(shape + (3,))
    v = np.empty(shape + (3,))
    for k in range(3):
        r[..., k] = R[..., k, 0] * x + R[..., k, 1] * y
        v[..., k] = R[..., k, 0] * vx + R[..., k, 1] * vy
    return r, v


def _elliptic(r, v, mu, field: str):
    """``(r, v, |r|, |v|^2, a)`` of states (float64 arrays) on elliptic orbits; refuses the
    others (specific energy >= 0), naming the velocity argument ``field``."""
    r = np.asarray(r, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    rn = np.linalg.norm(r, axis=-1)
    v2 = np.sum(v * v, axis=-1)
    energy = 0.5 * v2 - mu / rn
    if np.any(~(energy < 0.0)):
        raise errors.InvalidDefinitionError(
            f"state is not on an elliptic orbit: specific energy {energy!r} must be < 0", field
        )
    return r, v, rn, v2, -mu / (2.0 * energy)


def state_to_elements(r, v, mu):
    """Classical orbital elements from position and velocity (elliptic orbits only).

    Parameters
    ----------
    r, v : array_like, shape (..., 3)
        Position and velocity.
    mu : float
        Gravitational parameter.

    Returns
    -------
    dict with keys ``a, e, i, raan, argp, M``, each an ndarray of shape (...).
    For equatorial orbits (``i = 0`` or ``pi``) ``raan`` is set to 0 and ``argp`` is the
    longitude of periapsis; for circular orbits ``argp`` is 0 and ``M`` is the argument
    of latitude (true longitude when also equatorial).

    Raises
    ------
    InvalidDefinitionError
        If the state is not on an elliptic orbit (energy >= 0).
    """
    mu = np.asarray(mu, dtype=np.float64)
    r, v, rn, v2, a = _elliptic(r, v, mu, "v")
    h = np.cross(r, v)
    hn = np.linalg.norm(h, axis=-1)
    rv = np.sum(r * v, axis=-1)
    e_vec = (v2 - mu / rn)[..., None] * r - rv[..., None] * v
    e_vec = e_vec / mu[..., None] if mu.ndim else e_vec / mu
    e = np.linalg.norm(e_vec, axis=-1)
    i = np.arccos(np.clip(h[..., 2] / hn, -1.0, 1.0))
    node = np.stack([-h[..., 1], h[..., 0], np.zeros_like(hn)], axis=-1)
    nn = np.linalg.norm(node, axis=-1)
    eps = 1e-11
    equatorial = nn <= eps * hn
    circular = e <= 1e-11
    raan = np.where(equatorial, 0.0, np.arctan2(node[..., 1], node[..., 0]))
    # in-plane basis: P along the node line (or x axis if equatorial), Q = h_hat x P
    h_hat = h / hn[..., None]
    x_axis = np.zeros_like(r)
    x_axis[..., 0] = 1.0
    P = np.where(equatorial[..., None], x_axis, node / np.where(nn > 0, nn, 1.0)[..., None])
    Q = np.cross(h_hat, P)
    # argument of periapsis measured from P in the orbital plane
    argp = np.where(circular, 0.0, np.arctan2(np.sum(e_vec * Q, -1), np.sum(e_vec * P, -1)))
    # eccentric anomaly from e cos E = 1 - r/a, e sin E = r.v / sqrt(mu a)
    ecosE = 1.0 - rn / a
    esinE = rv / np.sqrt(mu * a)
    E = np.arctan2(esinE, ecosE)
    M_ell = E - esinE
    # circular: argument of latitude
    u = np.arctan2(np.sum(r * Q, -1), np.sum(r * P, -1))
    M = np.where(circular, u, M_ell)
    # mod 2 pi for i in [0, pi]; equatorial retrograde orbits measure argp backwards
    argp = np.where(equatorial & (h[..., 2] < 0), -argp, argp)
    return dict(
        a=a,
        e=e,
        i=i,
        raan=np.mod(raan, _TWO_PI),
        argp=np.mod(argp, _TWO_PI),
        M=np.mod(M, _TWO_PI),
    )


def propagate(r0, v0, dt, mu):
    """Two-body propagation of an elliptic state by ``dt`` (Lagrange f and g functions).

    Uses the eccentric-anomaly form of Kepler's equation for the change ``dE`` over the
    interval, so the result does not depend on the orientation of the orbit and stays
    accurate (about 1e-14 relative) over many periods.

    Parameters
    ----------
    r0, v0 : array_like, shape (..., 3)
        Initial position and velocity.
    dt : float or array_like, shape (...)
        Time interval (time unit; may be negative).
    mu : float
        Gravitational parameter.

    Returns
    -------
    r, v : ndarray, shape (..., 3)
        State after ``dt``.
    """
    dt = np.asarray(dt, dtype=np.float64)
    mu = float(mu)
    r0, v0, r0n, _, a = _elliptic(r0, v0, mu, "v0")
    n = np.sqrt(mu / a**3)
    rv = np.sum(r0 * v0, axis=-1)
    sqmua = np.sqrt(mu * a)
    ecosE0 = 1.0 - r0n / a
    esinE0 = rv / sqmua
    e = np.hypot(ecosE0, esinE0)
    _check_e(e)
    # Kepler equation in the increment x = dE:
    #   x - ecosE0 sin x + esinE0 (1 - cos x) = n dt
    # reduce n dt by whole revolutions (exactly periodic) and solve on [-pi, pi)
    ndt = n * dt
    ndt, ecosE0, esinE0 = np.broadcast_arrays(ndt, ecosE0, esinE0)
    k_rev = np.floor((ndt + np.pi) / _TWO_PI)
    Mr = ndt - k_rev * _TWO_PI
    # solve for the final eccentric anomaly E1 = E0 + x with the robust solver, where
    # E0 is the initial eccentric anomaly (any consistent value if e = 0)
    E0 = np.arctan2(esinE0, ecosE0)
    M1 = (E0 - esinE0) + Mr
    e_b = np.broadcast_to(e, M1.shape)
    x = solve_kepler(M1, e_b) - E0
    # polish x on the increment form of the equation (Newton, no cancellation in E0)
    for _ in range(2):
        sx, cx = np.sin(x), np.cos(x)
        x = x - (x - ecosE0 * sx + esinE0 * (1.0 - cx) - Mr) / (1.0 - ecosE0 * cx + esinE0 * sx)
    sx, cx = np.sin(x), np.cos(x)
    # 1 - cos x computed without cancellation
    omc = 2.0 * np.sin(0.5 * x) ** 2
    # f, g from the eccentric-anomaly increment; time since start expressed via Mr
    # (whole revolutions do not change the state)
    f = 1.0 - (a / r0n) * omc
    g = ((r0n / a) * sx + esinE0 * omc) / n
    r_vec = f[..., None] * r0 + g[..., None] * v0
    rn = a * (1.0 - ecosE0 * cx + esinE0 * sx)
    fdot = -sqmua * sx / (rn * r0n)
    gdot = 1.0 - (a / rn) * omc
    v_vec = fdot[..., None] * r0 + gdot[..., None] * v0
    return r_vec, v_vec


def acceleration(r, mu):
    """Two-body gravitational acceleration ``-mu r / |r|^3``.

    Parameters
    ----------
    r : array_like, shape (..., 3)
        Position relative to the central body.
    mu : float
        Gravitational parameter.

    Returns
    -------
    ndarray, shape (..., 3)
    """
    r = np.asarray(r, dtype=np.float64)
    rn = np.linalg.norm(r, axis=-1)
    return -mu * r / (rn**3)[..., None]


def period(a, mu):
    """Orbital period ``2 pi sqrt(a^3 / mu)`` (time unit of ``mu``)."""
    a = np.asarray(a, dtype=np.float64)
    return _TWO_PI * np.sqrt(a**3 / mu)
