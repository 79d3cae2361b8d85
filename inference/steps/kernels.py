"""The MCMC moves inside SMC's tempering steps: an independent + a random-walk move (``imh``),
random-walk Metropolis (``rmh``) or HMC.

Each :class:`InnerKernel` bundles what a tempering step needs of its move: the BlackJAX step
and init functions, the kernel parameters read off the current population, the density of
the earlier attempts it moves under, the initial adapted scale and its acceptance target.

``imh`` (the default)
    one independent Metropolis-Hastings move (BlackJAX ``irmh``) from a multivariate t
    (:data:`IMH_DF` degrees of freedom) with the population's weighted mean and covariance,
    then one ``rmh`` move.  The population before a tempering step's reweighting is wider than
    the step's target, and the grasp posterior is close to Gaussian in the unconstrained
    space, so most independent proposals are accepted (about 0.8 on the paper's two grasps):
    a particle is redrawn in one move where the random walk needs several.  Where the target is
    far from the t (two modes, a narrow ridge) the random-walk move and the adaptive number of
    moves (:func:`.tempering.adaptive_moves`) carry it.  Same densities as ``rmh``.
``rmh``
    gradient-free (the contact model has kinks at corners), proposal covariance
    ``scale^2 * Cov(particles)``; the earlier attempts are summed one slot at a time
    (:meth:`models.FeynmanKac.log_lik_before`), so the density costs ``t + 1`` contact
    evaluations instead of a trace of the whole fixed-capacity buffer.  Several pending
    attempts are tempered in together (one schedule for their summed likelihood).
``hmc``
    BlackJAX HMC (5 leapfrog steps) with the particle variance as inverse mass matrix and an
    adapted step size; it differentiates the density, so the earlier attempts come from one
    fixed-length masked trace (:meth:`models.FeynmanKac.slot_log_density`, no while loop);
    pending attempts are tempered in one at a time.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import blackjax
import jax
import jax.numpy as jnp

__all__ = ["InnerKernel", "KERNELS", "independent_move", "proposal_covariance"]


class InnerKernel(NamedTuple):
    """The move of a tempering step (see the module docstring)."""

    name: str
    step_fn: Callable  # BlackJAX (key, state, logdensity_fn, **parameters) -> (state, info)
    init_fn: Callable  # BlackJAX (position, logdensity_fn) -> state
    parameters: Callable  # (tempered state, scale) -> dict of batched kernel parameters
    history_density: Callable  # (fk, constrain, obs, t) -> log p(O) + ljac + earlier attempts
    init_scale: Callable  # (n_sites) -> the initial adapted scale / step size
    target_acceptance: Callable  # (smc spec) -> acceptance rate the scale adapts towards
    # (fk, obs, t, t_end) -> params -> sum of logG_s over s in [t, t_end): several pending
    # attempts tempered in one run; None: one attempt at a time
    pending_loglik: Callable | None = None


def proposal_covariance(tstate):
    """``(regularised weighted covariance, weighted variance)`` of a tempered population."""
    w = tstate.weights
    x = tstate.particles
    mu = w @ x
    cov = (x - mu).T @ ((x - mu) * w[:, None])
    var = jnp.diag(cov)
    cov = cov + 1e-6 * jnp.diag(jnp.maximum(var, 1e-12)) + 1e-12 * jnp.eye(x.shape[1])
    return cov, var


# --- rmh --------------------------------------------------------------------------------------

_additive = blackjax.mcmc.random_walk.build_additive_step()


def _rmh_step(key, mstate, logdensity_fn, chol):
    return _additive(key, mstate, logdensity_fn,
                     lambda k, x: chol @ jax.random.normal(k, x.shape, x.dtype))


def _rmh_parameters(tstate, scale):
    cov, _ = proposal_covariance(tstate)
    return {"chol": (scale * jnp.linalg.cholesky(cov))[None]}


def _rmh_history(fk, constrain, obs, t):
    def logprior_fn(z):
        params, ljac = constrain(z)
        return fk.log_prior(params) + ljac + fk.log_lik_before(params, obs, t)

    return logprior_fn


def _rmh_pending(fk, obs, t, t_end):
    # a loop of traced length: fine for the gradient-free move (HMC could not differentiate it)
    def loglik(params):
        return jax.lax.fori_loop(t, t_end, lambda s, acc: acc + fk.log_g(params, obs, s), jnp.zeros(()))

    return loglik


# --- imh: an independent proposal fitted to the population, then a random-walk move -----------

_irmh = blackjax.mcmc.random_walk.build_irmh()
IMH_DF = 5  # degrees of freedom of the fitted multivariate t (tails heavier than the target's)


def _t_logdensity(x, mean, chol_inv):
    """Unnormalised log density of the multivariate t (``IMH_DF``) of location ``mean`` and
    scale ``chol chol^T`` (the constant cancels in the acceptance ratio)."""
    u = chol_inv @ (x - mean)
    return -0.5 * (IMH_DF + x.shape[-1]) * jnp.log1p(jnp.dot(u, u) / IMH_DF)


def independent_move(key, mstate, logdensity_fn, mean, tchol, tchol_inv):
    """One independent Metropolis-Hastings move (BlackJAX ``irmh``) from the multivariate t of
    location ``mean`` and scale ``tchol tchol^T`` (``tchol_inv`` its inverse)."""

    def propose(k):
        # a t draw: a normal over the root of a chi-square / df (a sum of squared normals:
        # jax.random.gamma's rejection loop is slow under vmap)
        d = mean.shape[-1]
        z = jax.random.normal(k, (d + IMH_DF,), mean.dtype)
        return mean + tchol @ z[:d] / jnp.sqrt(jnp.sum(jnp.square(z[d:])) / IMH_DF)

    # the MH correction of an independent proposal, log q(current) - log q(proposed): BlackJAX
    # asks for the log density of the reverse transition, new -> prev
    return _irmh(key, mstate, logdensity_fn, propose,
                 lambda new, prev: _t_logdensity(prev.position, mean, tchol_inv))


def _imh_step(key, mstate, logdensity_fn, chol, mean, tchol, tchol_inv):
    """One independent move from the t fitted to the population, then one random-walk move
    (each leaves the tempered target invariant, so their composition does)."""
    k_ind, k_rw = jax.random.split(key)
    mstate, _ = independent_move(k_ind, mstate, logdensity_fn, mean, tchol, tchol_inv)
    # the random-walk move's info: its acceptance is what the adapted scale follows
    return _rmh_step(k_rw, mstate, logdensity_fn, chol)


def _imh_parameters(tstate, scale):
    """The random walk's ``chol`` and the independent t's location and scale (the weighted
    mean and covariance of the population, before this step's reweighting: wider than the
    tempered target, as an independent proposal should be)."""
    cov, _ = proposal_covariance(tstate)
    chol = jnp.linalg.cholesky(cov)
    mean = tstate.weights @ tstate.particles
    inv = jax.scipy.linalg.solve_triangular(chol, jnp.eye(chol.shape[0], dtype=chol.dtype), lower=True)
    return {"chol": (scale * chol)[None], "mean": mean[None], "tchol": chol[None],
            "tchol_inv": inv[None]}


# --- hmc --------------------------------------------------------------------------------------

_hmc = blackjax.mcmc.hmc.build_kernel()


def _hmc_step(key, mstate, logdensity_fn, step_size, inverse_mass_matrix):
    return _hmc(key, mstate, logdensity_fn, step_size, inverse_mass_matrix, 5)


def _hmc_parameters(tstate, scale):
    _, var = proposal_covariance(tstate)
    return {"step_size": scale[None], "inverse_mass_matrix": var[None]}


def _hmc_history(fk, constrain, obs, t):
    upto_new = obs.upto(t + 1)
    slots = jnp.arange(obs.capacity)

    def logprior_fn(z):
        params, ljac = constrain(z)
        prior, ll = fk.slot_log_density(params, upto_new)
        return prior + ljac + jnp.sum(jnp.where(slots < t, ll, 0.0))

    return logprior_fn


KERNELS = {
    "rmh": InnerKernel("rmh", _rmh_step, blackjax.mcmc.random_walk.init, _rmh_parameters,
                       _rmh_history, lambda d: 2.38 / math.sqrt(d),
                       lambda spec: spec.target_acceptance, _rmh_pending),
    # HMC's usual optimum is higher than RWM's
    "hmc": InnerKernel("hmc", _hmc_step, blackjax.mcmc.hmc.init, _hmc_parameters, _hmc_history,
                       lambda d: 0.5, lambda spec: max(spec.target_acceptance, 0.65)),
}
# the random walk's densities, initial scale and target, with the independent move in front
KERNELS["imh"] = KERNELS["rmh"]._replace(name="imh", step_fn=_imh_step, parameters=_imh_parameters)
