"""Simulation-based calibration: the uniformity test itself, and the engines under it.

Statistical tolerances are stated where they are used.  The engine checks are deterministic
(fixed seeds) but can fail: a miscalibrated engine gives non-uniform ranks whatever the seed.
"""

import json
from html import unescape

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sbc_engines import MiscalibratedEngine
from scipy import stats

from probgrasp.inference.belief import Belief
from probgrasp.inference.contract import blank_info
from probgrasp.inference.studies.calibration import (
    DEFAULT_GRASPS,
    MIN_REPLICATIONS,
    MODE_DISAGREEMENT_SHARE_MAX,
    SBCResult,
    ecdf_uniformity_test,
    holm_adjust,
    min_replications,
    rank_histogram,
    ranks_of_truth,
    run_sbc,
    sbc_power,
    simulate_dataset,
)
from probgrasp.inference.studies.calibration.uniformity import _search_min_replications
from probgrasp.models import Scenario, get_model
from probgrasp.reports.figures import plot_sbc

MODEL = get_model("paper")
# SMC's SBC runs only in the slow tests, at the paper's N = 2000 and R = 500 (one and two
# attempts): at N = 500 SBC sees x0 miscalibration in both SMC (p = 0.006 at R = 60) and the
# Bayes filter, and N = 2000 with R >= 200 costs minutes under vmap on 2 cores.
SCENARIO = Scenario().replace(**{"filter.n_particles": 500, "smc.n_particles": 500})
R, L = 200, 99
ALPHA = 0.01  # family-wise over the sites (Holm), so <= 1% for the whole 3-site verdict


# --- the uniformity test -------------------------------------------------------------------


def test_false_alarm_rate_matches_alpha():
    # 2000 independent sets of truly uniform ranks (seed unrelated to the band's own simulation).
    # Rejections ~ Binomial(2000, <= alpha): at alpha = 0.05 the sd is 9.7 counts, so 3.5 sd above
    # the nominal rate is 0.067; the discrete ECDF makes the test conservative, never liberal,
    # but it must not be uselessly so (>= 0.02, i.e. at least 40% of the nominal rate).
    rng = np.random.default_rng(123)
    ranks = rng.integers(0, L + 1, size=(R, 2000))
    p = ecdf_uniformity_test(ranks, L, alpha=0.05)["p_value"]
    rate = np.mean(p <= 0.05)
    assert 0.02 <= rate <= 0.067, rate
    rate01 = np.mean(p <= 0.01)
    assert rate01 <= 0.01 + 3.5 * np.sqrt(0.01 * 0.99 / 2000), rate01


def test_band_contains_the_ecdf_exactly_when_the_test_passes():
    rng = np.random.default_rng(5)
    ranks = np.concatenate([rng.integers(0, L + 1, (R, 30)),  # uniform
                            np.minimum(L, rng.geometric(0.03, (R, 30)))], 1)  # skewed
    t = ecdf_uniformity_test(ranks, L, alpha=ALPHA)
    inside = np.all((t["ecdf"] >= t["lower"] - 1e-12) & (t["ecdf"] <= t["upper"] + 1e-12), 1)
    np.testing.assert_array_equal(inside, t["p_value"] > ALPHA)
    assert not inside[30:].any()  # geometric ranks pile up at 0: far outside the band


def test_ranks_match_a_brute_force_count():
    key = jax.random.PRNGKey(0)
    draws = jax.random.normal(key, (50,))
    for truth in (-3.0, -0.1, 0.0, 0.4, 5.0):
        brute = sum(float(d) < truth for d in np.asarray(draws))
        assert int(ranks_of_truth(key, draws, jnp.asarray(truth))) == brute
    tied = jnp.asarray([0.0, 1.0, 1.0, 1.0, 2.0])  # ties with the truth: rank uniform in 1..4
    rs = jax.vmap(lambda k: ranks_of_truth(k, tied, jnp.asarray(1.0)))(jax.random.split(key, 4000))
    counts = np.bincount(np.asarray(rs), minlength=5)
    assert counts[0] == 0 and counts[4] > 0 and stats.chisquare(counts[1:]).pvalue > 1e-3


