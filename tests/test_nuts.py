"""NUTS engine: closed-form oracle, no recompilation, behaviour on the paper's two modes."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax_compiles import logged_compiles
from test_grid import linear_obs, paper_first_grasp

from probgrasp.inference.belief import belief_summary
from probgrasp.inference.contract import sample_stats
from probgrasp.inference.grid import grid_posterior
from probgrasp.inference.nuts import MODE_MIN, NUTSEngine
from probgrasp.models import Observations, Scenario, get_model, load_scenario
from probgrasp.models.oracle import LINEAR_GAUSSIAN_MODEL, linear_gaussian_posterior
from probgrasp.sim import sense

SITES = ("x0", "y0", "theta0")


@pytest.fixture(scope="module")
def linear_engine():
    sc = Scenario()
    # small run: 2 chains x 300 draws keeps the default suite fast (bulk ESS ~ 300)
    return sc, linear_obs(sc), NUTSEngine(LINEAR_GAUSSIAN_MODEL, sc, chains=2, warmup=200,
                                           samples=300)


def test_nuts_linear_gaussian_and_no_recompilation(linear_engine):
    sc, obs, eng = linear_engine
    st, info = eng.update(jax.random.key(0), eng.init(jax.random.key(1)), obs.upto(1))
    with logged_compiles() as compiles:
        st, info = eng.update(jax.random.key(2), st, obs.upto(2))  # a new measurement
    # the sampler is traced once, and no XLA compilation of more than 2 s happens (the sampler
    # takes > 5 s to compile here; tiny helper jits such as key splitting take < 1 s)
    assert eng.n_traces == 1
    secs = [float(c.split(" in ")[-1].split()[0]) for c in compiles
            if c.startswith("Finished XLA compilation")]
    assert not [x for x in secs if x > 2.0], compiles
    mean, cov, _ = linear_gaussian_posterior(sc, obs.upto(2))
    sd = np.sqrt(np.diag(cov))
    summ = belief_summary(eng.belief(st))
    for i, s in enumerate(SITES):
        # ESS >= ~100 per site (checked below): MC se <= 0.1 sd; tolerance 0.35 sd ~ 3.5 se
        assert abs(float(summ["mean"][s]) - mean[i]) < 0.35 * sd[i], s
        assert abs(float(summ["sd"][s]) / sd[i] - 1) < 0.2, s  # se of an sd ~ 1/sqrt(2 ESS)
    assert float(info.extra["ess_bulk_min"]) > 100
    assert bool(info.converged) and int(np.sum(info.extra["divergences"])) == 0
    ss = sample_stats(eng, info)
    assert ss["diverging"][1].shape == (2, 300) and ss["step_size_draw"][1].shape == (2, 300)


def _quiet_extra(c, d):
    """NUTS's per-draw extras of chains with nothing to report (no divergence, accepted steps)."""
    return {"diverging": np.zeros((c, d), bool), "adapt_state.step_size": np.full((c, d), 0.1),
            "energy": np.zeros((c, d)), "num_steps": np.ones((c, d)), "accept_prob": np.ones((c, d))}


def test_a_stuck_chain_is_not_converged(linear_engine):
    """Draws that never move give an undefined split R-hat: the verdict is not converged."""
    _, _, eng = linear_engine
    c, d = eng.chains, 50
    rng = np.random.default_rng(0)
    extra = _quiet_extra(c, d)
    moving = {s: rng.normal(size=(c, d)) for s in SITES}
    assert bool(eng.diagnostics(moving, extra).converged)
    stuck = dict(moving, x0=np.zeros((c, d)))
    with np.errstate(divide="ignore", invalid="ignore"):
        assert not bool(eng.diagnostics(stuck, extra).converged)


def test_mode_flags_from_the_start_population(linear_engine):
    """Chains that all end in one theta0 sign while the population holds both are not converged;
    nor are chains whose pooled mode mass is off the population's by more than MODE_MASS_TOL."""
    _, _, eng = linear_engine
    c, d = eng.chains, 50
    rng = np.random.default_rng(1)
    extra = _quiet_extra(c, d)
    one_mode = {s: rng.normal(size=(c, d)) for s in SITES}
    one_mode["theta0"] = -15 + rng.normal(size=(c, d))  # every chain at theta0 < 0, well mixed
    assert bool(eng.diagnostics(one_mode, extra, start_mass=0.0).converged)
    assert bool(eng.diagnostics(one_mode, extra, start_mass=MODE_MIN / 2).converged)
    assert not bool(eng.diagnostics(one_mode, extra, start_mass=0.3).converged)  # a mode unvisited
    info = eng.diagnostics(one_mode, extra, start_mass=0.3)
    assert float(info.extra["start_mass_theta0_positive"]) == 0.3
    # the population has no mass at theta0 > 0 but the chains are there: off by 1 > MODE_MASS_TOL
    other = dict(one_mode, theta0=-one_mode["theta0"])
    assert not bool(eng.diagnostics(other, extra, start_mass=0.0).converged)


