"""The ``probgrasp`` command line: ``demo``, ``compare``, ``report``, ``calibrate``, ``scenarios``,
``compare-models``, ``infer``, ``sweep`` and the ``session`` commands.

Every command takes ``--plugin PATH.py|module.name`` (repeatable): a user's module that
registers models and engines (:mod:`probgrasp.plugins`), imported before the scenario is read.
Commands that write a run directory record the plugins in ``OUT/plugins.json``; ``report``
loads them again from there.

Bad input never produces a traceback: every known error becomes one line on stderr
(``error: <field>: <what is wrong>``) and exit status 2; an existing run directory is never
replaced without ``--force``.  A run that could not be saved (``--out`` not writable) or
would not fit in memory (:func:`probgrasp.memory.estimate_memory_bytes`) is refused before any
work.  JAX is configured (host devices for parallel NUTS chains, persistent compilation cache)
before it is first imported, so heavy imports stay inside the commands.

Each command lives in its own module of this package, a thin shell (options, checks, progress,
printing) over a workflow function in :mod:`probgrasp` that knows nothing of Typer or Rich;
:mod:`probgrasp.cli.common` holds what they share.  The commands are registered here, in one
place, so that ``--help`` does not depend on the order of imports.
"""

from __future__ import annotations

import os
import sys

import typer

from probgrasp.cli import (
    calibrate,
    compare,
    compare_models,
    demo,
    infer,
    report,
    scenarios,
    serve,
    session,
    sweep,
)
from probgrasp.cli.common import add_command, run_app

__all__ = ["app", "main", "console"]

app = typer.Typer(
    add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


@app.callback()
def _root():
    """Probabilistic sensor-based grasping (the paper's framework, NumPyro/BlackJAX/ArviZ)."""


for _fn, _name in ((demo.demo, None), (compare.compare, None), (calibrate.calibrate, None),
                   (report.report, None), (scenarios.scenarios, None),
                   (compare_models.compare_models_cmd, "compare-models"), (infer.infer, None),
                   (sweep.sweep, None), (serve.serve, None)):
    add_command(app, _fn, _name)
app.add_typer(session.app, name="session", short_help=" ".join(session.app.info.help.split()))


def main(argv=None) -> int:
    """Entry point; returns the exit status (``probgrasp`` console script)."""
    return run_app(app, argv)


def console():  # pragma: no cover - thin wrapper for the console script
    exit_now(main())


def exit_now(status: int):
    """End the process with ``status`` once its output is flushed and its ``atexit`` handlers
    have run, without the interpreter's teardown: freeing the modules of JAX, NumPyro, xarray,
    ArviZ and matplotlib one object at a time costs 0.5 s here, after the command has done and
    written everything (its files are written atomically and synced).  Where another
    non-daemon thread still runs (a server's, an executor's), the ordinary exit waits for it."""
    import atexit
    import threading

    status = status if isinstance(status, int) else 1
    if any(t is not threading.main_thread() and not t.daemon and t.is_alive()
           for t in threading.enumerate()):
        sys.exit(status)
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can be said
            pass
    os._exit(status)
