"""The figures of a run directory: which ones it gets, in report order, each made only when
missing, from the beliefs the caller loaded (``probgrasp.rundir.RunDir.beliefs_by_engine``).

With a ``pool`` (:func:`figure_pool`), the figures drawn from the beliefs alone (Fig. 4, the ESS
panels, the ArviZ views: matplotlib, no model evaluation) go to another process while this one
draws those that evaluate the model with JAX (Fig. 3, the landscape, the grid overlay), then
those of the pool's that it has not started (last first): matplotlib holds the GIL, so threads
would not help.
"""

from __future__ import annotations

import functools
import sys
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import NamedTuple

import matplotlib.pyplot as plt

from probgrasp.models import Scenario, get_model
from probgrasp.reports.belief_trees import is_exact, true_pose_of
from probgrasp.reports.figure_pool import WORKERS_ENV, figure_pool, figure_workers  # noqa: F401 - re-exported
from probgrasp.reports.figures.arviz_views import arviz_energy, arviz_pair, arviz_rank, arviz_trace
from probgrasp.reports.figures.captions import CAPTIONS
from probgrasp.reports.figures.clouds import fig4_particle_clouds, fig4d_planner
from probgrasp.reports.figures.health import ess_panels, ess_tempering
from probgrasp.reports.figures.landscape import stability_landscape
from probgrasp.reports.figures.likelihoods import fig3_likelihoods
from probgrasp.reports.figures.overlay import marginals_overlay
from probgrasp.reports.figures.style import FigureInfo, save_figure
from probgrasp.reports.references import grid_references, reference_available


class _Job(NamedTuple):
    name: str
    builder: object  # () -> figure; picklable where ``pooled``
    caption: str
    pooled: bool  # drawn from the beliefs alone: may go to another process
    needs: tuple = ()  # modules its drawing imports beyond matplotlib's (the pool has them)


_ARVIZ = ("arviz_plots",)  # the ArviZ views' drawing library (1.2 s to import here)


def _draw(builder, path) -> Exception | None:
    """Make one figure and save it to ``path`` (in a pool's process); its exception or None."""
    try:
        save_figure(builder(), path)
    except Exception as e:  # noqa: BLE001 - handed back, handled like the serial path's
        plt.close("all")
        return e
    return None


def generate_run_figures(fig_dir, scenario: Scenario, beliefs: dict, *, engine: str | None = None,
                         force: bool = False, failures: list | None = None,
                         pool: ProcessPoolExecutor | None = None, pool_after=()) -> list[FigureInfo]:
    """Every figure of a run, made into ``fig_dir`` only when missing there (or ``force``).

    ``scenario`` and ``beliefs`` (engine name -> its belief DataTrees in attempt order) are
    loaded by the caller (``probgrasp.report.run_figures``, through ``probgrasp.rundir.RunDir``).
    ``engine`` picks the engine whose episode Fig. 4 shows (default, or when it has no beliefs:
    the first). Returns the figures in report order with captions. With a ``failures`` list, a
    figure that cannot be made is skipped and ``(name, error)`` appended to it; without one, the
    error propagates.  With a ``pool`` (:func:`figure_pool`), the figures drawn from the beliefs
    alone are made there, side by side with the others (the same files); ``pool_after``:
    picklable callables queued there after them (run once it has drawn its share, while this
    process may still draw; their results and errors are ignored).
    """
    fig_dir = Path(fig_dir)
    beliefs = {name: list(dts) for name, dts in beliefs.items() if len(dts)}
    if engine not in beliefs:
        engine = next(iter(beliefs), None)
    jobs = _jobs(scenario, beliefs, engine)
    todo = [j for j in jobs if force or not (fig_dir / f"{j.name}.png").exists()]
    errors: dict[str, Exception] = {}
    futures = {}
    if pool is not None:
        fig_dir.mkdir(parents=True, exist_ok=True)
        # the pool's own libraries' figures first: this process takes from the end of the
        # queue those it can draw without importing anything
        queue = sorted((j for j in todo if j.pooled), key=lambda j: not j.needs)
        try:
            futures = {j: pool.submit(_draw, j.builder, fig_dir / f"{j.name}.png") for j in queue}
            for task in pool_after:
                pool.submit(task)
        except BrokenProcessPool:  # its process died (or failed to start): draw them all here
            futures = {}

    def here(j):  # draw ``j`` in this process
        try:
            result = j.builder()
        except Exception as e:  # one broken figure must not sink the report: record it
            if failures is None:
                raise
            errors[j.name] = e
            plt.close("all")
            return
        save_figure(result, fig_dir / f"{j.name}.png")

    try:
        for j in todo:
            if j not in futures:
                here(j)
        # then the pool's figures it has not started, last first, drawn here while it draws
        # the others -- those whose libraries this process has: the pool draws the others
        # sooner than this process would import them
        for j in reversed(list(futures)):
            if all(m in sys.modules for m in j.needs) and futures[j].cancel():
                del futures[j]
                here(j)
        for j, future in futures.items():
            try:
                error = future.result()
            except BrokenProcessPool:  # the process died (killed, out of memory): draw it here
                error = _draw(j.builder, fig_dir / f"{j.name}.png")
            if error is not None:
                if failures is None:
                    raise error
                errors[j.name] = error
    finally:
        for future in futures.values():
            future.cancel()
        plt.close("all")
    if failures is not None:
        failures.extend((j.name, f"{type(errors[j.name]).__name__}: {errors[j.name]}")
                        for j in jobs if j.name in errors)
    return [FigureInfo(j.name, fig_dir / f"{j.name}.png", j.caption) for j in jobs
            if j.name not in errors]