def test_chains_start_at_quantiles_of_the_population(linear_engine):
    _, obs, eng = linear_engine
    z0, mass = eng._starts(jax.random.key(3), obs.upto(1))
    th = np.asarray(z0["theta0"])
    assert set(z0) == set(SITES) and th.shape == (eng.chains,) and np.all(np.isfinite(th))
    assert np.all(np.diff(th) >= 0)  # systematic picks over the theta0-sorted weights
    assert 0.0 <= mass <= 1.0


def test_nuts_engine_arguments():
    with pytest.raises(ValueError, match="driver"):
        NUTSEngine(get_model("paper"), Scenario(), driver="nope")
    with pytest.raises(ValueError, match="chain_method"):
        NUTSEngine(get_model("paper"), Scenario(), chain_method="sequentially")
    with pytest.raises(ValueError, match="init"):
        NUTSEngine(get_model("paper"), Scenario(), init="random")


@pytest.mark.slow
def test_nuts_mcmc_driver_exposes_mcmc(linear_engine):
    sc, obs, _ = linear_engine
    eng = NUTSEngine(LINEAR_GAUSSIAN_MODEL, sc, chains=2, warmup=200, samples=200, driver="mcmc")
    st, info = eng.update(jax.random.key(0), eng.init(jax.random.key(1)), obs.upto(1))
    assert eng.mcmc is not None and eng.mcmc.get_samples()["x0"].shape == (400,)
    mean, cov, _ = linear_gaussian_posterior(sc, obs.upto(1))
    m = float(belief_summary(eng.belief(st))["mean"]["y0"])
    assert abs(m - mean[1]) < 0.35 * np.sqrt(cov[1, 1])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper", "precise-sensor"])
def test_nuts_on_the_paper_first_grasp_locks_into_modes(name):
    """Measured: NUTS chains do not cross between the theta0 ~ +-15 modes (noise 0.05 or 0.01).

    So we assert what is true: every chain's mass of theta0 > 0 is ~0 or ~1 (R-hat of theta0
    flags it), and *within* its mode each chain matches the grid's conditional moments.
    """
    sc = load_scenario(name)
    model = get_model("paper")
    obs = paper_first_grasp(sc)
    gp = grid_posterior(model, sc, obs)
    eng = NUTSEngine(model, sc, chains=4, warmup=500, samples=500)
    st, info = eng.update(jax.random.key(0), eng.init(jax.random.key(1)), obs)
    mass = info.extra["chain_mass_theta0_positive"]
    assert np.all((mass < 0.02) | (mass > 0.98)), mass  # locked: no chain visits both modes
    if 0 < np.mean(mass > 0.5) < 1:  # chains found both modes -> R-hat must say "not mixed"
        assert float(info.extra["r_hat_max"]) > 1.5 and not bool(info.converged)
    w = np.exp(gp.log_weights)
    th = gp.axes["theta0"]
    for c in range(4):
        sign = th > 0 if mass[c] > 0.5 else th < 0
        wc = w[:, :, sign] / w[:, :, sign].sum()
        for i, s in enumerate(SITES):
            other = tuple(a for a in range(3) if a != i)
            p = wc.sum(axis=other)
            ax = gp.axes[s] if s != "theta0" else th[sign]
            m = float(np.sum(p * ax))
            sd = float(np.sqrt(np.sum(p * ax**2) - m**2))
            x = np.asarray(st.draws[s][c])
            # 500 draws, ESS ~100-500 per chain: 0.35 sd is >= 3.5 MC se
            assert abs(x.mean() - m) < 0.35 * sd, (c, s)
            assert abs(x.std() / sd - 1) < 0.25, (c, s)


@pytest.mark.slow
def test_nuts_finds_the_right_mode_after_an_off_centre_grasp():
    """Issue 26's case (noise 0.01, off-centre first grasp): chains started from the manifold
    population sit in the grid's mode (mode mass within 0.05) or the update is flagged."""
    sc = load_scenario("precise-sensor")
    model = get_model("paper")
    g = jnp.asarray([0.2, -0.1, 6.0])
    d, t = sense(jax.random.key(5), sc.shape, sc.gripper_model, g, jnp.asarray(sc.object.true_pose),
                 sc.sensor.noise_sd, 0.0)
    obs = Observations.empty(sc.loop.max_attempts).append(g, d, t)
    gp = grid_posterior(model, sc, obs)
    eng = NUTSEngine(model, sc, chains=4, warmup=300, samples=300)
    st, info = eng.update(jax.random.key(0), eng.init(jax.random.key(1)), obs)
    mass = float(belief_summary(eng.belief(st))["mass_theta0_positive"])
    assert abs(mass - gp.mass_theta0_positive) < 0.05 or not bool(info.converged)
    assert abs(float(info.extra["start_mass_theta0_positive"]) - gp.mass_theta0_positive) < 0.05
