"""The figures of a run directory: which ones it gets, in report order, each made only when
missing, from the beliefs the caller loaded (``probgrasp.rundir.RunDir.beliefs_by_engine``)."""

from __future__ import annotations

import functools
from pathlib import Path

import matplotlib.pyplot as plt

from probgrasp.models import Scenario, get_model
from probgrasp.reports.belief_trees import is_exact, true_pose_of
from probgrasp.reports.figures.arviz_views import arviz_energy, arviz_pair, arviz_rank, arviz_trace
from probgrasp.reports.figures.captions import CAPTIONS
from probgrasp.reports.figures.clouds import fig4_particle_clouds, fig4d_planner
from probgrasp.reports.figures.health import ess_panels, ess_tempering
from probgrasp.reports.figures.landscape import stability_landscape
from probgrasp.reports.figures.likelihoods import fig3_likelihoods
from probgrasp.reports.figures.overlay import marginals_overlay
from probgrasp.reports.figures.style import FigureInfo, save_figure
from probgrasp.reports.references import grid_references, reference_available


def generate_run_figures(fig_dir, scenario: Scenario, beliefs: dict, *, engine: str | None = None,
                         force: bool = False, failures: list | None = None) -> list[FigureInfo]:
    """Every figure of a run, made into ``fig_dir`` only when missing there (or ``force``).

    ``scenario`` and ``beliefs`` (engine name -> its belief DataTrees in attempt order) are
    loaded by the caller (``probgrasp.report.run_figures``, through ``probgrasp.rundir.RunDir``).
    ``engine`` picks the engine whose episode Fig. 4 shows (default, or when it has no beliefs:
    the first). Returns the figures in report order with captions. With a ``failures`` list, a
    figure that cannot be made is skipped and ``(name, error)`` appended to it; without one, the
    error propagates.
    """
    fig_dir = Path(fig_dir)
    beliefs = {name: list(dts) for name, dts in beliefs.items() if len(dts)}
    if engine not in beliefs:
        engine = next(iter(beliefs), None)

    out: list[FigureInfo] = []

    def make(name, builder, caption_key=None, prefix=""):
        path = fig_dir / f"{name}.png"
        if force or not path.exists():
            try:
                result = builder()
            except Exception as e:  # one broken figure must not sink the report: record it
                if failures is None:
                    raise
                failures.append((name, f"{type(e).__name__}: {e}"))
                plt.close("all")
                return
            save_figure(result, path)
        out.append(FigureInfo(name, path, prefix + CAPTIONS[caption_key or name]))

    def updated(name):  # the beliefs after each attempt (the prior alone if none was made)
        dts = beliefs[name]
        later = [dt for dt in dts if int(dt.attrs.get("attempt", 0)) > 0]
        return later or dts[:1]

    make("fig3_likelihoods", lambda: fig3_likelihoods(scenario))
    if engine is not None:
        make("fig4_particle_clouds", lambda: fig4_particle_clouds(beliefs[engine], scenario))
        planned = [dt for dt in beliefs[engine] if "planner" in dt.children]
        if planned:
            make("fig4d_planner", lambda: fig4d_planner(planned, scenario.stability.threshold))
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
            make("ess_tempering", lambda: ess_tempering(runs), "ess_tempering" if has_temper else "ess")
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
                make(f"{tag}-trace", functools.partial(arviz_trace, dt), "trace", prefix)
            if chains:  # rank plots compare chains
                make(f"{tag}-rank", functools.partial(arviz_rank, dt), "rank", prefix)
            make(f"{tag}-pair", functools.partial(arviz_pair, dt), "pair", prefix)
            if "sample_stats" in dt.children and "energy" in dt["sample_stats"]:
                make(f"{tag}-energy", functools.partial(arviz_energy, dt), "energy", prefix)
    plt.close("all")
    return out
