"""``probgrasp sweep``: a study over scenario settings on Dask distributed (:mod:`probgrasp.sweep`)."""

from __future__ import annotations

from pathlib import Path

import typer

from probgrasp.cli.common import CLIError, import_plugins, plugin_option, progress, setup_jax


def _worker_specs(records) -> list[str]:
    """Plugin specs a worker can import: files by absolute path, modules by name."""
    return [r["path"] or r["spec"] for r in records]


def sweep(
    file: Path = typer.Argument(help="the sweep file (TOML): base scenario, axes, engines, seeds, task",  # noqa: B008
                                metavar="FILE"),
    out: Path = typer.Option("runs/sweep", help="run directory to write"),  # noqa: B008
    scheduler: str = typer.Option(None, help="address of a running `dask scheduler` (tcp://HOST:PORT); "
                                  "default: a local cluster"),
    workers: int = typer.Option(None, help="local worker processes (default: the CPU count); with "
                                "--scheduler, wait until this many workers have joined"),
    resume: bool = typer.Option(False, "--resume", help="continue a sweep in --out: finished units "
                                "are not recomputed"),
    force: bool = typer.Option(False, "--force", help="replace an existing run directory"),
    plugin: list[str] = plugin_option(),  # noqa: B008
):
    """Run a sweep file's units on Dask (a local cluster or --scheduler) into a run directory.

    One unit is a sweep point x an engine x a chunk of seeds (and of episodes for the closed
    loop); each finished unit is written at once, so --resume recomputes nothing finished.
    Writes results.parquet (one column per axis, then engine, seed, attempt, metric, site,
    value), sweep.json (units, workers, compile and run time per unit) and report.html.
    """
    if workers is not None and workers < 1:
        raise CLIError(f"--workers: must be >= 1, got {workers}")
    if force and resume:
        raise CLIError("--force and --resume: choose one")
    if not file.is_file():
        raise CLIError(f"FILE: {file}: no such file")
    records = import_plugins(plugin)
    from probgrasp.inference.studies.sweep import SweepError, load_sweep
    from probgrasp.rundir import RunDir, check_destination, check_writable, output_errors
    from probgrasp.sweep import SweepRunError, run_sweep

    try:
        spec = load_sweep(file)
    except SweepError as e:
        raise CLIError(f"{file}: {e}") from None
    manifest = RunDir(out).manifest_file
    if resume and not manifest.is_file():
        raise CLIError(f"--resume: {out} has no sweep to resume ({manifest.name} missing)")
    check_destination(out, force=force, resume=resume)
    check_writable(out)
    from probgrasp.inference.studies.sweep import sweep_units

    n_units = len(sweep_units(spec))
    from probgrasp.plugins import write_plugins_json

    setup_jax()  # before run_sweep imports JAX
    with progress() as bar, output_errors(out):
        task = bar.add_task(f"sweep {file.name}: {n_units} units", total=n_units)

        def on_progress(done, total, label):
            bar.update(task, completed=done, total=total, description=f"sweep: {label}")

        try:
            summary = run_sweep(spec, out, scheduler=scheduler, workers=workers, resume=resume,
                                force=force, plugins=_worker_specs(records), progress=on_progress)
        except SweepRunError as e:
            raise CLIError(str(e)) from None
        write_plugins_json(out, records)
    t = summary["unit_timings"]
    ups = summary["units_per_s"]
    comp = sorted(x["compile_s"] for x in t)
    run = sorted(x["run_s"] for x in t)
    typer.echo(f"{summary['units']} units: {summary['computed']} computed, {summary['reused']} reused"
               + (f", on {summary['workers']} worker(s) ({summary['scheduler']}) in "
                  f"{summary['compute_s']:.1f} s ({ups:.3g} units/s; cluster start-up "
                  f"{summary['startup_s']:.1f} s before)" if summary["computed"] else "")
               + f"; per unit compile {comp[len(comp) // 2]:.2f} s, run {run[len(run) // 2]:.2f} s (median)")
    typer.echo(f"run directory: {out}  (results.parquet: {summary['rows']} rows, "
               f"report: {RunDir(out).report_html})")
