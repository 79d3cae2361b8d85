"""Simulation-based calibration (SBC) of the belief engines (Talts et al. 2018).

For each replication a true object ``O`` is drawn from the prior (``models.object_prior``), touches
are simulated at a fixed grasp sequence, the engine performs its updates and ``L`` posterior
draws are taken.  If the engine's belief is the exact posterior, the rank of the true value among
the ``L`` draws is uniform on ``{0, ..., L}`` for every latent site.  An over-confident belief
(too narrow) gives a U-shaped rank histogram, a biased one a sloped histogram.

Uniformity is judged per coordinate with a *simultaneous* ECDF band (Säilynoja, Bürkner and
Vehtari 2022, "Graphical test for discrete uniformity and its applications in goodness-of-fit
evaluation and multiple sample comparison", Stat. Comput. 32:32): the ECDF of the ranks is
compared with the uniform CDF at the ``L`` points ``j/(L+1)``; each point's count is
``Binomial(R, j/(L+1))`` under uniformity, and the band's per-point level ``gamma`` is chosen by
simulating uniform ranks (fixed seed) so that the whole ECDF stays inside with probability
``1 - alpha`` (``alpha = 0.01``: a calibrated engine fails a given coordinate 1% of the time, and
some coordinate of a 3-site model at most ~3% of the time).  The same simulation gives a Monte
Carlo p-value per coordinate.  A chi-square test on binned ranks is reported beside it.

SBC tests *marginal* ranks averaged over data sets: a belief that ignores the data (the prior)
also passes.  It complements, not replaces, the comparison with the grid posterior.

Jittable engines (particle filters, SMC) run all replications as one ``jit(vmap(...))`` (in
chunks of equal size, so one compilation serves all); the others (NUTS) run in a Python loop
that reports progress.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp
from numpyro import handlers
from scipy import stats

from probgrasp.inference.belief import Belief, flat_particles
from probgrasp.models.grasp_model import GraspModel, joint_model, latent_sites, object_from_params
from probgrasp.models.grasp_model import tactile_model as gaussian_tactile_model
from probgrasp.models.observations import Observations
from probgrasp.models.registry import get_model
from probgrasp.models.scenario import Scenario
from probgrasp.sim.sensing import sense

__all__ = [
    "SBCResult",
    "run_sbc",
    "simulate_dataset",
    "posterior_draws",
    "ranks_of_truth",
    "ecdf_uniformity_test",
    "rank_histogram",
        "sbc_records",
    "MiscalibratedEngine",
    "DEFAULT_GRASPS",
]

#: The attempt sequences measured for the report: one grasp at ``G = 0``, or ``G = 0`` then a
#: second fixed grasp near the paper's corrective motion (0.07, -0.32, -14.3) (Sec. IV-2).
DEFAULT_GRASPS = {
    "one": ((0.0, 0.0, 0.0),),
    "two": ((0.0, 0.0, 0.0), (0.0, -0.3, -15.0)),
}


# --- result ----------------------------------------------------------------------------------


@dataclass
class SBCResult:
    """Ranks of the true values and the per-coordinate uniformity verdict.

    ``ranks[r, s]`` is the rank (in ``0..num_draws``) of the true value of ``sites[s]`` among
    the ``num_draws`` posterior draws of replication ``r``.
    """

    engine: str
    scenario: str
    model: str
    sites: tuple
    grasps: tuple
    replications: int
    num_draws: int
    ranks: np.ndarray  # (R, S) int
    alpha: float
    p_values: dict  # site -> Monte Carlo p-value of the simultaneous ECDF test
    passed: dict  # site -> bool (p_value > alpha)
    chi2_p: dict  # site -> chi-square p-value on binned ranks (reported, not the verdict)
    gamma: float  # per-point level of the simultaneous band
    collapsed: int  # replications whose final belief reported weight collapse
    mean_ess: float  # mean Kish ESS of the final beliefs (pooled over chains)
    simulator: str
    draws: str
    seed: int
    wall_s: float
    null_sims: int = 5000
    notes: list = field(default_factory=list)

    @property
    def all_passed(self) -> bool:
        return all(self.passed.values())

    def to_dict(self) -> dict:
        """JSON-serialisable dict (ranks as nested lists; histogram data included for plots)."""
        hist = {s: rank_histogram(self.ranks[:, i], self.num_draws) for i, s in enumerate(self.sites)}
        return {
            "kind": "sbc",
            "engine": self.engine,
            "scenario": self.scenario,
            "model": self.model,
            "sites": list(self.sites),
            "grasps": [list(map(float, g)) for g in self.grasps],
            "replications": int(self.replications),
            "num_draws": int(self.num_draws),
            "ranks": np.asarray(self.ranks, int).tolist(),
            "alpha": float(self.alpha),
            "p_values": {k: float(v) for k, v in self.p_values.items()},
            "passed": {k: bool(v) for k, v in self.passed.items()},
            "all_passed": bool(self.all_passed),
            "chi2_p": {k: float(v) for k, v in self.chi2_p.items()},
            "gamma": float(self.gamma),
            "collapsed": int(self.collapsed),
            "mean_ess": float(self.mean_ess),
            "simulator": self.simulator,
            "draws": self.draws,
            "seed": int(self.seed),
            "wall_s": float(self.wall_s),
            "null_sims": int(self.null_sims),
            "notes": list(self.notes),
            "histograms": {
                s: {"edges": h[0].tolist(), "counts": h[1].tolist(), "expected": float(h[2])}
                for s, h in hist.items()
            },
        }

    @classmethod
    def from_dict(cls, data: dict) -> SBCResult:
        return cls(
            engine=data["engine"], scenario=data["scenario"], model=data["model"],
            sites=tuple(data["sites"]), grasps=tuple(tuple(g) for g in data["grasps"]),
            replications=int(data["replications"]), num_draws=int(data["num_draws"]),
            ranks=np.asarray(data["ranks"], int).reshape(-1, len(data["sites"])),
            alpha=float(data["alpha"]), p_values=dict(data["p_values"]), passed=dict(data["passed"]),
            chi2_p=dict(data["chi2_p"]), gamma=float(data["gamma"]), collapsed=int(data["collapsed"]),
            mean_ess=float(data["mean_ess"]), simulator=data["simulator"], draws=data["draws"],
            seed=int(data["seed"]), wall_s=float(data["wall_s"]),
            null_sims=int(data.get("null_sims", 5000)), notes=list(data.get("notes", [])),
        )


def sbc_records(result: SBCResult) -> list[dict]:
    """One flat record per coordinate (for tables and ``comparison.json``-style listings)."""
    return [
        {
            "scenario": result.scenario, "engine": result.engine, "attempts": len(result.grasps),
            "site": s, "replications": result.replications, "num_draws": result.num_draws,
            "p_value": float(result.p_values[s]), "chi2_p": float(result.chi2_p[s]),
            "passed": bool(result.passed[s]), "alpha": result.alpha, "collapsed": result.collapsed,
        }
        for s in result.sites
    ]


# --- simulation ------------------------------------------------------------------------------


def simulate_dataset(rng_key, model: GraspModel, scenario: Scenario, grasps, simulator="sim"):
    """Draw ``O`` from the prior and touches ``T`` at the fixed ``grasps (K, 3)``.

    ``simulator="sim"`` closes the simulated gripper (``sim.sense``, the world of the closed
    loop); ``"model"`` draws ``T`` from the NumPyro tactile model itself, which SBC needs when
    the model's noise is not the simulator's Gaussian (``student-t``).  For the paper's model
    the two agree except that ``sim.sense`` clips readings at 0, which matters only for a
    flipped touch flag on a finger the geometry says misses.

    Returns ``(params: site -> (), distance (K, 2), touched (K, 2) bool)``; jittable.
    """
    grasps = jnp.asarray(grasps, jnp.float32)
    k_prior, k_touch = jax.random.split(rng_key)
    if simulator == "model":
        k = grasps.shape[0]
        template = Observations(
            grasp=grasps, distance=None, touched=None, mask=jnp.ones((k,), bool),
            outcome=None, outcome_mask=None,
        )
        tr = handlers.trace(handlers.seed(joint_model, k_prior)).get_trace(model, scenario, template)
        params = {s: tr[s]["value"] for s in latent_sites(model, scenario)}
        touched = tr["touched"]["value"] > 0.5
        distance = jnp.where(touched, tr["distance"]["value"], 0.0)
        return params, distance, touched
    if simulator != "sim":
        raise ValueError(f"simulator: must be 'sim' or 'model', got {simulator!r}")
    tr = handlers.trace(handlers.seed(model.object_prior, k_prior)).get_trace(scenario)
    params = {s: tr[s]["value"] for s in latent_sites(model, scenario)}
    obj = object_from_params(model, scenario, params)
    keys = jax.random.split(k_touch, grasps.shape[0])
    distance, touched = jax.vmap(
        lambda k, g: sense(k, obj.shape, scenario.gripper_model, g, obj.pose,
                           scenario.sensor.noise_sd, scenario.sensor.contact_error)
    )(keys, grasps)
    return params, distance, touched


def posterior_draws(rng_key, belief: Belief, num_draws: int, how: str = "resample") -> dict:
    """``num_draws`` draws ``site -> (L,)`` from a belief.

    ``"resample"``: multinomial resampling of the pooled weighted particles (i.i.d. draws from
    the weighted empirical measure).  ``"thin"``: evenly spaced draws of the pooled chains
    (MCMC: thinning lowers the autocorrelation that would otherwise make the ranks non-uniform
    even for an exact sampler).
    """
    parts, lw = flat_particles(belief)
    m = lw.shape[0]
    if how == "resample":
        idx = jax.random.categorical(rng_key, lw, shape=(num_draws,))
    elif how == "thin":
        if m < num_draws:
            raise ValueError(f"num_draws: {num_draws} exceeds the {m} draws of the belief")
        idx = jnp.round(jnp.linspace(0, m - 1, num_draws)).astype(int)
    else:
        raise ValueError(f"draws: must be 'resample' or 'thin', got {how!r}")
    return {k: v[idx] for k, v in parts.items()}


def ranks_of_truth(rng_key, draws, truth):
    """Rank of ``truth`` among ``draws (L,)``: ``#(draws < truth)``, ties broken at random."""
    below = jnp.sum(draws < truth)
    ties = jnp.sum(draws == truth)
    return below + jnp.floor(jax.random.uniform(rng_key) * (ties + 1)).astype(below.dtype)


