"""Plugins from outside the repository (issue #11 part 4).

The end-to-end cases run the real command line (``python -m probgrasp``) from a temporary
directory outside the repository that holds decoy ``models/``, ``sim/``, ``inference/`` and
``reports/`` packages, with a copy of ``examples/finger_bias_plugin.py`` as the user's plugin.
The unit cases check :mod:`probgrasp.plugins` and the model registry's entry points in-process,
on copies of the registries so nothing leaks into other tests.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import jax.numpy as jnp
import pytest

from probgrasp.inference import engines as engine_registry
from probgrasp.models import PAPER_MODEL, Scenario, ScenarioError
from probgrasp.models import registry as model_registry
from probgrasp.plugins import PluginError, load_plugin, load_plugins, read_plugins_json

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"
PLUGIN = "finger_bias_plugin.py"
LAYERS = ("models", "sim", "inference", "reports")


# --- helpers -----------------------------------------------------------------------------------


def _env():
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)  # nothing but the installed package and the cwd
    env.setdefault("MPLBACKEND", "Agg")
    return env


def run_cli(cwd, *args, timeout=600):
    return subprocess.run([sys.executable, "-m", "probgrasp", *map(str, args)], cwd=cwd, env=_env(),
                          capture_output=True, text=True, timeout=timeout)


def assert_ok(proc):
    assert proc.returncode == 0, (proc.returncode, proc.stdout[-3000:], proc.stderr[-3000:])


def assert_one_line_error(proc, *needles):
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-2000:], proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr
    err = proc.stderr.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("error: "), err
    for n in needles:
        assert n in err, (n, err)


@pytest.fixture
def outside(tmp_path):
    """A user's folder outside the repository: decoy layer packages, the example plugin + scenario."""
    assert REPO not in tmp_path.parents
    for name in LAYERS:
        (tmp_path / name).mkdir()
        (tmp_path / name / "__init__.py").write_text(
            f'DECOY = "{name}"\nraise_on = None  # the user\'s own {name}/ package, not probgrasp\'s\n')
    shutil.copy(EXAMPLES / PLUGIN, tmp_path / PLUGIN)
    shutil.copy(EXAMPLES / "finger-bias.toml", tmp_path / "finger-bias.toml")
    return tmp_path


# --- end to end, from outside the repository -----------------------------------------------------


def test_layers_import_as_probgrasp_beside_decoys(outside):
    code = ("import probgrasp.models, probgrasp.sim, probgrasp.inference, probgrasp.reports, models, sim\n"
            "import pathlib\n"
            "assert models.DECOY == 'models' and sim.DECOY == 'sim', models.__file__\n"
            "here = pathlib.Path.cwd().resolve()\n"
            "for m in (probgrasp.models, probgrasp.sim, probgrasp.inference, probgrasp.reports):\n"
            "    assert here not in pathlib.Path(m.__file__).resolve().parents, m.__file__\n"
            "print('ok', models.__file__)\n")
    proc = subprocess.run([sys.executable, "-c", code], cwd=outside, env=_env(), capture_output=True,
                          text=True, timeout=300)
    assert_ok(proc)
    assert Path(proc.stdout.split()[1]).resolve() == (outside / "models" / "__init__.py").resolve()


def test_scenarios_lists_plugin_model_and_engine(outside):
    proc = run_cli(outside, "scenarios", "--plugin", PLUGIN)
    assert_ok(proc)
    models = next(line for line in proc.stdout.splitlines() if line.startswith("models: "))
    engines = next(line for line in proc.stdout.splitlines() if line.startswith("engines: "))
    def names(line):
        return set(line.split(": ", 1)[1].split(", "))

    assert {"finger-bias", "paper"} <= names(models)
    assert {"prior-is", "pf-bayes"} <= names(engines)
    # without the plugin neither is there (the shipped per-finger-bias is another model)
    plain = run_cli(outside, "scenarios")
    assert_ok(plain)
    lines = plain.stdout.splitlines()
    assert "finger-bias" not in names(next(ln for ln in lines if ln.startswith("models: ")))
    assert "prior-is" not in names(next(ln for ln in lines if ln.startswith("engines: ")))


