"""``probgrasp infer``: the belief updated on recorded measurements, attempt by attempt, into a
run directory (no ground truth is assumed; :func:`probgrasp.inference.session.infer_recording`)."""

from __future__ import annotations

import time
from pathlib import Path

from probgrasp.rundir import write_json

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
    from probgrasp.models import get_model, write_observations
    from probgrasp.reports.figures import generate_run_figures
    from probgrasp.reports.html import build_report
    from probgrasp.reports.io import load_beliefs, save_datatree

    update = progress or (lambda **_: None)
    model = get_model(sc.model)
    (stage / "scenario.toml").write_text(sc.to_toml())
    write_observations(stage / "observations.csv", recording.grasp, recording.distance,
                       recording.touched, recording.stable)
    t0 = time.perf_counter()
    run = infer_recording(recording, engine, model, sc, seed=sc.seed,
                          progress=lambda done, total: update(completed=done))
    timings = {"inference_s": time.perf_counter() - t0}
    update(description="saving beliefs")
    t0 = time.perf_counter()
    bdir = stage / "beliefs" / name
    bdir.mkdir(parents=True)
    for t, dt in enumerate(run.datatrees()):
        save_datatree(dt, bdir / f"attempt-{t}.nc")
    summary = run.summary(source="file", versions=versions, observations_file=observations)
    write_json(stage / "summary.json", summary)
    timings["save_s"] = time.perf_counter() - t0
    update(advance=1, description="figures")
    t0 = time.perf_counter()
    generate_run_figures(stage, load_beliefs(stage), engine=name)
    timings["figures_s"] = time.perf_counter() - t0
    write_json(stage / "timings.json", timings)
    update(advance=1, description="report")
    build_report(stage)
    return summary
