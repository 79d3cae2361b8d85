"""``probgrasp report``: rebuild a run directory's report from the directory alone."""

from __future__ import annotations

from pathlib import Path

import typer

from probgrasp.cli.common import CLIError, import_plugins, plugin_option, setup_jax


def report(
    run_dir: Path = typer.Argument(  # noqa: B008
        help="a run directory written by demo/compare/calibrate/infer, or a grasp session directory"),
    plugin: list[str] = plugin_option(),  # noqa: B008
):
    """Rebuild report.html and report.md from a saved run directory alone.

    The plugins recorded in RUN_DIR/plugins.json are loaded first (after any --plugin given,
    which may stand in for a recorded file that has moved).
    """
    if not run_dir.is_dir():
        raise CLIError(f"RUN_DIR: {run_dir} is not a directory")
    setup_jax()  # before a plugin imports jax
    from probgrasp.plugins import load_recorded_plugins

    import_plugins(plugin)
    load_recorded_plugins(run_dir, replacements=bool(plugin),
                          warn=lambda msg: typer.echo(f"warning: {msg}", err=True))
    from probgrasp.rundir import RunDir

    if RunDir(run_dir).session_file.is_file():  # a grasp session: its views from the committed steps
        from probgrasp.session import GraspSession, session_lock

        with session_lock(run_dir):
            GraspSession.load(run_dir).refresh_views()
    from probgrasp.report import build_report

    html, md = build_report(run_dir)
    typer.echo(f"wrote {html} and {md}")
