"""The pf-bayes step: weigh once by attempt ``t``, resample when the ESS is low, move.

Weigh by the newest attempt's log-likelihood increment (tempered after a collapse, see
:mod:`.weigh`), resample when ``ESS < filter.ess_threshold * N``, then
``filter.rejuvenation_steps`` random-walk Metropolis moves (:mod:`.move`) targeting the prior x
every likelihood so far, each with its exponent (statistically correct resample-move SMC).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from probgrasp.inference.belief import ess_from_log_weights
from probgrasp.inference.contract import blank_info, distinct_count
from probgrasp.inference.steps.mixing import mixing_check
from probgrasp.inference.steps.move import rwmh, stack, unstack
from probgrasp.inference.steps.resample import distinct_after_moves, resample
from probgrasp.inference.steps.weigh import (
    apply_increment,
    collapse_exponent,
    collapsed_flag,
    log_potentials,
    max_weight,
)

__all__ = ["build_resample_move"]


def build_resample_move(fk, n: int, resampler, scales: dict, filter_spec):
    """``attempt(rng_key, state, obs, t)`` of pf-bayes; the state's carry is ``(likelihood
    exponent of every attempt slot, :class:`.mixing.Lineage`)``; an update whose moves did not
    mix (:func:`.mixing.mixing_check`) reports ``converged = False``."""
    sites = fk.sites
    steps = filter_spec.rejuvenation_steps

    def attempt(key, st, obs, t):
        k_res, k_mh = jax.random.split(key)
        ll = log_potentials(fk, st.particles, obs, t)
        weight_collapse, beta, ll = collapse_exponent(st.log_weights, ll)
        lw, log_z = apply_increment(st.log_weights, ll, beta)
        exponents, lineage = st.carry
        exponents = exponents.at[t].set(beta)
        ess_before = ess_from_log_weights(lw)
        w_max = max_weight(lw)
        do_res = ess_before < filter_spec.ess_threshold * n
        res_parts, idx = resample(resampler, k_res, st.particles, lw)
        particles = jax.tree.map(lambda a, b: jnp.where(do_res, a, b), res_parts, st.particles)
        lw = jnp.where(do_res, jnp.full((n,), -math.log(n)), lw)
        idx = jnp.where(do_res, idx, jnp.arange(n, dtype=jnp.int32))
        acc = jnp.zeros(())
        moved = jnp.zeros((n,), bool)
        if steps > 0:
            obs_t = obs.upto(t + 1)

            def target(x):
                return fk.tempered_log_joint(unstack(x, sites), obs_t, exponents)

            x = stack(particles, sites)
            logp = jax.vmap(target)(x)
            floor = jnp.asarray([1e-3 * scales[s] for s in sites])
            x, _, acc, moved = rwmh(k_mh, x, lw, logp, target, steps, floor)
            particles = unstack(x, sites)
        collapsed = collapsed_flag(weight_collapse, ess_before, idx, n)
        lineage, mixing_ess, lost = mixing_check(lineage, idx, stack(particles, sites), jnp.exp(lw), n,
                                                   collapsed)
        info = blank_info(
            log_evidence_increment=log_z, ess_before_resampling=ess_before,
            distinct_ancestors=distinct_count(idx, n),
            distinct_particles=distinct_after_moves(idx, moved, n), max_weight=w_max,
            acceptance=acc, steps=jnp.asarray(steps, jnp.int32), unexplained=weight_collapse,
            collapsed=collapsed,
            converged=~lost,
            extra=dict(ess_after=ess_from_log_weights(lw), resampled=do_res, temper=beta,
                       max_log_lik=jnp.max(ll), ancestors=idx, mixing_ess=mixing_ess),
        )
        st = st._replace(particles=particles, log_weights=lw, log_evidence=st.log_evidence + log_z,
                         collapsed=collapsed, carry=(exponents, lineage))
        return st, info

    return attempt
