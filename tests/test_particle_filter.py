"""Particle filter: Bayes mode against the grid posterior, paper mode, collapse, plumbing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from probgrasp import sim
from probgrasp.inference.belief import belief_summary
from probgrasp.inference.contract import INFO_FIELDS, sample_stats
from probgrasp.inference.engines import make_engine
from probgrasp.inference.particle_filter import BayesFilterEngine, PaperFilterEngine
from probgrasp.inference.steps.weigh import COLLAPSE_ESS_FRACTION, log_potentials
from probgrasp.models import Observations, Scenario, attempt_slice, feynman_kac, get_model, log_joint_fn

SC = Scenario()
MODEL = get_model("paper")
REPLICATES = 8


def attempt_log_likelihood(log_joint, params, obs, t):
    """The oracle of ``FeynmanKac.log_potential``: ``log_joint(params, obs_t)`` minus the
    log-joint of an empty history; ``-inf`` (never NaN) outside the prior's support."""
    obs1 = attempt_slice(obs, t)
    empty = obs1._replace(mask=jnp.zeros_like(obs1.mask), outcome_mask=jnp.zeros_like(obs1.outcome_mask))
    lp1, lp0 = log_joint(params, obs1), log_joint(params, empty)
    ll = jnp.where(jnp.isfinite(lp0), lp1 - lp0, -jnp.inf)
    return jnp.where(jnp.isnan(ll), -jnp.inf, ll)


def _first_grasp_obs(sc=SC, seed=1):
    """The paper's first attempt: grasp at the nominal pose, object at (0, -0.3, -15)."""
    d, t = sim.sense(jax.random.key(seed), sc.shape, sc.gripper_model, jnp.zeros(3),
                     jnp.asarray(sc.object.true_pose), sc.sensor.noise_sd, sc.sensor.contact_error)
    return Observations.empty(sc.loop.max_attempts).append(jnp.zeros(3), d, t, check=False)


def _append(obs, grasp, distance, touched=(True, True)):
    return obs.append(jnp.asarray(grasp, jnp.float32), jnp.asarray(distance, jnp.float32),
                      jnp.asarray(touched), check=False)


@pytest.fixture(scope="module")
def bayes():
    eng = BayesFilterEngine(MODEL, SC)
    return eng, jax.jit(eng.init), jax.jit(eng.update)


@pytest.fixture(scope="module")
def paper():
    eng = PaperFilterEngine(MODEL, SC)
    return eng, jax.jit(eng.init), jax.jit(eng.update)


@pytest.fixture(scope="module")
def bayes_first_grasp(bayes):
    eng, init, update = bayes
    obs = _first_grasp_obs()
    runs = []
    for k in jax.random.split(jax.random.key(0), REPLICATES):  # reuses the one compiled update
        k1, k2 = jax.random.split(k)
        runs.append(update(k2, init(k1), obs))
    st, info = jax.tree.map(lambda *xs: jnp.stack(xs), *runs)
    return obs, st, info


def _summaries(eng, st):
    out = []
    for r in range(REPLICATES):
        s = jax.tree.map(lambda a, r=r: a[r], st)
        out.append(belief_summary(eng.belief(s)))
    return out


def test_bayes_matches_grid_posterior_first_grasp(bayes, bayes_first_grasp):
    from probgrasp.inference.grid import grid_posterior

    eng, _, _ = bayes
    obs, st, info = bayes_first_grasp
    grid = grid_posterior(MODEL, SC, obs)
    summ = _summaries(eng, st)
    pf_mean = {k: np.mean([float(s["mean"][k]) for s in summ]) for k in eng.sites}
    pf_sd = {k: np.mean([float(s["sd"][k]) for s in summ]) for k in eng.sites}
    mass = np.mean([float(s["mass_theta0_positive"]) for s in summ])
    # Tolerances: after the first grasp the incremental weights have ESS ~ 30 of 2000, so
    # one replicate's y0 mean scatters by ~0.015, its sds by ~10 %, and its theta0-sign mass
    # by ~0.1 (the two modes are balanced by few ancestors).  Averaged over 8 replicates these
    # shrink by sqrt(8); the tolerances are ~3-4 such standard errors.
    assert abs(pf_mean["y0"] - float(grid.mean["y0"])) < 0.02
    assert abs(pf_mean["x0"] - float(grid.mean["x0"])) < 0.1
    assert abs(pf_mean["theta0"] - float(grid.mean["theta0"])) < 3.0
    for k in eng.sites:
        assert abs(pf_sd[k] / float(grid.sd[k]) - 1) < 0.12, (k, pf_sd[k], float(grid.sd[k]))
    assert abs(mass - float(grid.mass_theta0_positive)) < 0.12
    # symmetry (x0, theta0) -> (-x0, -theta0) of a grasp at theta = 0: the exact mass is 1/2
    assert abs(float(grid.mass_theta0_positive) - 0.5) < 0.02
    # log-evidence increment: one replicate scatters by ~0.15 nats
    le = np.asarray(info.log_evidence_increment)
    assert abs(le.mean() - float(grid.log_evidence)) < 0.15
    assert not np.any(np.asarray(info.unexplained))


