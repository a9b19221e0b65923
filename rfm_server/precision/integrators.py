"""Fixed-step Cash-Karp RK5 for two-body motion, float32 or float64, vectorised over lanes.

A *lane* is one independent simulation run (one spacecraft). The integrator advances many
lanes at once, either with plain numpy (steps outer, lanes vectorised) or with a compiled
numba kernel (lanes outer, steps inner). Both perform exactly the same IEEE operations in
the same order, so their float32 results are bit-identical (tested).

State of a lane (arrays of shape ``(L, D)``, ``D`` = 2 or 3, dtype float32 or float64):

``x``  position of the vehicle relative to its intermediate frame (IF), length unit
``u``  velocity of the vehicle relative to the IF, length unit / time unit
``p_if``  IF position anchor relative to the navigation frame (exact, multiple of the
       position critical level)
``v_if``  IF velocity relative to the navigation frame (exact, multiple of the velocity
       critical level)
``n_anchor``  step index at which ``p_if`` was last re-anchored (int64)

Without intermediate frames ``p_if = v_if = 0`` and ``x, u`` are the heliocentric state.
With them the IF position at time t is analytic, ``P_IF(t) = p_if + v_if (t - n_anchor dt)``
(the paper's preferred variant, "position determined analytically from velocity").

Precision choices (all in the state dtype unless said):

* Each RK stage needs the full heliocentric position for gravity:
  ``r = fl(fl(p_if + fl(v_if * fl(tau))) + x_stage)`` with ``tau`` the stage time since the
  anchor, computed in float64 from the integer step count and rounded once to the state dtype.
  This sum is a derivative evaluation only: its rounding never accumulates in the state.
* Time is never accumulated: ``t_n = n * dt`` in float64 from the integer step count ``n``.
* Jumps (paper eqs. 22-23) add/subtract single-bit powers of two, exact in float32.
* At a velocity jump the IF's analytic position is re-anchored at the current time. The new
  anchor is the continuous value ``p_if + v_if (t - t_anchor)`` (float64, once per jump) rounded to
  a multiple of the position level, so it stays exact; the remainder (at most half a level) is
  moved into the vehicle's ``x`` (one float32 rounding of a small number). With
  ``exact_reanchor=False`` the paper's lossy variant is used instead: the anchor is rounded to
  the state dtype and its round-off (eq. 28) is kept by the frame.
* Gravity ``a = g r`` with ``g = -((mu / r2) / rn)``, ``r2 = sum r_d**2`` summed in index order,
  ``rn = sqrt(r2)``: dividing twice instead of by ``r2 * rn`` avoids float32 overflow in metric
  units (``|r|**3`` of 50 AU in metres is 4e38 > float32 max 3.4e38).
* Compensated (Kahan) summation of the state update: ``y = inc - c; t = s + y;
  c = (t - s) - y; s = t``.

No fused multiply-add: the numba kernel is compiled with ``fastmath=False``, which emits no
LLVM fast-math flags (in particular no ``contract``); LLVM's default ``-fp-contract`` for
numba's target machine does not fuse separate ``fmul``/``fadd`` instructions. This is checked
by a test that looks for FMA instructions in the kernel's assembly and by bit-identity with
the numpy path (numpy ufuncs round every operation separately).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numba
import numpy as np

__all__ = [
    "CASH_KARP",
    "tableau",
    "Lanes",
    "make_lanes",
    "integrate",
    "nav_state",
    "rk5_step_f64",
]

# --------------------------------------------------------------------------------------
# Cash-Karp tableau (Numerical Recipes, 2nd ed., sec. 16.2), exact rationals
F = Fraction
CASH_KARP = dict(
    c=[F(0), F(1, 5), F(3, 10), F(3, 5), F(1), F(7, 8)],
    a=[
        [],
        [F(1, 5)],
        [F(3, 40), F(9, 40)],
        [F(3, 10), F(-9, 10), F(6, 5)],
        [F(-11, 54), F(5, 2), F(-70, 27), F(35, 27)],
        [F(1631, 55296), F(175, 512), F(575, 13824), F(44275, 110592), F(253, 4096)],
    ],
    b5=[F(37, 378), F(0), F(250, 621), F(125, 594), F(0), F(512, 1771)],
    b4=[F(2825, 27648), F(0), F(18575, 48384), F(13525, 55296), F(277, 14336), F(1, 4)],
)


def _to_dtype(q: Fraction, dtype) -> Fraction:
    """Nearest value of ``dtype`` to the rational ``q``, as an exact Fraction."""
    if q == 0:
        return Fraction(0)
    # float(q) is correctly rounded to float64; for float32 round the exact rational again
    f64 = float(q)
    if dtype is np.float64:
        return Fraction(f64)
    f32 = np.float32(f64)
    # fix double rounding: choose the float32 neighbour nearest to q exactly
    cands = [np.nextafter(f32, np.float32(-np.inf)), f32, np.nextafter(f32, np.float32(np.inf))]
    return min((Fraction(float(c)) for c in cands), key=lambda c: abs(c - q))


def _fit_sum(values: list[Fraction], target: Fraction, dtype) -> list[Fraction]:
    """Round ``values`` to ``dtype`` and adjust them so their exact sum equals ``target``.

    ``target`` must itself be a value of ``dtype``. Entries that are exactly zero stay zero.
    The residual is pushed greedily into the entries of smallest magnitude first (they have
    the finest spacing), each by a round-to-nearest addition, until the exact sum matches.
    """
    out = [_to_dtype(v, dtype) for v in values]
    order = sorted((k for k, v in enumerate(out) if v != 0), key=lambda k: abs(out[k]))
    for _ in range(8):
        resid = target - sum(out, Fraction(0))
        if resid == 0:
            return out
        for k in order:
            resid = target - sum(out, Fraction(0))
            if resid == 0:
                break
            out[k] = _to_dtype(out[k] + resid, dtype)
    if target - sum(out, Fraction(0)) != 0:
        raise ArithmeticError(f"could not fit weights {values} to sum {target} in {dtype}")
    return out


def tableau(dtype=np.float32) -> dict:
    """Cash-Karp coefficients in ``dtype`` with exact consistency.

    Returns a dict of numpy arrays (dtype ``dtype``):

    ``c`` (6,)  nodes, each the value of ``dtype`` nearest to the exact node;
    ``a`` (6, 6) lower-triangular stage matrix; every row sums *exactly* (as rationals) to
        its node ``c[i]``;
    ``b`` (6,)  5th-order weights, summing exactly to 1;
    ``e`` (6,)  error weights ``b5 - b4`` (embedded 4th-order estimate), summing exactly to 0;
    plus ``*_frac`` entries with the same values as lists of Fractions (for tests).
    """
    dtype = np.float32 if np.dtype(dtype) == np.float32 else np.float64
    ck = CASH_KARP
    c = [_to_dtype(q, dtype) for q in ck["c"]]
    a = [[Fraction(0)] * 6 for _ in range(6)]
    for i in range(1, 6):
        row = _fit_sum(ck["a"][i], c[i], dtype)
        a[i][: len(row)] = row
    b = _fit_sum(ck["b5"], Fraction(1), dtype)
    e_exact = [p - q for p, q in zip(ck["b5"], ck["b4"])]
    e = _fit_sum(e_exact, Fraction(0), dtype)
    as_arr = lambda vals: np.array([float(v) for v in vals], dtype=dtype)
    return dict(
        c=as_arr(c),
        a=np.array([[float(v) for v in row] for row in a], dtype=dtype),
        b=as_arr(b),
        e=as_arr(e),
        c_frac=c,
        a_frac=a,
        b_frac=b,
        e_frac=e,
    )


_TAB = {np.float32: None, np.float64: None}


def _tab(dtype):
    key = np.float32 if np.dtype(dtype) == np.float32 else np.float64
    if _TAB[key] is None:
        _TAB[key] = tableau(key)
    return _TAB[key]


# --------------------------------------------------------------------------------------
@dataclass
class Lanes:
    """State of L independent runs (see module docstring). All arrays shape (L, D)."""

    x: np.ndarray
    u: np.ndarray
    p_if: np.ndarray
    v_if: np.ndarray
    n_anchor: np.ndarray  # int64
    k_pos: np.ndarray  # int64, position jumps per element (k_P,j)
    k_vel: np.ndarray  # int64, velocity jumps per element (k_V,j)
    comp_x: np.ndarray  # Kahan compensation of x
    comp_u: np.ndarray  # Kahan compensation of u
    trunc: np.ndarray  # (L, 2) float64: sum over steps of |embedded error| (pos, vel)
    n: int = 0  # steps done (time t = n * dt, float64)

    @property
    def dtype(self):
        return self.x.dtype

    def copy(self) -> "Lanes":
        return Lanes(**{k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()})


def make_lanes(r0, v0, dtype=np.float32, crit_pos=None, crit_vel=None) -> Lanes:
    """Lanes at step 0 from initial states.

    Parameters
    ----------
    r0, v0 : array_like, shape (L, D)
        Initial heliocentric position / velocity; converted to ``dtype`` (this rounding
        *defines* the initial state of the run).
    crit_pos, crit_vel : array_like, shape (D,), optional
        Critical levels (powers of two). If given, an intermediate frame is created at the
        start: its anchor is the initial state rounded to the nearest multiple of the level
        (exact), and the vehicle's IF-relative state is the exact remainder, so the
        represented initial state is unchanged.
    """
    r0 = np.asarray(r0).astype(dtype)
    v0 = np.asarray(v0).astype(dtype)
    L, D = r0.shape
    z = np.zeros((L, D), dtype=dtype)
    zi = np.zeros((L, D), dtype=np.int64)
    if crit_pos is not None:
        from rfm_server.precision.levels import split_exact

        p_if, x = split_exact(r0, np.asarray(crit_pos, dtype=dtype))
        v_if, u = split_exact(v0, np.asarray(crit_vel, dtype=dtype))
    else:
        p_if, v_if, x, u = z.copy(), z.copy(), r0.copy(), v0.copy()
    return Lanes(x, u, p_if, v_if, zi.copy(), zi.copy(), zi.copy(), z.copy(), z.copy(),
                 np.zeros((L, 2)), 0)


def nav_state(lanes: Lanes, dt: float):
    """Float64 heliocentric state ``(r, v)`` of each lane at its current time ``n dt``.

    Read-out (not simulation): ``P_IF(t) + x`` evaluated in float64.
    """
    tau = (lanes.n - lanes.n_anchor).astype(np.float64) * dt
    r = lanes.p_if.astype(np.float64) + lanes.v_if.astype(np.float64) * tau + lanes.x.astype(np.float64)
    v = lanes.v_if.astype(np.float64) + lanes.u.astype(np.float64)
    return r, v


# --------------------------------------------------------------------------------------
# numpy path: steps outer, lanes vectorised


def _gravity_np(r, mu):
    D = r.shape[1]
    r2 = r[:, 0] * r[:, 0]
    for d in range(1, D):
        r2 = r2 + r[:, d] * r[:, d]
    rn = np.sqrt(r2)
    g = -((mu / r2) / rn)
    return g[:, None] * r


def _integrate_numpy(s: Lanes, dt, n_steps, mu, kahan, use_if, crit_pos, crit_vel,
                     track_trunc, exact_reanchor):
    dt_ = s.dtype.type
    T = _tab(s.dtype)
    A, B, C, E = T["a"], T["b"], T["c"], T["e"]
    c64 = C.astype(np.float64)
    dts = dt_(dt)
    mu_s = dt_(mu)
    L, D = s.x.shape
    kx = np.empty((6, L, D), dtype=s.dtype)
    ku = np.empty((6, L, D), dtype=s.dtype)
    bidx = [j for j in range(6) if B[j] != 0]
    eidx = [j for j in range(6) if E[j] != 0]
    x, u = s.x, s.u
    for n in range(s.n, s.n + n_steps):
        if use_if:
            base64 = (n - s.n_anchor).astype(np.float64)
        for i in range(6):
            if i == 0:
                xs, us = x, u
            else:
                accx = A[i, 0] * kx[0]
                accu = A[i, 0] * ku[0]
                for j in range(1, i):
                    accx = accx + A[i, j] * kx[j]
                    accu = accu + A[i, j] * ku[j]
                xs = x + dts * accx
                us = u + dts * accu
            if use_if:
                tau = ((base64 + c64[i]) * dt).astype(s.dtype)
                r = (s.p_if + s.v_if * tau) + xs
            else:
                r = xs
            kx[i] = us
            ku[i] = _gravity_np(r, mu_s)
        incx = B[bidx[0]] * kx[bidx[0]]
        incu = B[bidx[0]] * ku[bidx[0]]
        for j in bidx[1:]:
            incx = incx + B[j] * kx[j]
            incu = incu + B[j] * ku[j]
        incx = dts * incx
        incu = dts * incu
        if track_trunc:
            ex = E[eidx[0]] * kx[eidx[0]]
            eu = E[eidx[0]] * ku[eidx[0]]
            for j in eidx[1:]:
                ex = ex + E[j] * kx[j]
                eu = eu + E[j] * ku[j]
            ex = (dts * ex).astype(np.float64)
            eu = (dts * eu).astype(np.float64)
            s.trunc[:, 0] += np.sqrt(np.sum(ex * ex, axis=1))
            s.trunc[:, 1] += np.sqrt(np.sum(eu * eu, axis=1))
        if kahan:
            y = incx - s.comp_x
            t = x + y
            s.comp_x[...] = (t - x) - y
            x = t
            y = incu - s.comp_u
            t = u + y
            s.comp_u[...] = (t - u) - y
            u = t
        else:
            x = x + incx
            u = u + incu
        if use_if:
            # velocity jumps first (re-anchoring the analytic IF position), then position
            for d in range(D):
                cv = crit_vel[d]
                cp = crit_pos[d]
                up = u[:, d] >= cv
                un = u[:, d] <= -cv
                m = up | un
                if np.any(m):
                    idx = np.nonzero(m)[0]
                    tau64 = (n + 1 - s.n_anchor[idx, d]).astype(np.float64) * dt
                    pa = s.p_if[idx, d]
                    va = s.v_if[idx, d]
                    if exact_reanchor:
                        S = pa.astype(np.float64) + va.astype(np.float64) * tau64
                        cp64 = np.float64(cp)
                        pnew = (np.floor(S / cp64 + 0.5) * cp64).astype(s.dtype)
                        delta = (S - pnew.astype(np.float64)).astype(s.dtype)
                        x[idx, d] = x[idx, d] + delta
                    else:
                        pnew = pa + va * tau64.astype(s.dtype)
                    s.p_if[idx, d] = pnew
                    s.n_anchor[idx, d] = n + 1
                    sg = np.where(up[idx], cv, -cv).astype(s.dtype)
                    s.v_if[idx, d] = va + sg
                    u[idx, d] = u[idx, d] - sg
                    s.k_vel[idx, d] += 1
                xp = x[:, d] >= cp
                xn = x[:, d] <= -cp
                m = xp | xn
                if np.any(m):
                    idx = np.nonzero(m)[0]
                    sg = np.where(xp[idx], cp, -cp).astype(s.dtype)
                    s.p_if[idx, d] = s.p_if[idx, d] + sg
                    x[idx, d] = x[idx, d] - sg
                    s.k_pos[idx, d] += 1
    s.x[...] = x
    s.u[...] = u
    s.n += n_steps


# --------------------------------------------------------------------------------------
# numba kernel: lanes outer, steps inner; identical operation order


# compile options of the kernel: no fast-math flags at all (hence no 'contract', no FMA),
# numpy error model (no zero-division checks), no bounds checks
KERNEL_OPTIONS = dict(fastmath=False, error_model="numpy", boundscheck=False)


@numba.njit(cache=True, **KERNEL_OPTIONS)
def _kernel(x, u, p_if, v_if, n_anchor, k_pos, k_vel, comp_x, comp_u, trunc,
            n0, n_steps, dt, dts_a, mu_a, A, B, C, E, crit_pos, crit_vel,
            kahan, use_if, track_trunc, exact_reanchor):
    L, D = x.shape
    dts = dts_a[0]
    mu = mu_a[0]
    cast = np.empty(1, dtype=x.dtype)  # scratch for rounding float64 -> state dtype
    kx = np.empty((6, D), dtype=x.dtype)
    ku = np.empty((6, D), dtype=x.dtype)
    xs = np.empty(D, dtype=x.dtype)
    us = np.empty(D, dtype=x.dtype)
    r = np.empty(D, dtype=x.dtype)
    xl = np.empty(D, dtype=x.dtype)
    ul = np.empty(D, dtype=x.dtype)
    nb = 0
    bidx = np.empty(6, dtype=np.int64)
    for j in range(6):
        if B[j] != 0:
            bidx[nb] = j
            nb += 1
    ne = 0
    eidx = np.empty(6, dtype=np.int64)
    for j in range(6):
        if E[j] != 0:
            eidx[ne] = j
            ne += 1
    for lane in range(L):
        for d in range(D):
            xl[d] = x[lane, d]
            ul[d] = u[lane, d]
        for n in range(n0, n0 + n_steps):
            for i in range(6):
                for d in range(D):
                    if i == 0:
                        xs[d] = xl[d]
                        us[d] = ul[d]
                    else:
                        accx = A[i, 0] * kx[0, d]
                        accu = A[i, 0] * ku[0, d]
                        for j in range(1, i):
                            accx = accx + A[i, j] * kx[j, d]
                            accu = accu + A[i, j] * ku[j, d]
                        xs[d] = xl[d] + dts * accx
                        us[d] = ul[d] + dts * accu
                    if use_if:
                        cast[0] = (np.float64(n - n_anchor[lane, d]) + np.float64(C[i])) * dt
                        r[d] = (p_if[lane, d] + v_if[lane, d] * cast[0]) + xs[d]
                    else:
                        r[d] = xs[d]
                r2 = r[0] * r[0]
                for d in range(1, D):
                    r2 = r2 + r[d] * r[d]
                rn = np.sqrt(r2)
                g = -((mu / r2) / rn)
                for d in range(D):
                    kx[i, d] = us[d]
                    ku[i, d] = g * r[d]
            et_x = 0.0
            et_u = 0.0
            for d in range(D):
                j0 = bidx[0]
                incx = B[j0] * kx[j0, d]
                incu = B[j0] * ku[j0, d]
                for jj in range(1, nb):
                    j = bidx[jj]
                    incx = incx + B[j] * kx[j, d]
                    incu = incu + B[j] * ku[j, d]
                incx = dts * incx
                incu = dts * incu
                if track_trunc:
                    j0 = eidx[0]
                    ex = E[j0] * kx[j0, d]
                    eu = E[j0] * ku[j0, d]
                    for jj in range(1, ne):
                        j = eidx[jj]
                        ex = ex + E[j] * kx[j, d]
                        eu = eu + E[j] * ku[j, d]
                    ex64 = np.float64(dts * ex)
                    eu64 = np.float64(dts * eu)
                    et_x += ex64 * ex64
                    et_u += eu64 * eu64
                if kahan:
                    y = incx - comp_x[lane, d]
                    t = xl[d] + y
                    comp_x[lane, d] = (t - xl[d]) - y
                    xl[d] = t
                    y = incu - comp_u[lane, d]
                    t = ul[d] + y
                    comp_u[lane, d] = (t - ul[d]) - y
                    ul[d] = t
                else:
                    xl[d] = xl[d] + incx
                    ul[d] = ul[d] + incu
            if track_trunc:
                trunc[lane, 0] += np.sqrt(et_x)
                trunc[lane, 1] += np.sqrt(et_u)
            if use_if:
                for d in range(D):
                    cv = crit_vel[d]
                    cp = crit_pos[d]
                    if ul[d] >= cv or ul[d] <= -cv:
                        tau64 = np.float64(n + 1 - n_anchor[lane, d]) * dt
                        pa = p_if[lane, d]
                        va = v_if[lane, d]
                        if exact_reanchor:
                            S = np.float64(pa) + np.float64(va) * tau64
                            cp64 = np.float64(cp)
                            cast[0] = np.floor(S / cp64 + 0.5) * cp64
                            pnew = cast[0]
                            cast[0] = S - np.float64(pnew)
                            xl[d] = xl[d] + cast[0]
                        else:
                            cast[0] = tau64
                            pnew = pa + va * cast[0]
                        p_if[lane, d] = pnew
                        n_anchor[lane, d] = n + 1
                        if ul[d] >= cv:
                            v_if[lane, d] = va + cv
                            ul[d] = ul[d] - cv
                        else:
                            v_if[lane, d] = va - cv
                            ul[d] = ul[d] + cv
                        k_vel[lane, d] += 1
                    if xl[d] >= cp:
                        p_if[lane, d] = p_if[lane, d] + cp
                        xl[d] = xl[d] - cp
                        k_pos[lane, d] += 1
                    elif xl[d] <= -cp:
                        p_if[lane, d] = p_if[lane, d] - cp
                        xl[d] = xl[d] + cp
                        k_pos[lane, d] += 1
        for d in range(D):
            x[lane, d] = xl[d]
            u[lane, d] = ul[d]


def integrate(lanes: Lanes, dt: float, n_steps: int, mu: float, *, kahan: bool = False,
              crit_pos=None, crit_vel=None, backend: str = "numba",
              track_trunc: bool = True, exact_reanchor: bool = True) -> Lanes:
    """Advance all lanes by ``n_steps`` fixed RK5 steps of ``dt`` (in place; returns lanes).

    Parameters
    ----------
    lanes : Lanes
        State, modified in place; ``lanes.n`` is advanced by ``n_steps``.
    dt : float
        Time step (time unit), float64, and exactly representable in the state dtype (the
        state update multiplies by ``dt`` in that dtype, the frame's analytic position and the
        time line use it in float64: both must be the same number). Stage and step times are
        ``(n + c_i) dt`` in float64.
    mu : float
        Gravitational parameter (length^3 / time^2), rounded to the state dtype.
    kahan : bool
        Compensated summation of the state update.
    crit_pos, crit_vel : array_like (D,), optional
        Critical levels of the intermediate frame (powers of two, state dtype). Given =>
        intermediate frames are used (the lanes must have been made with the same levels).
    backend : {"numba", "numba_scalar", "numpy"}
        Compiled kernel vectorised over lanes (SIMD, default), compiled scalar kernel (one
        lane at a time), or plain numpy; all three give bit-identical results.
    track_trunc : bool
        Accumulate the embedded (4th-order) error estimate ``|dt sum e_i k_i|`` per step in
        ``lanes.trunc`` (float64), the truncation estimate.
    exact_reanchor : bool
        At velocity jumps, keep the IF anchor exact and move the remainder into ``x``
        (default), or round the anchor (the paper's lossy variant, eq. 28).
    """
    if float(lanes.dtype.type(dt)) != float(dt):
        raise ValueError(
            f"dt = {dt!r} is not exactly representable in {lanes.dtype}: the state update would "
            f"integrate a different time than n*dt; pass dt = float(np.{lanes.dtype}(dt))"
        )
    use_if = crit_pos is not None
    D = lanes.x.shape[1]
    cp = np.asarray(crit_pos if use_if else np.zeros(D), dtype=lanes.dtype).reshape(D)
    cv = np.asarray(crit_vel if use_if else np.zeros(D), dtype=lanes.dtype).reshape(D)
    if backend == "numpy":
        _integrate_numpy(lanes, float(dt), int(n_steps), mu, kahan, use_if, cp, cv,
                         track_trunc, exact_reanchor)
        return lanes
    kernels = {"numba": _kernel_vec, "numba_scalar": _kernel}
    if backend not in kernels:
        raise ValueError(f"backend must be 'numba', 'numba_scalar' or 'numpy', got {backend!r}")
    T = _tab(lanes.dtype)
    kernels[backend](lanes.x, lanes.u, lanes.p_if, lanes.v_if, lanes.n_anchor, lanes.k_pos,
            lanes.k_vel, lanes.comp_x, lanes.comp_u, lanes.trunc,
            int(lanes.n), int(n_steps), float(dt),
            np.array([dt], dtype=lanes.dtype), np.array([mu], dtype=lanes.dtype),
            T["a"], T["b"], T["c"], T["e"], cp, cv,
            bool(kahan), bool(use_if), bool(track_trunc), bool(exact_reanchor))
    lanes.n += int(n_steps)
    return lanes


def rk5_step_f64(f, t, y, dt):
    """One exact-coefficient Cash-Karp step in float64 for a general ODE ``y' = f(t, y)``.

    Returns ``(y_new, err)`` where ``err`` is the embedded 4th-order error estimate.
    Used for order-of-convergence checks.
    """
    T = _tab(np.float64)
    A, B, C, E = T["a"], T["b"], T["c"], T["e"]
    k = []
    for i in range(6):
        yi = y + dt * sum((A[i, j] * k[j] for j in range(i)), np.zeros_like(y))
        k.append(f(t + C[i] * dt, yi))
    y_new = y + dt * sum(B[j] * k[j] for j in range(6))
    err = dt * sum(E[j] * k[j] for j in range(6))
    return y_new, err


# --------------------------------------------------------------------------------------
# numba kernel, SIMD over lanes: steps outer, lanes inner in blocks (structure-of-arrays),
# so that LLVM vectorises each elementwise lane loop (sqrt and division included: both are
# correctly rounded IEEE operations in their packed forms too). Same operations, same order
# per lane as the other two paths, hence bit-identical.

_BLOCK = 64


@numba.njit(cache=True, **KERNEL_OPTIONS)
def _kernel_vec(x, u, p_if, v_if, n_anchor, k_pos, k_vel, comp_x, comp_u, trunc,
                n0, n_steps, dt, dts_a, mu_a, A, B, C, E, crit_pos, crit_vel,
                kahan, use_if, track_trunc, exact_reanchor):
    L, D = x.shape
    dts = dts_a[0]
    mu = mu_a[0]
    ft = x.dtype
    nb = 0
    bidx = np.empty(6, dtype=np.int64)
    for j in range(6):
        if B[j] != 0:
            bidx[nb] = j
            nb += 1
    ne = 0
    eidx = np.empty(6, dtype=np.int64)
    for j in range(6):
        if E[j] != 0:
            eidx[ne] = j
            ne += 1
    Bk = _BLOCK
    xb = np.empty((D, Bk), dtype=ft)
    ub = np.empty((D, Bk), dtype=ft)
    cxb = np.empty((D, Bk), dtype=ft)
    cub = np.empty((D, Bk), dtype=ft)
    pb = np.empty((D, Bk), dtype=ft)
    vb = np.empty((D, Bk), dtype=ft)
    nab = np.empty((D, Bk), dtype=np.int64)
    kx = np.empty((6, D, Bk), dtype=ft)
    ku = np.empty((6, D, Bk), dtype=ft)
    rr = np.empty((D, Bk), dtype=ft)
    tau = np.empty(Bk, dtype=ft)
    r2 = np.empty(Bk, dtype=ft)
    g = np.empty(Bk, dtype=ft)
    incx = np.empty(Bk, dtype=ft)
    incu = np.empty(Bk, dtype=ft)
    etx = np.empty(Bk, dtype=np.float64)
    etu = np.empty(Bk, dtype=np.float64)
    cast = np.empty(1, dtype=ft)
    for l0 in range(0, L, Bk):
        nl = min(Bk, L - l0)
        for d in range(D):
            for l in range(nl):
                xb[d, l] = x[l0 + l, d]
                ub[d, l] = u[l0 + l, d]
                cxb[d, l] = comp_x[l0 + l, d]
                cub[d, l] = comp_u[l0 + l, d]
                pb[d, l] = p_if[l0 + l, d]
                vb[d, l] = v_if[l0 + l, d]
                nab[d, l] = n_anchor[l0 + l, d]
        for n in range(n0, n0 + n_steps):
            for i in range(6):
                for d in range(D):
                    if i == 0:
                        for l in range(nl):
                            rr[d, l] = xb[d, l]
                            kx[0, d, l] = ub[d, l]
                    else:
                        a0 = A[i, 0]
                        for l in range(nl):
                            incx[l] = a0 * kx[0, d, l]
                            incu[l] = a0 * ku[0, d, l]
                        for j in range(1, i):
                            aj = A[i, j]
                            for l in range(nl):
                                incx[l] = incx[l] + aj * kx[j, d, l]
                                incu[l] = incu[l] + aj * ku[j, d, l]
                        for l in range(nl):
                            rr[d, l] = xb[d, l] + dts * incx[l]
                            kx[i, d, l] = ub[d, l] + dts * incu[l]
                    if use_if:
                        ci = np.float64(C[i])
                        for l in range(nl):
                            tau[l] = (np.float64(n - nab[d, l]) + ci) * dt
                        for l in range(nl):
                            rr[d, l] = (pb[d, l] + vb[d, l] * tau[l]) + rr[d, l]
                for l in range(nl):
                    r2[l] = rr[0, l] * rr[0, l]
                for d in range(1, D):
                    for l in range(nl):
                        r2[l] = r2[l] + rr[d, l] * rr[d, l]
                for l in range(nl):
                    g[l] = -((mu / r2[l]) / np.sqrt(r2[l]))
                for d in range(D):
                    for l in range(nl):
                        ku[i, d, l] = g[l] * rr[d, l]
            if track_trunc:
                for l in range(nl):
                    etx[l] = 0.0
                    etu[l] = 0.0
            for d in range(D):
                j0 = bidx[0]
                b0 = B[j0]
                for l in range(nl):
                    incx[l] = b0 * kx[j0, d, l]
                    incu[l] = b0 * ku[j0, d, l]
                for jj in range(1, nb):
                    j = bidx[jj]
                    bj = B[j]
                    for l in range(nl):
                        incx[l] = incx[l] + bj * kx[j, d, l]
                        incu[l] = incu[l] + bj * ku[j, d, l]
                for l in range(nl):
                    incx[l] = dts * incx[l]
                    incu[l] = dts * incu[l]
                if track_trunc:
                    j0 = eidx[0]
                    e0 = E[j0]
                    for l in range(nl):
                        rr[d, l] = e0 * kx[j0, d, l]
                        tau[l] = e0 * ku[j0, d, l]
                    for jj in range(1, ne):
                        j = eidx[jj]
                        ej = E[j]
                        for l in range(nl):
                            rr[d, l] = rr[d, l] + ej * kx[j, d, l]
                            tau[l] = tau[l] + ej * ku[j, d, l]
                    for l in range(nl):
                        ex64 = np.float64(dts * rr[d, l])
                        eu64 = np.float64(dts * tau[l])
                        etx[l] += ex64 * ex64
                        etu[l] += eu64 * eu64
                if kahan:
                    for l in range(nl):
                        y = incx[l] - cxb[d, l]
                        t = xb[d, l] + y
                        cxb[d, l] = (t - xb[d, l]) - y
                        xb[d, l] = t
                        y = incu[l] - cub[d, l]
                        t = ub[d, l] + y
                        cub[d, l] = (t - ub[d, l]) - y
                        ub[d, l] = t
                else:
                    for l in range(nl):
                        xb[d, l] = xb[d, l] + incx[l]
                        ub[d, l] = ub[d, l] + incu[l]
            if track_trunc:
                for l in range(nl):
                    trunc[l0 + l, 0] += np.sqrt(etx[l])
                    trunc[l0 + l, 1] += np.sqrt(etu[l])
            if use_if:
                for d in range(D):
                    cv = crit_vel[d]
                    cp = crit_pos[d]
                    for l in range(nl):
                        ul = ub[d, l]
                        if ul >= cv or ul <= -cv:
                            tau64 = np.float64(n + 1 - nab[d, l]) * dt
                            pa = pb[d, l]
                            va = vb[d, l]
                            if exact_reanchor:
                                S = np.float64(pa) + np.float64(va) * tau64
                                cp64 = np.float64(cp)
                                cast[0] = np.floor(S / cp64 + 0.5) * cp64
                                pnew = cast[0]
                                cast[0] = S - np.float64(pnew)
                                xb[d, l] = xb[d, l] + cast[0]
                            else:
                                cast[0] = tau64
                                pnew = pa + va * cast[0]
                            pb[d, l] = pnew
                            nab[d, l] = n + 1
                            if ul >= cv:
                                vb[d, l] = va + cv
                                ub[d, l] = ul - cv
                            else:
                                vb[d, l] = va - cv
                                ub[d, l] = ul + cv
                            k_vel[l0 + l, d] += 1
                        xl = xb[d, l]
                        if xl >= cp:
                            pb[d, l] = pb[d, l] + cp
                            xb[d, l] = xl - cp
                            k_pos[l0 + l, d] += 1
                        elif xl <= -cp:
                            pb[d, l] = pb[d, l] - cp
                            xb[d, l] = xl + cp
                            k_pos[l0 + l, d] += 1
        for d in range(D):
            for l in range(nl):
                x[l0 + l, d] = xb[d, l]
                u[l0 + l, d] = ub[d, l]
                comp_x[l0 + l, d] = cxb[d, l]
                comp_u[l0 + l, d] = cub[d, l]
                p_if[l0 + l, d] = pb[d, l]
                v_if[l0 + l, d] = vb[d, l]
                n_anchor[l0 + l, d] = nab[d, l]