# --- the SBC loop ----------------------------------------------------------------------------


def _resolve_engine(spec, model, scenario):
    if isinstance(spec, str):
        from probgrasp.inference.engines import make_engine

        return make_engine(spec, model, scenario)
    if hasattr(spec, "init") and hasattr(spec, "update") and hasattr(spec, "belief"):
        return spec
    if callable(spec):
        return spec(model, scenario)
    raise ValueError(f"engine: expected a name, an Engine or a factory, got {spec!r}")


def _replication(key, engine, model, scenario, grasps, num_draws, how, simulator):
    """One SBC replication; returns ``(ranks (S,), collapsed, ess)`` (traceable for jittable engines)."""
    sites = latent_sites(model, scenario)
    k_sim, k_init, k_upd, k_draw, k_tie = jax.random.split(key, 5)
    if engine.jittable:
        params, distance, touched = simulate_dataset(k_sim, model, scenario, grasps, simulator)
    else:  # eager engines: compile the simulator once instead of tracing NumPyro every replication
        params, distance, touched = _jitted_simulator(model, scenario, simulator)(k_sim, grasps)
    obs = Observations.empty(scenario.loop.max_attempts)
    state = engine.init(k_init)
    for t in range(grasps.shape[0]):  # attempts: a short static sequence
        obs = obs.append(grasps[t], distance[t], touched[t], check=False)
        state, _ = engine.update(jax.random.fold_in(k_upd, t), state, obs)
    belief = engine.belief(state)
    draws = posterior_draws(k_draw, belief, num_draws, how)
    tie_keys = jax.random.split(k_tie, len(sites))
    ranks = jnp.stack([ranks_of_truth(tie_keys[i], draws[s], params[s]) for i, s in enumerate(sites)])
    _, lw = flat_particles(belief)
    ess = jnp.exp(-logsumexp(2 * lw))
    return ranks, jnp.any(belief.collapsed), ess


