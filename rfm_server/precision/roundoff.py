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

:func:`roundoff_budget` is the per-step budget built from these (eqs. 29-30 in an intermediate
frame, eq. 11 summed over steps without); :func:`compensated_budget` its counterpart for
compensated summation (beyond the paper). Neither bounds the error of a simulation: they leave
out the rounding of the derivative evaluation and the growth of errors along the orbit.
:func:`roundoff_bound` (beyond the paper) adds both: every rounding of a step as an
independent error of at most half an LSB, carried to the end by the orbit's state transition
matrix (:func:`orbit_growth`), plus the truncation estimate carried the same way; it is the
bound the study's coverage check and the error monitor use.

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
    "roundoff_budget",
    "compensated_budget",
    "roundoff_bound",
    "orbit_growth",
    "BOUND_K",
    "SCHEMES",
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


def roundoff_budget(N, n_steps, *, mean_lsb_position=None, mean_lsb_velocity=None,
                   crit_position=None, crit_velocity=None, jumps_position=0, jumps_velocity=0,
                   frame_position=None, frame_velocity=None, reanchor_value=None):
    """Per-step round-off budget (position, velocity) of a state after ``n_steps`` steps: the
    paper's eqs. 26-30 summed, *not* a bound on the error (it leaves out the rounding of the
    derivative evaluation and the growth of errors over the orbit; :func:`roundoff_bound` is
    the bound).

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


def compensated_budget(N, n_steps, mean_lsb_increment_position, mean_lsb_increment_velocity,
                      final_position, final_velocity, reanchor_term=0.0):
    """Per-step round-off budget (position, velocity) with compensated (Kahan) summation (like
    :func:`roundoff_budget`, not a bound on the error).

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


#: the bound is ``BOUND_K`` standard deviations of the modelled round-off (plus the systematic terms).
#: A Gaussian error of any dimension exceeds 3 sigma of its total spread in less than 0.3 % of runs;
#: with 3 the study's smallest coverage over seeds 1, 2, 3 and 20240517 (400 runs) was 99.3-99.5 %
#: (plain float32 at 400 steps, float64), so 3.5 leaves a margin above the 99 % aim
BOUND_K = 3.5
#: the values of ``roundoff_bound(scheme=...)``
SCHEMES = ("plain", "if_analytic", "if_offset", "floor")
#: relative roundings counted per gravity evaluation, each uniform within half an LSB: the stage position
#: (twice: 1/r**2 doubles its relative error), r2, sqrt, two divisions, the product, and two for the frame's
#: position added to the stage position
GRAVITY_ROUNDINGS = 9
#: sum of the squared 5th-order Cash-Karp weights: independent errors of the six stage derivatives reach the
#: step's increment with this variance factor
STAGE_WEIGHT2 = float(sum(Fraction(n, d) ** 2 for n, d in ((37, 378), (250, 621), (125, 594), (512, 1771))))
#: variance of the roundings of the RK weighted sum of one element per step, in units of the increment's
#: rounding variance: 4 products (their squared weights, 0.30), 3 partial sums (0.25 + 0.5 + 1), the
#: product by dt (1), rounded up
SUM_ROUNDINGS = 3.1


def _var(X, N):
    """Variance of one rounding to nearest of values of magnitude ``X``: uniform within half an LSB."""
    return lsb_bound(X, N) ** 2 / 12.0


