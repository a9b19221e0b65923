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
from rfm_server.precision.study import SETTINGS, StudyConfig, run_study, select, tasks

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
            r = next((x for x in select(rows, s, e0) if x["n_steps"] == n), None)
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
        base = next((x for x in select(rows, "f32", e0) if x["n_steps"] == n), None)
        cells = []
        for s in sets:
            if s == "f32":
                continue
            r = next((x for x in select(rows, s, e0) if x["n_steps"] == n), None)
            cells.append(f"{base['err_exact_pos_mean'] / r['err_exact_pos_mean']:20.3g}" if (r and base) else f"{'-':>20}")
        lines.append(f"{n:>7} " + " ".join(cells))
    lines.append(f"{'steps':>7} {'setting':>13} {'paper metric':>13} {'est.roundoff':>13} {'est.trunc':>11} {'vel err':>10} {'Cr_P':>9} {'Cr_V':>9} {'k_P':>8} {'k_V':>8}")
    for n in cfg["steps_per_orbit"]:
        for s in sets:
            r = next((x for x in select(rows, s, e0) if x["n_steps"] == n), None)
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
            a = select(rows, "f32_if", ecc)
            b = select(rows, "f32", ecc)
            lines.append(f"{ecc:7.4f} " + " ".join(f"{x['err_exact_pos_mean'] / y['err_exact_pos_mean']:9.2e}" for x, y in zip(a, b)))
    if cfg["metric_settings"]:
        lines.append("")
        lines.append("Units (observation 6): mean relative position error |dr|/a, canonical vs metric")
        lines.append(f"{'steps':>7} " + " ".join(f"{s + ' DU':>16} {s + ' m':>16}" for s in cfg["metric_settings"]))
        for n in cfg["steps_per_orbit"]:
            cells = []
            for s in cfg["metric_settings"]:
                c = next((x for x in select(rows, s, e0) if x["n_steps"] == n), None)
                m = next((x for x in select(rows, s, e0, "metric") if x["n_steps"] == n), None)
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
    fig("fig5_estimated_roundoff.png", "est_roundoff_pos", "estimated max round-off (DU)",
        "Fig. 5: estimated maximum round-off in position (eqs. 11, 26-30)")
    fig("fig6_estimated_truncation.png", "est_trunc_pos", "estimated truncation (DU)",
        "Fig. 6: estimated truncation error (sum of embedded RK4(5) estimates)")
    if cfg["sweep_e"]:
        f, ax = plt.subplots(figsize=(7, 5))
        for k, ecc in enumerate(cfg["sweep_e"]):
            a = select(rows, "f32_if", ecc)
            b = select(rows, "f32", ecc)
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
    missing = missing_dependencies(cfg.figures)
    if missing:
        print(f"rfm study: needs {' and '.join(missing)}, not installed; install with: {INSTALL_HINT}",
              file=sys.stderr)
        return EXIT_MISSING_DEPENDENCY
    bar = None if args.quiet else _Progress(sum(t["n_steps"] * t["cfg"]["runs"] for t in tasks(cfg)))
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
