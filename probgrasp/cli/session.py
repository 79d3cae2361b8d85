"""``probgrasp session ...``: a robot program drives the grasp loop, one step a process.

The measurements come from outside the package, so nothing a session writes claims to know the
true pose or the true stability.  See :mod:`probgrasp.session` for the session
directory and its crash and concurrency guarantees.

``plan`` and ``observe`` take the session's lock before JAX is imported, so a busy or unwritable
session is refused at once (one line, exit 2, before any heavy import).  They build the engine,
so they load the session's recorded plugins (the user's own files, recorded when they created
the session), each only when its sha256 still matches; ``show`` builds no engine and loads no
plugin: it reads the session's files alone.
"""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path

import typer

from probgrasp.cli.common import (
    ENGINES_HELP,
    CLIError,
    add_command,
    check_engines_fit,
    engine_names,
    import_plugins,
    plugin_option,
    scenario_from,
    setup_jax,
)

app = typer.Typer(no_args_is_help=True, rich_markup_mode=None,
                  help="Drive the grasp loop from a robot program, one step at a time: "
                       "new, plan, observe, show (each step may be a separate process).")


def _load_session_plugins(directory: Path) -> None:
    from probgrasp.plugins import load_recorded_plugins

    load_recorded_plugins(directory)  # a changed file is refused (PluginError naming it)


@contextlib.contextmanager
def _locked(directory: Path):
    """The session's lock, taken before any heavy import: a busy or unwritable session is one
    line and exit 2 here, without importing what the error contract's check would import."""
    from probgrasp.rundir import RunDir, RunDirError

    run = RunDir(directory)
    with contextlib.ExitStack() as stack:
        if run.session_file.is_file():  # otherwise read_session names what is missing
            try:
                stack.enter_context(run.lock())
            except RunDirError as e:
                typer.echo(f"error: session {e}", err=True)
                raise typer.Exit(2) from None
        yield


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


def _session_record(directory: Path) -> dict:
    """The session's committed record, validated with light modules only
    (:func:`probgrasp.rundir.read_session`): a directory that is not a session is refused before
    JAX is imported."""
    from probgrasp.rundir import read_session

    return read_session(directory)  # SessionError: one line naming what is wrong


def _check_reading(directory: Path, rec: dict, distance, touched) -> None:
    """A reading beyond the stroke of the session's gripper, refused before any heavy import
    (:func:`probgrasp.models.physics.check_reading`, which the session's update applies too)."""
    from probgrasp.models.physics import MeasurementError, check_reading, stroke
    from probgrasp.models.scenario import Scenario, ScenarioError

    try:  # a scenario whose model is a plugin's is not known yet: the update checks it
        sc = Scenario.from_toml(rec["scenario"])
    except (ScenarioError, KeyError, TypeError):
        return
    try:
        check_reading(distance, touched, stroke(sc))
    except MeasurementError as e:
        raise CLIError(f"session {directory}: {e}") from None


def _echo_json(data, *, indent=None) -> None:
    typer.echo(json.dumps(data, indent=indent, allow_nan=False))


def session_new(
    directory: Path = typer.Argument(help="session directory to create", metavar="DIR"),  # noqa: B008
    scenario: str = typer.Option("paper", help="shipped scenario name or a TOML file"),
    engine: str = typer.Option("smc", help="belief engine: " + ENGINES_HELP),
    seed: int = typer.Option(None, help="PRNG seed (default: the scenario's)"),
    particles: int = typer.Option(None, help="particle count (default: the scenario's)"),
    force: bool = typer.Option(False, "--force", help="replace an existing session"),
    plugin: list[str] = plugin_option(),  # noqa: B008
):
    """Create a grasp session in DIRECTORY: the prior belief, saved, ready for `session plan`."""
    plugins = import_plugins(plugin)
    sc = scenario_from(scenario, seed=seed, particles=particles)
    (name,) = engine_names(engine, "--engine", single=True)
    from probgrasp.rundir import check_writable

    check_writable(directory)
    fitted = check_engines_fit([name], sc, "--engine")
    from probgrasp.session import GraspSession

    s = GraspSession.create(directory, sc, fitted[name], seed=sc.seed, plugins=plugins, force=force)
    _echo_json(s.header())


def session_plan(directory: Path = typer.Argument(help="a session directory", metavar="DIR")):  # noqa: B008
    """Print the next grasp as one JSON line {"attempt", "grasp", "p_stable", "stop", "reason"}
    (Alg. 2 on the current belief; stop: the last grasp is believed stable, was observed stable,
    or the attempt cap is reached -- then grasp is the one to lift at)."""
    with _locked(directory):
        _session_record(directory)
        setup_jax()
        from probgrasp.session import GraspSession, plan_line

        _load_session_plugins(directory)
        plan = plan_line(GraspSession.load(directory).plan())
    _echo_json(plan)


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
    force: bool = typer.Option(False, "--force", help="record an attempt after the loop has stopped"),
):
    """Record the readings of the planned grasp (or of --grasp) and update the belief; prints the
    attempt as one JSON line (unexplained: no pose the engine holds explains the reading; null
    for an engine that does not record it)."""
    with _locked(directory):  # first: a busy session is refused before the options
        d1, d2 = _distance(d1, "--d1"), _distance(d2, "--d2")
        t1, t2 = _flag(touched1, "--touched1"), _flag(touched2, "--touched2")
        s_obs = _flag(stable, "--stable")
        g = _grasp(grasp)
        _check_reading(directory, _session_record(directory), (d1, d2), (t1, t2))
        setup_jax()  # the checks above are light: a refusal imports no JAX
        from probgrasp.models import MeasurementError
        from probgrasp.session import GraspSession, observe_line

        _load_session_plugins(directory)
        s = GraspSession.load(directory)
        try:
            row = s.observe(d1, d2, touched1=t1, touched2=t2, stable=None if s_obs is None else int(s_obs),
                            grasp=g, force=force)
        except MeasurementError as e:  # an impossible reading: "<field>: <what>"
            raise CLIError(f"session {directory}: {e}") from None
        line = observe_line(s, row)
        from probgrasp.models.physics import radians_warning

        # the grasps the robot reported (--grasp) in degrees? every one of three or more within
        # [-pi, pi] says not (fewer: a grasp aligned with the object reads a small angle in degrees)
        given = [a["grasp"][2] for a in s.history if not a.get("planned")]
        warning = (radians_warning(given, f"session {directory}", "--grasp theta")
                   if len(given) >= 3 else None)
    if warning:
        typer.echo(f"warning: {warning}", err=True)
    _echo_json(line)


def session_show(directory: Path = typer.Argument(help="a session directory", metavar="DIR")):  # noqa: B008
    """Print the session's history, current belief and status as JSON (from its files alone: no
    engine is built, no plugin loaded)."""
    _session_record(directory)  # light: a directory that is not a session imports no JAX
    setup_jax()
    from probgrasp.session import show_session

    _echo_json(show_session(directory), indent=1)


for _fn, _name in ((session_new, "new"), (session_plan, "plan"), (session_observe, "observe"),
                   (session_show, "show")):
    add_command(app, _fn, _name)
