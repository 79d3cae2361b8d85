"""Random-walk Metropolis rejuvenation of a particle population (the "move" of resample-move).

The target is any log-density of the stacked sites (pf-bayes: the tempered history
``models.FeynmanKac.tempered_log_joint``); the proposal covariance is the weighted particle
covariance scaled by ``2.38^2 / d``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from probgrasp.inference.belief import normalise_log_weights, weighted_moments

__all__ = ["rwmh", "stack", "unstack", "RWMH_SCALES"]

RWMH_SCALES = (1.0, 1.0 / 3.0, 0.1)


def stack(params: dict, sites) -> jax.Array:
    """Site dict -> ``(..., len(sites))``."""
    return jnp.stack([params[s] for s in sites], -1)


def unstack(x, sites) -> dict:
    """``(..., len(sites))`` -> site dict."""
    return {s: x[..., i] for i, s in enumerate(sites)}


def rwmh(rng_key, x, log_weights, logp, target_fn, n_steps, floor_sd):
    """``n_steps`` random-walk Metropolis moves per particle, proposal ``2.38^2/d`` x cov.

    Returns ``(x, logp, mean acceptance, moved)``; ``moved`` marks the particles that accepted
    at least one proposal.

    Each move draws its scale factor uniformly from ``(1, 1/3, 1/10)`` independently of the
    state (a mixture of symmetric proposals is symmetric, so MH stays exact): the full scale
    can jump between the ``theta0 = +-15`` modes, the small ones move within a mode, where the
    pooled covariance of a bimodal cloud is far too wide.
    """
    n, d = x.shape
    w = jnp.exp(normalise_log_weights(log_weights))
    mean, _ = weighted_moments(x, log_weights)
    xc = x - mean
    cov = (w[:, None] * xc).T @ xc
    # floor keeps the Cholesky factor defined when the cloud has collapsed onto one point
    cov = cov + jnp.diag(jnp.square(floor_sd))
    chol = jnp.linalg.cholesky((2.38**2 / d) * cov)
    chol = jnp.where(jnp.all(jnp.isfinite(chol)), chol, jnp.diag(floor_sd))
    batched_target = jax.vmap(target_fn)

    def body(i, carry):
        x, logp, acc, moved = carry
        k_prop, k_acc, k_scale = jax.random.split(jax.random.fold_in(rng_key, i), 3)
        scale = jnp.asarray(RWMH_SCALES, x.dtype)[jax.random.randint(k_scale, (n,), 0, 3)]
        prop = x + scale[:, None] * (jax.random.normal(k_prop, x.shape, x.dtype) @ chol.T)
        logp_prop = batched_target(prop)
        log_u = jnp.log(jax.random.uniform(k_acc, (n,), x.dtype))
        accept = jnp.isfinite(logp_prop) & (log_u < logp_prop - logp)
        x = jnp.where(accept[:, None], prop, x)
        logp = jnp.where(accept, logp_prop, logp)
        return x, logp, acc + jnp.mean(accept), moved | accept

    x, logp, acc, moved = jax.lax.fori_loop(0, n_steps, body,
                                            (x, logp, jnp.zeros((), x.dtype), jnp.zeros((n,), bool)))
    return x, logp, acc / max(n_steps, 1), moved