def orbit_growth(r0, v0, mu, t_end, n_samples=64):
    """Samples of a two-body orbit and its state transition matrices to the end.

    ``r0, v0`` (L, D) float64 initial states (D = 2 in the orbit's plane XY, or 3), ``t_end`` the
    time integrated. Returns ``(rs, vs, acc, phi)``: positions, velocities, accelerations at
    ``n_samples`` mid-interval times, each (S, L, D), and ``phi`` (S, L, 2D, 2D) =
    d(r, v)(t_end) / d(r, v)(t_s) by central differences of the float64 Kepler propagation.
    """
    from rfm_server.frames import kepler

    r0 = np.asarray(r0, dtype=np.float64)
    v0 = np.asarray(v0, dtype=np.float64)
    L, D = r0.shape
    pad = lambda a: a if D == 3 else np.concatenate([a, np.zeros(a.shape[:-1] + (3 - D,))], axis=-1)
    ts = (np.arange(n_samples) + 0.5) / n_samples * float(t_end)
    rs, vs = kepler.propagate(pad(r0)[None], pad(v0)[None], ts[:, None], mu)
    acc = kepler.acceleration(rs, mu)
    scale_r = np.linalg.norm(r0, axis=-1)[None, :]
    scale_v = np.linalg.norm(v0, axis=-1)[None, :]
    rem = (float(t_end) - ts)[:, None]
    # all 4D perturbed states in one propagation: axis 0 = (direction k, sign)
    K = 2 * D
    h = np.empty((K, n_samples, L))
    dR = np.zeros((K, 2) + rs.shape)
    dV = np.zeros((K, 2) + vs.shape)
    for k in range(K):
        h[k] = 1e-6 * (scale_r if k < D else scale_v)
        for j, sgn in enumerate((1.0, -1.0)):
            if k < D:
                dR[k, j, ..., k] = sgn * h[k]
            else:
                dV[k, j, ..., k - D] = sgn * h[k]
    rf, vf = kepler.propagate(rs + dR, vs + dV, np.broadcast_to(rem, (K, 2) + rem.shape), mu)
    out = np.concatenate([rf[..., :D], vf[..., :D]], axis=-1)  # (K, 2, S, L, 2D)
    phi = np.moveaxis((out[:, 0] - out[:, 1]) / (2 * h[..., None]), 0, -1)  # (S, L, 2D, 2D)
    return rs[..., :D], vs[..., :D], acc[..., :D], phi


