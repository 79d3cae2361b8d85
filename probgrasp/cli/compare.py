"""``probgrasp compare``: engines against the grid posterior (:mod:`probgrasp.compare`)."""

from __future__ import annotations

from pathlib import Path

import typer

from probgrasp.cli.common import (
    CLIError,
    check_engines_fit,
    check_memory,
    engine_names,
    import_plugins,
    plugin_option,
    progress,
    scenario_from,
    versions,
)
from probgrasp.memory import host_devices


def compare(
    scenario: str = typer.Option("paper", help="shipped scenario name or a TOML file"),
    engines: str = typer.Option("pf-paper,pf-bayes,smc,nuts,grid", help="comma-separated engines"),
    seeds: int = typer.Option(16, help="closed-loop episodes per engine (0: offline only)"),
    replicates: int = typer.Option(4, help="independent runs of PF/SMC (the 'chains' of R-hat)"),
    seed: int = typer.Option(None, help="PRNG seed (default: the scenario's)"),
    particles: int = typer.Option(None, help="particle count of PF and SMC"),
    out: Path = typer.Option("runs/compare", help="run directory to write"),  # noqa: B008
    force: bool = typer.Option(False, "--force", help="replace an existing run directory"),
    resume: bool = typer.Option(False, "--resume", help="continue an interrupted run in --out"),
    plugin: list[str] = plugin_option(),  # noqa: B008
):
    """Compare engines against the grid posterior: offline sequence and closed loop."""
    from probgrasp.plugins import write_plugins_json
    from probgrasp.rundir import RunDir, check_destination, check_writable, output_errors

    plugins = import_plugins(plugin)
    sc = scenario_from(scenario, seed=seed, particles=particles)
    names = engine_names(engines)
    if seeds < 0:
        raise CLIError(f"--seeds: must be >= 0, got {seeds}")
    if replicates < 2:
        raise CLIError(f"--replicates: must be >= 2 (R-hat needs chains), got {replicates}")
    if force and resume:
        raise CLIError("--force and --resume: choose one")
    if resume and not RunDir(out).partial_dir.is_dir():  # compare writes OUT/partial/ first of all
        raise CLIError(f"--resume: {out} has no interrupted run to resume")
    check_destination(out, force=force, resume=resume)
    check_writable(out)
    fitted = check_engines_fit(names, sc)
    runs = []  # the offline sequence vmaps the replicates; the closed loop runs episodes side by side
    for n, e in fitted.items():
        runs.append((n, e, {"planning": False, "populations": replicates if e.jittable else 1}))
        if seeds > 0:
            runs.append((n, e, {"populations": host_devices() if e.jittable else 1}))
    check_memory(sc, runs)
    from probgrasp.compare import run_compare

    with progress() as bar, output_errors(out):
        task = bar.add_task(f"{sc.name}: compare", total=None)

        def on_progress(what, done=None, total=None):
            bar.update(task, description=what, completed=done, total=total)

        table = run_compare(sc, names, out, seeds=seeds, replicates=replicates, force=force,
                            resume=resume, progress=on_progress, versions=versions())
        write_plugins_json(out, plugins)  # after run_compare: --force empties out first
    from rich.console import Console

    Console(width=200).print(table)
    typer.echo(f"run directory: {out}  (comparison.json, report: {RunDir(out).report_html})")
