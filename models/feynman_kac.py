"""The grasp model as a Feynman–Kac model: the pieces every engine consumes.

A sequential engine needs two things of the model, and reads both here:

``M0``
    the prior draw of ``N`` particles of ``O`` (:meth:`FeynmanKac.prior_draw`, Alg. 1 line 1),
    with its log-density (:attr:`FeynmanKac.log_prior`);
``logG_t``
    attempt ``t``'s log-likelihood ``log P(T_t, S_t | G_t, O)`` (:meth:`FeynmanKac.log_g`), the
    log-density of :func:`models.likelihood_model` on the one-slot history
    :func:`attempt_slice` -- the attempts are conditionally independent given ``O``, so the
    log-joint of a history is ``log_prior + sum_t logG_t``.

The sums over a history that the engines need are here too, each in the order of floating-point
operations its engine has always used: :meth:`~FeynmanKac.log_joint` (the grid: empty slots
skipped), :meth:`~FeynmanKac.log_lik_before` (SMC's random-walk moves: the attempts before
``t``), :meth:`~FeynmanKac.tempered_log_joint` (pf-bayes' moves: each attempt with its
exponent) and :meth:`~FeynmanKac.slot_log_density` (SMC's HMC moves: one trace of the joint
model split into prior and per-slot terms).  No engine builds them itself.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from numpyro import handlers
from numpyro.infer import Predictive
from numpyro.infer.util import log_density

from probgrasp.models.grasp_model import (
    ATTEMPT_PLATES,
    GraspModel,
    joint_model,
    latent_sites,
    log_likelihood_fn,
)
from probgrasp.models.observations import Observations
from probgrasp.models.scenario import Scenario

__all__ = ["FeynmanKac", "feynman_kac", "attempt_slice", "prior_log_density_fn"]


def attempt_slice(obs: Observations, t) -> Observations:
    """A one-slot history holding only attempt ``t`` of ``obs`` (traced ``t`` allowed)."""
    return jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, t, 1, axis=0), obs)


def prior_log_density_fn(model: GraspModel, scenario: Scenario):
    """``fn(params) -> log p(O = params)`` of ``model.object_prior`` (no tactile terms)."""

    def fn(params):
        lp, _ = log_density(model.object_prior, (scenario,), {}, params)
        return lp

    return fn


@dataclasses.dataclass(frozen=True, eq=False)
class FeynmanKac:
    """``M0`` and ``logG_t`` of ``model`` under ``scenario`` (build with :func:`feynman_kac`).

    ``log_lik(params, obs)`` is ``log p(T_obs | O = params)`` of a whole buffer (masked slots
    give 0); it does not check the prior's support.
    """

    model: GraspModel
    scenario: Scenario
    sites: tuple[str, ...]
    log_prior: Callable
    log_lik: Callable

    def prior_draw(self, rng_key, n: int) -> dict:
        """``M0``: ``n`` draws of every latent site of ``model.object_prior`` (``Predictive``)."""
        return _prior_draw_fn(self.model.object_prior, self.scenario, int(n))(rng_key)

    def log_g(self, params: dict, obs: Observations, t):
        """``logG_t``: ``log P(T_t, S_t | G_t, O = params)`` of attempt ``t`` (one particle)."""
        return self.log_lik(params, attempt_slice(obs, t))

    def log_potential(self, params: dict, obs: Observations, t):
        """:meth:`log_g`, ``-inf`` outside the prior's support or where the model gives no
        number (never NaN): the weight of attempt ``t`` for a particle."""
        ll = self.log_g(params, obs, t)
        ll = jnp.where(jnp.isfinite(self.log_prior(params)), ll, -jnp.inf)
        return jnp.where(jnp.isnan(ll), -jnp.inf, ll)

    # -- sums over a history ---------------------------------------------------------------
    def log_joint(self, params: dict, obs: Observations):
        """``log p(O = params, T_obs)``: ``log_prior + sum_t logG_t`` over the recorded slots.

        A slot without data is skipped by a ``lax.cond`` on the (unbatched) mask: a trace of
        the fixed-capacity buffer would evaluate the contact model in all
        ``loop.max_attempts`` slots, masked or not.  Equals :func:`models.log_joint`.
        """
        def slot(s, acc):
            present = obs.mask[s] | obs.outcome_mask[s]
            term = jax.lax.cond(present, lambda: self.log_g(params, obs, s),
                                lambda: jnp.zeros((), acc.dtype))
            return acc + term

        return jax.lax.fori_loop(0, obs.capacity, slot,
                                 jnp.asarray(self.log_prior(params), jnp.float32))

    def log_lik_before(self, params: dict, obs: Observations, t):
        """``sum_{s < t} logG_s`` (traced ``t``): ``t`` contact evaluations, none for ``t = 0``."""
        return jax.lax.fori_loop(0, t, lambda s, acc: acc + self.log_g(params, obs, s),
                                 jnp.zeros(()))

    def tempered_log_joint(self, params: dict, obs: Observations, exponents):
        """``log_prior + sum_t beta_t logG_t`` over recorded attempts (``exponents`` ``(A,)``).

        With every ``beta_t = 1`` this is ``log_joint(params, obs)`` (the attempts are
        conditionally independent given ``O``); a collapsed attempt enters with its tempered
        exponent.  NaN becomes ``-inf``.
        """
        cap = obs.capacity
        lp_prior = self.log_prior(params)
        lls = jax.vmap(lambda t: self.log_g(params, obs, t))(jnp.arange(cap))
        beta = jnp.where(obs.mask, exponents, 0.0)
        terms = jnp.where(beta > 0, beta * lls, 0.0)
        out = lp_prior + jnp.sum(terms)
        return jnp.where(jnp.isnan(out), -jnp.inf, out)

    def slot_log_density(self, params: dict, obs: Observations):
        """``(log prior, (A,) log-likelihood per attempt slot)`` from one trace of the joint model.

        Same numbers as ``log_joint`` with the masks of :class:`Observations` (masked sites give
        0), but every term is computed once, and differentiable without a loop (SMC's HMC
        moves need the prior/likelihood split at every leapfrog step).
        """
        cap = obs.capacity
        seeded = handlers.substitute(handlers.seed(joint_model, 0), data=params)
        tr = handlers.trace(seeded).get_trace(self.model, self.scenario, obs)
        prior = jnp.zeros(())
        ll = jnp.zeros((cap,))
        for site in tr.values():
            if site["type"] != "sample":
                continue
            lp = site["fn"].log_prob(site["value"])
            # by name: the finger plate has size 2 too, and capacity 2 is a valid loop cap
            frames = [f for f in site["cond_indep_stack"] if f.name in ATTEMPT_PLATES]
            if not site["is_observed"] or not frames:
                prior = prior + jnp.sum(lp)
                continue
            dim = frames[0].dim  # negative: the attempt plate's batch dimension
            lp = jnp.moveaxis(lp, dim, 0) if jnp.ndim(lp) >= -dim else jnp.broadcast_to(lp, (cap,))
            ll = ll + jnp.sum(lp.reshape(cap, -1), -1)
        return prior, ll


@functools.cache
def _prior_draw_fn(object_prior, scenario: Scenario, n: int):
    """``key -> M0`` jitted once per (prior, scenario, n): called eagerly, ``Predictive``'s scan
    over the draws is traced anew, so every engine's ``init`` (every episode) compiled it again."""
    return jax.jit(lambda key: Predictive(object_prior, num_samples=n)(key, scenario))


def feynman_kac(model: GraspModel, scenario: Scenario) -> FeynmanKac:
    """The Feynman–Kac pieces of ``model`` under ``scenario``."""
    return FeynmanKac(model, scenario, latent_sites(model, scenario),
                      prior_log_density_fn(model, scenario), log_likelihood_fn(model, scenario))
