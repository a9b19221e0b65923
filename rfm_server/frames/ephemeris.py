"""Ephemeris motion models: frames whose motion is a JPL/NAIF series, evaluated without kernels.

:class:`ChebyshevMotion` (kind ``chebyshev``) carries the Chebyshev records of a span of an SPK
(type 2: position of a body relative to a centre) or binary PCK (type 2: the 3-1-3 Euler angles
of a body-fixed frame) segment, as plain float64 numbers in its definition. A mirror that
receives the definition evaluates the same numbers with the same code as the server, so its
answers are bit-identical without any kernel file; only the server (or whoever builds the
definition, :mod:`rfm_server.frames.ephemeris_kernels`) reads kernels.

:class:`RotationModelMotion` (kind ``rotation_model``) is the IAU WGCCRE rotation model of a
body, analytic in time: the Moon's mean-Earth/polar-axis frame ``IAU_MOON`` (Archinal et al.
2011, the model of NAIF's pck00010/pck00011), the body frame used where no lunar PCK
(``MOON_PA``) is available.

Time is the parent's time unit, the tree's TDB seconds past J2000 scaled by
``seconds_per_unit``; lengths are the parent's length unit (the builder scales kilometres).
Velocity and acceleration are the derivative series (so they are consistent with the
positions to rounding); orientation rates come from the angles' derivative series. A time
outside the records carried is refused (:class:`~rfm_server.frames.errors.PastExtrapolationError`
/ :class:`~rfm_server.frames.errors.FutureExtrapolationError`) naming the span.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from rfm_server.frames import errors
from rfm_server.frames.checks import finite as _finite
from rfm_server.frames.checks import integer as _integer
from rfm_server.frames.motion import FrameState as _FrameState
from rfm_server.frames.motion import Motion as _Motion
from rfm_server.frames.motion import TranslationLink as _TranslationLink
from rfm_server.frames.motion import register_kind as _register_kind
from rfm_server.frames.rotations import as_unit_quaternion as _as_unit_quaternion
from rfm_server.frames.rotations import quat_to_matrix as _quat_to_matrix
from rfm_server.frames.transforms import StateTransform as _StateTransform

__all__ = ["ChebyshevMotion", "RotationModelMotion", "chebyshev_terms", "euler313", "QUANTITIES", "MODELS", "MIN_INTERVAL",
           "MAX_SERIES"]

_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)
_EYE3 = np.eye(3)
_EYE3.setflags(write=False)
QUANTITIES = ("position", "euler313")
#: shortest Chebyshev record (parent time unit): ``(2/interval)^2`` scales the accelerations and
#: overflows float64 below about 1.5e-154; 1e-150 keeps it below 4e300 (and refuses subnormal
#: intervals). A real record is minutes to days long in any time unit the tree has.
MIN_INTERVAL = 1e-150
#: largest bound of a series' value, rate or acceleration over its records (half of float64's
#: largest number, 2**1023): see :meth:`ChebyshevMotion._check_bounds`
MAX_SERIES = 2.0 ** 1023


def chebyshev_terms(s: float, n: int) -> np.ndarray:
    """``(n, 3)``: ``T_k(s)``, ``T_k'(s)``, ``T_k''(s)`` for k < n (three-term recurrences, on
    Python floats: for the 10 to 25 terms of a record this is several times faster than numpy)."""
    t0, t1 = 1.0, s
    d0, d1 = 0.0, 1.0
    e0, e1 = 0.0, 0.0
    out = [(1.0, 0.0, 0.0), (s, 1.0, 0.0)]
    s2 = 2.0 * s
    for _ in range(2, n):
        t2 = s2 * t1 - t0
        d2 = 2.0 * t1 + s2 * d1 - d0
        e2 = 4.0 * d1 + s2 * e1 - e0
        out.append((t2, d2, e2))
        t0, t1, d0, d1, e0, e1 = t1, t2, d1, d2, e1, e2
    return np.array(out[:n])


def euler313(angles: Sequence[float], rates: Sequence[float], accels: Sequence[float]
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body->reference rotation, angular velocity and angular acceleration (reference axes) of the
    SPICE PCK Euler angles ``(phi, delta, w)``: the reference->body matrix is
    ``R3(w) R1(delta) R3(phi)`` (frame rotations), so the body-fixed frame is reached by turning
    ``phi`` about the reference z axis, ``delta`` about the new x axis, ``w`` about the new z.

    Written out on floats: the node axis ``n = (cos phi, sin phi, 0)``, the pole
    ``k = (sin delta sin phi, -sin delta cos phi, cos delta)``, and
    ``omega = phi' z + delta' n + w' k``; ``alpha`` adds the turning of ``n`` and ``k``."""
    phi, delta, w = float(angles[0]), float(angles[1]), float(angles[2])
    cp, sp_ = math.cos(phi), math.sin(phi)
    cd, sd = math.cos(delta), math.sin(delta)
    cw, sw = math.cos(w), math.sin(w)
    # rows of M = R3(w) R1(delta) R3(phi) (reference -> body); R = M^T
    m00 = cw * cp - sw * cd * sp_
    m01 = cw * sp_ + sw * cd * cp
    m02 = sw * sd
    m10 = -sw * cp - cw * cd * sp_
    m11 = -sw * sp_ + cw * cd * cp
    m12 = cw * sd
    m20 = sd * sp_
    m21 = -sd * cp
    m22 = cd
    R = np.array([[m00, m10, m20], [m01, m11, m21], [m02, m12, m22]])
    dp, dd, dw = float(rates[0]), float(rates[1]), float(rates[2])
    ap, ad, aw = float(accels[0]), float(accels[1]), float(accels[2])
    # n = (cp, sp, 0), k = (m20, m21, m22); omega2 = dp z + dd n (the frame k turns with)
    ox, oy, oz = dd * cp + dw * m20, dd * sp_ + dw * m21, dp + dw * m22
    # dn/dt = dp z x n = dp (-sp, cp, 0); dk/dt = omega2 x k
    w2x, w2y, w2z = dd * cp, dd * sp_, dp
    kx = w2y * m22 - w2z * m21
    ky = w2z * m20 - w2x * m22
    kz = w2x * m21 - w2y * m20
    alpha = np.array([ad * cp + aw * m20 - dd * dp * sp_ + dw * kx,
                      ad * sp_ + aw * m21 + dd * dp * cp + dw * ky,
                      ap + aw * m22 + dw * kz])
    return R, np.array([ox, oy, oz]), alpha


