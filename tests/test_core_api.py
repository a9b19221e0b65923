"""The public surface of the core and its independence from the network (issue 2)."""

from __future__ import annotations

import subprocess
import sys

import pytest

import rfm_server
from rfm_server.frames import errors

INTENDED_PUBLIC_SURFACE = {
    # errors
    "FrameError",
    "UnknownFrameError",
    "NotConnectedError",
    "ExtrapolationError",
    "PastExtrapolationError",
    "FutureExtrapolationError",
    "InvalidDefinitionError",
    "DuplicateFrameError",
    "CycleError",
    "InvalidNameError",
    "NotOwnerError",
    "InvalidMessageError",
    "LimitExceededError",
    "StaleFrameError",
    "ServerUnavailableError",
    # motion models
    "Motion",
    "FrameState",
    "FixedMotion",
    "UniformMotion",
    "SampledMotion",
    "KeplerMotion",
    "ComposedMotion",
    "motion_from_dict",
    # transforms and tree
    "StateTransform",
    "Frame",
    "FrameTree",
    "validate_frame_name",
}

CORE_MODULES = ["frames.errors", "frames.units", "frames.rotations", "frames.transforms", "frames.motion", "frames.tree", "frames.kepler", "frames.names", "frames.checks"]


def test_all_is_exactly_the_intended_public_surface():
    assert set(rfm_server.__all__) == INTENDED_PUBLIC_SURFACE
    assert len(rfm_server.__all__) == len(set(rfm_server.__all__))
    for name in rfm_server.__all__:
        assert getattr(rfm_server, name) is not None


def test_star_import_gives_exactly_all():
    ns: dict = {}
    exec("from rfm_server import *", ns)
    assert set(ns) - {"__builtins__"} == INTENDED_PUBLIC_SURFACE


def test_core_modules_declare_all_that_resolves():
    import importlib

    for mod in CORE_MODULES:
        m = importlib.import_module(f"rfm_server.{mod}")
        assert hasattr(m, "__all__"), mod
        for name in m.__all__:
            assert hasattr(m, name), f"rfm_server.{mod}.__all__ names missing {name!r}"


def test_importing_the_core_imports_no_zenoh():
    code = (
        "import sys\n"
        "import rfm_server\n"
        + "".join(f"import rfm_server.{m}\n" for m in CORE_MODULES)
        + "from rfm_server import FrameTree, FixedMotion\n"
        "t = FrameTree('w'); t.add('a', 'w', FixedMotion([1.0, 0, 0])); t.transform('a', 'w', 0.0)\n"
        "bad = sorted(m for m in sys.modules if m == 'zenoh' or m.startswith('zenoh.'))\n"
        "assert not bad, bad\n"
        "print('ok', 'rfm_server.frames.tree' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok True"


def test_error_codes_are_stable_and_round_trip():
    expected = {
        "FrameError": 1,
        "UnknownFrameError": 2,
        "NotConnectedError": 3,
        "ExtrapolationError": 4,
        "PastExtrapolationError": 5,
        "FutureExtrapolationError": 6,
        "InvalidDefinitionError": 7,
        "DuplicateFrameError": 8,
        "CycleError": 9,
        "InvalidNameError": 10,
        "NotOwnerError": 11,
        "InvalidMessageError": 12,
        "LimitExceededError": 13,
        "StaleFrameError": 14,
        "ServerUnavailableError": 15,
        "InternalError": 16,
        "RequestTimeoutError": 17,
    }
    assert {cls.__name__: code for code, cls in errors.CODES.items()} == expected
    for code, cls in errors.CODES.items():
        exc = cls("some message")
        assert isinstance(exc, errors.FrameError)
        d = exc.to_dict()
        assert d == {"code": code, "name": cls.__name__, "message": "some message"}
        assert cls("m", field="a.b").to_dict()["field"] == "a.b"
        back = errors.from_code(d["code"], d["message"])
        assert type(back) is cls and str(back) == "some message"
    unknown = errors.from_code(999, "future")
    assert type(unknown) is errors.FrameError and "999" in str(unknown)
    # the hierarchy drawn in the errors module
    assert issubclass(errors.PastExtrapolationError, errors.ExtrapolationError)
    assert issubclass(errors.CycleError, errors.InvalidDefinitionError)
    assert issubclass(errors.UnknownFrameError, KeyError)
    assert issubclass(errors.InvalidDefinitionError, ValueError)


@pytest.mark.slow
def test_benchmark_runs_and_meets_the_issue_aims(tmp_path):
    """bench/bench_core.py --quick: it runs, compares answers with pytransform3d, and the
    aims of issue 2 hold with margin (measured 15x and 80-100 M states/s)."""
    import json
    from pathlib import Path

    bench = Path(__file__).resolve().parents[1] / "bench" / "bench_core.py"
    out_json = tmp_path / "bench.json"
    out = subprocess.run(
        [sys.executable, str(bench), "--quick", "--json", str(out_json)], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    assert "### Single cached lookup" in out.stdout and "### Batch" in out.stdout
    figures = json.loads(out_json.read_text())
    row = next(r for r in figures["lookup"] if r["n"] == 1000)
    assert row["p3d_us"] / row["rfm6_us"] >= 3.0
    assert figures["batch"]["rfm"] >= 10e6
