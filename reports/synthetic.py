"""Small but real beliefs, made without an engine (tests of the report layer).

Exact importance-sampling posteriors of the NumPyro model (prior draws weighted by
``log p(T | G, O)``; chains = independent replicates) and a short NumPyro NUTS run; the test
suite's synthetic run directory (``tests/synthetic_run.py``) is built from them.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer import MCMC, NUTS, Predictive

from probgrasp.inference.belief import Belief, normalise_log_weights
from probgrasp.models import joint_model, log_joint_fn

__all__ = ["FakePlan", "importance_belief", "nuts_belief", "nuts_stats"]


class FakePlan(NamedTuple):
    """Same fields as ``inference.planner.PlanResult``."""

    grasp: np.ndarray
    p_stable: float
    iterations: int
    candidates: np.ndarray
    candidate_p: np.ndarray


def importance_belief(rng_key, model, scenario, obs, n_chains=2, n_particles=400) -> Belief:
    """Prior draws weighted by the likelihood of ``obs``: an exact weighted posterior sample."""
    prior = Predictive(model.object_prior, num_samples=n_chains * n_particles)(rng_key, scenario)
    sites = model.latent_sites(scenario)
    parts = {s: jnp.reshape(prior[s], (n_chains, n_particles)) for s in sites}
    lj = jax.vmap(jax.vmap(log_joint_fn(model, scenario), (0, None)), (0, None))
    loglik = lj(parts, obs) - lj(parts, obs.upto(0))
    log_ev = jax.scipy.special.logsumexp(loglik, -1) - jnp.log(n_particles)
    return Belief(parts, normalise_log_weights(loglik), log_ev, jnp.zeros(n_chains, bool))


def nuts_belief(rng_key, model, scenario, obs, *, chains=2, warmup=150, samples=150, mcmc=None):
    """A short NumPyro NUTS run on ``joint_model``; returns ``(Belief, mcmc)``."""
    if mcmc is None:
        mcmc = MCMC(NUTS(joint_model), num_warmup=warmup, num_samples=samples, num_chains=chains,
                    chain_method="sequential", progress_bar=False)
    mcmc.run(rng_key, model, scenario, obs, extra_fields=("energy", "num_steps", "accept_prob"))
    draws = mcmc.get_samples(group_by_chain=True)
    sites = model.latent_sites(scenario)
    return Belief.from_draws({s: draws[s] for s in sites}), mcmc


def nuts_stats(mcmc):
    ex = mcmc.get_extra_fields(group_by_chain=True)
    return {"energy": (("chain", "draw"), np.asarray(ex["energy"])),
            "n_steps": (("chain", "draw"), np.asarray(ex["num_steps"])),
            "acceptance_rate": (("chain", "draw"), np.asarray(ex["accept_prob"])),
            "diverging": (("chain", "draw"), np.asarray(ex["diverging"]))}
