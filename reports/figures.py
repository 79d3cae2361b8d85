"""Figures: ArviZ diagnostics plots and the paper's domain figures (Fig. 3, Fig. 4).

Everything is headless (matplotlib Agg). Every function returns a matplotlib ``Figure`` (or
an arviz-plots ``PlotCollection`` for the ArviZ plots); :func:`save_figure` writes a PNG
atomically; :func:`generate_run_figures` makes every missing figure of a run directory from
its saved DataTrees. ``CAPTIONS`` says what to look for in each figure.

Domain figures evaluate the NumPyro models (log-densities read off model traces), never
re-written formulas, so an alternative model is plotted correctly without changes here.
"""

from __future__ import annotations

import functools
import io
from pathlib import Path
from typing import NamedTuple

import matplotlib

matplotlib.use("Agg")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.lines  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
import xarray as xr  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from numpyro import handlers  # noqa: E402

from probgrasp.inference.planner import expected_stability  # noqa: E402
from probgrasp.models import Observations, Scenario, get_model, stability_prob_fn  # noqa: E402
from probgrasp.reports.io import atomic_write_bytes  # noqa: E402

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
    "ess_tempering",
    "arviz_trace",
    "arviz_rank",
    "arviz_pair",
    "arviz_energy",
    "generate_run_figures",
]

POSE_SITES = ("x0", "y0", "theta0")
AXIS_STYLE = {"x": dict(color="red", ls="-"), "y": dict(color="green", ls="--"),
              "theta": dict(color="blue", ls="-")}
ENGINE_COLORS = {"pf-paper": "C0", "pf-bayes": "C1", "smc": "C2", "nuts": "C3", "grid": "0.45"}
LENGTH_UNIT = "units"  # scenarios give lengths in one unnamed unit (the paper's rectangle is 6 x 2)
ANGLE_UNIT = "deg"