def roundoff_bound(N, n_steps, dt, positions, velocities, accelerations, *, scheme="plain", kahan=False,
                   crit_position=None, crit_velocity=None, jumps_position=0.0, jumps_velocity=0.0,
                   reanchor="exact", growth=None, truncation=(0.0, 0.0), k=BOUND_K):
    """A bound (position, velocity) on the error of a state after ``n_steps`` steps of ``dt``
    (beyond the paper; :func:`roundoff_budget` is the paper's per-step budget).

    Model. Every rounding of a step is an independent error, uniform within half an LSB of the
    value rounded (variance ``LSB**2 / 12``); per step and element:

    * the state update ``x + inc`` (LSB of the state held: the heliocentric value without a
      frame, ``1.5 Cr_P`` / ``Cr_V`` in a frame; with Kahan summation instead two roundings of the
      increment; none for the ``floor``'s float64 state);
    * the weighted sum of the increment (:data:`SUM_ROUNDINGS` roundings of ``|x_dot| dt``);
    * the derivative evaluation, per stage, weighted by :data:`STAGE_WEIGHT2`: the position
      derivative's rounding (``|v|`` in the offset frame, ``fl(v_if + u)``, and without a frame;
      ``2 Cr_V`` in the analytic frame) times dt, and :data:`GRAVITY_ROUNDINGS` relative roundings
      of the acceleration times dt (for ``floor`` only the velocity's terms: its state and
      kinematics are float64);
    * per velocity jump, the re-anchoring of an analytic frame (eq. 28): two roundings of
      ``1.5 Cr_P`` (``reanchor="exact"``) or of the frame position ``|r|`` (``"paper"``);
      eq. 27 per position jump (0 for exact single-bit jumps) added linearly.

    Each error is carried to the end by the orbit's state transition matrix ``growth``
    (:func:`orbit_growth`; identity if None), the variances summed over the steps (the samples
    standing for equal shares of them), and the bound is ``k`` standard deviations of the total
    plus the systematic terms: the truncation estimates (sums of the magnitudes of the embedded
    estimates, position and velocity, from a float64 integration of the same initial states:
    computed from float32 stage derivatives they measure those derivatives' rounding, not the
    truncation) carried by the mean growth.

    Parameters
    ----------
    N : int or dtype
        Mantissa bits of the float arithmetic (24 for float32).
    n_steps, dt : int, float
        Steps taken and their size.
    positions, velocities, accelerations : array_like (S, ..., D)
        The trajectory (float64) at S sample times spread evenly over the steps.
    scheme : one of :data:`SCHEMES`
    kahan : bool
        Compensated summation of the state update.
    crit_position, crit_velocity : array_like (D,) or scalar
        Levels of the intermediate frame (schemes ``if_*``).
    jumps_position, jumps_velocity : array_like (..., D)
        Jumps made per element.
    reanchor : {"exact", "paper"}
        Re-anchoring of the analytic frame at velocity jumps.
    growth : array_like (S, ..., 2D, 2D), optional
        State transition matrices from each sample time to the end.
    truncation : (array_like (...), array_like (...))
        Truncation estimates of position and velocity.
    k : float
        Standard deviations of the bound (:data:`BOUND_K`).

    Returns
    -------
    position, velocity : ndarray (...)
    """
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    N = _n_of(N)
    rs = np.abs(np.asarray(positions, dtype=np.float64))
    vs = np.abs(np.asarray(velocities, dtype=np.float64))
    ac = np.abs(np.asarray(accelerations, dtype=np.float64))
    S, D = rs.shape[0], rs.shape[-1]
    u2 = 2.0 ** (-2 * N)  # unit round-off squared
    a_norm = np.linalg.norm(ac, axis=-1, keepdims=True)
    in_if = scheme.startswith("if_")
    if in_if:
        cp = np.broadcast_to(np.asarray(crit_position, dtype=np.float64), (D,))
        cv = np.broadcast_to(np.asarray(crit_velocity, dtype=np.float64), (D,))
    # position derivative and increment magnitudes
    xdot = (2.0 * cv + 0.0 * vs) if scheme == "if_analytic" else vs
    inc_x, inc_u = xdot * dt, ac * dt
    if scheme == "floor":  # float64 state and kinematics: only the velocity's float32 terms below
        var_x = np.zeros_like(rs)
        var_u = np.zeros_like(vs)
        inc_x = xdot = 0.0 * vs
    elif kahan:
        var_x = 2 * _var(inc_x, N)
        var_u = 2 * _var(inc_u, N)
    elif in_if:
        var_x = _var(1.5 * cp + 0.0 * rs, N)
        var_u = _var(cv + 0.0 * vs, N)
    else:
        var_x = _var(rs, N)
        var_u = _var(vs, N)
    var_x = var_x + SUM_ROUNDINGS * _var(inc_x, N) + STAGE_WEIGHT2 * dt * dt * _var(xdot, N)
    var_u = var_u + SUM_ROUNDINGS * _var(inc_u, N) + STAGE_WEIGHT2 * (a_norm * dt) ** 2 * GRAVITY_ROUNDINGS * u2 / 3.0
    kv = np.asarray(jumps_velocity, dtype=np.float64)
    kp = np.asarray(jumps_position, dtype=np.float64)
    var_jump = np.zeros_like(rs)
    sys_x = np.zeros(rs.shape[1:])
    if scheme == "if_analytic":
        held = 1.5 * cp + 0.0 * rs if reanchor == "exact" else np.linalg.norm(rs, axis=-1, keepdims=True) + 0.0 * rs
        var_jump = 2 * _var(held, N)
        if reanchor != "exact":  # the float32 time since the anchor, |v| LSB(tau) / 2
            tau = n_steps * dt / np.maximum(kv, 1.0)
            var_jump = var_jump + 2 * vs ** 2 * _var(tau, N)
        var_jump = var_jump * kv / n_steps  # per step, the jumps spread evenly
    if in_if:
        sys_x = update_term(np.max(rs, axis=0), cp, N) * kp
    var_x = var_x + var_jump
    if growth is None:
        eye = np.eye(2 * D)
        phi = np.broadcast_to(eye, rs.shape[:-1] + (2 * D, 2 * D))
    else:
        phi = np.asarray(growth, dtype=np.float64)
    col2 = phi ** 2  # (S, ..., 2D, 2D): row i (final), column j (injected)
    w = n_steps / S
    var_in = np.concatenate([var_x, var_u], axis=-1)[..., None, :]  # (S, ..., 1, 2D)
    tot = w * np.sum(col2 * var_in, axis=0)  # (..., 2D, 2D) summed over samples
    var_pos = np.sum(tot[..., :D, :], axis=(-2, -1))
    var_vel = np.sum(tot[..., D:, :], axis=(-2, -1))
    g = np.mean(np.linalg.norm(phi.reshape(phi.shape[:-2] + (2, D, 2, D)), axis=(-3, -1)), axis=0)  # (..., 2, 2)
    tp = np.asarray(truncation[0], dtype=np.float64)
    tv = np.asarray(truncation[1], dtype=np.float64)
    sysx = np.linalg.norm(np.broadcast_to(sys_x, rs.shape[1:]), axis=-1)
    pos = k * np.sqrt(var_pos) + g[..., 0, 0] * (tp + sysx) + g[..., 0, 1] * tv
    vel = k * np.sqrt(var_vel) + g[..., 1, 0] * (tp + sysx) + g[..., 1, 1] * tv
    return pos, vel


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
