"""The demo tells the truth about every engine: contract diagnostics per attempt in
``summary.json``, the true ESS before resampling, degeneracy flagged, and ``demo`` runs with
every shipped engine."""

import json

import jax
import numpy as np
import pytest

from probgrasp.cli import main
from probgrasp.demo import episode_summary
from probgrasp.inference.contract import INFO_FIELDS, collapse_threshold
from probgrasp.inference.engines import BUILTIN_ENGINES, make_engine
from probgrasp.inference.loop import find_stable_grasp
from probgrasp.models import get_model, latent_sites, load_scenario


def _summary(scenario_name, engine_name, seed):
    sc = load_scenario(scenario_name)
    model = get_model(sc.model)
    engine = make_engine(engine_name, model, sc)
    ep = find_stable_grasp(jax.random.split(jax.random.key(seed))[0], engine, model, sc)
    return episode_summary(ep, sc, engine_name, seed, latent_sites(model, sc), {}), engine


def test_precise_sensor_pf_bayes_first_attempt_is_flagged():
    # Measured at seed 0 (the demo's default): ESS before resampling 1.5 of 2000, 3 distinct
    # ancestors after the first grasp -- far below the contract's threshold (20 at N = 2000).
    summary, engine = _summary("precise-sensor", "pf-bayes", 0)
    first = summary["attempts"][0]
    for field in INFO_FIELDS:
        assert field in first, field
    thr = collapse_threshold(engine.n_particles)
    assert first["ess_before_resampling"] < thr and first["distinct_ancestors"] < thr
    assert first["collapsed"] is True and first["unexplained"] is False


def test_paper_demo_reports_the_ess_before_resampling():
    # the belief after resampling has equal weights (Kish ESS = N); the informative number is
    # before it: measured 20 at the demo's seed (tens, never N)
    summary, engine = _summary("paper", "pf-paper", 0)
    first = summary["attempts"][0]
    assert first["ess"] == pytest.approx(engine.n_particles, rel=1e-4)
    assert first["ess_before_resampling"] < 200
    assert first["distinct_ancestors"] < engine.n_particles
    # pf-paper records no acceptance (no MCMC moves): reported as not recorded, not as a number
    assert first["acceptance"] is None and "acceptance" not in engine.records


@pytest.mark.slow
@pytest.mark.parametrize("engine", BUILTIN_ENGINES)
def test_demo_runs_with_every_engine(tmp_path, engine, capsys):
    out = tmp_path / "run"
    rc = main(["demo", "--engine", engine, "--particles", "400", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["engine"] == engine and summary["n_attempts"] >= 1
    assert all(f in summary["attempts"][0] for f in INFO_FIELDS)
    assert (out / "report.html").stat().st_size > 10_000
    import xarray as xr

    dt = xr.open_datatree(out / "beliefs" / engine / "attempt-1.nc")
    ss = dt["sample_stats"]
    eng = make_engine(engine, get_model("paper"), load_scenario("paper"))
    assert set(eng.records) <= set(ss.data_vars)  # the contract's recorded fields are saved
    if "tempering" in eng.extra_dims:  # the tempering schedule reaches the saved belief
        sched = np.asarray(ss["tempering"].values).reshape(-1)
        assert sched.size >= 1 and sched[-1] == pytest.approx(1.0)
        assert (out / "figures" / "ess_tempering.png").exists()
