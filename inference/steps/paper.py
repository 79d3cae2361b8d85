"""The pf-paper step: paper Alg. 1 lines 7-12 for the newest attempt.

Repeat: weigh ``w ∝ p(d|d*)`` (line 9), resample (line 10), jitter with ``N(0, sigma_1^2)``
(line 11), until converged (line 7) or ``filter.max_iterations``.  *Convergence* (our
definition; the paper gives none): the weighted particle mean of every site moves between
successive iterations by less than ``filter.convergence_tol * jitter_sd + 2 * mc_se``, where
``mc_se = sd / sqrt(ESS)`` is the Monte-Carlo standard error of that mean.  The second term is
the noise floor of a finite cloud: without it an unobservable axis (``x0``, sd 0.3) would never
move by less than ``0.1 * 0.02`` at N = 2000 and the loop would always hit the cap.  Repeated
weighing with the same measurement sharpens the cloud beyond the Bayesian posterior (the
likelihood is applied once per iteration); this is the paper's algorithm, not a Bayes filter.
A collapsed measurement (:mod:`.weigh`) is applied once: one weigh-resample-jitter pass.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from probgrasp.inference.belief import ess_from_log_weights, weighted_moments
from probgrasp.inference.contract import blank_info, distinct_count
from probgrasp.inference.steps.jitter import jitter
from probgrasp.inference.steps.move import stack
from probgrasp.inference.steps.resample import resample
from probgrasp.inference.steps.weigh import (
    apply_increment,
    collapse_exponent,
    collapsed_flag,
    log_potentials,
    max_weight,
)

__all__ = ["build_paper_iteration"]


def build_paper_iteration(fk, n: int, resampler, scales: dict, filter_spec):
    """``attempt(rng_key, state, obs, t)`` of pf-paper; the state's carry is the likelihood
    exponent of every attempt slot (1, or < 1 after a collapse)."""
    sites = fk.sites
    fs = filter_spec
    jit_sd = jnp.asarray([scales[s] for s in sites])

    def attempt(key, st, obs, t):
        ll0 = log_potentials(fk, st.particles, obs, t)
        weight_collapse, beta, ll0 = collapse_exponent(st.log_weights, ll0)

        def weigh(particles, ll=None):
            ll = log_potentials(fk, particles, obs, t) if ll is None else ll
            ll = jnp.where(jnp.isnan(ll), -jnp.inf, ll)
            lw, log_z = apply_increment(jnp.full((n,), -math.log(n)), ll, beta)
            return lw, log_z, ll

        def iterate(k, particles, lw):
            k_res, k_jit = jax.random.split(jax.random.fold_in(key, k))
            res, idx = resample(resampler, k_res, particles, lw)
            return jitter(k_jit, res, scales, sites), idx

        mean_prev, _ = weighted_moments(stack(st.particles, sites), st.log_weights)
        lw, log_z, _ = weigh(st.particles, ll0)
        ess_first = ess_from_log_weights(lw)
        w_max = max_weight(lw)
        mean_k, sd_k = weighted_moments(stack(st.particles, sites), lw)

        def converged_test(m_new, m_old, sd, lw):
            se = sd / jnp.sqrt(ess_from_log_weights(lw))
            return jnp.all(jnp.abs(m_new - m_old) <= fs.convergence_tol * jit_sd + 2.0 * se)

        conv = converged_test(mean_k, mean_prev, sd_k, lw)
        particles, idx = iterate(0, st.particles, lw)

        def cond(c):
            k, _, _, _, _, conv = c
            # a collapsed (tempered) measurement is applied once: repeating it would drag the
            # cloud towards a reading no particle explains
            return (k < fs.max_iterations) & ~conv & ~weight_collapse

        def body(c):
            k, particles, m_old, _, anc, _ = c
            lw, _, _ = weigh(particles)
            m_new, sd = weighted_moments(stack(particles, sites), lw)
            conv = converged_test(m_new, m_old, sd, lw)
            particles, idx = iterate(k, particles, lw)
            return k + 1, particles, m_new, idx, anc[idx], conv

        k, particles, _, idx, anc, conv = jax.lax.while_loop(
            cond, body, (jnp.ones((), jnp.int32), particles, mean_k, idx, idx, conv)
        )
        collapsed = collapsed_flag(weight_collapse, ess_first, anc, n)
        info = blank_info(
            log_evidence_increment=log_z, ess_before_resampling=ess_first,
            distinct_ancestors=distinct_count(anc, n), max_weight=w_max, steps=k,
            unexplained=weight_collapse, collapsed=collapsed, converged=conv,
            extra=dict(ess_after=jnp.asarray(float(n)), resampled=jnp.ones((), bool), temper=beta,
                       max_log_lik=jnp.max(ll0), ancestors=anc),
        )
        st = st._replace(particles=particles, log_weights=jnp.full((n,), -math.log(n)),
                         log_evidence=st.log_evidence + log_z, collapsed=collapsed,
                         carry=st.carry.at[t].set(beta))
        return st, info

    return attempt