def test_rank_histogram_bins_cover_every_rank_once():
    ranks = np.arange(L + 1).repeat(3)
    edges, counts, expected = rank_histogram(ranks, L)
    assert edges[0] == 0 and edges[-1] == L + 1 and counts.sum() == ranks.size
    np.testing.assert_array_equal(counts, expected)


def test_sim_and_model_simulators_agree():
    # sim.sense and the NumPyro tactile model are independent implementations of the same
    # generative process (up to sim's clip at 0, which a touching finger at d* ~ 1 never hits).
    # Two-sample KS on 2000 draws: p > 1e-3 fails a correct pair 0.1% of the time.
    keys = jax.random.split(jax.random.PRNGKey(3), 2000)
    g = jnp.asarray(DEFAULT_GRASPS["two"])
    out = {}
    for how in ("sim", "model"):
        out[how] = jax.jit(jax.vmap(lambda k, how=how: simulate_dataset(k, MODEL, SCENARIO, g, how)))(keys)
    for site in ("x0", "y0", "theta0"):
        a, b = np.asarray(out["sim"][0][site]), np.asarray(out["model"][0][site])
        assert stats.ks_2samp(a, b).pvalue > 1e-3
    for t in range(2):
        for f in range(2):
            a = np.asarray(out["sim"][1][:, t, f])
            b = np.asarray(out["model"][1][:, t, f])
            assert stats.ks_2samp(a, b).pvalue > 1e-3
    # touch flags: both miss-rates are Binomial(4000, ~eps); equal within 4 binomial sd
    ta, tb = (np.mean(~np.asarray(out[h][2])) for h in ("sim", "model"))
    assert abs(ta - tb) < 4 * np.sqrt(2 * 0.02 / 4000) + 1e-9


# --- engines under SBC ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def pf_bayes():
    # the paper's N = 2000: at N = 500 SBC with R = 200 *does* see the Monte Carlo error of the
    # resample-move filter in x0/y0 (measured p = 0.007/0.04, 0.002/0.004 at two seeds)
    from probgrasp.inference.particle_filter import BayesFilterEngine

    return BayesFilterEngine(MODEL, Scenario())


@pytest.fixture(scope="module")
def sbc_pf_bayes(pf_bayes):
    return run_sbc(pf_bayes, MODEL, Scenario(), replications=R, num_draws=L,
                   rng_key=jax.random.PRNGKey(11), alpha=ALPHA)


@pytest.mark.slow
def test_bayes_filter_is_calibrated(sbc_pf_bayes):
    res = sbc_pf_bayes
    assert res.ranks.shape == (R, 3) and res.ranks.min() >= 0 and res.ranks.max() <= L
    assert res.all_passed, res.p_values


class PriorDrawsEngine:
    """Ignores every measurement: its belief is 2 x 250 prior draws (two independent replicates).

    Its marginal SBC ranks are uniform for *every* site (the data-averaged posterior is the
    prior): SBC cannot see a belief that ignores the data, which is why the engines are also
    checked against the grid posterior.  For x0 it is the exact posterior (x0 is unobservable
    from grasps at x = 0), a cheap calibrated baseline to miscalibrate on purpose.  Its two
    replicates agree on the theta0 mode mass (each ~0.5, Monte Carlo sd 0.03)."""

    name = "prior-draws"
    jittable = True
    has_evidence = False
    kind = "weighted"
    records = frozenset()
    extra_dims = {}

    def __init__(self, scenario=SCENARIO):
        self.sd = tuple(float(v) for v in scenario.prior.sigma_init)

    def init(self, rng_key):
        keys = jax.random.split(rng_key, 3)
        return {s: self.sd[i] * jax.random.normal(keys[i], (2, 250))
                for i, s in enumerate(("x0", "y0", "theta0"))}

    def update(self, rng_key, state, obs):
        return state, blank_info()

    def belief(self, state):
        return Belief(particles=dict(state), log_weights=jnp.full((2, 250), -jnp.log(250.0)),
                      log_evidence=jnp.zeros(2), collapsed=jnp.zeros(2, bool))


