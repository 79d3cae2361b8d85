"""Property tests: every engine survives any touch sequence and reports its failures.

Hypothesis feeds random touch sequences (random grasps, distances from plausible to impossible,
random touch flags) and random scenarios (noise sd, prior sd, contact error, true pose) to the
engines and checks invariants after every update:

* no NaN (or inf) in any particle, in the log-weights (``-inf`` allowed), evidence or info;
* log-weights normalised per chain; Kish ESS in ``[1, N]``;
* a reading that no particle can explain is reported: when the largest log-likelihood of the
  newest attempt over the particles before the update (computed here independently with
  ``models.log_joint_fn``) is below the particle filter's ``LOG_LIK_FLOOR``, ``Belief.collapsed``
  must be set (particle filter and SMC); for the particle filter, a clearly explainable
  reading must not set it (SMC also sets the flag when its tempering does not converge).

The data-only test reuses one compiled ``update`` per engine (same scenario -> no
recompilation); the scenario-varying test recompiles per example and so runs few examples.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from jax.scipy.special import logsumexp

from probgrasp.inference.belief import ess_from_log_weights, flat_particles
from probgrasp.inference.contract import INFO_FIELDS, collapse_threshold
from probgrasp.models import Observations, Scenario, get_model, log_joint_fn
from probgrasp.sim import contact

MODEL = get_model("paper")
N = 128  # small populations: invariants, not accuracy
SCENARIO = Scenario().replace(**{"filter.n_particles": N, "smc.n_particles": N})
FLOOR = -100.0  # inference.steps.weigh.LOG_LIK_FLOOR (checked below)
MARGIN = 5.0  # nats around the floor where the flag may go either way (float32 rounding)

FAST = {"max_examples": 5, "deadline": None, "derandomize": True, "database": None,
        "suppress_health_check": [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]}


def _make(name, scenario):
    from probgrasp.inference.engines import make_engine

    overrides = {"nuts": {"chains": 2, "warmup": 60, "samples": 60}, "grid": {"n_samples": N}}
    return make_engine(name, MODEL, scenario, **overrides.get(name, {}))


_CACHE = {}


def _compiled(name):
    if name not in _CACHE:
        e = _make(name, SCENARIO)
        _CACHE[name] = (e, jax.jit(e.update) if e.jittable else e.update)
    return _CACHE[name]


# --- strategies ------------------------------------------------------------------------------

coord = st.floats(-4.0, 4.0, allow_nan=False, width=32)
angle = st.floats(-90.0, 90.0, allow_nan=False, width=32)
reading = st.one_of(
    st.floats(0.0, 4.0, width=32),  # within the gripper's stroke
    st.floats(4.0, 1e3, width=32),  # impossible: beyond max_opening
    st.just(0.0),
)


@st.composite
def attempts(draw, max_attempts=3):
    """1-3 attempts; each either a plausible reading (sim at a random pose + noise) or junk."""
    k = draw(st.integers(1, max_attempts))
    out = []
    for _ in range(k):
        g = [draw(st.floats(-1.5, 1.5, width=32)), draw(st.floats(-1.5, 1.5, width=32)), draw(angle)]
        if draw(st.booleans()):  # plausible: the contact at some pose near the prior, plus noise
            pose = jnp.asarray([draw(st.floats(-0.6, 0.6)), draw(st.floats(-0.6, 0.6)),
                                draw(st.floats(-20, 20))])
            c = contact(SCENARIO.shape, SCENARIO.gripper_model, jnp.asarray(g), pose)
            noise = np.asarray([draw(st.floats(-0.1, 0.1)), draw(st.floats(-0.1, 0.1))])
            d = np.maximum(np.asarray(c.distance) + noise * np.asarray(c.touched), 0.0)
            t = np.asarray(c.touched)
        else:
            g = [draw(coord), draw(coord), draw(angle)]
            d = np.asarray([draw(reading), draw(reading)])
            t = np.asarray([draw(st.booleans()), draw(st.booleans())])
        out.append((np.asarray(g, np.float32), d.astype(np.float32), t))
    return out


# --- checks ----------------------------------------------------------------------------------


@jax.jit
def _max_loglik(particles, obs, t):
    """Largest ``log P(T_t | G_t, O_i)`` over particles: the oracle of 'no particle explains it'."""
    lj = jax.vmap(log_joint_fn(MODEL, SCENARIO), in_axes=(0, None))
    ll = lj(particles, obs.only(t)) - lj(particles, obs.upto(0))
    ll = jnp.where(jnp.isnan(ll), -jnp.inf, ll)
    return jnp.max(ll)


def _check_invariants(engine, state, info):
    b = engine.belief(state)
    parts, lw = flat_particles(b)
    for k, v in parts.items():
        assert np.all(np.isfinite(np.asarray(v))), f"non-finite particles in {k}"
    lwb = np.asarray(b.log_weights)
    assert not np.any(np.isnan(lwb)) and not np.any(lwb == np.inf)
    np.testing.assert_allclose(np.asarray(logsumexp(b.log_weights, -1)), 0.0, atol=1e-4)
    ess = float(ess_from_log_weights(lw))
    n = lw.shape[0]
    assert 1.0 - 1e-3 <= ess <= n * (1 + 1e-4), ess  # float32 rounding of 1/sum(w^2)
    assert np.all(np.isfinite(np.asarray(b.log_evidence)))
    assert np.asarray(b.collapsed).dtype == bool
    # NaN only marks a field the engine does not record (engine.records), never a failure
    recorded = info._replace(**{f: None for f in INFO_FIELDS if f not in engine.records})
    for leaf in jax.tree.leaves(recorded):
        arr = np.asarray(leaf)
        if np.issubdtype(arr.dtype, np.floating):
            assert not np.any(np.isnan(arr)), "NaN in info"
    return b


def _run_sequence(name, engine, update, seq, key, check_flags, scenario=SCENARIO):
    state = engine.init(jax.random.fold_in(key, 0))
    obs = Observations.empty(scenario.loop.max_attempts)
    for t, (g, d, touched) in enumerate(seq):
        obs = obs.append(jnp.asarray(g), jnp.asarray(d), jnp.asarray(touched), check=False)
        before = engine.belief(state)
        parts, _ = flat_particles(before)
        max_ll = float(_max_loglik(parts, obs, t))
        state, info = update(jax.random.fold_in(key, t + 1), state, obs)
        b = _check_invariants(engine, state, info)
        if name == "manifold":
            # it does not move the population it had: it proposes afresh on the newest touch's
            # manifold, so "no particle explains the reading" is about its proposals (the
            # population after the update), which can explain what the earlier draws could not
            max_ll = float(_max_loglik(flat_particles(b)[0], obs, t))
        collapsed = bool(np.any(np.asarray(b.collapsed)))
        # the reading-level half of the collapse rule (the other half is degeneracy: ESS or
        # distinct ancestors below the contract's threshold)
        unexplained = bool(np.any(np.asarray(info.unexplained)))
        if check_flags and max_ll < FLOOR - MARGIN:
            assert collapsed, f"{name}: attempt {t} unexplainable (max log-lik {max_ll:.3g}) not flagged"
        if check_flags and name.startswith("pf-") and max_ll > FLOOR + MARGIN:
            assert not unexplained, f"{name}: attempt {t} explainable (max log-lik {max_ll:.3g}) but flagged"
        if check_flags and collapsed and not unexplained:
            thr = collapse_threshold(engine.n_particles)
            assert (float(info.ess_before_resampling) < thr or float(info.distinct_ancestors) < thr), \
                f"{name}: attempt {t} collapsed with neither an unexplained reading nor degeneracy"


def test_floor_matches_the_particle_filter():
    from probgrasp.inference.steps.weigh import LOG_LIK_FLOOR

    assert LOG_LIK_FLOOR == FLOOR


@pytest.mark.parametrize("name", ["pf-paper", "pf-bayes", "smc", "manifold"])
@settings(**FAST)
@given(seq=attempts(), seed=st.integers(0, 2**16))
def test_random_touch_sequences_keep_beliefs_valid_and_flag_collapse(name, seq, seed):
    engine, update = _compiled(name)
    _run_sequence(name, engine, update, seq, jax.random.PRNGKey(seed), check_flags=True)


@st.composite
def scenarios(draw):
    """Valid scenarios around the paper's: noise, prior spread, contact error, true pose."""
    return SCENARIO.replace(**{
        "sensor.noise_sd": draw(st.floats(0.005, 0.5)),
        "sensor.contact_error": draw(st.floats(1e-4, 0.2)),
        "prior.sigma_init": [draw(st.floats(0.05, 1.0)), draw(st.floats(0.05, 1.0)),
                             draw(st.floats(0.5, 30.0))],
        "object.true_pose": [draw(st.floats(-1, 1)), draw(st.floats(-1, 1)), draw(st.floats(-45, 45))],
    })


