"""Sequential adaptive tempered SMC (BlackJAX) over the joint NumPyro model.

One update assimilates the newest attempt ``t``: the population that represented
``P(O | T_1:t-1)`` is the starting population, and only attempt ``t``'s likelihood is tempered in,
``pi_l(O) ~ P(O | T_1:t-1) P(T_t | O)^l`` for ``0 = l_0 < l_1 < ... < l_K = 1`` with each
``l_k`` chosen so the ESS stays at ``scenario.smc.target_ess`` (``blackjax.adaptive_tempered_smc``
kernel; the step is :mod:`probgrasp.inference.steps.tempering`).  So the cost of an update
depends on how informative the new attempt is, not on how many attempts came before.  When
several attempts are pending (a recording given at once: ``infer``, the offline comparison),
the engine (``imh`` or ``rmh`` moves) tempers their summed likelihood in one schedule instead
of one schedule each: no intermediate belief is needed, and one schedule takes fewer steps
(8 against 2 x 7 for the paper's two grasps).  The closed loop has one attempt pending and is
unchanged.  The split is the model's Feynman–Kac pieces (:class:`probgrasp.models.FeynmanKac`):
"prior" = the prior x the attempts before ``t``, "likelihood" = attempt ``t``'s ``logG_t``.

Inner move (:mod:`probgrasp.inference.steps.kernels`), ``smc.kernel``: ``imh`` (the default) is
one independent Metropolis-Hastings move from a multivariate t fitted to the population (its
weighted mean and covariance; the posterior here is close to Gaussian, so most proposals are
accepted and a particle is redrawn in one move) followed by one random-walk move;
``rmh`` is random-walk Metropolis alone, gradient-free (the contact model has kinks at
corners), with a proposal covariance ``scale^2 * Cov(particles)``; in both ``scale`` adapts
after every tempering step, ``scale *= exp(acc - target_acceptance)``.  ``kernel="hmc"`` uses
BlackJAX HMC with the particle variance as inverse mass matrix and an adapted step size instead.
How many moves a tempering step makes adapts to the population
(:func:`probgrasp.inference.steps.tempering.adaptive_moves`): at least ``smc.mcmc_steps``, more
while the particles have not moved half as far as independent redraws would (a precise sensor's
narrow or two-mode posterior, where the independent proposal is seldom accepted), at most
:data:`~probgrasp.inference.steps.tempering.MAX_MOVES`; ``extra["moves_step"]`` records them.

The whole update is one jitted function (``lax.while_loop`` over tempering steps) with the
measurements as arguments: a new attempt never recompiles it, and it can run under ``vmap``.
Latent sites are moved in unconstrained space (``numpyro`` ``biject_to`` of each site's support).

The engine is the adaptive-tempering step of the shared sequential Monte Carlo skeleton
(:mod:`probgrasp.inference.sequential`), which supplies the prior draw, the loop over pending
attempts and the collapse rule.  Diagnostics (``EngineInfo``): ``ess_before_resampling`` is the
smallest Kish ESS any tempering step's resampling saw or the next update's will see (the final
weights; about ``target_ess * N`` by construction; lower when a step's ESS collapsed or the buffer
ran out and the rest of the likelihood was applied in one importance step);
``distinct_ancestors`` composes the ancestor indices of every resampling of the update;
``extra`` holds the schedule (``tempering``), the acceptance, ESS fraction and moves per step, in buffers
of :data:`~probgrasp.inference.steps.tempering.MAX_TEMPERING_STEPS` of which the first ``steps``
entries are used.  ``converged`` is False when the schedule did not reach 1 or when the moves
did not mix (:mod:`probgrasp.inference.steps.mixing`: the per-coordinate family ESS of the
population, ``extra["mixing_ess"]``, below 5 % of N): on a precise sensor the tempering can
leave the descendants of a few dozen prior draws that the random-walk moves do not spread out.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from numpyro import handlers
from numpyro.distributions.transforms import biject_to

from probgrasp.inference.belief import ess_from_log_weights
from probgrasp.inference.contract import blank_info
from probgrasp.inference.sequential import ParticleState, SequentialEngine
from probgrasp.inference.steps.kernels import KERNELS
from probgrasp.inference.steps.mixing import init_lineage
from probgrasp.inference.steps.tempering import MAX_TEMPERING_STEPS, build_adaptive_tempering
from probgrasp.inference.steps.weigh import max_weight
from probgrasp.models.grasp_model import GraspModel
from probgrasp.models.scenario import Scenario

__all__ = ["SMCEngine"]


class SMCEngine(SequentialEngine):
    """Sequential adaptive tempered SMC under the engine contract (jittable).

    The engine-specific carry of the state is the adapted proposal scale (imh, rmh) / step size (hmc)
    and the particles' families of the mixing check
    (:class:`probgrasp.inference.steps.mixing.Lineage`).
    """

    name = "smc"
    has_evidence = True
    records = frozenset({"log_evidence_increment", "ess_before_resampling", "distinct_ancestors",
                         "distinct_particles", "max_weight", "acceptance", "steps", "collapsed",
                         "converged"})
    extra_dims = {"tempering": ("step",), "acceptance_step": ("step",), "ess_step": ("step",),
                  "moves_step": ("step",), "ess_final": (), "mixing_ess": ()}

    def __init__(self, model: GraspModel, scenario: Scenario, kernel: str | None = None,
                 n_particles: int | None = None, mcmc_steps: int | None = None):
        kernel = kernel or scenario.smc.kernel
        if kernel not in KERNELS:
            raise ValueError(f"smc.kernel: must be one of {', '.join(KERNELS)}, got {kernel!r}")
        super().__init__(model, scenario, int(n_particles or scenario.smc.n_particles))
        self.kernel = kernel
        self._inner = KERNELS[kernel]
        self.mcmc_steps = int(mcmc_steps or scenario.smc.mcmc_steps)
        tr = handlers.trace(handlers.seed(model.object_prior, 0)).get_trace(scenario)
        self._transforms = {s: biject_to(tr[s]["fn"].support) for s in self.sites}
        self.target_acceptance = self._inner.target_acceptance(scenario.smc)
        # several pending attempts (a recording given at once) in one tempering schedule, where
        # the move can (imh, rmh): no intermediate belief is needed, and it takes fewer steps
        self.joint_pending = self._inner.pending_loglik is not None
        self.attempt = build_adaptive_tempering(
            self.fk, self._inner, self.constrain, self.unconstrain, self.blank_info,
            n=self.n_particles, mcmc_steps=self.mcmc_steps, target_ess=scenario.smc.target_ess,
            target_acceptance=self.target_acceptance)
        self._update = _compiled_update(self)

    def _config(self):
        return (*super()._config(), self.kernel, self.mcmc_steps)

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

    # -- skeleton hooks --------------------------------------------------------------
    def init(self, rng_key) -> ParticleState:
        """``N`` exact prior draws, equal weights (float32, as the moves run in float32)."""
        st = super().init(rng_key)
        return st._replace(particles={s: v.astype(jnp.float32) for s, v in st.particles.items()})

    def init_carry(self):
        return (jnp.asarray(self._inner.init_scale(len(self.sites)), jnp.float32),
                init_lineage(self.n_particles))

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
                       moves_step=jnp.zeros((k,), jnp.int32), ess_final=ess,
                       mixing_ess=jnp.full((), jnp.nan, jnp.float32)),
        )


@functools.lru_cache(maxsize=32)
def _compiled_update(engine: SMCEngine):
    """The jitted update, one per configuration: equal engines (same settings) share it."""
    return jax.jit(functools.partial(SequentialEngine._update, engine))
