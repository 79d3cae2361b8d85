"""Weighing by attempt ``t``'s log-likelihood, and the weight-collapse rule with its tempering.

A measurement *collapses* the weights when every particle gives it (numerically) zero
likelihood: the log-sum-exp of the incremental weights is not finite, or the largest
log-likelihood increment is below :data:`LOG_LIK_FLOOR` (``-100`` nats: every particle is more
than ~10 noise sd away on both fingers).  Recovery: the new likelihood is tempered, ``l ->
beta * l`` with the largest ``beta`` in ``(0, 1]`` that keeps the ESS at least
:data:`COLLAPSE_ESS_FRACTION` of its value before the update (bisection); when no particle has
a finite likelihood the measurement is ignored (``beta = 0``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp

from probgrasp.inference.belief import ess_from_log_weights, normalise_log_weights
from probgrasp.inference.contract import degenerate, distinct_count

__all__ = ["LOG_LIK_FLOOR", "COLLAPSE_ESS_FRACTION", "unexplained", "collapse_exponent",
           "apply_increment", "max_weight", "collapsed_flag", "log_potentials"]

LOG_LIK_FLOOR = -100.0  # nats: a reading whose best log-likelihood is below this is unexplained
COLLAPSE_ESS_FRACTION = 0.5
_BISECTION_STEPS = 30


def log_potentials(fk, particles: dict, obs, t):
    """``(N,)`` ``logG_t`` of every particle (:meth:`models.FeynmanKac.log_potential`)."""
    return jax.vmap(lambda p: fk.log_potential(p, obs, t))(particles)


def unexplained(ll):
    """True when no particle explains a reading: no finite log-likelihood above :data:`LOG_LIK_FLOOR`.

    ``ll``: ``(N,)`` log-likelihoods of the new attempt (NaN counts as ``-inf``).
    """
    ll = jnp.where(jnp.isnan(ll), -jnp.inf, ll)
    return ~(jnp.max(ll) > LOG_LIK_FLOOR)


def max_weight(log_weights):
    """Largest normalised weight."""
    return jnp.exp(jnp.max(normalise_log_weights(log_weights)))


def collapsed_flag(weight_collapse, ess_before, ancestors, n: int):
    """The contract's collapse flag: weight collapse, or a degenerate ESS / genealogy."""
    return weight_collapse | degenerate(ess_before, distinct_count(ancestors, n), n)


def collapse_exponent(log_weights, ll):
    """Detect weight collapse for increment ``ll`` and pick the tempering exponent.

    Returns ``(collapsed, beta, ll_clean)``; see the module docstring.
    """
    ll = jnp.where(jnp.isnan(ll), -jnp.inf, ll)
    finite = jnp.isfinite(ll)
    total = logsumexp(log_weights + ll)
    collapsed = ~jnp.isfinite(total) | unexplained(ll)
    ll_safe = jnp.where(finite, ll, -jnp.inf)

    def ess_at(beta):
        return ess_from_log_weights(log_weights + jnp.where(finite, beta * ll_safe, -jnp.inf))

    def search():
        # inside the branch: the starting ESS costs three passes over N, paid only on collapse
        ess0 = ess_from_log_weights(jnp.where(jnp.any(finite), jnp.where(finite, log_weights, -jnp.inf),
                                              log_weights))
        target = COLLAPSE_ESS_FRACTION * ess0

        def bisect(_, lohi):
            lo, hi = lohi
            mid = 0.5 * (lo + hi)
            ok = ess_at(mid) >= target
            return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

        lo, _ = jax.lax.fori_loop(0, _BISECTION_STEPS, bisect, (jnp.zeros(()), jnp.ones(())))
        # the smallest positive exponent bisection can return, so a collapsed update still moves
        return jnp.maximum(lo, 2.0 ** -_BISECTION_STEPS)

    # cond: the 30 ESS evaluations are only paid when the weights collapsed (outside vmap)
    lo = jax.lax.cond(collapsed, search, lambda: jnp.ones(()))
    beta = jnp.where(collapsed, jnp.where(jnp.any(finite), lo, 0.0), 1.0)
    return collapsed, beta, ll_safe


def apply_increment(log_weights, ll, beta):
    """Tempered incremental weighing; returns ``(new log weights, log-evidence increment)``."""
    inc = jnp.where(jnp.isfinite(ll), beta * ll, jnp.where(beta > 0, -jnp.inf, 0.0))
    unnorm = log_weights + inc
    log_z = logsumexp(unnorm)
    log_z = jnp.where(jnp.isfinite(log_z), log_z, 0.0)
    return normalise_log_weights(unnorm), log_z
