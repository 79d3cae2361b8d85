"""``probgrasp compare-models``: which model explains the touches?  Every model is fitted to the
same attempts with one evidence engine and ranked by evidence and by PSIS-LOO
(:mod:`probgrasp.inference.studies.model_comparison`), into a run directory."""

from __future__ import annotations

import time
from pathlib import Path

from probgrasp.rundir import RunDir

__all__ = ["run_compare_models"]


def run_compare_models(model_objs, sc, name: str, stage: Path, *, observations: Path | None,
                       recording, simulate_from: str | None, seed: int, replicates: int, draws: int,
                       versions: dict, progress=None) -> dict:
    """Fit the models ``model_objs`` with engine ``name`` and write the run directory ``stage``.

    The attempts are ``recording`` (read from the file ``observations``) or, when
    ``observations`` is None, simulated from model ``simulate_from`` (default: the scenario's)
    at the scenario's offline grasps and true pose with ``seed``.  Writes ``scenario.toml``,
    ``observations.csv``, ``model_comparison.json``, the figures and the report;
    ``progress(description=, completed=, total=)`` is called as models finish.  Returns the
    ``model_comparison.json`` document.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from probgrasp.inference.studies.comparison import DEFAULT_OFFLINE_GRASPS
    from probgrasp.inference.studies.model_comparison import compare_models, simulate_observations
    from probgrasp.models import get_model, write_observations
    from probgrasp.report import build_report
    from probgrasp.reports.model_comparison import comparison_json, plot_model_compare, plot_model_evidence

    update = progress or (lambda **_: None)
    if observations is not None:
        obs = recording.observations()
        source = {"kind": "file", "path": str(observations), "attempts": len(recording),
                  "description": f"the recording {observations}"}
        stable = recording.stable
    else:
        gen = simulate_from or sc.model
        grasps = jnp.asarray(sc.offline_grasps or DEFAULT_OFFLINE_GRASPS)
        obs, latents = simulate_observations(get_model(gen), sc, grasps, jax.random.key(seed),
                                             pose=jnp.asarray(sc.object.true_pose))
        source = {"kind": "simulated", "model": gen, "seed": seed, "true_pose": list(sc.object.true_pose),
                  "latents": {k: float(v) for k, v in latents.items()}, "attempts": int(obs.count),
                  "description": f"readings simulated from {gen} (seed {seed}) at the true pose of "
                                 f"{sc.name}"}
        stable = None
    n_att = int(obs.count)

    def on_progress(what, done, total):
        update(description=what, completed=done, total=total + 1)

    run = RunDir(stage)
    run.write_text(run.scenario_file, sc.to_toml())
    write_observations(run.observations_file, np.asarray(obs.grasp)[:n_att],
                       np.asarray(obs.distance)[:n_att], np.asarray(obs.touched)[:n_att], stable)
    t0 = time.perf_counter()
    result = compare_models(model_objs, sc, obs, name, replicates=replicates, seed=seed,
                            draws=draws, progress=on_progress)
    doc = comparison_json(result, scenario=sc, source=source, versions=versions,
                          wall_s=time.perf_counter() - t0)
    run.write_record("compare-models", doc)
    update(description="figures and report")
    run.figures_dir.mkdir()
    plot_model_evidence(doc, run.figure_file("model_evidence"))
    if result.compare_table is not None:
        plot_model_compare(result.compare_table, run.figure_file("model_compare"))
    build_report(stage)
    update(completed=len(model_objs) + 1)
    return doc
