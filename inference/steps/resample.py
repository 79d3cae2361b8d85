"""Resampling a population of site dicts, and counting what survives it."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from probgrasp.inference.belief import normalise_log_weights
from probgrasp.inference.contract import distinct_count

__all__ = ["resample", "distinct_values", "distinct_after_moves", "distinct_ancestors"]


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


def distinct_after_moves(ancestors, moved, n):
    """Distinct particle values after resample-move, in O(N): a particle that accepted a move
    holds a value of its own (continuous proposals), one that did not is a copy of its ancestor,
    so the count is the moved particles plus the distinct ancestors of the unmoved ones (the
    population before the update counted as distinct, as after any earlier move)."""
    unmoved_anc = jnp.where(moved, n, ancestors)  # index n: a discard slot
    hit = jnp.zeros((n + 1,), jnp.int32).at[unmoved_anc].max(1)
    return (jnp.sum(moved) + jnp.sum(hit[:n])).astype(jnp.float32)


def distinct_ancestors(ancestors, n: int):
    """Distinct values of an ancestor index ``(N,)`` in ``[0, n)``: counting the changes when
    it is sorted (systematic and stratified resampling return sorted indices, and a composition
    of sorted indices is sorted), the contract's scatter otherwise (twice as slow)."""
    is_sorted = jnp.all(ancestors[1:] >= ancestors[:-1])
    return jax.lax.cond(is_sorted,
                        lambda a: (1 + jnp.sum(a[1:] != a[:-1])).astype(jnp.float32),
                        lambda a: distinct_count(a, n), ancestors)
