"""Intermediate frames, numeric part (paper "Managing Round Off Error", eqs. 22-25).

An intermediate frame (IF) has the orientation of its navigation frame and a position and
velocity relative to it. The vehicle's state relative to the IF stays small: when element j
of the vehicle's IF-relative position (velocity) reaches its critical level ``Cr_j``, the
frame jumps by ``Cr_j sgn`` towards the vehicle and the vehicle's state moves the other way
(eqs. 22-23). Between velocity jumps the frame's position is analytic in time,
``P_IF(t) = p_anchor + v_if (t - t_anchor)`` (the paper's preferred variant).

Exactness by construction (float32 as in the paper, or float64):

* Critical levels are single-bit powers of two, chosen within eqs. 24-25. Eq. 25's lower
  bound ``|X_IF| eps_m`` is at least the LSB of the frame parameter, so the level is a
  multiple of that LSB.
* The frame parameters are kept as integer multiples of their levels (the initial split is
  ``p_anchor = Cr round(r / Cr)``), so ``p_anchor +- Cr`` is exact while ``|p_anchor| <
  2**N Cr``. The vehicle's ``x -+ Cr`` is exact whenever ``|x| >= Cr`` (both are multiples
  of ``ulp(x)`` and the result is smaller than ``|x|``). A jump therefore loses no bit, and
  the vehicle's navigation-frame state ``P_IF + x`` is unchanged exactly.
* At a velocity jump the analytic position is re-anchored at the jump time. The continuous
  value ``p_anchor + v_if (t - t_anchor)`` is computed in float64 (once per jump), rounded to a
  multiple of the position level (exact), and the remainder (at most half a level) is added
  to the vehicle's IF-relative position: the only rounding is that of a number smaller than
  about 1.5 levels (eq. 28 applied to the vehicle's small position instead of the frame's).

(That is the analytic frame of the vehicles and of the study's ``f32_if_x64``. The study's
all-float32 ``f32_if`` uses an offset frame instead, whose position changes only by exact jumps:
:mod:`rfm_server.precision.integrators`, ``select_levels_for_orbit(frame="offset")``.)

This module has no network code. The class :class:`IntermediateFrameState` is what a frame
of the tree wraps; the array functions are used by the integrator kernels and tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rfm_server.frames.checks import is_single_bit
from rfm_server.precision.roundoff import lsb_bound, machine_eps

__all__ = [
    "pow2_above",
    "is_single_bit",
    "select_level",
    "select_levels_for_orbit",
    "split_exact",
    "jump",
    "IntermediateFrameState",
    "auto_levels",
]


def pow2_above(x):
    """Smallest power of two strictly greater than ``|x|`` (float64; 2**-1074 for 0)."""
    x = np.abs(np.asarray(x, dtype=np.float64))
    m, e = np.frexp(x)  # x = m 2**e, 0.5 <= m < 1, so 2**(e-1) <= x < 2**e
    out = np.ldexp(np.ones_like(x), e)
    return np.where(x > 0, out, np.ldexp(1.0, -1074))


def select_level(increment, frame_value, dtype=np.float32, max_roundoff_per_step=None):
    """Critical level per eqs. 24-25: the smallest single-bit power of two above the bounds.

    Eq. 25 (lower): ``Cr > max(|X_dot dt|, |X_IF eps_m|)`` -- above the largest incremental
    term (otherwise the frame jumps every step) and above the frame parameter's own
    round-off (otherwise the jump is lost). Eq. 24 (upper): ``Cr < dX_Rnd / eps_m`` where
    ``dX_Rnd`` is the allowed round-off per step.

    Parameters
    ----------
    increment : array_like (D,)
        Largest magnitude of the incremental term per step, per element.
    frame_value : array_like (D,)
        Largest magnitude the frame parameter takes, per element.
    dtype : float32 or float64
        Precision of the simulation (sets eps_m).
    max_roundoff_per_step : array_like (D,), optional
        Allowed round-off per step; if given the level must satisfy eq. 24.

    Returns
    -------
    ndarray (D,), float64, powers of two.

    Raises
    ------
    ValueError
        If the interval of eqs. 24-25 holds no power of two.
    """
    eps = machine_eps(dtype)
    lower = np.maximum(np.abs(np.asarray(increment, dtype=np.float64)),
                       np.abs(np.asarray(frame_value, dtype=np.float64)) * eps)
    cr = pow2_above(lower)
    # exactness of the jump: the level must not be below the frame parameter's LSB
    cr = np.maximum(cr, lsb_bound(frame_value, dtype))
    if max_roundoff_per_step is not None:
        upper = np.asarray(max_roundoff_per_step, dtype=np.float64) / eps
        if np.any(cr >= upper):
            raise ValueError(
                f"no power-of-two critical level in ({lower!r}, {upper!r}) (eqs. 24-25): "
                f"allow more round-off per step or use a smaller time step"
            )
    return cr


def select_levels_for_orbit(a, e, mu, dt, dim=2, dtype=np.float32, max_roundoff_per_step=None,
                            frame="analytic"):
    """Position and velocity critical levels for a two-body orbit (eqs. 24-25).

    Bounds used, per element (all elements alike, the orientation being arbitrary):
    velocity increment ``a_max dt`` with ``a_max = mu / r_p**2``; velocity frame parameter
    ``v_p`` (periapsis speed); position increment ``|u| dt <= 2 Cr_V dt`` (the vehicle's
    IF-relative velocity stays below twice its level); position frame parameter ``r_a``
    (apoapsis distance). With ``frame="offset"`` (the frame's position is fixed between its
    jumps and its velocity is an offset of the vehicle's, see ``integrators.Lanes``) the
    position increment is the whole velocity's, ``(v_p + 2 Cr_V) dt``.

    Returns
    -------
    (cr_pos, cr_vel) : ndarrays (dim,), float64 powers of two.
    """
    r_p = a * (1.0 - e)
    r_a = a * (1.0 + e)
    v_p = np.sqrt(mu / a * (1.0 + e) / (1.0 - e))
    acc_max = mu / r_p**2
    ones = np.ones(dim)
    mr = None if max_roundoff_per_step is None else np.broadcast_to(max_roundoff_per_step, (2,))
    cr_vel = select_level(acc_max * dt * ones, v_p * ones, dtype,
                          None if mr is None else mr[1])
    pos_inc = 2.0 * cr_vel * dt if frame == "analytic" else (v_p + 2.0 * cr_vel) * dt
    cr_pos = select_level(pos_inc, r_a * ones, dtype,
                          None if mr is None else mr[0])
    return cr_pos, cr_vel


def split_exact(value, level):
    """Split ``value`` into ``frame + rest`` with ``frame`` a multiple of ``level``.

    ``frame = level * round(value / level)`` and ``rest = value - frame``, both exact in the
    dtype of ``value`` when ``level`` is a power of two at or above the LSB of ``value``
    (``|rest| <= level / 2``).

    Returns
    -------
    (frame, rest) : ndarrays, dtype of ``value``.
    """
    value = np.asarray(value)
    level = np.asarray(level, dtype=value.dtype)
    lv64 = level.astype(np.float64)
    frame = (np.floor(value.astype(np.float64) / lv64 + 0.5) * lv64).astype(value.dtype)
    rest = (value - frame).astype(value.dtype)
    return frame, rest


def jump(state, frame, level, counter=None):
    """Eqs. 22-23, vectorised: jump where ``|state| >= level``.

    ``frame += level sgn(state)``, ``state -= level sgn(state)``, ``counter += 1`` where a
    jump happens. Arrays broadcast; ``level`` > 0. Returns ``(state, frame, counter,
    jumped)`` as new arrays (dtype of ``state``); ``jumped`` is a bool mask.
    """
    state = np.asarray(state)
    dt_ = state.dtype
    frame = np.asarray(frame, dtype=dt_)
    level = np.asarray(level, dtype=dt_)
    pos = state >= level
    neg = state <= -level
    step = np.where(pos, level, np.where(neg, -level, dt_.type(0))).astype(dt_)
    jumped = pos | neg
    new_state = np.where(jumped, state - step, state).astype(dt_)
    new_frame = np.where(jumped, frame + step, frame).astype(dt_)
    if counter is None:
        counter = np.zeros(np.shape(jumped), dtype=np.int64)
    new_counter = np.asarray(counter) + jumped.astype(np.int64)
    return new_state, new_frame, new_counter, jumped


@dataclass
class IntermediateFrameState:
    """Position and velocity of an intermediate frame relative to its navigation frame.

    Same orientation as the navigation frame. Parameters are exact values of ``dtype``,
    multiples of their critical levels.

    Attributes
    ----------
    p_anchor : ndarray (D,)
        Frame position at the anchor times (length unit of the navigation frame).
    v_if : ndarray (D,)
        Frame velocity (length unit / time unit), constant between velocity jumps.
    t_anchor : ndarray (D,) float64
        Per element, time of the last re-anchoring (time unit of the navigation frame).
    crit_pos, crit_vel : ndarray (D,)
        Critical levels (powers of two).
    k_pos, k_vel : ndarray (D,) int64
        Jump counters k_P,j and k_V,j.
    """

    p_anchor: np.ndarray
    v_if: np.ndarray
    t_anchor: np.ndarray
    crit_pos: np.ndarray
    crit_vel: np.ndarray
    k_pos: np.ndarray = field(default=None)
    k_vel: np.ndarray = field(default=None)

    def __post_init__(self):
        dt_ = np.asarray(self.p_anchor).dtype
        self.p_anchor = np.array(self.p_anchor, dtype=dt_)
        self.v_if = np.array(self.v_if, dtype=dt_)
        self.crit_pos = np.array(self.crit_pos, dtype=dt_)
        self.crit_vel = np.array(self.crit_vel, dtype=dt_)
        self.t_anchor = np.array(np.broadcast_to(self.t_anchor, self.p_anchor.shape), dtype=np.float64)
        D = self.p_anchor.shape
        for name in ("crit_pos", "crit_vel"):
            lv = getattr(self, name)
            if not np.all(is_single_bit(lv) & (lv > 0)):
                raise ValueError(f"{name} must be positive powers of two, got {lv!r}")
        if not np.all(np.isfinite(self.p_anchor)) or not np.all(np.isfinite(self.v_if)):
            raise ValueError("intermediate frame position and velocity must be finite")
        self.k_pos = np.zeros(D, dtype=np.int64) if self.k_pos is None else np.array(self.k_pos, dtype=np.int64)
        self.k_vel = np.zeros(D, dtype=np.int64) if self.k_vel is None else np.array(self.k_vel, dtype=np.int64)

    @property
    def dtype(self):
        return self.p_anchor.dtype

    @classmethod
    def from_vehicle(cls, r, v, t, crit_pos, crit_vel, dtype=np.float32):
        """Create a frame at the vehicle's state; returns ``(frame, x, u)``.

        ``r, v`` (D,) are the vehicle's navigation-frame state at time ``t`` (float64); they
        are rounded to ``dtype`` and split exactly: ``frame + (x, u)`` equals that rounded
        state exactly.
        """
        r = np.asarray(r).astype(dtype)
        v = np.asarray(v).astype(dtype)
        p, x = split_exact(r, np.asarray(crit_pos, dtype=dtype))
        w, u = split_exact(v, np.asarray(crit_vel, dtype=dtype))
        return cls(p, w, np.full(r.shape, float(t)), crit_pos, crit_vel), x, u

    def state_at(self, t: float):
        """Frame position and velocity relative to the navigation frame at time ``t``.

        Parameters
        ----------
        t : float
            Time (float64, time unit of the navigation frame).

        Returns
        -------
        (p, v) : ndarrays (D,) float64. ``p = p_anchor + v_if (t - t_anchor)``.
        """
        tau = float(t) - self.t_anchor
        p = self.p_anchor.astype(np.float64) + self.v_if.astype(np.float64) * tau
        return p, self.v_if.astype(np.float64)

    def to_nav(self, x, u, t):
        """Vehicle state relative to the frame -> navigation frame (float64)."""
        p, v = self.state_at(t)
        return p + np.asarray(x, dtype=np.float64), v + np.asarray(u, dtype=np.float64)

    def update(self, x, u, t):
        """Apply the jumps due at time ``t`` to the vehicle state ``(x, u)`` relative to the frame.

        Velocity first (re-anchoring the analytic position exactly, remainder into ``x``),
        then position. Returns the new ``(x, u)`` (dtype of the frame). The vehicle's
        navigation-frame state is unchanged up to the rounding of ``x + remainder``.
        """
        dt_ = self.dtype
        x = np.array(x, dtype=dt_)
        u = np.array(u, dtype=dt_)
        vj = (u >= self.crit_vel) | (u <= -self.crit_vel)
        if np.any(vj):
            S = self.p_anchor.astype(np.float64) + self.v_if.astype(np.float64) * (float(t) - self.t_anchor)
            cp = self.crit_pos.astype(np.float64)
            pnew = (np.floor(S / cp + 0.5) * cp).astype(dt_)
            delta = (S - pnew.astype(np.float64)).astype(dt_)
            x = np.where(vj, x + delta, x).astype(dt_)
            self.p_anchor = np.where(vj, pnew, self.p_anchor).astype(dt_)
            self.t_anchor = np.where(vj, float(t), self.t_anchor)
            u, self.v_if, self.k_vel, _ = jump(u, self.v_if, self.crit_vel, self.k_vel)
        x, self.p_anchor, self.k_pos, _ = jump(x, self.p_anchor, self.crit_pos, self.k_pos)
        return x, u


def auto_levels(
    position: Any,
    velocity: Any,
    acceleration: float,
    dt: float,
    dtype: str = "float32",
    max_position: float | None = None,
    max_speed: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Critical levels for a vehicle from its state, acceleration bound and step (eqs. 24-25).

    Velocity level: above ``|a| dt`` and the velocity frame parameter's LSB (``max_speed``,
    default twice the current speed); position level: above ``2 Cr_V dt`` (the IF-relative
    velocity stays below twice its level) and the LSB of the position frame parameter
    (``max_position``, default twice the current distance). Uses
    :func:`rfm_server.precision.levels.select_level`.
    """
    r = float(np.linalg.norm(np.asarray(position, dtype=np.float64)))
    s = float(np.linalg.norm(np.asarray(velocity, dtype=np.float64)))
    rmax = 2.0 * r if max_position is None else float(max_position)
    smax = 2.0 * s if max_speed is None else float(max_speed)
    ones = np.ones(3)
    dt_np = np.float32 if dtype == "float32" else np.float64
    cv = select_level(abs(float(acceleration)) * float(dt) * ones, smax * ones, dt_np)
    cp = select_level(2.0 * cv * float(dt), rmax * ones, dt_np)
    return np.asarray(cp, dtype=np.float64), np.asarray(cv, dtype=np.float64)