def _span_error(t: float, lo: float, hi: float, label: str, what: str) -> errors.ExtrapolationError:
    cls = errors.PastExtrapolationError if t < lo else errors.FutureExtrapolationError
    return cls(
        f"{what}: time {t!r} is outside the ephemeris span carried by the frame, [{lo!r}, {hi!r}] "
        f"(parent time unit){' = ' + label if label else ''}; define the frame over a span that holds it",
        "t",
    )


class ChebyshevMotion(_Motion):
    """Chebyshev records of a span of an SPK or PCK type 2 segment.

    Parameters
    ----------
    t_start, interval : float
        Start of the first record and the length of every record (parent time unit).
    n_coef : int
        Coefficients per component per record (degree + 1).
    coefficients : sequence of float
        ``n_records * 3 * n_coef`` numbers, record by record, component by component (x, y, z
        or phi, delta, w), lowest degree first; positions in the parent length unit, angles in rad.
    quantity : ``"position"`` or ``"euler313"``
        What the series gives: the frame origin's position (axes parallel to the parent's), or
        the Euler angles of the frame's axes (origin at the parent's).
    reference : quaternion
        For ``euler313``: the orientation, relative to the parent, of the frame the angles are
        measured from (the PCK segment's reference frame; identity when it is the parent's axes).
    span : str
        A readable form of the span (e.g. ``2020-01-01T00:00:00..2031-01-01T00:00:00 TDB``), for errors.
    source : str
        Where the numbers came from (kernel file, segment), kept with the definition.
    """

    kind = "chebyshev"
    is_static = False

    def __init__(self, t_start: float, interval: float, n_coef: int, coefficients: Sequence[float],
                 quantity: str = "position", reference=(1.0, 0.0, 0.0, 0.0), span: str = "", source: str = ""):
        self.t_start = _finite(t_start, "chebyshev.t_start")
        self.interval = _finite(interval, "chebyshev.interval")
        if not self.interval >= MIN_INTERVAL:
            raise errors.InvalidDefinitionError(
                f"chebyshev.interval must be at least {MIN_INTERVAL!r} (parent time unit), got {self.interval!r}: "
                "a shorter record makes the derivative factors (2/interval, its square for accelerations) "
                "overflow float64", "chebyshev.interval")
        self.n_coef = _integer(n_coef, "chebyshev.n_coef", 1)
        if quantity not in QUANTITIES:
            raise errors.InvalidDefinitionError(
                f"chebyshev.quantity must be one of {', '.join(QUANTITIES)}, got {quantity!r}", "chebyshev.quantity")
        self.quantity = quantity
        try:
            c = np.array(coefficients, dtype=np.float64)
        except (TypeError, ValueError):
            raise errors.InvalidDefinitionError("chebyshev.coefficients must be a flat list of numbers",
                                                "chebyshev.coefficients") from None
        per = 3 * self.n_coef
        if c.ndim != 1 or c.size == 0 or c.size % per:
            raise errors.InvalidDefinitionError(
                f"chebyshev.coefficients must hold a whole number of records of 3 x {self.n_coef} numbers, "
                f"got shape {list(c.shape)}", "chebyshev.coefficients")
        if not np.all(np.isfinite(c)):
            raise errors.InvalidDefinitionError("chebyshev.coefficients must be finite", "chebyshev.coefficients")
        self.n_records = c.size // per
        self._c = c.reshape(self.n_records, 3, self.n_coef)
        self._c.setflags(write=False)
        self.t_end = self.t_start + self.n_records * self.interval
        if not math.isfinite(self.t_end):
            raise errors.InvalidDefinitionError(
                f"chebyshev: {self.n_records} records of interval {self.interval!r} from t_start {self.t_start!r} "
                "end beyond float64", "chebyshev.interval")
        self._check_bounds()
        self.reference = _as_unit_quaternion(reference, "chebyshev.reference")
        self._Rref = _quat_to_matrix(self.reference)
        self._identity_ref = bool(np.array_equal(self.reference, [1.0, 0.0, 0.0, 0.0]))
        if not isinstance(span, str) or not isinstance(source, str):
            raise errors.InvalidDefinitionError("chebyshev.span and chebyshev.source must be text", "chebyshev.span")
        self.span, self.source = span, source
        self._scale = 2.0 / self.interval
        self._link = _TranslationLink()  # the transforms of a position series

    def _check_bounds(self) -> None:
        """Refuse coefficients whose series can overflow float64 somewhere in their records.

        On [-1, 1], ``|T_k| <= 1``, ``|T_k'| <= k^2`` and ``|T_k''| <= k^2 (k^2 - 1) / 3`` (Markov's
        inequality, reached at s = +-1), so with ``f = max(1, 2/interval)``, ``sum |c_k|``,
        ``f sum k^2 |c_k|`` and ``f^2 sum k^2 (k^2 - 1)/3 |c_k|`` bound each component's value,
        rate and acceleration over a whole record, both as summed in the record's time ``s`` and
        once scaled to the parent's time. A bound above :data:`MAX_SERIES` (half of float64's
        largest number: room for rounding in the sums and in the record's local time) is refused.
        A frame that passes can still be composed into a non-finite transform (its parent's
        unit conversion, or a sum with other links): lookups refuse that answer
        (``LimitExceededError``), the mirrors as the server."""
        k = np.arange(self.n_coef, dtype=np.float64)
        k2 = k * k
        scale = 2.0 / self.interval
        a = np.abs(self._c.reshape(-1, self.n_coef))
        with np.errstate(over="ignore", invalid="ignore"):
            # the series is summed in the record's own time s, then scaled: both must be finite
            w1 = k2 * max(1.0, scale)
            w2 = (k2 * max(1.0, scale)) * ((k2 - 1.0) / 3.0 * max(1.0, scale))
            bounds = (a.sum(axis=1), np.where(a > 0.0, a * w1, 0.0).sum(axis=1),
                      np.where(a > 0.0, a * w2, 0.0).sum(axis=1))  # a zero coefficient adds 0, even at an inf weight
        for what, b in zip(("value", "first derivative", "second derivative"), bounds):
            over = np.flatnonzero(~(b <= MAX_SERIES))
            if over.size:
                i = int(over[0])
                raise errors.InvalidDefinitionError(
                    f"chebyshev.coefficients of record {i // 3}, component {i % 3}: the series' {what} can reach "
                    f"{float(b[i]):.3g} (bound from the coefficients and the interval {self.interval!r}), beyond "
                    f"{MAX_SERIES:.3g} (float64 range); use smaller units or fewer extreme coefficients",
                    "chebyshev.coefficients")

    @property
    def window(self) -> tuple[float, float]:
        return (self.t_start, self.t_end)

    def series(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The three components, their first and second time derivatives at ``t``."""
        if not (self.t_start <= t <= self.t_end):  # also refuses nan
            raise _span_error(t, self.t_start, self.t_end, self.span, f"chebyshev {self.quantity} ({self.source})")
        k = int((t - self.t_start) // self.interval)
        if k >= self.n_records:  # t == t_end: the last record's end
            k = self.n_records - 1
        s = (t - (self.t_start + k * self.interval)) * self._scale - 1.0
        V = self._c[k] @ chebyshev_terms(s, self.n_coef)  # (3, 3): value, first, second derivative (in s)
        return V[:, 0], V[:, 1] * self._scale, V[:, 2] * (self._scale * self._scale)

    def state(self, t: float) -> _FrameState:
        x, dx, ddx = self.series(t)
        if self.quantity == "position":
            return _FrameState(_EYE3, x, dx, ddx, _ZERO3, _ZERO3)
        R, omega, alpha = euler313(x, dx, ddx)
        if not self._identity_ref:
            R, omega, alpha = self._Rref @ R, self._Rref @ omega, self._Rref @ alpha
        return _FrameState(R, _ZERO3, _ZERO3, _ZERO3, omega, alpha)

    def transform(self, t: float, order: int, sx: float, sv: float, sa: float) -> _StateTransform:
        if self.quantity != "position":
            return super().transform(t, order, sx, sv, sa)
        return self._link.forward(order, sx, sv, sa, np.concatenate(self.series(t)[:order]))

    def inverse_transform(self, t: float, order: int, sx: float, sv: float, sa: float) -> _StateTransform:
        if self.quantity != "position":
            return super().inverse_transform(t, order, sx, sv, sa)
        return self._link.inverse(order, sx, sv, sa, np.concatenate(self.series(t)[:order]))

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "chebyshev",
            "t_start": self.t_start,
            "interval": self.interval,
            "n_coef": self.n_coef,
            "coefficients": self._c.ravel().tolist(),
            "quantity": self.quantity,
            "reference": self.reference.tolist(),
            "span": self.span,
            "source": self.source,
        }


# ---------------------------------------------------------------------- IAU rotation models
_DEG = math.pi / 180.0
#: IAU WGCCRE 2009 (Archinal et al. 2011, Celest. Mech. Dyn. Astr. 109, 101) model of the Moon:
#: nutation-precession angles E1..E13 (deg, deg/day), and the pole's right ascension and
#: declination and the prime meridian: constant (deg), rate (deg per Julian century for the pole,
#: deg per day for W), and the amplitudes (deg) of sin(E_k) (cos(E_k) for the declination).
_MOON_E = (
    (125.045, -0.0529921), (250.089, -0.1059842), (260.008, 13.0120009), (176.625, 13.3407154),
    (357.529, 0.9856003), (311.589, 26.4057084), (134.963, 13.0649930), (276.617, 0.3287146),
    (34.226, 1.7484877), (15.134, -0.1589763), (119.743, 0.0036096), (239.961, 0.1643573),
    (25.053, 12.9590088),
)
_MOON_RA = (269.9949, 0.0031, (-3.8787, -0.1204, 0.0700, -0.0172, 0.0, 0.0072, 0.0, 0.0, 0.0, -0.0052, 0.0, 0.0, 0.0043))
_MOON_DEC = (66.5392, 0.0130, (1.5419, 0.0239, -0.0278, 0.0068, 0.0, -0.0029, 0.0009, 0.0, 0.0, 0.0008, 0.0, 0.0, -0.0009))
_MOON_W = (38.3213, 13.17635815, -1.4e-12,
           (3.5610, 0.1208, -0.0642, 0.0158, 0.0252, -0.0066, -0.0047, -0.0046, 0.0028, 0.0052, 0.0040, 0.0019, -0.0044))
MODELS = ("moon",)


class RotationModelMotion(_Motion):
    """The IAU rotation model of ``body`` (only ``"moon"``: IAU_MOON), relative to ICRF axes.

    ``seconds_per_unit`` converts the parent's time to TDB seconds past J2000 (1 for a parent in
    seconds). The body frame is ``R3(W) R1(90 deg - dec0) R3(90 deg + ra0)`` from ICRF.
    """

    kind = "rotation_model"
    is_static = False

    def __init__(self, body: str = "moon", seconds_per_unit: float = 1.0):
        if body not in MODELS:
            raise errors.InvalidDefinitionError(
                f"rotation_model.body {body!r} has no built-in model; known: {', '.join(MODELS)}", "rotation_model.body")
        self.body = body
        self.seconds_per_unit = _finite(seconds_per_unit, "rotation_model.seconds_per_unit")
        if not self.seconds_per_unit > 0.0:
            raise errors.InvalidDefinitionError("rotation_model.seconds_per_unit must be > 0",
                                                "rotation_model.seconds_per_unit")

    def angles(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(phi, delta, w)`` (rad), their rates and accelerations (per parent time unit)."""
        if not math.isfinite(t):
            raise errors.InvalidDefinitionError(f"rotation model: time {t!r} is not finite", "t")
        u = self.seconds_per_unit
        d = t * u / 86400.0
        T = d / 36525.0
        ra, dra, ddra = _MOON_RA[0] + _MOON_RA[1] * T, _MOON_RA[1] / 36525.0, 0.0
        dec, ddec, dddec = _MOON_DEC[0] + _MOON_DEC[1] * T, _MOON_DEC[1] / 36525.0, 0.0
        w = _MOON_W[0] + _MOON_W[1] * d + _MOON_W[2] * d * d
        dw, ddw = _MOON_W[1] + 2.0 * _MOON_W[2] * d, 2.0 * _MOON_W[2]
        for k, (e0, e1) in enumerate(_MOON_E):
            E = (e0 + e1 * d) * _DEG
            dE = e1 * _DEG
            sE, cE = math.sin(E), math.cos(E)
            a, b, c = _MOON_RA[2][k], _MOON_DEC[2][k], _MOON_W[3][k]
            ra += a * sE
            dra += a * cE * dE
            ddra -= a * sE * dE * dE
            dec += b * cE
            ddec -= b * sE * dE
            dddec -= b * cE * dE * dE
            w += c * sE
            dw += c * cE * dE
            ddw -= c * sE * dE * dE
        per_day = u / 86400.0  # day -> parent time unit
        ang = np.array([(90.0 + ra) * _DEG, (90.0 - dec) * _DEG, (w % 360.0) * _DEG])
        rate = np.array([dra, -ddec, dw]) * (_DEG * per_day)
        acc = np.array([ddra, -dddec, ddw]) * (_DEG * per_day * per_day)
        return ang, rate, acc

    def state(self, t: float) -> _FrameState:
        R, omega, alpha = euler313(*self.angles(t))
        return _FrameState(R, _ZERO3, _ZERO3, _ZERO3, omega, alpha)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "rotation_model", "body": self.body, "seconds_per_unit": self.seconds_per_unit}


_register_kind("chebyshev", ChebyshevMotion)
_register_kind("rotation_model", RotationModelMotion)
