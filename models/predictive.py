"""Prior and posterior predictive draws of the tactile readings ``T`` (NumPyro ``Predictive``).

Both functions run :func:`models.joint_model` with the readings left *unobserved*, so NumPyro
samples them: per attempt slot and finger, ``touched ~ Bernoulli(1 - eps or eps)`` and
``distance ~ noise(d*)``.

What comes back for a finger that reports a miss (``touched == False``): the tactile model
masks its ``distance`` out of the likelihood, but ``Predictive`` still *samples* that site, so
``distance`` holds a draw from the noise model around ``d*`` (``d* = 0`` for a geometric miss),
which can be negative.  The extra key ``"reading"`` applies the sensor's convention
(``sim.sense``): the distance where the finger touched, clipped at 0, and exactly 0 where it
missed; compare ``reading`` with real or simulated measurements.  Slots that are not attempts
(``mask`` false) are sampled too; ignore them with the observations' ``mask``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer import Predictive

from probgrasp.models.grasp_model import GraspModel, joint_model, latent_sites
from probgrasp.models.observations import Observations
from probgrasp.models.registry import program_identity
from probgrasp.models.scenario import Scenario
from probgrasp.programs import stored

__all__ = ["prior_predictive", "posterior_predictive", "PREDICTIVE_SITES"]

PREDICTIVE_SITES = ("touched", "distance", "d_star")


def _grasps_only(obs_or_grasps) -> Observations:
    """Observations with the grasps and mask kept and every reading unobserved (``None``)."""
    if isinstance(obs_or_grasps, Observations):
        obs = obs_or_grasps
    else:
        grasp = jnp.asarray(obs_or_grasps)
        if grasp.ndim == 1:
            grasp = grasp[None]
        if grasp.ndim != 2 or grasp.shape[-1] != 3 or not np.all(np.isfinite(np.asarray(grasp))):
            raise ValueError(f"grasps: expected a finite (t, 3) array of (x, y, theta), got {grasp.shape}")
        obs = Observations.empty(grasp.shape[0])._replace(grasp=grasp, mask=jnp.ones(grasp.shape[0], bool))
    return obs._replace(distance=None, touched=None, outcome=None, outcome_mask=None)


def _finish(draws: dict) -> dict:
    out = dict(draws)
    touched = jnp.asarray(out["touched"]) > 0.5
    out["touched"] = touched
    out["reading"] = jnp.where(touched, jnp.maximum(out["distance"], 0.0), 0.0)
    return out


@functools.lru_cache(maxsize=32)
def _prior_fn(model: GraspModel, scenario: Scenario, num_samples: int):
    sites = (*latent_sites(model, scenario), *PREDICTIVE_SITES)
    pred = Predictive(functools.partial(joint_model, model, scenario), num_samples=num_samples,
                      return_sites=list(sites))
    return stored(jax.jit(pred), program_identity("models.predictive.prior", model, scenario, num_samples))


@functools.lru_cache(maxsize=32)
def _posterior_fn(model: GraspModel, scenario: Scenario):
    def run(rng_key, obs, samples):
        pred = Predictive(functools.partial(joint_model, model, scenario), posterior_samples=samples,
                          return_sites=list(PREDICTIVE_SITES))
        return pred(rng_key, obs)

    return stored(jax.jit(run), program_identity("models.predictive.posterior", model, scenario))


def prior_predictive(model: GraspModel, scenario: Scenario, obs_grasps_or_obs, rng_key,
                     num_samples: int) -> dict:
    """Draws of ``(O, T)`` from the prior and the tactile model at the given grasps.

    Parameters
    ----------
    obs_grasps_or_obs : Observations or array ``(t, 3)``
        The grasps ``G_1:t``; the readings of an ``Observations`` are ignored.

    Returns
    -------
    dict
        ``touched`` (bool), ``distance``, ``reading``, ``d_star`` of shape ``(num_samples, A, 2)``
        and the latent sites ``(num_samples,)``.
    """
    return _finish(_prior_fn(model, scenario, int(num_samples))(rng_key, _grasps_only(obs_grasps_or_obs)))


def posterior_predictive(model: GraspModel, scenario: Scenario, obs, posterior_samples: dict,
                         rng_key) -> dict:
    """Draws of ``T`` at the grasps of ``obs``, one per posterior sample of ``O``.

    ``posterior_samples`` maps each latent site (``models.latent_sites``) to an ``(N,)`` array
    of equally weighted draws (resample a weighted particle belief first).  Returns ``touched``,
    ``distance``, ``reading``, ``d_star`` of shape ``(N, A, 2)``.
    """
    sites = latent_sites(model, scenario)
    missing = [s for s in sites if s not in posterior_samples]
    if missing:
        raise ValueError(f"posterior_samples: missing latent site(s) {', '.join(missing)}")
    samples = {k: jnp.asarray(posterior_samples[k]) for k in sites}
    return _finish(_posterior_fn(model, scenario)(rng_key, _grasps_only(obs), samples))
