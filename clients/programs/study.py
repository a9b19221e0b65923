"""The paper's round-off study, reproduced and extended (issue 4).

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

Run ``python -m clients.programs.study --help`` (or ``rfm study --help``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import multiprocessing as mp
import os
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from rfm_server.precision import integrators as I
from rfm_server.precision import levels as IM
from rfm_server.frames import kepler
from rfm_server.precision import roundoff as R

__all__ = ["StudyConfig", "run_study", "main", "SETTINGS"]

AU_M = 1.495978707e11  # m per DU
MU_SUN_M3_S2 = 1.32712440018e20  # m^3/s^2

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

    @classmethod
    def quick(cls, **kw):
        base = dict(steps_per_orbit=[300, 1200, 4800, 19200], runs=12,
                    sweep_e=[0.2583, 0.6, 0.9], seed=7)
        base.update(kw)
        return cls(**base)


# --------------------------------------------------------------------------------------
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


def _roundoff_estimate(setting, n_steps, dt, samples, cr_pos, cr_vel, k_pos, k_vel,
                       reanchor="exact"):
    """Estimated maximum round-off (position, velocity), per run: arrays (L,), (L,).

    Per element j, then the Euclidean norm over elements.

    * plain: eq. 11 summed over steps, sum_n LSB(|X_j(n)|), with the trajectory sampled in
      float64 (mean over samples x n_steps);
    * intermediate frames: eq. 29 / 30 with eq. 26 (LSB of the level per step), eq. 27 = 0
      (single-bit levels, exact jumps) and eq. 28 per velocity jump applied to what absorbs
      the re-anchoring rounding (the vehicle's IF position, < 1.5 Cr_P; with the paper's
      lossy re-anchoring, the frame position);
    * compensated summation (beyond the paper): each step loses at most the LSB of its
      increment (|v| dt, |a| dt; inside an IF |u| dt <= Cr_V dt), plus one final read-out LSB.
    """
    s = SETTINGS[setting]
    N = R.mantissa_bits(s["dtype"])
    rs, vs, acc = samples
    # what absorbs the rounding of the re-anchoring at a velocity jump (eq. 28)
    reanchor_value = 1.5 * cr_pos if reanchor == "exact" else np.max(np.abs(rs))
    if s["kahan"]:
        inc_p = (np.full_like(vs, cr_vel * dt) if s["use_if"] else np.abs(vs) * dt)
        inc_v = np.abs(acc) * dt
        pos = n_steps * np.mean(R.lsb_bound(inc_p, N), axis=0) + R.lsb_bound(
            np.full(rs.shape[1:], cr_pos) if s["use_if"] else np.max(np.abs(rs), axis=0), N)
        vel = n_steps * np.mean(R.lsb_bound(inc_v, N), axis=0) + R.lsb_bound(
            np.full(vs.shape[1:], cr_vel) if s["use_if"] else np.max(np.abs(vs), axis=0), N)
        if s["use_if"]:
            pos = pos + R.propagation_term(reanchor_value, N) * k_vel
    elif s["use_if"]:
        dX_cr_p = R.per_step_term(cr_pos, N)
        dX_cr_v = R.per_step_term(cr_vel, N)
        dX_u_p = R.update_term(np.max(np.abs(rs)), cr_pos, N)
        dX_u_v = R.update_term(np.max(np.abs(vs)), cr_vel, N)
        dX_p = R.propagation_term(reanchor_value, N)
        pos = R.position_total(dX_cr_p, n_steps, dX_u_p, k_pos, dX_p, k_vel)
        vel = R.velocity_total(dX_cr_v, n_steps, dX_u_v, k_vel)
    else:
        pos = n_steps * np.mean(R.lsb_bound(rs, N), axis=0)
        vel = n_steps * np.mean(R.lsb_bound(vs, N), axis=0)
    return np.linalg.norm(pos, axis=-1), np.linalg.norm(vel, axis=-1)


def run_task(task):
    """Integrate one (setting, e, units, n_steps) case over all its runs; returns a dict."""
    setting, e, units, n_steps, cfg = (task[k] for k in ("setting", "e", "units", "n_steps", "cfg"))
    s = SETTINGS[setting]
    dtype = s["dtype"]
    if units == "metric":
        a, mu = cfg["a_du"] * AU_M, float(np.float32(MU_SUN_M3_S2))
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
                    exact_reanchor=(cfg["reanchor"] == "exact"))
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
    est_p, est_v = _roundoff_estimate(setting, n_steps, dt, samples,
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


def _summarise(res):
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


# --------------------------------------------------------------------------------------


def _tasks(cfg: StudyConfig):
    c = dict(a_du=cfg.a_du, runs=cfg.runs, seed=cfg.seed, reanchor=cfg.reanchor)
    tasks = []
    seen = set()

    def add(setting, e, units, n):
        key = (setting, e, units, n)
        if key not in seen:
            seen.add(key)
            tasks.append(dict(setting=setting, e=e, units=units, n_steps=n, cfg=c))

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
    tasks.sort(key=cost, reverse=True)
    return tasks


class _Progress:
    def __init__(self, total, stream=sys.stderr, width=30):
        self.total, self.done, self.stream, self.width = total, 0, stream, width
        self.t0 = time.perf_counter()
        self._last = -1

    def add(self, n):
        self.done += n
        frac = min(1.0, self.done / self.total)
        pct = int(frac * 100)
        now = time.perf_counter()
        if pct != self._last and (now - getattr(self, "_t_last", 0.0) > 0.2 or pct == 100):
            self._last = pct
            self._t_last = now
            el = now - self.t0
            bar = "#" * int(frac * self.width)
            self.stream.write(f"\rstudy [{bar:<{self.width}}] {pct:3d}%  {self.done:.3g} lane-steps  {el:5.1f} s")
            self.stream.flush()

    def close(self):
        self.stream.write("\n")
        self.stream.flush()


def _worker(args):
    task, q = args
    task = dict(task, queue=q)
    return run_task(task)


def run_study(cfg: StudyConfig, progress: bool = True) -> dict:
    """Run all tasks of the study; returns ``dict(config=, rows=, headline=, wall_s=)``."""
    t0 = time.perf_counter()
    tasks = _tasks(cfg)
    total = sum(t["n_steps"] * t["cfg"]["runs"] for t in tasks)
    # compile / load the kernels in the parent before forking
    for dtype in (np.float32, np.float64):
        ln = I.make_lanes(np.ones((1, 2)) * 40, np.zeros((1, 2)) + 0.1, dtype)
        I.integrate(ln, 0.5, 1, 1.0)
    bar = _Progress(total) if progress else None
    results = []
    if cfg.workers > 1:
        ctx = mp.get_context("fork")
        with ctx.Manager() as mgr:
            q = mgr.Queue()
            with ctx.Pool(cfg.workers) as pool:
                pending = pool.map_async(_worker, [(t, q) for t in tasks], chunksize=1)
                while True:
                    try:
                        n = q.get(timeout=0.05)
                    except Exception:  # queue.Empty from the manager proxy
                        if pending.ready():
                            break
                        continue
                    if bar:
                        bar.add(n)
                results = pending.get()
            while not q.empty():
                n = q.get()
                if bar:
                    bar.add(n)
    else:
        for t in tasks:
            res = run_task(t)
            if bar:
                bar.add(t["n_steps"] * t["cfg"]["runs"])
            results.append(res)
    if bar:
        bar.close()
    rows = [_summarise(r) for r in results]
    rows.sort(key=lambda r: (r["units"], r["e"], r["setting"], r["n_steps"]))
    wall = time.perf_counter() - t0
    out = dict(config=asdict(cfg), rows=rows, runs=results, wall_s=wall)
    out["headline"] = headline(out)
    return out


def _select(rows, setting, e, units="canonical"):
    sel = [r for r in rows if r["setting"] == setting and r["units"] == units
           and abs(r["e"] - e) < 1e-12]
    return sorted(sel, key=lambda r: r["n_steps"])


def headline(study: dict) -> dict:
    """The deliverable figures at the smallest time step."""
    cfg = study["config"]
    rows = study["rows"]
    e0 = cfg["e"]
    n_max = max(cfg["steps_per_orbit"])
    get = lambda s: next((r for r in _select(rows, s, e0) if r["n_steps"] == n_max), None)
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


# --------------------------------------------------------------------------------------
# output


def format_table(study: dict) -> str:
    cfg = study["config"]
    rows = study["rows"]
    e0 = cfg["e"]
    lines = []
    lines.append(f"Round-off study: a = {cfg['a_du']} DU, e = {e0}, one period, {cfg['runs']} runs per case")
    lines.append("Exact metric, position error |r - r_Kepler| in DU: mean [min, max] over runs")
    sets = [s for s in cfg["settings"]]
    hdr = f"{'steps':>7} {'dt_tu':>9} " + " ".join(f"{s:>26}" for s in sets)
    lines.append(hdr)
    for n in cfg["steps_per_orbit"]:
        cells = []
        dt = None
        for s in sets:
            r = next((x for x in _select(rows, s, e0) if x["n_steps"] == n), None)
            if r is None:
                cells.append(f"{'-':>26}")
                continue
            dt = r["dt"]
            cells.append(f"{r['err_exact_pos_mean']:9.2e} [{r['err_exact_pos_min']:7.1e},{r['err_exact_pos_max']:7.1e}]")
        lines.append(f"{n:>7} {dt:9.4f} " + " ".join(cells))
    lines.append("")
    lines.append("Ratio of mean exact position error f32 / setting; estimated max round-off and truncation (DU, mean over runs)")
    hdr = f"{'steps':>7} " + " ".join(f"{'ratio ' + s:>20}" for s in sets if s != "f32")
    lines.append(hdr)
    for n in cfg["steps_per_orbit"]:
        base = next((x for x in _select(rows, "f32", e0) if x["n_steps"] == n), None)
        cells = []
        for s in sets:
            if s == "f32":
                continue
            r = next((x for x in _select(rows, s, e0) if x["n_steps"] == n), None)
            cells.append(f"{base['err_exact_pos_mean'] / r['err_exact_pos_mean']:20.3g}" if (r and base) else f"{'-':>20}")
        lines.append(f"{n:>7} " + " ".join(cells))
    lines.append(f"{'steps':>7} {'setting':>13} {'paper metric':>13} {'est.roundoff':>13} {'est.trunc':>11} {'vel err':>10} {'Cr_P':>9} {'Cr_V':>9} {'k_P':>8} {'k_V':>8}")
    for n in cfg["steps_per_orbit"]:
        for s in sets:
            r = next((x for x in _select(rows, s, e0) if x["n_steps"] == n), None)
            if r is None:
                continue
            crp = f"{r['cr_pos']:9.2e}" if r["cr_pos"] else f"{'-':>9}"
            crv = f"{r['cr_vel']:9.2e}" if r["cr_vel"] else f"{'-':>9}"
            lines.append(f"{n:>7} {s:>13} {r['err_paper_pos_mean']:13.3e} {r['est_roundoff_pos_mean']:13.3e} "
                         f"{r['est_trunc_pos_mean']:11.3e} {r['err_exact_vel_mean']:10.2e} {crp} {crv} "
                         f"{r['k_pos_mean']:8.0f} {r['k_vel_mean']:8.0f}")
    if cfg["sweep_e"]:
        lines.append("")
        lines.append("Eccentricity sweep (constant period): ratio mean error f32_if / f32 (paper Fig. 7)")
        lines.append(f"{'e':>7} " + " ".join(f"{n:>9}" for n in cfg["steps_per_orbit"]))
        for ecc in cfg["sweep_e"]:
            a = _select(rows, "f32_if", ecc)
            b = _select(rows, "f32", ecc)
            lines.append(f"{ecc:7.4f} " + " ".join(f"{x['err_exact_pos_mean'] / y['err_exact_pos_mean']:9.2e}" for x, y in zip(a, b)))
    if cfg["metric_settings"]:
        lines.append("")
        lines.append("Units (observation 6): mean relative position error |dr|/a, canonical vs metric")
        lines.append(f"{'steps':>7} " + " ".join(f"{s + ' DU':>16} {s + ' m':>16}" for s in cfg["metric_settings"]))
        for n in cfg["steps_per_orbit"]:
            cells = []
            for s in cfg["metric_settings"]:
                c = next((x for x in _select(rows, s, e0) if x["n_steps"] == n), None)
                m = next((x for x in _select(rows, s, e0, "metric") if x["n_steps"] == n), None)
                cells.append(f"{c['rel_err_exact_pos_mean'] if c else float('nan'):16.3e} {m['rel_err_exact_pos_mean'] if m else float('nan'):16.3e}")
            lines.append(f"{n:>7} " + " ".join(cells))
    h = study["headline"]
    lines.append("")
    lines.append(f"At the smallest step ({h['n_steps']} steps/orbit):")
    for k, v in h.items():
        if k.startswith("ratio"):
            lines.append(f"  {k:28s} {v:10.4g}")
    if "best_f32_over_f64" in h:
        lines.append(f"  best float32 setting {h['best_f32_setting']}: {h['best_f32_err_pos_mean']:.3e} DU, "
                     f"{h['best_f32_over_f64']:.3g} x the float64 error {h['f64_err_pos_mean']:.3e} DU")
    lines.append(f"  wall time {study['wall_s']:.1f} s")
    return "\n".join(lines)


def write_outputs(study: dict, out_dir: str) -> list[str]:
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    rows = study["rows"]
    csv_path = os.path.join(out_dir, "study.csv")
    keys = list(rows[0].keys())
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow(r)
    paths.append(csv_path)
    js = os.path.join(out_dir, "study.json")
    with open(js, "w") as f:
        json.dump(dict(config=study["config"], headline=study["headline"], rows=rows,
                       runs=study["runs"], wall_s=study["wall_s"]), f, indent=1)
    paths.append(js)
    return paths


def make_figures(study: dict, out_dir: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = study["config"]
    rows = study["rows"]
    e0 = cfg["e"]
    paths = []
    colors = {"f32": "C3", "f32_if": "C0", "f32_if_kahan": "C2", "f32_kahan": "C1", "f64": "k"}

    def fig(name, key, ylabel, title, band=True):
        f, ax = plt.subplots(figsize=(7, 5))
        for s in cfg["settings"]:
            sel = _select(rows, s, e0)
            if not sel:
                continue
            dt = [r["dt"] for r in sel]
            ax.loglog(dt, [r[key + "_mean"] for r in sel], "o-", color=colors.get(s), label=f"{s} mean")
            if band:
                ax.fill_between(dt, [r[key + "_min"] for r in sel], [r[key + "_max"] for r in sel],
                                color=colors.get(s), alpha=0.15)
        ax.set_xlabel("time step dt (TU)")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        p = os.path.join(out_dir, name)
        f.tight_layout()
        f.savefig(p, dpi=110)
        plt.close(f)
        paths.append(p)

    fig("fig4_measured_error.png", "err_exact_pos", "position error at the end (DU)",
        "Fig. 4: measured position error (exact metric), mean and min-max")
    fig("fig4b_paper_metric.png", "err_paper_pos", "|r_final - r_initial| (DU)",
        "Fig. 4 (paper metric): distance of final from initial position")
    fig("fig5_estimated_roundoff.png", "est_roundoff_pos", "estimated max round-off (DU)",
        "Fig. 5: estimated maximum round-off in position (eqs. 11, 26-30)")
    fig("fig6_estimated_truncation.png", "est_trunc_pos", "estimated truncation (DU)",
        "Fig. 6: estimated truncation error (sum of embedded RK4(5) estimates)")
    if cfg["sweep_e"]:
        f, ax = plt.subplots(figsize=(7, 5))
        for k, ecc in enumerate(cfg["sweep_e"]):
            a = _select(rows, "f32_if", ecc)
            b = _select(rows, "f32", ecc)
            ax.loglog([x["dt"] for x in a], [x["err_exact_pos_mean"] / y["err_exact_pos_mean"] for x, y in zip(a, b)],
                      "o-", label=f"e = {ecc}")
        ax.axhline(1.0, color="gray", lw=0.8)
        ax.set_xlabel("time step dt (TU)")
        ax.set_ylabel("mean error with IF / without IF")
        ax.set_title("Fig. 7: error ratio with / without intermediate frames")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        p = os.path.join(out_dir, "fig7_ratio_eccentricity.png")
        f.tight_layout()
        f.savefig(p, dpi=110)
        plt.close(f)
        paths.append(p)
    return paths


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rfm study",
        description="Reproduce the paper's round-off study (float32 RK5 with and without "
                    "intermediate frames, plus compensated summation and a float64 reference).")
    p.add_argument("--quick", action="store_true", help="smaller run (4 steps, 12 runs, 3 eccentricities)")
    p.add_argument("--out", default=None, help="results folder (default results/study, or results/study-quick)")
    p.add_argument("--runs", type=int, default=None, help="runs per time step and setting (default 40)")
    p.add_argument("--steps", type=int, nargs="+", default=None, help="steps per orbit, e.g. 400 1600 6400")
    p.add_argument("--seed", type=int, default=None, help="seed of the random initial conditions")
    p.add_argument("--workers", type=int, default=None, help="processes (default: 2, capped at the CPU count)")
    p.add_argument("--no-sweep", action="store_true", help="skip the eccentricity sweep (Fig. 7)")
    p.add_argument("--no-metric", action="store_true", help="skip the metric-units run (observation 6)")
    p.add_argument("--no-figures", action="store_true", help="do not write PNG figures")
    p.add_argument("--reanchor", choices=["exact", "paper"], default="exact",
                   help="re-anchoring of the frame's analytic position at velocity jumps: exact "
                        "(remainder moved into the vehicle state) or the paper's lossy rounding")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def config_from_args(args) -> StudyConfig:
    cfg = StudyConfig.quick() if args.quick else StudyConfig()
    if args.runs is not None:
        cfg.runs = args.runs
    if args.steps:
        cfg.steps_per_orbit = sorted(args.steps)
    if args.seed is not None:
        cfg.seed = args.seed
    cfg.workers = max(1, min(args.workers or 2, os.cpu_count() or 1))
    if args.no_sweep:
        cfg.sweep_e = []
    if args.no_metric:
        cfg.metric_settings = []
    cfg.figures = not args.no_figures
    cfg.reanchor = args.reanchor
    cfg.out = args.out or ("results/study-quick" if args.quick else "results/study")
    return cfg


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    cfg = config_from_args(args)
    study = run_study(cfg, progress=not args.quiet)
    print(format_table(study))
    paths = write_outputs(study, cfg.out)
    if cfg.figures:
        paths += make_figures(study, cfg.out)
    print("\nwrote: " + ", ".join(paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
