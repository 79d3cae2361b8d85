"""The process that draws a run's figures beside the calling one (light: no matplotlib, no JAX).

:func:`figure_pool` starts it at once, so that a command can make it first thing and have its
imports (the figure libraries, ~2.5 s of a CPU here) overlap the command's own work (the
episode, saving the beliefs) instead of waiting for them when the figures are due;
:func:`probgrasp.reports.figures.generate_run_figures` hands it the figures drawn from the
beliefs alone.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

__all__ = ["WORKERS_ENV", "figure_workers", "figure_pool"]

WORKERS_ENV = "PROBGRASP_FIGURE_WORKERS"


def figure_workers() -> int:
    """How many processes draw a run's figures beside the calling one: ``$PROBGRASP_FIGURE_WORKERS``
    (0: none), else 1 where the machine has a second CPU.  A bad value is a ``ValueError``."""
    raw = os.environ.get(WORKERS_ENV, "").strip()
    if not raw:
        return 1 if (os.cpu_count() or 1) > 1 else 0
    if not raw.isdigit():
        raise ValueError(f"{WORKERS_ENV}: expected an integer >= 0, got {raw!r}")
    return int(raw)


def _import_figure_libraries() -> None:
    """A pool process's start: everything its figures import (arviz-plots is otherwise imported
    by the first ArviZ view)."""
    import arviz_plots  # noqa: F401

    import probgrasp.reports.figures.run  # noqa: F401


def _ready() -> None:
    """The task that starts a pool's process now (a pool spawns its processes on demand)."""


def figure_pool(workers: int = 1) -> ProcessPoolExecutor:
    """A pool of ``workers`` spawned processes for :func:`generate_run_figures` (a context
    manager), started now: each imports the figure libraries while the caller goes on.
    Spawned, not forked: the caller may have started JAX's threads."""
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_import_figure_libraries)
    for _ in range(workers):
        pool.submit(_ready)
    return pool
