"""Paper Fig. 4: the belief's particle clouds after each attempt (a)-(c) and the planner's
grasp particles (d)."""

from __future__ import annotations

import matplotlib.lines
import matplotlib.pyplot as plt
import numpy as np
import xarray as xr
from matplotlib.figure import Figure

from probgrasp.models import POSE_SITES, Scenario
from probgrasp.reports.belief_trees import draws, scenario_of, true_pose_of
from probgrasp.reports.figures.style import axis_label, legend_above


def _rectangle(scenario: Scenario, pose):
    x, y, th = (float(v) for v in pose)
    hl, hw = scenario.object.length / 2, scenario.object.width / 2
    corners = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw], [-hl, -hw]])
    c, s = np.cos(np.radians(th)), np.sin(np.radians(th))
    return corners @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def fig4_particle_clouds(dts, scenario: Scenario | None = None, *, n_ticks: int = 14,
                         max_points: int = 1500, seed: int = 0) -> Figure:
    """Paper Fig. 4 (a)-(c): particle clouds after each attempt (one panel per DataTree).

    ``dts`` is the sequence of belief DataTrees of one engine, attempt 0 (prior) first. Every
    panel has the same limits and its own tick labels; the true pose (:func:`true_pose_of`) is
    marked where the run knows it.
    """
    dts = list(dts)
    scenario = scenario_of(dts[0]) if scenario is None else scenario
    true_pose = true_pose_of(dts[-1], scenario)
    centre = np.asarray(scenario.prior.mean, float) if true_pose is None else true_pose
    rng = np.random.default_rng(seed)
    n = len(dts)
    ncol = min(n, 3)
    nrow = -(-n // ncol)
    # no shared axes: with a partly empty last row, sharex would leave the upper panels
    # without x tick labels; the limits are set equal below instead
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.8 * ncol, 3.1 * nrow), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_axis_off()
    letters = "abcdefghijklmnop"
    tick = 0.025 * scenario.object.length
    # zoom on the belief (about 5 prior sd around the true pose); the rectangle shows in part
    hx = max(5 * scenario.prior.sigma_init[0], 0.25 * scenario.object.length)
    hy = max(3.5 * scenario.prior.sigma_init[1], 0.5 * scenario.object.width)
    for k, (ax, dt) in enumerate(zip(axes.flat, dts, strict=False)):
        x, y, th = (draws(dt, s) for s in POSE_SITES)
        pick = rng.permutation(x.size)[:max_points]
        ax.plot(x[pick], y[pick], ".", color="green", ms=2.5, alpha=0.6, zorder=2,
                label="posterior draws")
        i = rng.permutation(x.size)[:n_ticks]
        dx, dy = tick * np.cos(np.radians(th[i])), tick * np.sin(np.radians(th[i]))
        # one line, its segments split by NaN: one artist to draw, not one per tick
        nan = np.full(i.size, np.nan)
        ax.plot(np.stack([x[i] - dx, x[i] + dx, nan], 1).ravel(),
                np.stack([y[i] - dy, y[i] + dy, nan], 1).ravel(), color="blue", lw=1, zorder=3,
                label="theta0 of a draw")
        if true_pose is not None:
            r = _rectangle(scenario, true_pose)
            ax.plot(r[:, 0], r[:, 1], color="black", lw=1, label="true object")
            ax.plot(true_pose[0], true_pose[1], "*", color="black", ms=11, mfc="white", mew=1.3,
                    zorder=5, label="true pose")
        t = int(dt.attrs.get("attempt", k))
        if t > 0 and "constant_data" in dt.children and dt["constant_data"].sizes.get("attempt", 0) >= t:
            g = np.asarray(dt["constant_data"]["grasp"].values)[t - 1]
            u = np.array([-np.sin(np.radians(g[2])), np.cos(np.radians(g[2]))])
            reach = scenario.gripper.max_opening / 2
            ax.plot([g[0] - reach * u[0], g[0] + reach * u[0]], [g[1] - reach * u[1], g[1] + reach * u[1]],
                    color="red", lw=1, label="grasp just made")
            ax.plot(g[0], g[1], "+", color="red", ms=8)
        ax.set_title(f"({letters[k % 16]}) after attempt {t}" if t else f"({letters[k % 16]}) prior")
        ax.set_xlabel(axis_label("x0"))
        ax.set_ylabel(axis_label("y0"))
        ax.set_xlim(centre[0] - hx, centre[0] + hx)
        ax.set_ylim(centre[1] - hy, centre[1] + hy)
        ax.set_aspect("equal")
    handles: dict = {}
    for ax in axes.flat[:n]:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    leg = legend_above(fig, handles)
    for h in leg.legend_handles:  # the draws' dots are tiny: show them legibly in the legend
        if isinstance(h, matplotlib.lines.Line2D) and h.get_marker() == ".":
            h.set_markersize(8)
    return fig


def _plan_arrays(plan):
    if isinstance(plan, xr.DataTree):
        ds = plan["planner"].to_dataset()
        return (ds["candidates"].values, ds["candidate_p"].values, ds["grasp"].values,
                float(ds["p_stable"].values))
    return (np.asarray(plan.candidates), np.asarray(plan.candidate_p), np.asarray(plan.grasp),
            float(plan.p_stable))


def fig4d_planner(plans, threshold: float = 0.5) -> Figure:
    """Paper Fig. 4 (d): histogram of expected ``P(S|G,O)`` over the planner's particles.

    ``plans``: one plan or a list of them (one panel each, in attempt order); a plan is a
    ``PlanResult`` (``candidates``, ``candidate_p``, ``grasp``, ``p_stable``) or a belief
    DataTree with a ``planner`` group (the plan made from belief ``t`` is attempt ``t + 1``'s).
    """
    plans = list(plans) if isinstance(plans, list | tuple) else [plans]
    n = len(plans)
    ncol = min(n, 3)
    nrow = -(-n // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.6 * ncol, 3.3 * nrow), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_axis_off()
    for k, (ax, plan) in enumerate(zip(axes.flat, plans, strict=False)):
        _, cand_p, _, p_best = _plan_arrays(plan)
        bins = np.linspace(0, 1, 41)
        # the histogram as one filled outline (a hist draws a patch per bin, 40 artists)
        ax.stairs(np.histogram(cand_p, bins=bins)[0], bins, fill=True, color="tab:purple", alpha=0.8)
        ax.axvline(p_best, color="black", ls="--", label=f"chosen grasp P(S) = {p_best:.2f}")
        ax.axvline(threshold, color="grey", ls=":", label=f"threshold {threshold:g}")
        ax.set_xlabel("expected P(S | G, O) of a planner particle")
        ax.set_ylabel("planner particles")
        t = int(plan.attrs.get("attempt", k)) + 1 if isinstance(plan, xr.DataTree) else None
        ax.set_title(f"(d) planning attempt {t}" if t is not None else "(d) planner's grasp particles")
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return fig
