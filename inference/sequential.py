"""The sequential Monte Carlo skeleton shared by pf-paper, pf-bayes and SMC.

BlackJAX style: a state is a NamedTuple that holds only what the next step needs (no PRNG
key), and an engine is assembled from parts -- the prior draw (``init``), a per-attempt step
``attempt(rng_key, state, obs, t) -> (state, EngineInfo)`` that each engine writes, and the
pieces below, which every weighted engine shares:

* :func:`assimilate_pending` -- the loop over the attempts of the history the belief has not
  seen yet (``lax.while_loop``, one ``fold_in(key, t)`` per attempt), summing the
  log-evidence increments;
* :func:`unexplained` -- the collapse test of a new reading (no particle explains it), and
  :func:`probgrasp.inference.contract.degenerate` -- the degeneracy half of the collapse rule;
* :func:`weighted_moments`, :func:`resample` and the genealogy counters
  (:func:`probgrasp.inference.contract.distinct_count`).

:class:`SequentialEngine` ties them together: ``init`` draws ``N`` particles from
``model.object_prior`` with ``numpyro.infer.Predictive`` (paper Alg. 1 line 1), ``update``
validates a concrete buffer and runs :func:`assimilate_pending` with the engine's ``attempt``,
``belief`` returns the weighted particle set.  The engines then differ only in ``attempt``:

* ``pf-paper`` (:mod:`probgrasp.inference.particle_filter`): Alg. 1 lines 7-12, re-weigh,
  resample, jitter until converged;
* ``pf-bayes`` (same module): one weighing, resample when the ESS is low, random-walk
  Metropolis rejuvenation (resample-move);
* ``smc`` (:mod:`probgrasp.inference.smc`): adaptive tempering of the new attempt's
  likelihood with BlackJAX.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from numpyro.infer import Predictive

from probgrasp.inference.belief import Belief, normalise_log_weights
from probgrasp.inference.contract import EngineInfo
from probgrasp.models.grasp_model import latent_sites, log_likelihood_fn
from probgrasp.models.observations import Observations, validate_buffer

__all__ = [
    "ParticleState",
    "SequentialEngine",
    "assimilate_pending",
    "unexplained",
    "weighted_moments",
    "resample",
    "attempt_slice",
    "prior_log_density_fn",
    "LOG_LIK_FLOOR",
]

LOG_LIK_FLOOR = -100.0  # nats: a reading whose best log-likelihood is below this is unexplained


class ParticleState(NamedTuple):
    """A weighted particle population after the attempts seen so far (no PRNG key)."""

    particles: dict  # site -> (N,) in the model's (constrained) space
    log_weights: jax.Array  # (N,) normalised
    log_evidence: jax.Array  # () running log p(T_1:t) estimate (0 where not estimated)
    collapsed: jax.Array  # () bool: the last update collapsed (see the contract's rule)
    n_assimilated: jax.Array  # () int32: attempts of the history already in the belief
    carry: Any  # engine-specific (likelihood exponents, adapted proposal scale, ...)


# --- model evaluation ------------------------------------------------------------------------


def attempt_slice(obs: Observations, t) -> Observations:
    """A one-slot history holding only attempt ``t`` of ``obs`` (traced ``t`` allowed)."""
    return jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, t, 1, axis=0), obs)


def prior_log_density_fn(model, scenario):
    """``fn(params) -> log p(O = params)`` of ``model.object_prior`` (no tactile terms)."""
    from numpyro.infer.util import log_density

    def fn(params):
        lp, _ = log_density(model.object_prior, (scenario,), {}, params)
        return lp

    return fn


# --- shared pieces ---------------------------------------------------------------------------


def assimilate_pending(attempt, rng_key, state: ParticleState, obs: Observations, info0: EngineInfo):
    """Run ``attempt(fold_in(rng_key, t), state, obs, t)`` for every unseen attempt ``t``.

    Returns ``(state, info)``: the info of the newest attempt with the log-evidence increments
    of all assimilated attempts summed.  ``info0`` (same structure) is returned when there is
    nothing to assimilate.
    """
    count = jnp.asarray(obs.count, jnp.int32)

    def cond(carry):
        return carry[0].n_assimilated < count

    def body(carry):
        st, _, total = carry
        t = st.n_assimilated
        st, info = attempt(jax.random.fold_in(rng_key, t), st, obs, t)
        return st._replace(n_assimilated=t + 1), info, total + info.log_evidence_increment

    state, info, total = jax.lax.while_loop(cond, body, (state, info0, jnp.zeros((), jnp.float32)))
    return state, info._replace(log_evidence_increment=total)


def unexplained(ll):
    """True when no particle explains a reading: no finite log-likelihood above :data:`LOG_LIK_FLOOR`.

    ``ll``: ``(N,)`` log-likelihoods of the new attempt (NaN counts as ``-inf``).
    """
    ll = jnp.where(jnp.isnan(ll), -jnp.inf, ll)
    return ~(jnp.max(ll) > LOG_LIK_FLOOR)


def weighted_moments(x, log_weights):
    """Weighted mean and sd of ``x`` ``(N, D)`` under normalised ``log_weights`` ``(N,)``."""
    w = jnp.exp(normalise_log_weights(log_weights))
    mean = jnp.sum(w[:, None] * x, 0)
    var = jnp.sum(w[:, None] * jnp.square(x - mean), 0)
    return mean, jnp.sqrt(jnp.maximum(var, 0.0))


def max_weight(log_weights):
    """Largest normalised weight."""
    return jnp.exp(jnp.max(normalise_log_weights(log_weights)))


def resample(resampler, rng_key, particles: dict, log_weights):
    """Resample a site dict with ``resampler(key, weights, N)``; returns ``(particles, indices)``."""
    n = log_weights.shape[0]
    idx = resampler(rng_key, jnp.exp(normalise_log_weights(log_weights)), n)
    return jax.tree.map(lambda v: v[idx], particles), idx


def distinct_values(x):
    """Distinct values of ``x`` ``(N,)`` (sort, count changes); copies of a resampled particle that
    no move has changed count once."""
    xs = jnp.sort(x)
    return (1 + jnp.sum(xs[1:] != xs[:-1])).astype(jnp.float32)


# --- the skeleton ----------------------------------------------------------------------------


class SequentialEngine:
    """Base of the weighted engines: prior ``init``, pending-attempt ``update``, ``belief``.

    Subclasses set ``name``, ``has_evidence``, ``records``, ``extra_dims`` and implement
    ``attempt(rng_key, state, obs, t) -> (state, EngineInfo)`` and ``blank_info(state)`` (the
    info returned when no attempt is pending, same structure); they may override
    ``init_carry()`` and ``prepare(state, obs)`` / ``finish(state)`` (run around the loop).
    """

    jittable = True
    kind = "weighted"
    has_evidence = True
    records: frozenset = frozenset()
    extra_dims: dict = {}

    def __init__(self, model, scenario, n_particles: int):
        if not (isinstance(n_particles, int) and n_particles >= 2):
            raise ValueError(f"n_particles: must be an integer >= 2, got {n_particles!r}")
        self.model, self.scenario, self.n_particles = model, scenario, int(n_particles)
        self.sites = latent_sites(model, scenario)
        self._log_lik = log_likelihood_fn(model, scenario)
        self._log_prior = prior_log_density_fn(model, scenario)

    # hashing by identity keeps jit caches keyed on this engine object
    def __repr__(self):
        return f"{type(self).__name__}({self.model.name!r}, name={self.name!r}, n={self.n_particles})"

    # -- hooks -----------------------------------------------------------------------------
    def init_carry(self):
        return ()

    def prepare(self, state: ParticleState, obs: Observations) -> ParticleState:
        return state

    def finish(self, state: ParticleState) -> ParticleState:
        return state

    def attempt(self, rng_key, state: ParticleState, obs: Observations, t):  # pragma: no cover
        raise NotImplementedError

    def blank_info(self, state: ParticleState) -> EngineInfo:  # pragma: no cover
        raise NotImplementedError

    # -- contract --------------------------------------------------------------------------
    def init(self, rng_key) -> ParticleState:
        """Draw ``N`` particles from ``model.object_prior`` (Alg. 1 line 1), equal weights."""
        draws = Predictive(self.model.object_prior, num_samples=self.n_particles)(rng_key, self.scenario)
        n = self.n_particles
        return ParticleState(
            particles={s: jnp.asarray(draws[s]) for s in self.sites},
            log_weights=jnp.full((n,), -math.log(n)),
            log_evidence=jnp.zeros(()),
            collapsed=jnp.zeros((), bool),
            n_assimilated=jnp.zeros((), jnp.int32),
            carry=self.init_carry(),
        )

    def update(self, rng_key, state: ParticleState, obs: Observations):
        """Assimilate every attempt of ``obs`` not yet in the belief (normally the newest).

        A concrete (not traced) buffer is validated first and a malformed recorded attempt
        raises :class:`probgrasp.models.MeasurementError` naming the field; under ``jit`` a bad
        reading is handled as weight collapse instead.
        """
        validate_buffer(obs)
        return self._update(rng_key, state, obs)

    def _update(self, rng_key, state, obs):
        state = self.prepare(state, obs)
        state, info = assimilate_pending(self.attempt, rng_key, state, obs, self.blank_info(state))
        return self.finish(state), info

    def belief(self, state: ParticleState) -> Belief:
        return Belief.from_weighted(state.particles, state.log_weights, state.log_evidence,
                                    state.collapsed)

    # -- helpers for attempt steps ---------------------------------------------------------
    def attempt_log_likelihood(self, particles: dict, obs: Observations, t):
        """``(N,)`` ``log P(T_t, S_t | G_t, O)`` of attempt ``t`` for every particle; ``-inf``
        outside the prior's support or where the model gives no number (never NaN)."""
        def one(p):
            ll = self._log_lik(p, attempt_slice(obs, t))
            ll = jnp.where(jnp.isfinite(self._log_prior(p)), ll, -jnp.inf)
            return jnp.where(jnp.isnan(ll), -jnp.inf, ll)

        return jax.vmap(one)(particles)
