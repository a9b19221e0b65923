"""Round-off bounds of the paper (eqs. 10, 11, 26-30) for float32 and float64.

Notation (paper): N is the number of mantissa bits *including* the implicit leading bit
(N = 24 for IEEE float32, N = 53 for float64); ``eps_m`` is the machine accuracy, the
smallest value that added to 1.0 is not lost: 2**-23 = 1.19e-7 (float32), 2**-52 = 2.22e-16
(float64).

* eq. 10  ``dX_Rnd ~= |X| eps_m``                      (:func:`approx_bound`)
* eq. 11  ``dX_Rnd = 2**(floor(log2|X|) - N + 1)``      (:func:`lsb_bound`, value of the LSB)
* eq. 26  per time step inside an intermediate frame:  LSB of the critical level
* eq. 27  per update (jump) of the frame: LSB of the frame parameter, zero when the level is a
  single bit at or above that LSB (the jump is then exact)
* eq. 28  per velocity jump, from re-anchoring the frame's analytic position
* eq. 29, 30  totals per element j over k_dt steps, k_P,j and k_V,j jumps.

:func:`roundoff_bound` is the one estimate of a state's maximum round-off built from these
(eqs. 29-30 in an intermediate frame, eq. 11 summed over steps without), used by the study and
by the error monitor alike; :func:`compensated_bound` is its counterpart for compensated
summation (beyond the paper).

All functions accept scalars or arrays (broadcasting) and return float64.

A tiny N-bit binary floating-point emulator (:func:`round_bits`, :func:`add_bits`) in exact
rational arithmetic reproduces the paper's 8-bit examples (115 -> 112, 44 + 7 = 48).
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np

from rfm_server.frames.checks import is_single_bit

__all__ = [
    "MANTISSA_BITS",
    "EPS_M",
    "mantissa_bits",
    "machine_eps",
    "lsb_bound",
    "approx_bound",
    "per_step_term",
    "update_term",
    "propagation_term",
    "position_total",
    "velocity_total",
    "conventional_total",
    "roundoff_bound",
    "compensated_bound",
    "round_bits",
    "add_bits",
]

MANTISSA_BITS = {"float32": 24, "float64": 53}
EPS_M = {"float32": 2.0**-23, "float64": 2.0**-52}


def mantissa_bits(dtype) -> int:
    """N of the paper (mantissa bits incl. the implicit one) for ``dtype``."""
    return MANTISSA_BITS[np.dtype(dtype).name]


def machine_eps(dtype) -> float:
    """Machine accuracy eps_m of ``dtype`` (1.19e-7 for float32, 2.22e-16 for float64)."""
    return EPS_M[np.dtype(dtype).name]


def _n_of(N_or_dtype) -> int:
    if isinstance(N_or_dtype, (int, np.integer)):
        return int(N_or_dtype)
    return mantissa_bits(N_or_dtype)


def lsb_bound(X, N=24):
    """Eq. 11: value of the least significant bit of ``X``, the maximum round-off of ``X``.

    ``2**(floor(log2|X|) - N + 1)``; 0 where ``X == 0``. ``N`` is an int or a dtype.
    Exact (uses ``frexp``, no floating log).
    """
    N = _n_of(N)
    X = np.abs(np.asarray(X, dtype=np.float64))
    m, e = np.frexp(X)  # X = m 2**e, 0.5 <= m < 1  => floor(log2 X) = e - 1
    out = np.ldexp(np.ones_like(X), e - 1 - N + 1)
    return np.where(X > 0, out, 0.0)


def approx_bound(X, eps_m=EPS_M["float32"]):
    """Eq. 10: approximate maximum round-off ``|X| eps_m``. ``eps_m`` may be a dtype."""
    if not isinstance(eps_m, (float, np.floating)):
        eps_m = machine_eps(eps_m)
    return np.abs(np.asarray(X, dtype=np.float64)) * eps_m


def per_step_term(critical_level, N=24):
    """Eq. 26: max round-off per time step of a state bounded by its critical level."""
    return lsb_bound(critical_level, N)


def update_term(frame_value, critical_level=None, N=24):
    """Eq. 27: max round-off per update (jump) of the frame parameter ``frame_value``.

    Equal to the LSB of ``|frame_value|`` (the paper's bound). If ``critical_level`` is
    given and is a single-bit power of two at or above that LSB, the jump adds exactly
    representable bits and loses nothing: the term is 0 (paper, "Selection of Critical
    Levels"). ``frame_value`` should be the largest magnitude the parameter takes.
    """
    lsb = lsb_bound(frame_value, N)
    if critical_level is None:
        return lsb
    cr = np.asarray(critical_level, dtype=np.float64)
    exact = is_single_bit(cr) & (cr >= lsb)
    return np.where(exact, 0.0, lsb)


def propagation_term(frame_value, N=24):
    """Eq. 28: round-off per velocity jump from re-anchoring the frame's analytic position.

    ``frame_value`` is the magnitude of the quantity that absorbs the rounding: the frame's
    position (paper) or, when the re-anchoring remainder is moved exactly into the vehicle's
    frame-relative position, the bound of that position (e.g. 1.5 x the position level).
    """
    return lsb_bound(frame_value, N)


def position_total(dX_cr, k_dt, dX_u=0.0, k_p=0, dX_p=0.0, k_v=0):
    """Eq. 29: ``dX_Cr k_dt + dX_U k_P,j + dX_P k_V,j`` (per element j)."""
    return (np.asarray(dX_cr, dtype=np.float64) * k_dt + np.asarray(dX_u, dtype=np.float64) * k_p
            + np.asarray(dX_p, dtype=np.float64) * k_v)


def velocity_total(dX_cr, k_dt, dX_u=0.0, k_v=0):
    """Eq. 30: ``dX_Cr k_dt + dX_U k_V,j`` (per element j)."""
    return np.asarray(dX_cr, dtype=np.float64) * k_dt + np.asarray(dX_u, dtype=np.float64) * k_v


def conventional_total(values, N=24, axis=0):
    """Eq. 11 summed over time steps: ``sum_n LSB(|X_j(n)|)`` (no intermediate frame).

    ``values`` has the time steps along ``axis`` (e.g. shape (k_dt, D)); returns the
    per-element bound. Passing a sample of the trajectory and scaling by ``k_dt / n_sample``
    estimates the same sum.
    """
    return np.sum(lsb_bound(values, N), axis=axis)


def _norm(per_element) -> np.ndarray:
    return np.linalg.norm(np.asarray(per_element, dtype=np.float64), axis=-1)


def roundoff_bound(N, n_steps, *, mean_lsb_position=None, mean_lsb_velocity=None,
                   crit_position=None, crit_velocity=None, jumps_position=0, jumps_velocity=0,
                   frame_position=None, frame_velocity=None, reanchor_value=None):
    """Estimated maximum round-off (position, velocity) of a state after ``n_steps`` steps.

    Per element j, then the Euclidean norm over the elements (the last axis):

    * in an intermediate frame (``crit_position`` given): eq. 29 and 30 with the per-step term
      of eq. 26 (LSB of the critical level, the bound of the frame-relative state), the per-jump
      term of eq. 27 (LSB of the frame parameter ``frame_position`` / ``frame_velocity``, zero
      for a single-bit level at or above it) and, per velocity jump, the re-anchoring term of
      eq. 28 applied to ``reanchor_value``;
    * without (``crit_position`` None): eq. 11 summed over the steps,
      ``n_steps * mean_lsb`` with ``mean_lsb`` the mean LSB of each element along the
      trajectory (``conventional_total`` of a sample, scaled to the step count).

    Parameters
    ----------
    N : int or dtype
        Mantissa bits of the state (24 for float32) or its dtype.
    n_steps : int
        Time steps taken, k_dt.
    mean_lsb_position, mean_lsb_velocity : array_like, shape (..., D)
        Without an intermediate frame: mean of :func:`lsb_bound` of each element of the
        position and velocity along the trajectory (length unit, length / time unit).
    crit_position, crit_velocity : array_like, shape (D,) or scalar
        Critical levels of the intermediate frame.
    jumps_position, jumps_velocity : array_like, shape (..., D)
        Jumps made per element, k_P,j and k_V,j.
    frame_position, frame_velocity : array_like, broadcastable to (..., D)
        Largest magnitude the frame's position and velocity take (for eq. 27).
    reanchor_value : array_like, optional
        Magnitude of what absorbs the rounding of a re-anchoring at a velocity jump (eq. 28):
        the bound of the frame-relative position, ``1.5 * crit_position`` (default), when the
        remainder is moved into the vehicle's state; the frame's position with the paper's
        lossy re-anchoring.

    Returns
    -------
    position, velocity : ndarray, shape (...)
        Bounds in the state's length unit and length / time unit.

    Raises
    ------
    ValueError
        Without an intermediate frame and without both mean LSBs; with one and without both
        frame magnitudes.
    """
    if crit_position is None:
        if mean_lsb_position is None or mean_lsb_velocity is None:
            raise ValueError("without an intermediate frame the bound needs mean_lsb_position and mean_lsb_velocity")
        return (_norm(np.asarray(mean_lsb_position, dtype=np.float64) * n_steps),
                _norm(np.asarray(mean_lsb_velocity, dtype=np.float64) * n_steps))
    if frame_position is None or frame_velocity is None:
        raise ValueError("in an intermediate frame the bound needs frame_position and frame_velocity (eq. 27)")
    cp = np.asarray(crit_position, dtype=np.float64)
    cv = np.asarray(crit_velocity, dtype=np.float64)
    reanchor = 1.5 * cp if reanchor_value is None else reanchor_value
    pos = position_total(per_step_term(cp, N), n_steps, update_term(frame_position, cp, N), jumps_position,
                         propagation_term(reanchor, N), jumps_velocity)
    vel = velocity_total(per_step_term(cv, N), n_steps, update_term(frame_velocity, cv, N), jumps_velocity)
    return _norm(pos), _norm(vel)


def compensated_bound(N, n_steps, mean_lsb_increment_position, mean_lsb_increment_velocity,
                      final_position, final_velocity, reanchor_term=0.0):
    """Estimated maximum round-off (position, velocity) with compensated (Kahan) summation.

    Beyond the paper: each step loses at most the LSB of its increment (``|v| dt``,
    ``|a| dt``; in an intermediate frame ``|u| dt <= Cr_V dt``), plus one read-out LSB of the
    final value, plus (in an intermediate frame) ``reanchor_term``, the eq. 28 round-off of the
    re-anchorings already multiplied by their count. Per element, then the Euclidean norm.

    Parameters
    ----------
    N : int or dtype
        Mantissa bits of the state or its dtype.
    n_steps : int
        Time steps taken.
    mean_lsb_increment_position, mean_lsb_increment_velocity : array_like, shape (..., D)
        Mean LSB of the per-step increments of each element.
    final_position, final_velocity : array_like, broadcastable to (..., D)
        Magnitude bounding the final state of each element (its read-out LSB).
    reanchor_term : array_like, broadcastable to (..., D)
        Added to the position.

    Returns
    -------
    position, velocity : ndarray, shape (...)
    """
    pos = n_steps * np.asarray(mean_lsb_increment_position, dtype=np.float64) + lsb_bound(final_position, N)
    vel = n_steps * np.asarray(mean_lsb_increment_velocity, dtype=np.float64) + lsb_bound(final_velocity, N)
    return _norm(pos + reanchor_term), _norm(vel)


# --------------------------------------------------------------------------------------
# N-bit binary floating point emulator (exact, Fractions)


def _exp2_floor(q: Fraction) -> int:
    """floor(log2 |q|) for q != 0, exact."""
    q = abs(q)
    e = q.numerator.bit_length() - q.denominator.bit_length()
    # adjust so that 2**e <= q < 2**(e+1)
    if Fraction(2) ** e > q:
        e -= 1
    elif Fraction(2) ** (e + 1) <= q:
        e += 1
    return e


def round_bits(x, N: int, mode: str = "chop") -> Fraction:
    """Round ``x`` to an N-bit mantissa (exponent unbounded).

    ``mode="chop"`` drops the bits below the LSB (the paper's model: 115 -> 112 for N=4);
    ``mode="nearest"`` rounds to nearest, ties to even (IEEE; N=24 reproduces float32 for
    normal numbers).
    """
    q = Fraction(x)
    if q == 0:
        return Fraction(0)
    lsb = Fraction(2) ** (_exp2_floor(q) - N + 1)
    m = abs(q) / lsb
    if mode == "chop":
        k = math.floor(m)
    elif mode == "nearest":
        k = math.floor(m)
        r = m - k
        if r > Fraction(1, 2) or (r == Fraction(1, 2) and k % 2 == 1):
            k += 1
    else:
        raise ValueError(f"mode must be 'chop' or 'nearest', got {mode!r}")
    out = k * lsb  # rounding up to 2**(e+1) is representable, nothing to fix
    return out if q > 0 else -out


def add_bits(a, b, N: int, mode: str = "chop") -> Fraction:
    """Sum of two N-bit numbers as the paper's Fig. 1 describes it.

    The operand with the smaller exponent is right-shifted to the LSB of the larger one
    (bits below it are lost, ``mode="chop"``), then the sum is rounded to N bits.
    With ``mode="nearest"`` this is the IEEE correctly rounded sum.
    """
    a = round_bits(a, N, mode)
    b = round_bits(b, N, mode)
    if mode == "nearest":
        return round_bits(a + b, N, "nearest")
    if a == 0 or b == 0:
        return a + b
    big, small = (a, b) if abs(a) >= abs(b) else (b, a)
    lsb = Fraction(2) ** (_exp2_floor(big) - N + 1)
    small_al = (math.floor(abs(small) / lsb) * lsb) * (1 if small > 0 else -1)
    return round_bits(big + small_al, N, "chop")
