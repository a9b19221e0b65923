"""The paper's round-off study as a pure computation: initial states, one task per (setting,
eccentricity, units, step count) integrated over all its runs, the summaries and the headline.

Scenario (paper, "Testing of the Reference Frame Manager and Intermediate Frames"): a
spacecraft on a heliocentric orbit, a = 40 DU, e = 0.2583, canonical units (mu = 1 DU^3/TU^2),
Sun gravity only, plane XY (2-D state; the integrator is 3-D capable), duration one period
2 pi 40**1.5 TU, fixed-step Cash-Karp RK5, several time steps, 400 runs per step and setting
with random mean anomaly and argument of periapsis from a fixed seed.

Settings (``SETTINGS``, each with a one-line ``what``; docs/study.md has the table of what is
float32 and what is float64 in each)
    f32, f32_kahan                       float32 plain / + compensated summation
    f32_if_paper[_kahan]                 the paper's method as written (analytic frame, eq. 28's lossy
                                         float32 re-anchoring), levels by eqs. 24-25
    f32_if_paper_best[_kahan]            the same at the best level pair of :func:`level_sweep_tasks`
    f32_if[_kahan]                       intermediate frame in float32 arithmetic only (offset frame)
    f32_if_x64[_kahan]                   analytic frame re-anchored exactly in float64 (beyond the paper)
    f64, floor                           float64 reference; float64 state with float32 gravity

Errors at the end of each run
    paper metric   |r_final - r_initial| (and velocity), r_initial as stored
    exact metric   |r_final - r_true| with r_true the float64 Kepler propagation of the
                   initial state as stored in float32, over the time actually integrated
                   (n_steps * dt, dt exactly representable in float32)

The program around it (command line, progress bar, tables, files, figures) is
``rfm study`` (:mod:`clients.programs.study`). The compiled kernels it runs on need numba
(:data:`rfm_server.precision.integrators.INSTALL_HINT`); ``StudyConfig.backend = "numpy"``
gives the same numbers without it, slowly.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import queue
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np

from rfm_server.frames import kepler
from rfm_server.frames.units import AU_M, MU_SUN_M3_PER_S2
from rfm_server.precision import integrators as I
from rfm_server.precision import levels as IM
from rfm_server.precision import roundoff as R

__all__ = ["SETTINGS", "F32_SETTINGS", "IF_SETTINGS", "StudyConfig", "run_task", "tasks", "level_sweep_tasks",
           "lane_steps", "run_study", "summarise", "select", "headline", "roundoff_budget", "levels_for", "ratio_ci"]

def _and_kahan(name: str, kahan_what: str | None = None, **setting) -> dict[str, dict]:
    """Setting ``name`` (plain summation of the update) and its twin ``name_kahan``, the same with
    compensated (Kahan) summation, which goes beyond the paper (``kahan_what`` describes it, by
    default as ``name`` + Kahan)."""
    what = kahan_what or f"{name} + Kahan (beyond the paper)"
    return {name: dict(setting, kahan=False), f"{name}_kahan": dict(setting, kahan=True, what=what)}


SETTINGS = {
    # name: dtype, frame (None, "analytic", "offset"), re-anchoring, compensated summation, levels
    **_and_kahan("f32", dtype=np.float32, frame=None,
                 what="float32, plain (the paper's 'without intermediate frames')",
                 kahan_what="float32 + compensated (Kahan) summation of the update (beyond the paper)"),
    **_and_kahan("f32_if_paper", dtype=np.float32, frame="analytic", reanchor="paper", levels="paper",
                 what="the paper's method as written: frame in float32, analytic position, eq. 28's "
                      "lossy re-anchoring at velocity jumps, levels by the paper's rules (eqs. 24-25)"),
    **_and_kahan("f32_if_paper_best", dtype=np.float32, frame="analytic", reanchor="paper", levels="best",
                 what="the paper's method at the best single-bit level pair of the study's sweep"),
    **_and_kahan("f32_if", dtype=np.float32, frame="offset", levels="paper",
                 what="intermediate frame, float32 arithmetic only: frame position fixed between exact "
                      "single-bit jumps, its velocity an offset of dx/dt (this project's reading of the paper)"),
    **_and_kahan("f32_if_x64", dtype=np.float32, frame="analytic", reanchor="exact", levels="paper",
                 what="extension beyond the paper: float32 state and frame, re-anchored exactly with "
                      "float64 arithmetic at each velocity jump"),
    "f64": dict(dtype=np.float64, frame=None, kahan=False, what="float64, plain (reference)"),
    "floor": dict(dtype=np.float64, frame=None, kahan=False, floor=True,
                  what="floor reference: state and kinematics kept in float64, only gravity and its RK "
                       "weighted sum in float32 (what a float32 gravity evaluation costs)"),
}
#: the float32 settings (the candidates for "best float32 setting")
F32_SETTINGS = [k for k, v in SETTINGS.items() if v["dtype"] is np.float32]
#: settings with an intermediate frame (looseness aim of the bound: at most 20x)
IF_SETTINGS = [k for k, v in SETTINGS.items() if v["frame"] is not None]
#: two-sided 95 % normal quantile
Z95 = 1.959963984540054


@dataclass
class StudyConfig:
    """Settings of a study run (see ``--help`` for each)."""

    a_du: float = 40.0
    e: float = 0.2583
    steps_per_orbit: list = field(default_factory=lambda: [400, 1600, 6400, 25600, 102400])
    runs: int = 400
    seed: int = 20240517
    settings: list = field(default_factory=lambda: list(SETTINGS))
    sweep_e: list = field(default_factory=lambda: [0.2583, 0.4, 0.6, 0.75, 0.9])
    sweep_settings: list = field(default_factory=lambda: ["f32", "f32_if"])
    sweep_runs: int = 100
    metric_settings: list = field(default_factory=lambda: ["f32", "f32_if", "f32_if_kahan"])
    #: level sweep of f32_if_paper: shifts (powers of two) of the paper's position and velocity levels
    level_shifts_pos: list = field(default_factory=lambda: [0, 1, 2, 3, 4, 5, 6])
    level_shifts_vel: list = field(default_factory=lambda: [0, 1, 2, 3, 4, 5, 6, 7, 8])
    level_runs: int = 40
    workers: int = 2
    out: str = "results/study"
    figures: bool = True
    backend: str = "numba"  # integrators.integrate backend; "numpy" gives the same bits without numba

    @classmethod
    def quick(cls, **kw):
        base = dict(steps_per_orbit=[300, 1200, 4800, 19200], runs=40, sweep_runs=24,
                    sweep_e=[0.2583, 0.6, 0.9], seed=7, level_shifts_pos=[0, 2, 4], level_shifts_vel=[0, 2, 4, 6],
                    level_runs=12)
        base.update(kw)
        return cls(**base)


# one task: one setting, one time step, one orbit, all runs (lanes)


def _initial_states(a, e, mu, runs, seed, units_scale=1.0):
    """Random initial states on the orbit (mean anomaly and argument of periapsis)."""
    rng = np.random.default_rng(seed)
    M = rng.uniform(0.0, 2 * np.pi, runs)
    argp = rng.uniform(0.0, 2 * np.pi, runs)
    r, v = kepler.elements_to_state(a, e, 0.0, 0.0, argp, M, mu)
    return r[:, :2], v[:, :2]


def roundoff_budget(setting, n_steps, dt, samples, cr_pos, cr_vel, k_pos, k_vel):
    """Per-step round-off budget (position, velocity) of each run, arrays (L,): the paper's
    eqs. 11 and 26-30 summed over the steps (:func:`rfm_server.precision.roundoff.roundoff_budget`,
    :func:`~rfm_server.precision.roundoff.compensated_budget`). Not a bound: see
    :func:`rfm_server.precision.roundoff.roundoff_bound`.

    ``samples`` = ``(r, v, a)`` of the float64 trajectory, each (S, L, D); ``cr_pos``,
    ``cr_vel`` the critical levels (0 without an intermediate frame); ``k_pos``, ``k_vel`` the
    jumps per run and element (L, D).
    """
    s = SETTINGS[setting]
    N = 24 if s.get("floor") else R.mantissa_bits(s["dtype"])
    rs, vs, acc = samples
    r_max, v_max = np.max(np.abs(rs)), np.max(np.abs(vs))
    use_if = s["frame"] is not None
    reanchor_value = 1.5 * cr_pos if s.get("reanchor", "exact") == "exact" else r_max
    if s["kahan"] or s.get("floor"):
        inc_p = np.full_like(vs, 2 * cr_vel * dt) if s["frame"] == "analytic" else np.abs(vs) * dt
        return R.compensated_budget(
            N, n_steps, np.mean(R.lsb_bound(inc_p, N), axis=0), np.mean(R.lsb_bound(np.abs(acc) * dt, N), axis=0),
            np.full(rs.shape[1:], cr_pos) if use_if else np.max(np.abs(rs), axis=0),
            np.full(vs.shape[1:], cr_vel) if use_if else np.max(np.abs(vs), axis=0),
            R.propagation_term(reanchor_value, N) * k_vel if s["frame"] == "analytic" else 0.0)
    if use_if:
        return R.roundoff_budget(N, n_steps, crit_position=cr_pos, crit_velocity=cr_vel, jumps_position=k_pos,
                                 jumps_velocity=k_vel, frame_position=r_max, frame_velocity=v_max,
                                 reanchor_value=reanchor_value if s["frame"] == "analytic" else 0.0)
    return R.roundoff_budget(N, n_steps, mean_lsb_position=np.mean(R.lsb_bound(rs, N), axis=0),
                             mean_lsb_velocity=np.mean(R.lsb_bound(vs, N), axis=0))


def levels_for(setting, a, e, mu, dt, shift=(0, 0)):
    """Critical levels (cr_pos, cr_vel) of a setting (None, None without a frame): the paper's
    rules (eqs. 24-25, :func:`~rfm_server.precision.levels.select_levels_for_orbit`) times
    ``2**shift``."""
    s = SETTINGS[setting]
    if s["frame"] is None:
        return None, None
    cp, cv = IM.select_levels_for_orbit(a, e, mu, dt, dim=2, dtype=s["dtype"], frame=s["frame"])
    return cp * 2.0 ** shift[0], cv * 2.0 ** shift[1]


_GROWTH: dict = {}


def _growth(a, e, mu, runs, seed, n_steps, dt, r0, v0):
    """:func:`rfm_server.precision.roundoff.orbit_growth` of a case's runs, computed once per process
    and case (every setting of a case starts from the same states)."""
    key = (a, e, mu, runs, seed, n_steps, dt)
    if key not in _GROWTH:
        if len(_GROWTH) > 16:
            _GROWTH.clear()
        _GROWTH[key] = R.orbit_growth(r0, v0, mu, n_steps * dt)
    return _GROWTH[key]


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """Integrate one (setting, e, units, n_steps) case over all its runs.

    ``task`` is one entry of :func:`tasks` (optional ``shift``, ``runs``, ``seed``, ``bounds``
    override the defaults: level shift, run count and seed of the level sweep, whether to compute
    budgets and bounds); an optional ``"queue"`` entry receives the number of lane-steps done
    after each chunk. Returns the per-run errors, budgets, bounds and jump counts (lists of length
    ``runs``) with the case's parameters (``dt``, ``period`` in the case's time unit, ``a`` in its
    length unit, ``wall_s`` in seconds).
    """
    setting, e, units, n_steps, cfg = (task[k] for k in ("setting", "e", "units", "n_steps", "cfg"))
    runs = task.get("runs", cfg["runs"])
    seed = task.get("seed", cfg["seed"])
    shift = tuple(task.get("shift", (0, 0)))
    s = SETTINGS[setting]
    dtype = s["dtype"]
    if units == "metric":
        a, mu = cfg["a_du"] * AU_M, float(np.float32(MU_SUN_M3_PER_S2))
    else:
        a, mu = cfg["a_du"], 1.0
    period = float(kepler.period(a, mu))
    dt = float(np.float32(period / n_steps))  # exactly representable in float32 and float64
    r0, v0 = _initial_states(a, e, mu, runs, seed)
    # the initial state of every setting is the one stored in float32
    r0 = r0.astype(np.float32).astype(np.float64)
    v0 = v0.astype(np.float32).astype(np.float64)
    cr_pos, cr_vel = levels_for(setting, a, e, mu, dt, shift)
    lanes = I.make_lanes(r0, v0, dtype, cr_pos, cr_vel, frame=s["frame"] or "analytic")
    t0 = time.perf_counter()
    chunk = max(1, n_steps // 8)
    done = 0
    while done < n_steps:
        k = min(chunk, n_steps - done)
        I.integrate(lanes, dt, k, mu, kahan=s["kahan"], crit_pos=cr_pos, crit_vel=cr_vel,
                    exact_reanchor=(s.get("reanchor", "exact") == "exact"), floor=bool(s.get("floor")),
                    backend=cfg["backend"])
        done += k
        q = task.get("queue")
        if q is not None:
            q.put(k * runs)
    wall = time.perf_counter() - t0
    rf, vf = I.nav_state(lanes, dt)
    z = np.zeros((r0.shape[0], 1))
    rt, vt = kepler.propagate(np.c_[r0, z], np.c_[v0, z], n_steps * dt, mu)
    rt, vt = rt[:, :2], vt[:, :2]
    kp = lanes.k_pos.astype(float)
    kv = lanes.k_vel.astype(float)
    out = dict(
        setting=setting, e=e, units=units, n_steps=n_steps, dt=dt, a=a, mu=mu, runs=runs, seed=seed,
        shift=list(shift), period=period, duration=n_steps * dt,
        err_exact_pos=np.linalg.norm(rf - rt, axis=1).tolist(),
        err_exact_vel=np.linalg.norm(vf - vt, axis=1).tolist(),
        err_paper_pos=np.linalg.norm(rf - r0, axis=1).tolist(),
        err_paper_vel=np.linalg.norm(vf - v0, axis=1).tolist(),
        est_trunc_pos=lanes.trunc[:, 0].tolist(), est_trunc_vel=lanes.trunc[:, 1].tolist(),
        k_pos=kp.mean(axis=1).tolist(), k_vel=kv.mean(axis=1).tolist(),
        cr_pos=None if cr_pos is None else float(cr_pos[0]),
        cr_vel=None if cr_vel is None else float(cr_vel[0]),
        wall_s=wall, lane_steps=n_steps * runs,
    )
    if task.get("bounds", True):
        rs, vs, acc, phi = _growth(a, e, mu, runs, seed, n_steps, dt, r0, v0)
        bud_p, bud_v = roundoff_budget(setting, n_steps, dt, (rs, vs, acc),
                                       0.0 if cr_pos is None else cr_pos[0], 0.0 if cr_vel is None else cr_vel[0],
                                       kp, kv)
        N = 24 if s.get("floor") else R.mantissa_bits(dtype)
        scheme = "floor" if s.get("floor") else ("plain" if s["frame"] is None else "if_" + s["frame"])
        b_p, b_v = R.roundoff_bound(N, n_steps, dt, rs, vs, acc, scheme=scheme, kahan=s["kahan"],
                                    crit_position=cr_pos, crit_velocity=cr_vel, jumps_position=kp,
                                    jumps_velocity=kv, reanchor=s.get("reanchor", "exact"), growth=phi,
                                    truncation=tuple(np.asarray(x) for x in task["trunc_ref"])
                                    if "trunc_ref" in task else (lanes.trunc[:, 0], lanes.trunc[:, 1]))
        out.update(budget_pos=bud_p.tolist(), budget_vel=bud_v.tolist(), bound_pos=b_p.tolist(),
                   bound_vel=b_v.tolist())
    return out


def _ci_mean(x):
    """Mean and its 95 % confidence interval (normal approximation) of the values ``x``."""
    x = np.asarray(x, dtype=float)
    m = float(x.mean())
    h = Z95 * float(x.std(ddof=1)) / math.sqrt(len(x)) if len(x) > 1 else math.nan
    return m, m - h, m + h


def ratio_ci(a, b):
    """Ratio of the means ``mean(a) / mean(b)`` with a 95 % confidence interval (delta method on
    the logarithm, independent samples)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ma, mb = a.mean(), b.mean()
    se = math.sqrt(a.var(ddof=1) / len(a) / ma**2 + b.var(ddof=1) / len(b) / mb**2)
    r = float(ma / mb)
    return r, r * math.exp(-Z95 * se), r * math.exp(Z95 * se)


