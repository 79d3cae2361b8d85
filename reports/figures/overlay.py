"""Engines compared: each engine's marginals over a reference posterior it is given."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import xarray as xr
from matplotlib.figure import Figure

from probgrasp.models import POSE_SITES
from probgrasp.reports.belief_trees import draws, is_exact, true_pose_of, weighted_particles
from probgrasp.reports.figures.style import axis_label, engine_color, legend_above, unit_of


def _weighted_hist(dt, site, bins):
    parts, w = weighted_particles(dt, (site,), max_particles=10**9)
    dens, _ = np.histogram(parts[site], bins=bins, weights=w, density=True)
    return dens


def marginals_overlay(dts: dict, grid=None, sites=POSE_SITES, bins: int = 60, *,
                      true_pose=None) -> Figure:
    """Each engine's marginal of each site (weighted particle histogram) over a reference.

    ``dts``: engine name -> belief DataTree, or -> list of belief DataTrees (one row per
    attempt >= 1; the prior is left out when later attempts exist). ``grid``: the reference,
    an ``inference.grid.GridPosterior`` (``axes``, ``marginals``) or ``attempt -> GridPosterior``
    (:func:`grid_references`); without one, an entry of ``dts`` from an exact engine
    (``kind = "exact"``) is drawn as the reference. ``true_pose``: ``(x, y, theta)`` drawn as a
    dashed vertical line (default :func:`true_pose_of` the first tree; None draws none).
    """
    runs = {name: ([v] if isinstance(v, xr.DataTree) else list(v)) for name, v in dts.items()}
    by_attempt: dict[int, dict] = {}
    for name, seq in runs.items():
        for i, dt in enumerate(seq):
            by_attempt.setdefault(int(dt.attrs.get("attempt", i)), {})[name] = dt
    attempts = sorted(by_attempt)
    if len(attempts) > 1 and attempts[0] == 0:
        attempts = attempts[1:]
    if true_pose is None:
        first = next(iter(by_attempt[attempts[0]].values()))
        true_pose = true_pose_of(first)
    sites = [s for s in sites if all(s in dt["posterior"] for d in by_attempt.values() for dt in d.values())]
    fig, axes = plt.subplots(len(attempts), len(sites), figsize=(4 * len(sites), 2.9 * len(attempts)),
                             squeeze=False)
    for row, t in zip(axes, attempts, strict=True):
        here = by_attempt[t]
        ref = grid.get(t) if isinstance(grid, dict) else (grid if len(attempts) == 1 else None)
        for ax, site in zip(row, sites, strict=True):
            allv = np.concatenate([draws(dt, site) for dt in here.values()])
            lo, hi = np.quantile(allv, [0.001, 0.999])
            k = POSE_SITES.index(site) if site in POSE_SITES else None
            truth = None if true_pose is None or k is None else float(true_pose[k])
            if truth is not None:
                lo, hi = min(lo, truth), max(hi, truth)
            pad = 0.1 * (hi - lo + 1e-9)
            edges = np.linspace(lo - pad, hi + pad, bins + 1)
            mids = 0.5 * (edges[1:] + edges[:-1])
            if ref is not None and site in ref.axes:
                ax.plot(np.asarray(ref.axes[site]), np.asarray(ref.marginals[site]), color="black",
                        lw=2.5, label="dense-grid reference")
            for i, (name, dt) in enumerate(here.items()):
                dens = _weighted_hist(dt, site, edges)
                if is_exact(dt) and ref is None:
                    ax.plot(mids, dens, color="black", lw=2.5, label=f"{name} (exact reference)")
                else:
                    ax.step(mids, dens, where="mid", color=engine_color(name, i), lw=1.2, label=name)
            if truth is not None:
                ax.axvline(truth, color="crimson", ls="--", lw=1.2, label="true pose")
            ax.set_xlabel(axis_label(site))
            ax.set_ylabel(f"density (1/{unit_of(site)})")
            ax.set_xlim(edges[0], edges[-1])
            ax.set_title(f"after attempt {t}: {site}" if t else f"prior: {site}", fontsize=10)
    handles: dict = {}
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    legend_above(fig, handles)
    return fig
