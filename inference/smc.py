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

The engine is the adaptive-tempering step of the shared sequential Monte Carlo skeleton
(:mod:`probgrasp.inference.sequential`), which supplies the prior draw, the loop over pending
attempts and the collapse rule.  Diagnostics (``EngineInfo``): ``ess_before_resampling`` is the
smallest Kish ESS any tempering step's resampling saw (about ``target_ess * N`` by construction;
lower when the buffer ran out and the rest of the likelihood was applied in one importance step);
``distinct_ancestors`` composes the ancestor indices of every resampling of the update;
``extra`` holds the schedule (``tempering``), the acceptance and ESS fraction per step, in buffers
of :data:`MAX_TEMPERING_STEPS` of which the first ``steps`` entries are used.
"""

from __future__ import annotations

import math

import blackjax
import blackjax.smc.adaptive_tempered as adaptive_tempered
import blackjax.smc.resampling as bj_resampling
import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp
from numpyro import handlers
from numpyro.distributions.transforms import biject_to

from probgrasp.inference.belief import ess_from_log_weights, normalise_log_weights
from probgrasp.inference.contract import blank_info, degenerate, distinct_count
from probgrasp.inference.sequential import (
    ParticleState,
    SequentialEngine,
    attempt_slice,
    distinct_values,
    max_weight,
    unexplained,
)
from probgrasp.models.grasp_model import ATTEMPT_PLATES, GraspModel
from probgrasp.models.observations import Observations
from probgrasp.models.scenario import Scenario

__all__ = ["SMCEngine", "MAX_TEMPERING_STEPS"]

MAX_TEMPERING_STEPS = 64  # buffer size of the recorded schedule; reaching it is reported


class SMCEngine(SequentialEngine):
    """Sequential adaptive tempered SMC under the engine contract (jittable).

    The engine-specific carry of the state is the adapted proposal scale (rmh) / step size (hmc).
    """

    name = "smc"
    has_evidence = True
    records = frozenset({"log_evidence_increment", "ess_before_resampling", "distinct_ancestors",
                         "distinct_particles", "max_weight", "acceptance", "steps", "collapsed",
                         "converged"})
    extra_dims = {"tempering": ("step",), "acceptance_step": ("step",), "ess_step": ("step",),
                  "ess_final": ()}

    def __init__(self, model: GraspModel, scenario: Scenario, kernel: str | None = None,
                 n_particles: int | None = None, mcmc_steps: int | None = None):
        kernel = kernel or scenario.smc.kernel
        if kernel not in ("rmh", "hmc"):
            raise ValueError(f"smc.kernel: must be 'rmh' or 'hmc', got {kernel!r}")
        super().__init__(model, scenario, int(n_particles or scenario.smc.n_particles))
        self.kernel = kernel
        self.mcmc_steps = int(mcmc_steps or scenario.smc.mcmc_steps)
        tr = handlers.trace(handlers.seed(model.object_prior, 0)).get_trace(scenario)
        self._transforms = {s: biject_to(tr[s]["fn"].support) for s in self.sites}
        self.target_acceptance = scenario.smc.target_acceptance if kernel == "rmh" else max(
            scenario.smc.target_acceptance, 0.65)  # HMC's usual optimum is higher than RWM's
        self._update = jax.jit(self._update)

    def __repr__(self):
        return f"SMCEngine({self.model.name!r}, kernel={self.kernel!r}, n={self.n_particles})"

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

    # -- skeleton hooks --------------------------------------------------------------
    def init(self, rng_key) -> ParticleState:
        """``N`` exact prior draws, equal weights (float32, as the moves run in float32)."""
        st = super().init(rng_key)
        return st._replace(particles={s: v.astype(jnp.float32) for s, v in st.particles.items()})

    def init_carry(self):
        d = len(self.sites)
        return jnp.asarray(2.38 / math.sqrt(d) if self.kernel == "rmh" else 0.5, jnp.float32)

    def blank_info(self, state):
        k = MAX_TEMPERING_STEPS
        zeros = jnp.zeros((k,), jnp.float32)
        ess = ess_from_log_weights(state.log_weights)
        return blank_info(
            ess_before_resampling=ess, distinct_ancestors=jnp.asarray(float(self.n_particles)),
            distinct_particles=jnp.asarray(float(self.n_particles)),
            max_weight=max_weight(state.log_weights), acceptance=jnp.zeros((), jnp.float32),
            # step buffers: only the first ``steps`` entries are meaningful (the contract trims)
            extra=dict(tempering=jnp.ones((k,), jnp.float32), acceptance_step=zeros, ess_step=zeros,
                       ess_final=ess),
        )

    def attempt(self, rng_key, state: ParticleState, obs: Observations, t):
        """Temper attempt ``t``'s likelihood into the population (``0 = l_0 < ... < l_K = 1``)."""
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
            tstate, scale, logz, extra, k, collapsed, ess_min, anc = c
            key = jax.random.fold_in(rng_key, k)
            # the resampling inside this step sees the current weights: their ESS is the one
            # "before resampling" of this step
            ess_min = jnp.minimum(ess_min, 1.0 / jnp.sum(jnp.square(tstate.weights)))
            new, sinfo = kernel(key, tstate, self.mcmc_steps, mcmc_params(tstate, scale))
            acc = jnp.mean(sinfo.update_info.acceptance_rate)
            acc = jnp.where(jnp.isfinite(acc), acc, 0.0)
            ess = 1.0 / jnp.sum(jnp.square(new.weights)) / n
            scale = jnp.clip(scale * jnp.exp(acc - target), 1e-4, 10.0)
            extra = dict(extra, tempering=extra["tempering"].at[k].set(new.tempering_param),
                         acceptance_step=extra["acceptance_step"].at[k].set(acc),
                         ess_step=extra["ess_step"].at[k].set(ess))
            collapsed = collapsed | (ess < 0.1 * self.scenario.smc.target_ess)
            inc = jnp.where(jnp.isfinite(sinfo.log_likelihood_increment),
                            sinfo.log_likelihood_increment, -jnp.inf)
            return new, scale, logz + inc, extra, k + 1, collapsed, ess_min, anc[sinfo.ancestors]

        # Collapse check, with the particle filter's rule: the new reading is unexplained when
        # its best log-likelihood over the starting population is below LOG_LIK_FLOOR (it is
        # still tempered in, and reported); with no finite log-likelihood at all (a NaN reading)
        # the attempt is skipped and reported, so NaN never reaches the weights.
        position = self.unconstrain(state.particles)
        ll0 = jax.vmap(loglik_fn)(position)
        best = jnp.max(jnp.where(jnp.isfinite(ll0), ll0, -jnp.inf))
        no_explanation = unexplained(ll0)
        info0 = self.blank_info(state)

        def run():
            weights = jnp.exp(normalise_log_weights(state.log_weights))
            t0 = adaptive_tempered.init(position)._replace(weights=weights)
            # the carried population may be weighted; the first kernel step resamples it
            tstate, scale, logz, extra, k, collapsed, ess_min, anc = jax.lax.while_loop(
                cond, body, (t0, state.carry, jnp.zeros(()), info0.extra, jnp.zeros((), jnp.int32),
                             jnp.asarray(False), jnp.asarray(float(n), jnp.float32),
                             jnp.arange(n, dtype=jnp.int32)))
            # The buffer ran out before l = 1: finish with one importance step to l = 1 (reported).
            not_conv = tstate.tempering_param < 1.0
            rest = (1.0 - tstate.tempering_param) * jax.vmap(loglik_fn)(tstate.particles)
            lw_rest = jnp.where(not_conv, rest, 0.0)
            lw = jnp.log(tstate.weights) + lw_rest
            inc_rest = logsumexp(lw)
            lw = normalise_log_weights(lw)
            logz = logz + jnp.where(not_conv, inc_rest, 0.0)
            logz = jnp.where(jnp.isfinite(logz), logz, -1e30)
            ess_final = ess_from_log_weights(lw)
            ess_min = jnp.where(not_conv, jnp.minimum(ess_min, ess_final), ess_min)
            collapsed = (collapsed | no_explanation | not_conv
                         | degenerate(ess_min, distinct_count(anc, n), n))
            params, _ = self.constrain(tstate.particles)
            info = blank_info(
                log_evidence_increment=logz, ess_before_resampling=ess_min,
                distinct_ancestors=distinct_count(anc, n),
                distinct_particles=distinct_values(tstate.particles[:, 0]), max_weight=max_weight(lw),
                acceptance=jnp.sum(jnp.where(jnp.arange(k_max) < k, extra["acceptance_step"], 0.0))
                / jnp.maximum(k, 1),
                steps=k, unexplained=no_explanation, collapsed=collapsed, converged=~not_conv,
                extra=dict(extra, ess_final=ess_final),
            )
            new_state = state._replace(particles=params, log_weights=lw,
                                       log_evidence=state.log_evidence + logz, collapsed=collapsed,
                                       carry=scale)
            return new_state, info

        def skip():
            info = info0._replace(collapsed=jnp.asarray(True), unexplained=jnp.asarray(True))
            return state._replace(collapsed=jnp.asarray(True)), info

        return jax.lax.cond(jnp.isfinite(best), run, skip)
