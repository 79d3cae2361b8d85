"""Model comparison (issue 14): evidence and PSIS-LOO across alternative models.

All fits share one scenario (the paper's at 500 SMC particles, as ``--particles 500`` builds it)
and one observation capacity (the paper's two offline grasps), so the compiled SMC update of
each model is reused by every test and by the in-process CLI runs.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from probgrasp.inference.grid import grid_posterior
from probgrasp.inference.studies.comparison import DEFAULT_OFFLINE_GRASPS
from probgrasp.inference.studies.model_comparison import (
    RECORD_KEYS,
    compare_models,
    fit_model,
    selection_study,
    simulate_observations,
)
from probgrasp.models import get_model, load_scenario

N = 500
R = 4


def _scenario(name="paper"):
    return load_scenario(name).replace(**{"filter.n_particles": N, "smc.n_particles": N})


def _obs(model_name, seed, sc):
    obs, _ = simulate_observations(get_model(model_name), sc, jnp.asarray(DEFAULT_OFFLINE_GRASPS),
                                   jax.random.key(seed), pose=jnp.asarray(sc.object.true_pose))
    return obs


@pytest.fixture(scope="module")
def sc():
    return _scenario()


@pytest.fixture(scope="module")
def outlier(sc):
    """Student-t readings with one outlier: +0.5 on finger 1 of the second (corrective) grasp."""
    obs = _obs("student-t", 0, sc)
    obs = obs._replace(distance=obs.distance.at[1, 0].add(0.5))
    return obs, compare_models([get_model("paper"), get_model("student-t")], sc, obs, "smc",
                               replicates=R, seed=1)


def test_outlier_student_t_beats_paper(outlier, sc):
    obs, res = outlier
    t, p = res.record("student-t"), res.record("paper")
    lbf = t["log_evidence"] - p["log_evidence"]
    # must-show: log BF > 3.  The SMC sd of each log-evidence is ~0.1-0.3 nats at N = 500, so a
    # pass is not noise; the grid (exact for these pose-only models) gives the same verdict
    assert lbf > 3, (lbf, t, p)
    z = {m: grid_posterior(get_model(m), sc, obs).log_evidence for m in ("paper", "student-t")}
    assert z["student-t"] - z["paper"] > 3
    assert res.records[0]["model"] == "student-t"
    assert t["posterior_probability"] > 0.95
    for r in res.records:
        assert set(RECORD_KEYS) <= set(r)
        assert len(r["pareto_k"]) == 2 and r["replicates"] == R
    assert math.isclose(sum(r["posterior_probability"] for r in res.records), 1.0, rel_tol=1e-6)


def test_clean_paper_data_paper_within_one_nat(sc):
    obs = _obs("paper", 2, sc)
    models = [get_model(m) for m in ("paper", "student-t", "per-finger-bias")]
    res = compare_models(models, sc, obs, "smc", replicates=R, seed=2)
    best = res.records[0]["log_evidence"]
    paper = res.record("paper")
    # must-show: within 1 nat of the best; the pooled SMC se (sd / 2) is ~0.1 nats
    assert paper["log_evidence"] >= best - 1.0, res.records
    assert paper["log_bayes_factor"] >= -1.0
    assert res.compare_table is not None and len(res.compare_table) == 3


@pytest.mark.parametrize("scenario", ["paper", pytest.param("precise-sensor", marks=pytest.mark.slow)])
def test_smc_evidence_agrees_with_grid(scenario):
    s = _scenario(scenario)
    obs = _obs("paper", 0, s)
    fit = fit_model(get_model("paper"), s, obs, "smc", replicates=R, rng_key=jax.random.key(5), draws=100)
    ev = fit.evidence
    exact = grid_posterior(get_model("paper"), s, obs).log_evidence
    # the rule: within the reported Monte Carlo sd (one replicate's), or 0.1 nats
    tol = max(ev["log_evidence_sd"], 0.1)
    assert abs(ev["log_evidence"] - exact) <= tol, (scenario, ev, exact)
    # the running evidence after attempt 1 agrees too
    exact1 = grid_posterior(get_model("paper"), s, obs.upto(1)).log_evidence
    lz1 = fit.log_z_by_attempt[:, 0]
    pooled1 = float(np.log(np.mean(np.exp(lz1 - lz1.max()))) + lz1.max())
    assert abs(pooled1 - exact1) <= max(float(np.std(lz1, ddof=1)), 0.1)


def test_grid_engine_fits_pose_only_models_and_refuses_others(sc):
    obs = _obs("paper", 0, sc)
    fit = fit_model(get_model("paper"), sc, obs, "grid", replicates=3, draws=50)
    assert fit.log_z.shape == (1,)  # exact: one run whatever the replicates
    assert fit.evidence["log_evidence_sd"] == 0.0
    assert abs(fit.evidence["log_evidence"] - grid_posterior(get_model("paper"), sc, obs).log_evidence) < 1e-6
    with pytest.raises(ValueError, match="pose-only"):
        fit_model(get_model("unknown-size"), sc, obs, "grid")
    with pytest.raises(ValueError, match="has_evidence"):
        fit_model(get_model("paper"), sc, obs, "pf-paper")


def _run_cli(args, monkeypatch, tmp_path):
    from probgrasp.cli import main

    monkeypatch.chdir(tmp_path)
    return main(["compare-models", *args])


def test_cli_two_model_run(tmp_path, monkeypatch, capsys, outlier):
    rc = _run_cli(["--models", "paper,student-t", "--simulate-from", "student-t", "--seed", "0",
                   "--particles", str(N), "--replicates", str(R), "--out", "run"], monkeypatch, tmp_path)
    assert rc == 0, capsys.readouterr().err
    run = tmp_path / "run"
    doc = json.loads((run / "model_comparison.json").read_text())
    assert {r["model"] for r in doc["records"]} == {"paper", "student-t"}
    for r in doc["records"]:
        assert set(RECORD_KEYS) <= set(r)
        assert r["log_evidence_sd"] > 0 and r["replicates"] == R
    assert doc["records"][0]["log_bayes_factor"] == 0.0
    assert doc["observations"]["model"] == "student-t" and doc["n_attempts"] == 2
    for f in ("figures/model_compare.png", "figures/model_evidence.png"):
        assert (run / f).read_bytes().startswith(b"\x89PNG")
    for f in ("scenario.toml", "plugins.json", "observations.csv", "report.md"):
        assert (run / f).is_file()
    html = (run / "report.html").read_text()
    assert "data:image/png;base64," in html and "PSIS-LOO" in html and "weak" in html
    # the report rebuilds from the run directory alone, through build_report's dispatch
    from probgrasp.report import build_report

    (run / "report.html").unlink()
    build_report(run)
    assert (run / "report.html").is_file()

    # the same readings from a file give the same data and a comparable answer
    rc = _run_cli(["--models", "paper,student-t", "--observations", "run/observations.csv",
                   "--particles", str(N), "--replicates", str(R), "--seed", "0", "--out", "run2"],
                  monkeypatch, tmp_path)
    assert rc == 0, capsys.readouterr().err
    doc2 = json.loads((tmp_path / "run2" / "model_comparison.json").read_text())
    assert doc2["observations"]["kind"] == "file"
    ev = {r["model"]: r["log_evidence"] for r in doc["records"]}
    ev2 = {r["model"]: r["log_evidence"] for r in doc2["records"]}
    for m in ev:  # same data, same seed: equal up to float32 round-trip of the CSV
        assert abs(ev[m] - ev2[m]) < 0.05, (ev, ev2)


@pytest.mark.parametrize("args, option", [
    (["--models", "paper,nope"], "--models"),
    (["--models", "paper"], "--models"),
    (["--models", "paper,paper"], "--models"),
    (["--models", "paper,student-t", "--engine", "nuts"], "--engine"),
    (["--models", "paper,student-t", "--engine", "pf-paper"], "--engine"),
    (["--models", "paper,unknown-size", "--engine", "grid"], "--engine"),
    (["--models", "paper,student-t", "--engine", "warp"], "--engine"),
    (["--models", "paper,student-t", "--observations", "x.csv", "--simulate-from", "paper"],
     "--simulate-from"),
    (["--models", "paper,student-t", "--simulate-from", "nope"], "--simulate-from"),
    (["--models", "paper,student-t", "--replicates", "0"], "--replicates"),
    (["--models", "paper,student-t", "--observations", "missing.csv"], "missing.csv"),
])
def test_cli_bad_input_one_line_nothing_written(args, option, tmp_path, monkeypatch, capsys):
    rc = _run_cli([*args, "--out", "run"], monkeypatch, tmp_path)
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and option in err, err
    assert not (tmp_path / "run").exists() and not list(tmp_path.glob(".run*"))


@pytest.mark.slow
def test_selection_study_small():
    """A small version of benchmarks/model_selection.py: 12 data sets per model, 1 and 6 attempts.

    With 6 attempts the generating model must win in more than half the data sets for paper and
    per-finger-bias data (chance is 1/3); the measured shares at 50 data sets are in
    docs/model-comparison.md.  Student-t data look Gaussian unless a heavy-tailed draw happens,
    so only its share not falling with attempts is asserted loosely (>= 1 in 12).
    """
    sc = load_scenario("paper")
    models = [get_model(m) for m in ("paper", "student-t", "per-finger-bias")]
    res = selection_study(models, models, sc, n_datasets=12, attempts=(1, 6), n_particles=300,
                          replicates=2, seed=3)
    share = res["share"]
    assert share["paper"][6] > 0.5 and share["per-finger-bias"][6] > 0.5, share
    assert share["student-t"][6] >= 1 / 12, share
    for g in share:
        assert sum(res["counts"][g][6].values()) == 12
