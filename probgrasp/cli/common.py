"""What every command of the command line shares: options, the scenario and engine checks, the
memory refusal, the progress bar and the one-line error contract.

Imports nothing of :mod:`probgrasp.cli` (each command module imports this one, the package
imports the commands), and nothing heavy at import time: JAX is configured by
:func:`setup_jax` before it is first imported, inside the commands.  Every check a command makes
before its work (options, files, the scenario, engine and model names, the run directory) uses
light modules only, so that a refusal imports no JAX: :func:`setup_jax` runs first in
:func:`import_plugins` only when there is plugin code to import, else in
:func:`check_engines_fit` (the first check that builds something), and :func:`known_errors`
imports nothing.
"""

from __future__ import annotations

import inspect
import os
import sys

import typer
from typer.exceptions import Abort, Exit, TyperException

from probgrasp.inference.engines import BUILTIN_ENGINES
from probgrasp.memory import memory_shortfall

__all__ = ["CLIError", "ENGINES_HELP", "PLUGIN_HELP", "plugin_option", "import_plugins", "setup_jax",
           "versions", "scenario_from", "engine_names", "check_engines_fit", "check_memory", "progress",
           "add_command", "short_help", "known_errors", "run_app"]


class CLIError(Exception):
    """A bad command-line value; the message names the option."""


ENGINES_HELP = ", ".join(BUILTIN_ENGINES) + ", or a plugin's"  # the registry's names (light)
PLUGIN_HELP = ("a .py file or an importable module that registers models/engines "
               "(repeatable; loaded before the scenario is read)")


def plugin_option():
    return typer.Option(None, "--plugin", help=PLUGIN_HELP, metavar="PATH.py|module.name")


def import_plugins(specs) -> list[dict]:
    """Import the ``--plugin`` modules (and the installed entry points); their records.  JAX is
    configured first when there is plugin code to import (it may import JAX)."""
    from probgrasp.plugins import load_plugins

    if specs or _entry_points_installed():
        setup_jax()
    return load_plugins(list(specs or ()))


def _entry_points_installed() -> bool:
    import importlib.metadata

    from probgrasp.inference.engines import ENTRY_POINT_GROUP as ENGINES
    from probgrasp.models.registry import ENTRY_POINT_GROUP as MODELS

    return any(importlib.metadata.entry_points(group=g) for g in (MODELS, ENGINES))


def setup_jax():
    """:func:`probgrasp.jaxconfig.configure`, before the first heavy import (again: a no-op)."""
    from probgrasp.jaxconfig import configure
    from probgrasp.programs import activate

    configure()
    activate()  # a command's traced programs are kept beside its compilation cache


def versions() -> dict:
    from probgrasp.reports.datatree import package_versions

    return package_versions()


def scenario_from(scenario: str, *, seed=None, particles=None, model=None, planner=None, stop=None):
    """The scenario ``scenario`` (a shipped name or a TOML file) with the options given; a bad
    value is a :class:`CLIError` naming the option."""
    from probgrasp.models import ScenarioError, load_scenario
    from probgrasp.models.scenario import PARTICLE_FIELDS

    sc = load_scenario(scenario)
    changes = {}
    if seed is not None:
        changes["seed"] = seed
    if particles is not None:
        changes.update(dict.fromkeys(PARTICLE_FIELDS, particles))
    if model is not None:
        changes["model"] = model
    if planner is not None:
        changes["planner.kind"] = planner
    if stop is not None:
        changes["stability.stop"] = stop
    try:
        return sc.replace(**changes) if changes else sc
    except ScenarioError as e:
        opt = {"seed": "--seed", **dict.fromkeys(PARTICLE_FIELDS, "--particles"), "model": "--model",
               "planner.kind": "--planner", "stability.stop": "--stop"}
        field = str(e).split(":", 1)[0]
        raise CLIError(f"{opt.get(field, field)}: {str(e).split(':', 1)[1].strip()}") from None


