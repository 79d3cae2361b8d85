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
from jax.scipy.special import logsumexp

from probgrasp.inference.contract import blank_info, degenerate
from probgrasp.inference.steps.jitter import jitter
from probgrasp.inference.steps.resample import distinct_ancestors
from probgrasp.inference.steps.weigh import collapse_exponent, log_potentials

__all__ = ["build_paper_iteration", "weigh_uniform", "site_moments"]


def weigh_uniform(ll, beta, n: int):
    """Line 9 on a uniform (resampled) population: normalised weights ``w ∝ p(d|d*)^beta``.

    Returns ``(log w, w, Kish ESS, log-evidence increment)``, all read off one normalisation.
    ``ll`` is ``logG_t`` of every particle (``-inf``, never NaN, where the model gives none).
    """
    log_n = math.log(n)
    inc = jnp.where(jnp.isfinite(ll), beta * ll, jnp.where(beta > 0, -jnp.inf, 0.0))
    log_z = logsumexp(inc) - log_n
    ok = jnp.isfinite(log_z)
    lw = jnp.where(ok, inc - log_n - jnp.where(ok, log_z, 0.0), -log_n)
    w = jnp.exp(lw)
    return lw, w, 1.0 / jnp.sum(jnp.square(w)), jnp.where(ok, log_z, 0.0)


def site_moments(particles: dict, w, sites):
    """Weighted mean and sd ``(D,)`` under normalised weights ``w`` (two passes per site, no
    stacked copy and no re-normalisation: this runs twice per Alg. 1 iteration)."""
    mean = jnp.stack([jnp.sum(w * particles[s]) for s in sites])
    var = jnp.stack([jnp.sum(w * jnp.square(particles[s] - mean[i])) for i, s in enumerate(sites)])
    return mean, jnp.sqrt(jnp.maximum(var, 0.0))


def build_paper_iteration(fk, n: int, resampler, scales: dict, filter_spec):
    """``attempt(rng_key, state, obs, t)`` of pf-paper; the state's carry is ``(likelihood
    exponent of every attempt slot (1, or < 1 after a collapse), ())``; ``converged`` is False
    when Alg. 1 hit ``filter.max_iterations``.  No mixing check (:mod:`.mixing`): Alg. 1
    re-weighs the same reading on purpose, so its cloud is not a set of posterior draws and the
    check's yardstick (the accuracy of independent draws) does not apply; on a precise sensor
    its failure shows as weight collapse.

    Each iteration costs one likelihood evaluation of the population plus O(N) work: the
    weights are normalised once and their ESS and the convergence test's moments read off
    the same array; the diagnostics of the first weighing are computed once, outside the loop.
    """
    sites = fk.sites
    fs = filter_spec
    jit_sd = jnp.asarray([scales[s] for s in sites])
    log_n = math.log(n)

    def attempt(key, st, obs, t):
        ll0 = log_potentials(fk, st.particles, obs, t)
        weight_collapse, beta, ll0 = collapse_exponent(st.log_weights, ll0)

        def converged_test(m_new, m_old, sd, ess):
            se = sd / jnp.sqrt(ess)
            return jnp.all(jnp.abs(m_new - m_old) <= fs.convergence_tol * jit_sd + 2.0 * se)

        def iterate(k, particles, w):
            k_res, k_jit = jax.random.split(jax.random.fold_in(key, k))
            idx = resampler(k_res, w, n)
            res = {s: particles[s][idx] for s in sites}
            return jitter(k_jit, res, scales, sites), idx

        mean_prev, _ = site_moments(st.particles, jnp.exp(st.log_weights), sites)
        lw, w, ess_first, log_z = weigh_uniform(ll0, beta, n)
        w_max = jnp.max(w)
        mean_k, sd_k = site_moments(st.particles, w, sites)
        conv = converged_test(mean_k, mean_prev, sd_k, ess_first)
        particles, idx = iterate(0, st.particles, w)

        def cond(c):
            k, _, _, _, conv = c
            # a collapsed (tempered) measurement is applied once: repeating it would drag the
            # cloud towards a reading no particle explains
            return (k < fs.max_iterations) & ~conv & ~weight_collapse

        def body(c):
            k, particles, m_old, anc, _ = c
            # log_potentials is never NaN (-inf where the model gives no number)
            _, w, ess, _ = weigh_uniform(log_potentials(fk, particles, obs, t), beta, n)
            m_new, sd = site_moments(particles, w, sites)
            conv = converged_test(m_new, m_old, sd, ess)
            particles, idx = iterate(k, particles, w)
            return k + 1, particles, m_new, anc[idx], conv

        k, particles, _, anc, conv = jax.lax.while_loop(
            cond, body, (jnp.ones((), jnp.int32), particles, mean_k, idx, conv))
        n_anc = distinct_ancestors(anc, n)
        collapsed = weight_collapse | degenerate(ess_first, n_anc, n)
        exponents, rest = st.carry
        info = blank_info(
            log_evidence_increment=log_z, ess_before_resampling=ess_first,
            distinct_ancestors=n_anc, max_weight=w_max, steps=k,
            unexplained=weight_collapse, collapsed=collapsed, converged=conv,
            extra=dict(ess_after=jnp.asarray(float(n)), resampled=jnp.ones((), bool), temper=beta,
                       max_log_lik=jnp.max(ll0), ancestors=anc),
        )
        st = st._replace(particles=particles, log_weights=jnp.full((n,), -log_n),
                         log_evidence=st.log_evidence + log_z, collapsed=collapsed,
                         carry=(exponents.at[t].set(beta), rest))
        return st, info

    return attempt
