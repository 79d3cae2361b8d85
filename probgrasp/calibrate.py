"""``probgrasp calibrate``: simulation-based calibration of one engine into a run directory
(:func:`probgrasp.inference.studies.calibration.run_sbc`, its figure and report)."""

from __future__ import annotations

from pathlib import Path

from probgrasp.rundir import RunDir

__all__ = ["run_calibrate"]


def run_calibrate(sc, name: str, stage: Path, *, replications: int, draws: int, attempts: int,
                  progress=None):
    """SBC of engine ``name`` on scenario ``sc``, written into the run directory ``stage``.

    Writes ``scenario.toml``, ``sbc.json``, ``figures/sbc.png`` and the report.  ``attempts``
    fixed grasps (1 or 2) per replication; ``progress(completed=, total=)`` is called as
    replications finish.  Returns the :class:`SBCResult`.
    """
    import jax

    from probgrasp.inference.studies.calibration import DEFAULT_GRASPS, run_sbc
    from probgrasp.models import get_model
    from probgrasp.reports.figures import plot_sbc

    update = progress or (lambda **_: None)

    def on_progress(done, total=None, *_):
        update(completed=done, total=total or replications)

    result = run_sbc(name, get_model(sc.model), sc, replications=replications, num_draws=draws,
                     grasps=DEFAULT_GRASPS["one" if attempts == 1 else "two"],
                     rng_key=jax.random.key(sc.seed), progress=on_progress)
    run = RunDir(stage)
    run.write_text(run.scenario_file, sc.to_toml())
    from probgrasp.report import build_report
    from probgrasp.reports.datatree import package_versions

    run.write_record("calibrate", {**result.to_dict(), "versions": package_versions()})
    run.figures_dir.mkdir()
    plot_sbc(result, run.figure_file("sbc"))
    build_report(stage)
    return result
