"""Fixed-step Cash-Karp RK5 for two-body motion, float32 or float64, vectorised over lanes.

A *lane* is one independent simulation run (one spacecraft). The integrator advances many
lanes at once, either with plain numpy (steps outer, lanes vectorised) or with a compiled
numba kernel (``_kernels``). Both perform exactly the same IEEE operations in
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
With them the frame moves in one of two ways (``Lanes.frame``):

* ``"analytic"``: the IF position at time t is ``P_IF(t) = p_if + v_if (t - n_anchor dt)`` (the
  paper's preferred variant, "position determined analytically from velocity"), re-anchored at
  velocity jumps (exactly in float64, the study's ``f32_if_x64``, or by the paper's lossy float32
  rounding, ``f32_if_paper``);
* ``"offset"`` (float32 only, the study's ``f32_if``): ``p_if`` changes only by its exact jumps and
  ``v_if`` is an offset of the position derivative, ``dx/dt = v_if + u``; a velocity jump moves
  ``Cr_V`` between ``u`` and ``v_if`` and re-anchors nothing. No float64 arithmetic at all
  (``_kernels.kernel_if32``).

The ``floor`` reference (``integrate(floor=True)``, float64 lanes) keeps the state and the
kinematics in float64 and evaluates only gravity and its RK weighted sum in float32.

Read-out (:func:`nav_state`, the same for every setting): frame position + offset + Kahan
compensation, in float64.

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

Backends. The compiled kernels (:mod:`rfm_server.precision._kernels`) need numba, an optional
dependency (``pip install 'rfm[study]'``); they are imported only when a numba backend is
used. The default ``backend="auto"`` takes them when numba is installed and the numpy path
otherwise: both give the same bits, so the choice changes the speed only.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np

__all__ = [
    "CASH_KARP",
    "tableau",
    "Lanes",
    "make_lanes",
    "integrate",
    "nav_state",
    "rk5_step_f64",
    "BACKENDS",
    "INSTALL_HINT",
    "numba_available",
    "FRAMES",
]

#: the values of ``make_lanes(frame=...)`` / ``integrate(frame=...)``
FRAMES = ("analytic", "offset")
#: the values of ``integrate(backend=...)``
BACKENDS = ("auto", "numba", "numba_scalar", "numpy")
#: the command that installs the optional compiled kernels (and the study's figures)
INSTALL_HINT = "pip install 'rfm[study]'  (in a checkout: .venv/bin/pip install -e '.[study]')"


def numba_available() -> bool:
    """True when numba can be imported (the compiled backends can run)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def _compiled_kernels():
    """The module of compiled kernels, or ImportError naming the command that installs numba."""
    try:
        from rfm_server.precision import _kernels
    except ImportError as exc:
        raise ImportError(f"the compiled integrator backends need numba ({exc}); install it with "
                          f"{INSTALL_HINT}, or use backend='numpy' (same results, slower)") from exc
    return _kernels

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
    #: how the intermediate frame moves: "analytic" (P_IF(t) = p_if + v_if (t - t_anchor), re-anchored at
    #: velocity jumps) or "offset" (p_if fixed between exact jumps, v_if an offset of dx/dt; float32 only)
    frame: str = "analytic"

    @property
    def dtype(self):
        return self.x.dtype

    def copy(self) -> "Lanes":
        return Lanes(**{k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()})