def summarise(res: dict[str, Any]) -> dict[str, Any]:
    """One row of the study table: the parameters of a task's result, min/mean/max of its per-run
    values, the 95 % confidence interval of the mean errors, and the bound's coverage (fraction of
    runs whose exact position and velocity errors are below it) and looseness (mean bound / mean
    error)."""
    out = {k: res[k] for k in ("setting", "e", "units", "n_steps", "dt", "a", "mu", "period", "runs", "seed",
                               "duration", "cr_pos", "cr_vel", "wall_s", "lane_steps")}
    out["shift_pos"], out["shift_vel"] = res["shift"]
    keys = ["err_exact_pos", "err_exact_vel", "err_paper_pos", "err_paper_vel", "est_trunc_pos",
            "est_trunc_vel", "k_pos", "k_vel"]
    keys += [k for k in ("budget_pos", "budget_vel", "bound_pos", "bound_vel") if k in res]
    for key in keys:
        x = np.asarray(res[key], dtype=float)
        out[key + "_min"] = float(x.min())
        out[key + "_mean"] = float(x.mean())
        out[key + "_max"] = float(x.max())
    for key in ("err_exact_pos", "err_paper_pos", "err_exact_vel"):
        _, out[key + "_lo"], out[key + "_hi"] = _ci_mean(res[key])
    if "bound_pos" in res:
        for c in ("pos", "vel"):
            e = np.asarray(res[f"err_exact_{c}"])
            b = np.asarray(res[f"bound_{c}"])
            out[f"coverage_{c}"] = float(np.mean(e <= b))
            out[f"looseness_{c}"] = float(b.mean() / e.mean())
    v_scale = math.sqrt(res["mu"] / res["a"])
    out["rel_err_exact_pos_mean"] = out["err_exact_pos_mean"] / res["a"]
    out["rel_err_exact_vel_mean"] = out["err_exact_vel_mean"] / v_scale
    return out


