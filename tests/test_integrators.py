"""Tests of rfm_server.precision.integrators: exact weights, order, numba == numpy, no FMA, the
float32-only frame without float64 arithmetic, the floor reference, the fair read-out."""

from fractions import Fraction

import numpy as np
import pytest

from rfm_server.precision import integrators as I
from rfm_server.precision import levels as IM
from rfm_server.frames import kepler

#: the compiled kernels: on the xdist worker of the other numba users, so that numba's import and
#: kernel loads (about 0.8 s) are paid once per run
pytestmark = pytest.mark.shares("numba")

MU = 1.0


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_weights_exact_sums(dtype):
    T = I.tableau(dtype)
    assert sum(T["b_frac"], Fraction(0)) == 1
    assert sum(T["e_frac"], Fraction(0)) == 0
    for i in range(6):
        assert sum(T["a_frac"][i], Fraction(0)) == T["c_frac"][i], i
    # the arrays hold exactly those values, in the dtype
    for key in ("b", "e", "c"):
        assert T[key].dtype == dtype
        assert [Fraction(float(v)) for v in T[key]] == T[key + "_frac"]
    # and they are the nearest (or next to nearest) values to the exact Cash-Karp ones
    ulp = 2.0**-23 if dtype is np.float32 else 2.0**-52
    for q, w in zip(I.CASH_KARP["b5"], T["b_frac"]):
        assert abs(float(w - q)) <= 2 * ulp * max(abs(float(q)), 1e-30)


def test_naive_rounding_would_not_sum_to_one():
    # the trap of NOTES.md: rounded float32 weights do not sum to 1
    naive = [Fraction(float(np.float32(float(q)))) for q in I.CASH_KARP["b5"]]
    assert sum(naive, Fraction(0)) != 1


def _orbit(L=6, e=0.2583, a=40.0, seed=0):
    rng = np.random.default_rng(seed)
    r, v = kepler.elements_to_state(a, e, 0.0, 0.0, rng.uniform(0, 2 * np.pi, L),
                                    rng.uniform(0, 2 * np.pi, L), MU)
    return r[:, :2], v[:, :2]


def test_order_of_convergence_float64():
    a, e = 2.0, 0.3
    r, v = _orbit(3, e=e, a=a)
    P = kepler.period(a, MU)
    t_end = 0.5 * P
    errs = []
    for N in (100, 200, 400):
        dt = t_end / N
        ln = I.make_lanes(r, v, np.float64)
        I.integrate(ln, dt, N, MU)
        rf, _ = I.nav_state(ln, dt)
        rt, _ = kepler.propagate(np.c_[r, np.zeros(3)], np.c_[v, np.zeros(3)], N * dt, MU)
        errs.append(np.max(np.linalg.norm(rf - rt[:, :2], axis=1)))
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    for q in ratios:
        assert 2**4.5 < q < 2**5.6, ratios


def test_embedded_estimate_is_fourth_order_local():
    f = lambda t, y: np.r_[y[2:], -MU * y[:2] / np.linalg.norm(y[:2]) ** 3]
    y0 = np.array([1.0, 0.0, 0.0, 1.1])
    e1 = np.linalg.norm(I.rk5_step_f64(f, 0.0, y0, 0.1)[1])
    e2 = np.linalg.norm(I.rk5_step_f64(f, 0.0, y0, 0.05)[1])
    assert 2**4.5 < e1 / e2 < 2**5.5  # local error of the 4th-order pair ~ dt^5