def make_lanes(r0, v0, dtype=np.float32, crit_pos=None, crit_vel=None, frame: str = "analytic") -> Lanes:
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
    frame : {"analytic", "offset"}
        How the frame moves (see :class:`Lanes`); ``integrate(frame=...)`` must say the same.
    """
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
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
                 np.zeros((L, 2)), 0, frame)


def nav_state(lanes: Lanes, dt: float):
    """Float64 heliocentric state ``(r, v)`` of each lane at its current time ``n dt``.

    The one read-out of every setting (not simulation), evaluated in float64 from the stored
    numbers: frame position + offset + compensation,
    ``r = P_IF(t) + (x - c_x)`` and ``v = v_if + (u - c_u)``, with ``P_IF(t) = p_if + v_if (t -
    t_anchor)`` for the analytic frame, ``p_if`` for the offset frame, 0 without a frame, and
    ``c`` the Kahan compensation (0 without compensated summation; the compensated sum ``s`` with
    compensation ``c`` stands for ``s - c``).
    """
    x = lanes.x.astype(np.float64) - lanes.comp_x.astype(np.float64)
    u = lanes.u.astype(np.float64) - lanes.comp_u.astype(np.float64)
    r = lanes.p_if.astype(np.float64) + x
    if lanes.frame == "analytic":
        tau = (lanes.n - lanes.n_anchor).astype(np.float64) * dt
        r = r + lanes.v_if.astype(np.float64) * tau
    v = lanes.v_if.astype(np.float64) + u
    return r, v


# --------------------------------------------------------------------------------------
# numpy path: steps outer, lanes vectorised


def _weighted_sums(W, idx, kx, ku, h):
    """``h sum_j W[j] k[j]`` over the stages ``idx`` for positions and velocities, in that order
    and in the arrays' dtype (the kernels' order: the numpy twins stay bit-identical)."""
    sx = W[idx[0]] * kx[idx[0]]
    su = W[idx[0]] * ku[idx[0]]
    for j in idx[1:]:
        sx = sx + W[j] * kx[j]
        su = su + W[j] * ku[j]
    return h * sx, h * su


def _stage_state(A, i, x, u, kx, ku, h):
    """The state of RK stage ``i``: ``x + h sum_{j<i} A[i, j] kx[j]`` and likewise for ``u``
    (stage 0: ``x, u`` themselves), summed in stage order in ``kx``'s dtype (``ku`` widened to it
    where it is narrower, the floor reference's float32 gravity)."""
    if i == 0:
        return x, u
    accx = A[i, 0] * kx[0]
    accu = A[i, 0] * ku[0].astype(kx.dtype, copy=False)
    for j in range(1, i):
        accx = accx + A[i, j] * kx[j]
        accu = accu + A[i, j] * ku[j].astype(kx.dtype, copy=False)
    return x + h * accx, u + h * accu


def _add(s, comp, inc, kahan):
    """``s + inc``; with ``kahan`` compensated, the compensation ``comp`` updated in place."""
    if not kahan:
        return s + inc
    y = inc - comp
    t = s + y
    comp[...] = (t - s) - y
    return t


def _jump(frame, own, count, d, level):
    """The frame's single-bit jumps of element ``d``: where ``|own[:, d]| >= level``, ``level``
    (with ``own``'s sign) moves from ``own`` to ``frame`` (both exact) and ``count`` goes up by 1."""
    up = own[:, d] >= level
    m = up | (own[:, d] <= -level)
    if np.any(m):
        idx = np.nonzero(m)[0]
        sg = np.where(up[idx], level, -level).astype(own.dtype)
        frame[idx, d] = frame[idx, d] + sg
        own[idx, d] = own[idx, d] - sg
        count[idx, d] += 1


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
            xs, us = _stage_state(A, i, x, u, kx, ku, dts)
            if use_if:
                tau = ((base64 + c64[i]) * dt).astype(s.dtype)
                r = (s.p_if + s.v_if * tau) + xs
            else:
                r = xs
            kx[i] = us
            ku[i] = _gravity_np(r, mu_s)
        incx, incu = _weighted_sums(B, bidx, kx, ku, dts)
        if track_trunc:
            ex, eu = _weighted_sums(E, eidx, kx, ku, dts)
            ex, eu = ex.astype(np.float64), eu.astype(np.float64)
            s.trunc[:, 0] += np.sqrt(np.sum(ex * ex, axis=1))
            s.trunc[:, 1] += np.sqrt(np.sum(eu * eu, axis=1))
        x = _add(x, s.comp_x, incx, kahan)
        u = _add(u, s.comp_u, incu, kahan)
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
                _jump(s.p_if, x, s.k_pos, d, cp)
    s.x[...] = x
    s.u[...] = u
    s.n += n_steps


