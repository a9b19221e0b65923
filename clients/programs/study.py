"""``rfm study``: the paper's round-off study, reproduced and extended, as a program.

The computation is :mod:`rfm_server.precision.study` (scenario, settings and metrics are
described there); this program adds the command line, the progress bar, the tables, the CSV and
JSON files and the PNG figures (``docs/study.md``).

It needs the optional dependencies of the ``study`` extra, numba (the compiled kernels) and
matplotlib (the figures, unless ``--no-figures``); without them it says in one line which command
installs them and exits with status 1.

Run ``python -m clients.programs.study --help`` (or ``rfm study --help``).
"""

from __future__ import annotations

import argparse
import csv
import importlib
import json
import os
import sys
import time

from rfm_server.precision.integrators import INSTALL_HINT
from rfm_server.precision.study import SETTINGS, StudyConfig, lane_steps, run_study, select

__all__ = ["main", "build_parser", "config_from_args", "format_table", "write_outputs", "make_figures",
           "missing_dependencies", "EXIT_MISSING_DEPENDENCY", "SETTINGS", "StudyConfig"]

#: exit status when numba or matplotlib is not installed
EXIT_MISSING_DEPENDENCY = 1


def missing_dependencies(figures: bool = True) -> list[str]:
    """The modules of the ``study`` extra this run needs and cannot import: numba always,
    matplotlib when figures are written."""
    missing = []
    for name in ("numba", "matplotlib") if figures else ("numba",):
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(name)
    return missing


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


# --------------------------------------------------------------------------------------
# output


def _cell(r, key="err_exact_pos"):
    return f"{r[key + '_mean']:9.2e}" if r else f"{'-':>9}"