@functools.lru_cache(maxsize=16)
def _jitted_simulator(model, scenario, simulator):
    return jax.jit(lambda k, g: simulate_dataset(k, model, scenario, g, simulator))


@functools.lru_cache(maxsize=16)
def _compiled_replications(engine, model, scenario, num_draws, how, simulator):
    """``jit(vmap)`` over replication keys; grasps are an argument, so a new sequence of the same
    length (or a second call) reuses the compiled function.  Keyed on the engine object."""

    def one(key, grasps):
        return _replication(key, engine, model, scenario, grasps, num_draws, how, simulator)

    return jax.jit(jax.vmap(one, in_axes=(0, None)))


def run_sbc(engine_name_or_factory, model, scenario: Scenario, *, replications: int = 200,
            num_draws: int = 99, grasps=None, rng_key=None, alpha: float = 0.01,
            draws: str = "auto", simulator: str = "auto", chunk_size: int | None = None,
            null_sims: int = 5000, progress: Callable | None = None) -> SBCResult:
    """Simulation-based calibration of one engine at a fixed grasp sequence.

    Parameters
    ----------
    engine_name_or_factory : str, Engine or callable ``(model, scenario) -> Engine``
        A name for ``inference.engines.make_engine`` (``"pf-paper"``, ``"pf-bayes"``, ``"smc"``,
        ``"nuts"``, ``"grid"``), an engine instance, or a factory.
    model : GraspModel or str
    scenario : Scenario
    replications : int
        ``R``, the number of (prior draw, data set, posterior) triples.
    num_draws : int
        ``L``, posterior draws per replication; ranks lie in ``0..L``.
    grasps : array_like ``(K, 3)``, optional
        The fixed attempt sequence; default one grasp at ``G = 0`` (``DEFAULT_GRASPS["one"]``).
    rng_key : jax PRNG key, optional
        Default ``PRNGKey(scenario.seed)``.
    alpha : float
        False-alarm rate per coordinate of the simultaneous ECDF test.
    draws : "auto", "resample" or "thin"
        How the ``L`` draws are taken; ``auto`` thins MCMC engines (``kind = "mcmc"``).
    simulator : "auto", "sim" or "model"
        See :func:`simulate_dataset`; ``auto`` uses ``sim`` for the Gaussian tactile model.
    chunk_size : int, optional
        Replications per ``vmap`` call (jittable engines); default ``min(R, 250)``.
    progress : callable ``(done, total)``, optional
    """
    model = get_model(model) if isinstance(model, str) else model
    if replications < 2 or num_draws < 1:
        raise ValueError("replications: need >= 2 and num_draws >= 1")
    grasps = np.asarray(DEFAULT_GRASPS["one"] if grasps is None else grasps, float).reshape(-1, 3)
    if not np.all(np.isfinite(grasps)):
        raise ValueError("grasps: must be finite")
    if grasps.shape[0] > scenario.loop.max_attempts:
        raise ValueError(f"grasps: {grasps.shape[0]} attempts exceed loop.max_attempts")
    engine = _resolve_engine(engine_name_or_factory, model, scenario)
    # autocorrelated MCMC draws are thinned; particle sets and exact draws are resampled
    how = draws if draws != "auto" else ("thin" if engine.kind == "mcmc" else "resample")
    if simulator == "auto":
        simulator = "sim" if model.tactile_model is gaussian_tactile_model else "model"
    rng_key = jax.random.PRNGKey(scenario.seed) if rng_key is None else rng_key
    seed = int(jax.random.randint(rng_key, (), 0, 2**31 - 1))
    keys = jax.random.split(rng_key, replications)
    g = jnp.asarray(grasps, jnp.float32)
    t0 = time.perf_counter()
    out = []
    if engine.jittable:
        chunk = min(replications, chunk_size or 250)
        batched = _compiled_replications(engine, model, scenario, num_draws, how, simulator)
        for start in range(0, replications, chunk):
            ks = keys[start:start + chunk]
            n = ks.shape[0]
            if n < chunk:  # pad so the last chunk reuses the compiled function
                ks = jnp.concatenate([ks, jnp.repeat(ks[-1:], chunk - n, 0)])
            r, c, e = jax.device_get(batched(ks, g))
            out.append((r[:n], c[:n], e[:n]))
            if progress is not None:
                progress(min(start + chunk, replications), replications)
    else:
        for i in range(replications):
            r, c, e = jax.device_get(_replication(keys[i], engine, model, scenario, g, num_draws, how,
                                                  simulator))
            out.append((np.asarray(r)[None], np.asarray(c)[None], np.asarray(e)[None]))
            if progress is not None:
                progress(i + 1, replications)
    wall = time.perf_counter() - t0
    ranks = np.concatenate([o[0] for o in out]).astype(int)
    collapsed = int(np.sum(np.concatenate([o[1] for o in out])))
    ess = float(np.mean(np.concatenate([o[2] for o in out])))
    sites = latent_sites(model, scenario)
    test = ecdf_uniformity_test(ranks, num_draws, alpha=alpha, n_sim=null_sims)
    notes = []
    if collapsed:
        notes.append(f"{collapsed} of {replications} final beliefs reported weight collapse")
    return SBCResult(
        engine=getattr(engine, "name", str(engine_name_or_factory)), scenario=scenario.name,
        model=model.name, sites=sites, grasps=tuple(map(tuple, grasps.tolist())),
        replications=replications, num_draws=num_draws, ranks=ranks, alpha=alpha,
        p_values=dict(zip(sites, test["p_value"].tolist(), strict=True)),
        passed=dict(zip(sites, (test["p_value"] > alpha).tolist(), strict=True)),
        chi2_p=dict(zip(sites, test["chi2_p"].tolist(), strict=True)), gamma=float(test["gamma"]),
        collapsed=collapsed, mean_ess=ess, simulator=simulator, draws=how, seed=seed, wall_s=wall,
        null_sims=null_sims, notes=notes,
    )


