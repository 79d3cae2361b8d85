"""The sequential Monte Carlo skeleton shared by pf-paper, pf-bayes and SMC.

BlackJAX style: a state is a NamedTuple that holds only what the next step needs (no PRNG
key), and an engine is assembled from parts -- the model's Feynman–Kac pieces
(:class:`probgrasp.models.FeynmanKac`: the prior draw ``M0`` and attempt ``t``'s ``logG_t``), a
per-attempt step ``attempt(rng_key, state, obs, t) -> (state, EngineInfo)`` built from the
steps of :mod:`probgrasp.inference.steps`, and :func:`assimilate_pending`, the loop over the
attempts of the history the belief has not seen yet (``lax.while_loop``, one ``fold_in(key,
t)`` per attempt), summing the log-evidence increments.

:class:`SequentialEngine` ties them together: ``init`` draws ``N`` particles with
``FeynmanKac.prior_draw`` (paper Alg. 1 line 1), ``update`` validates a concrete buffer and runs
:func:`assimilate_pending` with the engine's ``attempt``, ``belief`` returns the weighted
particle set.  The engines then differ only in ``attempt``:

* ``pf-paper`` (:mod:`probgrasp.inference.particle_filter`): :mod:`~.steps.paper`, Alg. 1
  lines 7-12, re-weigh, resample, jitter until converged;
* ``pf-bayes`` (same module): :mod:`~.steps.resample_move`, one weighing, resample when the ESS
  is low, random-walk Metropolis rejuvenation;
* ``smc`` (:mod:`probgrasp.inference.smc`): :mod:`~.steps.tempering`, adaptive tempering of
  the new attempt's likelihood with BlackJAX.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from probgrasp.inference.belief import Belief
from probgrasp.inference.contract import EngineInfo
from probgrasp.models.feynman_kac import feynman_kac
from probgrasp.models.observations import Observations, validate_buffer

__all__ = ["ParticleState", "SequentialEngine", "assimilate_pending"]


class ParticleState(NamedTuple):
    """A weighted particle population after the attempts seen so far (no PRNG key)."""

    particles: dict  # site -> (N,) in the model's (constrained) space
    log_weights: jax.Array  # (N,) normalised
    log_evidence: jax.Array  # () running log p(T_1:t) estimate (0 where not estimated)
    collapsed: jax.Array  # () bool: the last update collapsed (see the contract's rule)
    n_assimilated: jax.Array  # () int32: attempts of the history already in the belief
    carry: Any  # engine-specific (likelihood exponents, adapted proposal scale, ...)


def assimilate_pending(attempt, rng_key, state: ParticleState, obs: Observations, info0: EngineInfo,
                       joint: bool = False):
    """Run ``attempt(fold_in(rng_key, t), state, obs, t)`` for every unseen attempt ``t``, or
    (``joint``) ``attempt(fold_in(rng_key, t), state, obs, t, obs.count)`` once for all of them.

    Returns ``(state, info)``: the info of the newest attempt (of the joint step) with the
    log-evidence increments of all assimilated attempts summed.  ``info0`` (same structure) is
    returned when there is nothing to assimilate.  With one attempt pending (the closed loop)
    both ways run the same computation with the same key.
    """
    count = jnp.asarray(obs.count, jnp.int32)

    def cond(carry):
        return carry[0].n_assimilated < count

    def body(carry):
        st, _, total = carry
        t = st.n_assimilated
        if joint:
            st, info = attempt(jax.random.fold_in(rng_key, t), st, obs, t, count)
            return st._replace(n_assimilated=count), info, total + info.log_evidence_increment
        st, info = attempt(jax.random.fold_in(rng_key, t), st, obs, t)
        return st._replace(n_assimilated=t + 1), info, total + info.log_evidence_increment

    state, info, total = jax.lax.while_loop(cond, body, (state, info0, jnp.zeros((), jnp.float32)))
    return state, info._replace(log_evidence_increment=total)


# --- the skeleton ----------------------------------------------------------------------------


class SequentialEngine:
    """Base of the weighted engines: prior ``init``, pending-attempt ``update``, ``belief``.

    Subclasses set ``name``, ``has_evidence``, ``records``, ``extra_dims``, assign ``self.attempt``
    a step ``(rng_key, state, obs, t) -> (state, EngineInfo)`` built by a factory of
    :mod:`probgrasp.inference.steps` (with ``joint_pending`` True: ``(rng_key, state, obs, t,
    t_end)``, the attempts ``t ... t_end - 1`` in one step), and implement
    ``blank_info(state)`` (the info returned when no attempt is pending, same structure); they
    may override ``init_carry()`` and ``prepare(state, obs)`` / ``finish(state)`` (run around
    the loop).
    """

    jittable = True
    kind = "weighted"
    has_evidence = True
    records: frozenset = frozenset()
    extra_dims: dict = {}
    joint_pending = False  # attempt(key, state, obs, t, t_end) assimilates all pending at once

    def __init__(self, model, scenario, n_particles: int):
        if not (isinstance(n_particles, int) and n_particles >= 2):
            raise ValueError(f"n_particles: must be an integer >= 2, got {n_particles!r}")
        self.model, self.scenario, self.n_particles = model, scenario, int(n_particles)
        self.fk = feynman_kac(model, scenario)
        self.sites = self.fk.sites

    # Equal configurations are one engine to the jit caches keyed on it (the loop's compiled
    # episode): a new instance built from the same settings reuses what an earlier one compiled
    # instead of tracing and compiling the whole episode again.  The engines hold no other state.
    def _config(self) -> tuple:
        """Everything the engine's computation depends on (subclasses extend it)."""
        return (type(self), self.model, self.scenario, self.n_particles)

    def __eq__(self, other):
        return type(other) is type(self) and self._config() == other._config()

    def __hash__(self):
        return hash(self._config())

    def __repr__(self):
        return f"{type(self).__name__}({self.model.name!r}, name={self.name!r}, n={self.n_particles})"

    # -- hooks -----------------------------------------------------------------------------
    def init_carry(self):
        return ()

    def prepare(self, state: ParticleState, obs: Observations) -> ParticleState:
        return state

    def finish(self, state: ParticleState) -> ParticleState:
        return state

    def blank_info(self, state: ParticleState) -> EngineInfo:  # pragma: no cover
        raise NotImplementedError

    # -- contract --------------------------------------------------------------------------
    def init(self, rng_key) -> ParticleState:
        """Draw ``N`` particles from ``M0``, the model's prior (Alg. 1 line 1), equal weights."""
        draws = self.fk.prior_draw(rng_key, self.n_particles)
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
        state, info = assimilate_pending(self.attempt, rng_key, state, obs, self.blank_info(state),
                                         joint=self.joint_pending)
        return self.finish(state), info

    def belief(self, state: ParticleState) -> Belief:
        return Belief.from_weighted(state.particles, state.log_weights, state.log_evidence,
                                    state.collapsed)