CAPTIONS = {
    "fig3_likelihoods": (
        "Paper Fig. 3. (a) Tactile model p(d | d*): density of a measured contact distance d "
        "around the simulated distance d*, read off the NumPyro tactile model. (b) Stability "
        "model P(S | G, O) along each axis of the gripper pose in the object frame (x red, y "
        "dashed green, theta blue, top axis in degrees). Look for: narrow y and theta bumps "
        "(a grasp must be centred and aligned), a wide x bump (x0 is hardly observable)."
    ),
    "fig4_particle_clouds": (
        "Paper Fig. 4 (a)-(c). Belief over the object pose before the first and after every "
        "attempt: posterior draws (green points, x0 vs y0), the orientation theta0 of 14 of "
        "them (blue ticks along the object's long axis), the true pose (black star) with the "
        "true rectangle (black outline) where the run knows it, and the grasp just made (red: "
        "closing axis through the gripper centre). Look for: the cloud shrinking onto the true "
        "pose; after the first grasp, two orientation clusters near +-15 degrees."
    ),
    "fig4d_planner": (
        "Paper Fig. 4 (d). Distribution of the expected stability P(S | G, O) over the "
        "planner's grasp particles (Alg. 2), one panel per planned attempt; the dashed line is "
        "the chosen grasp's P(S), the dotted line the stopping threshold. Look for: a clear best "
        "grasp above the threshold when the loop stopped."
    ),
    "stability_landscape": (
        "Expected stability P(S | G) = sum_i w_i P(S | G, O_i) over the planner's search space, "
        "one row per belief (after each attempt): left the (x, y) slice at the grasp's theta, "
        "right the (y, theta) slice at its x; the white cross is the next planned grasp (or, "
        "where the loop stopped, the grasp just made). Look for: a single clear peak (a "
        "confident belief) or several ridges (ambiguous orientation, after the first grasp)."
    ),
    "marginals_overlay": (
        "Marginal posterior of each pose coordinate after every attempt (one row per attempt), "
        "each engine's weighted particle histogram overlaid on the dense-grid reference "
        "posterior (thick black; probgrasp.inference.grid.grid_posterior of the saved "
        "observations) and the true pose (dashed vertical line) where the run knows it. "
        "Look for: engines that miss a theta0 mode or are much wider or narrower than the grid."
    ),
    "marginals_overlay_exact": (
        "Marginal posterior of each pose coordinate after every attempt (one row per attempt), "
        "each engine's weighted particle histogram overlaid on the draws of the exact engine "
        "(thick black) and the true pose (dashed vertical line) where the run knows it. "
        "Look for: engines that miss a mode or are much wider or narrower than the reference."
    ),
    "marginals_overlay_noref": (
        "Marginal posterior of each latent coordinate after every attempt (one row per attempt), "
        "each engine's weighted particle histogram and the true pose (dashed vertical line) "
        "where the run knows it. No dense-grid reference: the grid covers pose-only models "
        "(x0, y0, theta0) and this model has more latent sites. Look for: engines that "
        "disagree, or miss a mode."
    ),
    "ess_tempering": (
        "Left: health of each engine's belief after each attempt (minimum over replicates): "
        "for weighted particle sets the Kish ESS 1/sum(w^2) of the weights before resampling "
        "(solid) and the number of distinct ancestors that survive resampling (dotted); for "
        "MCMC engines the arviz-stats bulk ESS (dashed); exact engines need none. Grey dotted "
        "line: the ESS < 400 flag. Right: tempering schedule (inverse temperature per step) "
        "of every engine that records one, per attempt. Look for: ESS or ancestors collapsing "
        "to a few particles; tempering needing many small steps (a sharply informative "
        "measurement)."
    ),
    "ess": (
        "Health of each engine's belief after each attempt (minimum over replicates): for "
        "weighted particle sets the Kish ESS 1/sum(w^2) of the weights before resampling "
        "(solid) and the number of distinct ancestors that survive resampling (dotted); for "
        "MCMC engines the arviz-stats bulk ESS (dashed); exact engines need none. Grey dotted "
        "line: the ESS < 400 flag. No engine of this run records a tempering schedule. Look "
        "for: ESS or ancestors collapsing to a few particles."
    ),
    "trace": (
        "ArviZ trace plot of the posterior draws (one line per chain / replicate). Look for: "
        "chains that disagree (a stuck chain shows as a separate band or density)."
    ),
    "rank": (
        "ArviZ rank plot (fractional-rank ECDF differences per chain with simultaneous "
        "envelope). Look for: curves leaving the envelope (chains not mixing)."
    ),
    "pair": (
        "ArviZ pair plot of (x0, y0, theta0) posterior draws. Look for: correlations between "
        "y0 and theta0 and the two theta0 modes after the first grasp."
    ),
    "energy": (
        "ArviZ energy plot (NUTS): marginal energy vs energy transition distributions with "
        "BFMI per chain. Look for: a transition distribution much narrower than the marginal "
        "(BFMI < 0.3), meaning poor exploration."
    ),
}


class FigureInfo(NamedTuple):
    name: str
    path: Path
    caption: str


def save_figure(fig, path, dpi: int = 100) -> Path:
    """PNG of a matplotlib figure (or arviz-plots PlotCollection), written atomically."""
    if not isinstance(fig, Figure):
        fig = fig.viz["figure"].item() if hasattr(fig, "viz") else fig
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def _scenario_of(dt: xr.DataTree) -> Scenario:
    return Scenario.from_toml(str(dt.attrs["scenario"]))


def _unit(site: str) -> str:
    return ANGLE_UNIT if "theta" in site else LENGTH_UNIT


def _label(site: str) -> str:
    """Axis label of a latent site with its unit: ``x0 (units)``, ``theta0 (deg)``."""
    return f"{site} ({_unit(site)})"


def true_pose_of(dt: xr.DataTree, scenario: Scenario | None = None):
    """The true object pose ``(x, y, theta)`` a belief DataTree records, or None.

    Read from ``constant_data.true_pose`` (simulated runs store the scenario's true pose there);
    a tree without that variable falls back to ``scenario.object.true_pose`` when a scenario is
    given.  A run from recorded measurements (``data_source = "recorded"``) knows no true pose:
    then None, and figures draw no true pose.
    """
    if dt.attrs.get("data_source") == "recorded":
        return None
    if "constant_data" in dt.children and "true_pose" in dt["constant_data"]:
        v = np.asarray(dt["constant_data"]["true_pose"].values, float).reshape(-1)
    elif scenario is not None and scenario.object.true_pose is not None:
        v = np.asarray(scenario.object.true_pose, float).reshape(-1)
    else:
        return None
    return v if v.shape == (3,) and np.all(np.isfinite(v)) else None


