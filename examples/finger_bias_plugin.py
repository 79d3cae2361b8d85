"""A user's plugin: one new grasp model and one new engine, registered from outside the package.

Load it on any command with ``--plugin examples/finger_bias_plugin.py``::

    probgrasp scenarios --plugin examples/finger_bias_plugin.py
    probgrasp demo --plugin examples/finger_bias_plugin.py --scenario examples/finger-bias.toml \\
        --engine pf-bayes --out runs/finger-bias
    probgrasp demo --plugin examples/finger_bias_plugin.py --engine prior-is --out runs/prior-is
    probgrasp report runs/finger-bias        # reloads the plugin recorded in plugins.json

It imports only the public ``probgrasp.*`` API, as a file kept outside the repository would.

``finger-bias``
    The paper's model with a calibration offset per finger: two latent sites ``bias1`` and
    ``bias2`` (``Normal(0, sensor.noise_sd)`` each) join the pose in the prior, and finger
    ``k``'s reading is ``Normal(d*_k + bias_k, noise_sd)``.  Every engine that samples the
    prior's sites (the particle filters, SMC, NUTS) infers the offsets with the pose.
``prior-is``
    Importance sampling from the prior: ``N`` particles drawn once from ``model.object_prior``
    and weighed by the likelihood of the whole history after each attempt.  The evidence
    estimate is ``log mean_i p(T_1:t | O_i)``.  Simple, unbiased, and a clear illustration of
    weight collapse once the data are informative (its ``collapsed`` flag says so).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from jax.scipy.special import logsumexp
from numpyro.infer import Predictive

from probgrasp.inference.belief import Belief, ess_from_log_weights, normalise_log_weights
from probgrasp.inference.contract import blank_info, collapse_threshold
from probgrasp.inference.engines import register_engine
from probgrasp.models import PAPER_MODEL, log_likelihood_fn, object_prior, register, touch_and_distance
from probgrasp.models.observations import validate_buffer

# --- the model ------------------------------------------------------------------------------


class BiasedObject(NamedTuple):
    """The object attributes plus the sensor offsets: ``pose`` and ``shape`` as in
    :class:`probgrasp.models.ObjectState` (what the stability model and the contact simulation
    read), ``bias`` ``(..., 2)`` the per-finger distance offsets (what the tactile model reads)."""

    pose: jax.Array
    shape: object
    bias: jax.Array


def finger_bias_prior(scenario):
    """The paper's pose prior, then ``bias1, bias2 ~ Normal(0, sensor.noise_sd)``."""
    obj = object_prior(scenario)  # sites x0, y0, theta0
    sd = scenario.sensor.noise_sd
    bias1 = numpyro.sample("bias1", dist.Normal(0.0, sd))
    bias2 = numpyro.sample("bias2", dist.Normal(0.0, sd))
    return BiasedObject(obj.pose, obj.shape, jnp.stack([bias1, bias2], -1))


def finger_bias_tactile_model(scenario, obj, obs):
    """``d_k ~ Normal(d*_k(G, O) + bias_k, noise_sd)`` for each touching finger ``k``."""
    sd = scenario.sensor.noise_sd
    bias = obj.bias[..., None, :]  # (..., 1 attempt, 2 fingers) against d_star (..., A, 2)
    return touch_and_distance(scenario, obj, obs, lambda d_star: dist.Normal(d_star + bias, sd))


FINGER_BIAS_MODEL = register(dataclasses.replace(
    PAPER_MODEL, name="finger-bias",
    description="The paper's model with a latent distance offset per finger (bias1, bias2).",
    object_prior=finger_bias_prior, tactile_model=finger_bias_tactile_model,
))


# --- the engine -----------------------------------------------------------------------------


class PriorISState(NamedTuple):
    particles: dict  # site -> (N,), fixed prior draws
    log_weights: jax.Array  # (N,) normalised
    log_evidence: jax.Array  # () running log p(T_1:t)
    collapsed: jax.Array  # () bool


class PriorISEngine:
    """Importance sampling from the prior, re-weighed by the whole history at every attempt."""

    name = "prior-is"
    jittable = True
    has_evidence = True
    kind = "weighted"
    records = frozenset({"log_evidence_increment", "ess_before_resampling", "max_weight", "collapsed"})
    extra_dims: dict = {}

    def __init__(self, model, scenario, *, n_particles: int | None = None):
        self.model, self.scenario = model, scenario
        self.n_particles = int(scenario.filter.n_particles if n_particles is None else n_particles)
        if self.n_particles < 1:
            raise ValueError(f"prior-is: n_particles must be >= 1, got {self.n_particles}")
        loglik = log_likelihood_fn(model, scenario)
        self._loglik = jax.vmap(loglik, in_axes=(0, None))  # particles (N,) x one history

    def init(self, rng_key) -> PriorISState:
        draws = Predictive(self.model.object_prior, num_samples=self.n_particles)(rng_key, self.scenario)
        sites = self.model.latent_sites(self.scenario)
        n = self.n_particles
        return PriorISState(
            particles={s: draws[s] for s in sites},
            log_weights=jnp.full((n,), -math.log(n)),
            log_evidence=jnp.zeros((), jnp.float32),
            collapsed=jnp.zeros((), bool),
        )

    def update(self, rng_key, state: PriorISState, obs):
        del rng_key  # nothing random: the particles are fixed, only the weights change
        validate_buffer(obs)
        lw = self._loglik(state.particles, obs)
        lw = jnp.where(jnp.isnan(lw), -jnp.inf, lw)
        log_z = logsumexp(lw) - math.log(self.n_particles)
        explained = jnp.isfinite(log_z)  # False: no particle explains the readings
        log_z = jnp.where(explained, log_z, state.log_evidence).astype(jnp.float32)
        lw_norm = normalise_log_weights(lw)
        ess = ess_from_log_weights(lw_norm).astype(jnp.float32)
        collapsed = ~explained | (ess < collapse_threshold(self.n_particles))
        info = blank_info(
            log_evidence_increment=log_z - state.log_evidence,
            ess_before_resampling=ess,
            max_weight=jnp.max(jnp.exp(lw_norm)).astype(jnp.float32),
            collapsed=collapsed,
        )
        return PriorISState(state.particles, lw_norm, log_z, collapsed), info

    def belief(self, state: PriorISState) -> Belief:
        # the evidence is an estimate: said by the class attribute has_evidence above
        return Belief.from_weighted(state.particles, state.log_weights, state.log_evidence,
                                    state.collapsed)


register_engine("prior-is", PriorISEngine,
                description="Importance sampling from the prior (example plugin; collapses quickly).")
