"""The quick study reproduces the paper's observations 1 and 2 on its own numbers."""

import json
import os

import numpy as np
import pytest

from clients.programs import study


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    cfg = study.StudyConfig.quick(out=str(out), workers=2, sweep_e=[0.2583, 0.9],
                                  metric_settings=["f32", "f32_if"])
    res = study.run_study(cfg, progress=False)
    paths = study.write_outputs(res, cfg.out) + study.make_figures(res, cfg.out)
    return cfg, res, paths


def _means(res, setting, key="err_exact_pos_mean", e=0.2583, units="canonical"):
    rows = study._select(res["rows"], setting, e, units)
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