# --- Fig. 3 -------------------------------------------------------------------------------


def tactile_density(scenario: Scenario, model=None, n: int = 401):
    """``(d - d*, p(d | d*))`` for finger 1 of a centred grasp, from the model's ``distance`` site.

    The density is the ``distance`` site's distribution in a trace of the tactile model
    (grasp at the origin, object at the prior mean), evaluated on a grid of readings.
    """
    model = get_model(scenario.model) if model is None else model
    pose = dict(zip(POSE_SITES, np.asarray(scenario.prior.mean, float), strict=True))
    obs = Observations.empty(1).append(jnp.zeros(3), jnp.ones(2), jnp.ones(2, bool), check=False)

    def tactile(scenario, obs):
        obj = model.object_prior(scenario)
        model.tactile_model(scenario, obj, obs)

    seeded = handlers.seed(handlers.substitute(tactile, data=pose), 0)
    tr = handlers.trace(seeded).get_trace(scenario, obs)
    fn, d_star = tr["distance"]["fn"], float(tr["d_star"]["value"][0, 0])
    spread = 5 * scenario.sensor.noise_sd
    d = np.linspace(d_star - spread, d_star + spread, n)
    values = jnp.broadcast_to(jnp.asarray(d)[:, None, None], (n, 1, 2))
    dens = np.exp(np.asarray(fn.log_prob(values))[:, 0, 0])
    return d - d_star, dens


def stability_profiles(scenario: Scenario, model=None, n: int = 301):
    """``{axis: (offset, P(S|G,O))}``: the model's stability with one grasp axis offset."""
    model = get_model(scenario.model) if model is None else model
    p_fn = jax.jit(jax.vmap(stability_prob_fn(model, scenario), (None, 0)))
    params = dict(zip(POSE_SITES, jnp.zeros(3), strict=True))
    others = [s for s in model.latent_sites(scenario) if s not in params]
    if others:  # extra latent sites (size, sensor biases ...): at their prior medians
        from numpyro.infer import Predictive

        draws = Predictive(model.object_prior, num_samples=512)(jax.random.key(0), scenario)
        for s in others:
            params[s] = jnp.median(jnp.asarray(draws[s]))
    widths = np.asarray(scenario.stability.widths, float)
    # x and y share one length axis (so their widths compare); theta gets a wider degree range
    # so its curve does not land exactly on top of x's
    span = {"x": 3.5 * widths[:2].max(), "y": 3.5 * widths[:2].max(), "theta": 5.0 * widths[2]}
    out = {}
    for i, axis in enumerate(("x", "y", "theta")):
        off = np.linspace(-span[axis], span[axis], n)
        grasp = np.zeros((n, 3))
        grasp[:, i] = off
        out[axis] = (off, np.asarray(p_fn(params, jnp.asarray(grasp))))
    return out


