"""The public surface of the core, compared with what the modules hold (``vars``), and its
independence from the network."""

from __future__ import annotations

import __future__
import importlib
import inspect
import pkgutil
import subprocess
import sys
import types

import pytest

import rfm_server
import rfm_server.frames
from rfm_server.frames import errors

CORE_MODULES = ["frames.errors", "frames.units", "frames.rotations", "frames.transforms", "frames.motion", "frames.tree", "frames.kepler", "frames.names", "frames.checks",
                "frames.timescales", "frames.ephemeris", "frames.ephemeris_kernels", "frames.geodesy"]

#: names a core module re-exports on purpose, from another core module
REEXPORTS = {"rfm_server.frames.tree": {"validate_frame_name"}}


def _public(namespace: dict) -> dict:
    """The public names of a namespace, without modules and ``from __future__`` features."""
    return {
        n: v
        for n, v in namespace.items()
        if not n.startswith("_") and not isinstance(v, (types.ModuleType, __future__._Feature))
    }


def _origin(value) -> str | None:
    """The module a class or function was defined in; None for data (a constant)."""
    if inspect.isclass(value) or inspect.isroutine(value) or callable(value):
        return getattr(value, "__module__", None) or "?"
    return None


def test_package_all_is_exactly_its_public_names():
    public = set(_public(vars(rfm_server)))
    assert set(rfm_server.__all__) == public
    assert len(rfm_server.__all__) == len(set(rfm_server.__all__))
    assert {"InternalError", "RequestTimeoutError", "IntermediateMotion"} <= public


def test_star_import_gives_exactly_all():
    ns: dict = {}
    exec("from rfm_server import *", ns)
    assert set(ns) - {"__builtins__"} == set(rfm_server.__all__)


def test_every_error_class_and_motion_model_is_exported():
    assert {cls.__name__ for cls in errors.CODES.values()} <= set(rfm_server.__all__)
    from rfm_server.frames import motion

    models = {n for n, v in vars(motion).items() if inspect.isclass(v) and issubclass(v, motion.Motion)}
    assert {n for n in models if not n.startswith("_")} <= set(rfm_server.__all__)


def _frame_modules() -> list[str]:
    return sorted(f"rfm_server.frames.{m.name}" for m in pkgutil.iter_modules(rfm_server.frames.__path__))


def test_core_modules_list_every_frame_module():
    assert sorted(f"rfm_server.{m}" for m in CORE_MODULES) == _frame_modules()


@pytest.mark.parametrize("name", _frame_modules())
def test_frame_module_all_is_exactly_what_it_defines(name):
    """``__all__`` = the public classes and functions defined in the module plus its public
    constants (and its deliberate re-exports): a helper imported from another core module must
    be private (``_name``) or re-exported on purpose."""
    m = importlib.import_module(name)
    public = _public(vars(m))
    defined = {n for n, v in public.items() if _origin(v) in (None, name)}
    imported_core = {n for n, v in public.items() if (_origin(v) or "").startswith("rfm_server") and _origin(v) != name}
    assert imported_core == REEXPORTS.get(name, set()), "imported core names should be private (_name)"
    assert set(m.__all__) == defined | imported_core
    assert len(m.__all__) == len(set(m.__all__))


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
        "AccessDeniedError": 18,
        "NotPrimaryError": 19,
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
def test_benchmark_runs_and_meets_the_aims(tmp_path):
    """bench/bench_core.py --quick: it runs, compares answers with pytransform3d, and the
    performance aims hold with margin (measured 15x and 80-100 M states/s)."""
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


def test_the_schema_carries_the_frame_name_rule_of_the_core():
    """One rule per fact: the wire contract's frame_name is the core's pattern and length."""
    import json
    from pathlib import Path

    from rfm_server.frames import names

    common = json.loads((Path(__file__).resolve().parents[1] / "schemas" / "common.json").read_text())
    rule = common["$defs"]["frame_name"]
    assert rule["pattern"] == names.FRAME_NAME_PATTERN
    assert rule["maxLength"] == names.MAX_NAME_LENGTH and rule["minLength"] == 1
    # the same verdict as the tree's check, trailing newline included
    for name in ("a", "sun/earth", "a\n", "a/", "/a", "a//b", "x" * 201, "a b", "a*"):
        assert names.is_frame_name(name) == (name in ("a", "sun/earth"))