class ModeLockedEngine(PriorDrawsEngine):
    """Two mode-locked chains: chain 0 holds only theta0 > 0, chain 1 only theta0 < 0 (the prior
    draws reflected), as NUTS chains each stuck in one of the +-15 degree modes.  Pooled, the
    draws are still the prior, so SBC's ranks stay uniform: only the per-chain masses (1 and 0)
    show the failure."""

    name = "mode-locked"
    kind = "mcmc"

    def belief(self, state):
        b = super().belief(state)
        theta = jnp.abs(b.particles["theta0"]) * jnp.array([1.0, -1.0])[:, None]
        return b._replace(particles={**b.particles, "theta0": theta})


@pytest.fixture(scope="module")
def prior_engine():
    return PriorDrawsEngine()


@pytest.fixture(scope="module")
def sbc_small(prior_engine):
    """A calibrated engine at R = 10, far below the power minimum."""
    return run_sbc(prior_engine, MODEL, SCENARIO, replications=10, num_draws=L,
                   rng_key=jax.random.PRNGKey(31), alpha=ALPHA)


def test_sbc_has_power_against_an_overconfident_belief(prior_engine):
    # Halving every sd of the prior-draws belief must be caught on every site: a truth ~ N(0, s^2)
    # falls below the 1% quantile of draws ~ N(0, s^2/4) with probability Phi(-2.33 / 2) = 12%, so
    # the ECDF at z = 0.01 is ~0.12 (and 0.88 at z = 0.99).  At R = 200 the simulated power is
    # 1.000 (sbc_power), so each site's rejection fails < 1 run in 1000.
    bad = MiscalibratedEngine(prior_engine, sd_factor=0.5)
    res = run_sbc(bad, MODEL, SCENARIO, replications=R, num_draws=L, rng_key=jax.random.PRNGKey(21),
                  alpha=ALPHA, chunk_size=50)
    assert res.verdicts == dict.fromkeys(res.sites, "MISCALIBRATED"), res.p_adjusted
    assert res.verdict == "MISCALIBRATED" and not res.all_passed
    assert all(res.p_adjusted[s] <= ALPHA for s in res.sites)


def test_ten_replications_are_inconclusive_not_calibrated(sbc_small):
    # uniform ranks, R = 10: nothing is rejected (Holm-adjusted p > alpha; a calibrated engine is
    # rejected somewhere <= 1% of the time), but the power against a halved sd is only ~0.27,
    # so no site may be called calibrated
    res = sbc_small
    assert all(p > ALPHA for p in res.p_adjusted.values()), res.p_adjusted
    assert res.verdicts == dict.fromkeys(res.sites, "inconclusive")
    assert res.verdict == "inconclusive" and not res.all_passed
    assert res.min_replications == MIN_REPLICATIONS and 10 < MIN_REPLICATIONS
    assert 0.2 < res.power < 0.35  # 0.265 by simulation (n = 4000, sd 0.007)
    assert any("inconclusive" in n and str(MIN_REPLICATIONS) in n for n in res.notes)
    # a multi-replicate belief records one theta0 > 0 mass per replicate; these agree (~0.5)
    assert res.chain_mode_mass.shape == (10, 2)
    np.testing.assert_allclose(res.chain_mode_mass, 0.5, atol=0.15)  # 4.7 sd of Binomial(250, .5)/250
    assert res.mode_disagreement_share == 0.0 and not res.mode_disagreement


