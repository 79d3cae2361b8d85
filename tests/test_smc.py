"""Sequential tempered SMC: closed-form oracle, grid agreement, no recompilation."""


import jax
import numpy as np
import pytest
from jax_compiles import logged_compiles
from test_grid import linear_obs, paper_first_grasp

from probgrasp.inference.grid import grid_posterior
from probgrasp.inference.smc import SMCEngine
from probgrasp.inference.steps.tempering import MAX_MOVES
from probgrasp.models import Scenario, get_model, load_scenario
from probgrasp.models.oracle import LINEAR_GAUSSIAN_MODEL, linear_gaussian_posterior

SITES = ("x0", "y0", "theta0")


def run_replicates(engine, obs_list, n_rep, seed=0):
    """``n_rep`` independent sequential runs, one update per history in ``obs_list``.

    Replicates loop in Python over the engine's own jitted update (one compilation, shared
    with the recompilation test); states are stacked along a leading replicate axis.
    """
    keys = jax.random.split(jax.random.key(seed), n_rep)
    states = [engine.init(k) for k in keys]
    out = []
    for t, obs in enumerate(obs_list):
        res = [engine.update(jax.random.fold_in(k, t + 1), st, obs)
               for k, st in zip(keys, states, strict=True)]
        states = [r[0] for r in res]
        out.append(jax.tree.map(lambda *x: np.stack(x), *res))
    return out


def replicate_moments(engine, st):
    """Per-replicate weighted means/sds ``(R, 3)`` and theta0 > 0 masses ``(R,)``."""
    params = st.particles  # the model's (constrained) space
    w = np.exp(np.asarray(st.log_weights, np.float64))
    x = np.stack([np.asarray(params[s], np.float64) for s in SITES], -1)
    m = np.einsum("rn,rnd->rd", w, x)
    sd = np.sqrt(np.einsum("rn,rnd->rd", w, (x - m[:, None]) ** 2))
    return m, sd, np.sum(w * (x[..., 2] > 0), -1)


@pytest.fixture(scope="module")
def linear_runs():
    sc = Scenario()
    obs = linear_obs(sc)
    eng = SMCEngine(LINEAR_GAUSSIAN_MODEL, sc, n_particles=1000)
    return sc, obs, eng, run_replicates(eng, [obs.upto(1), obs.upto(2)], 8)


@pytest.mark.parametrize("t", [1, 2])
def test_smc_linear_gaussian_closed_form(linear_runs, t):
    sc, obs, eng, runs = linear_runs
    st, info = runs[t - 1]
    mean, cov, log_ev = linear_gaussian_posterior(sc, obs.upto(t))
    sd = np.sqrt(np.diag(cov))
    m, s, _ = replicate_moments(eng, st)
    # 8 replicates x ESS ~500: MC se of the pooled mean ~0.02 sd; 0.1 sd leaves 5 se
    assert np.all(np.abs(m.mean(0) - mean) < 0.1 * sd)
    assert np.all(np.abs(s.mean(0) / sd - 1) < 0.05)  # sd of an sd estimate ~ 1/sqrt(2 ESS)
    # log-evidence: per-replicate sd ~0.09 at N = 1000 (measured), mean of 8 -> se 0.03
    le = np.asarray(st.log_evidence)
    assert abs(le.mean() - log_ev) < 0.1
    assert np.all(np.asarray(info.steps) >= 1) and np.all(np.asarray(info.converged))
    assert np.all(np.isfinite(np.asarray(st.log_weights)))
    # every tempering step made between smc.mcmc_steps and MAX_MOVES moves (the unused buffer is 0)
    moves = np.asarray(info.extra["moves_step"])
    used = np.arange(moves.shape[-1]) < np.asarray(info.steps)[:, None]
    assert np.all((moves >= eng.mcmc_steps) & (moves <= MAX_MOVES) | ~used) and np.all(moves[~used] == 0)


def test_smc_tempers_pending_attempts_in_one_schedule(linear_runs):
    """Both attempts pending in one update (a recording given at once): one schedule for their
    summed likelihood reaches the same posterior and evidence as one schedule per attempt, in
    no more tempering steps (same compiled update as the sequential runs)."""
    sc, obs, eng, runs = linear_runs
    keys = jax.random.split(jax.random.key(7), 8)
    res = [eng.update(jax.random.fold_in(k, 1), eng.init(k), obs.upto(2)) for k in keys]
    st, info = jax.tree.map(lambda *x: np.stack(x), *res)
    mean, cov, log_ev = linear_gaussian_posterior(sc, obs.upto(2))
    sd = np.sqrt(np.diag(cov))
    m, s, _ = replicate_moments(eng, st)
    # the tolerances of the sequential closed-form test (8 replicates x ESS ~500)
    assert np.all(np.abs(m.mean(0) - mean) < 0.1 * sd)
    assert np.all(np.abs(s.mean(0) / sd - 1) < 0.05)
    assert abs(np.asarray(st.log_evidence).mean() - log_ev) < 0.1
    assert np.all(np.asarray(st.n_assimilated) == 2) and np.all(np.asarray(info.converged))
    seq_steps = np.asarray(runs[0][1].steps) + np.asarray(runs[1][1].steps)
    assert np.mean(np.asarray(info.steps)) <= np.mean(seq_steps)


