"""The quick study reproduces the paper's observations on its own numbers (with the float32-only
intermediate frame f32_if), its bound bounds, its settings stand where they should (floor, f64,
the paper's method and its level sweep); the program writes its files and figures, and without
numba or matplotlib says how to install them. The full default study's aims are a
slow test."""

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from clients.programs import study
from rfm_server.precision import study as core

#: the compiled kernels: on the xdist worker of the other numba users, so that numba's import and
#: kernel loads (about 0.8 s) are paid once per run
pytestmark = pytest.mark.shares("numba")


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    cfg = core.StudyConfig.quick(out=str(out), workers=2, sweep_e=[0.2583, 0.9],
                                 metric_settings=["f32", "f32_if"])
    res = core.run_study(cfg)
    paths = study.write_outputs(res, cfg.out) + study.make_figures(res, cfg.out)
    return cfg, res, paths


def _means(res, setting, key="err_exact_pos_mean", e=0.2583, units="canonical"):
    rows = core.select(res["rows"], setting, e, units)
    return np.array([r[key] for r in rows]), [r["n_steps"] for r in rows]


def test_observation_1_lower_error_with_if_at_every_step(quick):
    cfg, res, _ = quick
    plain, n1 = _means(res, "f32")
    for s in ("f32_if", "f32_if_x64", "f32_if_paper"):
        with_if, n2 = _means(res, s)
        assert n1 == n2 == sorted(cfg.steps_per_orbit)
        assert np.all(with_if < plain), (s, with_if, plain)
    # max with IF below the mean without (the paper's stronger statement) at every step
    mx, _ = _means(res, "f32_if", "err_exact_pos_max")
    assert np.all(mx < plain)


def test_observation_2_ratio_grows_as_step_shrinks(quick):
    _, res, _ = quick
    plain, _ = _means(res, "f32")
    with_if, _ = _means(res, "f32_if")
    ratio = plain / with_if
    assert np.all(np.diff(ratio) > 0), ratio
    assert ratio[-1] > 300  # more than two orders of magnitude at the smallest step, float32 only
    assert res["headline"]["ratio"]["f32_if"][1] > 300  # lower 95 % confidence limit


def test_observation_3_budget_far_lower_with_if(quick):
    _, res, _ = quick
    plain, _ = _means(res, "f32", "budget_pos_mean")
    with_if, _ = _means(res, "f32_if", "budget_pos_mean")
    assert np.all(with_if < plain) and with_if[-1] * 100 < plain[-1]
    # ... and it is a budget, not a bound: for the float64-re-anchored frame it is below the error
    budget, _ = _means(res, "f32_if_x64", "budget_pos_mean")
    err, _ = _means(res, "f32_if_x64")
    assert budget[-1] < err[-1]


def test_observation_5_benefit_shrinks_with_eccentricity(quick):
    _, res, _ = quick
    r_low = _means(res, "f32_if", e=0.2583)[0] / _means(res, "f32", e=0.2583)[0]
    r_high = _means(res, "f32_if", e=0.9)[0] / _means(res, "f32", e=0.9)[0]
    assert r_high[0] > 0.3  # at the largest step truncation at periapsis dominates: little benefit
    assert np.all(r_high > r_low)


def test_metric_units_relative_error_unchanged(quick):
    _, res, _ = quick
    for s in ("f32", "f32_if"):
        c, _ = _means(res, s, "rel_err_exact_pos_mean")
        m, _ = _means(res, s, "rel_err_exact_pos_mean", units="metric")
        assert np.all(np.abs(np.log10(m / c)) < 1.0), (s, c, m)


def test_settings_stand_where_they_should(quick):
    """f64 below everything; no float32 setting far below the floor, the best within 1.5x of it
    at the two smallest steps; Kahan helps the float32-only frame; the paper's method as written
    gains far less than the float32-only frame, and the sweep's best pair is no worse than the
    paper's levels on the sweep's own runs (another seed than the reported runs)."""
    cfg, res, _ = quick
    f64, _ = _means(res, "f64")
    floor, _ = _means(res, "floor")
    assert np.all(f64 * 100 < floor)
    best = np.min([_means(res, s)[0] for s in core.F32_SETTINGS], axis=0)
    assert np.all(best > 0.6 * floor)
    assert np.all(best[-2:] < 1.5 * floor[-2:])
    h = res["headline"]
    assert h["ratio"]["f32_if_kahan"][0] > h["ratio"]["f32_if"][0]
    assert h["ratio"]["f32_if_paper"][0] * 10 < h["ratio"]["f32_if"][0]
    sweep = res["level_sweep"]
    for n in cfg.steps_per_orbit:
        cand = [x for x in sweep if x["n_steps"] == n]
        paper = next(x for x in cand if x["shift_pos"] == 0 and x["shift_vel"] == 0)
        assert min(x["err_exact_pos_mean"] for x in cand) <= paper["err_exact_pos_mean"]
        assert cand[0]["seed"] == cfg.seed + 1
        assert tuple(res["level_best"][str(n)]) in {(x["shift_pos"], x["shift_vel"]) for x in cand}
    # the paper's metric has a floor of ~2e-5 DU for every setting (period of the float32 state)
    for s in ("f64", "f32_if_kahan"):
        assert np.all(_means(res, s, "err_paper_pos_mean")[0] > 1e-5)