# --- uniformity ------------------------------------------------------------------------------


def _ecdf_counts(ranks, num_draws):
    """``#(rank < j)`` for ``j = 1..L``: the ECDF (times R) at ``z_j = j / (L + 1)``; ranks ``(..., R)``."""
    ranks = np.asarray(ranks, int)
    hist = np.apply_along_axis(np.bincount, -1, ranks, minlength=num_draws + 1)
    return np.cumsum(hist, -1)[..., :num_draws]


def _gamma_of(counts, r, z):
    """Smallest two-sided pointwise tail probability along the ECDF: in-band iff ``> gamma``."""
    lo = stats.binom.cdf(counts, r, z)
    hi = stats.binom.sf(counts - 1, r, z)
    return np.min(np.minimum(1.0, 2 * np.minimum(lo, hi)), -1)


@functools.lru_cache(maxsize=32)
def _null_gammas(r: int, num_draws: int, n_sim: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    hist = rng.multinomial(r, np.full(num_draws + 1, 1.0 / (num_draws + 1)), size=n_sim)
    counts = np.cumsum(hist, -1)[:, :num_draws]
    z = np.arange(1, num_draws + 1) / (num_draws + 1)
    return np.sort(_gamma_of(counts, r, z))


def ecdf_uniformity_test(ranks, num_draws: int, *, alpha: float = 0.01, n_sim: int = 5000,
                         seed: int = 20221) -> dict:
    """Simultaneous ECDF test of discrete uniformity of ranks on ``{0..L}`` (Säilynoja et al. 2022).

    Parameters
    ----------
    ranks : array ``(R,)`` or ``(R, S)``
    num_draws : int
        ``L``.
    alpha : float
        Simultaneous false-alarm rate per column.
    n_sim, seed : int
        Uniform-rank simulations that calibrate the band (fixed seed: the band is reproducible).

    Returns
    -------
    dict with ``p_value (S,)`` (Monte Carlo, ``(1 + #null <= obs) / (1 + n_sim)``), ``gamma``
    (the per-point level giving ``1 - alpha`` simultaneous coverage), ``z (L,)``, band
    ``lower``/``upper (L,)`` as ECDF fractions, ``ecdf (S, L)`` and ``chi2_p (S,)``.
    """
    ranks = np.asarray(ranks, int)
    if ranks.ndim == 1:
        ranks = ranks[:, None]
    if ranks.min() < 0 or ranks.max() > num_draws:
        raise ValueError(f"ranks: must lie in 0..{num_draws}")
    r = ranks.shape[0]
    z = np.arange(1, num_draws + 1) / (num_draws + 1)
    counts = _ecdf_counts(ranks.T, num_draws)  # (S, L)
    obs_gamma = _gamma_of(counts, r, z)
    null = _null_gammas(r, num_draws, n_sim, seed)
    p_value = (1 + np.searchsorted(null, obs_gamma, side="right")) / (1 + n_sim)
    gamma = float(np.quantile(null, alpha))
    k = np.arange(r + 1)[None, :]
    inside = np.minimum(1.0, 2 * np.minimum(stats.binom.cdf(k, r, z[:, None]),
                                              stats.binom.sf(k - 1, r, z[:, None]))) > gamma
    lower = np.argmax(inside, 1) / r
    upper = (r - np.argmax(inside[:, ::-1], 1)) / r
    chi2_p = np.array([_chi2_binned(ranks[:, s], num_draws) for s in range(ranks.shape[1])])
    return {"p_value": p_value, "gamma": gamma, "z": z, "lower": lower, "upper": upper,
            "ecdf": counts / r, "chi2_p": chi2_p, "obs_gamma": obs_gamma}


def rank_histogram(ranks, num_draws: int, bins: int | None = None):
    """``(edges, counts, expected)``: ranks in ``bins`` near-equal groups of the ``L+1`` values.

    ``bins`` defaults to the largest divisor of ``L+1`` that is <= 20 and leaves >= 5 expected
    counts per bin when possible, so every bin covers the same number of rank values.
    """
    ranks = np.asarray(ranks, int)
    n_values = num_draws + 1
    if bins is None:
        divisors = [b for b in range(1, min(20, n_values) + 1) if n_values % b == 0]
        ok = [b for b in divisors if ranks.size / b >= 5]
        bins = max(ok or divisors[:1])
    edges = np.round(np.linspace(0, n_values, bins + 1)).astype(int)
    counts = np.array([np.sum((ranks >= a) & (ranks < b)) for a, b in zip(edges[:-1], edges[1:],
                                                                            strict=True)])
    expected = ranks.size / bins if n_values % bins == 0 else float("nan")
    return edges, counts, expected


def _chi2_binned(ranks, num_draws):
    edges, counts, _ = rank_histogram(ranks, num_draws)
    widths = np.diff(edges)
    expected = ranks.size * widths / (num_draws + 1)
    if len(counts) < 2:
        return 1.0
    return float(stats.chisquare(counts, expected).pvalue)


# --- a deliberately miscalibrated engine (checks the test's power) ---------------------------


class MiscalibratedEngine:
    """Wraps an engine and scales its belief's spread about the weighted mean by ``sd_factor``.

    ``sd_factor = 0.5`` halves every posterior sd: an over-confident belief whose SBC ranks must
    be rejected.  Used to show the SBC test has power, never for inference.
    """

    def __init__(self, engine, sd_factor: float = 0.5):
        self.engine = engine
        self.sd_factor = float(sd_factor)
        self.name = f"{engine.name}-sdx{sd_factor:g}"
        # the rest of the contract is the wrapped engine's
        for attr in ("jittable", "has_evidence", "kind", "records", "extra_dims"):
            setattr(self, attr, getattr(engine, attr))

    def init(self, rng_key):
        return self.engine.init(rng_key)

    def update(self, rng_key, state, obs):
        return self.engine.update(rng_key, state, obs)

    def belief(self, state) -> Belief:
        b = self.engine.belief(state)
        w = jnp.exp(b.log_weights)
        parts = {}
        for k, v in b.particles.items():
            m = jnp.sum(w * v, -1, keepdims=True)
            parts[k] = m + self.sd_factor * (v - m)
        return b._replace(particles=parts)
