"""The manifold engine: contract, exact importance weights, evidence against the grid, no recompiles.

Tolerances are Monte Carlo ones, stated where used (N = 128 particles shared with the property
tests' engines so the compiled update is shared; the ESS is ~0.9 N at the paper's noise).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax_compiles import logged_compiles

from probgrasp.inference.belief import belief_summary
from probgrasp.inference.contract import EngineContractError, check_belief, check_info
from probgrasp.inference.engines import make_engine, verify_engine
from probgrasp.inference.grid import grid_posterior
from probgrasp.inference.manifold import ALPHA
from probgrasp.models import Observations, Scenario, get_model, log_joint_fn
from probgrasp.sim import sense

MODEL = get_model("paper")
N = 128
SCENARIO = Scenario().replace(**{"filter.n_particles": N, "smc.n_particles": N})
POSE = jnp.asarray(SCENARIO.object.true_pose)


def _obs(grasps, seed=1):
    obs = Observations.empty(SCENARIO.loop.max_attempts)
    for i, g in enumerate(grasps):
        d, t = sense(jax.random.key(seed + i), SCENARIO.shape, SCENARIO.gripper_model,
                     jnp.asarray(g), POSE, SCENARIO.sensor.noise_sd, SCENARIO.sensor.contact_error)
        obs = obs.append(jnp.asarray(g), d, t)
    return obs


@pytest.fixture(scope="module")
def engine():
    return make_engine("manifold", MODEL, SCENARIO)


@pytest.fixture(scope="module")
def two_attempts(engine):
    obs = _obs([[0.0, 0.0, 0.0], [0.1, -0.3, -12.0]])
    st = engine.init(jax.random.key(0))
    out = []
    for t in range(2):
        st, info = engine.update(jax.random.key(10 + t), st, obs.upto(t + 1))
        out.append((obs.upto(t + 1), st, info))
    return out


def test_meets_the_contract(engine, two_attempts):
    verify_engine(engine, SCENARIO)  # the abstract checks make_engine runs for plugins
    for _, st, info in two_attempts:
        check_info(engine, info)
        check_belief(engine, engine.belief(st))
        assert not bool(info.collapsed) and bool(info.converged)


def test_refuses_a_model_with_more_than_the_pose():
    with pytest.raises(EngineContractError, match="model"):
        make_engine("manifold", get_model("unknown-size"), SCENARIO)


def test_weights_are_prior_times_likelihood_over_the_proposal(engine, two_attempts):
    @jax.jit  # one executable, not one per eager op
    def recompute(particles, obs, t):
        pose = jnp.stack([particles[s] for s in ("x0", "y0", "theta0")], -1)
        log_qm, log_q = engine.log_proposal(obs, t, pose)
        lj = jax.vmap(log_joint_fn(MODEL, SCENARIO), (0, None))(particles, obs)
        return log_qm, log_q, lj, jax.vmap(engine.fk.log_prior)(particles)

    for t, (obs, st, _) in enumerate(two_attempts):
        log_qm, log_q, lj, lp0 = recompute(st.particles, obs, t)
        log_w = np.asarray(lj - log_q, np.float64)
        log_w -= np.log(np.sum(np.exp(log_w - log_w.max()))) + log_w.max()
        # float32 densities of a sharp proposal: 1e-3 nats
        np.testing.assert_allclose(np.asarray(st.log_weights), log_w, atol=2e-3)
        # the defensive prior bounds every weight: w <= likelihood / ALPHA
        assert np.all(np.asarray(log_q) >= np.log(ALPHA) + np.asarray(lp0) - 1e-4)
        assert np.mean(np.isfinite(np.asarray(log_qm))) > 0.8  # most draws are on the manifold


def test_proposal_over_theta_integrates_to_one(engine):
    # q_m(theta0 | s0) summed on a fine lattice (midpoint rule) at the two likeliest s0 cells:
    # the truncated-Gaussian pieces, their mixture weights and the cell probability are exact
    obs = _obs([[0.0, 0.0, 0.0]])
    h = 0.002
    n_th = 36_000  # the theta0 range is the prior mean +- 6 sd = 72 degrees

    @jax.jit  # one executable, not one per eager op
    def integral(obs, rank):
        geo, nodes, box, _ = engine._plan(obs, 0)
        lo, ds, log_cell, _ = box
        m = jnp.argsort(log_cell)[-1 - rank]
        s0 = lo + (m + 0.5) * ds
        th = nodes[0] + h * (jnp.arange(n_th) + 0.5)
        m_t, v = engine._t0_conditional(geo, s0, th, engine._offsets(geo, s0, th))
        log_qm, _ = engine._log_q(geo, nodes, box, engine._pose(geo, s0, m_t, th))
        # remove the t0 Gaussian at its mean and the s0 cell density: q(theta0 | s0) remains
        log_cond = log_qm + 0.5 * jnp.log(2 * jnp.pi * v) - (log_cell[m] - jnp.log(ds))
        return jnp.sum(jnp.exp(log_cond)) * h, nodes[-1] - nodes[0]

    for rank in (0, 1):  # the two likeliest s0 cells
        total, width = integral(obs, rank)
        assert abs(float(width) - n_th * h) < 1e-3
        assert abs(float(total) - 1.0) < 5e-3, float(total)


def test_evidence_and_moments_match_the_grid(engine, two_attempts):
    for obs, st, info in two_attempts:
        post = grid_posterior(MODEL, SCENARIO, obs)
        b = belief_summary(engine.belief(st))
        ess = float(info.ess_before_resampling)
        assert ess > 0.3 * N
        # MC sd of log Z-hat ~ sqrt(1/ESS - 1/N) ~ 0.03 here; 0.15 nats is 5 of them
        assert abs(float(b["log_evidence"]) - post.log_evidence) < 0.15
        for s in ("x0", "y0", "theta0"):
            # a weighted mean is off by ~ sd / sqrt(ESS) ~ 0.1 sd: 0.4 sd is 4 of them
            assert abs(float(b["mean"][s]) - post.mean[s]) < 0.4 * post.sd[s], s
            assert 0.7 < float(b["sd"][s]) / post.sd[s] < 1.4, s
        assert abs(float(b["mass_theta0_positive"]) - post.mass_theta0_positive) < 0.15


def test_one_finger_miss_is_weighted_exactly(engine):
    # a reading with only finger 1 scored: t0 from that finger, theta0 from the prior's profile
    obs = Observations.empty(SCENARIO.loop.max_attempts).append(
        jnp.asarray([0.0, 0.0, 0.0]), jnp.asarray([1.0, 0.0]), jnp.asarray([True, False]))
    st, info = engine.update(jax.random.key(4), engine.init(jax.random.key(0)), obs)
    post = grid_posterior(MODEL, SCENARIO, obs)
    b = belief_summary(engine.belief(st))
    assert not bool(info.collapsed)
    assert abs(float(b["log_evidence"]) - post.log_evidence) < 0.15
    assert abs(float(b["mean"]["y0"]) - post.mean["y0"]) < 0.4 * post.sd["y0"]


def test_new_measurement_does_not_recompile(engine, two_attempts):
    obs, st, _ = two_attempts[0]
    new = obs.append(jnp.asarray([0.2, -0.1, 5.0]), jnp.asarray([1.1, 1.2]), jnp.asarray([True, True]))
    with logged_compiles() as compiles:
        st, _ = engine.update(jax.random.key(7), st, new)
        jax.block_until_ready(st.log_weights)
    assert not [c for c in compiles if "Compiling" in c and "_update" in c], compiles


@pytest.mark.slow
@pytest.mark.parametrize("attempts", ["one", "two"])
def test_manifold_is_calibrated_at_paper_size(attempts):
    # the settings of test_calibration's engines at the paper's size (N = 2000, R = 500, L = 99,
    # Holm over the sites at 1 %); chunks of 50 replications bound the vmapped profile's memory
    from probgrasp.inference.studies.calibration import DEFAULT_GRASPS, run_sbc

    res = run_sbc("manifold", MODEL, Scenario(), replications=500, num_draws=99,
                  grasps=DEFAULT_GRASPS[attempts], rng_key=jax.random.PRNGKey(13), alpha=0.01,
                  chunk_size=50)
    assert res.all_passed, res.p_values
