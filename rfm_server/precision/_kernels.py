"""Compiled (numba) kernels of :func:`rfm_server.precision.integrators.integrate`.

Private: imported only when a numba backend is asked for, so that numba is needed by the
study and not by the server or the vehicle (whose numpy path gives the same bits).

The kernels perform the operations of the numpy path in the same order per lane, hence
bit-identical to it:

* :func:`kernel_vec`: steps outer, lanes inner in blocks of ``BLOCK`` (structure of arrays),
  so that LLVM vectorises each elementwise lane loop (sqrt and division included: both are
  correctly rounded IEEE operations in their packed forms too); no frame or the analytic one;
* :func:`kernel_if32` (the float32-only offset frame) and :func:`kernel_floor` (the float64
  state with float32 gravity): the same blocks;
* :func:`kernel_scalar`: lanes outer, steps inner, one lane at a time.

The three block kernels are one inlined body, :func:`_integrate_blocks`, which each calls with
its frame as constant flags and its dtypes as those of its arrays: numba compiles one
specialisation per kernel, in which LLVM removes the branches of the other frames (the offset
frame's code holds no float64 value). The per-element pieces the kernels share (the indices of
the non-zero weights, the weighted sums of a block, the jumps of an intermediate frame, the
compensated update) are small functions inlined into them.

No fused multiply-add: every function is compiled with ``fastmath=False``, which emits no LLVM
fast-math flags (in particular no ``contract``); LLVM's default ``-fp-contract`` for numba's
target machine does not fuse separate ``fmul``/``fadd`` instructions (checked by a test that
looks for FMA instructions in the kernels' assembly).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["KERNEL_OPTIONS", "BLOCK", "kernel_vec", "kernel_scalar", "kernel_if32", "kernel_floor"]

#: compile options: no fast-math flags at all (hence no 'contract', no FMA), numpy error model
#: (no zero-division checks), no bounds checks
KERNEL_OPTIONS = dict(fastmath=False, error_model="numpy", boundscheck=False)

#: lanes per block of the vectorised kernel
BLOCK = 64

_inline = numba.njit(cache=True, inline="always", **KERNEL_OPTIONS)


@_inline
def _nonzero(w):
    """Indices of the non-zero entries of ``w`` (first ``n`` of the array) and ``n``."""
    idx = np.empty(w.shape[0], dtype=np.int64)
    n = 0
    for j in range(w.shape[0]):
        if w[j] != 0:
            idx[n] = j
            n += 1
    return idx, n


@_inline
def _kahan(s, c, inc):
    """Compensated sum ``s + inc`` with compensation ``c``: returns the new ``(s, c)``."""
    y = inc - c
    t = s + y
    return t, (t - s) - y


@_inline
def _velocity_jump(pa, va, ul, xl, cv, cp, tau64, exact_reanchor, cast):
    """Velocity jump of one element (``|ul| >= cv``) and the re-anchoring of the frame's
    analytic position at the jump time (``tau64`` since the anchor, float64).

    Returns the new ``(p_if, v_if, u, x)``. ``cast`` is a one-element scratch array of the
    state dtype, the rounding of a float64 value to it.
    """
    if exact_reanchor:
        S = np.float64(pa) + np.float64(va) * tau64
        cp64 = np.float64(cp)
        cast[0] = np.floor(S / cp64 + 0.5) * cp64
        pnew = cast[0]
        cast[0] = S - np.float64(pnew)
        xl = xl + cast[0]
    else:
        cast[0] = tau64
        pnew = pa + va * cast[0]
    if ul >= cv:
        return pnew, va + cv, ul - cv, xl
    return pnew, va - cv, ul + cv, xl


@_inline
def _single_bit_jump(frame, own, level):
    """Single-bit jump of one element where ``|own| >= level``: ``level`` (with ``own``'s sign)
    moves from ``own`` to ``frame``, both exact. Returns the new ``(frame, own, jumps)``, ``jumps``
    0 or 1 (a position jump; in the offset frame also a velocity jump)."""
    if own >= level:
        return frame + level, own - level, 1
    if own <= -level:
        return frame - level, own + level, 1
    return frame, own, 0


@numba.njit(cache=True, **KERNEL_OPTIONS)
def kernel_scalar(x, u, p_if, v_if, n_anchor, k_pos, k_vel, comp_x, comp_u, trunc, n0, n_steps,
                  dt, dts_a, mu_a, A, B, C, E, crit_pos, crit_vel, kahan, use_if, track_trunc,
                  exact_reanchor):
    """One lane at a time (same arguments as :func:`kernel_vec`)."""
    L, D = x.shape
    cast = np.empty(1, dtype=x.dtype)  # scratch for rounding float64 -> state dtype
    dts, mu = dts_a[0], mu_a[0]
    kx = np.empty((6, D), dtype=x.dtype)
    ku = np.empty((6, D), dtype=x.dtype)
    xs = np.empty(D, dtype=x.dtype)
    us = np.empty(D, dtype=x.dtype)
    r = np.empty(D, dtype=x.dtype)
    xl = np.empty(D, dtype=x.dtype)
    ul = np.empty(D, dtype=x.dtype)
    bidx, nb = _nonzero(B)
    eidx, ne = _nonzero(E)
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
                g = -((mu / r2) / np.sqrt(r2))
                for d in range(D):
                    kx[i, d] = us[d]
                    ku[i, d] = g * r[d]
            et_x = 0.0
            et_u = 0.0
            for d in range(D):
                incx = B[bidx[0]] * kx[bidx[0], d]
                incu = B[bidx[0]] * ku[bidx[0], d]
                for jj in range(1, nb):
                    incx = incx + B[bidx[jj]] * kx[bidx[jj], d]
                    incu = incu + B[bidx[jj]] * ku[bidx[jj], d]
                incx = dts * incx
                incu = dts * incu
                if track_trunc:
                    ex = E[eidx[0]] * kx[eidx[0], d]
                    eu = E[eidx[0]] * ku[eidx[0], d]
                    for jj in range(1, ne):
                        ex = ex + E[eidx[jj]] * kx[eidx[jj], d]
                        eu = eu + E[eidx[jj]] * ku[eidx[jj], d]
                    ex64 = np.float64(dts * ex)
                    eu64 = np.float64(dts * eu)
                    et_x += ex64 * ex64
                    et_u += eu64 * eu64
                if kahan:
                    xl[d], comp_x[lane, d] = _kahan(xl[d], comp_x[lane, d], incx)
                    ul[d], comp_u[lane, d] = _kahan(ul[d], comp_u[lane, d], incu)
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
                        p_if[lane, d], v_if[lane, d], ul[d], xl[d] = _velocity_jump(
                            p_if[lane, d], v_if[lane, d], ul[d], xl[d], cv, cp, tau64, exact_reanchor, cast)
                        n_anchor[lane, d] = n + 1
                        k_vel[lane, d] += 1
                    p_if[lane, d], xl[d], jumped = _single_bit_jump(p_if[lane, d], xl[d], cp)
                    k_pos[lane, d] += jumped
        for d in range(D):
            x[lane, d] = xl[d]
            u[lane, d] = ul[d]


@_inline
def _weighted_sums(wx, wu, idx, n, kx, ku, d, nl, sx, su):
    """``sx = sum_j wx[j] kx[j, d]`` and ``su = sum_j wu[j] ku[j, d]`` over the stages ``idx[:n]``
    (the non-zero weights), in stage order, for the ``nl`` lanes of a block (products and sums in
    the operands' dtype, stored in that of ``sx`` and ``su``)."""
    j = idx[0]
    bx = wx[j]
    bu = wu[j]
    for l in range(nl):
        sx[l] = bx * kx[j, d, l]
        su[l] = bu * ku[j, d, l]
    for jj in range(1, n):
        j = idx[jj]
        bx = wx[j]
        bu = wu[j]
        for l in range(nl):
            sx[l] = sx[l] + bx * kx[j, d, l]
            su[l] = su[l] + bu * ku[j, d, l]


@_inline
def _integrate_blocks(x, u, p_if, v_if, n_anchor, k_pos, k_vel, comp_x, comp_u, trunc, n0, n_steps,
                      dt, h, hu, mu, A, Bx, Bu, C, E, crit_pos, crit_vel,
                      kahan, use_if, offset, track_trunc, exact_reanchor):
    """Advance lanes ``(L, D)`` by ``n_steps`` from step ``n0`` in place, in blocks of ``BLOCK``
    lanes (structure of arrays): the body of :func:`kernel_vec`, :func:`kernel_if32` and
    :func:`kernel_floor`, each of which fixes what it does not use (``offset`` and the dtypes at
    least) so that its compiled form holds only its own arithmetic.

    Dtypes: the state's ``fs`` (``x``; the stage sums, the position increment and the
    truncation sums), gravity's ``fg`` (``Bu``; the stage position it sees, ``ku`` and the
    velocity increment ``hu sum Bu[j] ku[j]``), the truncation accumulator's ``fe``
    (``trunc``). ``h`` is the step in ``fs``, ``hu`` in ``fg``; ``A``, ``Bx``, ``E`` are in ``fs``.
    Frame: none, the analytic one (``use_if``; its position at the stage time ``(n + C[i]) dt``
    in float64 since the anchor) or the offset one (``offset``: ``dx/dt = v_if + u``, velocity
    jumps that move ``Cr_V`` between ``u`` and ``v_if``).
    """
    L, D = x.shape
    fs = x.dtype
    fg = Bu.dtype
    fe = trunc.dtype
    bidx, nb = _nonzero(Bu)
    eidx, ne = _nonzero(E)
    Bk = BLOCK
    # per block: the state in fs (and the lanes' frame anchors), stage derivatives, gravity in fg
    xb = np.empty((D, Bk), dtype=fs)
    ub = np.empty((D, Bk), dtype=fs)
    cxb = np.empty((D, Bk), dtype=fs)
    cub = np.empty((D, Bk), dtype=fs)
    pb = np.empty((D, Bk), dtype=fs)
    vb = np.empty((D, Bk), dtype=fs)
    nab = np.empty((D, Bk), dtype=np.int64)
    kx = np.empty((6, D, Bk), dtype=fs)
    ku = np.empty((6, D, Bk), dtype=fg)
    rr = np.empty((D, Bk), dtype=fg)
    r2 = np.empty(Bk, dtype=fg)
    g = np.empty(Bk, dtype=fg)
    # per lane of a block: stage sums and the analytic frame's stage time (fs), increments,
    # truncation sums (fs), their scaled values and the accumulators (fe)
    ax = np.empty(Bk, dtype=fs)
    au = np.empty(Bk, dtype=fs)
    tau = np.empty(Bk, dtype=fs)
    incx = np.empty(Bk, dtype=fs)
    incu = np.empty(Bk, dtype=fg)
    ex = np.empty(Bk, dtype=fs)
    eu = np.empty(Bk, dtype=fs)
    wx = np.empty(Bk, dtype=fe)
    wu = np.empty(Bk, dtype=fe)
    etx = np.empty(Bk, dtype=fe)
    etu = np.empty(Bk, dtype=fe)
    tx = np.empty(Bk, dtype=fe)
    tu = np.empty(Bk, dtype=fe)
    cast = np.empty(1, dtype=fs)  # scratch for rounding float64 -> state dtype
    for l0 in range(0, L, Bk):
        nl = min(Bk, L - l0)
        for l in range(nl):
            tx[l] = trunc[l0 + l, 0]
            tu[l] = trunc[l0 + l, 1]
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
                            ax[l] = a0 * kx[0, d, l]
                            au[l] = a0 * ku[0, d, l]
                        for j in range(1, i):
                            aj = A[i, j]
                            for l in range(nl):
                                ax[l] = ax[l] + aj * kx[j, d, l]
                                au[l] = au[l] + aj * ku[j, d, l]
                        for l in range(nl):
                            rr[d, l] = xb[d, l] + h * ax[l]
                            kx[i, d, l] = ub[d, l] + h * au[l]
                    if offset:
                        for l in range(nl):
                            rr[d, l] = pb[d, l] + rr[d, l]
                            kx[i, d, l] = vb[d, l] + kx[i, d, l]
                    elif use_if:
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
                    etx[l] = 0
                    etu[l] = 0
            for d in range(D):
                _weighted_sums(Bx, Bu, bidx, nb, kx, ku, d, nl, incx, incu)
                for l in range(nl):
                    incx[l] = h * incx[l]
                    incu[l] = hu * incu[l]
                if track_trunc:
                    _weighted_sums(E, E, eidx, ne, kx, ku, d, nl, ex, eu)
                    for l in range(nl):
                        wx[l] = h * ex[l]  # rounded in fs, then widened to fe
                        wu[l] = h * eu[l]
                        etx[l] = etx[l] + wx[l] * wx[l]
                        etu[l] = etu[l] + wu[l] * wu[l]
                if kahan:
                    for l in range(nl):
                        xb[d, l], cxb[d, l] = _kahan(xb[d, l], cxb[d, l], incx[l])
                        ub[d, l], cub[d, l] = _kahan(ub[d, l], cub[d, l], incu[l])
                else:
                    for l in range(nl):
                        xb[d, l] = xb[d, l] + incx[l]
                        ub[d, l] = ub[d, l] + incu[l]
            if track_trunc:
                for l in range(nl):
                    tx[l] = tx[l] + np.sqrt(etx[l])
                    tu[l] = tu[l] + np.sqrt(etu[l])
            if use_if:
                # velocity jumps first (the analytic frame re-anchors its position), then position
                for d in range(D):
                    cv = crit_vel[d]
                    cp = crit_pos[d]
                    for l in range(nl):
                        if ub[d, l] >= cv or ub[d, l] <= -cv:
                            if offset:
                                vb[d, l], ub[d, l], _ = _single_bit_jump(vb[d, l], ub[d, l], cv)
                            else:
                                tau64 = np.float64(n + 1 - nab[d, l]) * dt
                                pb[d, l], vb[d, l], ub[d, l], xb[d, l] = _velocity_jump(
                                    pb[d, l], vb[d, l], ub[d, l], xb[d, l], cv, cp, tau64, exact_reanchor, cast)
                                nab[d, l] = n + 1
                            k_vel[l0 + l, d] += 1
                        pb[d, l], xb[d, l], jumped = _single_bit_jump(pb[d, l], xb[d, l], cp)
                        k_pos[l0 + l, d] += jumped
        for l in range(nl):
            trunc[l0 + l, 0] = tx[l]
            trunc[l0 + l, 1] = tu[l]
        for d in range(D):
            for l in range(nl):
                x[l0 + l, d] = xb[d, l]
                u[l0 + l, d] = ub[d, l]
                comp_x[l0 + l, d] = cxb[d, l]
                comp_u[l0 + l, d] = cub[d, l]
                p_if[l0 + l, d] = pb[d, l]
                v_if[l0 + l, d] = vb[d, l]
                n_anchor[l0 + l, d] = nab[d, l]


@numba.njit(cache=True, **KERNEL_OPTIONS)
def kernel_vec(x, u, p_if, v_if, n_anchor, k_pos, k_vel, comp_x, comp_u, trunc,
               n0, n_steps, dt, dts_a, mu_a, A, B, C, E, crit_pos, crit_vel,
               kahan, use_if, track_trunc, exact_reanchor):
    """Advance lanes ``(L, D)`` by ``n_steps`` from step ``n0`` in place, blocks of ``BLOCK``
    lanes: the arguments are those :func:`~rfm_server.precision.integrators.integrate` passes
    (state arrays, step ``dt`` in float64 and in the state dtype, ``mu``, the tableau, the
    critical levels and the flags). No frame or the analytic one; all in the state dtype but the
    frame's stage times and re-anchoring (float64) and the truncation estimate (float64)."""
    dts = dts_a[0]
    _integrate_blocks(x, u, p_if, v_if, n_anchor, k_pos, k_vel, comp_x, comp_u, trunc, n0, n_steps,
                      dt, dts, dts, mu_a[0], A, B, B, C, E, crit_pos, crit_vel,
                      kahan, use_if, False, track_trunc, exact_reanchor)


@numba.njit(cache=True, **KERNEL_OPTIONS)
def kernel_if32(x, u, p_if, v_if, k_pos, k_vel, comp_x, comp_u, trunc32, n_steps, dts_a, mu_a,
                A, B, E, crit_pos, crit_vel, kahan, track_trunc):
    """Setting ``f32_if``: an intermediate frame in float32 arithmetic only (blocks of ``BLOCK``
    lanes, like :func:`kernel_vec`).

    The frame's position ``p_if`` is fixed between its exact single-bit jumps; its velocity
    ``v_if`` enters the position derivative as an offset, ``dx/dt = v_if + u`` (each stage's
    derivative ``fl(v_if + u_stage)``); gravity sees ``fl(p_if + x_stage)``. Velocity jumps
    change ``v_if`` and ``u`` by ``-+Cr_V`` (exact) and re-anchor nothing. No float64 value is
    computed anywhere in this function (no time is needed: nothing depends on ``t``); the
    truncation estimate is accumulated in float32 (``trunc32``, (L, 2)).
    """
    L, D = x.shape
    dts = dts_a[0]
    no_anchor = np.zeros((L, D), dtype=np.int64)  # nothing is re-anchored
    # the step in float32 stands for the float64 time step and B for the stage times: neither is
    # read by an offset frame
    _integrate_blocks(x, u, p_if, v_if, no_anchor, k_pos, k_vel, comp_x, comp_u, trunc32, 0, n_steps,
                      dts, dts, dts, mu_a[0], A, B, B, B, E, crit_pos, crit_vel,
                      kahan, True, True, track_trunc, False)


@numba.njit(cache=True, **KERNEL_OPTIONS)
def kernel_floor(x, u, trunc, n_steps, dt, dts_a, mu_a, A, B, E):
    """The ``floor`` reference: the state ``x, u`` and the kinematics kept in float64 (exact
    enough), only the gravity and its RK weighted sum in float32. Per stage: the stage state in
    float64 (weights ``A`` the float32 tableau's values, products and sums in float64),
    ``k_x = u_stage`` (float64), ``k_u = gravity(fl32(x_stage))`` in float32; per step the
    velocity increment ``fl32(dt32 * sum_j fl32(b_j k_u,j))`` in float32 and the position
    increment in float64, added to the float64 state. Blocks of ``BLOCK`` lanes like
    :func:`kernel_vec`; ``trunc`` (float64) gets the embedded estimate of the stage derivatives."""
    L, D = x.shape
    f8 = np.float64
    zero = np.zeros((L, D), dtype=f8)  # no frame, no compensation: read and written back unchanged
    count = np.zeros((L, D), dtype=np.int64)
    _integrate_blocks(x, u, zero, zero, count, count, count, zero, zero, trunc, 0, n_steps,
                      dt, dt, dts_a[0], mu_a[0], A.astype(f8), B.astype(f8), B, B, E.astype(f8), zero[0], zero[0],
                      False, False, False, True, False)
