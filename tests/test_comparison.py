"""Offline / closed-loop comparison: end to end on small settings, records well formed."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from probgrasp.inference.engines import BUILTIN_ENGINES, make_engine
from probgrasp.inference.studies.comparison import (
    DEFAULT_OFFLINE_GRASPS,
    compare_closed_loop,
    compare_offline,
    energy_distance,
    offline_sequence,
)
from probgrasp.models import Scenario, get_model, load_scenario

SMALL = {"smc.n_particles": 300, "nuts.warmup": 150, "nuts.samples": 150, "nuts.chains": 2,
         "filter.n_particles": 300}


def test_offline_sequence_defaults_and_scenario_grasps():
    obs = offline_sequence(Scenario(), jax.random.key(0))
    assert int(obs.count) == len(DEFAULT_OFFLINE_GRASPS)
    np.testing.assert_allclose(np.asarray(obs.grasp[1]), DEFAULT_OFFLINE_GRASPS[1], atol=1e-6)
    sc = load_scenario("three-directions")
    obs = offline_sequence(sc, jax.random.key(0))
    assert int(obs.count) == 3
    np.testing.assert_allclose(np.asarray(obs.grasp[:3, 2]), [0, 60, -60])


def test_energy_distance_oracle():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((800, 2))
    y = rng.standard_normal((800, 2))
    z = y + np.array([1.0, 0.0])
    # same law: near 0 (sampling noise ~ 1/n); shifted by 1 sd: clearly positive.  For two
    # 1-d normals shifted by 1, the energy distance is 2 E|N(1, 2)| - 2 E|N(0, 2)| ~ 0.35
    assert abs(energy_distance(x, y)) < 0.03
    assert energy_distance(x, z) > 0.2


def test_make_engine_names():
    assert BUILTIN_ENGINES == ("pf-paper", "pf-bayes", "smc", "nuts", "grid", "manifold")
    with pytest.raises(ValueError, match="unknown engine"):
        make_engine("mcmc", get_model("paper"), Scenario())


@pytest.mark.slow
def test_compare_offline_smc_end_to_end():
    sc = Scenario().replace(**SMALL)
    recs = compare_offline(sc, ["smc", "grid"], replicates=2, seed=0)
    assert all({"scenario", "engine", "attempt", "metric", "value", "mode"} <= set(r) for r in recs)
    by = {(r["engine"], r["attempt"], r["metric"], r.get("site")): r["value"] for r in recs}
    for t in (1, 2):
        # 2 x 300 particles: the grid error of SMC means stays within ~0.3 grid sd (MC se ~0.06)
        for s in ("x0", "y0"):
            assert abs(by[("smc", t, "mean_error", s)]) < 0.3 * by[("reference", t, "sd", s)]
        assert abs(by[("smc", t, "mass_error_theta0_positive", None)]) < 0.15
        assert abs(by[("smc", t, "log_evidence_error", None)]) < 0.5
        assert by[("smc", t, "energy_distance", None)] < 0.2
        assert by[("smc", t, "run_s", None)] > 0
        assert ("smc", t, "rhat", "theta0") in by
    assert by[("smc", 1, "compile_s", None)] > 0


@pytest.mark.slow
def test_compare_offline_unknown_size_has_no_grid_metrics():
    sc = load_scenario("unknown-size").replace(**SMALL)
    recs = compare_offline(sc, ["smc"], replicates=2)
    errs = [r for r in recs if r["metric"] == "mean_error"]
    assert errs and all(r["value"] is None for r in errs)
    assert {r.get("site") for r in recs if r["metric"] == "mean"} >= {"length", "width"}


@pytest.mark.slow
def test_compare_offline_nuts_and_closed_loop():
    sc = Scenario().replace(**SMALL)
    progress = []
    recs = compare_offline(sc, ["nuts"], replicates=2, progress=lambda *a: progress.append(a))
    assert progress[-1][1] == progress[-1][2]
    by = {(r["engine"], r["attempt"], r["metric"], r.get("site")): r["value"] for r in recs}
    # NUTS against the grid reference on y0 (unimodal given theta0's sign; the chains may
    # lock into one theta0 mode, so theta0 and the mode mass are not asserted): 2 chains x 150
    # draws, bulk ESS >= ~50, so the MC se of the mean is <= 0.15 sd; 0.6 sd is 4 se
    for t in (1, 2):
        assert abs(by[("nuts", t, "mean_error", "y0")]) < 0.6 * by[("reference", t, "sd", "y0")]
        assert by[("nuts", t, "info_converged", None)] in (0.0, 1.0)  # the contract's verdict
    # the closed loop's records are what the loop did: recomputed here from the same seeds
    from probgrasp.inference.loop import run_episodes

    seeds = range(3)
    loop = compare_closed_loop(sc, ["smc"], seeds=seeds)
    got = {r["metric"]: r["value"] for r in loop if "site" not in r}
    model = get_model(sc.model)
    ep = run_episodes(jnp.stack([jax.random.key(s) for s in seeds]), make_engine("smc", model, sc),
                      model, sc, batch_size=1)
    n = np.asarray(ep.n_attempts)
    truth = np.asarray(ep.true_outcome)[np.arange(n.size), n - 1]  # the lift at the final grasp
    assert got["episodes"] == 3
    assert got["mean_attempts"] == pytest.approx(n.mean())
    assert got["share_truly_stable"] == pytest.approx(truth.mean())
    assert got["share_believed_stable"] == pytest.approx(np.mean(np.asarray(ep.believed_stable)))