def fig3_likelihoods(scenario: Scenario, model=None) -> Figure:
    """Paper Fig. 3: (a) ``p(d|d*)``, (b) ``P(S|G,O)`` per axis, from the NumPyro models."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    off, dens = tactile_density(scenario, model)
    a.plot(off, dens, color="black")
    a.set_xlabel(f"d - d*  ({LENGTH_UNIT})")
    a.set_ylabel(f"p(d | d*)  (1/{LENGTH_UNIT})")
    a.set_title("(a) tactile model P(T | G, O)")
    prof = stability_profiles(scenario, model)
    top = b.twiny()
    for axis, (o, p) in prof.items():
        target = top if axis == "theta" else b
        target.plot(o, p, label=f"{axis}", lw=2 if axis == "x" else 1.5, **AXIS_STYLE[axis])
    b.set_xlabel(f"x, y offset of the grasp in the object frame ({LENGTH_UNIT})")
    top.set_xlabel(f"theta offset ({ANGLE_UNIT})", color="blue")
    b.set_ylabel("P(S = 1 | G, O)")
    b.set_ylim(0, 1.05)
    handles = b.get_lines() + top.get_lines()
    b.legend(handles, [h.get_label() for h in handles], loc="upper right")
    b.set_title("(b) stability model P(S | G, O)", pad=28)
    fig.tight_layout()
    return fig


# --- Fig. 4 -------------------------------------------------------------------------------


def _rectangle(scenario: Scenario, pose):
    x, y, th = (float(v) for v in pose)
    hl, hw = scenario.object.length / 2, scenario.object.width / 2
    corners = np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw], [-hl, -hw]])
    c, s = np.cos(np.radians(th)), np.sin(np.radians(th))
    return corners @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def _draws(dt: xr.DataTree, site: str) -> np.ndarray:
    return np.asarray(dt["posterior"][site].values).reshape(-1)


def fig4_particle_clouds(dts, scenario: Scenario | None = None, *, n_ticks: int = 14,
                         max_points: int = 1500, seed: int = 0) -> Figure:
    """Paper Fig. 4 (a)-(c): particle clouds after each attempt (one panel per DataTree).

    ``dts`` is the sequence of belief DataTrees of one engine, attempt 0 (prior) first. Every
    panel has the same limits and its own tick labels; the true pose (:func:`true_pose_of`) is
    marked where the run knows it.
    """
    dts = list(dts)
    scenario = _scenario_of(dts[0]) if scenario is None else scenario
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
        x, y, th = (_draws(dt, s) for s in POSE_SITES)
        pick = rng.permutation(x.size)[:max_points]
        ax.plot(x[pick], y[pick], ".", color="green", ms=2.5, alpha=0.6, zorder=2,
                label="posterior draws")
        ticks = rng.permutation(x.size)[:n_ticks]
        for j, i in enumerate(ticks):
            dx, dy = tick * np.cos(np.radians(th[i])), tick * np.sin(np.radians(th[i]))
            ax.plot([x[i] - dx, x[i] + dx], [y[i] - dy, y[i] + dy], color="blue", lw=1, zorder=3,
                    label="theta0 of a draw" if j == 0 else None)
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
        ax.set_xlabel(_label("x0"))
        ax.set_ylabel(_label("y0"))
        ax.set_xlim(centre[0] - hx, centre[0] + hx)
        ax.set_ylim(centre[1] - hy, centre[1] + hy)
        ax.set_aspect("equal")
    handles: dict = {}
    for ax in axes.flat[:n]:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    fig.tight_layout()
    leg = fig.legend(handles.values(), handles.keys(), loc="lower center", ncol=len(handles), fontsize=8,
                     bbox_to_anchor=(0.5, 1.0), frameon=False)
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
        ax.hist(cand_p, bins=np.linspace(0, 1, 41), color="tab:purple", alpha=0.8)
        ax.axvline(p_best, color="black", ls="--", label=f"chosen grasp P(S) = {p_best:.2f}")
        ax.axvline(threshold, color="grey", ls=":", label=f"threshold {threshold:g}")
        ax.set_xlabel("expected P(S | G, O) of a planner particle")
        ax.set_ylabel("planner particles")
        t = int(plan.attrs.get("attempt", k)) + 1 if isinstance(plan, xr.DataTree) else None
        ax.set_title(f"(d) planning attempt {t}" if t is not None else "(d) planner's grasp particles")
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return fig


@functools.cache
def _expected_stability_fn(model, scenario):
    """Eq. 4 with normalised ``weights``: the planner's :func:`inference.planner.expected_stability`."""

    @jax.jit
    def fn(params, weights, grasps):
        return expected_stability(model, scenario, params, jnp.log(weights), grasps)

    return fn


