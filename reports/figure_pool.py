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

__all__ = ["WORKERS_ENV", "cpu_mark", "idle_cpus", "figure_workers", "figure_pool", "FigurePool"]

WORKERS_ENV = "PROBGRASP_FIGURE_WORKERS"


def cpu_mark() -> tuple[int, int] | None:
    """The machine's ``(idle, total)`` CPU time so far (``/proc/stat``, clock ticks), for
    :func:`figure_workers`; None where it cannot be read."""
    try:
        with open("/proc/stat") as f:
            ticks = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    if len(ticks) < 5:
        return None
    return ticks[3] + ticks[4], sum(ticks[:8])  # idle + iowait; user .. steal


def idle_cpus(since: tuple[int, int] | None) -> float | None:
    """How many CPUs stood idle on average since ``since`` (:func:`cpu_mark`); None unknown."""
    now = cpu_mark()
    if since is None or now is None or now[1] <= since[1]:
        return None
    return (now[0] - since[0]) / (now[1] - since[1]) * (os.cpu_count() or 1)


def figure_workers(since: tuple[int, int] | None = None) -> int:
    """How many processes draw a run's figures beside the calling one: ``$PROBGRASP_FIGURE_WORKERS``
    (0: none), else 1 where the machine has a second CPU and, with ``since`` (a
    :func:`cpu_mark` taken while the caller imported), at least half a CPU stood idle meanwhile:
    on a machine whose second CPU is busy, the second process's imports and hand-overs cost more
    than it draws (measured on 2 cores at load 3-4: 23.8 s against 18.9 s in one process).  A
    bad value is a ``ValueError``."""
    raw = os.environ.get(WORKERS_ENV, "").strip()
    if not raw:
        if (os.cpu_count() or 1) < 2:
            return 0
        idle = idle_cpus(since)
        return 0 if idle is not None and idle < 0.5 else 1
    if not raw.isdigit():
        raise ValueError(f"{WORKERS_ENV}: expected an integer >= 0, got {raw!r}")
    return int(raw)


def _import_figure_libraries(programs: bool = False) -> None:
    """A pool process's start: JAX set up as a command sets it up (:func:`probgrasp.jaxconfig.configure`:
    the same host devices and compilation cache, so that the report's diagnostics load their
    executables instead of compiling them, 0.3 s here; with ``programs``, the traced programs'
    store too), then everything its figures import (arviz-plots is otherwise imported by the
    first ArviZ view).  Its end skips the interpreter's teardown, which the caller would wait for
    (0.5 s here): the process has written its files and handed back its results."""
    import atexit

    from probgrasp.jaxconfig import configure

    configure()
    if programs:
        from probgrasp.programs import activate

        activate()
    import arviz_plots  # noqa: F401

    import probgrasp.reports.figures.run  # noqa: F401

    atexit.register(_exit_now)  # runs first: registered after multiprocessing's own


def _exit_now() -> None:
    import sys

    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(0)


def _ready() -> None:
    """The task that starts a pool's process now (a pool spawns its processes on demand)."""


class _Spawning:
    """The spawn start method, remembering the processes it starts (:meth:`FigurePool.stop`)."""

    def __init__(self):
        self._context = multiprocessing.get_context("spawn")
        self.started: list = []

    def __getattr__(self, name):
        return getattr(self._context, name)

    def Process(self, *args, **kwargs):  # noqa: N802 - the multiprocessing context's name
        process = self._context.Process(*args, **kwargs)
        self.started.append(process)
        return process


class FigurePool(ProcessPoolExecutor):
    """:func:`figure_pool`'s executor.  Leaving its ``with`` block on an exception stops its
    processes at once (:meth:`stop`) instead of waiting for their imports to finish: a command
    that refuses its input after starting the pool answers as fast as without it."""

    def __init__(self, workers: int, programs: bool = False):
        self._spawning = _Spawning()
        super().__init__(workers, mp_context=self._spawning, initializer=_import_figure_libraries,
                         initargs=(programs,))

    def stop(self) -> None:
        """Terminate the pool's processes; its pending work is cancelled (a broken pool)."""
        for process in self._spawning.started:
            if process.is_alive():
                process.terminate()
        self.shutdown(wait=True, cancel_futures=True)

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.stop()
        return super().__exit__(exc_type, exc, tb)


def figure_pool(workers: int = 1, *, programs: bool = False) -> FigurePool:
    """A pool of ``workers`` spawned processes for :func:`generate_run_figures` (a context
    manager), started now: each imports the figure libraries while the caller goes on.
    Spawned, not forked: the caller may have started JAX's threads.  ``programs``: the processes
    keep and load traced programs (:mod:`probgrasp.programs`), as a command does."""
    pool = FigurePool(workers, programs)
    for _ in range(workers):
        pool.submit(_ready)
    return pool
