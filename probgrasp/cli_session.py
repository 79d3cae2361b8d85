"""``probgrasp infer`` (a recorded sequence) and ``probgrasp session ...`` (a robot, step by step).

Both take measurements from outside the package, so nothing they write claims to know the true
pose or the true stability.  See :mod:`probgrasp.session` for the session directory
and its crash and concurrency guarantees.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import typer

from probgrasp.cli import (
    CLIError,
    _check_engines_fit,
    _check_memory,
    _engine_names,
    _load,
    _plugin_option,
    _plugins,
    _progress,
    _setup_jax,
    _versions,
    app,
)

session_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None,
                          help="Drive the grasp loop from a robot program, one step at a time: "
                               "new, plan, observe, show (each step may be a separate process).")
app.add_typer(session_app, name="session")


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
            "—" if a.get("stable") is None else str(a["stable"]),
            ", ".join(f"{a['belief_mean'][s]:.2f}" for s in sites),
            ", ".join(f"{a['belief_sd'][s]:.2f}" for s in sites),
            "—" if a.get("mass_theta0_positive") is None else f"{a['mass_theta0_positive']:.2f}",
            f"{a['p_stable']:.3f}",
            "—" if a.get("log_evidence") is None else f"{a['log_evidence']:.2f}",
        )
    Console(width=160).print(t)


@app.command()
def infer(
    observations: Path = typer.Option(..., "--observations", help="recorded attempts: CSV with header "  # noqa: B008
                                      "x,y,theta,d1,d2,touched1,touched2[,stable] or a JSON list "
                                      "of objects with those keys (theta in degrees)"),
    scenario: str = typer.Option("paper", help="shipped scenario name or a TOML file (the gripper, "
                                 "sensor and prior the data were recorded with)"),
    engine: str = typer.Option("smc", help="belief engine: pf-paper, pf-bayes, smc, nuts, grid, or a "
                               "plugin's"),
    seed: int = typer.Option(None, help="PRNG seed (default: the scenario's)"),
    particles: int = typer.Option(None, help="particle count (default: the scenario's)"),
    out: Path = typer.Option("runs/infer", help="run directory to write"),  # noqa: B008
    force: bool = typer.Option(False, "--force", help="replace an existing run directory"),
    plugin: list[str] = _plugin_option(),  # noqa: B008
):
    """Update the belief on recorded measurements, attempt by attempt, and write a run directory
    with the beliefs, summary.json and a report (no ground truth is assumed)."""
    _setup_jax()
    from probgrasp.models import read_observations
    from probgrasp.plugins import write_plugins_json
    from probgrasp.rundir import check_destination, check_writable, staged_run_dir, write_json

    plugins = _plugins(plugin)
    sc = _load(scenario, seed=seed, particles=particles)
    recording = read_observations(observations)  # ObservationFileError: FILE:LINE: column: what
    (name,) = _engine_names(engine, "--engine", single=True)
    check_destination(out, force=force)
    fitted = _check_engines_fit([name], sc, "--engine")
    check_writable(out)
    n = len(recording)
    _check_memory(sc, [(name, fitted[name], {"planning": False, "beliefs": n + 1})])
    from probgrasp.inference.session import infer_recording
    from probgrasp.models import get_model, latent_sites, write_observations
    from probgrasp.report import build_report, run_figures
    from probgrasp.reports.datatree import recorded_datatrees
    from probgrasp.reports.io import save_datatree
    from probgrasp.rundir import RunDir
    from probgrasp.summary import recorded_summary

    model = get_model(sc.model)
    with _progress() as bar, staged_run_dir(out, force=force) as stage:
        task = bar.add_task(f"{sc.name}: {name} on {n} recorded attempts", total=n + 3)
        write_plugins_json(stage, plugins)
        (stage / "scenario.toml").write_text(sc.to_toml())
        write_observations(stage / "observations.csv", recording.grasp, recording.distance,
                           recording.touched, recording.stable)
        t0 = time.perf_counter()
        run = infer_recording(recording, fitted[name], model, sc, seed=sc.seed,
                              progress=lambda done, total: bar.update(task, completed=done))
        timings = {"inference_s": time.perf_counter() - t0}
        bar.update(task, description="saving beliefs")
        t0 = time.perf_counter()
        layout = RunDir(stage)
        layout.belief_dir(name).mkdir(parents=True)
        for t, dt in enumerate(recorded_datatrees(run)):
            save_datatree(dt, layout.belief_file(name, t))
        summary = recorded_summary("infer", run.engine, sc, run.seed, latent_sites(model, sc), run.attempts,
                                   versions=_versions(), observations_file=observations)
        write_json(stage / "summary.json", summary)
        timings["save_s"] = time.perf_counter() - t0
        bar.update(task, advance=1, description="figures")
        t0 = time.perf_counter()
        run_figures(stage, engine=name)
        timings["figures_s"] = time.perf_counter() - t0
        write_json(stage / "timings.json", timings)
        bar.update(task, advance=1, description="report")
        build_report(stage)
    _print_recorded(summary)
    typer.echo(f"run directory: {out}  (summary.json, beliefs/{name}/, report: {out / 'report.html'})")


# --- session ------------------------------------------------------------------------------------


def _load_session_plugins(directory: Path) -> None:
    from probgrasp.plugins import load_recorded_plugins

    load_recorded_plugins(directory, warn=lambda msg: typer.echo(f"warning: {msg}", err=True))


def _flag(text, option: str):
    from probgrasp.models.recorded import parse_flag

    if text is None:
        return None
    try:
        return parse_flag(text, option)
    except ValueError as e:
        raise CLIError(f"{option}: {e}") from None


def _distance(value: float, option: str) -> float:
    if not math.isfinite(value):
        raise CLIError(f"{option}: must be finite, got {value}")
    if value < 0:
        raise CLIError(f"{option}: a distance must be >= 0, got {value:g}")
    return value


def _grasp(text):
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise CLIError(f"--grasp: expected x,y,theta (three comma-separated numbers), got {text!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise CLIError(f"--grasp: expected numbers x,y,theta, got {text!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise CLIError(f"--grasp: must be finite, got {text!r}")
    return vals


def _existing_session(directory: Path) -> None:
    from probgrasp.session import read_session

    read_session(directory)  # SessionError: one line naming what is wrong


def _echo_json(data, *, indent=None) -> None:
    typer.echo(json.dumps(data, indent=indent, allow_nan=False))


@session_app.command("new")
def session_new(
    directory: Path = typer.Argument(help="session directory to create", metavar="DIR"),  # noqa: B008
    scenario: str = typer.Option("paper", help="shipped scenario name or a TOML file"),
    engine: str = typer.Option("smc", help="belief engine: pf-paper, pf-bayes, smc, nuts, grid, or a "
                               "plugin's"),
    seed: int = typer.Option(None, help="PRNG seed (default: the scenario's)"),
    particles: int = typer.Option(None, help="particle count (default: the scenario's)"),
    force: bool = typer.Option(False, "--force", help="replace an existing session"),
    plugin: list[str] = _plugin_option(),  # noqa: B008
):
    """Create a grasp session in DIRECTORY: the prior belief, saved, ready for `session plan`."""
    _setup_jax()
    plugins = _plugins(plugin)
    sc = _load(scenario, seed=seed, particles=particles)
    (name,) = _engine_names(engine, "--engine", single=True)
    fitted = _check_engines_fit([name], sc, "--engine")
    from probgrasp.rundir import check_writable

    check_writable(directory)
    from probgrasp.session import GraspSession

    s = GraspSession.create(directory, sc, fitted[name], seed=sc.seed, plugins=plugins, force=force)
    _echo_json({"session": str(directory), "scenario": sc.name, "model": sc.model, "engine": name,
                "seed": s.seed, "max_attempts": sc.loop.max_attempts})


@session_app.command("plan")
def session_plan(directory: Path = typer.Argument(help="a session directory", metavar="DIR")):  # noqa: B008
    """Print the next grasp as one JSON line {"attempt", "grasp", "p_stable", "stop", "reason"}
    (Alg. 2 on the current belief; stop: the last grasp is believed stable, was observed stable,
    or the attempt cap is reached -- then grasp is the one to lift at)."""
    _setup_jax()
    _existing_session(directory)
    from probgrasp.session import GraspSession, session_lock

    with session_lock(directory):
        _load_session_plugins(directory)
        plan = GraspSession.load(directory).plan()
    _echo_json({k: plan[k] for k in ("attempt", "grasp", "p_stable", "stop", "reason")})


@session_app.command("observe")
def session_observe(
    directory: Path = typer.Argument(help="a session directory", metavar="DIR"),  # noqa: B008
    d1: float = typer.Option(..., "--d1", help="contact distance of finger 1 (>= 0)"),
    d2: float = typer.Option(..., "--d2", help="contact distance of finger 2 (>= 0)"),
    touched1: str = typer.Option("1", "--touched1", help="finger 1 reported a contact: 0 or 1"),
    touched2: str = typer.Option("1", "--touched2", help="finger 2 reported a contact: 0 or 1"),
    stable: str = typer.Option(None, "--stable", help="observed outcome of lifting at this grasp: 0 or 1 "
                               "(omit when the robot did not lift)"),
    grasp: str = typer.Option(None, "--grasp", help="x,y,theta the robot executed, when not the planned "
                              "grasp (theta in degrees)"),
):
    """Record the readings of the planned grasp (or of --grasp) and update the belief; prints the
    attempt as one JSON line."""
    _setup_jax()
    d1, d2 = _distance(d1, "--d1"), _distance(d2, "--d2")
    t1, t2 = _flag(touched1, "--touched1"), _flag(touched2, "--touched2")
    s_obs = _flag(stable, "--stable")
    g = _grasp(grasp)
    _existing_session(directory)
    from probgrasp.session import GraspSession, session_lock

    with session_lock(directory):
        _load_session_plugins(directory)
        s = GraspSession.load(directory)
        row = s.observe(d1, d2, touched1=t1, touched2=t2, stable=None if s_obs is None else int(s_obs),
                        grasp=g)
        status = s.status()
    _echo_json({"attempt": row["attempt"], "grasp": row["grasp"], "belief_mean": row["belief_mean"],
                "belief_sd": row["belief_sd"], "p_stable": row["p_stable"], **status})


@session_app.command("show")
def session_show(directory: Path = typer.Argument(help="a session directory", metavar="DIR")):  # noqa: B008
    """Print the session's history, current belief and status as JSON."""
    _setup_jax()
    _existing_session(directory)
    from probgrasp.session import GraspSession

    _load_session_plugins(directory)
    _echo_json(GraspSession.load(directory).show(), indent=1)