def tasks(cfg: StudyConfig, best: dict | None = None) -> list[dict[str, Any]]:
    """The tasks of a study, without repeats, longest first (load balance). ``best`` maps a step
    count to the level shift of the ``f32_if_paper_best*`` settings (from :func:`level_sweep`)."""
    c = dict(a_du=cfg.a_du, runs=cfg.runs, seed=cfg.seed, backend=cfg.backend)
    out: list[dict[str, Any]] = []
    seen = set()

    def add(setting, e, units, n, **kw):
        key = (setting, e, units, n)
        if key not in seen:
            seen.add(key)
            t = dict(setting=setting, e=e, units=units, n_steps=n, cfg=c, **kw)
            if SETTINGS[setting].get("levels") == "best":
                t["shift"] = tuple((best or {}).get(n, (0, 0)))
            out.append(t)

    for n in cfg.steps_per_orbit:
        for s in cfg.settings:
            add(s, cfg.e, "canonical", n)
        for ecc in cfg.sweep_e:
            for s in cfg.sweep_settings:
                add(s, ecc, "canonical", n, runs=cfg.sweep_runs, bounds=False)
        for s in cfg.metric_settings:
            add(s, cfg.e, "metric", n, runs=cfg.sweep_runs, bounds=False)
    out.sort(key=_cost, reverse=True)
    return out


