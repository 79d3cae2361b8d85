"""A test oracle: a grasp model with a closed-form posterior and evidence.

:data:`LINEAR_GAUSSIAN_MODEL` makes the contact distances linear in the pose offset with
Gaussian noise and the paper's Gaussian prior, so :func:`linear_gaussian_posterior` gives the
exact posterior mean, covariance and log-evidence: a problem with a known answer for checking
every engine (the tests use it beside the dense-grid reference).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro import handlers

from probgrasp.models.grasp_model import PAPER_MODEL, ObjectState
from probgrasp.models.observations import Observations
from probgrasp.models.scenario import Scenario

__all__ = ["LINEAR_GAUSSIAN_MODEL", "LINEAR_H", "linear_gaussian_posterior"]

# d* = 1 + H (O - G): finger distances linear in the pose offset (x0 enters through a tilt, so
# the posterior is a tilted ridge in (x0, y0) like the paper's; theta0 in degrees)
LINEAR_H = ((0.3, -1.0, 0.03), (-0.3, 1.0, 0.03))


def _linear_tactile_model(scenario: Scenario, obj: ObjectState, obs: Observations):
    """``d ~ Normal(1 + H (O - G), noise_sd)`` per attempt and finger (no touch flags)."""
    h = jnp.asarray(LINEAR_H)
    d_star = 1.0 + (obj.pose[..., None, :] - obs.grasp) @ h.T
    with numpyro.plate("attempt", obs.mask.shape[-1], dim=-2), numpyro.plate("finger", 2, dim=-1):
        with handlers.mask(mask=obs.mask[..., None]):
            numpyro.sample("distance", dist.Normal(d_star, scenario.sensor.noise_sd),
                           obs=obs.distance)


LINEAR_GAUSSIAN_MODEL = dataclasses.replace(
    PAPER_MODEL, name="linear-gaussian",
    description="Test oracle: contact distances linear in the pose, Gaussian noise and prior.",
    tactile_model=_linear_tactile_model,
)


def linear_gaussian_posterior(scenario: Scenario, obs: Observations):
    """Exact posterior ``(mean (3,), cov (3, 3), log_evidence)`` of :data:`LINEAR_GAUSSIAN_MODEL`."""
    h = np.asarray(LINEAR_H, np.float64)
    mu0 = np.asarray(scenario.prior.mean, np.float64)
    s0 = np.diag(np.square(scenario.prior.sigma_init))
    r = scenario.sensor.noise_sd**2
    mask = np.asarray(obs.mask)
    g = np.asarray(obs.grasp, np.float64)[mask]
    y = (np.asarray(obs.distance, np.float64)[mask] - 1.0 + g @ h.T).reshape(-1)
    hs = np.tile(h, (int(mask.sum()), 1))
    if hs.shape[0] == 0:
        return mu0, s0, 0.0
    cov_y = hs @ s0 @ hs.T + r * np.eye(hs.shape[0])
    gain = s0 @ hs.T @ np.linalg.inv(cov_y)
    mean = mu0 + gain @ (y - hs @ mu0)
    cov = s0 - gain @ hs @ s0
    res = y - hs @ mu0
    _, logdet = np.linalg.slogdet(2 * np.pi * cov_y)
    log_ev = -0.5 * (logdet + res @ np.linalg.solve(cov_y, res))
    return mean, cov, float(log_ev)