def _weighted_particles(dt: xr.DataTree, sites, max_particles: int, seed: int = 0):
    if "particles" in dt.children:
        ds = dt["particles"].to_dataset()
        parts = {s: ds[s].values.reshape(-1) for s in sites}
        lw = ds["log_weight"].values
        w = (np.exp(lw) / lw.shape[0]).reshape(-1)
    else:
        parts = {s: _draws(dt, s) for s in sites}
        w = np.full(parts[sites[0]].size, 1.0 / parts[sites[0]].size)
    n = w.size
    if n > max_particles:  # an unbiased thinning: resample by weight, then equal weights
        idx = np.random.default_rng(seed).choice(n, max_particles, p=w / w.sum())
        parts, w = {s: v[idx] for s, v in parts.items()}, np.full(max_particles, 1.0 / max_particles)
    return parts, w / w.sum()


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
    scenario = _scenario_of(dts[0]) if scenario is None else scenario
    model = get_model(scenario.model) if model is None else model
    sites = model.latent_sites(scenario)
    half = 3 * np.sqrt(scenario.planner.spread) * np.asarray(scenario.prior.sigma_init) / 2
    fn = _expected_stability_fn(model, scenario)
    fig, axes = plt.subplots(len(dts), 2, figsize=(10, 3.8 * len(dts)), squeeze=False)
    names = (f"x ({LENGTH_UNIT})", f"y ({LENGTH_UNIT})", f"theta ({ANGLE_UNIT})")
    for row, dt in zip(axes, dts, strict=True):
        parts, w = _weighted_particles(dt, sites, max_particles)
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


# --- engines compared ------------------------------------------------------------------------


def _weighted_hist(dt, site, bins):
    parts, w = _weighted_particles(dt, (site,), max_particles=10**9)
    dens, _ = np.histogram(parts[site], bins=bins, weights=w, density=True)
    return dens


def observations_of(dt: xr.DataTree, scenario: Scenario | None = None) -> Observations:
    """The measurement history a belief DataTree was conditioned on (``constant_data.grasp``,
    ``observed_data``), in a buffer of the scenario's capacity (``loop.max_attempts``)."""
    scenario = _scenario_of(dt) if scenario is None else scenario
    n = int(dt["constant_data"].sizes.get("attempt", 0)) if "constant_data" in dt.children else 0
    obs = Observations.empty(max(scenario.loop.max_attempts, n))
    if n == 0:
        return obs
    od = dt["observed_data"]
    grasp = np.asarray(dt["constant_data"]["grasp"].values, float)
    dist, touched = np.asarray(od["distance"].values, float), np.asarray(od["touched"].values, bool)
    for i in range(n):
        obs = obs.append(grasp[i], dist[i], touched[i])
    if "stable" in od:
        for i, v in enumerate(np.asarray(od["stable"].values, float)):
            if np.isfinite(v):
                obs = obs.with_outcome(i, v)
    return obs


def reference_available(scenario: Scenario, model=None) -> bool:
    """Whether :func:`grid_references` can compute a dense-grid reference for this model
    (``inference.grid`` covers pose-only models: latent sites exactly ``(x0, y0, theta0)``)."""
    from probgrasp.inference.grid import GRID_SITES

    model = get_model(scenario.model) if model is None else model
    return tuple(model.latent_sites(scenario)) == tuple(GRID_SITES)


def grid_references(dts, scenario: Scenario | None = None, model=None, *,
                    max_points: int = 2**20) -> dict:
    """``attempt -> GridPosterior``: the dense-grid reference posterior
    (``probgrasp.inference.grid.grid_posterior``) of each belief's saved observations, for
    attempts >= 1; empty where the model is not pose-only.  ``max_points`` (1M cells) keeps
    it to about a second per attempt; the moments agree with the 4M-cell default to ~1e-6."""
    from probgrasp.inference.grid import grid_posterior

    dts = list(dts)
    if not dts:
        return {}
    scenario = _scenario_of(dts[0]) if scenario is None else scenario
    model = get_model(scenario.model) if model is None else model
    if not reference_available(scenario, model):
        return {}
    out = {}
    for dt in dts:
        t = int(dt.attrs.get("attempt", 0))
        if t >= 1 and t not in out:
            out[t] = grid_posterior(model, scenario, observations_of(dt, scenario), max_points=max_points)
    return out