def _cost(t):
    s = SETTINGS[t["setting"]]
    return t["n_steps"] * t.get("runs", t["cfg"]["runs"]) * (3.0 if s.get("floor") else 1.3 if s["frame"] else 1.0)


def level_sweep_tasks(cfg: StudyConfig) -> list[dict[str, Any]]:
    """The level sweep of ``f32_if_paper``: every pair of the paper's levels times ``2**sp``,
    ``2**sv`` (``cfg.level_shifts_pos``, ``cfg.level_shifts_vel``) that keeps eq. 25's
    ``Cr_P > 2 Cr_V dt``, at every step count, ``cfg.level_runs`` runs from seed ``cfg.seed + 1``
    (other initial states than the reported runs', so that choosing the best pair does not
    select on the reported numbers). Empty when no ``*_best`` setting is asked for."""
    if not any(SETTINGS[s].get("levels") == "best" for s in cfg.settings):
        return []
    c = dict(a_du=cfg.a_du, runs=cfg.runs, seed=cfg.seed, backend=cfg.backend)
    out = []
    for n in cfg.steps_per_orbit:
        period = float(kepler.period(cfg.a_du, 1.0))
        dt = float(np.float32(period / n))
        cp, cv = levels_for("f32_if_paper", cfg.a_du, cfg.e, 1.0, dt)
        for sp in cfg.level_shifts_pos:
            for sv in cfg.level_shifts_vel:
                if cp[0] * 2.0**sp > 2 * cv[0] * 2.0**sv * dt:
                    out.append(dict(setting="f32_if_paper", e=cfg.e, units="canonical", n_steps=n, cfg=c,
                                    shift=(sp, sv), runs=cfg.level_runs, seed=cfg.seed + 1, bounds=False))
    out.sort(key=_cost, reverse=True)
    return out


