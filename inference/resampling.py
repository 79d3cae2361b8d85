"""Resampling schemes with the BlackJAX signature ``(rng_key, weights, num_samples) -> indices``.

Used by the particle filter (Alg. 1 line 10, "importance filtering") and the planner
(Alg. 2 line 5).  Every scheme is unbiased: the expected number of offspring of particle ``i``
is ``num_samples * weights[i]``.  They differ in variance (residual, systematic and stratified
are lower-variance than multinomial).  ``weights`` must be normalised, non-negative and
finite; a particle of zero weight is never selected.  All functions are ``jit``/``vmap``-able;
``num_samples`` is static.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["systematic", "stratified", "multinomial", "residual", "RESAMPLERS", "get_resampler"]


def _sorted_search(weights, positions):
    """Indices ``i`` with ``cdf[i-1] <= u < cdf[i]`` for each position ``u`` in ``[0, 1)``."""
    cdf = jnp.cumsum(weights)
    # Dividing by the total makes the trailing entries exactly 1.0, so a position < 1 never
    # selects a trailing zero-weight particle; side="right" skips leading zero weights.
    cdf = cdf / cdf[-1]
    # the unrolled binary search is ~1.5-5x faster than the default on CPU at N = 1e5
    idx = jnp.searchsorted(cdf, positions, side="right", method="scan_unrolled")
    return jnp.clip(idx, 0, weights.shape[0] - 1).astype(jnp.int32)


def systematic(rng_key, weights, num_samples: int):
    """One uniform offset, ``num_samples`` evenly spaced positions (lowest variance).

    O(N) without a search: the positions ``(u + j) / M`` are evenly spaced, so the number of
    them below ``cdf[i]`` is ``ceil(M cdf[i] - u)``; a histogram of those counts and its
    cumulative sum give, for every position ``j``, the number of particles whose ``cdf`` lies
    at or below it, i.e. the index ``searchsorted(cdf, position, side="right")`` returns (3.5x
    faster than the search at N = 1e5; the two can differ where float32 rounding puts a
    position within ~1e-7 of a ``cdf`` entry).  A zero-weight particle never gets a position.
    """
    u = jax.random.uniform(rng_key, (), weights.dtype)
    cdf = jnp.cumsum(weights)
    cdf = cdf / cdf[-1]
    below = jnp.clip(jnp.ceil(cdf * num_samples - u), 0, num_samples).astype(jnp.int32)
    hist = jnp.zeros((num_samples + 1,), jnp.int32).at[below].add(1)
    # integer sums are exact in any order: the tree scan is ~2x faster than cumsum on CPU (the
    # float cdf keeps the sequential cumsum, so that a zero weight repeats its predecessor)
    idx = jax.lax.associative_scan(jnp.add, hist)[:num_samples]
    return jnp.clip(idx, 0, weights.shape[0] - 1).astype(jnp.int32)


def stratified(rng_key, weights, num_samples: int):
    """One independent uniform position inside each of ``num_samples`` equal strata."""
    u = jax.random.uniform(rng_key, (num_samples,), weights.dtype)
    positions = (u + jnp.arange(num_samples, dtype=weights.dtype)) / num_samples
    return _sorted_search(weights, positions)


def multinomial(rng_key, weights, num_samples: int):
    """``num_samples`` independent draws from ``Categorical(weights)`` (O(N log N) search)."""
    u = jax.random.uniform(rng_key, (num_samples,), weights.dtype)
    return _sorted_search(weights, u)


def residual(rng_key, weights, num_samples: int):
    """``floor(M w_i)`` deterministic copies, the remainder drawn multinomially on the residuals."""
    n = weights.shape[0]
    scaled = num_samples * weights
    copies = jnp.floor(scaled).astype(jnp.int32)
    n_det = jnp.sum(copies)
    resid = jnp.maximum(scaled - copies, 0.0)
    # All-zero residuals only when every M w_i is an integer, and then n_det == M (none drawn).
    resid = jnp.where(jnp.sum(resid) > 0, resid, jnp.ones_like(resid))
    det_idx = jnp.repeat(jnp.arange(n, dtype=jnp.int32), copies, total_repeat_length=num_samples)
    rand_idx = multinomial(rng_key, resid / jnp.sum(resid), num_samples)
    slot = jnp.arange(num_samples)
    return jnp.where(slot < n_det, det_idx, rand_idx).astype(jnp.int32)


RESAMPLERS = {
    "systematic": systematic,
    "stratified": stratified,
    "multinomial": multinomial,
    "residual": residual,
}


def get_resampler(name_or_fn):
    """A resampler by name (``scenario.filter.resampler``) or a callable passed through."""
    if callable(name_or_fn):
        return name_or_fn
    try:
        return RESAMPLERS[name_or_fn]
    except KeyError:
        raise ValueError(
            f"filter.resampler: unknown resampler {name_or_fn!r}; available: {', '.join(RESAMPLERS)}"
        ) from None
