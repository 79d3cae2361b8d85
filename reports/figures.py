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
ENGINE_COLORS = {"pf-paper": "C0", "pf-bayes": "C1", "smc": "C2", "nuts": "C3", "grid": "black"}

CAPTIONS = {
    "fig3_likelihoods": (
        "Paper Fig. 3. (a) Tactile model p(d | d*): density of a measured contact distance d "
        "around the simulated distance d*, read off the NumPyro tactile model. (b) Stability "
        "model P(S | G, O) along each axis of the gripper pose in the object frame (x red, y "
        "dashed green, theta blue, top axis in degrees). Look for: narrow y and theta bumps "
        "(a grasp must be centred and aligned), a wide x bump (x0 is hardly observable)."
    ),
    "fig4_particle_clouds": (
        "Paper Fig. 4 (a)-(c). Belief over the object pose after each attempt: posterior draws "
        "(green points, x0 vs y0), the orientation theta0 of 14 of them (blue ticks along the "
        "object's long axis), the true rectangle (black outline) and the grasp just made "
        "(red: closing axis through the gripper centre). Look for: the cloud shrinking onto the "
        "true pose; after the first grasp, two orientation clusters near +-15 degrees."
    ),
    "fig4d_planner": (
        "Paper Fig. 4 (d). Distribution of the expected stability P(S | G, O) over the "
        "planner's grasp particles (Alg. 2) for the final planned grasp; the dashed line is the "
        "chosen grasp's P(S), the dotted line the stopping threshold. Look for: a clear best "
        "grasp above the threshold when the loop stopped."
    ),
    "stability_landscape": (
        "Expected stability P(S | G) = sum_i w_i P(S | G, O_i) over the planner's search space "
        "for the final belief: left the (x, y) slice at the planned theta, right the (y, theta) "
        "slice at the planned x; the white cross is the planned grasp. Look for: a single "
        "clear peak (a confident belief) or several ridges (ambiguous orientation)."
    ),
    "marginals_overlay": (
        "Marginal posterior of each pose coordinate after the last attempt, every engine "
        "overlaid (weighted particle histograms) on the dense-grid reference (thick black). "
        "Look for: engines that miss a theta0 mode or are much wider or narrower than the grid."
    ),
    "ess_tempering": (
        "Left: Kish effective sample size of each engine's weights after each attempt (minimum "
        "over chains; particle filter: before resampling; MCMC engines: arviz bulk ESS, dashed; "
        "dotted line: the ESS < 400 flag). "
        "Right: SMC tempering schedule (inverse temperature per step) at each attempt. "
        "Look for: ESS collapsing to a few particles; tempering needing many small steps "
        "(a sharply informative measurement)."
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
    a.set_xlabel("d - d*  (length units)")
    a.set_ylabel("p(d | d*)")
    a.set_title("(a) tactile model P(T | G, O)")
    prof = stability_profiles(scenario, model)
    top = b.twiny()
    for axis, (o, p) in prof.items():
        target = top if axis == "theta" else b
        target.plot(o, p, label=f"{axis}", lw=2 if axis == "x" else 1.5, **AXIS_STYLE[axis])
    b.set_xlabel("x, y offset of the grasp in the object frame (length units)")
    top.set_xlabel("theta offset (degrees)", color="blue")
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

    ``dts`` is the sequence of belief DataTrees of one engine, attempt 0 (prior) first.
    """
    dts = list(dts)
    scenario = _scenario_of(dts[0]) if scenario is None else scenario
    true_pose = np.asarray(scenario.object.true_pose, float)
    rng = np.random.default_rng(seed)
    n = len(dts)
    ncol = min(n, 3)
    nrow = -(-n // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.6 * ncol, 2.9 * nrow), squeeze=False, sharex=True,
                             sharey=True)
    for ax in axes.flat[n:]:
        ax.set_axis_off()
    axes = axes.reshape(1, -1)
    letters = "abcdefghijklmnop"
    tick = 0.025 * scenario.object.length
    for k, (ax, dt) in enumerate(zip(axes[0], dts, strict=False)):
        x, y, th = (_draws(dt, s) for s in POSE_SITES)
        pick = rng.permutation(x.size)[:max_points]
        ax.plot(x[pick], y[pick], ".", color="green", ms=2.5, alpha=0.6, zorder=2)
        ticks = rng.permutation(x.size)[:n_ticks]
        for i in ticks:
            dx, dy = tick * np.cos(np.radians(th[i])), tick * np.sin(np.radians(th[i]))
            ax.plot([x[i] - dx, x[i] + dx], [y[i] - dy, y[i] + dy], color="blue", lw=1, zorder=3)
        r = _rectangle(scenario, true_pose)
        ax.plot(r[:, 0], r[:, 1], color="black", lw=1)
        t = int(dt.attrs.get("attempt", k))
        if t > 0 and "constant_data" in dt.children and dt["constant_data"].sizes.get("attempt", 0) >= t:
            g = np.asarray(dt["constant_data"]["grasp"].values)[t - 1]
            u = np.array([-np.sin(np.radians(g[2])), np.cos(np.radians(g[2]))])
            reach = scenario.gripper.max_opening / 2
            ax.plot([g[0] - reach * u[0], g[0] + reach * u[0]], [g[1] - reach * u[1], g[1] + reach * u[1]],
                    color="red", lw=1)
            ax.plot(g[0], g[1], "+", color="red", ms=8)
        ax.set_title(f"({letters[k % 16]}) after attempt {t}" if t else f"({letters[k % 16]}) prior")
        ax.set_xlabel("x0")
        ax.set_ylabel("y0")
        ax.set_aspect("equal")
    # zoom on the belief (about 5 prior sd around the true pose); the rectangle shows in part
    hx = max(5 * scenario.prior.sigma_init[0], 0.25 * scenario.object.length)
    hy = max(3.5 * scenario.prior.sigma_init[1], 0.5 * scenario.object.width)
    axes[0, 0].set_xlim(true_pose[0] - hx, true_pose[0] + hx)
    axes[0, 0].set_ylim(true_pose[1] - hy, true_pose[1] + hy)
    fig.tight_layout()
    return fig


def _plan_arrays(plan):
    if isinstance(plan, xr.DataTree):
        ds = plan["planner"].to_dataset()
        return (ds["candidates"].values, ds["candidate_p"].values, ds["grasp"].values,
                float(ds["p_stable"].values))
    return (np.asarray(plan.candidates), np.asarray(plan.candidate_p), np.asarray(plan.grasp),
            float(plan.p_stable))


def fig4d_planner(plan, threshold: float = 0.5) -> Figure:
    """Paper Fig. 4 (d): histogram of expected ``P(S|G,O)`` over the planner's particles.

    ``plan`` is a ``PlanResult`` (``candidates``, ``candidate_p``, ``grasp``, ``p_stable``) or a
    DataTree with a ``planner`` group.
    """
    _, cand_p, _, p_best = _plan_arrays(plan)
    fig, ax = plt.subplots(figsize=(5, 3.4))
    ax.hist(cand_p, bins=np.linspace(0, 1, 41), color="tab:purple", alpha=0.8)
    ax.axvline(p_best, color="black", ls="--", label=f"chosen grasp P(S) = {p_best:.2f}")
    ax.axvline(threshold, color="grey", ls=":", label=f"threshold {threshold:g}")
    ax.set_xlabel("expected P(S | G, O) of a planner particle")
    ax.set_ylabel("planner particles")
    ax.set_title("(d) planner's grasp particles")
    ax.legend(fontsize=8)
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


def stability_landscape(dt: xr.DataTree, scenario: Scenario | None = None, model=None, *,
                        grasp=None, n: int = 41, max_particles: int = 400) -> Figure:
    """Expected stability ``sum_i w_i P(S|G,O_i)`` (eq. 4) on 2-D slices of the grasp space.

    Centred on ``grasp`` (default: the DataTree's planned grasp, else the weighted mean pose);
    extents are the planner's search spread (``planner.spread`` prior sds).
    """
    scenario = _scenario_of(dt) if scenario is None else scenario
    model = get_model(scenario.model) if model is None else model
    sites = model.latent_sites(scenario)
    parts, w = _weighted_particles(dt, sites, max_particles)
    if grasp is None:
        if "planner" in dt.children:
            grasp = dt["planner"]["grasp"].values
        else:
            grasp = np.array([np.sum(w * parts[s]) for s in POSE_SITES])
    grasp = np.asarray(grasp, float)
    half = 3 * np.sqrt(scenario.planner.spread) * np.asarray(scenario.prior.sigma_init) / 2
    fn = _expected_stability_fn(model, scenario)
    pj = {s: jnp.asarray(v) for s, v in parts.items()}
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, (i, j) in zip(axes, ((0, 1), (1, 2)), strict=True):
        a = np.linspace(grasp[i] - half[i], grasp[i] + half[i], n)
        b = np.linspace(grasp[j] - half[j], grasp[j] + half[j], n)
        A, B = np.meshgrid(a, b)
        g = np.tile(grasp, (n * n, 1))
        g[:, i], g[:, j] = A.ravel(), B.ravel()
        z = np.asarray(fn(pj, jnp.asarray(w), jnp.asarray(g))).reshape(n, n)
        im = ax.pcolormesh(A, B, z, shading="auto", vmin=0, vmax=max(1e-3, float(z.max())),
                           cmap="viridis")
        ax.plot(grasp[i], grasp[j], "wx", ms=9, mew=2)
        names = ("x", "y", "theta (deg)")
        ax.set_xlabel(f"grasp {names[i]}")
        ax.set_ylabel(f"grasp {names[j]}")
        fig.colorbar(im, ax=ax, label="P(S | G)")
    axes[0].set_title(f"(x, y) at theta = {grasp[2]:.1f}")
    axes[1].set_title(f"(y, theta) at x = {grasp[0]:.2f}")
    fig.tight_layout()
    return fig


# --- engines compared ------------------------------------------------------------------------


def _weighted_hist(dt, site, bins):
    parts, w = _weighted_particles(dt, (site,), max_particles=10**9)
    dens, _ = np.histogram(parts[site], bins=bins, weights=w, density=True)
    return dens


def marginals_overlay(dts: dict, grid=None, sites=POSE_SITES, bins: int = 60) -> Figure:
    """Each engine's marginal of each site (weighted particle histogram) over the grid reference.

    ``dts``: engine name -> belief DataTree (same attempt). ``grid``: an optional
    ``inference.grid.GridPosterior`` (``axes``, ``marginals``); otherwise an entry of ``dts`` from
    an exact engine (``kind = "exact"`` in its attributes, the dense grid) is the reference.
    """
    fig, axes = plt.subplots(1, len(sites), figsize=(4 * len(sites), 3.4), squeeze=False)
    for ax, site in zip(axes[0], sites, strict=True):
        allv = np.concatenate([_draws(dt, site) for dt in dts.values()])
        lo, hi = np.quantile(allv, [0.001, 0.999])
        pad = 0.1 * (hi - lo + 1e-9)
        edges = np.linspace(lo - pad, hi + pad, bins + 1)
        mids = 0.5 * (edges[1:] + edges[:-1])
        if grid is not None:
            ax.plot(np.asarray(grid.axes[site]), np.asarray(grid.marginals[site]), color="black", lw=2.5,
                    label="grid reference")
        for name, dt in dts.items():
            dens = _weighted_hist(dt, site, edges)
            exact = _is_exact(dt)
            if exact and grid is None:
                ax.plot(mids, dens, color="black", lw=2.5, label=f"{name} (reference)")
            elif not exact:
                ax.step(mids, dens, where="mid", color=ENGINE_COLORS.get(name), lw=1.2, label=name)
        ax.set_xlabel(site)
        ax.set_xlim(edges[0], edges[-1])
    axes[0, 0].set_ylabel("density")
    axes[0, -1].legend(fontsize=8)
    fig.tight_layout()
    return fig


_TEMPER_NAMES = ("tempering", "tempering_param", "lmbda", "lambda", "beta", "temperature",
                 "tempering_schedule")


def _is_exact(dt) -> bool:
    """Whether a belief DataTree comes from an exact reference engine (engine contract ``kind``)."""
    return str(dt.attrs.get("kind", "")) == "exact"


def _kish(dt) -> float:
    # weighted engines record the ESS before resampling: it is the informative one
    for key in ("ess_before_resampling", "ess"):
        if "sample_stats" in dt.children and key in dt["sample_stats"]:
            return float(np.nanmin(dt["sample_stats"][key].values))
    if "particles" in dt.children:
        lw = dt["particles"]["log_weight"].values
        return float(np.min(1 / np.sum(np.exp(2 * lw), -1)))
    return float("nan")


def _ess_bulk(dt) -> float:
    import arviz_stats as azs

    ess = azs.ess(dt, var_names=[s for s in POSE_SITES if s in dt["posterior"]], method="bulk")
    return float(min(ess[v].values.min() for v in ess.data_vars))


def ess_tempering(runs: dict) -> Figure:
    """Kish ESS per attempt for every engine and the SMC tempering schedule per attempt.

    ``runs``: engine name -> list of belief DataTrees ordered by attempt. Engines whose draws
    are unweighted (MCMC) show the arviz-stats bulk ESS (min over sites) instead, dashed.
    """
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.4))
    any_temper = False
    for name, dts in runs.items():
        t = [int(dt.attrs.get("attempt", i)) for i, dt in enumerate(dts)]
        if any(int(dt.attrs.get("weighted", 1)) or "ess" in dt["sample_stats"] for dt in dts[1:]):
            a.plot(t, [_kish(dt) for dt in dts], "o-", color=ENGINE_COLORS.get(name), label=name)
        else:
            a.plot(t, [_ess_bulk(dt) for dt in dts], "s--", color=ENGINE_COLORS.get(name),
                   label=f"{name} (bulk ESS)")
        for dt, tt in zip(dts, t, strict=True):
            if "sample_stats" not in dt.children:
                continue
            ss = dt["sample_stats"]
            for key in _TEMPER_NAMES:
                if key in ss:
                    v = np.asarray(ss[key].values)
                    v = v.reshape(-1, v.shape[-1])[0] if v.ndim > 1 else v
                    b.plot(np.arange(v.size), v, ".-", label=f"{name} attempt {tt}")
                    any_temper = True
                    break
    a.axhline(400, color="grey", ls=":")
    a.set_xlabel("attempt")
    a.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    a.set_ylabel("ESS (min over chains)")
    a.set_yscale("log")
    a.legend(fontsize=8)
    a.set_title("effective sample size")
    if any_temper:
        b.set_xlabel("tempering step")
        b.set_ylabel("inverse temperature")
        b.legend(fontsize=7)
    else:
        b.text(0.5, 0.5, "no tempering schedule recorded\n(no SMC engine in this run)",
               ha="center", va="center", transform=b.transAxes)
        b.set_axis_off()
    b.set_title("SMC tempering schedule")
    fig.tight_layout()
    return fig


# --- ArviZ plots -----------------------------------------------------------------------------


def _posterior_only(dt: xr.DataTree, stats=("diverging",)) -> xr.DataTree:
    """Posterior (+ the draw-level sample stats arviz-plots understands)."""
    groups = {"posterior": dt["posterior"].to_dataset()}
    if "sample_stats" in dt.children:
        ss = dt["sample_stats"].to_dataset()
        keep = [k for k in stats if k in ss and set(ss[k].dims) == {"chain", "draw"}]
        if keep:
            groups["sample_stats"] = ss[keep]
    return xr.DataTree.from_dict(groups)


def arviz_trace(dt: xr.DataTree, var_names=POSE_SITES):
    """arviz-plots ``plot_trace_dist`` (trace + marginal per chain)."""
    import arviz_plots as azp

    return azp.plot_trace_dist(_posterior_only(dt), var_names=list(var_names), backend="matplotlib")


def arviz_rank(dt: xr.DataTree, var_names=POSE_SITES):
    import arviz_plots as azp

    return azp.plot_rank(_posterior_only(dt), var_names=list(var_names), backend="matplotlib")


def arviz_pair(dt: xr.DataTree, var_names=POSE_SITES):
    import arviz_plots as azp

    return azp.plot_pair(_posterior_only(dt), var_names=list(var_names), backend="matplotlib",
                         marginal=True)


def arviz_energy(dt: xr.DataTree):
    import arviz_plots as azp

    return azp.plot_energy(_posterior_only(dt, stats=("energy",)), backend="matplotlib")


# --- run directory -----------------------------------------------------------------------------


def _belief_files(run_dir: Path) -> dict[str, list[Path]]:
    out = {}
    for d in sorted(p for p in (run_dir / "beliefs").glob("*") if p.is_dir()):
        files = sorted(d.glob("attempt-*.nc"), key=lambda p: int(p.stem.split("-", 1)[1]))
        if files:
            out[d.name] = files
    return out


def generate_run_figures(run_dir, *, engine: str | None = None, force: bool = False,
                         failures: list | None = None) -> list[FigureInfo]:
    """Every figure of a run directory, made from its files only when missing (or ``force``).

    ``engine`` picks the engine whose episode Fig. 4 shows (default: ``summary.json``'s engine,
    else the first). Returns the figures in report order with captions. With a ``failures``
    list, a figure that cannot be made is skipped and ``(name, error)`` appended to it;
    without one, the error propagates.
    """
    import json

    from probgrasp.reports.io import load_datatree

    run_dir = Path(run_dir)
    fig_dir = run_dir / "figures"
    scenario = Scenario.from_toml((run_dir / "scenario.toml").read_text())
    files = _belief_files(run_dir)
    if engine is None:
        try:
            engine = json.loads((run_dir / "summary.json").read_text()).get("engine")
        except (OSError, ValueError):
            engine = None
    if engine not in files:
        engine = next(iter(files), None)
    loaded: dict[str, list] = {}

    def beliefs(name):
        if name not in loaded:
            loaded[name] = [load_datatree(p) for p in files[name]]
        return loaded[name]

    out: list[FigureInfo] = []

    def make(name, builder, caption_key=None):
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
        out.append(FigureInfo(name, path, CAPTIONS[caption_key or name]))

    make("fig3_likelihoods", lambda: fig3_likelihoods(scenario))
    if engine is not None:
        make("fig4_particle_clouds", lambda: fig4_particle_clouds(beliefs(engine), scenario))
        last = lambda: beliefs(engine)[-1]  # noqa: E731
        planned = [dt for dt in beliefs(engine) if "planner" in dt.children]
        if planned:
            make("fig4d_planner", lambda: fig4d_planner(planned[-1], scenario.stability.threshold))
        make("stability_landscape", lambda: stability_landscape(last(), scenario))
    if files:
        make("marginals_overlay", lambda: marginals_overlay({n: beliefs(n)[-1] for n in files}))
        make("ess_tempering", lambda: ess_tempering(
            {n: beliefs(n) for n in files if not _is_exact(beliefs(n)[-1])}))
    for name in files:
        last = beliefs(name)[-1]
        if _is_exact(last):
            continue
        chains = last["posterior"].sizes.get("chain", 1) > 1
        # trace and rank plots read chains: MCMC chains or independent replicates, never the
        # storage order of one weighted particle set
        if chains or str(last.attrs.get("kind", "")) == "mcmc":
            make(f"{name}-trace", functools.partial(arviz_trace, last), "trace")
        if chains:  # rank plots compare chains
            make(f"{name}-rank", functools.partial(arviz_rank, last), "rank")
        make(f"{name}-pair", functools.partial(arviz_pair, last), "pair")
        if "sample_stats" in last.children and "energy" in last["sample_stats"]:
            make(f"{name}-energy", functools.partial(arviz_energy, last), "energy")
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

