"""The belief type every engine returns, and weighted statistics.

A :class:`Belief` is a set of particles of the object attributes ``O`` with a leading
``(chain, draw)`` layout shared by every engine:

* weighted particle sets (particle filter, SMC, grid samples): one row per independent
  replicate, ``log_weights`` normalised within each row;
* MCMC (NUTS): one row per chain, uniform ``log_weights``.

Engines meet the contract of :mod:`probgrasp.inference.contract`; whether a belief's
``log_evidence`` is an estimate is a static property of the engine (``engine.has_evidence``),
not of the belief.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp

__all__ = [
    "Belief",
    "weighted_moments",
    "belief_summary",
    "flat_particles",
    "normalise_log_weights",
    "ess_from_log_weights",
]


class Belief(NamedTuple):
    """Samples or weighted particles of ``O``; every array has leading shape ``(C, D)``."""

    particles: dict  # site name -> (C, D) array
    log_weights: jax.Array  # (C, D), logsumexp over D is 0 for each chain
    log_evidence: jax.Array  # (C,) running log p(T_1:t) estimate; NaN-free (see engine.has_evidence)
    collapsed: jax.Array  # (C,) bool: the last update saw weight collapse (and recovered)

    @property
    def shape(self):
        return self.log_weights.shape

    def at(self, index) -> Belief:
        """One belief out of a stack with an extra leading axis (e.g. ``Episode.beliefs``)."""
        return self._replace(
            particles={k: v[index] for k, v in self.particles.items()},
            log_weights=self.log_weights[index],
            log_evidence=self.log_evidence[index],
            collapsed=self.collapsed[index],
        )

    @classmethod
    def from_weighted(cls, particles, log_weights, log_evidence=0.0, collapsed=False) -> Belief:
        """One weighted particle set ``(N,)`` as a single-chain belief."""
        return cls(
            particles={k: v[None] for k, v in particles.items()},
            log_weights=normalise_log_weights(log_weights)[None],
            log_evidence=jnp.reshape(jnp.asarray(log_evidence, jnp.float32), (1,)),
            collapsed=jnp.reshape(jnp.asarray(collapsed), (1,)),
        )

    @classmethod
    def from_draws(cls, draws) -> Belief:
        """Equally weighted MCMC draws ``site -> (C, D)``."""
        shape = next(iter(draws.values())).shape[:2]
        return cls(
            particles=dict(draws),
            log_weights=jnp.full(shape, -jnp.log(shape[1])),
            log_evidence=jnp.zeros(shape[:1]),
            collapsed=jnp.zeros(shape[:1], bool),
        )


# --- statistics -------------------------------------------------------------------------


def normalise_log_weights(log_weights, axis=-1):
    """Log weights that sum to one along ``axis``; all ``-inf`` becomes uniform (never NaN)."""
    lw = jnp.asarray(log_weights)
    lw = jnp.where(jnp.isnan(lw), -jnp.inf, lw)
    total = logsumexp(lw, axis=axis, keepdims=True)
    n = lw.shape[axis]
    ok = jnp.isfinite(total)
    return jnp.where(ok, lw - jnp.where(ok, total, 0.0), -jnp.log(n))


def ess_from_log_weights(log_weights, axis=-1):
    """Kish effective sample size ``1 / sum w^2`` of normalised weights, in ``[1, N]``."""
    lw = normalise_log_weights(log_weights, axis)
    return jnp.exp(-logsumexp(2 * lw, axis=axis))


def flat_particles(belief: Belief):
    """All chains pooled: ``(particles (M,), log_weights (M,))`` normalised over ``M = C*D``."""
    c, d = belief.shape
    parts = {k: jnp.reshape(v, (c * d,) + v.shape[2:]) for k, v in belief.particles.items()}
    return parts, jnp.reshape(belief.log_weights, (c * d,)) - jnp.log(c)


def weighted_moments(x, log_weights):
    """Weighted mean and sd of ``x`` over its particle axis 0 (``(N,)`` or ``(N, D)``) under
    ``log_weights`` ``(N,)``; the one weighted-moments function of the engines and summaries."""
    w = jnp.exp(normalise_log_weights(log_weights))
    w = jnp.reshape(w, w.shape + (1,) * (jnp.ndim(x) - 1))
    mean = jnp.sum(w * x, 0)
    var = jnp.sum(w * jnp.square(x - mean), 0)
    return mean, jnp.sqrt(jnp.maximum(var, 0.0))


def belief_summary(belief: Belief) -> dict:
    """Pooled weighted mean and sd per site, mass of ``theta0 > 0``, ESS, evidence."""
    parts, lw = flat_particles(belief)
    moments = {k: weighted_moments(v, lw) for k, v in parts.items()}
    out = {
        "mean": {k: m for k, (m, _) in moments.items()},
        "sd": {k: sd for k, (_, sd) in moments.items()},
        "ess": ess_from_log_weights(lw),
        "log_evidence": jnp.mean(belief.log_evidence),
        "collapsed": jnp.any(belief.collapsed),
    }
    if "theta0" in parts:
        out["mass_theta0_positive"] = jnp.sum(jnp.exp(lw) * (parts["theta0"] > 0))
    return out