def _integrate_numpy_if32(s: Lanes, n_steps, mu, kahan, crit_pos, crit_vel, track_trunc):
    """numpy twin of ``_kernels.kernel_if32`` (the float32-only offset frame), same operations in
    the same order."""
    f32 = np.float32
    T = _tab(f32)
    A, B, E = T["a"], T["b"], T["e"]
    dts = s._dts
    mu_s = f32(mu)
    L, D = s.x.shape
    kx = np.empty((6, L, D), dtype=f32)
    ku = np.empty((6, L, D), dtype=f32)
    bidx = [j for j in range(6) if B[j] != 0]
    eidx = [j for j in range(6) if E[j] != 0]
    x, u = s.x.copy(), s.u.copy()
    tr = s.trunc.astype(f32)
    for _ in range(n_steps):
        for i in range(6):
            xs, us = _stage_state(A, i, x, u, kx, ku, dts)
            r = s.p_if + xs
            kx[i] = s.v_if + us
            ku[i] = _gravity_np(r, mu_s)
        incx, incu = _weighted_sums(B, bidx, kx, ku, dts)
        if track_trunc:
            ex, eu = _weighted_sums(E, eidx, kx, ku, dts)
            etx = ex[:, 0] * ex[:, 0]
            etu = eu[:, 0] * eu[:, 0]
            for d in range(1, D):
                etx = etx + ex[:, d] * ex[:, d]
                etu = etu + eu[:, d] * eu[:, d]
            tr[:, 0] = tr[:, 0] + np.sqrt(etx)
            tr[:, 1] = tr[:, 1] + np.sqrt(etu)
        x = _add(x, s.comp_x, incx, kahan)
        u = _add(u, s.comp_u, incu, kahan)
        for d in range(D):
            # velocity jumps first (they move nothing else in this frame), then position
            _jump(s.v_if, u, s.k_vel, d, crit_vel[d])
            _jump(s.p_if, x, s.k_pos, d, crit_pos[d])
    s.x[...] = x
    s.u[...] = u
    s.trunc[...] = tr
    s.n += n_steps


def _integrate_numpy_floor(s: Lanes, dt, n_steps, mu):
    """numpy twin of ``_kernels.kernel_floor`` (float64 state and kinematics, float32 gravity and its weighted sum)."""
    f32 = np.float32
    T = _tab(f32)
    A, B, E = T["a"], T["b"], T["e"]
    A64, E64 = A.astype(np.float64), E.astype(np.float64)
    dts = f32(dt)
    mu_s = f32(mu)
    L, D = s.x.shape
    kx = np.empty((6, L, D), dtype=np.float64)
    ku = np.empty((6, L, D), dtype=f32)
    bidx = [j for j in range(6) if B[j] != 0]
    eidx = [j for j in range(6) if E[j] != 0]
    x, u = s.x.copy(), s.u.copy()
    for _ in range(n_steps):
        for i in range(6):
            xs, us = _stage_state(A64, i, x, u, kx, ku, dt)
            r = xs.astype(f32)
            kx[i] = us
            ku[i] = _gravity_np(r, mu_s)
        B64 = B.astype(np.float64)
        incx = B64[bidx[0]] * kx[bidx[0]]
        incu = B[bidx[0]] * ku[bidx[0]]
        for j in bidx[1:]:
            incx = incx + B64[j] * kx[j]
            incu = incu + B[j] * ku[j]
        incx = dt * incx
        incu = dts * incu
        ex = np.zeros((L, D))
        eu = np.zeros((L, D))
        for j in eidx:
            ex = ex + E64[j] * kx[j]
            eu = eu + E64[j] * ku[j].astype(np.float64)
        etx = np.zeros(L)
        etu = np.zeros(L)
        for d in range(D):
            etx = etx + (dt * ex[:, d]) * (dt * ex[:, d])
            etu = etu + (dt * eu[:, d]) * (dt * eu[:, d])
        s.trunc[:, 0] += np.sqrt(etx)
        s.trunc[:, 1] += np.sqrt(etu)
        x = x + incx
        u = u + incu.astype(np.float64)
    s.x[...] = x
    s.u[...] = u
    s.n += n_steps


