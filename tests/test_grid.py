"""Grid reference posterior: closed-form oracle, discretisation error, pose-only guard."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from probgrasp.inference import grid as grid_module
from probgrasp.inference.contract import sample_stats
from probgrasp.inference.grid import GridEngine, grid_posterior
from probgrasp.models import Observations, Scenario, get_model, load_scenario
from probgrasp.models.oracle import LINEAR_GAUSSIAN_MODEL, linear_gaussian_posterior
from probgrasp.sim import sense


def linear_obs(scenario, grasps=((0.0, 0.0, 0.0), (0.1, -0.2, -10.0)), seed=0):
    """Attempts of the linear-Gaussian model, sensed at the scenario's true pose."""
    h = np.asarray([[0.3, -1.0, 0.03], [-0.3, 1.0, 0.03]])
    pose = np.asarray(scenario.object.true_pose)
    rng = np.random.default_rng(seed)
    obs = Observations.empty(scenario.loop.max_attempts)
    for g in grasps:
        d = 1.0 + h @ (pose - np.asarray(g)) + scenario.sensor.noise_sd * rng.standard_normal(2)
        obs = obs.append(np.asarray(g), d, np.ones(2, bool))
    return obs


def paper_first_grasp(scenario, seed=1):
    """The paper's first grasp G = 0, sensed at the true pose."""
    d, t = sense(jax.random.key(seed), scenario.shape, scenario.gripper_model, jnp.zeros(3),
                 jnp.asarray(scenario.object.true_pose), scenario.sensor.noise_sd, 0.0)
    return Observations.empty(scenario.loop.max_attempts).append(jnp.zeros(3), d, t)


@pytest.fixture(scope="module")
def linear_case():
    sc = Scenario()
    obs = linear_obs(sc)
    return sc, obs, grid_posterior(LINEAR_GAUSSIAN_MODEL, sc, obs)


def test_grid_matches_linear_gaussian_closed_form(linear_case):
    sc, obs, gp = linear_case
    mean, cov, log_ev = linear_gaussian_posterior(sc, obs)
    sd = np.sqrt(np.diag(cov))
    for i, s in enumerate(("x0", "y0", "theta0")):
        # midpoint rule at >= 2 cells per conditional sd: error ~exp(-2 pi^2 * 4) relative, so
        # 1e-3 sd leaves room only for float32 round-off of the log-density
        assert abs(gp.mean[s] - mean[i]) < 1e-3 * sd[i], s
        assert abs(gp.sd[s] / sd[i] - 1) < 1e-3, s
    assert abs(gp.log_evidence - log_ev) < 1e-3
    # marginals are densities
    for s in ("x0", "y0", "theta0"):
        h = gp.axes[s][1] - gp.axes[s][0]
        assert abs(np.sum(gp.marginals[s]) * h - 1) < 1e-6


def test_grid_samples_follow_the_posterior(linear_case):
    sc, obs, gp = linear_case
    mean, cov, _ = linear_gaussian_posterior(sc, obs)
    draws = gp.sample(jax.random.key(0), 20000)
    x = np.stack([np.asarray(draws[s]) for s in ("x0", "y0", "theta0")], -1)
    sd = np.sqrt(np.diag(cov))
    # MC standard error of a mean of 20000 iid draws is sd/141; 5 se
    assert np.all(np.abs(x.mean(0) - mean) < 5 * sd / np.sqrt(20000))
    assert np.all(np.abs(x.std(0) / sd - 1) < 0.03)


def test_grid_halving_spacing_linear(linear_case):
    sc, obs, gp = linear_case
    fine = grid_posterior(LINEAR_GAUSSIAN_MODEL, sc, obs, spacing=[h / 2 for h in gp.spacing],
                          bounds=gp.bounds)
    for s in ("x0", "y0", "theta0"):
        # the discretisation bound we claim: moments move < 1e-3 sd when the spacing halves
        assert abs(fine.mean[s] - gp.mean[s]) < 1e-3 * gp.sd[s]
        assert abs(fine.sd[s] / gp.sd[s] - 1) < 1e-3
    assert abs(fine.log_evidence - gp.log_evidence) < 1e-3


