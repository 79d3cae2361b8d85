"""Measurements through the Python API: malformed input is refused, impossible input is survived.

Malformed (NaN/inf, negative distance, wrong shape, non-boolean touch flag) -> a
``models.MeasurementError`` naming the field, from ``Observations.append``/``from_arrays`` and
from the engine entry points that take measurements.  Well-formed but *impossible* (no particle
can explain it: weight collapse) -> detected, reported in ``Belief.collapsed``, and recovered by
the documented strategy (particle filter: likelihood tempered so the ESS keeps
``COLLAPSE_ESS_FRACTION`` of its value; SMC: tempering, collapse flagged when a step keeps less
than 10% of the target ESS), leaving a finite, normalised belief.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.special import logsumexp

from probgrasp.inference.belief import ess_from_log_weights, flat_particles
from probgrasp.inference.engines import make_engine
from probgrasp.models import MeasurementError, Observations, Scenario, get_model

MODEL = get_model("paper")
N = 128  # small populations (the same as test_engine_properties, so the compiled engines are
# shared through the compilation cache): these tests are about flags and finiteness, not accuracy
SCENARIO = Scenario().replace(**{"filter.n_particles": N, "smc.n_particles": N})
CAP = SCENARIO.loop.max_attempts
G0 = [0.0, 0.0, 0.0]
OK_D = [0.7, 1.3]  # roughly what G = 0 reads at the paper's true pose
OK_T = [True, True]

BAD = [  # (grasp, distance, touched, field named in the message)
    (G0, [np.nan, 1.0], OK_T, "distance"),
    (G0, [1.0, np.inf], OK_T, "distance"),
    (G0, [-np.inf, 1.0], OK_T, "distance"),
    (G0, [-0.1, 1.0], OK_T, "distance"),
    (G0, [1.0], OK_T, "distance"),
    (G0, [[1.0, 1.0]], OK_T, "distance"),
    (G0, [1.0, 1.0, 1.0], OK_T, "distance"),
    ([np.nan, 0.0, 0.0], OK_D, OK_T, "grasp"),
    ([0.0, 0.0, np.inf], OK_D, OK_T, "grasp"),
    ([0.0, 0.0], OK_D, OK_T, "grasp"),
    (G0, OK_D, [True], "touched"),
    (G0, OK_D, [0.5, 1.0], "touched"),
    (G0, OK_D, [2, 0], "touched"),
]


@pytest.mark.parametrize(("grasp", "distance", "touched", "field"), BAD)
def test_append_refuses_malformed_measurements(grasp, distance, touched, field):
    obs = Observations.empty(CAP)
    with pytest.raises(MeasurementError, match=field):
        obs.append(grasp, distance, touched)


@pytest.mark.parametrize(("grasp", "distance", "touched", "field"), BAD)
def test_from_arrays_refuses_malformed_measurements(grasp, distance, touched, field):
    # the bad attempt second, after a good one: the error must still name the field
    with pytest.raises(MeasurementError, match=field):
        Observations.from_arrays([G0, grasp], [OK_D, distance], [OK_T, touched], capacity=CAP)


def test_non_numeric_distance_is_a_measurement_error():
    with pytest.raises(MeasurementError, match="distance"):
        Observations.empty(CAP).append(G0, ["a", "b"], OK_T)


def test_from_arrays_with_mismatched_lengths_is_a_measurement_error():
    with pytest.raises(MeasurementError):
        Observations.from_arrays([G0, G0], [OK_D], [OK_T, OK_T], capacity=CAP)


def test_buffer_overflow_is_refused():
    obs = Observations.from_arrays([G0] * CAP, [OK_D] * CAP, [OK_T] * CAP, capacity=CAP)
    with pytest.raises(MeasurementError, match="full"):
        obs.append(G0, OK_D, OK_T)
    with pytest.raises(MeasurementError, match="capacity"):
        Observations.from_arrays([G0] * (CAP + 1), [OK_D] * (CAP + 1), [OK_T] * (CAP + 1), capacity=CAP)


def test_a_valid_measurement_is_stored_unchanged():
    obs = Observations.empty(CAP).append([0.1, -0.2, 3.0], [0.0, 1.5], [False, True])
    assert int(obs.count) == 1
    np.testing.assert_allclose(obs.grasp[0], [0.1, -0.2, 3.0], rtol=1e-6)
    np.testing.assert_allclose(obs.distance[0], [0.0, 1.5], rtol=1e-6)
    assert obs.touched[0].tolist() == [False, True] and not bool(obs.mask[1])


# --- engines -------------------------------------------------------------------------------


def _engine(name):
    if name.startswith("pf-"):
        return make_engine(name, MODEL, SCENARIO)
    if name == "smc":
        pytest.importorskip("probgrasp.inference.smc")
        return make_engine(name, MODEL, SCENARIO)
    raise ValueError(name)


JITTABLE = ["pf-paper", "pf-bayes", "smc"]
COLLAPSING = JITTABLE


@pytest.fixture(scope="module")
def engines():
    cache = {}

    def get(name):
        if name not in cache:
            e = _engine(name)
            cache[name] = (e, jax.jit(e.update))
        return cache[name]

    return get


def _raw_obs(distance, touched=(True, True), grasp=G0):
    """A buffer built without validation (``check=False``), as jitted code builds it."""
    return Observations.empty(CAP).append(jnp.asarray(grasp, jnp.float32),
                                          jnp.asarray(distance, jnp.float32),
                                          jnp.asarray(touched), check=False)


@pytest.mark.parametrize("name", JITTABLE)
def test_engine_update_refuses_a_malformed_buffer(engines, name):
    engine, _ = engines(name)
    state = engine.init(jax.random.PRNGKey(0))
    with pytest.raises(MeasurementError, match="distance"):
        engine.update(jax.random.PRNGKey(1), state, _raw_obs([np.nan, 1.0]))


def _check_belief(engine, state):
    b = engine.belief(state)
    parts, lw = flat_particles(b)
    for k, v in parts.items():
        assert np.all(np.isfinite(np.asarray(v))), k
    assert np.all(np.isfinite(np.asarray(b.log_weights)) | (np.asarray(b.log_weights) == -np.inf))
    # normalised: within float32 rounding of logsumexp over <= N terms
    np.testing.assert_allclose(np.asarray(logsumexp(b.log_weights, -1)), 0.0, atol=1e-4)
    ess = float(ess_from_log_weights(lw))
    assert 1.0 - 1e-3 <= ess <= lw.shape[0] * (1 + 1e-4)
    return b


@pytest.mark.parametrize("name", COLLAPSING)
def test_impossible_measurement_is_reported_and_recovered(engines, name):
    # Both fingers at 20 from the centre, with max_opening 4 and d* ~ 1: ~380 noise sd from every
    # particle, log-likelihood ~ -7e4 nats, below any floor -> weight collapse for every engine.
    engine, update = engines(name)
    state = engine.init(jax.random.PRNGKey(0))
    obs = _raw_obs([20.0, 20.0])
    state, info = update(jax.random.PRNGKey(1), state, obs)
    b = _check_belief(engine, state)
    assert bool(np.all(np.asarray(b.collapsed))), "collapse not reported in Belief.collapsed"
    if name.startswith("pf-"):
        from probgrasp.inference.steps.weigh import COLLAPSE_ESS_FRACTION

        # documented recovery: the likelihood was tempered (0 < beta < 1) so that the ESS kept at
        # least COLLAPSE_ESS_FRACTION of its value N before the update (bisection on beta: the
        # ESS is continuous in beta, so the kept ESS is that fraction up to float32 rounding)
        assert 0.0 < float(info.extra["temper"]) < 1.0
        assert float(info.ess_before_resampling) >= COLLAPSE_ESS_FRACTION * N * (1 - 1e-3)
    # a following ordinary measurement is assimilated into a finite, normalised belief
    obs2 = obs.append(jnp.asarray(G0, jnp.float32), jnp.asarray(OK_D, jnp.float32),
                      jnp.asarray(OK_T), check=False)
    state, _ = update(jax.random.PRNGKey(2), state, obs2)
    _check_belief(engine, state)


@pytest.mark.parametrize("name", COLLAPSING)
def test_nan_in_a_traced_buffer_never_reaches_the_belief(engines, name):
    # Inside jit the boundary checks cannot run; a NaN reading must then be reported (collapse)
    # rather than turn the weights into NaN.
    engine, update = engines(name)
    state = engine.init(jax.random.PRNGKey(0))
    state, _ = update(jax.random.PRNGKey(1), state, _raw_obs([np.nan, 1.0]))
    b = _check_belief(engine, state)
    assert bool(np.all(np.asarray(b.collapsed)))


def test_pf_ignores_a_measurement_no_particle_can_score():
    # PF documented strategy: no particle with a finite likelihood -> beta = 0, the measurement
    # is ignored and the belief is the prior particle set with uniform weights.
    engine = make_engine("pf-bayes", MODEL, SCENARIO)
    s0 = engine.init(jax.random.PRNGKey(0))
    s1, info = jax.jit(engine.update)(jax.random.PRNGKey(1), s0, _raw_obs([np.nan, np.nan]))
    assert bool(info.unexplained) and float(info.extra["temper"]) == 0.0
    np.testing.assert_allclose(np.asarray(s1.log_weights), -math.log(N), atol=1e-5)