def test_power_minimum_is_what_the_docstring_says():
    # Deterministic (fixed seed) check of the documented derivation: power >= 0.8 first at 34.
    assert sbc_power(MIN_REPLICATIONS) >= 0.8 > sbc_power(MIN_REPLICATIONS - 1)
    # and an independent seed for the clear facts (n = 4000: Monte Carlo sd <= 0.008)
    assert sbc_power(10, seed=1) < 0.35 and sbc_power(60, seed=1) > 0.95
    assert min_replications(L, ALPHA, 3) == MIN_REPLICATIONS


@pytest.mark.slow
def test_power_minimum_search_reproduces_the_table():
    # the documented MIN_REPLICATIONS is a cached result of the search (a few seconds)
    assert _search_min_replications(L, ALPHA, 3, 0.5, 0.8, 5000) == MIN_REPLICATIONS
    assert _search_min_replications(1, ALPHA, 3, 0.5, 0.8, 5000, max_replications=64) is None


def test_holm_adjustment_matches_the_step_down_procedure():
    rng = np.random.default_rng(4)
    for _ in range(200):
        m = int(rng.integers(1, 6))
        p = rng.uniform(0, 0.03, m) ** rng.uniform(0.5, 2)
        order = np.argsort(p)
        rejected = np.zeros(m, bool)
        for k, i in enumerate(order):  # Holm: reject while p_(k) <= alpha / (m - k)
            if p[i] > ALPHA / (m - k):
                break
            rejected[i] = True
        np.testing.assert_array_equal(holm_adjust(p) <= ALPHA, rejected)
        assert np.all(holm_adjust(p) >= p)


@pytest.mark.slow
@pytest.mark.parametrize("attempts", ["one", "two"])
@pytest.mark.parametrize("engine", ["pf-bayes", "smc"])
def test_engines_are_calibrated_at_paper_size(engine, attempts):
    sc = Scenario()  # the paper's N = 2000
    if engine == "smc":
        e = pytest.importorskip("probgrasp.inference.smc").SMCEngine(MODEL, sc)
    else:
        from probgrasp.inference.particle_filter import BayesFilterEngine

        e = BayesFilterEngine(MODEL, sc)
    res = run_sbc(e, MODEL, sc, replications=500, num_draws=L, grasps=DEFAULT_GRASPS[attempts],
                  rng_key=jax.random.PRNGKey(13), alpha=ALPHA)
    assert res.all_passed, res.p_values


def test_result_round_trips_through_json_and_plots(sbc_small, tmp_path):
    d = json.loads(json.dumps(sbc_small.to_dict()))
    back = SBCResult.from_dict(d)
    np.testing.assert_array_equal(back.ranks, sbc_small.ranks)
    assert back.passed == sbc_small.passed and back.sites == ("x0", "y0", "theta0")
    assert back.verdicts == sbc_small.verdicts and back.p_adjusted == sbc_small.p_adjusted
    np.testing.assert_array_equal(back.chain_mode_mass, sbc_small.chain_mode_mass)
    assert back.power == sbc_small.power and back.mode_disagreement_share == 0.0
    assert sum(d["histograms"]["y0"]["counts"]) == 10
    assert set(back.verdicts.values()) == {"inconclusive"} and back.multiple_testing == "holm"
    path = plot_sbc(d, tmp_path / "sbc.png")
    assert path.stat().st_size > 10_000


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="grasps"):
        run_sbc(lambda m, s: None, MODEL, SCENARIO, replications=10, grasps=[[np.nan, 0, 0]])
    with pytest.raises(ValueError, match="ranks"):
        ecdf_uniformity_test(np.array([0, 5, 200]), 99)