def format_table(study: dict) -> str:
    """The study's tables as text: settings, both metrics with 95 % confidence intervals, ratios,
    the bound's coverage and looseness beside the per-step budget, the level sweep, the
    eccentricity sweep, the units check and the headline."""
    cfg = study["config"]
    rows = study["rows"]
    e0 = cfg["e"]
    steps = cfg["steps_per_orbit"]
    sets = list(cfg["settings"])
    get = lambda s, n, e=e0, u="canonical": next((x for x in select(rows, s, e, u) if x["n_steps"] == n), None)
    L = []
    L.append(f"Round-off study: a = {cfg['a_du']} DU, e = {e0}, one period, {cfg['runs']} runs per case, "
             f"seed {cfg['seed']}")
    L.append("Settings (read out alike: frame position + offset + compensation, in float64):")
    for s in sets:
        L.append(f"  {s:24s} {SETTINGS[s]['what']}")
    L.append("")
    L.append("Exact metric |r - r_Kepler(float32 initial state)| (DU): mean over runs, 95 % CI of the mean "
             "at the smallest step")
    L.append(f"{'setting':24s} " + " ".join(f"{n:>9}" for n in steps) + f" {'95% CI':>21}")
    for s in sets:
        last = get(s, steps[-1])
        ci = f"[{last['err_exact_pos_lo']:8.2e},{last['err_exact_pos_hi']:8.2e}]" if last else ""
        L.append(f"{s:24s} " + " ".join(_cell(get(s, n)) for n in steps) + f" {ci:>21}")
    L.append("")
    L.append("The paper's metric |r_final - r_initial| (DU), mean over runs (its floor, ~2e-5 DU for every "
             "setting, is the period change of the float32 initial state)")
    L.append(f"{'setting':24s} " + " ".join(f"{n:>9}" for n in steps))
    for s in sets:
        L.append(f"{s:24s} " + " ".join(_cell(get(s, n), "err_paper_pos") for n in steps))
    L.append("")
    L.append("Ratio of mean errors f32 / setting, exact metric; at the smallest step with its 95 % CI, and "
             "on the paper's metric")
    L.append(f"{'setting':24s} " + " ".join(f"{n:>9}" for n in steps) + f" {'95% CI':>17} {'paper metric [CI]':>24}")
    h = study["headline"]
    for s in sets:
        if s == "f32":
            continue
        cells = []
        for n in steps:
            b, r = get("f32", n), get(s, n)
            cells.append(f"{b['err_exact_pos_mean'] / r['err_exact_pos_mean']:9.3g}" if (b and r) else f"{'-':>9}")
        ci = h["ratio"].get(s)
        pr = h["paper_ratio"].get(s)
        L.append(f"{s:24s} " + " ".join(cells)
                 + (f" [{ci[1]:7.3g},{ci[2]:7.3g}]" if ci else f" {'':17}")
                 + (f" {pr[0]:7.3g} [{pr[1]:6.3g},{pr[2]:6.3g}]" if pr else ""))
    L.append("")
    L.append("Bound (roundoff.roundoff_bound: rounding of every step incl. the derivative evaluation, carried "
             "by the orbit's state transition matrix, 3.5 sigma, + truncation):")
    L.append("coverage = share of runs with position error <= bound; looseness = mean bound / mean error; "
             "budget = the paper's per-step budget (eqs. 11, 26-30), mean (DU)")
    L.append(f"{'setting':24s} {'steps':>7} {'coverage':>9} {'loose':>7} {'bound':>9} {'budget':>9} "
             f"{'error':>9} {'Cr_P':>9} {'Cr_V':>9} {'k_P':>7} {'k_V':>7}")
    for s in sets:
        for n in steps:
            r = get(s, n)
            if r is None or "coverage_pos" not in r:
                continue
            crp = f"{r['cr_pos']:9.2e}" if r["cr_pos"] else f"{'-':>9}"
            crv = f"{r['cr_vel']:9.2e}" if r["cr_vel"] else f"{'-':>9}"
            L.append(f"{s:24s} {n:>7} {min(r['coverage_pos'], r['coverage_vel']):9.3f} {r['looseness_pos']:7.1f} "
                     f"{r['bound_pos_mean']:9.2e} {r['budget_pos_mean']:9.2e} {r['err_exact_pos_mean']:9.2e} "
                     f"{crp} {crv} {r['k_pos_mean']:7.0f} {r['k_vel_mean']:7.0f}")
    sw = study.get("level_sweep") or []
    if sw:
        L.append("")
        L.append(f"Level sweep of f32_if_paper (levels of the paper's rules x 2**sp, 2**sv; {sw[0]['runs']} runs, "
                 f"seed {sw[0]['seed']}, not the reported runs): mean exact error (DU)")
        for n in steps:
            cand = [x for x in sw if x["n_steps"] == n]
            if not cand:
                continue
            b = min(cand, key=lambda x: x["err_exact_pos_mean"])
            p0 = next((x for x in cand if x["shift_pos"] == 0 and x["shift_vel"] == 0), None)
            L.append(f"  {n:>7} steps: paper's levels {p0['err_exact_pos_mean'] if p0 else float('nan'):9.2e}; best pair "
                     f"sp={b['shift_pos']} sv={b['shift_vel']} (Cr_P {b['cr_pos']:.2e}, Cr_V {b['cr_vel']:.2e}) "
                     f"{b['err_exact_pos_mean']:9.2e}, {len(cand)} pairs")
    if cfg["sweep_e"]:
        a_s, b_s = cfg["sweep_settings"][-1], cfg["sweep_settings"][0]
        L.append("")
        L.append(f"Eccentricity sweep (constant period, {cfg['sweep_runs']} runs): ratio mean error {a_s} / {b_s} "
                 "(paper Fig. 7)")
        L.append(f"{'e':>7} " + " ".join(f"{n:>9}" for n in steps))
        for ecc in cfg["sweep_e"]:
            a = select(rows, a_s, ecc)
            b = select(rows, b_s, ecc)
            L.append(f"{ecc:7.4f} " + " ".join(f"{x['err_exact_pos_mean'] / y['err_exact_pos_mean']:9.2e}" for x, y in zip(a, b)))
    if cfg["metric_settings"]:
        L.append("")
        L.append(f"Units (observation 6, {cfg['sweep_runs']} runs): mean relative position error |dr|/a, canonical vs metric")
        L.append(f"{'steps':>7} " + " ".join(f"{s + ' DU':>16} {s + ' m':>16}" for s in cfg["metric_settings"]))
        for n in steps:
            cells = []
            for s in cfg["metric_settings"]:
                c = get(s, n)
                m = get(s, n, e0, "metric")
                cells.append(f"{c['rel_err_exact_pos_mean'] if c else float('nan'):16.3e} "
                             f"{m['rel_err_exact_pos_mean'] if m else float('nan'):16.3e}")
            L.append(f"{n:>7} " + " ".join(cells))
    L.append("")
    L.append(f"At the smallest step ({h['n_steps']} steps/orbit, {h['runs']} runs, seed {h['seed']}):")
    for s, (r, lo, hi) in h["ratio"].items():
        pr = h["paper_ratio"][s]
        L.append(f"  f32 / {s:24s} {r:10.4g}  95% CI [{lo:.4g}, {hi:.4g}]   paper metric {pr[0]:.3g} "
                 f"[{pr[1]:.3g}, {pr[2]:.3g}] (paper: over 100x)")
    if "best_f32_setting" in h:
        L.append(f"  best float32 setting {h['best_f32_setting']}: {h['best_f32_err_pos_mean']:.3e} DU "
                 f"[{h['best_f32_err_pos_ci'][0]:.3e}, {h['best_f32_err_pos_ci'][1]:.3e}]")
        if h.get("best_f32_over_floor"):
            L.append("  best float32 / floor per step: " + ", ".join(
                f"{n}: {v[1]:.2f} ({v[0]})" for n, v in h["best_f32_over_floor"].items()))
    if "bound_coverage_min" in h:
        c = h["bound_coverage_min"]
        L.append(f"  bound coverage, smallest over settings and steps: {c[0]:.3f} ({c[1]}, {c[2]} steps, {c[3]})")
        if "bound_looseness_if_max" in h:
            lz = h["bound_looseness_if_max"]
            L.append(f"  bound looseness, largest over the intermediate-frame settings: {lz[0]:.1f} ({lz[1]}, {lz[2]} steps)")
    L.append(f"  wall time {study['wall_s']:.1f} s")
    return "\n".join(L)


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
        json.dump(dict(config=study["config"], seed=study["config"]["seed"], runs_per_case=study["config"]["runs"],
                       headline=study["headline"], rows=rows, level_sweep=study.get("level_sweep"),
                       level_best=study.get("level_best"), runs=study["runs"], wall_s=study["wall_s"]), f, indent=1)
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
    colors = {"f32": "C3", "f32_kahan": "C1", "f32_if_paper": "C4", "f32_if_paper_kahan": "C6",
              "f32_if_paper_best": "C5", "f32_if_paper_best_kahan": "C8", "f32_if": "C0", "f32_if_kahan": "C2",
              "f32_if_x64": "C9", "f32_if_x64_kahan": "C7", "f64": "k", "floor": "0.5"}

    def fig(name, key, ylabel, title, band=True):
        f, ax = plt.subplots(figsize=(7, 5))
        for s in cfg["settings"]:
            sel = select(rows, s, e0)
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
    fig("fig5_roundoff_budget.png", "budget_pos", "per-step round-off budget (DU)",
        "Fig. 5: the paper's per-step round-off budget in position (eqs. 11, 26-30)", band=False)
    fig("fig5b_roundoff_bound.png", "bound_pos", "round-off bound (DU)",
        "Round-off bound (roundoff_bound: derivative rounding, orbit growth, 3.5 sigma)", band=False)
    fig("fig6_estimated_truncation.png", "est_trunc_pos", "estimated truncation (DU)",
        "Fig. 6: estimated truncation error (sum of embedded RK4(5) estimates)")
    if cfg["sweep_e"]:
        f, ax = plt.subplots(figsize=(7, 5))
        for k, ecc in enumerate(cfg["sweep_e"]):
            a = select(rows, cfg["sweep_settings"][-1], ecc)
            b = select(rows, cfg["sweep_settings"][0], ecc)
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
    from clients.programs._run import program_parser

    p = program_parser(
        "rfm study",
        "The paper's round-off study: float32 RK5 plain, with the paper's intermediate frames, "
                    "with a float32-only intermediate frame, with this project's float64 re-anchoring, each with "
                    "and without compensated summation, beside float64 and a floor reference.")
    p.add_argument("--quick", action="store_true", help="smaller run (4 steps, 40 runs, 3 eccentricities)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="results folder (default: results/study, or results/study-quick)")
    p.add_argument("--runs", type=int, default=None, metavar="N",
                   help="runs per time step and setting (default: 400; --quick 40)")
    p.add_argument("--steps", type=int, nargs="+", default=None, metavar="N",
                   help="steps per orbit, e.g. 400 1600 6400 (default: 400 1600 6400 25600 102400; --quick 300 1200 4800 19200)")
    p.add_argument("--seed", type=int, default=None,
                   metavar="N",
                   help="seed of the random initial conditions; the level sweep uses seed + 1 (default: 20240517)")
    p.add_argument("--settings", nargs="+", default=None, choices=list(SETTINGS), metavar="NAME",
                   help="settings to run (default: all): " + ", ".join(SETTINGS))
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="processes (default: 2, capped at the CPU count)")
    p.add_argument("--no-sweep", action="store_true", help="skip the eccentricity sweep (Fig. 7)")
    p.add_argument("--no-metric", action="store_true", help="skip the metric-units run (observation 6)")
    p.add_argument("--no-figures", action="store_true", help="do not write PNG figures")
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
    if args.settings:
        cfg.settings = [x for x in SETTINGS if x in args.settings or x == "f32"]
        cfg.sweep_settings = [x for x in cfg.sweep_settings if x in cfg.settings]
        cfg.metric_settings = [x for x in cfg.metric_settings if x in cfg.settings]
        if "f32_if" not in cfg.settings:
            cfg.sweep_e = []
    cfg.out = args.out or ("results/study-quick" if args.quick else "results/study")
    return cfg


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    cfg = config_from_args(args)
    missing = missing_dependencies(cfg.figures)
    if missing:
        print(f"rfm study: needs {' and '.join(missing)}, not installed; install with: {INSTALL_HINT}",
              file=sys.stderr)
        return EXIT_MISSING_DEPENDENCY
    bar = None if args.quiet else _Progress(lane_steps(cfg))
    study = run_study(cfg, on_progress=None if bar is None else bar.add)
    if bar is not None:
        bar.close()
    print(format_table(study))
    paths = write_outputs(study, cfg.out)
    if cfg.figures:
        paths += make_figures(study, cfg.out)
    print("\nwrote: " + ", ".join(paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
