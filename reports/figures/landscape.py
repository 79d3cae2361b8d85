"""The expected-stability landscape (eq. 4) of a belief over the planner's search space."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
import xarray as xr
from matplotlib.figure import Figure

from probgrasp.inference.planner import expected_stability
from probgrasp.models import POSE_SITES, Scenario, get_model
from probgrasp.models.registry import program_identity
from probgrasp.programs import stored
from probgrasp.reports.belief_trees import scenario_of, weighted_particles
from probgrasp.reports.figures.style import ANGLE_UNIT, LENGTH_UNIT


@functools.cache
def expected_stability_fn(model, scenario):
    """Eq. 4 with normalised ``weights``: the planner's :func:`inference.planner.expected_stability`."""

    @jax.jit
    def fn(params, weights, grasps):
        return expected_stability(model, scenario, params, jnp.log(weights), grasps)

    return stored(fn, program_identity("reports.figures.landscape.expected_stability", model, scenario))


def _landscape_centre(dt: xr.DataTree, parts, w):
    """The grasp a landscape row is centred on, and what it is."""
    if "planner" in dt.children:
        return np.asarray(dt["planner"]["grasp"].values, float), "next planned grasp"
    t = int(dt.attrs.get("attempt", 0))
    if t > 0 and "constant_data" in dt.children and dt["constant_data"].sizes.get("attempt", 0) >= t:
        return np.asarray(dt["constant_data"]["grasp"].values, float)[t - 1], f"grasp {t}"
    return np.array([np.sum(w * parts[s]) for s in POSE_SITES]), "belief mean"


def stability_landscape(dts, scenario: Scenario | None = None, model=None, *,
                        grasp=None, n: int = 41, max_particles: int = 400) -> Figure:
    """Expected stability ``sum_i w_i P(S|G,O_i)`` (eq. 4) on 2-D slices of the grasp space.

    ``dts``: one belief DataTree or a list of them (one row each). A row is centred on
    ``grasp`` (one DataTree only), else the DataTree's planned grasp, else the grasp just made,
    else the weighted mean pose; extents are the planner's search spread (``planner.spread``
    prior sds).
    """
    dts = [dts] if isinstance(dts, xr.DataTree) else list(dts)
    scenario = scenario_of(dts[0]) if scenario is None else scenario
    model = get_model(scenario.model) if model is None else model
    sites = model.latent_sites(scenario)
    half = 3 * np.sqrt(scenario.planner.spread) * np.asarray(scenario.prior.sigma_init) / 2
    fn = expected_stability_fn(model, scenario)
    fig, axes = plt.subplots(len(dts), 2, figsize=(10, 3.8 * len(dts)), squeeze=False)
    names = (f"x ({LENGTH_UNIT})", f"y ({LENGTH_UNIT})", f"theta ({ANGLE_UNIT})")
    for row, dt in zip(axes, dts, strict=True):
        parts, w = weighted_particles(dt, sites, max_particles)
        if grasp is not None and len(dts) == 1:
            centre, what = np.asarray(grasp, float), "grasp"
        else:
            centre, what = _landscape_centre(dt, parts, w)
        pj = {s: jnp.asarray(v) for s, v in parts.items()}
        for ax, (i, j) in zip(row, ((0, 1), (1, 2)), strict=True):
            a = np.linspace(centre[i] - half[i], centre[i] + half[i], n)
            b = np.linspace(centre[j] - half[j], centre[j] + half[j], n)
            A, B = np.meshgrid(a, b)
            g = np.tile(centre, (n * n, 1))
            g[:, i], g[:, j] = A.ravel(), B.ravel()
            z = np.asarray(fn(pj, jnp.asarray(w), jnp.asarray(g))).reshape(n, n)
            im = ax.pcolormesh(A, B, z, shading="auto", vmin=0, vmax=max(1e-3, float(z.max())),
                               cmap="viridis")
            ax.plot(centre[i], centre[j], "wx", ms=9, mew=2)
            ax.set_xlabel(f"grasp {names[i]}")
            ax.set_ylabel(f"grasp {names[j]}")
            fig.colorbar(im, ax=ax, label="P(S | G)")
        t = int(dt.attrs.get("attempt", 0))
        when = f"after attempt {t}" if t else "prior"
        row[0].set_title(f"{when}: (x, y) at theta = {centre[2]:.1f} {ANGLE_UNIT} ({what})", fontsize=10)
        row[1].set_title(f"{when}: (y, theta) at x = {centre[0]:.2f} {LENGTH_UNIT}", fontsize=10)
    fig.tight_layout()
    return fig
