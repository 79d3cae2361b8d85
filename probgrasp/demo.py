"""``probgrasp demo``: the paper's Section IV demonstration, end to end, into a run directory."""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from probgrasp.inference.contract import info_to_json
from probgrasp.inference.engines import make_engine
from probgrasp.inference.loop import find_stable_grasp
from probgrasp.models import get_model, latent_sites
from probgrasp.reports.datatree import episode_to_datatrees
from probgrasp.reports.io import save_datatrees
from probgrasp.rundir import RunDir
from probgrasp.summary import build_summary

__all__ = ["run_demo", "episode_summary"]


def episode_summary(episode, scenario, engine_name, seed, sites, versions, engine_kind=None,
                    records=None) -> dict:
    """The machine-readable ``summary.json`` of one episode (plain Python types only);
    ``engine_kind``: the engine contract's ``kind`` (no ``ess`` without a sampling ESS);
    ``records``: the fields its info records (the others are null)."""
    ep = jax.tree_util.tree_map(np.asarray, episode._replace(beliefs=None, plans=None))
    n = int(ep.n_attempts)
    attempts = []
    for t in range(n):
        attempts.append(
            {
                "attempt": t + 1,
                "grasp": ep.grasp[t].tolist(),
                "planned_p_stable": float(ep.planned_p[t]),
                "distance": ep.distance[t].tolist(),
                "touched": [bool(b) for b in ep.touched[t]],
                "belief_mean": dict(zip(sites, map(float, ep.mean[t]), strict=True)),
                "belief_sd": dict(zip(sites, map(float, ep.sd[t]), strict=True)),
                "mass_theta0_positive": float(ep.mass_theta0_positive[t]),
                "p_stable": float(ep.p_stable[t]),
                "true_outcome": bool(ep.true_outcome[t]),
                "ess": float(ep.ess[t]),
                **info_to_json(ep.info, t, records),
                "collapsed": bool(ep.collapsed[t]),
            }
        )
    return build_summary("demo", scenario, engine=engine_name, seed=seed, sites=sites, attempts=attempts,
                         believed_stable=bool(ep.believed_stable), versions=versions, engine_kind=engine_kind,
                         true_pose=list(scenario.object.true_pose),
                         truly_stable=bool(ep.truly_stable), planner=scenario.planner.kind,
                         stop_rule=scenario.stability.stop, final_pose_error=ep.final_pose_error.tolist())


def run_demo(scenario, engine_name: str, seed: int, stage: Path, *, versions: dict,
             progress=None, pool=None) -> dict:
    """Run one closed-loop episode and write the run directory contents into ``stage``.

    Returns the summary, the episode, the model, ``episode_s`` (the episode's wall time),
    ``beliefs`` (``{engine: [DataTree, ...]}`` as a read of the saved files gives them, for
    the figures; None when they must be read from the files) and ``wait_saved`` (returns once
    the belief files are written).  With a ``pool`` (``probgrasp.reports.figure_pool``) the
    beliefs are written in its process while the caller goes on (to the figures): call
    ``wait_saved()`` before reading the files.  The caller writes ``timings.json`` with the
    other phases (timings live beside the summary so that ``summary.json`` is reproducible bit
    for bit).
    """
    model = get_model(scenario.model)
    sites = latent_sites(model, scenario)
    engine = make_engine(engine_name, model, scenario)
    key = jax.random.key(seed)
    k_episode = jax.random.split(key)[0]

    t0 = time.perf_counter()
    episode = find_stable_grasp(k_episode, engine, model, scenario)
    jax.block_until_ready(episode.p_stable)
    wall = time.perf_counter() - t0
    run = RunDir(stage)
    run.write_text(run.scenario_file, scenario.to_toml())
    summary = episode_summary(episode, scenario, engine_name, seed, sites, versions, engine.kind,
                              engine.records)
    run.belief_dir(engine_name).mkdir(parents=True, exist_ok=True)
    if progress:
        progress("saving beliefs")
    # belief t >= 1 carries the engine's diagnostics of the update that produced it
    trees = episode_to_datatrees(episode, engine=engine, scenario=scenario, seed=seed, model=model)
    wait_saved, read = save_datatrees([(dt, run.belief_file(engine_name, t)) for t, dt in enumerate(trees)],
                                      pool=pool)
    run.write_record("demo", summary)
    beliefs = None if any(dt is None for dt in read) else {engine_name: read}
    return {"summary": summary, "episode": episode, "model": model, "episode_s": wall,
            "beliefs": beliefs, "wait_saved": wait_saved}
