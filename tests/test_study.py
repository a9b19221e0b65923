"""The quick study reproduces the paper's observations 1 and 2 on its own numbers; the program
writes its files and figures, and without numba or matplotlib says how to install them."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from clients.programs import study
from rfm_server.precision import study as core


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
    with_if, n2 = _means(res, "f32_if")
    assert n1 == n2 == sorted(cfg.steps_per_orbit)
    assert np.all(with_if < plain), (with_if, plain)
    # max with IF below the mean without (the paper's stronger statement) at small steps
    mx, _ = _means(res, "f32_if", "err_exact_pos_max")
    assert np.all(mx[1:] < plain[1:])


def test_observation_2_ratio_grows_as_step_shrinks(quick):
    _, res, _ = quick
    plain, _ = _means(res, "f32")
    with_if, _ = _means(res, "f32_if")
    ratio = plain / with_if
    assert np.all(np.diff(ratio) > 0), ratio
    assert ratio[-1] > 100  # two orders of magnitude at the smallest step


def test_reference_and_kahan_settings(quick):
    _, res, _ = quick
    f64, _ = _means(res, "f64")
    for s in ("f32", "f32_if", "f32_if_kahan", "f32_kahan"):
        m, _ = _means(res, s)
        assert np.all(f64 < m)
    h = res["headline"]
    assert h["ratio_f32_over_f32_if_kahan"] > h["ratio_f32_over_f32_if"] * 0.8


def test_outputs_written(quick):
    cfg, res, paths = quick
    names = {os.path.basename(p) for p in paths}
    assert {"study.csv", "study.json", "fig4_measured_error.png", "fig5_estimated_roundoff.png",
            "fig6_estimated_truncation.png", "fig7_ratio_eccentricity.png"} <= names
    with open(os.path.join(cfg.out, "study.json")) as f:
        js = json.load(f)
    assert len(js["rows"]) == len(res["rows"]) and js["headline"]["n_steps"] == max(cfg.steps_per_orbit)
    for p in paths:
        assert os.path.getsize(p) > 100
    txt = study.format_table(res)
    assert "f32_if" in txt and "Eccentricity sweep" in txt


def test_metric_units_relative_error_unchanged(quick):
    _, res, _ = quick
    for s in ("f32", "f32_if"):
        c, _ = _means(res, s, "rel_err_exact_pos_mean")
        m, _ = _means(res, s, "rel_err_exact_pos_mean", units="metric")
        assert np.all(np.abs(np.log10(m / c)) < 1.0), (s, c, m)


def test_cli_main_quick_smoke(tmp_path, capsys):
    rc = study.main(["--quick", "--steps", "200", "400", "--runs", "3", "--no-sweep", "--no-metric",
                     "--no-figures", "--quiet", "--workers", "1", "--out", str(tmp_path)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "ratio_f32_over_f32_if" in out
    assert (tmp_path / "study.csv").exists()


def test_numpy_backend_gives_the_same_study_numbers():
    """The pure study on the numpy path (no numba) reproduces the compiled kernels' errors bit for bit."""
    kw = dict(steps_per_orbit=[200], runs=3, sweep_e=[], metric_settings=[], workers=1,
              settings=["f32", "f32_if", "f32_if_kahan"])
    a = core.run_study(core.StudyConfig.quick(**kw))
    b = core.run_study(core.StudyConfig.quick(backend="numpy", **kw))
    for ra, rb in zip(a["runs"], b["runs"]):
        assert ra["setting"] == rb["setting"]
        assert ra["err_exact_pos"] == rb["err_exact_pos"] and ra["est_roundoff_pos"] == rb["est_roundoff_pos"]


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
