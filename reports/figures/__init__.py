"""Figures: ArviZ diagnostics plots and the paper's domain figures (Fig. 3, Fig. 4).

Everything is headless (matplotlib Agg). Every function returns a matplotlib ``Figure`` (or
an arviz-plots ``PlotCollection`` for the ArviZ plots), drawn from the data it is given;
:func:`save_figure` writes a PNG atomically; :func:`generate_run_figures` makes every missing
figure of a run directory from its loaded belief DataTrees. ``CAPTIONS`` says what to look
for in each figure.

Domain figures evaluate the NumPyro models (log-densities read off model traces), never
re-written formulas, so an alternative model is plotted correctly without changes here.

================  ==================================================================================
module            what it draws
================  ==================================================================================
``style``         units, axis labels, engine colours, :func:`save_figure`, ``FigureInfo``
``captions``      ``CAPTIONS``: what each figure shows and what to look for
``likelihoods``   Fig. 3: the tactile density and the stability profiles of the model
``clouds``        Fig. 4 (a)-(c) particle clouds per attempt and (d) the planner's grasp particles
``landscape``     the expected-stability landscape (eq. 4) over the planner's search space
``overlay``       each engine's marginals over a reference posterior (``reports.references``)
``health``        ESS / distinct ancestors per attempt and the tempering schedule
``arviz_views``   ArviZ trace, rank, pair and energy plots
``calibration``   SBC rank histograms and ECDF-difference bands
``run``           :func:`generate_run_figures`: the figures of one run directory, in report order;
                  :func:`figure_pool`: the process that draws some of them meanwhile
================  ==================================================================================
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # before any submodule imports pyplot

from probgrasp.reports.figures.arviz_views import arviz_energy, arviz_pair, arviz_rank, arviz_trace  # noqa: E402
from probgrasp.reports.figures.calibration import plot_sbc  # noqa: E402
from probgrasp.reports.figures.captions import CAPTIONS  # noqa: E402
from probgrasp.reports.figures.clouds import fig4_particle_clouds, fig4d_planner  # noqa: E402
from probgrasp.reports.figures.health import ess_panels, ess_tempering  # noqa: E402
from probgrasp.reports.figures.landscape import stability_landscape  # noqa: E402
from probgrasp.reports.figures.likelihoods import (  # noqa: E402
    fig3_likelihoods,
    stability_profiles,
    tactile_density,
)
from probgrasp.reports.figures.overlay import marginals_overlay  # noqa: E402
from probgrasp.reports.figures.run import figure_pool, figure_workers, generate_run_figures  # noqa: E402
from probgrasp.reports.figures.style import FigureInfo, save_figure  # noqa: E402

__all__ = [
    "CAPTIONS",
    "FigureInfo",
    "save_figure",
    "fig3_likelihoods",
    "tactile_density",
    "stability_profiles",
    "fig4_particle_clouds",
    "fig4d_planner",
    "stability_landscape",
    "marginals_overlay",
    "ess_panels",
    "ess_tempering",
    "arviz_trace",
    "arviz_rank",
    "arviz_pair",
    "arviz_energy",
    "generate_run_figures",
    "figure_pool",
    "figure_workers",
    "plot_sbc",
]