def test_grid_rejects_models_beyond_pose():
    sc = load_scenario("unknown-size")
    with pytest.raises(ValueError, match="pose-only"):
        grid_posterior(get_model("unknown-size"), sc, Observations.empty(6))
    with pytest.raises(ValueError, match="pose-only"):
        GridEngine(get_model("unknown-size"), sc)


def test_grid_bad_arguments():
    sc = Scenario()
    with pytest.raises(ValueError, match="bounds"):
        grid_posterior(get_model("paper"), sc, Observations.empty(6), bounds=((1, 0),) * 3)
    with pytest.raises(ValueError, match="spacing"):
        grid_posterior(get_model("paper"), sc, Observations.empty(6), spacing=(0.1, -1, 1))


def test_grid_engine_protocol(linear_case):
    sc, obs, gp = linear_case
    eng = GridEngine(LINEAR_GAUSSIAN_MODEL, sc, n_samples=4000)
    st = eng.init(jax.random.key(0))
    b0 = eng.belief(st)
    assert b0.shape == (1, 4000) and eng.has_evidence and eng.kind == "exact"
    st, info = eng.update(jax.random.key(1), st, obs)
    b = eng.belief(st)
    assert abs(float(b.log_evidence[0]) - gp.log_evidence) < 1e-6
    m = float(jnp.mean(b.particles["y0"]))
    assert abs(m - gp.mean["y0"]) < 5 * gp.sd["y0"] / np.sqrt(4000)  # 5 MC se
    assert set(sample_stats(eng, info)) >= {"n_points", "steps", "log_evidence_increment"}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper", "precise-sensor"])
def test_grid_halving_spacing_on_the_tilted_ridge(name):
    """After a grasp at theta = 0 the posterior is a thin ridge in (x0, y0) tilted by theta0."""
    sc = load_scenario(name)
    model = get_model("paper")
    obs = paper_first_grasp(sc)
    gp = grid_posterior(model, sc, obs)
    fine = grid_posterior(model, sc, obs, spacing=[h / 2 for h in gp.spacing], bounds=gp.bounds)
    for s in ("x0", "y0", "theta0"):
        # stated discretisation bound: < 1e-3 sd on means, < 1e-3 relative on sds
        assert abs(fine.mean[s] - gp.mean[s]) < 1e-3 * gp.sd[s], s
        assert abs(fine.sd[s] / gp.sd[s] - 1) < 1e-3, s
    assert abs(fine.mass_theta0_positive - gp.mass_theta0_positive) < 1e-4
    assert abs(fine.log_evidence - gp.log_evidence) < 1e-3
    # the box keeps the mass: the lattice edges carry (numerically) nothing
    w = np.exp(gp.log_weights)
    edge = w[[0, -1]].sum() + w[:, [0, -1]].sum() + w[:, :, [0, -1]].sum()
    assert edge < 1e-6