def test_bayes_matches_prior_importance_sample(bayes, bayes_first_grasp):
    """An estimator independent of the grid: 400k prior draws weighted by the likelihood."""
    eng, _, _ = bayes
    obs, st, _ = bayes_first_grasp
    rng = np.random.default_rng(0)
    k = 400_000
    draws = {s: jnp.asarray(rng.normal(mu, sd, k), jnp.float32)
             for s, mu, sd in zip(eng.sites, SC.prior.mean, SC.prior.sigma_init, strict=True)}
    lj = jax.jit(jax.vmap(log_joint_fn(MODEL, SC), in_axes=(0, None)))
    ll = np.asarray(lj(draws, obs) - lj(draws, obs.upto(0)), np.float64)
    w = np.exp(ll - ll.max())
    w /= w.sum()
    assert 1 / np.sum(w**2) > 1000  # the oracle itself is precise: sd errors ~2 %
    summ = _summaries(eng, st)
    for s in eng.sites:
        v = np.asarray(draws[s], np.float64)
        mu = np.sum(w * v)
        sd = np.sqrt(np.sum(w * (v - mu) ** 2))
        pf_sd = np.mean([float(x["sd"][s]) for x in summ])
        assert abs(pf_sd / sd - 1) < 0.12, s  # same reasoning as the grid test
    abs_theta = np.sum(w * np.abs(np.asarray(draws["theta0"])))
    pf_abs = np.mean([float(jnp.sum(jnp.exp(st.log_weights[r]) * jnp.abs(st.particles["theta0"][r])))
                      for r in range(REPLICATES)])
    assert abs(pf_abs - abs_theta) < 0.6  # two modes near +-12 (prior-shrunk +-15); ~0.2 deg/replicate


def test_paper_mode_two_modes_near_15(paper):
    eng, init, update = paper
    obs = _first_grasp_obs()
    st, info = update(jax.random.key(2), init(jax.random.key(1)), obs)
    th = np.asarray(st.particles["theta0"])
    # Fig. 4b: after the first grasp the cloud sits on two modes near theta0 = +-15
    near = (np.abs(th) > 8) & (np.abs(th) < 22)
    assert near.mean() > 0.9
    assert 0.05 < (th > 0).mean() < 0.95
    assert bool(info.converged) and 1 <= int(info.steps) <= SC.filter.max_iterations
    assert np.all(np.isfinite(np.asarray(st.log_weights)))
    assert abs(np.mean(np.asarray(st.particles["y0"])) + 0.3) < 0.1