def test_smc_new_measurement_does_not_recompile(linear_runs):
    sc, _, eng, _ = linear_runs  # its update was compiled by the fixture's runs
    obs = linear_obs(sc, grasps=((0.0, 0.0, 0.0), (0.1, -0.2, -10.0), (0.0, -0.1, 5.0)), seed=4)
    with logged_compiles() as compiles:
        st = eng.init(jax.random.key(0))
        for t in (1, 2, 3):  # three new measurements, same compiled update
            st, _ = eng.update(jax.random.key(t), st, obs.upto(t))
        jax.block_until_ready(st)
    assert eng._update._cache_size() == 1
    assert not [c for c in compiles if "Compiling" in c and "_update" in c], compiles
    assert int(st.n_assimilated) == 3


@pytest.mark.slow
@pytest.mark.parametrize("kernel", ["rmh", "hmc"])
def test_smc_other_kernels_linear_gaussian(kernel):
    """The non-default moves (the default, imh, is the fast closed-form test's)."""
    sc = Scenario()
    obs = linear_obs(sc)
    eng = SMCEngine(LINEAR_GAUSSIAN_MODEL, sc, kernel=kernel, n_particles=500)
    st, _ = run_replicates(eng, [obs.upto(1)], 4)[0]
    mean, cov, log_ev = linear_gaussian_posterior(sc, obs.upto(1))
    sd = np.sqrt(np.diag(cov))
    m, s, _ = replicate_moments(eng, st)
    assert np.all(np.abs(m.mean(0) - mean) < 0.15 * sd)  # 4 x ESS ~250: se 0.03 sd, 5 se
    assert np.all(np.abs(s.mean(0) / sd - 1) < 0.08)
    assert abs(float(np.mean(st.log_evidence)) - log_ev) < 0.2


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper", "precise-sensor"])
def test_smc_agrees_with_grid_on_the_paper_first_grasp(name):
    sc = load_scenario(name)
    model = get_model("paper")
    obs = paper_first_grasp(sc)
    gp = grid_posterior(model, sc, obs)
    eng = SMCEngine(model, sc)  # scenario settings: 2000 particles, RWM
    st, info = run_replicates(eng, [obs], 4)[0]
    m, s, mass = replicate_moments(eng, st)
    for i, site in enumerate(SITES):
        # theta0 is bimodal (+-15): its pooled mean moves with the mode masses, so the
        # tolerance is set by the mass tolerance below times the mode separation (~0.04 x 30)
        tol = 1.5 if site == "theta0" else 0.1 * gp.sd[site]
        assert abs(m[:, i].mean() - gp.mean[site]) < tol, site
        assert abs(s[:, i].mean() / gp.sd[site] - 1) < 0.05, site
    # mode mass: at noise 0.05 the per-replicate sd is ~0.02 (binomial at ESS ~1500 is
    # 0.013): 0.04 for the mean of 4.  With the precise sensor the modes separate early in the
    # tempering; random-walk moves alone cannot carry mass between them (per-replicate sd 0.09,
    # mean of 4 -> se 0.045: tolerance 0.15, 3 se); the independent move does (sd 0.03 over 8
    # replicates, 2026-12-23).  The tolerance stays the random walk's (kernel="rmh" passes it).
    tol = 0.04 if name == "paper" else 0.15
    assert abs(mass.mean() - gp.mass_theta0_positive) < tol
    # log-evidence: per-replicate sd ~0.05 at N = 2000; 0.15 nats for the mean of 4
    assert abs(float(np.mean(st.log_evidence)) - gp.log_evidence) < 0.15


@pytest.mark.slow
def test_smc_sequential_second_attempt_matches_grid():
    sc = Scenario()
    model = get_model("paper")
    from probgrasp.inference.studies.comparison import offline_sequence

    obs = offline_sequence(sc, jax.random.key(3))
    eng = SMCEngine(model, sc)
    runs = run_replicates(eng, [obs.upto(1), obs.upto(2)], 4)
    gp = grid_posterior(model, sc, obs.upto(2))
    st, _ = runs[1]
    m, s, mass = replicate_moments(eng, st)
    for i, site in enumerate(SITES):
        assert abs(m[:, i].mean() - gp.mean[site]) < 0.1 * gp.sd[site] + 0.02 * abs(gp.mean[site])
        assert abs(s[:, i].mean() / gp.sd[site] - 1) < 0.08, site
    assert abs(mass.mean() - gp.mass_theta0_positive) < 0.04
    assert abs(float(np.mean(st.log_evidence)) - gp.log_evidence) < 0.2