def test_bound_bounds_with_looseness(quick):
    cfg, res, _ = quick
    for r in res["rows"]:
        if r["units"] != "canonical" or abs(r["e"] - cfg.e) > 1e-12:
            continue
        assert r["coverage_pos"] >= 0.99 and r["coverage_vel"] >= 0.99, (r["setting"], r["n_steps"])
        if r["setting"] in core.IF_SETTINGS:
            assert r["looseness_pos"] <= 20, (r["setting"], r["n_steps"], r["looseness_pos"])


def test_confidence_intervals_and_seed(quick):
    cfg, res, _ = quick
    for r in res["rows"]:
        assert r["err_exact_pos_lo"] < r["err_exact_pos_mean"] < r["err_exact_pos_hi"]
    for r in res["runs"]:
        assert r["seed"] == cfg.seed
    for s, (m, lo, hi) in res["headline"]["ratio"].items():
        assert lo < m < hi, s
    assert res["headline"]["seed"] == cfg.seed and res["headline"]["runs"] == cfg.runs


def test_outputs_written(quick):
    cfg, res, paths = quick
    names = {os.path.basename(p) for p in paths}
    assert {"study.csv", "study.json", "fig4_measured_error.png", "fig5_roundoff_budget.png",
            "fig5b_roundoff_bound.png", "fig6_estimated_truncation.png", "fig7_ratio_eccentricity.png"} <= names
    with open(os.path.join(cfg.out, "study.json")) as f:
        js = json.load(f)
    assert len(js["rows"]) == len(res["rows"]) and js["headline"]["n_steps"] == max(cfg.steps_per_orbit)
    assert js["seed"] == cfg.seed and js["runs_per_case"] == cfg.runs and js["level_sweep"]
    for p in paths:
        assert os.path.getsize(p) > 100
    txt = study.format_table(res)
    for s in core.SETTINGS:
        assert s in txt
    assert "Eccentricity sweep" in txt and "Level sweep" in txt and "coverage" in txt and "95% CI" in txt


def test_ci_of_a_ratio():
    rng = np.random.default_rng(1)
    a, b = rng.uniform(1, 3, 400), rng.uniform(0.001, 0.003, 400)
    r, lo, hi = core.ratio_ci(a, b)
    assert r == pytest.approx(1000, rel=0.05) and lo < r < hi and hi / lo < 1.2


