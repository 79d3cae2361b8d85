"""Sequential adaptive tempered SMC (BlackJAX) over the joint NumPyro model.

One update assimilates the newest attempt ``t``: the population that represented
``P(O | T_1:t-1)`` is the starting population, and only attempt ``t``'s likelihood is tempered in,
``pi_l(O) ~ P(O | T_1:t-1) P(T_t | O)^l`` for ``0 = l_0 < l_1 < ... < l_K = 1`` with each
``l_k`` chosen so the ESS stays at ``scenario.smc.target_ess`` (``blackjax.adaptive_tempered_smc``
kernel).  So the cost of an update depends on how informative the new attempt is, not on how
many attempts came before.  The split is read off the NumPyro model through the masks of
:class:`models.Observations`: "prior" = ``log_joint(O, obs.upto(t))`` (prior x attempts before
``t``), "likelihood" = attempt ``t``'s terms only (both read off one trace of the model, see
``SMCEngine._slot_log_density``; they equal ``log_joint(O, obs.upto(t))`` and
``log_joint(O, obs.upto(t+1)) - log_joint(O, obs.upto(t))``).

Inner move: random-walk Metropolis with a proposal covariance ``scale^2 * Cov(particles)``,
gradient-free (the contact model has kinks at corners); ``scale`` adapts after every tempering
step, ``scale *= exp(acc - target_acceptance)``.  ``kernel="hmc"`` uses BlackJAX HMC with the
particle variance as inverse mass matrix and an adapted step size instead.

The whole update is one jitted function (``lax.while_loop`` over tempering steps) with the
measurements as arguments: a new attempt never recompiles it, and it can run under ``vmap``.
Latent sites are moved in unconstrained space (``numpyro`` ``biject_to`` of each site's support).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import blackjax
import blackjax.smc.adaptive_tempered as adaptive_tempered
import blackjax.smc.resampling as bj_resampling
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp
from numpyro import handlers
from numpyro.distributions.transforms import biject_to

from probgrasp.inference.belief import Belief, ess_from_log_weights, normalise_log_weights
from probgrasp.inference.particle_filter import LOG_LIK_FLOOR, attempt_slice, prior_log_density_fn
from probgrasp.models.grasp_model import ATTEMPT_PLATES, GraspModel, latent_sites, log_likelihood_fn
from probgrasp.models.observations import Observations, validate_buffer
from probgrasp.models.scenario import Scenario

__all__ = ["SMCEngine", "SMCState", "SMCInfo", "MAX_TEMPERING_STEPS"]

MAX_TEMPERING_STEPS = 64  # buffer size of the recorded schedule; reaching it is reported


class SMCState(NamedTuple):
    """Population after the attempts seen so far (positions unconstrained, ``(N, D)``)."""

    position: jax.Array  # (N, D)
    log_weights: jax.Array  # (N,) normalised
    log_evidence: jax.Array  # () running log p(T_1:t)
    scale: jax.Array  # () adapted proposal scale (rmh) / step size (hmc)
    seen: jax.Array  # () int: attempts assimilated
    collapsed: jax.Array  # () bool: the last update saw weight collapse or did not converge


class SMCInfo(NamedTuple):
    """Diagnostics of the last assimilated attempt (fixed-size buffers + count)."""

    schedule: jax.Array  # (K,) tempering parameters l_1..l_n, padded with 1
    acceptance: jax.Array  # (K,) mean acceptance of the moves at each step (NaN-free, 0 pad)
    ess: jax.Array  # (K,) ESS fraction after each reweighting (0 pad)
    n_steps: jax.Array  # () tempering steps used
    log_evidence_increment: jax.Array  # () log p(T_t | T_1:t-1)
    ess_final: jax.Array  # () ESS (particles) of the final population
    not_converged: jax.Array  # () bool: the schedule buffer ran out before l = 1
    collapsed: jax.Array  # () bool: a step kept < 10% of the target ESS, or the reading was unexplained


class SMCEngine:
    """Sequential adaptive tempered SMC as an :class:`inference.belief.Engine` (jittable)."""

    name = "smc"
    jittable = True
    has_evidence = True

    def __init__(self, model: GraspModel, scenario: Scenario, kernel: str | None = None,
                 n_particles: int | None = None, mcmc_steps: int | None = None):
        kernel = kernel or scenario.smc.kernel
        if kernel not in ("rmh", "hmc"):
            raise ValueError(f"smc.kernel: must be 'rmh' or 'hmc', got {kernel!r}")
        self.model, self.scenario, self.kernel = model, scenario, kernel
        self.n_particles = int(n_particles or scenario.smc.n_particles)
        self.mcmc_steps = int(mcmc_steps or scenario.smc.mcmc_steps)
        self.sites = latent_sites(model, scenario)
        tr = handlers.trace(handlers.seed(model.object_prior, 0)).get_trace(scenario)
        self._transforms = {s: biject_to(tr[s]["fn"].support) for s in self.sites}
        self._log_lik = log_likelihood_fn(model, scenario)
        self._log_prior = prior_log_density_fn(model, scenario)
        self.target_acceptance = scenario.smc.target_acceptance if kernel == "rmh" else max(
            scenario.smc.target_acceptance, 0.65)  # HMC's usual optimum is higher than RWM's
        self._update_jit = jax.jit(self._update)

    def update(self, rng_key, state, obs: Observations):
        """Assimilate the new attempt(s) of ``obs`` (jitted; a concrete buffer is validated)."""
        validate_buffer(obs)
        return self._update_jit(rng_key, state, obs)

    # -- parameterisation ------------------------------------------------------------
    def constrain(self, z):
        """Unconstrained ``(..., D)`` -> site dict and ``log |det J|``."""
        params, ljac = {}, 0.0
        for i, s in enumerate(self.sites):
            t = self._transforms[s]
            params[s] = t(z[..., i])
            ljac = ljac + t.log_abs_det_jacobian(z[..., i], params[s])
        return params, ljac

    def unconstrain(self, params):
        return jnp.stack([self._transforms[s].inv(params[s]) for s in self.sites], -1)

    def _slot_log_density(self, params, obs):
        """``(log prior, (A,) log-likelihood per attempt slot)`` from one trace of the joint model.

        Same numbers as ``log_joint`` with the masks of :class:`Observations` (masked sites give
        0), but every term is computed once: the prior/likelihood split of the tempering needs
        both pieces at every move.
        """
        from probgrasp.models.grasp_model import joint_model

        cap = obs.capacity
        seeded = handlers.substitute(handlers.seed(joint_model, 0), data=params)
        tr = handlers.trace(seeded).get_trace(self.model, self.scenario, obs)
        prior = jnp.zeros(())
        ll = jnp.zeros((cap,))
        for site in tr.values():
            if site["type"] != "sample":
                continue
            lp = site["fn"].log_prob(site["value"])
            # by name: the finger plate has size 2 too, and capacity 2 is a valid loop cap
            frames = [f for f in site["cond_indep_stack"] if f.name in ATTEMPT_PLATES]
            if not site["is_observed"] or not frames:
                prior = prior + jnp.sum(lp)
                continue
            dim = frames[0].dim  # negative: the attempt plate's batch dimension
            lp = jnp.moveaxis(lp, dim, 0) if jnp.ndim(lp) >= -dim else jnp.broadcast_to(lp, (cap,))
            ll = ll + jnp.sum(lp.reshape(cap, -1), -1)
        return prior, ll

    # -- Engine protocol ---------------------------------------------------------------
    def init(self, rng_key) -> SMCState:
        """``N`` exact prior draws, equal weights."""
        from numpyro.infer import Predictive

        draws = Predictive(self.model.object_prior, num_samples=self.n_particles)(
            rng_key, self.scenario)
        z = self.unconstrain({s: draws[s] for s in self.sites}).astype(jnp.float32)
        n = self.n_particles
        d = len(self.sites)
        scale = 2.38 / math.sqrt(d) if self.kernel == "rmh" else 0.5
        return SMCState(z, jnp.full((n,), -math.log(n), jnp.float32), jnp.zeros(()),
                        jnp.asarray(scale, jnp.float32), jnp.zeros((), jnp.int32),
                        jnp.asarray(False))

    def _update(self, rng_key, state: SMCState, obs: Observations):
        """Assimilate attempts ``state.seen .. obs.count - 1`` one at a time (usually one)."""
        count = obs.count.astype(jnp.int32)

        def cond(carry):
            return carry[0].seen < count

        def body(carry):
            st, _ = carry
            return self._assimilate(jax.random.fold_in(rng_key, st.seen), st, obs)

        info0 = self._empty_info(state)
        return jax.lax.while_loop(cond, body, (state, info0))

    def _empty_info(self, state):
        k = MAX_TEMPERING_STEPS
        return SMCInfo(jnp.ones(k), jnp.zeros(k), jnp.zeros(k), jnp.zeros((), jnp.int32),
                       jnp.zeros(()), ess_from_log_weights(state.log_weights), jnp.asarray(False),
                       jnp.asarray(False))

    def _assimilate(self, rng_key, state: SMCState, obs: Observations):
        t = state.seen
        if self.kernel == "rmh":
            # gradient-free moves: the earlier attempts one slot at a time in a loop of t trips,
            # so the density costs t + 1 contact evaluations instead of a trace of the whole
            # fixed-capacity buffer (7 at capacity 6) -- the first attempt needs none
            def logprior_fn(z):
                params, ljac = self.constrain(z)
                ll = jax.lax.fori_loop(
                    0, t, lambda s, acc: acc + self._log_lik(params, attempt_slice(obs, s)), jnp.zeros(()))
                return self._log_prior(params) + ljac + ll
        else:  # HMC differentiates the density: a fixed-length masked trace (no while loop)
            upto_new = obs.upto(t + 1)
            slots = jnp.arange(obs.capacity)

            def logprior_fn(z):
                params, ljac = self.constrain(z)
                prior, ll = self._slot_log_density(params, upto_new)
                return prior + ljac + jnp.sum(jnp.where(slots < t, ll, 0.0))

        # attempt t alone: a one-slot history, so the tempered term evaluates one contact
        obs_t = attempt_slice(obs, t)

        def loglik_fn(z):
            ll = self._log_lik(self.constrain(z)[0], obs_t)
            return jnp.where(jnp.isnan(ll), -jnp.inf, ll)

        n, k_max = self.n_particles, MAX_TEMPERING_STEPS
        target = self.target_acceptance
        if self.kernel == "rmh":
            additive = blackjax.mcmc.random_walk.build_additive_step()

            def step_fn(key, mstate, logdensity_fn, chol):
                return additive(key, mstate, logdensity_fn,
                                lambda k, x: chol @ jax.random.normal(k, x.shape, x.dtype))

            init_fn = blackjax.mcmc.random_walk.init
        else:
            hmc = blackjax.mcmc.hmc.build_kernel()

            def step_fn(key, mstate, logdensity_fn, step_size, inverse_mass_matrix):
                return hmc(key, mstate, logdensity_fn, step_size, inverse_mass_matrix, 5)

            init_fn = blackjax.mcmc.hmc.init

        kernel = adaptive_tempered.build_kernel(
            logprior_fn, loglik_fn, step_fn, init_fn, bj_resampling.systematic,
            self.scenario.smc.target_ess)

        def mcmc_params(tstate, scale):
            w = tstate.weights
            x = tstate.particles
            mu = w @ x
            cov = (x - mu).T @ ((x - mu) * w[:, None])
            var = jnp.diag(cov)
            cov = cov + 1e-6 * jnp.diag(jnp.maximum(var, 1e-12)) + 1e-12 * jnp.eye(x.shape[1])
            if self.kernel == "rmh":
                return {"chol": (scale * jnp.linalg.cholesky(cov))[None]}
            return {"step_size": scale[None], "inverse_mass_matrix": var[None]}

        def cond(c):
            tstate, _, _, _, k, *_ = c
            return (tstate.tempering_param < 1.0) & (k < k_max)

        def body(c):
            tstate, scale, logz, info, k, collapsed = c
            key = jax.random.fold_in(rng_key, k)
            new, sinfo = kernel(key, tstate, self.mcmc_steps, mcmc_params(tstate, scale))
            acc = jnp.mean(sinfo.update_info.acceptance_rate)
            acc = jnp.where(jnp.isfinite(acc), acc, 0.0)
            ess = 1.0 / jnp.sum(jnp.square(new.weights)) / n
            scale = jnp.clip(scale * jnp.exp(acc - target), 1e-4, 10.0)
            info = info._replace(
                schedule=info.schedule.at[k].set(new.tempering_param),
                acceptance=info.acceptance.at[k].set(acc),
                ess=info.ess.at[k].set(ess),
            )
            collapsed = collapsed | (ess < 0.1 * self.scenario.smc.target_ess)
            inc = jnp.where(jnp.isfinite(sinfo.log_likelihood_increment),
                            sinfo.log_likelihood_increment, -jnp.inf)
            return new, scale, logz + inc, info, k + 1, collapsed

        # Collapse check, with the particle filter's rule: the new reading is unexplained when
        # its best log-likelihood over the starting population is below LOG_LIK_FLOOR (it is
        # still tempered in, and reported); with no finite log-likelihood at all (a NaN reading)
        # the attempt is skipped and reported, so NaN never reaches the weights.
        ll0 = jax.vmap(loglik_fn)(state.position)
        best = jnp.max(jnp.where(jnp.isfinite(ll0), ll0, -jnp.inf))
        unexplained = ~(best > LOG_LIK_FLOOR)

        def run():
            weights = jnp.exp(normalise_log_weights(state.log_weights))
            t0 = adaptive_tempered.init(state.position)._replace(weights=weights)
            # the carried population may be weighted; the first kernel step resamples it
            info0 = self._empty_info(state)
            tstate, scale, logz, info, k, collapsed = jax.lax.while_loop(
                cond, body, (t0, state.scale, jnp.zeros(()), info0, jnp.zeros((), jnp.int32),
                             jnp.asarray(False)))
            # The buffer ran out before l = 1: finish with one importance step to l = 1 (reported).
            not_conv = tstate.tempering_param < 1.0
            rest = (1.0 - tstate.tempering_param) * jax.vmap(loglik_fn)(tstate.particles)
            lw_rest = jnp.where(not_conv, rest, 0.0)
            lw = jnp.log(tstate.weights) + lw_rest
            inc_rest = logsumexp(lw)
            lw = normalise_log_weights(lw)
            logz = logz + jnp.where(not_conv, inc_rest, 0.0)
            logz = jnp.where(jnp.isfinite(logz), logz, -1e30)
            info = info._replace(
                n_steps=k, log_evidence_increment=logz, ess_final=ess_from_log_weights(lw),
                not_converged=not_conv, collapsed=collapsed,
            )
            collapsed = collapsed | unexplained
            info = info._replace(collapsed=collapsed)
            new_state = SMCState(tstate.particles, lw, state.log_evidence + logz, scale, t + 1,
                                 collapsed | not_conv)
            return new_state, info

        def skip():
            info = self._empty_info(state)._replace(collapsed=jnp.asarray(True))
            return state._replace(seen=t + 1, collapsed=jnp.asarray(True)), info

        return jax.lax.cond(jnp.isfinite(best), run, skip)

    def belief(self, state: SMCState) -> Belief:
        params, _ = self.constrain(state.position)
        return Belief.from_weighted(params, state.log_weights, state.log_evidence,
                                    collapsed=state.collapsed)

    def sample_stats(self, state: SMCState, info: SMCInfo) -> dict:
        k = int(info.n_steps)
        return {
            "tempering": (("chain", "step"), np.asarray(info.schedule)[None, :k]),
            "acceptance_rate": (("chain", "step"), np.asarray(info.acceptance)[None, :k]),
            "ess_step": (("chain", "step"), np.asarray(info.ess)[None, :k]),
            "n_steps": (("chain",), np.asarray([k])),
            "ess": (("chain",), np.asarray([float(info.ess_final)])),
            "log_evidence": (("chain",), np.asarray([float(state.log_evidence)])),
            "not_converged": (("chain",), np.asarray([bool(info.not_converged)])),
        }