def engine_names(text: str, option: str = "--engines", *, single: bool = False) -> list[str]:
    from probgrasp.inference.engines import available_engines

    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise CLIError(f"{option}: give {'an' if single else 'at least one'} engine")
    if single and len(names) > 1:
        raise CLIError(f"{option}: give one engine, got {', '.join(names)}")
    for n in names:
        if n not in available_engines():
            raise CLIError(f"{option}: unknown engine {n!r}; choose from {', '.join(available_engines())}")
        if names.count(n) > 1:
            raise CLIError(f"{option}: {n} given more than once")
    return names


def check_engines_fit(names, sc, option: str = "--engines") -> dict:
    """Build each engine once so that one that refuses the model (the grid and a model with
    latent size sites) or breaks the engine contract (a plugin's) is a one-line error before any
    work starts; the engines by name.  The first heavy step of a command: JAX is configured here."""
    setup_jax()
    from probgrasp.inference.contract import EngineContractError
    from probgrasp.inference.engines import make_engine
    from probgrasp.models import get_model

    model = get_model(sc.model)
    engines = {}
    for n in names:
        try:
            engines[n] = make_engine(n, model, sc)
        except EngineContractError as e:  # "engine 'NAME': field: what"
            raise CLIError(f"{option}: {e}") from None
        except ValueError as e:
            raise CLIError(f"{option}: {n}: {e}") from None
    return engines


def check_memory(sc, runs) -> None:
    """Refuse before any work when a run would not fit (:func:`probgrasp.memory.memory_shortfall`
    of ``runs``, ``[(engine name, engine, estimate_memory_bytes keywords), ...]``)."""
    why = memory_shortfall(sc, runs)
    if why is not None:
        raise CLIError(f"--particles: {why}")


def progress():
    """A transient progress bar on stderr (off when stderr is not a terminal)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(),
                    transient=True, disable=not sys.stderr.isatty())


def short_help(fn) -> str:
    """The first paragraph of ``fn``'s docstring on one line: ``--help`` lists it in full (Click
    cuts it at the first full stop or 45 characters: "Run the paper's demonstration (Sec.")."""
    return " ".join(inspect.cleandoc(fn.__doc__).split("\n\n")[0].split())


def add_command(app: typer.Typer, fn, name: str | None = None) -> None:
    """Register ``fn`` as command ``name`` (default: from the function's name) of ``app``."""
    app.command(name, short_help=short_help(fn))(fn)


# (module, class) of the errors the one-line contract knows
_KNOWN_ERRORS = (("probgrasp.models.scenario", "ScenarioError"),
                 ("probgrasp.models.physics", "MeasurementError"),
                 ("probgrasp.rundir", "RunDirError"), ("probgrasp.plugins", "PluginError"),
                 ("probgrasp.inference.errors", "SessionError"),
                 ("probgrasp.inference.contract", "EngineContractError"))


def known_errors() -> tuple:
    """The error classes of the one-line contract, from the modules imported so far: an error of
    a module never imported cannot have been raised, and importing one here would make a refusal
    import JAX."""
    return (CLIError, *(getattr(sys.modules[m], c) for m, c in _KNOWN_ERRORS if m in sys.modules))


def run_app(app: typer.Typer, argv) -> int:
    """Run ``app`` on ``argv``; the exit status.  A known error is one line on stderr and status
    2, any other error one line naming its type (``PROBGRASP_DEBUG=1`` re-raises it)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv:
        argv = ["--help"]
    try:
        rv = app(args=argv, standalone_mode=False)
        return rv if isinstance(rv, int) else 0
    except Exit as e:
        return e.exit_code
    except (Abort, KeyboardInterrupt):
        typer.echo("error: interrupted", err=True)
        return 130
    except TyperException as e:
        typer.echo(f"error: {e.format_message()}", err=True)
        return 2
    except Exception as e:  # noqa: BLE001 - the CLI's contract is one line, no traceback
        if os.environ.get("PROBGRASP_DEBUG"):
            raise
        known = isinstance(e, known_errors())
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        typer.echo(f"error: {msg}" if known else f"error: {type(e).__name__}: {msg} "
                   "(internal error; PROBGRASP_DEBUG=1 shows the traceback)", err=True)
        return 2
