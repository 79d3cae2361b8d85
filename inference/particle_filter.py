"""Hand-written particle filter over the NumPyro grasp model (paper Alg. 1, lines 7-12).

Both modes are steps of the shared sequential Monte Carlo skeleton
(:mod:`probgrasp.inference.sequential`): this file holds only what makes them different, the
``attempt`` step of each mode.

The filter weighs particles with the log-density of the *same* NumPyro model every engine uses
(vmapped over particles): the log-likelihood of attempt ``t`` is
``log_joint(params, obs_t) - log_joint(params, obs_t with no attempt)`` on a one-slot slice of
the history, i.e. ``log P(T_t | G_t, O)`` (plus an observed outcome ``S_t`` where recorded),
computed as the log-density of ``models.likelihood_model`` alone (``models.log_likelihood_fn``:
the same number without evaluating the prior twice).
Particles are a dict ``site -> (N,)`` over every latent site of ``model.object_prior``; the
initial set is drawn from that prior with ``numpyro.infer.Predictive`` (Alg. 1 line 1).

Two modes
---------
``"paper"`` (faithful to Alg. 1)
    For the newest attempt repeat: weigh ``w ∝ p(d|d*)`` (line 9), resample (line 10), jitter
    with ``N(0, sigma_1^2)`` (line 11), until converged (line 7) or ``filter.max_iterations``.
    *Convergence* (our definition; the paper gives none): the weighted particle mean of every
    site moves between successive iterations by less than
    ``filter.convergence_tol * jitter_sd + 2 * mc_se``, where ``mc_se = sd / sqrt(ESS)`` is the
    Monte-Carlo standard error of that mean.  The second term is the noise floor of a finite
    cloud: without it an unobservable axis (``x0``, sd 0.3) would never move by less than
    ``0.1 * 0.02`` at N = 2000 and the loop would always hit the cap.  Repeated weighing with
    the same measurement sharpens the cloud beyond the Bayesian posterior (the likelihood is
    applied once per iteration); this is the paper's algorithm, not a Bayes filter.
``"bayes"`` (statistically correct resample-move SMC)
    Weigh once by the newest attempt's log-likelihood increment, resample when
    ``ESS < filter.ess_threshold * N``, then ``filter.rejuvenation_steps`` random-walk
    Metropolis moves targeting ``log_joint(params, obs)`` (prior x every likelihood so far).
    The proposal covariance is the weighted particle covariance scaled by ``2.38^2 / d``.

Jitter scales: ``filter.sigma_1`` for the pose sites ``x0, y0, theta0``; for any other latent
site (``length``, ``width`` of the unknown-size model) ``0.1 x`` its prior sd, estimated once
from 4096 prior draws when the engine is built.

Weight collapse
---------------
A measurement *collapses* the weights when every particle gives it (numerically) zero
likelihood: the log-sum-exp of the incremental weights is not finite, or the largest
log-likelihood increment is below :data:`LOG_LIK_FLOOR` (``-100`` nats: every particle is more
than ~10 noise sd away on both fingers).  Recovery: the new likelihood is tempered, ``l ->
beta * l`` with the largest ``beta`` in ``(0, 1]`` that keeps the ESS at least
:data:`COLLAPSE_ESS_FRACTION` of its value before the update (bisection); when no particle has
a finite likelihood the measurement is ignored (``beta = 0``).  In paper mode a collapsed
measurement is applied once (one weigh-resample-jitter pass, no repetition until convergence).
The exponent is kept in the state and the Bayes-mode MCMC target uses the same tempered
likelihood, so weights and moves stay consistent.  ``collapsed`` is set in state and info;
weights are never NaN.  The reported ``collapsed`` flag (state, belief, info) is the engine
contract's rule (:mod:`probgrasp.inference.contract`): this weight collapse, or an ESS before
resampling or a number of distinct ancestors below ``max(1 % of N, 20)``.

Diagnostics (``EngineInfo``): ``ess_before_resampling`` is the Kish ESS of the first weighing by
the new attempt (before any resampling); ``distinct_ancestors`` counts the particles of the
population before the update that have descendants after it, through every resampling of the
update (paper mode resamples once per Alg. 1 iteration, so the genealogy is composed);
``distinct_particles`` (Bayes mode) the distinct particle values after the Metropolis moves.
Paper mode jitters every particle with continuous noise, so its particles are distinct by
construction and it does not record ``distinct_particles``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp
from numpyro.infer import Predictive

from probgrasp.inference.belief import ess_from_log_weights, normalise_log_weights
from probgrasp.inference.contract import blank_info, degenerate, distinct_count
from probgrasp.inference.resampling import get_resampler
from probgrasp.inference.sequential import (
    LOG_LIK_FLOOR,
    ParticleState,
    SequentialEngine,
    attempt_slice,
    max_weight,
    prior_log_density_fn,
    resample,
    unexplained,
    weighted_moments,
)
from probgrasp.models import latent_sites

__all__ = [
    "ParticleFilterEngine",
    "LOG_LIK_FLOOR",
    "COLLAPSE_ESS_FRACTION",
    "POSE_SITES",
    "jitter_scales",
    "attempt_log_likelihood",
    "prior_log_density_fn",
]

POSE_SITES = ("x0", "y0", "theta0")
COLLAPSE_ESS_FRACTION = 0.5
_BISECTION_STEPS = 30


# --- model evaluation ------------------------------------------------------------------------


def _empty_like(obs1):
    return obs1._replace(mask=jnp.zeros_like(obs1.mask), outcome_mask=jnp.zeros_like(obs1.outcome_mask))


def attempt_log_likelihood(log_joint, params, obs, t, log_prior=None):
    """``log P(T_t, S_t | G_t, O=params)`` of attempt ``t`` from the model's log-joint.

    ``log_joint(params, obs_t) - log_prior(params)``; ``log_prior`` defaults to the log-joint
    of an empty history (the same number).  ``-inf`` (never NaN) where the particle lies
    outside the prior's support or the model gives no finite density.  (A test oracle for the
    engines' faster likelihood-only path.)
    """
    obs1 = attempt_slice(obs, t)
    lp1 = log_joint(params, obs1)
    lp0 = log_joint(params, _empty_like(obs1)) if log_prior is None else log_prior(params)
    ll = jnp.where(jnp.isfinite(lp0), lp1 - lp0, -jnp.inf)
    return jnp.where(jnp.isnan(ll), -jnp.inf, ll)


def _tempered_target(log_lik, log_prior, params, obs, exponents):
    """``log prior + sum_t beta_t log P(T_t|G_t,O)`` over recorded attempts.

    With every ``beta_t = 1`` this is ``log_joint(params, obs)`` (the attempts are
    conditionally independent given ``O``); a collapsed attempt enters with its tempered
    exponent.
    """
    cap = obs.capacity
    lp_prior = log_prior(params)
    lls = jax.vmap(lambda t: log_lik(params, attempt_slice(obs, t)))(jnp.arange(cap))
    beta = jnp.where(obs.mask, exponents, 0.0)
    terms = jnp.where(beta > 0, beta * lls, 0.0)
    out = lp_prior + jnp.sum(terms)
    return jnp.where(jnp.isnan(out), -jnp.inf, out)


def jitter_scales(model, scenario, sites=None) -> dict:
    """Per-site jitter sd: ``filter.sigma_1`` for poses, ``0.1 x`` prior sd for other sites."""
    sites = sites or latent_sites(model, scenario)
    out = {}
    others = [s for s in sites if s not in POSE_SITES]
    if others:
        draws = Predictive(model.object_prior, num_samples=4096)(jax.random.key(12345), scenario)
        prior_sd = {s: float(np.std(np.asarray(draws[s]))) for s in others}
    for s in sites:
        if s in POSE_SITES:
            out[s] = float(scenario.filter.sigma_1[POSE_SITES.index(s)])
        else:
            out[s] = 0.1 * prior_sd[s]
    return out


# --- pieces --------------------------------------------------------------------------------


def _stack(params, sites):
    return jnp.stack([params[s] for s in sites], -1)


def _unstack(x, sites):
    return {s: x[..., i] for i, s in enumerate(sites)}


def _collapse_exponent(log_weights, ll):
    """Detect weight collapse for increment ``ll`` and pick the tempering exponent.

    Returns ``(collapsed, beta, ll_clean)``; see the module docstring.
    """
    ll = jnp.where(jnp.isnan(ll), -jnp.inf, ll)
    finite = jnp.isfinite(ll)
    total = logsumexp(log_weights + ll)
    collapsed = ~jnp.isfinite(total) | unexplained(ll)
    ll_safe = jnp.where(finite, ll, -jnp.inf)
    ess0 = ess_from_log_weights(jnp.where(jnp.any(finite), jnp.where(finite, log_weights, -jnp.inf),
                                          log_weights))
    target = COLLAPSE_ESS_FRACTION * ess0

    def ess_at(beta):
        return ess_from_log_weights(log_weights + jnp.where(finite, beta * ll_safe, -jnp.inf))

    def bisect(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        ok = ess_at(mid) >= target
        return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

    def search():
        lo, _ = jax.lax.fori_loop(0, _BISECTION_STEPS, bisect, (jnp.zeros(()), jnp.ones(())))
        # the smallest positive exponent bisection can return, so a collapsed update still moves
        return jnp.maximum(lo, 2.0 ** -_BISECTION_STEPS)

    # cond: the 30 ESS evaluations are only paid when the weights collapsed (outside vmap)
    lo = jax.lax.cond(collapsed, search, lambda: jnp.ones(()))
    beta = jnp.where(collapsed, jnp.where(jnp.any(finite), lo, 0.0), 1.0)
    return collapsed, beta, ll_safe


def _apply_increment(log_weights, ll, beta):
    """Tempered incremental weighing; returns ``(new log weights, log-evidence increment)``."""
    inc = jnp.where(jnp.isfinite(ll), beta * ll, jnp.where(beta > 0, -jnp.inf, 0.0))
    unnorm = log_weights + inc
    log_z = logsumexp(unnorm)
    log_z = jnp.where(jnp.isfinite(log_z), log_z, 0.0)
    return normalise_log_weights(unnorm), log_z


def _jitter(rng_key, particles, scales, sites):
    keys = jax.random.split(rng_key, len(sites))
    return {
        s: particles[s] + scales[s] * jax.random.normal(k, particles[s].shape, particles[s].dtype)
        for s, k in zip(sites, keys, strict=True)
    }


_RWMH_SCALES = (1.0, 1.0 / 3.0, 0.1)


def _rwmh(rng_key, x, log_weights, logp, target_fn, n_steps, floor_sd):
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
    mean = jnp.sum(w[:, None] * x, 0)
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
        scale = jnp.asarray(_RWMH_SCALES, x.dtype)[jax.random.randint(k_scale, (n,), 0, 3)]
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


# --- the engine ------------------------------------------------------------------------------


class ParticleFilterEngine(SequentialEngine):
    """Particle filter engine (engine contract), paper (Alg. 1) or Bayes mode.

    Parameters
    ----------
    model : GraspModel
    scenario : Scenario
    mode : {"paper", "bayes"}
    n_particles : int, optional
        Default ``scenario.filter.n_particles``.
    resampler : str or callable, optional
        Name in :data:`probgrasp.inference.resampling.RESAMPLERS` or a function
        ``(rng_key, weights, num_samples) -> indices``; default ``scenario.filter.resampler``.

    The engine-specific carry of the state is the likelihood exponent of every attempt slot
    (``(A,)``: 1, or < 1 after a collapse).  ``EngineInfo.extra``: ``ess_after`` (ESS at the end
    of the update), ``resampled``, ``temper`` (the newest likelihood's exponent),
    ``max_log_lik`` (best log-likelihood increment over particles), ``ancestors`` (``(N,)``
    ancestor in the population before the update of every particle after it).
    """

    extra_dims = {"ess_after": (), "resampled": (), "temper": (), "max_log_lik": (),
                  "ancestors": ("particle",)}

    def __init__(self, model, scenario, mode: str = "paper", n_particles: int | None = None,
                 resampler=None):
        if mode not in ("paper", "bayes"):
            raise ValueError(f"mode: must be 'paper' or 'bayes', got {mode!r}")
        n = scenario.filter.n_particles if n_particles is None else n_particles
        if not (isinstance(n, int | np.integer) and n >= 2):
            raise ValueError(f"n_particles: must be an integer >= 2, got {n!r}")
        super().__init__(model, scenario, int(n))
        self.mode = mode
        self.resampler = get_resampler(scenario.filter.resampler if resampler is None else resampler)
        self.name = f"pf-{mode}"
        self.has_evidence = mode == "bayes"  # paper mode re-weighs: no evidence estimate
        common = {"ess_before_resampling", "distinct_ancestors", "max_weight", "steps", "collapsed",
                  "converged"}
        self.records = frozenset(common | ({"log_evidence_increment", "acceptance", "distinct_particles"}
                                           if mode == "bayes" else set()))
        self.scales = jitter_scales(model, scenario, self.sites)
        self._capacity = scenario.loop.max_attempts

    def __repr__(self):
        return f"ParticleFilterEngine({self.model.name!r}, mode={self.mode!r}, n={self.n_particles})"

    # -- skeleton hooks ------------------------------------------------------------------
    def init_carry(self):
        return jnp.ones((self._capacity,))  # likelihood exponent per attempt slot

    def prepare(self, state, obs):
        return state._replace(carry=_fit_exponents(state.carry, obs.capacity))

    def finish(self, state):
        return state._replace(carry=_fit_exponents(state.carry, self._capacity))

    def blank_info(self, state):
        n = self.n_particles
        return blank_info(
            ess_before_resampling=ess_from_log_weights(state.log_weights),
            distinct_ancestors=jnp.asarray(float(n)), max_weight=max_weight(state.log_weights),
            acceptance=jnp.asarray(jnp.nan if self.mode == "paper" else 0.0),
            distinct_particles=jnp.asarray(jnp.nan if self.mode == "paper" else float(n)),
            extra=dict(ess_after=ess_from_log_weights(state.log_weights), resampled=jnp.zeros((), bool),
                       temper=jnp.ones(()), max_log_lik=jnp.zeros(()),
                       ancestors=jnp.arange(n, dtype=jnp.int32)),
        )

    def attempt(self, rng_key, state, obs, t):
        if self.mode == "paper":
            return self._paper_attempt(rng_key, state, obs, t)
        return self._bayes_attempt(rng_key, state, obs, t)

    # -- the two steps -------------------------------------------------------------------
    def _collapsed(self, weight_collapse, ess_before, ancestors):
        n = self.n_particles
        return weight_collapse | degenerate(ess_before, distinct_count(ancestors, n), n)

    def _bayes_attempt(self, key, st: ParticleState, obs, t):
        """Resample-move SMC step for attempt ``t`` (Bayes mode)."""
        k_res, k_mh = jax.random.split(key)
        n = self.n_particles
        ll = self.attempt_log_likelihood(st.particles, obs, t)
        weight_collapse, beta, ll = _collapse_exponent(st.log_weights, ll)
        lw, log_z = _apply_increment(st.log_weights, ll, beta)
        exponents = st.carry.at[t].set(beta)
        ess_before = ess_from_log_weights(lw)
        w_max = max_weight(lw)
        do_res = ess_before < self.scenario.filter.ess_threshold * n
        res_parts, idx = resample(self.resampler, k_res, st.particles, lw)
        particles = jax.tree.map(lambda a, b: jnp.where(do_res, a, b), res_parts, st.particles)
        lw = jnp.where(do_res, jnp.full((n,), -math.log(n)), lw)
        idx = jnp.where(do_res, idx, jnp.arange(n, dtype=jnp.int32))
        steps = self.scenario.filter.rejuvenation_steps
        acc = jnp.zeros(())
        moved = jnp.zeros((n,), bool)
        if steps > 0:
            obs_t = obs.upto(t + 1)

            def target(x):
                return _tempered_target(self._log_lik, self._log_prior, _unstack(x, self.sites), obs_t,
                                        exponents)

            x = _stack(particles, self.sites)
            logp = jax.vmap(target)(x)
            floor = jnp.asarray([1e-3 * self.scales[s] for s in self.sites])
            x, _, acc, moved = _rwmh(k_mh, x, lw, logp, target, steps, floor)
            particles = _unstack(x, self.sites)
        collapsed = self._collapsed(weight_collapse, ess_before, idx)
        info = blank_info(
            log_evidence_increment=log_z, ess_before_resampling=ess_before,
            distinct_ancestors=distinct_count(idx, n),
            distinct_particles=_distinct_after_moves(idx, moved, n), max_weight=w_max,
            acceptance=acc, steps=jnp.asarray(steps, jnp.int32), unexplained=weight_collapse,
            collapsed=collapsed,
            converged=jnp.ones((), bool),
            extra=dict(ess_after=ess_from_log_weights(lw), resampled=do_res, temper=beta,
                       max_log_lik=jnp.max(ll), ancestors=idx),
        )
        st = st._replace(particles=particles, log_weights=lw, log_evidence=st.log_evidence + log_z,
                         collapsed=collapsed, carry=exponents)
        return st, info

    def _paper_attempt(self, key, st: ParticleState, obs, t):
        """Alg. 1 lines 7-12 for attempt ``t``: weigh, resample, jitter until converged."""
        n = self.n_particles
        sites = self.sites
        fs = self.scenario.filter
        jit_sd = jnp.asarray([self.scales[s] for s in sites])
        ll0 = self.attempt_log_likelihood(st.particles, obs, t)
        weight_collapse, beta, ll0 = _collapse_exponent(st.log_weights, ll0)

        def weigh(particles, ll=None):
            ll = self.attempt_log_likelihood(particles, obs, t) if ll is None else ll
            ll = jnp.where(jnp.isnan(ll), -jnp.inf, ll)
            lw, log_z = _apply_increment(jnp.full((n,), -math.log(n)), ll, beta)
            return lw, log_z, ll

        def iterate(k, particles, lw):
            k_res, k_jit = jax.random.split(jax.random.fold_in(key, k))
            res, idx = resample(self.resampler, k_res, particles, lw)
            return _jitter(k_jit, res, self.scales, sites), idx

        mean_prev, _ = weighted_moments(_stack(st.particles, sites), st.log_weights)
        lw, log_z, _ = weigh(st.particles, ll0)
        ess_first = ess_from_log_weights(lw)
        w_max = max_weight(lw)
        mean_k, sd_k = weighted_moments(_stack(st.particles, sites), lw)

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
            m_new, sd = weighted_moments(_stack(particles, sites), lw)
            conv = converged_test(m_new, m_old, sd, lw)
            particles, idx = iterate(k, particles, lw)
            return k + 1, particles, m_new, idx, anc[idx], conv

        k, particles, _, idx, anc, conv = jax.lax.while_loop(
            cond, body, (jnp.ones((), jnp.int32), particles, mean_k, idx, idx, conv)
        )
        collapsed = self._collapsed(weight_collapse, ess_first, anc)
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


def _distinct_after_moves(ancestors, moved, n):
    """Distinct particle values after resample-move, in O(N): a particle that accepted a move
    holds a value of its own (continuous proposals), one that did not is a copy of its ancestor,
    so the count is the moved particles plus the distinct ancestors of the unmoved ones (the
    population before the update counted as distinct, as after any earlier move)."""
    unmoved_anc = jnp.where(moved, n, ancestors)  # index n: a discard slot
    hit = jnp.zeros((n + 1,), jnp.int32).at[unmoved_anc].max(1)
    return (jnp.sum(moved) + jnp.sum(hit[:n])).astype(jnp.float32)


def _fit_exponents(exponents, capacity):
    a = exponents.shape[0]
    if a == capacity:
        return exponents
    if a > capacity:
        return exponents[:capacity]
    return jnp.concatenate([exponents, jnp.ones((capacity - a,), exponents.dtype)])