def test_demo_with_plugin_model_then_report_then_plugin_gone(outside):
    proc = run_cli(outside, "demo", "--plugin", PLUGIN, "--scenario", "finger-bias.toml",
                   "--engine", "pf-bayes", "--particles", 200, "--out", "run")
    assert_ok(proc)
    run = outside / "run"
    (record,) = json.loads((run / "plugins.json").read_text())
    assert record["spec"] == PLUGIN
    assert Path(record["path"]) == (outside / PLUGIN).resolve()
    assert record["module"].startswith("probgrasp_plugin_finger_bias_plugin_")
    summary = json.loads((run / "summary.json").read_text())
    assert summary["model"] == "finger-bias" and {"bias1", "bias2"} <= set(summary["sites"])
    # the report runs no recorded plugin unless asked: the model is unknown, one line
    (run / "report.html").unlink()
    assert_one_line_error(run_cli(outside, "report", "run"), "unknown model 'finger-bias'",
                          "--trust-plugins")
    # asked: the plugin comes from plugins.json (its sha256 matches)
    assert_ok(run_cli(outside, "report", "run", "--trust-plugins"))
    assert (run / "report.html").is_file()
    # the plugin file is gone: one line naming it, exit 2
    (outside / PLUGIN).unlink()
    assert_one_line_error(run_cli(outside, "report", "run", "--trust-plugins"),
                          str((outside / PLUGIN).resolve()), "no longer exists")


def test_demo_with_plugin_engine(outside):
    proc = run_cli(outside, "demo", "--plugin", PLUGIN, "--engine", "prior-is", "--particles", 200,
                   "--out", "run")
    assert_ok(proc)
    assert json.loads((outside / "run" / "summary.json").read_text())["engine"] == "prior-is"
    assert len(json.loads((outside / "run" / "plugins.json").read_text())) == 1


def test_calibrate_with_plugin_model_and_engine(outside):
    proc = run_cli(outside, "calibrate", "--plugin", PLUGIN, "--scenario", "finger-bias.toml",
                   "--engine", "prior-is", "--replications", 10, "--draws", 9, "--particles", 200,
                   "--out", "cal")
    assert_ok(proc)
    sbc = json.loads((outside / "cal" / "sbc.json").read_text())
    assert sbc["engine"] == "prior-is" and {"bias1", "bias2"} <= set(sbc["sites"])
    assert json.loads((outside / "cal" / "plugins.json").read_text())[0]["spec"] == PLUGIN
    assert_ok(run_cli(outside, "report", "cal", "--trust-plugins"))


@pytest.mark.slow
def test_compare_with_plugin_engine(outside):
    proc = run_cli(outside, "compare", "--plugin", PLUGIN, "--engines", "prior-is,smc", "--seeds", 2,
                   "--replicates", 2, "--particles", 200, "--out", "cmp")
    assert_ok(proc)
    engines = {r.get("engine") for r in json.loads((outside / "cmp" / "comparison.json").read_text())}
    assert {"prior-is", "smc"} <= engines
    assert json.loads((outside / "cmp" / "plugins.json").read_text())[0]["spec"] == PLUGIN


@pytest.mark.parametrize("spec, needle", [
    ("nothere.py", "no such file"),
    ("broken.py", "RuntimeError: boom"),
    ("no_such_package.plugin", "No module named 'no_such_package'"),
])
def test_bad_plugin_is_one_line(outside, spec, needle):
    (outside / "broken.py").write_text('raise RuntimeError("boom\\nsecond line")\n')
    proc = run_cli(outside, "scenarios", "--plugin", spec)
    assert_one_line_error(proc, f"--plugin: cannot import {spec!r}", needle)