def _scenario_example(name, scenario, grasps, seed):
    from probgrasp.sim import sense

    engine = _make(name, scenario)
    update = jax.jit(engine.update) if engine.jittable else engine.update
    key = jax.random.PRNGKey(seed)
    pose = jnp.asarray(scenario.object.true_pose)
    seq = []
    for i, g in enumerate(grasps):
        d, t = sense(jax.random.fold_in(key, 100 + i), scenario.shape, scenario.gripper_model,
                     jnp.asarray(g), pose, scenario.sensor.noise_sd, scenario.sensor.contact_error)
        seq.append((np.asarray(g, np.float32), np.asarray(d), np.asarray(t)))
    _run_sequence(name, engine, update, seq, key, check_flags=False, scenario=scenario)


grasp_seq = st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-30, 30)),
                     min_size=1, max_size=2)


@settings(**{**FAST, "max_examples": 2})
@given(scenario=scenarios(), grasps=grasp_seq, seed=st.integers(0, 2**16))
def test_random_scenarios_keep_beliefs_valid(scenario, grasps, seed):
    # every example is a new static config and so a new compilation: 2 examples of one engine
    # here; the slow test below runs every engine on more
    _scenario_example("pf-bayes", scenario, grasps, seed)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pf-paper", "pf-bayes", "smc", "nuts", "grid", "manifold"])
@settings(**{**FAST, "max_examples": 6})
@given(scenario=scenarios(), grasps=grasp_seq, seed=st.integers(0, 2**16))
def test_random_scenarios_all_engines_slow(name, scenario, grasps, seed):
    _scenario_example(name, scenario, grasps, seed)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["nuts", "grid"])
@settings(**{**FAST, "max_examples": 4})
@given(seq=attempts(max_attempts=2), seed=st.integers(0, 2**16))
def test_random_touch_sequences_eager_engines(name, seq, seed):
    engine, update = _compiled(name)
    _run_sequence(name, engine, update, seq, jax.random.PRNGKey(seed), check_flags=False)
