"""``probgrasp compare-models``: which model explains the touches (:mod:`probgrasp.compare_models`)."""

from __future__ import annotations

from pathlib import Path

import typer

from probgrasp.cli.common import (
    CLIError,
    engine_names,
    import_plugins,
    plugin_option,
    progress,
    scenario_from,
    setup_jax,
    versions,
)


def _model_names(text: str) -> list[str]:
    from probgrasp.models import available_models

    names = [n.strip() for n in text.split(",") if n.strip()]
    if len(names) < 2:
        raise CLIError(f"--models: give at least two models to compare, got {text!r}")
    for n in names:
        if n not in available_models():
            raise CLIError(f"--models: unknown model {n!r}; choose from {', '.join(available_models())}")
        if names.count(n) > 1:
            raise CLIError(f"--models: {n} given more than once")
    return names


# PSIS-LOO (arviz_stats 1.3) fits a generalised Pareto tail to floor(S / 5) of the S draws when
# S <= 225: it refuses a tail under 5 draws ("n_draws_tail must be at least 5") and a tail of 5
# gives a NaN Pareto k (measured for S = 25..29), so S >= 30
PSIS_MIN_DRAWS = 30


def _check_draws(draws: int, runs: int, why: str = "") -> None:
    """``runs`` runs of ``draws`` draws each must give PSIS-LOO its :data:`PSIS_MIN_DRAWS`."""
    if draws * runs < PSIS_MIN_DRAWS:
        need = -(-PSIS_MIN_DRAWS // runs)
        raise CLIError(f"--draws: PSIS-LOO needs at least {PSIS_MIN_DRAWS} posterior draws over the "
                       f"{runs} run(s){why}; give --draws >= {need}, got {draws}")


def compare_models_cmd(
    models: str = typer.Option(..., "--models", help="comma-separated models to compare, e.g. "
                               "paper,student-t,per-finger-bias,unknown-size (or a plugin's)"),
    observations: Path = typer.Option(None, "--observations", help="recorded attempts (CSV "  # noqa: B008
                                      "x,y,theta,d1,d2,touched1,touched2[,stable] or JSON); "
                                      "default: simulate them"),
    scenario: str = typer.Option("paper", help="shipped scenario name or a TOML file (gripper, "
                                 "sensor, prior; with simulated data also the grasps and true pose)"),
    simulate_from: str = typer.Option(None, "--simulate-from", help="model that simulates the "
                                      "readings at the scenario's offline grasps and true pose "
                                      "(default: the scenario's model); not with --observations"),
    seed: int = typer.Option(None, help="PRNG seed of the simulated readings and the engine "
                             "(default: the scenario's)"),
    engine: str = typer.Option("smc", help="evidence engine: smc (any model) or grid (pose-only "
                               "models), or a plugin's with has_evidence"),
    replicates: int = typer.Option(4, help="independent runs per model (the evidence's error bar; "
                                   "an exact engine runs once)"),
    particles: int = typer.Option(None, help="particle count (default: the scenario's)"),
    draws: int = typer.Option(1000, help="posterior draws per replicate for PSIS-LOO (at least "
                              f"{PSIS_MIN_DRAWS} over all replicates)"),
    out: Path = typer.Option("runs/compare-models", help="run directory to write"),  # noqa: B008
    force: bool = typer.Option(False, "--force", help="replace an existing run directory"),
    plugin: list[str] = plugin_option(),  # noqa: B008
):
    """Which model explains the touches? Fit every model to the same attempts and rank them by
    evidence (log Bayes factors, posterior model probabilities) and PSIS-LOO."""
    from probgrasp.plugins import write_plugins_json
    from probgrasp.rundir import RunDir, check_destination, check_writable, staged_run_dir

    plugins = import_plugins(plugin)
    sc = scenario_from(scenario, particles=particles)
    model_names = _model_names(models)
    if observations is not None and simulate_from is not None:
        raise CLIError("--simulate-from: not with --observations (the readings come from the file)")
    if replicates < 1:
        raise CLIError(f"--replicates: must be >= 1, got {replicates}")
    _check_draws(draws, replicates)  # each run gives --draws draws: at most --replicates runs
    (name,) = engine_names(engine, "--engine", single=True)
    if simulate_from is not None:
        from probgrasp.models import available_models

        if simulate_from not in available_models():
            raise CLIError(f"--simulate-from: unknown model {simulate_from!r}; choose from "
                           f"{', '.join(available_models())}")
    check_destination(out, force=force)
    check_writable(out)
    recording = None
    if observations is not None:
        from probgrasp.models.recorded import read_observations  # light: a bad file imports no JAX

        recording = read_observations(observations)  # ObservationFileError: FILE:LINE: column: what
        for warning in recording.check_physics(sc):  # an impossible reading: FILE:LINE: column: what
            typer.echo(f"warning: {warning}", err=True)
    setup_jax()  # the checks above are light; the engines import JAX
    from probgrasp.inference.engines import make_engine
    from probgrasp.inference.studies.model_comparison import check_engine
    from probgrasp.models import get_model

    model_objs = [get_model(n) for n in model_names]
    for m in model_objs:  # every refusal is one line before any work
        try:
            e = make_engine(name, m, sc)
            check_engine(e)
        except ValueError as err:
            raise CLIError(f"--engine: {name}: {m.name}: {str(err).split(': ', 1)[-1]}") from None
        if e.kind == "exact":  # an exact engine runs once, whatever --replicates says
            _check_draws(draws, 1, f" ({name} is exact: it runs once)")
    seed = sc.seed if seed is None else seed
    from probgrasp.compare_models import run_compare_models

    with progress() as bar, staged_run_dir(out, force=force) as stage:
        task = bar.add_task(f"{sc.name}: {len(model_objs)} models with {name}", total=len(model_objs) + 1)
        write_plugins_json(stage, plugins)
        doc = run_compare_models(model_objs, sc, name, stage, observations=observations,
                                 recording=recording, simulate_from=simulate_from, seed=seed,
                                 replicates=replicates, draws=draws, versions=versions(),
                                 progress=lambda **kw: bar.update(task, **kw))
    _print_table(doc)
    typer.echo(f"run directory: {out}  (model_comparison.json, report: {RunDir(out).report_html})")


def _print_table(doc: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    from probgrasp.reports.model_comparison import main_table

    t = Table(title=f"{doc['scenario']}: {doc['n_attempts']} attempt(s), engine {doc['engine']}, "
                    f"{doc['replicates']} replicate(s), uniform model prior")
    header, rows = main_table(doc["records"])  # the report's table, the same cells
    for col in header:
        t.add_column(col)
    for row in rows:
        t.add_row(*row)
    Console(width=160).print(t)
    for n in doc["notes"]:
        typer.echo(f"note: {n}")
