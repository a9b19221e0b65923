"""The paper's round-off study as a pure computation: initial states, one task per (setting,
eccentricity, units, step count) integrated over all its runs, the summaries and the headline.

Scenario (paper, "Testing of the Reference Frame Manager and Intermediate Frames"): a
spacecraft on a heliocentric orbit, a = 40 DU, e = 0.2583, canonical units (mu = 1 DU^3/TU^2),
Sun gravity only, plane XY (2-D state; the integrator is 3-D capable), duration one period
2 pi 40**1.5 TU, fixed-step Cash-Karp RK5, several time steps, 40 runs per step and setting
with random mean anomaly and argument of periapsis from a fixed seed.

Settings
    f32            float32, plain (the paper's "without intermediate frames")
    f32_if         float32 with intermediate frames (the paper)
    f32_if_kahan   float32 with intermediate frames + compensated summation of the update
    f32_kahan      float32 with compensated summation alone
    f64            float64, plain (reference)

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

__all__ = ["SETTINGS", "StudyConfig", "run_task", "tasks", "run_study", "summarise", "select", "headline",
           "roundoff_estimate"]

SETTINGS = {
    "f32": dict(dtype=np.float32, use_if=False, kahan=False),
    "f32_if": dict(dtype=np.float32, use_if=True, kahan=False),
    "f32_if_kahan": dict(dtype=np.float32, use_if=True, kahan=True),
    "f32_kahan": dict(dtype=np.float32, use_if=False, kahan=True),
    "f64": dict(dtype=np.float64, use_if=False, kahan=False),
}


@dataclass
class StudyConfig:
    """Settings of a study run (see ``--help`` for each)."""

    a_du: float = 40.0
    e: float = 0.2583
    steps_per_orbit: list = field(default_factory=lambda: [400, 1600, 6400, 25600, 102400])
    runs: int = 40
    seed: int = 20240517
    settings: list = field(default_factory=lambda: list(SETTINGS))
    sweep_e: list = field(default_factory=lambda: [0.2583, 0.4, 0.6, 0.75, 0.9])
    sweep_settings: list = field(default_factory=lambda: ["f32", "f32_if"])
    metric_settings: list = field(default_factory=lambda: ["f32", "f32_if", "f32_if_kahan"])
    workers: int = 2
    out: str = "results/study"
    figures: bool = True
    reanchor: str = "exact"  # or "paper"
    backend: str = "numba"  # integrators.integrate backend; "numpy" gives the same bits without numba

    @classmethod
    def quick(cls, **kw):
        base = dict(steps_per_orbit=[300, 1200, 4800, 19200], runs=12,
                    sweep_e=[0.2583, 0.6, 0.9], seed=7)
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


def _orbit_samples(r0, v0, mu, period, n_samples=512):
    """float64 Kepler trajectory samples: r, v, acc of shape (S, L, 2)."""
    ts = (np.arange(n_samples) + 0.5) / n_samples * period
    z = np.zeros((r0.shape[0], 1))
    R3, V3 = np.c_[r0, z], np.c_[v0, z]
    rs, vs = kepler.propagate(R3[None], V3[None], ts[:, None], mu)
    acc = kepler.acceleration(rs, mu)
    return rs[..., :2], vs[..., :2], acc[..., :2]


def roundoff_estimate(setting, n_steps, dt, samples, cr_pos, cr_vel, k_pos, k_vel, reanchor="exact"):
    """Estimated maximum round-off (position, velocity) of each run: arrays (L,), (L,).

    ``samples`` = ``(r, v, a)`` of the float64 trajectory, each (S, L, D); ``cr_pos``,
    ``cr_vel`` the critical levels (0 without an intermediate frame); ``k_pos``, ``k_vel`` the
    jumps per run and element (L, D). Plain and intermediate-frame settings:
    :func:`rfm_server.precision.roundoff.roundoff_bound` (eq. 11 summed over the steps; eqs. 29-30,
    the frame's parameter bounded by the largest sampled state, the re-anchoring rounding
    absorbed by the vehicle's frame-relative position (< 1.5 Cr_P) or, with the paper's lossy
    re-anchoring, by the frame position). Compensated settings:
    :func:`rfm_server.precision.roundoff.compensated_bound`.
    """
    s = SETTINGS[setting]
    N = R.mantissa_bits(s["dtype"])
    rs, vs, acc = samples
    r_max, v_max = np.max(np.abs(rs)), np.max(np.abs(vs))
    reanchor_value = 1.5 * cr_pos if reanchor == "exact" else r_max
    if s["kahan"]:
        inc_p = np.full_like(vs, cr_vel * dt) if s["use_if"] else np.abs(vs) * dt
        return R.compensated_bound(
            N, n_steps, np.mean(R.lsb_bound(inc_p, N), axis=0), np.mean(R.lsb_bound(np.abs(acc) * dt, N), axis=0),
            np.full(rs.shape[1:], cr_pos) if s["use_if"] else np.max(np.abs(rs), axis=0),
            np.full(vs.shape[1:], cr_vel) if s["use_if"] else np.max(np.abs(vs), axis=0),
            R.propagation_term(reanchor_value, N) * k_vel if s["use_if"] else 0.0)
    if s["use_if"]:
        return R.roundoff_bound(N, n_steps, crit_position=cr_pos, crit_velocity=cr_vel, jumps_position=k_pos,
                                jumps_velocity=k_vel, frame_position=r_max, frame_velocity=v_max,
                                reanchor_value=reanchor_value)
    return R.roundoff_bound(N, n_steps, mean_lsb_position=np.mean(R.lsb_bound(rs, N), axis=0),
                            mean_lsb_velocity=np.mean(R.lsb_bound(vs, N), axis=0))


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """Integrate one (setting, e, units, n_steps) case over all its runs.

    ``task`` is one entry of :func:`tasks`; an optional ``"queue"`` entry receives the number of
    lane-steps done after each chunk. Returns the per-run errors, estimates and jump counts
    (lists of length ``runs``) with the case's parameters (``dt``, ``period`` in the case's time
    unit, ``a`` in its length unit, ``wall_s`` in seconds).
    """
    setting, e, units, n_steps, cfg = (task[k] for k in ("setting", "e", "units", "n_steps", "cfg"))
    s = SETTINGS[setting]
    dtype = s["dtype"]
    if units == "metric":
        a, mu = cfg["a_du"] * AU_M, float(np.float32(MU_SUN_M3_PER_S2))
    else:
        a, mu = cfg["a_du"], 1.0
    period = float(kepler.period(a, mu))
    dt = float(np.float32(period / n_steps))  # exactly representable in float32 and float64
    r0, v0 = _initial_states(a, e, mu, cfg["runs"], cfg["seed"])
    # the initial state of every setting is the one stored in float32
    r0 = r0.astype(np.float32).astype(np.float64)
    v0 = v0.astype(np.float32).astype(np.float64)
    cr_pos = cr_vel = None
    if s["use_if"]:
        cr_pos, cr_vel = IM.select_levels_for_orbit(a, e, mu, dt, dim=2, dtype=dtype)
    lanes = I.make_lanes(r0, v0, dtype, cr_pos, cr_vel)
    t0 = time.perf_counter()
    chunk = max(1, n_steps // 8)
    done = 0
    while done < n_steps:
        k = min(chunk, n_steps - done)
        I.integrate(lanes, dt, k, mu, kahan=s["kahan"], crit_pos=cr_pos, crit_vel=cr_vel,
                    exact_reanchor=(cfg["reanchor"] == "exact"), backend=cfg["backend"])
        done += k
        q = task.get("queue")
        if q is not None:
            q.put(k * cfg["runs"])
    wall = time.perf_counter() - t0
    rf, vf = I.nav_state(lanes, dt)
    z = np.zeros((r0.shape[0], 1))
    rt, vt = kepler.propagate(np.c_[r0, z], np.c_[v0, z], n_steps * dt, mu)
    rt, vt = rt[:, :2], vt[:, :2]
    samples = _orbit_samples(r0, v0, mu, period)
    kp = lanes.k_pos.astype(float)
    kv = lanes.k_vel.astype(float)
    est_p, est_v = roundoff_estimate(setting, n_steps, dt, samples,
                                     0.0 if cr_pos is None else cr_pos[0],
                                     0.0 if cr_vel is None else cr_vel[0], kp, kv,
                                     cfg["reanchor"])
    return dict(
        setting=setting, e=e, units=units, n_steps=n_steps, dt=dt, a=a, mu=mu,
        period=period, duration=n_steps * dt,
        err_exact_pos=np.linalg.norm(rf - rt, axis=1).tolist(),
        err_exact_vel=np.linalg.norm(vf - vt, axis=1).tolist(),
        err_paper_pos=np.linalg.norm(rf - r0, axis=1).tolist(),
        err_paper_vel=np.linalg.norm(vf - v0, axis=1).tolist(),
        est_roundoff_pos=est_p.tolist(), est_roundoff_vel=est_v.tolist(),
        est_trunc_pos=lanes.trunc[:, 0].tolist(), est_trunc_vel=lanes.trunc[:, 1].tolist(),
        k_pos=kp.mean(axis=1).tolist(), k_vel=kv.mean(axis=1).tolist(),
        cr_pos=None if cr_pos is None else float(cr_pos[0]),
        cr_vel=None if cr_vel is None else float(cr_vel[0]),
        wall_s=wall, lane_steps=n_steps * cfg["runs"],
    )


def summarise(res: dict[str, Any]) -> dict[str, Any]:
    """One row of the study table: the parameters of a task's result and min/mean/max of its per-run values."""
    out = {k: res[k] for k in ("setting", "e", "units", "n_steps", "dt", "a", "mu", "period",
                               "duration", "cr_pos", "cr_vel", "wall_s", "lane_steps")}
    for key in ("err_exact_pos", "err_exact_vel", "err_paper_pos", "err_paper_vel",
                "est_roundoff_pos", "est_roundoff_vel", "est_trunc_pos", "est_trunc_vel",
                "k_pos", "k_vel"):
        x = np.asarray(res[key], dtype=float)
        out[key + "_min"] = float(x.min())
        out[key + "_mean"] = float(x.mean())
        out[key + "_max"] = float(x.max())
    v_scale = math.sqrt(res["mu"] / res["a"])
    out["rel_err_exact_pos_mean"] = out["err_exact_pos_mean"] / res["a"]
    out["rel_err_exact_vel_mean"] = out["err_exact_vel_mean"] / v_scale
    return out


