"""``probgrasp demo``: the paper's demonstration (:mod:`probgrasp.demo`) into a run directory."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import typer

from probgrasp.cli.common import (
    ENGINES_HELP,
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


def demo(
    scenario: str = typer.Option("paper", help="shipped scenario name or a TOML file"),
    engine: str = typer.Option("pf-paper", help="belief engine: " + ENGINES_HELP),
    seed: int = typer.Option(None, help="PRNG seed (default: the scenario's)"),
    particles: int = typer.Option(None, help="particle count (default: the scenario's)"),
    out: Path = typer.Option("runs/demo", help="run directory to write"),  # noqa: B008
    force: bool = typer.Option(False, "--force", help="replace an existing run directory"),
    plugin: list[str] = plugin_option(),  # noqa: B008
    planner: str = typer.Option(None, help="grasp planner: paper (Alg. 2), info-gain, lookahead "
                                "(default: the scenario's planner.kind); docs/planning.md"),
    stop: str = typer.Option(None, help="stop rule: threshold (paper) or decision (default: the "
                             "scenario's stability.stop)"),
):
    """Run the paper's demonstration (Sec. IV) and write a run directory with a report."""
    from probgrasp.plugins import write_plugins_json
    from probgrasp.reports.figure_pool import cpu_mark, figure_pool, figure_workers
    from probgrasp.rundir import RunDir, check_destination, check_writable, staged_run_dir

    mark = cpu_mark()  # whether a second CPU is free is read over the light checks
    plugins = import_plugins(plugin)
    sc = scenario_from(scenario, seed=seed, particles=particles, planner=planner, stop=stop)
    check_destination(out, force=force)
    (name,) = engine_names(engine, "--engine", single=True)
    try:
        workers = figure_workers(mark)
    except ValueError as e:
        raise CLIError(str(e)) from None
    with contextlib.ExitStack() as stack:
        # started before the heavy checks and the episode: its process imports the figure
        # libraries meanwhile (on a second CPU; JAX's import, the episode and the saving leave it
        # mostly idle); a refusal below stops it at once (FigurePool)
        pool = stack.enter_context(figure_pool(workers, programs=True)) if workers else None
        fitted = check_engines_fit([name], sc, "--engine")
        check_writable(out)
        check_memory(sc, [(name, fitted[name], {})])
        from probgrasp.demo import run_demo
        from probgrasp.report import build_report_beside, run_figures

        bar = stack.enter_context(progress())
        stage = stack.enter_context(staged_run_dir(out, force=force))
        if pool is not None:  # on an error, stopped before the staged directory is removed: it
            # may be writing the beliefs there
            stack.push(lambda exc_type, exc, tb: pool.stop() if exc_type is not None else None)
        task = bar.add_task(f"{sc.name}: closed loop with {name}", total=3)
        write_plugins_json(stage, plugins)
        t0 = time.perf_counter()
        # with a pool, the beliefs are written there while this process draws the figures
        # (inference_and_save_s then holds handing them over; figures_s their writing)
        result = run_demo(sc, name, sc.seed, stage, versions=versions(), pool=pool)
        timings = {"episode_s": result["episode_s"], "inference_and_save_s": time.perf_counter() - t0}
        bar.update(task, advance=1, description="figures")
        t0 = time.perf_counter()
        if result["beliefs"] is None:
            result["wait_saved"]()  # the figures read the files
        run_figures(stage, engine=name, pool=pool, beliefs=result["beliefs"], prepare_report=True)
        result["wait_saved"]()
        timings["figures_s"] = time.perf_counter() - t0
        run = RunDir(stage)
        run.write_json(run.timings_file, timings)  # the report shows the phases before it
        bar.update(task, advance=1, description="report")
        t0 = time.perf_counter()
        build_report_beside(stage, pool, [p["spec"] for p in plugins])
        timings["report_s"] = time.perf_counter() - t0
        run.write_json(run.timings_file, timings)
        bar.update(task, advance=1)
    _print_attempts(result["summary"], sc.stability.outcome)
    typer.echo(f"run directory: {out}  (report: {RunDir(out).report_html})")


def _print_attempts(summary: dict, outcome: str) -> None:
    from rich.console import Console
    from rich.table import Table

    sites = summary["sites"]
    t = Table(title=f"{summary['scenario_name']} / {summary['engine']} / seed {summary['seed']}")
    # p_stable is P(S|G_t) of the grasp just made under the belief after attempt t's update
    # (the stop test); planned_p_stable is the planner's value for it, under the belief before
    for col in ("attempt", "grasp (x, y, θ)", "d1, d2", "belief mean", "belief sd", "P(θ0>0)",
                "planned P(S)", "P(S) after update", "simulated lift"):
        t.add_column(col)
    for a in summary["attempts"]:
        t.add_row(
            str(a["attempt"]),
            ", ".join(f"{v:.2f}" for v in a["grasp"]),
            ", ".join(f"{d:.3f}" if h else "miss" for d, h in zip(a["distance"], a["touched"], strict=True)),
            ", ".join(f"{a['belief_mean'][s]:.2f}" for s in sites),
            ", ".join(f"{a['belief_sd'][s]:.2f}" for s in sites),
            f"{a['mass_theta0_positive']:.2f}",
            f"{a['planned_p_stable']:.3f}" if a.get("planned_p_stable") is not None else "—",
            f"{a['p_stable']:.3f}",
            "held" if a["true_outcome"] else "failed",
        )
    Console(width=160).print(t)
    verdict = ("believed stable" if summary["believed_stable"]
               else "NOT believed stable within the attempt cap")
    typer.echo(f"{verdict} after {summary['n_attempts']} attempt(s); the simulated lift there at the "
               f"true pose ({outcome} outcome model): {'held' if summary['truly_stable'] else 'failed'}")