def test_closed_loop_summary_counts_hand_built_episodes():
    # closed-loop study summary (inference.scale_study) on four hand-built episodes, A = 6:
    # stable after 2 (truly), stable after 3 (falsely), never stable (cap), stable after 1 (truly)
    from probgrasp.inference.studies.scale_study import summarise_episodes

    a = SCENARIO.loop.max_attempts
    n = np.array([2, 3, a, 1])
    made = np.arange(a)[None, :] < n[:, None]
    collapsed = np.zeros((4, a), bool)
    collapsed[2, 4] = True  # a collapse inside the capped episode
    collapsed[3, 5] = True  # after the stop: a padded slot, must not count
    true_outcome = np.zeros((4, a), bool)
    true_outcome[3, 0] = True
    data = {"n_attempts": n, "believed_stable": np.array([True, True, False, True]),
            "truly_stable": np.array([True, False, False, True]),
            "final_pose_error": np.array([[0.1, 0, 1], [-0.1, 0, -1], [0.3, 0, 3], [0.1, 0, 1]]),
            "collapsed": collapsed, "made": made, "true_outcome": true_outcome,
            "p_stable": np.linspace(0.1, 0.9, 4 * a).reshape(4, a)}
    s = summarise_episodes(data, SCENARIO)
    p_final = data["p_stable"][np.arange(4), n - 1]  # the final grasp's stated P(S)
    assert s["mean_p_stable_final"] == pytest.approx(p_final.mean())
    assert s["reliability"]["overall"]["n"] == 4
    assert s["attempts_histogram"] == {"1": 1, "2": 1, "3": 1, "4": 0, "5": 0, "6": 0}
    assert s["never_stable"] == 1 and s["cap_reached"] == 1 and s["collapsed_episodes"] == 1
    assert s["share_2_or_3"] == 0.5 and s["share_truly_stable"] == 0.5
    assert s["share_false_success"] == 0.25 and s["share_first_grasp_unstable"] == 0.75
    np.testing.assert_allclose(s["final_error_mean"], [0.1, 0.0, 1.0])
    np.testing.assert_allclose(s["final_error_abs_mean"], [0.15, 0.0, 1.5])


def test_calibration_run_directory_gets_its_own_report(sbc_small, tmp_path):
    """``probgrasp report`` on a calibrate run directory: verdicts, set-up, embedded figure."""
    from probgrasp.cli import main
    from probgrasp.report import build_report
    from probgrasp.rundir import RunDir, RunDirError

    run = tmp_path / "calibrate"
    run.mkdir()
    (run / "scenario.toml").write_text(Scenario().to_toml())
    d = sbc_small.to_dict()
    d["verdicts"] = {**d["verdicts"], "x0": "MISCALIBRATED"}  # a failing site must show as failing
    RunDir(run).write_record("calibrate", d)  # the kind is recorded, as the calibrate command does
    html_path, md_path = build_report(run)
    html, md = html_path.read_text(), md_path.read_text()
    assert "miscalibrated: x0" in html and html.count('badge bad">MISCALIBRATED') == 1
    assert html.count('badge warn">inconclusive') == 2  # y0 and theta0 (the headline: x0 fails)
    assert "data:image/png;base64," in html and (run / "figures" / "sbc.png").is_file()
    rows = [line for line in md.splitlines() if line.startswith(("| x0 ", "| y0 ", "| theta0 "))]
    assert len(rows) == 3 and rows[0].endswith("MISCALIBRATED |")
    assert all(r.endswith("| inconclusive |") for r in rows[1:])
    # corrupt input: the report names the file and the CLI exits 2 with one line
    bad = dict(d)
    del bad["ranks"]
    RunDir(run).write_record("calibrate", bad)
    with pytest.raises(RunDirError, match="sbc.json: missing keys ranks"):
        build_report(run)
    assert main(["report", str(run)]) == 2


