"""Packaging: the layers install and import as ``probgrasp.<layer>`` and nothing else.

The design card's folders (``models/``, ``inference/``, ``sim/``, ``reports/``) sit at the
repository root but map to ``probgrasp.models`` etc. (setuptools ``package-dir``).  These checks
run a fresh interpreter in a folder outside the repository, so neither the repository root nor
pytest's ``sys.path`` entries are importable there: only what is installed.
"""

import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LAYERS = ("models", "sim", "inference", "reports")
DIST_VERSION = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]


def run_python(code: str, cwd: Path, pythonpath: Path | None = None) -> dict:
    """Run ``code`` in a fresh interpreter in ``cwd``; it prints one JSON object, returned."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP", "PYTHONSAFEPATH")}
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    res = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_layers_import_under_probgrasp_beside_decoy_packages(tmp_path):
    """A user's own models/, sim/ ... in the working folder neither shadow nor are shadowed."""
    for name in LAYERS:
        (tmp_path / name).mkdir()
        (tmp_path / name / "__init__.py").write_text("X = 1\n")
    out = run_python(
        "import json, probgrasp.models, probgrasp.sim, probgrasp.inference, probgrasp.reports\n"
        "import models, sim, inference, reports\n"
        "ours = {n: getattr(probgrasp, n) for n in ('models', 'sim', 'inference', 'reports')}\n"
        "theirs = {'models': models, 'sim': sim, 'inference': inference, 'reports': reports}\n"
        "print(json.dumps({'ours': {n: m.__file__ for n, m in ours.items()},\n"
        "                  'decoy_x': {n: getattr(m, 'X', None) for n, m in theirs.items()},\n"
        "                  'decoy_file': {n: m.__file__ for n, m in theirs.items()},\n"
        "                  'has_load_scenario': hasattr(probgrasp.models, 'load_scenario')}))\n",
        cwd=tmp_path)
    assert out["has_load_scenario"]
    for name in LAYERS:
        assert out["decoy_x"][name] == 1, name
        assert Path(out["decoy_file"][name]).resolve() == (tmp_path / name / "__init__.py").resolve()
        ours = Path(out["ours"][name]).resolve()
        assert ours.parent.name == name and not ours.is_relative_to(tmp_path.resolve()), ours


def test_no_generic_top_level_names_installed(tmp_path):
    out = run_python(
        "import importlib, importlib.metadata, json\n"
        "found = {}\n"
        "for n in ('models', 'sim', 'inference', 'reports'):\n"
        "    try:\n"
        "        found[n] = getattr(importlib.import_module(n), '__file__', '?')\n"
        "    except ModuleNotFoundError:\n"
        "        found[n] = None\n"
        "top = importlib.metadata.distribution('probgrasp').read_text('top_level.txt')\n"
        "print(json.dumps({'found': found, 'top_level': (top or '').split()}))\n",
        cwd=tmp_path)
    assert out["found"] == dict.fromkeys(LAYERS), out["found"]
    assert out["top_level"] == ["probgrasp"]


def test_editable_install_maps_the_layer_folders(tmp_path):
    """``uv sync`` installs editable: setuptools' finder maps each name to its source folder, so
    a live edit of ``models/*.py`` is what ``import probgrasp.models`` runs (no copy)."""
    finder = next((f for f in sys.meta_path
                   if getattr(f, "__module__", "").startswith("__editable___probgrasp")), None)
    if finder is None:
        pytest.skip("probgrasp is not an editable install here (no setuptools editable finder)")
    mapping = sys.modules[finder.__module__].MAPPING
    root = Path(mapping["probgrasp"]).parent  # REPO, unless this venv belongs to another checkout
    want = {"probgrasp": str(root / "probgrasp")} | {f"probgrasp.{n}": str(root / n) for n in LAYERS}
    assert mapping == want
    out = run_python(
        "import json, probgrasp.models, probgrasp.sim, probgrasp.inference, probgrasp.reports\n"
        "import probgrasp.models.scenario\n"
        "print(json.dumps({n: getattr(probgrasp, n).__file__ for n in "
        "('models', 'sim', 'inference', 'reports')} | "
        "{'scenario': probgrasp.models.scenario.__file__}))\n",
        cwd=tmp_path)
    for name in LAYERS:
        assert Path(out[name]) == root / name / "__init__.py", name
    assert Path(out["scenario"]) == root / "models" / "scenario.py"