def test_readme_recipe_as_a_user_plugin(outside):
    """The README's alternative-model recipe, as a user's file: it loads with --plugin."""
    readme = (REPO / "README.md").read_text()
    section = readme.split("### Defining an alternative model", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert "probgrasp.models" in code and "from models" not in code
    name = re.search(r'name="([^"]+)"', code).group(1)
    (outside / "recipe.py").write_text(code)
    proc = run_cli(outside, "scenarios", "--plugin", "recipe.py")
    assert_ok(proc)
    assert name in next(line for line in proc.stdout.splitlines() if line.startswith("models: "))
    check = (f"from probgrasp.plugins import load_plugin\nload_plugin('recipe.py')\n"
             f"from probgrasp.models import Scenario, get_model, latent_sites\n"
             f"sc = Scenario(model={name!r})\n"
             f"print(latent_sites(get_model(sc.model), sc))\n")
    proc = subprocess.run([sys.executable, "-c", check], cwd=outside, env=_env(), capture_output=True,
                          text=True, timeout=300)
    assert_ok(proc)
    assert "x0" in proc.stdout


@pytest.mark.slow
def test_readme_recipe_runs_through_demo_and_report(outside):
    """The issue's must-show: a plugin file outside the repository that registers the README
    recipe's model runs through ``demo --plugin FILE --scenario its.toml`` and ``report``."""
    readme = (REPO / "README.md").read_text()
    section = readme.split("### Defining an alternative model", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    name = re.search(r'name="([^"]+)"', code).group(1)
    (outside / "recipe.py").write_text(code)
    toml = (EXAMPLES / "finger-bias.toml").read_text()
    (outside / "recipe.toml").write_text(re.sub(r'(?m)^model = ".*"$', f'model = "{name}"', toml))
    proc = run_cli(outside, "demo", "--plugin", "recipe.py", "--scenario", "recipe.toml",
                   "--engine", "smc", "--particles", "300", "--out", "run")
    assert_ok(proc)
    summary = json.loads((outside / "run" / "summary.json").read_text())
    assert summary["model"] == name
    assert_ok(run_cli(outside, "report", "run", "--trust-plugins"))


# --- in-process units --------------------------------------------------------------------------


@pytest.fixture
def registries(monkeypatch):
    """Private copies of both registries; plugin modules loaded by a test are forgotten after it."""
    monkeypatch.setattr(model_registry, "_REGISTRY", dict(model_registry._REGISTRY))
    monkeypatch.setattr(engine_registry, "_REGISTRY", dict(engine_registry._REGISTRY))
    before = set(sys.modules)
    yield
    for name in set(sys.modules) - before:
        if name.startswith("probgrasp_plugin_") or name.startswith("user_plugin_"):
            del sys.modules[name]


def _model_plugin(path: Path, name: str, counter: Path) -> Path:
    path.write_text(
        "import dataclasses, pathlib\n"
        "from probgrasp.models import PAPER_MODEL, register\n"
        f"pathlib.Path({str(counter)!r}).open('a').write('imported\\n')\n"
        f"MODEL = register(dataclasses.replace(PAPER_MODEL, name={name!r}, description='test'))\n"
    )
    return path


def test_load_plugin_file_is_idempotent(tmp_path, registries):
    counter = tmp_path / "count.txt"
    plugin = _model_plugin(tmp_path / "my plug-in.py", "unit-model", counter)
    first = load_plugin(plugin)
    again = load_plugin(tmp_path / "." / "my plug-in.py")  # another spelling of the same file
    assert first["module"] == again["module"] and first["module"].isidentifier()
    assert first["path"] == str(plugin.resolve()) and first["sha256"] == again["sha256"]
    assert counter.read_text() == "imported\n"  # executed once
    assert "unit-model" in model_registry.available_models()
    assert load_plugins([plugin, plugin]) == [{**first, "spec": str(plugin)}]


def test_load_plugin_by_module_name(tmp_path, monkeypatch, registries):
    _model_plugin(tmp_path / "user_plugin_mod.py", "unit-module-model", tmp_path / "c.txt")
    monkeypatch.syspath_prepend(str(tmp_path))
    rec = load_plugin("user_plugin_mod")
    assert rec == {"spec": "user_plugin_mod", "path": None, "module": "user_plugin_mod", "sha256": None}
    assert model_registry.get_model("unit-module-model").description == "test"


def test_registering_the_same_model_twice_is_a_no_op(registries):
    import dataclasses

    m = dataclasses.replace(PAPER_MODEL, name="twice", description="x")
    assert model_registry.register(m) is m
    assert model_registry.register(m) is m
    assert model_registry.register(dataclasses.replace(m)) is not None  # equal definition: fine
    with pytest.raises(ValueError, match="already registered"):
        model_registry.register(dataclasses.replace(m, description="another model"))
    with pytest.raises(TypeError):
        model_registry.register("paper")


def test_plugin_model_name_validates_in_a_scenario(tmp_path, registries):
    text = (EXAMPLES / "finger-bias.toml").read_text()
    if "finger-bias" not in model_registry.available_models():
        with pytest.raises(ScenarioError, match="model: unknown model 'finger-bias'"):
            Scenario.from_toml(text)
    shutil.copy(EXAMPLES / PLUGIN, tmp_path / PLUGIN)
    load_plugin(tmp_path / PLUGIN)
    sc = Scenario.from_toml(text)
    assert sc.model == "finger-bias" and sc.name == "finger-bias"
    assert Scenario.from_toml(sc.to_toml()) == sc


def test_finger_bias_model_has_real_bias_sites(tmp_path, registries):
    shutil.copy(EXAMPLES / PLUGIN, tmp_path / PLUGIN)
    load_plugin(tmp_path / PLUGIN)
    from probgrasp.models import Observations, get_model, latent_sites, log_likelihood

    model = get_model("finger-bias")
    sc = Scenario().replace(model="finger-bias")
    assert latent_sites(model, sc) == ("x0", "y0", "theta0", "bias1", "bias2")
    obs = Observations.from_arrays([[0.0, 0.0, 0.0]], [[1.0, 1.0]], [[True, True]])
    pose = {"x0": jnp.asarray(0.0), "y0": jnp.asarray(0.0), "theta0": jnp.asarray(0.0)}
    zero = float(log_likelihood(model, sc, {**pose, "bias1": 0.0, "bias2": 0.0}, obs))
    assert zero == pytest.approx(float(log_likelihood(PAPER_MODEL, sc, pose, obs)), rel=1e-5)
    # finger 1 reads 0.05 more than d*: bias1 = 0.05 explains it, bias2 = 0.05 does not
    obs1 = Observations.from_arrays([[0.0, 0.0, 0.0]], [[1.05, 1.0]], [[True, True]])
    b1 = float(log_likelihood(model, sc, {**pose, "bias1": 0.05, "bias2": 0.0}, obs1))
    b2 = float(log_likelihood(model, sc, {**pose, "bias1": 0.0, "bias2": 0.05}, obs1))
    assert b1 == pytest.approx(zero, rel=1e-5) and b2 < b1 - 0.4


def test_prior_is_engine_meets_the_contract(tmp_path, registries):
    import jax

    from probgrasp.inference.contract import Engine, EngineInfo
    from probgrasp.inference.engines import make_engine
    from probgrasp.models import Observations, get_model

    shutil.copy(EXAMPLES / PLUGIN, tmp_path / PLUGIN)
    load_plugin(tmp_path / PLUGIN)
    sc = Scenario()
    eng = make_engine("prior-is", get_model("paper"), sc, n_particles=300)
    assert isinstance(eng, Engine)
    assert (eng.name, eng.jittable, eng.has_evidence, eng.kind, eng.extra_dims) == (
        "prior-is", True, True, "weighted", {})
    assert eng.records == {"log_evidence_increment", "ess_before_resampling", "max_weight", "collapsed"}
    state = jax.jit(eng.init)(jax.random.key(0))
    obs = Observations.from_arrays([[0.0, 0.0, 0.0]], [[1.0, 1.1]], [[True, True]], capacity=3)
    state, info = jax.jit(eng.update)(jax.random.key(1), state, obs)
    assert isinstance(info, EngineInfo) and info.extra == {}
    for field in eng.records:
        assert jnp.isfinite(jnp.asarray(getattr(info, field), float))
    assert jnp.isnan(info.distinct_ancestors) and jnp.isnan(info.acceptance)
    assert 1.0 <= float(info.ess_before_resampling) <= 300.0
    belief = eng.belief(state)
    assert belief.log_weights.shape == (1, 300) and set(belief.particles) == {"x0", "y0", "theta0"}
    assert float(belief.log_evidence[0]) == pytest.approx(float(info.log_evidence_increment))
    # a second attempt: the increment is the change of the running log-evidence
    obs2 = obs.append(jnp.zeros(3), jnp.array([1.0, 1.1]), jnp.array([True, True]))
    state2, info2 = jax.jit(eng.update)(jax.random.key(2), state, obs2)
    assert float(eng.belief(state2).log_evidence[0]) == pytest.approx(
        float(belief.log_evidence[0] + info2.log_evidence_increment), abs=1e-4)


def _fake_entry_points(monkeypatch, eps):
    import importlib.metadata

    def entry_points(*, group=None, **kw):
        return [ep for ep in eps if ep.group == group]

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)
    monkeypatch.setattr(model_registry, "_entry_points_loaded", False)
    monkeypatch.setattr(engine_registry, "_entry_points_loaded", False)


def test_model_entry_points_load_lazily(tmp_path, monkeypatch, registries):
    (tmp_path / "user_plugin_ep_obj.py").write_text(
        "import dataclasses\nfrom probgrasp.models import PAPER_MODEL\n"
        "MODEL = dataclasses.replace(PAPER_MODEL, name='ep-object', description='from an entry point')\n")
    _model_plugin(tmp_path / "user_plugin_ep_mod.py", "ep-module", tmp_path / "c.txt")
    monkeypatch.syspath_prepend(str(tmp_path))
    _fake_entry_points(monkeypatch, [
        EntryPoint("ep-object", "user_plugin_ep_obj:MODEL", "probgrasp.models"),
        EntryPoint("ep-module", "user_plugin_ep_mod", "probgrasp.models"),
    ])
    assert "user_plugin_ep_obj" not in sys.modules  # nothing loaded before the registry is read
    assert {"ep-object", "ep-module"} <= set(model_registry.available_models())
    assert model_registry.get_model("ep-object").description == "from an entry point"
    Scenario(model="ep-module")  # scenario validation reads the registry
    assert (tmp_path / "c.txt").read_text() == "imported\n"
    model_registry.available_models()  # read again: loaded once
    assert (tmp_path / "c.txt").read_text() == "imported\n"


def test_broken_entry_point_is_named(tmp_path, monkeypatch, registries):
    (tmp_path / "user_plugin_ep_bad.py").write_text("raise RuntimeError('broken install')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    _fake_entry_points(monkeypatch, [EntryPoint("bad", "user_plugin_ep_bad:MODEL", "probgrasp.models")])
    from probgrasp.plugins import load_entry_points

    with pytest.raises(PluginError, match="model plugin 'bad'.*broken install"):
        load_entry_points()


# --- the report and plugins.json (in-process CLI) --------------------------------------------------



def test_report_names_an_unregistered_model_not_a_corrupt_scenario(tmp_path, cli, registries):
    import dataclasses

    model_registry.register(dataclasses.replace(PAPER_MODEL, name="gone-model", description="x"))
    (tmp_path / "scenario.toml").write_text(Scenario(model="gone-model").to_toml())
    del model_registry._REGISTRY["gone-model"]
    proc = cli("report", tmp_path)
    assert_one_line_error(proc, "unknown model 'gone-model'", "--plugin")
    assert "corrupt" not in proc.stderr


def test_report_names_a_missing_recorded_module(tmp_path, cli):
    (tmp_path / "plugins.json").write_text(json.dumps(
        [{"spec": "gone_pkg.plugin", "path": None, "module": "gone_pkg.plugin", "sha256": None}]))
    assert_one_line_error(cli("report", tmp_path, "--trust-plugins"), "plugin module 'gone_pkg.plugin'")


def test_corrupt_plugins_json_is_one_line(tmp_path, cli):
    (tmp_path / "plugins.json").write_text("{ not json")
    assert_one_line_error(cli("report", tmp_path, "--trust-plugins"), "plugins.json")
    (tmp_path / "plugins.json").write_text('{"spec": "x"}')
    assert_one_line_error(cli("report", tmp_path, "--trust-plugins"), "plugins.json", "expected a list")
    assert read_plugins_json(tmp_path / "elsewhere") == []
