"""What an install brings: the base is the four packages the system is built on, the study's
compiled kernel and figures are an extra, and the test tools only come with the tests."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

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


@pytest.mark.slow
def test_a_wheel_carries_the_schemas_networks_and_tables_and_finds_them_without_the_source_tree(tmp_path):
    """``pip wheel .``, unpacked beside no repository: the package finds its schemas, the
    shipped frame networks (``rfm-server``'s default, the demo's) and the TDB - TT table in
    itself, each byte for byte the repository's."""
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path / "whl"), str(ROOT)],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    (wheel,) = (tmp_path / "whl").glob("rfm-*.whl")
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        z.extractall(site)
    shipped = {f"rfm_server/schemas/{p.name}": p for p in (ROOT / "schemas").glob("*.json")}
    shipped |= {f"rfm_server/data/{p.name}": p for p in (ROOT / "deploy" / "frames").glob("*.toml")}
    shipped |= {f"rfm_server/frames/{p.name}": p for p in (ROOT / "rfm_server" / "frames").glob("*.txt")}
    assert len(shipped) >= 25
    for inside, src in shipped.items():
        assert inside in names, inside
        assert (site / inside).read_bytes() == src.read_bytes(), inside
    code = (
        "import json, rfm_server\n"
        "from rfm_server.__main__ import default_frames_file\n"
        "from rfm_server.protocol.codec import schema_dir, SchemaSet\n"
        "from clients.programs.demo import demo_network\n"
        "from rfm_server.frames import timescales\n"
        "print(json.dumps({'pkg': rfm_server.__file__, 'frames': default_frames_file(), 'schemas': str(schema_dir()),\n"
        "                  'n_schemas': len(SchemaSet().by_name), 'demo': demo_network()[0],\n"
        "                  'tdb': timescales.tdb_minus_tt(0.0)}))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "RFM_SCHEMA_DIR")}
    env["PYTHONPATH"] = str(site)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    got = json.loads(res.stdout)
    pkg = site / "rfm_server"
    assert Path(got["pkg"]).resolve().parent == pkg.resolve()
    assert Path(got["frames"]).resolve() == (pkg / "data" / "solar_system.toml").resolve()
    assert Path(got["demo"]).resolve() == (pkg / "data" / "demo.toml").resolve()
    assert Path(got["schemas"]).resolve() == (pkg / "schemas").resolve()
    assert got["n_schemas"] == len(list((ROOT / "schemas").glob("*.json")))
    assert abs(got["tdb"]) < 2e-3  # TDB - TT in seconds: within its 1.7 ms amplitude