def _color(name, i):
    return ENGINE_COLORS.get(name, f"C{(4 + i) % 10}")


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
            allv = np.concatenate([_draws(dt, site) for dt in here.values()])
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
                if _is_exact(dt) and ref is None:
                    ax.plot(mids, dens, color="black", lw=2.5, label=f"{name} (exact reference)")
                else:
                    ax.step(mids, dens, where="mid", color=_color(name, i), lw=1.2, label=name)
            if truth is not None:
                ax.axvline(truth, color="crimson", ls="--", lw=1.2, label="true pose")
            ax.set_xlabel(_label(site))
            ax.set_ylabel(f"density (1/{_unit(site)})")
            ax.set_xlim(edges[0], edges[-1])
            ax.set_title(f"after attempt {t}: {site}" if t else f"prior: {site}", fontsize=10)
    handles: dict = {}
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    fig.tight_layout()
    fig.legend(handles.values(), handles.keys(), loc="lower center", ncol=len(handles), fontsize=8,
               bbox_to_anchor=(0.5, 1.0), frameon=False)
    return fig


_TEMPER_NAMES = ("tempering", "tempering_param", "lmbda", "lambda", "beta", "temperature",
                 "tempering_schedule")


def _is_exact(dt) -> bool:
    """Whether a belief DataTree comes from an exact reference engine (engine contract ``kind``)."""
    return str(dt.attrs.get("kind", "")) == "exact"


def _stat_min(dt, key):
    if "sample_stats" not in dt.children or key not in dt["sample_stats"]:
        return None
    v = np.asarray(dt["sample_stats"][key].values, float)
    v = v[np.isfinite(v)]
    return float(v.min()) if v.size else None


def _ess_bulk(dt) -> float:
    import arviz_stats as azs

    ess = azs.ess(dt, var_names=[s for s in POSE_SITES if s in dt["posterior"]], method="bulk")
    return float(min(ess[v].values.min() for v in ess.data_vars))


def _ess_series(dt) -> dict:
    """``label -> value`` of what tells one belief's health (empty for exact engines and for
    the prior, which no update produced): the engine contract's ESS before resampling and
    distinct ancestors where recorded, else (MCMC) the arviz-stats bulk ESS, else the Kish ESS
    of the stored weights."""
    if _is_exact(dt) or int(dt.attrs.get("attempt", 1)) == 0:
        return {}
    out = {}
    for key, label in (("ess_before_resampling", "ESS before resampling"),
                       ("distinct_ancestors", "distinct ancestors")):
        v = _stat_min(dt, key)
        if v is not None:
            out[label] = v
    if not out:
        if str(dt.attrs.get("kind", "")) == "mcmc":
            out["bulk ESS"] = _ess_bulk(dt)
        elif int(dt.attrs.get("weighted", 0)) and "particles" in dt.children:
            lw = dt["particles"]["log_weight"].values
            out["Kish ESS of the weights"] = float(np.min(1 / np.sum(np.exp(2 * lw), -1)))
    return out


def _tempering(dt):
    if "sample_stats" not in dt.children:
        return None
    ss = dt["sample_stats"]
    for key in _TEMPER_NAMES:
        if key in ss:
            v = np.asarray(ss[key].values, float)
            return v.reshape(-1, v.shape[-1])[0] if v.ndim > 1 else v.reshape(-1)
    return None


def ess_panels(runs: dict) -> tuple[bool, bool]:
    """``(has_ess, has_tempering)``: whether :func:`ess_tempering` has anything to draw in each
    panel (an ESS needs a non-exact engine with an attempt; a schedule a ``tempering``
    sample stat). Reads the trees' kinds and sample stats, never engine names."""
    has_ess = any(_ess_series(dt) for dts in runs.values() for dt in dts)
    has_temper = any(_tempering(dt) is not None for dts in runs.values() for dt in dts)
    return has_ess, has_temper


_ESS_STYLE = {"ESS before resampling": "o-", "distinct ancestors": "^:", "bulk ESS": "s--",
              "Kish ESS of the weights": "d-"}


