"""``probgrasp report``: rebuild a run directory's report from the directory alone."""

from __future__ import annotations

from pathlib import Path

import typer

from probgrasp.cli.common import CLIError, import_plugins, plugin_option, setup_jax


def report(
    run_dir: Path = typer.Argument(  # noqa: B008
        help="a run directory written by demo/compare/calibrate/infer, or a grasp session directory"),
    plugin: list[str] = plugin_option(),  # noqa: B008
    trust_plugins: bool = typer.Option(
        False, "--trust-plugins",
        help="also load the plugins recorded in RUN_DIR/plugins.json (they are code: only for runs "
             "you made); a file whose sha256 differs from the recorded one is refused"),
):
    """Rebuild report.html and report.md from a saved run directory alone.

    Runs no code from RUN_DIR: the plugins recorded in RUN_DIR/plugins.json are loaded only with
    --trust-plugins (after any --plugin given, which may stand in for a recorded file that has
    moved), and only when their sha256 matches.
    """
    if not run_dir.is_dir():
        raise CLIError(f"RUN_DIR: {run_dir} is not a directory")
    import_plugins(plugin)
    if trust_plugins:
        from probgrasp.plugins import load_recorded_plugins

        setup_jax()  # before a plugin imports jax
        load_recorded_plugins(run_dir, replacements=bool(plugin))
    from probgrasp.rundir import RunDir

    run = RunDir(run_dir)
    if not run.session_file.is_file():  # build_report's first checks, before any heavy import
        if run.scenario_file.is_file():
            run.read_scenario()
        run.kind()
    setup_jax()
    if run.session_file.is_file():  # a grasp session: its views from the committed steps
        from probgrasp.inference.engines import available_engines
        from probgrasp.rundir import read_session
        from probgrasp.session import GraspSession, session_lock

        engine = read_session(run_dir)["engine"]
        if engine in available_engines():
            with session_lock(run_dir):
                GraspSession.load(run_dir).refresh_views()
        else:
            typer.echo(f"warning: session views not rebuilt: its engine {engine!r} is not loaded (a "
                       "plugin's? --trust-plugins or --plugin FILE); the report uses the views as "
                       "last written", err=True)
    from probgrasp.report import build_report

    html, md = build_report(run_dir)
    typer.echo(f"wrote {html} and {md}")
