"""``probgrasp infer``: the belief updated on recorded measurements, attempt by attempt, into a
run directory (no ground truth is assumed; :func:`probgrasp.inference.session.infer_recording`)."""

from __future__ import annotations

import time
from pathlib import Path

from probgrasp.rundir import RunDir

__all__ = ["run_infer"]


def run_infer(recording, sc, name: str, engine, stage: Path, *, observations: Path, versions: dict,
              progress=None) -> dict:
    """Update engine ``engine`` (registered as ``name``) on ``recording``, read from the file
    ``observations``, and write the run directory ``stage``.

    Writes ``scenario.toml``, ``observations.csv``, the belief after each attempt,
    ``summary.json``, ``timings.json``, the figures and the report;
    ``progress(description=, completed=, advance=)`` is called as attempts finish.  Returns the
    summary.
    """
    from probgrasp.inference.session import infer_recording
    from probgrasp.models import get_model, latent_sites, write_observations
    from probgrasp.report import build_report, run_figures
    from probgrasp.reports.datatree import recorded_datatrees
    from probgrasp.reports.io import save_datatree
    from probgrasp.summary import recorded_summary

    update = progress or (lambda **_: None)
    model = get_model(sc.model)
    layout = RunDir(stage)
    layout.write_text(layout.scenario_file, sc.to_toml())
    write_observations(layout.observations_file, recording.grasp, recording.distance,
                       recording.touched, recording.stable)
    t0 = time.perf_counter()
    run = infer_recording(recording, engine, model, sc, seed=sc.seed,
                          progress=lambda done, total: update(completed=done))
    timings = {"inference_s": time.perf_counter() - t0}
    update(description="saving beliefs")
    t0 = time.perf_counter()
    layout.belief_dir(name).mkdir(parents=True)
    for t, dt in enumerate(recorded_datatrees(run)):
        save_datatree(dt, layout.belief_file(name, t))
    summary = recorded_summary("infer", run.engine, sc, run.seed, latent_sites(model, sc), run.attempts,
                               versions=versions, observations_file=observations)
    layout.write_record("infer", summary)
    timings["save_s"] = time.perf_counter() - t0
    update(advance=1, description="figures")
    t0 = time.perf_counter()
    run_figures(stage, engine=name)
    timings["figures_s"] = time.perf_counter() - t0
    layout.write_json(layout.timings_file, timings)
    update(advance=1, description="report")
    build_report(stage)
    return summary