def ess_tempering(runs: dict) -> Figure:
    """ESS per attempt for every engine and the tempering schedule per attempt.

    ``runs``: engine name -> list of belief DataTrees ordered by attempt. Weighted engines
    show the ESS before resampling and the distinct ancestors they record (the Kish ESS of
    the stored, resampled weights is always N and says nothing); MCMC engines the arviz-stats
    bulk ESS (dashed); exact engines and the prior are left out. The schedule panel is drawn
    for every tree with a ``tempering`` sample stat (any engine); a panel with nothing to draw
    is left out (``ValueError`` when both are empty).
    """
    has_ess, has_temper = ess_panels(runs)
    if not (has_ess or has_temper):
        raise ValueError("ess_tempering: no engine recorded an ESS or a tempering schedule")
    n_panels = int(has_ess) + int(has_temper)
    fig, axes = plt.subplots(1, n_panels, figsize=(5 * n_panels, 3.4), squeeze=False)
    panels = list(axes[0])
    a = panels.pop(0) if has_ess else None
    b = panels.pop(0) if has_temper else None
    from probgrasp.reports.diagnostics import ESS_MIN

    for i, (name, dts) in enumerate(runs.items()):
        if a is not None:
            series: dict[str, tuple[list, list]] = {}
            for dt in dts:
                for label, v in _ess_series(dt).items():
                    ts, vs = series.setdefault(label, ([], []))
                    ts.append(int(dt.attrs.get("attempt", 0)))
                    vs.append(max(v, 0.5))  # log axis
            for label, (ts, vs) in series.items():
                a.plot(ts, vs, _ESS_STYLE.get(label, "o-"), color=_color(name, i), label=f"{name}: {label}")
        if b is not None:
            for dt in dts:
                v = _tempering(dt)
                if v is not None and v.size:
                    tt = int(dt.attrs.get("attempt", 0))
                    b.plot(np.arange(1, v.size + 1), v, ".-", label=f"{name} attempt {tt}")
    if a is not None:
        a.axhline(ESS_MIN, color="grey", ls=":", label=f"ESS < {ESS_MIN} flag")
        a.set_xlabel("attempt")
        a.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        a.set_ylabel("particles (min over replicates)")
        a.set_yscale("log")
        a.legend(fontsize=7)
        a.set_title("effective sample size")
    if b is not None:
        b.set_xlabel("tempering step")
        b.set_ylabel("inverse temperature")
        b.set_ylim(-0.02, 1.05)
        b.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        b.legend(fontsize=7)
        b.set_title("tempering schedule")
    fig.tight_layout()
    return fig


# --- ArviZ plots -----------------------------------------------------------------------------


def _posterior_only(dt: xr.DataTree, stats=("diverging",), var_names=POSE_SITES):
    """Posterior (+ the draw-level sample stats arviz-plots understands), its sites renamed
    with their units (``x0 (units)``, ``theta0 (deg)``) so that ArviZ's axis labels carry
    them; returns the tree and the renamed ``var_names``."""
    post = dt["posterior"].to_dataset()
    names = {v: _label(v) for v in var_names if v in post}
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


# --- run directory -----------------------------------------------------------------------------