def _jobs(scenario: Scenario, beliefs: dict, engine: str | None) -> list[_Job]:
    """Every figure of the run, in report order."""
    out: list[_Job] = []

    def make(name, builder, caption_key=None, prefix="", pooled=False, needs=()):
        out.append(_Job(name, builder, prefix + CAPTIONS[caption_key or name], pooled, needs))

    def updated(name):  # the beliefs after each attempt (the prior alone if none was made)
        dts = beliefs[name]
        later = [dt for dt in dts if int(dt.attrs.get("attempt", 0)) > 0]
        return later or dts[:1]

    make("fig3_likelihoods", lambda: fig3_likelihoods(scenario))
    if engine is not None:
        make("fig4_particle_clouds", functools.partial(fig4_particle_clouds, beliefs[engine], scenario),
             pooled=True)
        planned = [dt for dt in beliefs[engine] if "planner" in dt.children]
        if planned:
            make("fig4d_planner", functools.partial(fig4d_planner, planned, scenario.stability.threshold),
                 pooled=True)
        make("stability_landscape", lambda: stability_landscape(updated(engine), scenario))
    if beliefs:
        # the dense grid is the reference wherever it applies (pose-only models), computed from
        # the saved observations only when the figure is made; otherwise an exact engine's
        # draws, if the run has one
        model = get_model(scenario.model)
        if reference_available(scenario, model):
            first = next(iter(beliefs))
            key, refs = "marginals_overlay", lambda: grid_references(updated(first), scenario, model)
        else:
            exact = any(is_exact(dts[-1]) for dts in beliefs.values())
            key, refs = ("marginals_overlay_exact" if exact else "marginals_overlay_noref"), dict
        make("marginals_overlay", lambda: marginals_overlay(
            {n: updated(n) for n in beliefs}, grid=refs(), sites=model.latent_sites(scenario),
            true_pose=true_pose_of(next(iter(beliefs.values()))[-1], scenario)), key)
        runs = {n: dts for n, dts in beliefs.items() if not is_exact(dts[-1])}
        has_ess, has_temper = ess_panels(runs)
        if has_ess or has_temper:  # nothing to draw for exact engines: no empty figure
            make("ess_tempering", functools.partial(ess_tempering, runs),
                 "ess_tempering" if has_temper else "ess", pooled=True)
    for name in beliefs:
        for dt in updated(name):
            if is_exact(dt):
                continue
            t = int(dt.attrs.get("attempt", 0))
            tag = f"{name}-attempt{t}"
            prefix = f"{name}, after attempt {t}. " if t else f"{name}, prior. "
            chains = dt["posterior"].sizes.get("chain", 1) > 1
            # trace and rank plots read chains: MCMC chains or independent replicates, never the
            # storage order of one weighted particle set
            if chains or str(dt.attrs.get("kind", "")) == "mcmc":
                make(f"{tag}-trace", functools.partial(arviz_trace, dt), "trace", prefix, True, _ARVIZ)
            if chains:  # rank plots compare chains
                make(f"{tag}-rank", functools.partial(arviz_rank, dt), "rank", prefix, True, _ARVIZ)
            make(f"{tag}-pair", functools.partial(arviz_pair, dt), "pair", prefix, True, _ARVIZ)
            if "sample_stats" in dt.children and "energy" in dt["sample_stats"]:
                make(f"{tag}-energy", functools.partial(arviz_energy, dt), "energy", prefix, True, _ARVIZ)
    return out