def test_grid_pass_cap_summarises_the_evaluated_lattice(monkeypatch):
    """Cap exhaustion: the result is the last lattice evaluated, and it says so.

    The refinement loop chooses the next lattice (origin, spacing) at the end of every pass that
    does not stop; when ``MAX_PASSES`` ran out the summary used to pair the last pass's
    log-densities with that *next* lattice's origin/spacing/shape (moments off by 1-9 sd, log Z
    by 3 nats on this case) with no flag.
    """
    sc = load_scenario("paper")
    model = get_model("paper")
    obs = paper_first_grasp(sc)
    ref = grid_posterior(model, sc, obs)  # default rule: converges, uncapped
    assert ref.passes >= 2 and not ref.pass_cap_reached and not ref.summary()["pass_cap_reached"]

    monkeypatch.setattr(grid_module, "MAX_PASSES", 1)
    capped = grid_posterior(model, sc, obs)
    assert capped.passes == 1 and capped.pass_cap_reached and capped.summary()["pass_cap_reached"]
    # the lattice reported is the coarse pass that was evaluated: prior mean +- 6 sd, 48 cells
    mu, sd0 = np.asarray(sc.prior.mean), np.asarray(sc.prior.sigma_init)
    np.testing.assert_allclose(capped.spacing, 12 * sd0 / grid_module.COARSE_POINTS, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(capped.bounds), np.stack([mu - 6 * sd0, mu + 6 * sd0], -1),
                               rtol=1e-12, atol=1e-12)
    assert capped.log_weights.shape == (grid_module.COARSE_POINTS,) * 3
    # ... and it is the same posterior as asking for that lattice explicitly (same code path on
    # the same cells: equal to round-off)
    explicit = grid_posterior(model, sc, obs, spacing=capped.spacing, bounds=capped.bounds)
    for s in ("x0", "y0", "theta0"):
        assert abs(explicit.mean[s] - capped.mean[s]) < 1e-12 * (1 + abs(explicit.mean[s])), s
        assert abs(explicit.sd[s] - capped.sd[s]) < 1e-12 * explicit.sd[s], s
    assert abs(explicit.log_evidence - capped.log_evidence) < 1e-12

    # Against the well-resolved reference.  The coarse cells (0.075, 0.075, 1.5) are 0.94, 0.25
    # and 0.11 marginal sds; the lines summed over for each marginal are resolved (x0 and theta0
    # lines: 1.7 and 1.3 cells per conditional sd), so the Poisson-summation error of the
    # midpoint rule is ~exp(-2 pi^2 * 0.94^2) ~ 3e-8 relative on y0, the worst axis.  The
    # bound is then float32 round-off of the log-density, which the halving tests above allow
    # 1e-3 sd / 1e-3 relative / 1e-3 nats for; the same here (measured: < 1e-6 everywhere).
    for s in ("x0", "y0", "theta0"):
        assert abs(capped.mean[s] - ref.mean[s]) < 1e-3 * ref.sd[s], s
        assert abs(capped.sd[s] / ref.sd[s] - 1) < 1e-3, s
    assert abs(capped.mass_theta0_positive - ref.mass_theta0_positive) < 1e-3
    assert abs(capped.log_evidence - ref.log_evidence) < 1e-3

    # a capped pass that was also resolution-limited keeps that flag (it used to be reset for
    # the next pass before the loop ran out): 48^3 cells > 2^16
    small = grid_posterior(model, sc, obs, max_points=2**16)
    assert small.pass_cap_reached and small.resolution_limited
    assert small.n_points < grid_module.COARSE_POINTS**3


def test_grid_density_by_attempt_equals_the_log_joint():
    """The grid sums the log-joint one recorded slot at a time (empty slots skipped); it must be
    the model's ``log_joint`` over the whole buffer, with gaps and an observed outcome too."""
    from probgrasp.models import feynman_kac, log_joint

    sc = Scenario()
    model = get_model("paper")
    fn = jax.jit(jax.vmap(feynman_kac(model, sc).log_joint, in_axes=(0, None)))
    ref = jax.jit(jax.vmap(lambda p, o: log_joint(model, sc, p, o), in_axes=(0, None)))
    rng = np.random.default_rng(3)
    params = {s: jnp.asarray(rng.normal(0.0, sd, 64), jnp.float32)
              for s, sd in zip(("x0", "y0", "theta0"), (0.3, 0.3, 10.0), strict=True)}
    full = paper_first_grasp(sc).append(jnp.asarray([0.05, -0.25, -12.0]), jnp.asarray([0.9, 1.1]),
                                        jnp.asarray([True, True]))
    full = full.append(jnp.asarray([0.0, -0.3, -15.0]), jnp.asarray([1.0, 0.0]), jnp.asarray([True, False]))
    with_outcome = full._replace(outcome=jnp.zeros(full.capacity, bool).at[1].set(True),
                                 outcome_mask=jnp.zeros(full.capacity, bool).at[1].set(True))
    gap = full._replace(mask=full.mask.at[1].set(False))  # a slot left out in the middle
    for obs in (Observations.empty(sc.loop.max_attempts), full.upto(1), full, with_outcome, gap):
        a, b = np.asarray(fn(params, obs)), np.asarray(ref(params, obs))
        assert np.all(np.isfinite(a))
        # float32 sums in another order: a few ulps of |log p| (tens of nats)
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-3)
    # and the terms are not trivially zero: the recorded attempts change the density
    assert np.max(np.abs(np.asarray(fn(params, full)) - np.asarray(fn(params, full.upto(0))))) > 1.0
