"""The smc step: adaptive tempering of attempt ``t``'s likelihood into the population.

``pi_l(O) ~ P(O | T_1:t-1) P(T_t | O)^l`` for ``0 = l_0 < l_1 < ... < l_K = 1``, each ``l_k``
chosen so the ESS stays at ``smc.target_ess`` (``blackjax.adaptive_tempered_smc`` kernel), with
an inner move of :mod:`.kernels` whose scale adapts after every tempering step,
``scale *= exp(acc - target_acceptance)``, made as many times as :func:`adaptive_moves` finds
the population needs.  The step is three pieces:

* :func:`screen` -- the collapse check of the new reading against the starting population;
* :func:`temper` -- the ``lax.while_loop`` over tempering steps (at most
  :data:`MAX_TEMPERING_STEPS`, the buffer of the recorded schedule);
* :func:`finish` -- one importance step to ``l = 1`` when the buffer ran out, and the info.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import blackjax.smc.adaptive_tempered as adaptive_tempered
import blackjax.smc.resampling as bj_resampling
import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp

from probgrasp.inference.belief import ess_from_log_weights, normalise_log_weights
from probgrasp.inference.contract import blank_info, degenerate, distinct_count
from probgrasp.inference.steps.mixing import mixing_check
from probgrasp.inference.steps.resample import distinct_values
from probgrasp.inference.steps.weigh import max_weight, unexplained

__all__ = ["MAX_TEMPERING_STEPS", "MAX_MOVES", "MOVE_JUMP_TARGET", "build_adaptive_tempering",
           "adaptive_moves", "screen", "temper", "finish"]

MAX_TEMPERING_STEPS = 64  # buffer size of the recorded schedule; reaching it is reported
# The moves of one tempering step: at least ``smc.mcmc_steps``, then more until the population
# has moved MOVE_JUMP_TARGET of the way an independent redraw would (mean squared jump from the
# resampled start, per coordinate in units of the population's variance, against 2 per
# coordinate for an independent draw), at most MAX_MOVES
MOVE_JUMP_TARGET = 0.5
MAX_MOVES = 10


class MoveInfo(NamedTuple):
    """What the moves of one tempering step did: per-particle acceptance of the last move kind
    (the one the adapted scale follows), the number of moves made and the standardised jump."""

    acceptance_rate: jnp.ndarray
    moves: jnp.ndarray
    jump: jnp.ndarray


def adaptive_moves(mcmc_init_fn, logposterior_fn, shared_mcmc_step_fn, n_particles, num_mcmc_steps,
                   **_):
    """A BlackJAX ``update_strategy`` (``blackjax.smc.tempered.build_kernel``) that moves the
    resampled population as a whole: ``num_mcmc_steps`` moves, then more while the mean
    standardised squared jump from the start is below ``MOVE_JUMP_TARGET`` x 2 per coordinate,
    at most :data:`MAX_MOVES`.  The moves are the kernel's own (each leaves the tempered
    target invariant); only how many are made depends on the population."""

    def update_fn(keys, particles, _unshared):
        start = jax.vmap(mcmc_init_fn, in_axes=(0, None))(particles, logposterior_fn)
        var = jnp.maximum(jnp.var(particles, 0), 1e-30)
        target = MOVE_JUMP_TARGET * 2.0 * particles.shape[-1]
        step = jax.vmap(lambda k, st: shared_mcmc_step_fn(k, st, logposterior_fn))

        def cond(c):
            _, j, _, jump = c
            return (j < num_mcmc_steps) | ((jump < target) & (j < MAX_MOVES))

        def body(c):
            states, j, _, _ = c
            states, info = step(jax.vmap(jax.random.fold_in, (0, None))(keys, j), states)
            jump = jnp.mean(jnp.sum(jnp.square(states.position - particles) / var, -1))
            return states, j + 1, info.acceptance_rate, jump

        states, moves, acc, jump = jax.lax.while_loop(
            cond, body, (start, jnp.zeros((), jnp.int32), jnp.zeros(n_particles), jnp.zeros(())))
        return states.position, MoveInfo(acc, moves, jump)

    return update_fn, n_particles


def screen(loglik_fn, position):
    """``(best, unexplained)`` of the new reading over the starting population.

    The particle filter's rule: the reading is unexplained when its best log-likelihood is
    below ``LOG_LIK_FLOOR`` (it is still tempered in, and reported); with no finite
    log-likelihood at all (a NaN reading) the caller skips the attempt, so NaN never reaches
    the weights.
    """
    ll0 = jax.vmap(loglik_fn)(position)
    best = jnp.max(jnp.where(jnp.isfinite(ll0), ll0, -jnp.inf))
    return best, unexplained(ll0)


def temper(rng_key, kernel, t0, scale0, extra0, *, n, mcmc_steps, target_acceptance,
           target_ess, parameters):
    """The tempering loop from ``t0`` (weighted) to ``l = 1`` or the step buffer's end.

    Returns ``(tstate, scale, logz, extra, k, collapsed, ess_min, ancestors)``.
    """
    k_max = MAX_TEMPERING_STEPS

    def cond(c):
        tstate, _, _, _, k, *_ = c
        return (tstate.tempering_param < 1.0) & (k < k_max)

    def body(c):
        tstate, scale, logz, extra, k, collapsed, ess_min, anc = c
        key = jax.random.fold_in(rng_key, k)
        # the resampling inside this step sees the current weights: their ESS is the one
        # "before resampling" of this step
        ess_min = jnp.minimum(ess_min, 1.0 / jnp.sum(jnp.square(tstate.weights)))
        new, sinfo = kernel(key, tstate, mcmc_steps, parameters(tstate, scale))
        acc = jnp.mean(sinfo.update_info.acceptance_rate)
        acc = jnp.where(jnp.isfinite(acc), acc, 0.0)
        moves = sinfo.update_info.moves
        ess = 1.0 / jnp.sum(jnp.square(new.weights)) / n
        scale = jnp.clip(scale * jnp.exp(acc - target_acceptance), 1e-4, 10.0)
        extra = dict(extra, tempering=extra["tempering"].at[k].set(new.tempering_param),
                     acceptance_step=extra["acceptance_step"].at[k].set(acc),
                     ess_step=extra["ess_step"].at[k].set(ess),
                     moves_step=extra["moves_step"].at[k].set(moves))
        collapsed = collapsed | (ess < 0.1 * target_ess)
        inc = jnp.where(jnp.isfinite(sinfo.log_likelihood_increment),
                        sinfo.log_likelihood_increment, -jnp.inf)
        return new, scale, logz + inc, extra, k + 1, collapsed, ess_min, anc[sinfo.ancestors]

    return jax.lax.while_loop(
        cond, body, (t0, scale0, jnp.zeros(()), extra0, jnp.zeros((), jnp.int32),
                     jnp.asarray(False), jnp.asarray(float(n), jnp.float32),
                     jnp.arange(n, dtype=jnp.int32)))


def finish(loglik_fn, out, no_explanation, n):
    """Close a tempering run: the rest of the likelihood in one importance step when the
    buffer ran out before ``l = 1`` (reported as not converged), the collapse flag and the
    info.  Returns ``(tstate, log_weights, logz, scale, collapsed, info)``."""
    k_max = MAX_TEMPERING_STEPS
    tstate, scale, logz, extra, k, collapsed, ess_min, anc = out
    not_conv = tstate.tempering_param < 1.0
    rest = (1.0 - tstate.tempering_param) * jax.vmap(loglik_fn)(tstate.particles)
    lw_rest = jnp.where(not_conv, rest, 0.0)
    lw = jnp.log(tstate.weights) + lw_rest
    inc_rest = logsumexp(lw)
    lw = normalise_log_weights(lw)
    logz = logz + jnp.where(not_conv, inc_rest, 0.0)
    logz = jnp.where(jnp.isfinite(logz), logz, -1e30)
    ess_final = ess_from_log_weights(lw)
    # the final weights are resampled too (by the next update): their ESS counts, so that a last
    # step whose ESS fell below 0.1 x target (flagged above) shows in ess_before_resampling
    ess_min = jnp.minimum(ess_min, ess_final)
    collapsed = (collapsed | no_explanation | not_conv
                 | degenerate(ess_min, distinct_count(anc, n), n))
    info = blank_info(
        log_evidence_increment=logz, ess_before_resampling=ess_min,
        distinct_ancestors=distinct_count(anc, n),
        distinct_particles=distinct_values(tstate.particles[:, 0]), max_weight=max_weight(lw),
        acceptance=jnp.sum(jnp.where(jnp.arange(k_max) < k, extra["acceptance_step"], 0.0))
        / jnp.maximum(k, 1),
        steps=k, unexplained=no_explanation, collapsed=collapsed, converged=~not_conv,
        extra=dict(extra, ess_final=ess_final),
    )
    return tstate, lw, logz, scale, collapsed, info


def build_adaptive_tempering(fk, inner, constrain, unconstrain, blank, *, n, mcmc_steps,
                             target_ess, target_acceptance):
    """``attempt(rng_key, state, obs, t, t_end=None)`` of smc: temper in attempt ``t``, or the
    attempts ``t ... t_end - 1`` in one schedule (``inner.pending_loglik`` not None).

    ``inner``: an :class:`.kernels.InnerKernel`; ``constrain(z) -> (params, log|J|)`` and
    ``unconstrain(params) -> z`` the engine's parameterisation; ``blank(state)`` the info of
    an attempt that is skipped.  The state's carry is ``(adapted scale / step size,``
    :class:`.mixing.Lineage` ``)``; an update whose moves did not mix
    (:func:`.mixing.mixing_check`) reports ``converged = False``.
    """

    def attempt(rng_key, state, obs, t, t_end=None):
        logprior_fn = inner.history_density(fk, constrain, obs, t)
        # attempt t alone (a one-slot history: the tempered term evaluates one contact), or the
        # attempts t ... t_end - 1 together (the kernel's pending_loglik)
        log_lik = (functools.partial(fk.log_g, obs=obs, t=t) if t_end is None
                   else inner.pending_loglik(fk, obs, t, t_end))

        def loglik_fn(z):
            ll = log_lik(constrain(z)[0])
            return jnp.where(jnp.isnan(ll), -jnp.inf, ll)

        kernel = adaptive_tempered.build_kernel(
            logprior_fn, loglik_fn, inner.step_fn, inner.init_fn, bj_resampling.systematic,
            target_ess, update_strategy=adaptive_moves)
        position = unconstrain(state.particles)
        best, no_explanation = screen(loglik_fn, position)
        info0 = blank(state)

        def run():
            weights = jnp.exp(normalise_log_weights(state.log_weights))
            t0 = adaptive_tempered.init(position)._replace(weights=weights)
            # the carried population may be weighted; the first kernel step resamples it
            scale0, lineage = state.carry
            out = temper(rng_key, kernel, t0, scale0, info0.extra, n=n, mcmc_steps=mcmc_steps,
                         target_acceptance=target_acceptance, target_ess=target_ess,
                         parameters=inner.parameters)
            tstate, lw, logz, scale, collapsed, info = finish(loglik_fn, out, no_explanation, n)
            # out[-1]: the genealogy of the update, composed through its tempering steps
            lineage, mixing_ess, lost = mixing_check(lineage, out[-1], tstate.particles, jnp.exp(lw), n,
                                                        collapsed)
            info = info._replace(converged=info.converged & ~lost,
                                 extra=dict(info.extra, mixing_ess=mixing_ess))
            params, _ = constrain(tstate.particles)
            new_state = state._replace(particles=params, log_weights=lw,
                                       log_evidence=state.log_evidence + logz, collapsed=collapsed,
                                       carry=(scale, lineage))
            return new_state, info

        def skip():
            info = info0._replace(collapsed=jnp.asarray(True), unexplained=jnp.asarray(True))
            return state._replace(collapsed=jnp.asarray(True)), info

        return jax.lax.cond(jnp.isfinite(best), run, skip)

    return attempt