def tasks(cfg: StudyConfig) -> list[dict[str, Any]]:
    """The tasks of a study, without repeats, longest first (load balance)."""
    c = dict(a_du=cfg.a_du, runs=cfg.runs, seed=cfg.seed, reanchor=cfg.reanchor, backend=cfg.backend)
    out: list[dict[str, Any]] = []
    seen = set()

    def add(setting, e, units, n):
        key = (setting, e, units, n)
        if key not in seen:
            seen.add(key)
            out.append(dict(setting=setting, e=e, units=units, n_steps=n, cfg=c))

    for n in cfg.steps_per_orbit:
        for s in cfg.settings:
            add(s, cfg.e, "canonical", n)
        for ecc in cfg.sweep_e:
            for s in cfg.sweep_settings:
                add(s, ecc, "canonical", n)
        for s in cfg.metric_settings:
            add(s, cfg.e, "metric", n)
    # longest first for load balance
    cost = lambda t: t["n_steps"] * (1.3 if SETTINGS[t["setting"]]["use_if"] else 1.0)
    out.sort(key=cost, reverse=True)
    return out


def _worker(args):
    task, q = args
    return run_task(dict(task, queue=q))


def run_study(cfg: StudyConfig, on_progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Run all tasks of the study, in ``cfg.workers`` processes (fork) when more than one.

    ``on_progress(n)`` is called in this process with the lane-steps done since the last call
    (the total is ``sum(n_steps * runs)`` over :func:`tasks`). Returns
    ``dict(config=, rows=, runs=, wall_s=, headline=)``.
    """
    t0 = time.perf_counter()
    todo = tasks(cfg)
    report = on_progress if on_progress is not None else (lambda n: None)
    # compile / load the kernels in the parent before forking
    for dtype in (np.float32, np.float64):
        ln = I.make_lanes(np.ones((1, 2)) * 40, np.zeros((1, 2)) + 0.1, dtype)
        I.integrate(ln, 0.5, 1, 1.0, backend=cfg.backend)
    results = []
    if cfg.workers > 1:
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
            report(t["n_steps"] * t["cfg"]["runs"])
    rows = [summarise(r) for r in results]
    rows.sort(key=lambda r: (r["units"], r["e"], r["setting"], r["n_steps"]))
    out = dict(config=asdict(cfg), rows=rows, runs=results, wall_s=time.perf_counter() - t0)
    out["headline"] = headline(out)
    return out


def select(rows: list[dict[str, Any]], setting: str, e: float, units: str = "canonical") -> list[dict[str, Any]]:
    """The rows of one setting, eccentricity and units, by increasing step count."""
    sel = [r for r in rows if r["setting"] == setting and r["units"] == units
           and abs(r["e"] - e) < 1e-12]
    return sorted(sel, key=lambda r: r["n_steps"])


def headline(study: dict[str, Any]) -> dict[str, Any]:
    """The deliverable figures at the smallest time step: error ratios f32 / setting, the best
    float32 setting and its error against float64's (DU), the wall time (s)."""
    cfg = study["config"]
    rows = study["rows"]
    e0 = cfg["e"]
    n_max = max(cfg["steps_per_orbit"])
    get = lambda s: next((r for r in select(rows, s, e0) if r["n_steps"] == n_max), None)
    h = dict(n_steps=n_max)
    base = get("f32")
    for s in ("f32_if", "f32_if_kahan", "f32_kahan", "f64"):
        r = get(s)
        if base is not None and r is not None:
            h[f"ratio_f32_over_{s}"] = base["err_exact_pos_mean"] / r["err_exact_pos_mean"]
    f32s = [get(s) for s in ("f32", "f32_if", "f32_if_kahan", "f32_kahan") if get(s)]
    best = min(f32s, key=lambda r: r["err_exact_pos_mean"])
    h["best_f32_setting"] = best["setting"]
    h["best_f32_err_pos_mean"] = best["err_exact_pos_mean"]
    ref = get("f64")
    if ref is not None:
        h["f64_err_pos_mean"] = ref["err_exact_pos_mean"]
        h["best_f32_over_f64"] = best["err_exact_pos_mean"] / ref["err_exact_pos_mean"]
    h["wall_s"] = study.get("wall_s")
    return h
