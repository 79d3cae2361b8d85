"""ArviZ trace, rank, pair and energy plots of one belief DataTree (arviz-plots, matplotlib)."""

from __future__ import annotations

import xarray as xr

from probgrasp.models import POSE_SITES
from probgrasp.reports.figures.style import axis_label


def _posterior_only(dt: xr.DataTree, stats=("diverging",), var_names=POSE_SITES):
    """Posterior (+ the draw-level sample stats arviz-plots understands), its sites renamed
    with their units (``x0 (units)``, ``theta0 (deg)``) so that ArviZ's axis labels carry
    them; returns the tree and the renamed ``var_names``."""
    post = dt["posterior"].to_dataset()
    names = {v: axis_label(v) for v in var_names if v in post}
    groups = {"posterior": post[list(names)].rename(names)}
    if "sample_stats" in dt.children:
        ss = dt["sample_stats"].to_dataset()
        keep = [k for k in stats if k in ss and set(ss[k].dims) == {"chain", "draw"}]
        if keep:
            groups["sample_stats"] = ss[keep]
    return xr.DataTree.from_dict(groups), list(names.values())


def arviz_trace(dt: xr.DataTree, var_names=POSE_SITES):
    """arviz-plots ``plot_trace_dist`` (trace + marginal per chain)."""
    import arviz_plots as azp

    tree, names = _posterior_only(dt, var_names=var_names)
    return azp.plot_trace_dist(tree, var_names=names, backend="matplotlib")


def arviz_rank(dt: xr.DataTree, var_names=POSE_SITES):
    import arviz_plots as azp

    tree, names = _posterior_only(dt, var_names=var_names)
    return azp.plot_rank(tree, var_names=names, backend="matplotlib")


def arviz_pair(dt: xr.DataTree, var_names=POSE_SITES):
    import arviz_plots as azp

    tree, names = _posterior_only(dt, var_names=var_names)
    return azp.plot_pair(tree, var_names=names, backend="matplotlib", marginal=True)


def arviz_energy(dt: xr.DataTree):
    import arviz_plots as azp

    tree, _ = _posterior_only(dt, stats=("energy",))
    return azp.plot_energy(tree, backend="matplotlib")