def generate_run_figures(run_dir, *, beliefs: dict[str, list], engine: str | None = None,
                         force: bool = False, failures: list | None = None) -> list[FigureInfo]:
    """Every figure of a run directory, made from its files only when missing (or ``force``).

    ``beliefs``: ``engine -> [DataTree after t attempts, t = 0, 1, ...]``, loaded by the caller
    (``probgrasp.rundir.RunDir.beliefs_by_engine``).

    ``engine`` picks the engine whose episode Fig. 4 shows (default: ``summary.json``'s engine,
    else the first). Returns the figures in report order with captions. With a ``failures``
    list, a figure that cannot be made is skipped and ``(name, error)`` appended to it;
    without one, the error propagates.
    """
    import json

    run_dir = Path(run_dir)
    fig_dir = run_dir / "figures"
    scenario = Scenario.from_toml((run_dir / "scenario.toml").read_text())
    files = beliefs
    if engine is None:
        try:
            engine = json.loads((run_dir / "summary.json").read_text()).get("engine")
        except (OSError, ValueError):
            engine = None
    if engine not in files:
        engine = next(iter(files), None)
    def beliefs(name):  # noqa: F811 - the loaded beliefs of one engine
        return files[name]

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
        dts = beliefs(name)
        later = [dt for dt in dts if int(dt.attrs.get("attempt", 0)) > 0]
        return later or dts[:1]

    make("fig3_likelihoods", lambda: fig3_likelihoods(scenario))
    if engine is not None:
        make("fig4_particle_clouds", lambda: fig4_particle_clouds(beliefs(engine), scenario))
        planned = [dt for dt in beliefs(engine) if "planner" in dt.children]
        if planned:
            make("fig4d_planner", lambda: fig4d_planner(planned, scenario.stability.threshold))
        make("stability_landscape", lambda: stability_landscape(updated(engine), scenario))
    if files:
        # the dense grid is the reference wherever it applies (pose-only models), computed from
        # the saved observations; otherwise an exact engine's draws, if the run has one
        model = get_model(scenario.model)
        if reference_available(scenario, model):
            first = next(iter(files))
            key, refs = "marginals_overlay", lambda: grid_references(updated(first), scenario, model)
        else:
            exact = any(_is_exact(beliefs(n)[-1]) for n in files)
            key, refs = ("marginals_overlay_exact" if exact else "marginals_overlay_noref"), dict
        make("marginals_overlay", lambda: marginals_overlay(
            {n: updated(n) for n in files}, grid=refs(), sites=model.latent_sites(scenario),
            true_pose=true_pose_of(beliefs(next(iter(files)))[-1], scenario)), key)
        runs = {n: beliefs(n) for n in files if not _is_exact(beliefs(n)[-1])}
        has_ess, has_temper = ess_panels(runs)
        if has_ess or has_temper:  # nothing to draw for exact engines: no empty figure
            make("ess_tempering", lambda: ess_tempering(runs), "ess_tempering" if has_temper else "ess")
    for name in files:
        for dt in updated(name):
            if _is_exact(dt):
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


def plot_sbc(result, path, *, bins: int | None = None):
    """Rank histograms (top) and ECDF-difference plots with the simultaneous band (bottom).

    The histogram's grey band is the pointwise 99% binomial range of a bin count; the ECDF
    panel's band is the simultaneous ``1 - alpha`` band of one site.  Each title gives the
    site's verdict (Holm over the sites, inconclusive below the power minimum) with its raw and
    Holm-adjusted p-values.
    """
    from scipy import stats

    from probgrasp.inference.studies.calibration import SBCResult, ecdf_uniformity_test, rank_histogram

    if isinstance(result, dict):
        result = SBCResult.from_dict(result)
    sites = result.sites
    test = ecdf_uniformity_test(result.ranks, result.num_draws, alpha=result.alpha,
                                n_sim=result.null_sims)
    fig, axes = plt.subplots(2, len(sites), figsize=(3.2 * len(sites), 5.6), squeeze=False)
    r = result.replications
    for i, s in enumerate(sites):
        edges, counts, _ = rank_histogram(result.ranks[:, i], result.num_draws, bins)
        p_bin = np.diff(edges) / (result.num_draws + 1)
        lo, hi = stats.binom.ppf(0.005, r, p_bin), stats.binom.ppf(0.995, r, p_bin)
        ax = axes[0, i]
        ax.bar(edges[:-1], counts, width=np.diff(edges), align="edge", color="C0", alpha=0.8)
        ax.fill_between(edges, np.r_[lo, lo[-1]], np.r_[hi, hi[-1]], step="post", color="0.6",
                        alpha=0.35, lw=0)
        ax.set_title(f"{s}: {result.verdicts[s]}\n(p={result.p_values[s]:.3g}, "
                     f"Holm {result.p_adjusted[s]:.3g})", fontsize=9)
        ax.set_xlabel("rank of true value")
        ax = axes[1, i]
        z = test["z"]
        ax.fill_between(z, test["lower"] - z, test["upper"] - z, step="mid", color="0.6", alpha=0.35,
                        lw=0)
        ax.step(z, test["ecdf"][i] - z, where="mid",
                color="C3" if result.verdicts[s] == "MISCALIBRATED" else "C0")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel("fractional rank")
    axes[0, 0].set_ylabel("count")
    axes[1, 0].set_ylabel("ECDF - uniform")
    fig.suptitle(f"SBC {result.engine} on {result.scenario}, {len(result.grasps)} attempt(s), "
                 f"R={r}, L={result.num_draws}, {100 * (1 - result.alpha):g}% simultaneous band per "
                 f"site, Holm over sites; verdict {result.verdict}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