@pytest.mark.parametrize("mode", ["plain", "if", "if_kahan", "kahan", "if_lossy"])
def test_numba_bit_identical_to_numpy(mode):
    pytest.importorskip("numba")
    r, v = _orbit(70)  # more than one SIMD block of 64 lanes
    P = kepler.period(40.0, MU)
    dt = float(np.float32(P / 3000))
    N = 1500  # half an orbit: the lanes start at uniform mean anomalies, so every phase is crossed
    kw = {}
    if "if" in mode:
        cp, cv = IM.select_levels_for_orbit(40.0, 0.2583, MU, dt)
        kw = dict(crit_pos=cp, crit_vel=cv)
    if "kahan" in mode:
        kw["kahan"] = True
    if mode == "if_lossy":
        kw["exact_reanchor"] = False
    out = {}
    for be in ("numpy", "numba", "numba_scalar"):
        ln = I.make_lanes(r, v, np.float32, kw.get("crit_pos"), kw.get("crit_vel"))
        # two chunks, to check that chunked runs continue exactly
        I.integrate(ln, dt, N // 2, MU, backend=be, **kw)
        I.integrate(ln, dt, N - N // 2, MU, backend=be, **kw)
        out[be] = ln
    for be in ("numba", "numba_scalar"):
        for f in ("x", "u", "p_if", "v_if", "comp_x", "comp_u", "n_anchor", "k_pos", "k_vel"):
            assert np.array_equal(getattr(out["numpy"], f), getattr(out[be], f)), (be, f)
    assert out["numba"].x.dtype == np.float32
    if "if" in mode:
        assert np.all(out["numba"].k_vel > 0) and np.all(out["numba"].k_pos > 0)
    np.testing.assert_allclose(out["numpy"].trunc, out["numba"].trunc, rtol=1e-12)


@pytest.mark.slow  # two uncached compilations per kernel: about 14 s on two cores
@pytest.mark.parametrize("name", ["kernel_scalar", "kernel_vec"])
def test_kernel_has_no_fma(name):
    # a non-cached compilation of the same function with the same options (cached code
    # cannot be inspected); also float64, whose contraction LLVM would find as easily
    numba = pytest.importorskip("numba")
    from rfm_server.precision import _kernels as K

    k = numba.njit(**K.KERNEL_OPTIONS)(getattr(K, name).py_func)
    r, v = _orbit(2)
    for dtype in (np.float32, np.float64):
        ln = I.make_lanes(r, v, dtype)
        T = I.tableau(dtype)
        z = np.zeros(2, dtype=dtype)
        k(ln.x, ln.u, ln.p_if, ln.v_if, ln.n_anchor, ln.k_pos, ln.k_vel, ln.comp_x, ln.comp_u,
          ln.trunc, 0, 2, 0.5, np.array([0.5], dtype), np.array([1.0], dtype), T["a"], T["b"],
          T["c"], T["e"], z, z, True, True, True, True)
    asm = "\n".join(k.inspect_asm().values())
    assert asm.count("mulss") + asm.count("mulps") > 10  # float32 multiplies are there
    assert len(asm) > 1000
    assert "vfmadd" not in asm and "vfmsub" not in asm and "vfnmadd" not in asm


@pytest.mark.parametrize("kahan", [False, True])
def test_offset_frame_numba_bit_identical_to_numpy(kahan):
    """The float32-only frame (f32_if): compiled kernel and numpy twin give the same bits, in
    two chunks, over more than one SIMD block; jumps of both kinds happen."""
    pytest.importorskip("numba")
    r, v = _orbit(70)
    P = kepler.period(40.0, MU)
    dt = float(np.float32(P / 3000))
    N = 1500  # half an orbit, as above
    cp, cv = IM.select_levels_for_orbit(40.0, 0.2583, MU, dt, frame="offset")
    v_p = np.sqrt(MU / 40.0 * 1.2583 / 0.7417)
    assert cp[0] > v_p * dt  # above the whole velocity's increment (eq. 25 for this frame)
    out = {}
    for be in ("numpy", "numba", "numba_scalar"):
        ln = I.make_lanes(r, v, np.float32, cp, cv, frame="offset")
        I.integrate(ln, dt, N // 2, MU, backend=be, kahan=kahan, crit_pos=cp, crit_vel=cv)
        I.integrate(ln, dt, N - N // 2, MU, backend=be, kahan=kahan, crit_pos=cp, crit_vel=cv)
        out[be] = ln
    for be in ("numba", "numba_scalar"):
        for f in ("x", "u", "p_if", "v_if", "comp_x", "comp_u", "k_pos", "k_vel", "trunc"):
            assert np.array_equal(getattr(out["numpy"], f), getattr(out[be], f)), (be, f)
    assert np.all(out["numba"].k_vel > 0) and np.all(out["numba"].k_pos > 0)
    assert out["numba"].x.dtype == np.float32 and np.all(out["numba"].n_anchor == 0)


def test_floor_numba_bit_identical_to_numpy_and_below_float32():
    pytest.importorskip("numba")
    r, v = _orbit(5)
    r32, v32 = r.astype(np.float32).astype(float), v.astype(np.float32).astype(float)
    P = kepler.period(40.0, MU)
    N = 4000
    dt = float(np.float32(P / N))
    out = {}
    for be in ("numpy", "numba"):
        ln = I.make_lanes(r32, v32, np.float64)
        I.integrate(ln, dt, N // 2, MU, backend=be, floor=True)
        I.integrate(ln, dt, N - N // 2, MU, backend=be, floor=True)
        out[be] = ln
    for f in ("x", "u", "trunc"):
        assert np.array_equal(getattr(out["numpy"], f), getattr(out["numba"], f)), f
    rt, _ = kepler.propagate(np.c_[r32, np.zeros(5)], np.c_[v32, np.zeros(5)], N * dt, MU)
    rf, _ = I.nav_state(out["numba"], dt)
    err = np.linalg.norm(rf - rt[:, :2], axis=1)
    assert np.all(err > 1e-9) and np.mean(err) < 1e-5  # float32 gravity shows, no float32 state error
    with pytest.raises(ValueError, match="floor"):
        I.integrate(I.make_lanes(r32, v32, np.float32), dt, 1, MU, floor=True)


def test_read_out_includes_the_compensation():
    """nav_state reads every setting out alike: frame position + offset + compensation (the
    compensated sum s with compensation c stands for s - c)."""
    r, v = _orbit(2)
    ln = I.make_lanes(r, v, np.float32)
    ln.comp_x[...] = np.float32(1e-6)
    ln.comp_u[...] = np.float32(-2e-8)
    rr, vv = I.nav_state(ln, 0.5)
    np.testing.assert_array_equal(rr, ln.x.astype(float) - np.float32(1e-6).astype(float))
    np.testing.assert_array_equal(vv, ln.u.astype(float) + np.float32(2e-8).astype(float))
    # an offset frame's position does not move with its velocity
    cp, cv = np.full(2, 0.125), np.full(2, 2.0**-10)
    lo = I.make_lanes(r, v, np.float32, cp, cv, frame="offset")
    lo.n = 100
    ro, vo = I.nav_state(lo, 0.5)
    np.testing.assert_array_equal(ro, lo.p_if.astype(float) + lo.x.astype(float))
    np.testing.assert_array_equal(vo, lo.v_if.astype(float) + lo.u.astype(float))
    with pytest.raises(ValueError, match="frame"):
        I.make_lanes(r, v, np.float32, frame="moving")


@pytest.mark.slow  # an uncached compilation of the kernel: about 10-20 s on two shared cores
def test_f32_if_kernel_has_no_float64_arithmetic():
    """The float32-only frame's kernel (setting f32_if): its LLVM IR names no double value at all
    (no float64 arithmetic, conversion or constant), while float32 arithmetic and sqrt are there;
    the machine code has no scalar or packed double instruction. Read from a non-cached
    compilation with the kernel options (cached code cannot be inspected)."""
    numba = pytest.importorskip("numba")
    from rfm_server.precision import _kernels as K

    k = numba.njit(**K.KERNEL_OPTIONS)(K.kernel_if32.py_func)
    r, v = _orbit(3)
    cp, cv = np.full(2, 0.125), np.full(2, 2.0**-10)
    ln = I.make_lanes(r, v, np.float32, cp, cv, frame="offset")
    T = I.tableau(np.float32)
    tr = np.zeros((3, 2), np.float32)
    k(ln.x, ln.u, ln.p_if, ln.v_if, ln.k_pos, ln.k_vel, ln.comp_x, ln.comp_u, tr, 3,
      np.array([0.5], np.float32), np.array([1.0], np.float32), T["a"], T["b"], T["e"],
      cp.astype(np.float32), cv.astype(np.float32), True, True)
    ir = "\n".join(k.inspect_llvm().values())
    assert "fadd" in ir and "fmul" in ir and "fdiv" in ir and "float" in ir and "sqrt.f32" in ir.replace("v8f32", "f32")
    assert "double" not in ir and "f64" not in ir, [ln_ for ln_ in ir.splitlines() if "double" in ln_ or "f64" in ln_][:5]
    asm = "\n".join(k.inspect_asm().values())
    assert "mulss" in asm or "mulps" in asm
    for ins in ("addsd", "subsd", "mulsd", "divsd", "sqrtsd", "cvtss2sd", "cvtsd2ss", "addpd", "mulpd", "divpd"):
        assert ins not in asm, ins


def test_refuses_dt_not_representable():
    r, v = _orbit(2)
    ln = I.make_lanes(r, v, np.float32)
    with pytest.raises(ValueError, match="not exactly representable"):
        I.integrate(ln, 0.1, 1, MU)


def test_intermediate_frames_reduce_float32_error():
    r, v = _orbit(6)
    P = kepler.period(40.0, MU)
    N = 20000
    dt = float(np.float32(P / N))
    cp, cv = IM.select_levels_for_orbit(40.0, 0.2583, MU, dt)
    r32, v32 = r.astype(np.float32), v.astype(np.float32)
    rt, vt = kepler.propagate(np.c_[r32, np.zeros(6)], np.c_[v32, np.zeros(6)], N * dt, MU)
    errs = {}
    for name, kw in (("plain", {}), ("if", dict(crit_pos=cp, crit_vel=cv))):
        ln = I.make_lanes(r32, v32, np.float32, kw.get("crit_pos"), kw.get("crit_vel"))
        I.integrate(ln, dt, N, MU, **kw)
        rf, _ = I.nav_state(ln, dt)
        errs[name] = np.mean(np.linalg.norm(rf - rt[:, :2], axis=1))
    assert errs["if"] * 100 < errs["plain"], errs


def test_three_dimensional_state_supported():
    rng = np.random.default_rng(5)
    r, v = kepler.elements_to_state(40.0, 0.2583, 0.4, 1.0, rng.uniform(0, 6, 3), rng.uniform(0, 6, 3), MU)
    dt = float(np.float32(1.5))
    cp, cv = IM.select_levels_for_orbit(40.0, 0.2583, MU, dt, dim=3)
    outs = []
    for be in ("numpy", "numba"):
        ln = I.make_lanes(r, v, np.float32, cp, cv)
        I.integrate(ln, dt, 500, MU, crit_pos=cp, crit_vel=cv, backend=be)
        outs.append(ln)
    assert np.array_equal(outs[0].x, outs[1].x) and np.array_equal(outs[0].p_if, outs[1].p_if)
    rf, _ = I.nav_state(outs[1], dt)
    rt, _ = kepler.propagate(r.astype(np.float32).astype(float), v.astype(np.float32).astype(float), 500 * dt, MU)
    assert np.max(np.linalg.norm(rf - rt, axis=1)) < 1e-3
