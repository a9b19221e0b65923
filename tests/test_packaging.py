"""What an install brings: the base is the four packages the system is built on, the study's
compiled kernel and figures are an extra, and the test tools only come with the tests."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())

#: what a base install must not pull, and what each belongs to
NOT_IN_BASE = {"numba": "study", "matplotlib": "study", "jsonschema": "test"}

# a child interpreter in which the packages above cannot be imported, as after `pip install .`
_BLOCKER = (
    "import sys, importlib.abc\n"
    "class Block(importlib.abc.MetaPathFinder):\n"
    "    def find_spec(self, name, path=None, target=None):\n"
    f"        if name.split('.')[0] in {sorted(NOT_IN_BASE)!r}:\n"
    "            raise ModuleNotFoundError(f'No module named {name!r} (blocked)', name=name)\n"
    "        return None\n"
    "sys.meta_path.insert(0, Block())\n"
)


def _requirement_names(reqs: list[str]) -> set[str]:
    out = set()
    for r in reqs:
        name = r.split(";")[0].split("[")[0]
        for sep in "<>=!~ ":
            name = name.split(sep)[0]
        out.add(name.strip().lower())
    return out


def test_base_dependencies_are_the_four_the_system_is_built_on():
    assert _requirement_names(PYPROJECT["project"]["dependencies"]) == {
        "numpy", "msgpack", "eclipse-zenoh", "rerun-sdk"}


def test_study_and_test_tools_are_extras():
    extras = {k: _requirement_names(v) for k, v in PYPROJECT["project"]["optional-dependencies"].items()}
    for pkg, extra in NOT_IN_BASE.items():
        assert pkg in extras[extra], (pkg, extra)
    assert "rfm" in extras["test"]  # the tests install the study extra too (rfm[study])


def test_server_client_and_demo_programs_import_without_the_extras():
    code = _BLOCKER + (
        "import rfm_server, rfm_server.service, rfm_server.__main__, clients\n"
        "import clients.programs.vehicle, clients.programs.monitor, clients.programs.display\n"
        "import clients.programs.demo, clients.programs.cli\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {sorted(NOT_IN_BASE)!r})\n"
        "assert not bad, bad\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