def test_cli_main_quick_smoke(tmp_path, capsys):
    rc = study.main(["--quick", "--steps", "200", "400", "--runs", "3", "--seed", "5", "--no-sweep", "--no-metric",
                     "--no-figures", "--quiet", "--workers", "1", "--out", str(tmp_path),
                     "--settings", "f32", "f32_if", "floor"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "f32 / f32_if " in out and "seed 5" in out
    js = json.loads((tmp_path / "study.json").read_text())
    assert js["seed"] == 5 and js["runs_per_case"] == 3 and js["config"]["settings"] == ["f32", "f32_if", "floor"]


def test_numpy_backend_gives_the_same_study_numbers():
    """The pure study on the numpy path (no numba) reproduces the compiled kernels' errors bit for bit."""
    kw = dict(steps_per_orbit=[200], runs=3, sweep_e=[], metric_settings=[], workers=1,
              settings=["f32", "f32_if", "f32_if_kahan", "f32_if_x64_kahan", "f32_if_paper", "floor", "f64"])
    a = core.run_study(core.StudyConfig.quick(**kw))
    b = core.run_study(core.StudyConfig.quick(backend="numpy", **kw))
    for ra, rb in zip(a["runs"], b["runs"]):
        assert ra["setting"] == rb["setting"]
        assert ra["err_exact_pos"] == rb["err_exact_pos"] and ra["bound_pos"] == rb["bound_pos"]


@pytest.mark.slow  # the full default study: about 45 s on two cores
def test_full_default_study_meets_the_aims(tmp_path):
    """The aims on the default study (400 runs, seed 20240517, 102400 steps at the smallest
    step): f32_if >= 1000x below f32 and f32_if_kahan >= 3000x (lower 95 % confidence limits), the
    best float32 setting within 1.5x of the floor at the two smallest steps, the bound's coverage
    >= 99 % everywhere and looseness <= 20x for the frames, under 60 s of wall time on 2 cores (the
    wall time itself is asserted on an idle machine; on a shared one, the processor time)."""
    import resource

    def cpu():
        return sum(getattr(resource.getrusage(w), f) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
                   for f in ("ru_utime", "ru_stime"))

    load = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), cpu()
    res = core.run_study(core.StudyConfig(out=str(tmp_path), figures=False))
    wall, used = time.perf_counter() - t0, cpu() - c0
    h = res["headline"]
    assert h["ratio"]["f32_if"][1] >= 1000, h["ratio"]["f32_if"]
    assert h["ratio"]["f32_if_kahan"][1] >= 3000, h["ratio"]["f32_if_kahan"]
    steps = sorted(res["config"]["steps_per_orbit"])
    for n in steps[-2:]:
        assert h["best_f32_over_floor"][str(n)][1] <= 1.5, h["best_f32_over_floor"]
    assert h["bound_coverage_min"][0] >= 0.99, h["bound_coverage_min"]
    assert h["bound_looseness_if_max"][0] <= 20, h["bound_looseness_if_max"]
    # wall time on 2 cores: measured directly when the machine is otherwise idle; on a shared, loaded
    # machine the processor time it needs must fit in 60 s of both cores (wall = CPU / 2 at best)
    if load < 1.0:
        assert wall < 60, (wall, used)
    assert used / 2 < 45, (wall, used, load)


_BLOCKER = textwrap.dedent("""
    import sys

    class _Blocked:
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("numba", "matplotlib"):
                raise ModuleNotFoundError(f"No module named {name!r} (blocked by the test)", name=name)
            return None

    sys.meta_path.insert(0, _Blocked())
    sys.argv = ["rfm"] + sys.argv[1:]
    from clients.programs.cli import main
    raise SystemExit(main())
""")


@pytest.mark.parametrize("extra", [[], ["--no-figures"]])
def test_study_without_numba_or_matplotlib_says_how_to_install_them(tmp_path, extra):
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", _BLOCKER, "study", "--quick", "--out", str(tmp_path), *extra],
                          capture_output=True, text=True, cwd=root, timeout=120)
    assert proc.returncode == study.EXIT_MISSING_DEPENDENCY != 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "pip install" in lines[0] and "[study]" in lines[0], lines[0]
    assert ("numba and matplotlib" if not extra else "needs numba,") in lines[0], lines[0]
    assert not any(tmp_path.iterdir())  # nothing ran, nothing written


def test_vehicle_and_server_paths_do_not_import_numba():
    """The integrator's default backend runs on numpy when numba cannot be imported, with the
    same bits, and the server package imports no numba."""
    code = textwrap.dedent("""
        import sys

        class _Blocked:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] == "numba":
                    raise ModuleNotFoundError("No module named 'numba' (blocked)", name=name)
                return None

        sys.meta_path.insert(0, _Blocked())
        import numpy as np
        import rfm_server.service, clients.programs.vehicle
        from rfm_server.precision import integrators as I
        ln = I.make_lanes(np.array([[40.0, 0.0, 0.0]]), np.array([[0.0, 0.158, 0.0]]), np.float32)
        I.integrate(ln, 0.5, 10, 1.0)
        assert not I.numba_available() and "numba" not in sys.modules
        try:
            I.integrate(ln, 0.5, 1, 1.0, backend="numba")
        except ImportError as exc:
            assert "rfm[study]" in str(exc)
        else:
            raise AssertionError("backend='numba' ran without numba")
        print(repr(ln.x.tolist()))
    """)
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, timeout=120)
    assert proc.returncode == 0, proc.stderr
    from rfm_server.precision import integrators as I

    ln = I.make_lanes(np.array([[40.0, 0.0, 0.0]]), np.array([[0.0, 0.158, 0.0]]), np.float32)
    I.integrate(ln, 0.5, 10, 1.0, backend="numba")
    assert proc.stdout.strip() == repr(ln.x.tolist())