def _uv() -> str | None:
    local = REPO / ".tools" / "bin" / "uv"  # `make env` installs the pinned uv here
    return str(local) if local.exists() else shutil.which("uv")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    uv = _uv()
    if uv is None:
        pytest.skip(f"uv not found ({REPO / '.tools/bin/uv'} absent, none on PATH): `make env` installs it")
    out = tmp_path_factory.mktemp("dist")
    # sdist first, then the wheel from the unpacked sdist (uv's default): the wheel is built in a
    # clean folder, not from a build/ left in the checkout, and the sdist must carry the data too
    res = subprocess.run([uv, "build", "--no-progress", "--python", sys.executable, "--out-dir",
                          str(out), str(REPO)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    wheels = list(out.glob("probgrasp-*.whl"))
    assert len(wheels) == 1, sorted(p.name for p in out.iterdir())
    return wheels[0]


def test_wheel_holds_only_probgrasp(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    dist_info = f"probgrasp-{DIST_VERSION}.dist-info/"
    stray = [n for n in names if not (n.startswith("probgrasp/") or n.startswith(dist_info))]
    assert not stray, stray
    # every module of every layer, and the package data
    for name in LAYERS:
        for p in (REPO / name).rglob("*.py"):
            if "__pycache__" not in p.parts:
                assert f"probgrasp/{name}/{p.relative_to(REPO / name).as_posix()}" in names, p
    scenarios = sorted(p.name for p in (REPO / "models" / "scenarios").glob("*.toml"))
    templates = sorted(p.name for p in (REPO / "reports" / "templates").glob("*.j2"))
    assert "paper.toml" in scenarios and templates
    for s in scenarios:
        assert f"probgrasp/models/scenarios/{s}" in names, s
    for t in templates:
        assert f"probgrasp/reports/templates/{t}" in names, t
    top = zipfile.ZipFile(wheel).read(dist_info + "top_level.txt").decode().split()
    assert top == ["probgrasp"]


def test_unpacked_wheel_imports_and_finds_its_data(wheel, tmp_path):
    """Import from the unpacked wheel, not from the editable install in the venv.

    ``PYTHONPATH`` entries are searched by ``PathFinder``, which sits on ``sys.meta_path`` before
    the editable finder (setuptools appends that one), so the unpacked copy wins; the test checks
    that every module really came from it.
    """
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    work = tmp_path / "work"
    work.mkdir()
    out = run_python(
        "import json\n"
        "import jinja2\n"
        "import probgrasp, probgrasp.models, probgrasp.sim, probgrasp.inference, probgrasp.reports\n"
        "from pathlib import Path\n"
        "from probgrasp.models.scenario import builtin_scenarios\n"
        "sc = probgrasp.models.load_scenario('paper')\n"
        "tdir = Path(probgrasp.reports.__file__).parent / 'templates'\n"
        "jinja2.Environment(loader=jinja2.FileSystemLoader(tdir)).get_template('report.html.j2')\n"
        "mods = [probgrasp, probgrasp.models, probgrasp.sim, probgrasp.inference, probgrasp.reports]\n"
        "print(json.dumps({'files': [m.__file__ for m in mods], 'scenario': sc.name,\n"
        "                  'true_pose': list(sc.object.true_pose),\n"
        "                  'builtin': sorted(builtin_scenarios())}))\n",
        cwd=work, pythonpath=site)
    for f in out["files"]:
        assert Path(f).resolve().is_relative_to(site.resolve()), f
    assert out["scenario"] == "paper" and out["true_pose"] == [0.0, -0.3, -15.0]
    assert out["builtin"] == sorted(p.stem for p in (REPO / "models" / "scenarios").glob("*.toml"))
