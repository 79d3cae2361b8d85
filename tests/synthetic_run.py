"""A small but real run directory, made without the CLI, in the layout ``probgrasp demo`` writes.

The beliefs are :mod:`probgrasp.reports.synthetic`'s exact importance-sampling posteriors and
a short NumPyro NUTS run; the measurements are simulated by ``sim.sense`` at the true pose.
Everything is written through :class:`probgrasp.rundir.RunDir`, the summary by the one builder.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from probgrasp.inference.belief import Belief, belief_summary, normalise_log_weights
from probgrasp.models import Observations, Scenario, get_model
from probgrasp.reports.datatree import belief_to_datatree, package_versions
from probgrasp.reports.figures.landscape import expected_stability_fn
from probgrasp.reports.io import save_datatree
from probgrasp.reports.synthetic import FakePlan, importance_belief, nuts_belief, nuts_stats
from probgrasp.rundir import RunDir
from probgrasp.sim import lift_outcome, sense
from probgrasp.summary import build_summary


def make_synthetic_run(run_dir, scenario: Scenario | None = None, *, engines=("pf-bayes", "nuts"),
                       n_attempts: int = 2, n_particles: int = 400, seed: int = 0,
                       comparison: bool = True, mcmc_engines=("nuts",)) -> Path:
    """Write ``scenario.toml``, ``summary.json``, ``beliefs/<engine>/attempt-<t>.nc`` and,
    if ``comparison``, ``comparison.json`` under ``run_dir``; returns the path.

    ``engines`` are labels: those in ``mcmc_engines`` get a short NUTS run (``kind = "mcmc"``),
    the others an exact importance-weighted sample (``kind = "weighted"``)."""
    run_dir = Path(run_dir)
    run = RunDir(run_dir)
    scenario = Scenario() if scenario is None else scenario
    model = get_model(scenario.model)
    sites = model.latent_sites(scenario)
    key = jax.random.PRNGKey(seed)
    true_pose = jnp.asarray(scenario.object.true_pose)
    obs = Observations.empty(scenario.loop.max_attempts)
    p_fn = expected_stability_fn(model, scenario)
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
            stats = nuts_stats(mc) if mc is not None else None
            dt = belief_to_datatree(b, engine=name, kind="mcmc" if name in mcmc_engines else "weighted",
                                    has_evidence=name not in mcmc_engines, scenario=scenario, obs=obs,
                                    attempt=t, seed=seed,
                                    sample_stats=stats, model=model, mcmc=mc,
                                    plan=plan if name == engine0 else None)
            save_datatree(dt, run.belief_file(name, t))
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
        outcome = bool(lift_outcome(jax.random.fold_in(k_s, 1), scenario.stability, grasp, true_pose))
        attempts.append({"attempt": t + 1, "grasp": np.asarray(grasp).tolist(),
                         "planned_p_stable": plan.p_stable if t else None,
                         "distance": np.asarray(d).tolist(), "touched": np.asarray(touched).tolist(),
                         "true_outcome": outcome})
        obs = obs.append(grasp, d, touched)
        grasp = jnp.asarray(plan.grasp)
    last = attempts[-1]
    true = np.asarray(scenario.object.true_pose)
    summary = build_summary(
        "demo", scenario, engine=engine0, seed=seed, sites=sites, attempts=attempts,
        believed_stable=last["p_stable"] > scenario.stability.threshold, versions=package_versions(),
        true_pose=list(scenario.object.true_pose), truly_stable=last["true_outcome"],
        planner=scenario.planner.kind, stop_rule=scenario.stability.stop,
        final_pose_error=[float(last["belief_mean"][s] - v) for s, v in zip(("x0", "y0", "theta0"), true,
                                                                             strict=True)])
    run.write_text(run.scenario_file, scenario.to_toml())
    run.write_json(run.summary_file, summary)
    run.write_json(run.timings_file, {"compile_s": 0.0, "run_s": 0.0})
    if comparison:
        records = [{"scenario": scenario.name, "engine": e, "attempt": a["attempt"], "metric": m,
                    "value": float(v), "mode": "offline"}
                   for e in engines for a in attempts
                   for m, v in (("mean_theta0", a["belief_mean"]["theta0"]), ("ess", a["ess"]))]
        run.write_json(run.comparison_file, records)
    return run_dir