def test_p_values_and_the_multiple_testing_rule_are_in_sbc_json_and_the_report(sbc_small, tmp_path):
    from probgrasp.report import build_report
    from probgrasp.reports.format import num as _num
    from probgrasp.rundir import RunDir

    d = json.loads(json.dumps(sbc_small.to_dict()))
    sites = d["sites"]
    assert d["multiple_testing"]["method"] == "holm" and d["multiple_testing"]["over"] == "sites"
    assert "Holm–Bonferroni" in d["multiple_testing"]["rule"] and d["multiple_testing"]["alpha"] == ALPHA
    np.testing.assert_allclose([d["p_adjusted"][s] for s in sites],
                               holm_adjust([d["p_values"][s] for s in sites]), rtol=1e-12)
    np.testing.assert_allclose([d["chi2_p_adjusted"][s] for s in sites],
                               holm_adjust([d["chi2_p"][s] for s in sites]), rtol=1e-12)
    assert d["power"]["min_replications"] == MIN_REPLICATIONS and d["power"]["target"] == 0.8
    assert d["verdict"] == "inconclusive"
    run = tmp_path / "cal"
    run.mkdir()
    (run / "scenario.toml").write_text(SCENARIO.to_toml())
    RunDir(run).write_record("calibrate", d)
    html_path, md_path = build_report(run)
    for text in (unescape(html_path.read_text()), md_path.read_text()):
        assert "Holm–Bonferroni over the sites, family-wise at alpha = 0.01" in text
        assert f"'calibrated' needs R >= {MIN_REPLICATIONS}" in text
        for s in sites:
            for key in ("p_values", "p_adjusted", "chi2_p", "chi2_p_adjusted"):
                assert _num(d[key][s]) in text, (s, key)
    md_row = next(line for line in md_path.read_text().splitlines() if line.startswith("| theta0 "))
    assert md_row == (f"| theta0 | {_num(d['p_values']['theta0'])} | {_num(d['p_adjusted']['theta0'])} | "
                      f"{_num(d['chi2_p']['theta0'])} | {_num(d['chi2_p_adjusted']['theta0'])} | "
                      "inconclusive |")


@pytest.fixture
def mode_locked_registered():
    from probgrasp.inference import engines

    engines.register_engine("test-mode-locked", lambda model, scenario, **kw: ModeLockedEngine(scenario),
                            replace=True)
    yield "test-mode-locked"
    engines._REGISTRY.pop("test-mode-locked", None)


def test_calibrate_flags_mode_locked_chains_and_prints_the_p_values(mode_locked_registered, tmp_path,
                                                                     capsys):
    """``probgrasp calibrate`` at R = 5 (below the old minimum of 10, now allowed: inconclusive)
    with two chains locked into opposite theta0 modes: masses 1 and 0 in every replication."""
    from probgrasp.cli import main

    out = tmp_path / "cal"
    assert main(["calibrate", "--engine", mode_locked_registered, "--replications", "1",
                 "--out", str(out)]) == 2
    assert "--replications: must be >= 2" in capsys.readouterr().err
    assert main(["calibrate", "--engine", mode_locked_registered, "--replications", "5",
                 "--out", str(out)]) == 0
    term = capsys.readouterr().out
    d = json.loads((out / "sbc.json").read_text())
    cmm = np.asarray(d["chain_mode_mass"])
    assert cmm.shape == (5, 2)
    np.testing.assert_array_equal(cmm, [[1.0, 0.0]] * 5)  # exact: every draw has the chain's sign
    assert d["mode_disagreement_share"] == 1.0 > MODE_DISAGREEMENT_SHARE_MAX and d["mode_disagreement"]
    assert d["verdict"] == "inconclusive" and "MISCALIBRATED" not in d["verdicts"].values()
    # terminal: the p-values with their Holm adjustment, the power statement, the chain flag
    assert "ECDF p (Holm)" in term and "chi² p (Holm)" in term and "Holm–Bonferroni" in term
    for s in d["sites"]:
        assert f"{d['p_values'][s]:.3g}" in term and f"{d['p_adjusted'][s]:.3g}" in term
    assert f"'calibrated' needs R >= {MIN_REPLICATIONS}" in term
    assert "CHAINS DISAGREE" in term and "replication 0: 1.00, 0.00" in term
    html = unescape((out / "report.html").read_text())
    md = (out / "report.md").read_text()
    assert "chains disagree on the theta0 mode in 100% of replications" in html
    assert html.count('badge bad">disagree') == 5 and "| 0 | 1 | 0 | 1 | DISAGREE |" in md
