"""Results as ArviZ DataTrees, their diagnostics, figures and the self-contained run report.

=============  ======================================================================================
module         what it holds
=============  ======================================================================================
``datatree``   ``belief_to_datatree`` / ``episode_to_datatrees``: a belief as an ArviZ 1.x ``DataTree``
               (``posterior``, ``particles``, ``sample_stats`` from the engine contract,
               ``observed_data``, ``log_likelihood``, ``prior``, predictive groups, ``planner``)
``io``         ``save_datatree`` / ``load_datatree`` (netCDF, atomic), ``atomic_write_text``
``diagnostics``  ``diagnose``: the weighted moments of a belief, arviz-stats chain diagnostics, the
               recorded engine-contract fields and flags (R-hat, ESS, collapse, acceptance)
``belief_trees``  reading a belief DataTree: scenario, true pose, draws, weighted particles, observations
``references``  the dense-grid reference posterior of each belief's saved observations
``figures``    package, one module per kind of figure: the paper's Fig. 3/4 panels, the stability
               landscape, engine overlays, ESS/tempering, ArviZ trace/rank/pair/energy plots, SBC
``format``     how numbers are written (one "missing" mark), in reports and terminal tables alike
``tables``     the report's tables from loaded data: timeline, diagnostics, engine comparison
``html``       ``run_report`` / ``sbc_report``: ``report.html`` and ``report.md`` text from loaded data
               (``probgrasp.report.build_report`` reads the run directory and writes them)
``synthetic``  exact importance-sampling and short NUTS beliefs for tests of the report layer
=============  ======================================================================================

The names in ``__all__`` are imported lazily, so ``import probgrasp.reports`` stays cheap.
"""

from __future__ import annotations

from probgrasp._lazy import lazy_exports

__all__ = [
    "belief_to_datatree", "episode_to_datatrees", "save_datatree", "load_datatree", "diagnose",
    "generate_run_figures", "run_report", "sbc_report",
]

_WHERE = {
    "belief_to_datatree": "datatree", "episode_to_datatrees": "datatree",
    "save_datatree": "io", "load_datatree": "io",
    "diagnose": "diagnostics",
    "generate_run_figures": "figures",
    "run_report": "html", "sbc_report": "html",
}


__getattr__, __dir__ = lazy_exports(__name__, _WHERE, globals())
