"""The mixing check of the sequential engines: did the moves make the population independent
draws again, or is it still a few families of copies?

Resampling copies particles and the moves (SMC's tempering moves, pf-bayes' rejuvenation,
pf-paper's jitter) are meant to spread the copies out again.  When the likelihood is precise,
the resamplings of one update can leave descendants of only a few dozen particles of the
population before it, and random-walk moves with an acceptance of a few per cent do not
spread them out: the belief then has the ESS and the distinct-particle count of a healthy
population, but its mean, sd and mode masses carry the error of a few dozen draws.

The check groups the particles into *families* -- descendants of the same particle of the last
population that passed the check (the genealogy of the update, composed through every
resampling; the families carry over an update that fails it or collapses, so the next update is
checked against the last healthy population) -- and computes per coordinate the cluster-robust effective
sample size of the weighted mean::

    ESS_d = sum_i w_i (x_id - m_d)^2 / sum_families (sum_{i in family} w_i (x_id - m_d))^2

times ``(G - 1) / G`` for ``G`` families (their sums add up to zero), which is about ``N``
(equal weights) for independent draws and the Kish ESS of the family sizes for exact copies.
The update *did not mix* when ``min_d ESS_d`` is below
:data:`MIXING_ESS_FRACTION` of ``N`` (at least :data:`MIXING_ESS_MIN`); the engine then reports
``converged = False`` and the per-coordinate minimum in ``extra["mixing_ess"]``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Lineage", "MIXING_ESS_FRACTION", "MIXING_ESS_MIN", "init_lineage", "lineage_ess",
           "mixing_check", "mixing_threshold"]

MIXING_ESS_FRACTION = 0.05  # of N: below this many effective family draws the moves did not mix
MIXING_ESS_MIN = 20.0  # ... and never below this many


class Lineage(NamedTuple):
    """The family of every particle, carried in the engine state between updates."""

    roots: jax.Array  # (N,) int32: ancestor in the last population that passed the check
    lost: jax.Array  # () bool: the last update failed the check or collapsed (families carry over)


def init_lineage(n: int) -> Lineage:
    """Every particle its own family (the prior draw passes the check)."""
    return Lineage(jnp.arange(n, dtype=jnp.int32), jnp.zeros((), bool))


def mixing_threshold(n: int) -> float:
    """Per-coordinate family ESS below which ``n`` particles did not mix."""
    return float(max(MIXING_ESS_FRACTION * n, MIXING_ESS_MIN))


def lineage_ess(x, w, families, n: int):
    """``(D,)`` cluster-robust ESS of the weighted mean of ``x`` ``(N, D)`` under normalised
    weights ``w`` ``(N,)``, clusters ``families`` ``(N,)`` in ``[0, n)`` (module docstring)."""
    m = w @ x
    r = w[:, None] * (x - m)
    s = jax.ops.segment_sum(r, families, num_segments=n)
    # G / (G - 1): the family sums of G families add up to 0, so they hold G - 1 degrees of
    # freedom (one family: no estimate at all, and no independent draws either)
    g = jnp.sum(jnp.zeros((n,), jnp.int32).at[families].max((w > 0).astype(jnp.int32)))
    var_mean = jnp.sum(jnp.square(s), 0) * g / jnp.maximum(g - 1, 1)
    var = jnp.sum(r * (x - m), 0)
    ok = (g > 1) & (var_mean > 0)  # no spread at all in a coordinate: copies of one value
    return jnp.where(ok, var / jnp.where(ok, var_mean, 1.0), 1.0)


def mixing_check(lineage: Lineage, ancestors, x, w, n: int, collapsed=False):
    """``(lineage after the update, min_d ESS_d, lost)`` for the population ``x`` ``(N, D)``,
    weights ``w``, after an update whose composed genealogy is ``ancestors`` ``(N,)``;
    ``collapsed``: the update's collapse flag (its families carry over too)."""
    start = jnp.where(lineage.lost, lineage.roots, jnp.arange(n, dtype=jnp.int32))
    roots = start[ancestors]
    ess = jnp.min(lineage_ess(x, w, roots, n))
    lost = ess < mixing_threshold(n)
    return Lineage(roots, lost | collapsed), ess.astype(jnp.float32), lost