def integrate(lanes: Lanes, dt: float, n_steps: int, mu: float, *, kahan: bool = False,
              crit_pos=None, crit_vel=None, backend: str = "auto",
              track_trunc: bool = True, exact_reanchor: bool = True, floor: bool = False) -> Lanes:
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
    backend : {"auto", "numba", "numba_scalar", "numpy"}
        Compiled kernel vectorised over lanes (SIMD), compiled scalar kernel (one lane at a
        time), or plain numpy; all three give bit-identical results. ``"auto"`` (default):
        the vectorised kernel when numba is installed, else numpy.
    track_trunc : bool
        Accumulate the embedded (4th-order) error estimate ``|dt sum e_i k_i|`` per step in
        ``lanes.trunc`` (float64), the truncation estimate.
    exact_reanchor : bool
        At velocity jumps, keep the IF anchor exact and move the remainder into ``x``
        (default), or round the anchor (the paper's lossy variant, eq. 28). Analytic frames only.
    floor : bool
        The study's ``floor`` reference: float64 lanes, gravity and the RK weighted sum in float32
        (``_kernels.kernel_floor``); no frame, no compensation.

    The frame's kind is the lanes' (``make_lanes(frame=...)``): an ``"offset"`` frame
    (float32 only, ``_kernels.kernel_if32``) needs float32 lanes and the levels; its compiled form
    is the vectorised one for both numba backends.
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
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(map(repr, BACKENDS))}, got {backend!r}")
    if backend == "auto":
        backend = "numba" if numba_available() else "numpy"
    if floor:
        if lanes.dtype != np.float64 or use_if or kahan:
            raise ValueError("floor=True needs float64 lanes, no frame and no compensation")
        if backend == "numpy":
            _integrate_numpy_floor(lanes, float(dt), int(n_steps), mu)
            return lanes
        K = _compiled_kernels()
        T = _tab(np.float32)
        K.kernel_floor(lanes.x, lanes.u, lanes.trunc, int(n_steps), float(dt), np.array([dt], np.float32),
                       np.array([mu], np.float32), T["a"], T["b"], T["e"])
        lanes.n += int(n_steps)
        return lanes
    if lanes.frame == "offset":
        if lanes.dtype != np.float32 or not use_if:
            raise ValueError("an offset frame needs float32 lanes and the critical levels")
        lanes._dts = np.float32(dt)
        if backend == "numpy":
            _integrate_numpy_if32(lanes, int(n_steps), mu, kahan, cp, cv, track_trunc)
            return lanes
        K = _compiled_kernels()
        T = _tab(np.float32)
        tr32 = lanes.trunc.astype(np.float32)
        K.kernel_if32(lanes.x, lanes.u, lanes.p_if, lanes.v_if, lanes.k_pos, lanes.k_vel, lanes.comp_x,
                      lanes.comp_u, tr32, int(n_steps), np.array([dt], np.float32), np.array([mu], np.float32),
                      T["a"], T["b"], T["e"], cp, cv, bool(kahan), bool(track_trunc))
        lanes.trunc[...] = tr32
        lanes.n += int(n_steps)
        return lanes
    if backend == "numpy":
        _integrate_numpy(lanes, float(dt), int(n_steps), mu, kahan, use_if, cp, cv,
                         track_trunc, exact_reanchor)
        return lanes
    K = _compiled_kernels()
    kernel = K.kernel_vec if backend == "numba" else K.kernel_scalar
    T = _tab(lanes.dtype)
    kernel(lanes.x, lanes.u, lanes.p_if, lanes.v_if, lanes.n_anchor, lanes.k_pos,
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