def lane_steps(cfg: StudyConfig) -> int:
    """Lane-steps of a whole study (the progress bar's total)."""
    extra = 0 if "f64" in cfg.settings else sum(cfg.steps_per_orbit) * cfg.runs  # the truncation reference
    return extra + sum(t["n_steps"] * t.get("runs", cfg.runs) for t in level_sweep_tasks(cfg) + tasks(cfg))


def _worker(args):
    task, q = args
    return run_task(dict(task, queue=q))


def _run_all(todo, cfg, report):
    results = []
    if cfg.workers > 1 and len(todo) > 1:
        ctx = mp.get_context("fork")
        with ctx.Manager() as mgr:
            q = mgr.Queue()
            with ctx.Pool(cfg.workers) as pool:
                pending = pool.map_async(_worker, [(t, q) for t in todo], chunksize=1)
                while True:
                    try:
                        report(q.get(timeout=0.05))
                    except queue.Empty:
                        if pending.ready():
                            break
                results = pending.get()
            while not q.empty():
                report(q.get())
    else:
        for t in todo:
            results.append(run_task(t))
            report(t["n_steps"] * t.get("runs", t["cfg"]["runs"]))
    return results


def run_study(cfg: StudyConfig, on_progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Run the level sweep, then all tasks of the study, in ``cfg.workers`` processes (fork) when
    more than one.

    ``on_progress(n)`` is called in this process with the lane-steps done since the last call
    (the total is :func:`lane_steps`). Returns ``dict(config=, rows=, runs=, level_sweep=,
    level_best=, wall_s=, headline=)``.
    """
    t0 = time.perf_counter()
    report = on_progress if on_progress is not None else (lambda n: None)
    # compile / load the kernels in the parent before forking
    for name in ("f32", "f64", "f32_if", "floor", "f32_if_x64"):
        c = dict(a_du=cfg.a_du, runs=1, seed=0, backend=cfg.backend)
        run_task(dict(setting=name, e=cfg.e, units="canonical", n_steps=2, cfg=c, bounds=False))
    # phase 1: the level sweep and the float64 runs (their embedded estimates are the truncation
    # term of every bound); phase 2: everything else
    todo = tasks(cfg, None)
    first = [t for t in todo if t["setting"] == "f64" and t.get("bounds", True)]
    if "f64" not in cfg.settings:  # run for the truncation term only, not reported
        c = dict(a_du=cfg.a_du, runs=cfg.runs, seed=cfg.seed, backend=cfg.backend)
        first = [dict(setting="f64", e=cfg.e, units="canonical", n_steps=n, cfg=c, bounds=False)
                 for n in cfg.steps_per_orbit]
    sweep_tasks = level_sweep_tasks(cfg)
    phase1 = sorted(sweep_tasks + first, key=_cost, reverse=True)
    out1 = _run_all(phase1, cfg, report)
    sweep = [r for r in out1 if r["setting"] == "f32_if_paper"]
    f64_runs = [r for r in out1 if r["setting"] == "f64"]
    results = f64_runs if "f64" in cfg.settings else []
    sweep_rows, best = [], {}
    for r in sweep:
        m, lo, hi = _ci_mean(r["err_exact_pos"])
        sweep_rows.append(dict(n_steps=r["n_steps"], shift_pos=r["shift"][0], shift_vel=r["shift"][1],
                               cr_pos=r["cr_pos"], cr_vel=r["cr_vel"], err_exact_pos_mean=m, err_lo=lo, err_hi=hi,
                               k_vel_mean=float(np.mean(r["k_vel"])), runs=r["runs"], seed=r["seed"]))
    sweep_rows.sort(key=lambda x: (x["n_steps"], x["shift_pos"], x["shift_vel"]))
    for n in cfg.steps_per_orbit:
        cand = [x for x in sweep_rows if x["n_steps"] == n]
        if cand:
            b = min(cand, key=lambda x: x["err_exact_pos_mean"])
            best[n] = (b["shift_pos"], b["shift_vel"])
    todo = tasks(cfg, best)
    trunc = {(r["e"], r["units"], r["n_steps"]): (r["est_trunc_pos"], r["est_trunc_vel"]) for r in f64_runs}
    rest = []
    for t in todo:
        if t["setting"] == "f64" and t.get("bounds", True):
            continue
        key = (t["e"], t["units"], t["n_steps"])
        if key in trunc and t.get("runs", cfg.runs) == cfg.runs:
            t = dict(t, trunc_ref=trunc[key])
        rest.append(t)
    results += _run_all(rest, cfg, report)
    rows = [summarise(r) for r in results]
    rows.sort(key=lambda r: (r["units"], r["e"], r["setting"], r["n_steps"]))
    out = dict(config=asdict(cfg), rows=rows, runs=results, level_sweep=sweep_rows,
               level_best={str(k): list(v) for k, v in best.items()}, wall_s=time.perf_counter() - t0)
    out["headline"] = headline(out)
    return out


def select(rows: list[dict[str, Any]], setting: str, e: float, units: str = "canonical") -> list[dict[str, Any]]:
    """The rows of one setting, eccentricity and units, by increasing step count."""
    sel = [r for r in rows if r["setting"] == setting and r["units"] == units
           and abs(r["e"] - e) < 1e-12]
    return sorted(sel, key=lambda r: r["n_steps"])


def _raw(study, setting, n, e=None, units="canonical"):
    e = study["config"]["e"] if e is None else e
    return next((r for r in study["runs"] if r["setting"] == setting and r["n_steps"] == n
                 and r["units"] == units and abs(r["e"] - e) < 1e-12), None)


def headline(study: dict[str, Any]) -> dict[str, Any]:
    """The deliverable figures. At the smallest time step, per setting: the ratio of mean errors
    f32 / setting with its 95 % confidence interval, on the exact metric (``ratio``) and on the
    paper's final-versus-initial metric (``paper_ratio``). The best float32 setting and its
    error as a multiple of the floor row's at every step; the bound's smallest coverage over all
    settings and steps and its largest looseness over the intermediate-frame settings; the
    seed, run count and wall time (s)."""
    cfg = study["config"]
    n_max = max(cfg["steps_per_orbit"])
    h: dict[str, Any] = dict(n_steps=n_max, runs=cfg["runs"], seed=cfg["seed"])
    base = _raw(study, "f32", n_max)
    ratios, paper = {}, {}
    for s in cfg["settings"]:
        r = _raw(study, s, n_max)
        if base is None or r is None or s == "f32":
            continue
        ratios[s] = list(ratio_ci(base["err_exact_pos"], r["err_exact_pos"]))
        paper[s] = list(ratio_ci(base["err_paper_pos"], r["err_paper_pos"]))
    h["ratio"] = ratios
    h["paper_ratio"] = paper
    rows = study["rows"]
    get = lambda s, n: next((r for r in select(rows, s, cfg["e"]) if r["n_steps"] == n), None)
    f32s = [get(s, n_max) for s in cfg["settings"] if s in F32_SETTINGS and get(s, n_max)]
    if f32s:
        best = min(f32s, key=lambda r: r["err_exact_pos_mean"])
        h["best_f32_setting"] = best["setting"]
        h["best_f32_err_pos_mean"] = best["err_exact_pos_mean"]
        h["best_f32_err_pos_ci"] = [best["err_exact_pos_lo"], best["err_exact_pos_hi"]]
        over = {}
        for n in cfg["steps_per_orbit"]:
            fl = get("floor", n)
            cands = [get(s, n) for s in cfg["settings"] if s in F32_SETTINGS and get(s, n)]
            if fl is not None and cands:
                b = min(cands, key=lambda r: r["err_exact_pos_mean"])
                over[str(n)] = [b["setting"], b["err_exact_pos_mean"] / fl["err_exact_pos_mean"]]
        h["best_f32_over_floor"] = over
    for s in ("f64", "floor"):
        r = get(s, n_max)
        if r is not None:
            h[f"{s}_err_pos_mean"] = r["err_exact_pos_mean"]
    cov = [(r[f"coverage_{c}"], r["setting"], r["n_steps"], c) for r in rows for c in ("pos", "vel")
           if f"coverage_{c}" in r and r["units"] == "canonical" and abs(r["e"] - cfg["e"]) < 1e-12]
    if cov:
        h["bound_coverage_min"] = list(min(cov))
        loose = [(r["looseness_pos"], r["setting"], r["n_steps"]) for r in rows
                 if "looseness_pos" in r and r["setting"] in IF_SETTINGS]
        if loose:
            h["bound_looseness_if_max"] = list(max(loose))
    h["level_best"] = study.get("level_best")
    h["wall_s"] = study.get("wall_s")
    return h
