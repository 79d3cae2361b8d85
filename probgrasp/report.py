"""``probgrasp report``: a run directory's ``report.html`` and ``report.md`` from its files alone.

:func:`build_report` reads the run directory through :class:`probgrasp.rundir.RunDir` (its kind
says which report), hands the loaded data to the report builders of :mod:`probgrasp.reports`,
and writes both files atomically.  A missing or corrupt input raises :class:`RunDirError`
naming the file.
"""

from __future__ import annotations

import functools
from pathlib import Path

from probgrasp.rundir import RunDir, RunDirError

__all__ = ["build_report", "run_figures"]


def run_figures(run_dir, *, engine: str | None = None, force: bool = False, failures: list | None = None,
                beliefs: dict | None = None, pool=None, prepare_report: bool = False):
    """Every figure of a demo, compare, infer or session run, made from its saved beliefs when
    missing (or ``force``): :func:`probgrasp.reports.figures.generate_run_figures` on the run's
    scenario and the beliefs that :meth:`RunDir.beliefs_by_engine` loads (or ``beliefs``, already
    loaded), Fig. 4 of ``engine`` (default: ``summary.json``'s engine, else the first);
    ``pool``: :func:`probgrasp.reports.figures.run.figure_pool`, where the figures drawn from the
    beliefs alone are made meanwhile; with ``prepare_report``, that process then prepares the
    report that :func:`build_report_beside` will ask it for (:func:`_prepare_report`)."""
    from probgrasp.reports.figures import generate_run_figures

    run = RunDir(run_dir)
    if beliefs is None:
        beliefs = run.beliefs_by_engine()
    if engine is None:
        try:
            summary = run.read_json(run.summary_file, required=False)
        except RunDirError:
            summary = None  # a corrupt summary is reported by the report, not by its figures
        engine = summary.get("engine") if isinstance(summary, dict) else None
    after = (functools.partial(_prepare_report, run.path),) if prepare_report and pool is not None else ()
    return generate_run_figures(run.figures_dir, run.read_scenario(), beliefs, engine=engine,
                                force=force, failures=failures, pool=pool, pool_after=after)


def _prepare_report(run_dir) -> None:
    """In the pool's process, once it has drawn its figures (while the caller draws its last):
    :func:`probgrasp.reports.html.prepare_run_report` of the beliefs it wrote.  Best effort: a
    belief not readable yet (another of the pool's processes still writing it) skips it."""
    from probgrasp.reports.html import prepare_run_report

    try:
        prepare_run_report(RunDir(run_dir).load_beliefs())
    except RunDirError:
        pass


def build_report(run_dir, *, force_figures: bool = False) -> tuple[Path, Path]:
    """Write ``report.html`` (self-contained) and ``report.md`` into ``run_dir``.

    Returns ``(html_path, md_path)``; raises :class:`RunDirError` when the run directory is
    missing a file or one is corrupt.
    """
    run = RunDir(run_dir)
    if run.scenario_file.is_file():
        run.read_scenario()  # first: names a model no loaded plugin registers, whatever the kind
    kind = run.kind()
    if kind == "sweep":
        html, md = _sweep(run)
    elif kind == "calibrate":
        html, md = _calibration(run, force_figures)
    elif kind == "compare-models":
        html, md = _model_comparison(run, force_figures)
    else:
        html, md = _run(run, force_figures)
    return run.write_text(run.report_html, html), run.write_text(run.report_md, md)


def build_report_beside(run_dir, pool=None, plugins=()) -> tuple[Path, Path]:
    """:func:`build_report` in the process of ``pool`` (:mod:`probgrasp.reports.figure_pool`),
    once the figures are drawn: it has imported what the report reads with (ArviZ's statistics,
    1.1 s of the demo's own process here), holds the beliefs it wrote, and is idle by then.
    Here without a pool or with a broken one.  ``plugins``: the specs of the plugins this
    command loaded, loaded there first (the scenario may name their models)."""
    if pool is not None:
        from concurrent.futures.process import BrokenProcessPool

        try:
            paths = pool.submit(_build_report_with, run_dir, tuple(plugins)).result()
        except BrokenProcessPool:
            paths = None
        if paths is not None:
            return paths
    return build_report(run_dir)


def _build_report_with(run_dir, plugins) -> tuple[Path, Path] | None:
    """In the pool's process: the plugins, then the report; None (build it in the caller,
    where they are loaded) when a plugin does not load there."""
    from probgrasp.plugins import PluginError, load_plugins

    try:
        load_plugins(plugins)
    except (PluginError, ImportError):
        return None
    return build_report(run_dir)


def _run(run: RunDir, force_figures: bool) -> tuple[str, str]:
    from probgrasp.reports.html import run_report

    scenario, summary = run.read_scenario(), run.read_summary()
    comparison, timings = run.read_comparison(), run.read_timings()
    beliefs = run.load_beliefs()
    by_engine: dict[str, list] = {}
    for name, _, dt in beliefs:
        by_engine.setdefault(name, []).append(dt)
    failures: list = []
    try:
        figures = run_figures(run.path, force=force_figures, failures=failures, beliefs=by_engine)
        if comparison:  # the closed loop's reliability diagram, from the recorded bins
            from probgrasp.reports.figures import FigureInfo
            from probgrasp.reports.reliability import reliability_figure

            made = reliability_figure(comparison, run.figures_dir, force=force_figures)
            if made is not None:
                figures.append(FigureInfo("reliability", *made))
    except (ValueError, FileNotFoundError, KeyError) as e:
        raise RunDirError(f"{run.path}: cannot make the figures ({e})") from None
    try:
        return run_report(summary, scenario, beliefs, comparison=comparison, timings=timings,
                          figures=figures, figure_failures=failures)
    except (ValueError, KeyError) as e:
        raise RunDirError(f"{run.beliefs_dir}: {e}") from None


def _calibration(run: RunDir, force_figures: bool) -> tuple[str, str]:
    from probgrasp.reports.figures import plot_sbc
    from probgrasp.reports.html import sbc_record, sbc_report

    scenario, raw = run.read_scenario(), run.read_sbc()
    try:
        record = sbc_record(raw)
    except ValueError as e:
        raise RunDirError(f"{run.sbc_file}: {e}") from None
    path = run.figure_file("sbc")
    figure, error = None, ""
    try:
        if force_figures or not path.is_file():
            path.parent.mkdir(exist_ok=True)
            plot_sbc(record, path)
        figure = path.read_bytes()
    except (OSError, ValueError, KeyError) as e:
        error = str(e)
    try:
        return sbc_report(record, scenario, figure=figure, figure_error=error)
    except ValueError as e:
        raise RunDirError(f"{path}: {e}") from None


def _model_comparison(run: RunDir, force_figures: bool) -> tuple[str, str]:
    from probgrasp.reports.model_comparison import model_comparison_report

    doc = run.read_model_comparison()
    toml = run.scenario_file.read_text() if run.scenario_file.is_file() else None
    run.figures_dir.mkdir(exist_ok=True)
    try:
        return model_comparison_report(doc, run.figures_dir, scenario_toml=toml, force_figures=force_figures)
    except ValueError as e:
        raise RunDirError(str(e)) from None


def _sweep(run: RunDir) -> tuple[str, str]:
    from probgrasp.reports.sweep import sweep_report

    summary, table = run.read_sweep()
    tabulated = run.closed_loop_md.read_text() if run.closed_loop_md.is_file() else None
    return sweep_report(summary, table, run.figures_dir, closed_loop_md=tabulated)
