"""``probgrasp scenarios``: what is there to run (scenarios, models, engines)."""

from __future__ import annotations

import typer

from probgrasp.cli.common import import_plugins, plugin_option


def scenarios(plugin: list[str] = plugin_option()):  # noqa: B008
    """List the shipped scenarios, the registered grasp models and the registered engines."""
    import_plugins(plugin)
    from probgrasp.inference.engines import available_engines
    from probgrasp.models import available_models, load_scenario
    from probgrasp.models.scenario import builtin_scenarios

    for name in builtin_scenarios():
        sc = load_scenario(name)
        typer.echo(f"{name:18s} [{sc.stability.outcome} outcome] {sc.description}")
    typer.echo("models: " + ", ".join(available_models()))
    typer.echo("engines: " + ", ".join(available_engines()))