def test_attempt_likelihood_is_the_model_increment():
    """The increment equals log_joint(obs.only(t)) - log_joint(obs.upto(0)) (brief's formula)."""
    lj = log_joint_fn(MODEL, SC)
    obs = _append(_first_grasp_obs(), (0.1, -0.3, -14.0), (0.95, 1.05))
    rng = np.random.default_rng(3)
    params = {s: jnp.asarray(rng.normal(0, sd, 64), jnp.float32)
              for s, sd in zip(("x0", "y0", "theta0"), SC.prior.sigma_init, strict=True)}
    @jax.jit
    def both(params, t):
        got = jax.vmap(lambda p: attempt_log_likelihood(lj, p, obs, t))(params)
        ref = jax.vmap(lambda p: lj(p, obs.only(t)) - lj(p, obs.upto(0)))(params)
        return got, ref

    for t in range(2):
        got, ref = both(params, t)
        np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-3)
    # the engine's fast path (likelihood model alone, prior once) gives the same numbers
    fk = feynman_kac(MODEL, SC)
    for t in range(2):
        fast = jax.jit(lambda p, t=t: log_potentials(fk, p, obs, t))(params)
        np.testing.assert_allclose(fast, both(params, t)[1], rtol=1e-4, atol=1e-3)
    ones = jnp.ones(SC.loop.max_attempts)
    target = jax.jit(jax.vmap(lambda p: fk.tempered_log_joint(p, obs, ones)))
    full = jax.jit(jax.vmap(lambda p: lj(p, obs)))
    np.testing.assert_allclose(target(params), full(params), rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("mode", ["bayes", "paper"])
def test_impossible_measurement_collapses_and_recovers(mode, bayes, paper):
    eng, init, update = bayes if mode == "bayes" else paper
    obs = _first_grasp_obs()
    st, info = update(jax.random.key(4), init(jax.random.key(3)), obs)
    assert not bool(info.unexplained) and float(info.extra["temper"]) == 1.0
    ess_prev = float(jnp.exp(-jax.scipy.special.logsumexp(2 * st.log_weights)))
    # both fingers at 3.9 (the rectangle's half-width is 1): ~55 noise sd from every particle
    bad = _append(obs, (0.0, 0.0, 0.0), (3.9, 3.9))
    st2, info2 = update(jax.random.key(5), st, bad)
    assert bool(info2.unexplained) and bool(info2.collapsed) and bool(st2.collapsed)
    assert float(info2.extra["max_log_lik"]) < -100
    assert 0.0 < float(info2.extra["temper"]) < 1.0
    if mode == "bayes":
        # tempering keeps at least COLLAPSE_ESS_FRACTION of the ESS (bisection tolerance 1 %)
        assert float(info2.ess_before_resampling) >= 0.99 * COLLAPSE_ESS_FRACTION * ess_prev
    # every recorded field is finite (NaN marks only the fields the engine does not record)
    recorded = info2._replace(**{f: None for f in INFO_FIELDS if f not in eng.records})
    for leaf in jax.tree.leaves((st2, recorded)):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    # a later, ordinary measurement is assimilated normally again
    good = _append(bad, (0.0, -0.3, -15.0), (1.0, 1.0))
    st3, info3 = update(jax.random.key(6), st2, good)
    assert not bool(info3.unexplained) and float(info3.extra["temper"]) == 1.0
    assert np.all(np.isfinite(np.asarray(st3.log_weights)))


def test_nan_measurement_is_ignored_not_propagated(bayes):
    eng, init, update = bayes
    st = init(jax.random.key(7))
    obs = _append(Observations.empty(SC.loop.max_attempts), (0.0, 0.0, 0.0), (np.nan, 1.0))
    st2, info = update(jax.random.key(8), st, obs)
    assert bool(info.unexplained) and bool(info.collapsed) and float(info.extra["temper"]) == 0.0
    recorded = info._replace(**{f: None for f in INFO_FIELDS if f not in eng.records})
    for leaf in jax.tree.leaves((st2, recorded)):
        assert not np.any(np.isnan(np.asarray(leaf, np.float64)))
    # nothing to learn from: weights and particles unchanged, all finite
    np.testing.assert_allclose(st2.log_weights, st.log_weights)
    assert all(np.all(np.isfinite(np.asarray(v))) for v in st2.particles.values())


def test_update_without_new_attempt_is_identity(bayes):
    eng, init, update = bayes
    st = init(jax.random.key(9))
    st2, info = update(jax.random.key(10), st, Observations.empty(SC.loop.max_attempts))
    for a, b in zip(jax.tree.leaves(st), jax.tree.leaves(st2), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(info.log_evidence_increment) == 0.0


def test_sample_stats_and_belief_shapes(bayes):
    eng, init, update = bayes
    st, info = update(jax.random.key(12), init(jax.random.key(11)), _first_grasp_obs())
    b = eng.belief(st)
    assert b.shape == (1, eng.n_particles) and eng.has_evidence
    assert set(b.particles) == {"x0", "y0", "theta0"}
    stats = sample_stats(eng, info)
    for name, (dims, arr) in stats.items():
        assert dims in ((), ("particle",)), name
        assert arr.shape == (eng.n_particles,)[: len(dims)], name
    assert set(stats) >= set(eng.records)
    assert 0.0 < float(stats["acceptance"][1]) < 1.0


def test_constructor_validates():
    with pytest.raises(ValueError, match="filter.resampler"):
        PaperFilterEngine(MODEL, SC, resampler="bogus")
    with pytest.raises(ValueError, match="n_particles"):
        BayesFilterEngine(MODEL, SC, n_particles=1)
    eng = BayesFilterEngine(MODEL, SC, n_particles=64, resampler="residual")
    assert eng.name == "pf-bayes" and eng.jittable


@pytest.mark.slow
@pytest.mark.parametrize("resampler", ["systematic", "stratified", "multinomial", "residual"])
def test_resamplers_interchangeable(resampler):
    eng = BayesFilterEngine(MODEL, SC, n_particles=1000, resampler=resampler)
    st, info = jax.jit(eng.update)(jax.random.key(1), eng.init(jax.random.key(0)), _first_grasp_obs())
    s = belief_summary(eng.belief(st))
    assert bool(info.extra["resampled"])
    assert abs(float(s["mean"]["y0"]) + 0.29) < 0.05  # grid posterior mean -0.29, sd 0.07
    assert abs(float(s["sd"]["theta0"]) - 12.3) < 2.5  # grid sd 12.3; N = 1000, ESS ~ 15


@pytest.mark.slow
def test_unknown_size_model_has_size_particles():
    sc = Scenario().replace(model="unknown-size")
    model = get_model("unknown-size")
    for name in ("pf-bayes", "pf-paper"):
        eng = make_engine(name, model, sc, n_particles=500)
        assert set(eng.sites) == {"x0", "y0", "theta0", "length", "width"}
        # non-pose jitter is 0.1 x prior sd (size_sd = (0.3, 0.2))
        assert abs(eng.scales["length"] - 0.03) < 0.005 and abs(eng.scales["width"] - 0.02) < 0.004
        st, info = jax.jit(eng.update)(jax.random.key(1), eng.init(jax.random.key(0)),
                                       _first_grasp_obs(sc))
        recorded = info._replace(**{f: None for f in INFO_FIELDS if f not in eng.records})
        for leaf in jax.tree.leaves((st, recorded)):
            assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
        assert np.all(np.asarray(st.particles["width"]) > 0)


def test_eager_update_refuses_a_malformed_buffer():
    from probgrasp.models import MeasurementError

    eng = BayesFilterEngine(MODEL, SC, n_particles=16)
    obs = _append(Observations.empty(SC.loop.max_attempts), (0.0, 0.0, 0.0), (np.nan, 1.0))
    with pytest.raises(MeasurementError, match="distance"):
        eng.update(jax.random.key(0), eng.init(jax.random.key(1)), obs)


def test_bayes_second_attempt_matches_grid(bayes):
    """The ESS-triggered second update (resample, then Metropolis moves on both attempts)
    against the grid posterior after the paper's two offline grasps.

    Tolerance: each statistic's Monte Carlo standard error is estimated from its spread over
    the 8 independent replicates (se = sd / sqrt(8)); the assertion allows 4 se plus 2 % of
    the reference sd for the grid's own quadrature and the filter's small resampling bias."""
    from probgrasp.inference.grid import grid_posterior
    from probgrasp.inference.studies.comparison import offline_sequence

    eng, init, update = bayes
    obs = offline_sequence(SC, jax.random.key(3))
    assert int(obs.count) == 2
    grid = grid_posterior(MODEL, SC, obs)
    stats = []
    for k in jax.random.split(jax.random.key(11), REPLICATES):
        k0, k1, k2 = jax.random.split(k, 3)
        st, _ = update(k1, init(k0), obs.upto(1))
        st, info = update(k2, st, obs)
        s = belief_summary(eng.belief(st))
        stats.append([float(s["mean"][x]) for x in eng.sites] + [float(s["sd"][x]) for x in eng.sites]
                     + [float(s["mass_theta0_positive"]), float(st.log_evidence)])
    stats = np.asarray(stats)
    ref = np.asarray([grid.mean[x] for x in eng.sites] + [grid.sd[x] for x in eng.sites]
                     + [grid.mass_theta0_positive, grid.log_evidence])
    scale = np.asarray([grid.sd[x] for x in eng.sites] * 2 + [0.05, 0.1])
    se = stats.std(0, ddof=1) / np.sqrt(REPLICATES)
    err = np.abs(stats.mean(0) - ref)
    names = [f"mean {x}" for x in eng.sites] + [f"sd {x}" for x in eng.sites] + ["mass", "log Z"]
    for name, e, s, sc in zip(names, err, se, scale, strict=True):
        assert e < 4 * s + 0.02 * sc, (name, e, s)


def test_bayes_distinct_particles_counts_unique_values(bayes, bayes_first_grasp):
    # the O(N) count (moved particles + distinct ancestors of the unmoved) against np.unique
    eng, _, _ = bayes
    _, st, info = bayes_first_grasp
    for r in range(REPLICATES):
        x = np.stack([np.asarray(st.particles[s][r]) for s in eng.sites], -1)
        assert float(info.distinct_particles[r]) == len(np.unique(x, axis=0))
