"""A small but real run directory, made without the CLI (tests, docs, report previews).

The beliefs are exact importance-sampling posteriors of the NumPyro model (prior draws
weighted by ``log p(T | G, O)``; chains = independent replicates), and optionally a short
NumPyro NUTS run; the measurements are simulated by ``sim.sense`` at the true pose. Everything
is written with the real converters (:mod:`reports.datatree`, :mod:`reports.io`), in the
layout ``probgrasp demo`` writes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer import MCMC, NUTS, Predictive

from probgrasp.inference.belief import Belief, belief_summary, normalise_log_weights
from probgrasp.models import Observations, Scenario, get_model, joint_model, log_joint_fn
from probgrasp.reports.datatree import belief_to_datatree, package_versions
from probgrasp.reports.figures.landscape import expected_stability_fn
from probgrasp.reports.io import atomic_write_text, save_datatree
from probgrasp.sim import grasp_outcome, sense, stability_tolerance

__all__ = ["FakePlan", "importance_belief", "nuts_belief", "make_synthetic_run"]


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


def _nuts_stats(mcmc):
    ex = mcmc.get_extra_fields(group_by_chain=True)
    return {"energy": (("chain", "draw"), np.asarray(ex["energy"])),
            "n_steps": (("chain", "draw"), np.asarray(ex["num_steps"])),
            "acceptance_rate": (("chain", "draw"), np.asarray(ex["accept_prob"])),
            "diverging": (("chain", "draw"), np.asarray(ex["diverging"]))}


def make_synthetic_run(run_dir, scenario: Scenario | None = None, *, engines=("pf-bayes", "nuts"),
                       n_attempts: int = 2, n_particles: int = 400, seed: int = 0,
                       comparison: bool = True, mcmc_engines=("nuts",)) -> Path:
    """Write ``scenario.toml``, ``summary.json``, ``beliefs/<engine>/attempt-<t>.nc`` and,
    if ``comparison``, ``comparison.json`` under ``run_dir``; returns the path.

    ``engines`` are labels: those in ``mcmc_engines`` get a short NUTS run (``kind = "mcmc"``),
    the others an exact importance-weighted sample (``kind = "weighted"``)."""
    run_dir = Path(run_dir)
    scenario = Scenario() if scenario is None else scenario
    model = get_model(scenario.model)
    sites = model.latent_sites(scenario)
    key = jax.random.PRNGKey(seed)
    true_pose = jnp.asarray(scenario.object.true_pose)
    obs = Observations.empty(scenario.loop.max_attempts)
    p_fn = expected_stability_fn(model, scenario)
    tol = stability_tolerance(jnp.asarray(scenario.stability.widths), scenario.stability.threshold)
    mcmc = None
    attempts, engine0 = [], engines[0]
    grasp = jnp.zeros(3)
    for t in range(n_attempts + 1):
        key, k_b, k_n, k_s, k_p = jax.random.split(key, 5)
        beliefs = {}
        for i, name in enumerate(engines):
            k_b = jax.random.fold_in(k_b, i)  # independent replicates per engine
            if name in mcmc_engines:
                if t == 0:
                    beliefs[name] = (importance_belief(k_b, model, scenario, obs, 2, n_particles), None)
                    beliefs[name] = (Belief.from_draws(beliefs[name][0].particles), None)
                else:
                    b, mcmc = nuts_belief(k_n, model, scenario, obs, mcmc=mcmc)
                    beliefs[name] = (b, mcmc)
            else:
                beliefs[name] = (importance_belief(k_b, model, scenario, obs, 2, n_particles), None)
        # plan the next grasp on the first engine's belief: the candidate with the best P(S)
        b0 = beliefs[engine0][0]
        summ = belief_summary(b0)
        mean = jnp.stack([summ["mean"][s] for s in ("x0", "y0", "theta0")])
        sd = jnp.asarray(scenario.prior.sigma_init) * jnp.sqrt(scenario.planner.spread)
        cand = mean + sd * jax.random.normal(k_p, (200, 3)) * 0.3
        w = jnp.exp(normalise_log_weights(b0.log_weights.reshape(-1)))
        parts = {s: v.reshape(-1) for s, v in b0.particles.items()}
        cand_p = p_fn(parts, w, cand)
        best = int(jnp.argmax(cand_p))
        plan = FakePlan(np.asarray(cand[best]), float(cand_p[best]), 1, np.asarray(cand),
                        np.asarray(cand_p))
        for name, (b, mc) in beliefs.items():
            stats = _nuts_stats(mc) if mc is not None else None
            dt = belief_to_datatree(b, engine=name, kind="mcmc" if name in mcmc_engines else "weighted",
                                    has_evidence=name not in mcmc_engines, scenario=scenario, obs=obs,
                                    attempt=t, seed=seed,
                                    sample_stats=stats, model=model, mcmc=mc,
                                    plan=plan if name == engine0 else None)
            save_datatree(dt, run_dir / "beliefs" / name / f"attempt-{t}.nc")
        if t > 0:
            s_prev = attempts[-1]
            s_prev.update({
                "belief_mean": {s: float(summ["mean"][s]) for s in sites},
                "belief_sd": {s: float(summ["sd"][s]) for s in sites},
                "mass_theta0_positive": float(summ["mass_theta0_positive"]),
                "ess": float(summ["ess"]), "collapsed": bool(summ["collapsed"]),
                "p_stable": plan.p_stable,
            })
        if t == n_attempts:
            break
        d, touched = sense(k_s, scenario.shape, scenario.gripper_model, grasp, true_pose,
                           scenario.sensor.noise_sd, scenario.sensor.contact_error)
        outcome = bool(grasp_outcome(scenario.shape, scenario.gripper_model, grasp, true_pose, tol))
        attempts.append({"attempt": t + 1, "grasp": np.asarray(grasp).tolist(),
                         "planned_p_stable": plan.p_stable if t else None,
                         "distance": np.asarray(d).tolist(), "touched": np.asarray(touched).tolist(),
                         "true_outcome": outcome})
        obs = obs.append(grasp, d, touched)
        grasp = jnp.asarray(plan.grasp)
    last = attempts[-1]
    summary = {
        "scenario_name": scenario.name, "engine": engine0, "seed": seed,
        "versions": package_versions(), "true_pose": list(scenario.object.true_pose),
        "n_attempts": n_attempts, "stable": last["p_stable"] > scenario.stability.threshold,
        "truly_stable": last["true_outcome"], "sites": list(sites), "attempts": attempts,
        "final_belief": {"mean": last["belief_mean"], "sd": last["belief_sd"]},
        "timings": {"compile_s": 0.0, "run_s": 0.0},
    }
    atomic_write_text(run_dir / "scenario.toml", scenario.to_toml())
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2))
    if comparison:
        records = [{"scenario": scenario.name, "engine": e, "attempt": a["attempt"], "metric": m,
                    "value": float(v), "mode": "offline"}
                   for e in engines for a in attempts
                   for m, v in (("mean_theta0", a["belief_mean"]["theta0"]), ("ess", a["ess"]))]
        atomic_write_text(run_dir / "comparison.json", json.dumps(records, indent=2))
    return run_dir
