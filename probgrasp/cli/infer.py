"""``probgrasp infer``: the belief on a recorded sequence (:mod:`probgrasp.infer`).

It takes measurements from outside the package, so nothing it writes claims to know the true
pose or the true stability.
"""

from __future__ import annotations

from pathlib import Path

import typer

from probgrasp.cli.common import (
    ENGINES_HELP,
    check_engines_fit,
    check_memory,
    engine_names,
    import_plugins,
    plugin_option,
    progress,
    scenario_from,
    versions,
)


def _print_recorded(summary: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    sites = summary["sites"]
    t = Table(title=f"{summary['scenario_name']} / {summary['engine']} / recorded data "
                    f"({summary['n_attempts']} attempts)")
    for col in ("attempt", "grasp (x, y, θ)", "d1, d2", "observed S", "belief mean", "belief sd",
                "P(θ0>0)", "P(S) after update", "log Z"):
        t.add_column(col)
    for a in summary["attempts"]:
        t.add_row(
            str(a["attempt"]), ", ".join(f"{v:.2f}" for v in a["grasp"]),
            ", ".join(f"{d:.3f}" if h else "miss" for d, h in zip(a["distance"], a["touched"], strict=True)),
            "—" if a.get("observed_stable") is None else str(a["observed_stable"]),
            ", ".join(f"{a['belief_mean'][s]:.2f}" for s in sites),
            ", ".join(f"{a['belief_sd'][s]:.2f}" for s in sites),
            "—" if a.get("mass_theta0_positive") is None else f"{a['mass_theta0_positive']:.2f}",
            f"{a['p_stable']:.3f}",
            "—" if a.get("log_evidence") is None else f"{a['log_evidence']:.2f}",
        )
    Console(width=160).print(t)
    unexplained = [str(a["attempt"]) for a in summary["attempts"] if a.get("unexplained")]
    if unexplained:  # the engine's EngineInfo.unexplained: no pose it held explains the reading
        typer.echo(f"unexplained reading at attempt {', '.join(unexplained)}: no pose the belief held "
                   "explains it; check the readings and the scenario's gripper, sensor and object")


def infer(
    observations: Path = typer.Option(..., "--observations", help="recorded attempts: CSV with header "  # noqa: B008
                                      "x,y,theta,d1,d2,touched1,touched2[,stable] or a JSON list "
                                      "of objects with those keys (theta in degrees)"),
    scenario: str = typer.Option("paper", help="shipped scenario name or a TOML file (the gripper, "
                                 "sensor and prior the data were recorded with)"),
    engine: str = typer.Option("smc", help="belief engine: " + ENGINES_HELP),
    seed: int = typer.Option(None, help="PRNG seed (default: the scenario's)"),
    particles: int = typer.Option(None, help="particle count (default: the scenario's)"),
    out: Path = typer.Option("runs/infer", help="run directory to write"),  # noqa: B008
    force: bool = typer.Option(False, "--force", help="replace an existing run directory"),
    plugin: list[str] = plugin_option(),  # noqa: B008
):
    """Update the belief on recorded measurements, attempt by attempt, and write a run directory
    with the beliefs, summary.json and a report (no ground truth is assumed)."""
    from probgrasp.plugins import write_plugins_json
    from probgrasp.rundir import RunDir, check_destination, check_writable, staged_run_dir

    plugins = import_plugins(plugin)
    sc = scenario_from(scenario, seed=seed, particles=particles)
    (name,) = engine_names(engine, "--engine", single=True)
    check_destination(out, force=force)
    check_writable(out)
    from probgrasp.models.recorded import read_observations  # light: a bad file imports no JAX

    recording = read_observations(observations)  # ObservationFileError: FILE:LINE: column: what
    for warning in recording.check_physics(sc):  # an impossible reading: FILE:LINE: column: what
        typer.echo(f"warning: {warning}", err=True)
    fitted = check_engines_fit([name], sc, "--engine")
    n = len(recording)
    check_memory(sc, [(name, fitted[name], {"planning": False, "beliefs": n + 1})])
    from probgrasp.infer import run_infer

    with progress() as bar, staged_run_dir(out, force=force) as stage:
        task = bar.add_task(f"{sc.name}: {name} on {n} recorded attempts", total=n + 3)
        write_plugins_json(stage, plugins)
        summary = run_infer(recording, sc, name, fitted[name], stage, observations=observations,
                            versions=versions(), progress=lambda **kw: bar.update(task, **kw))
    _print_recorded(summary)
    typer.echo(f"run directory: {out}  (summary.json, beliefs/{name}/, report: {RunDir(out).report_html})")
