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
``1 - alpha``.  The same simulation gives a Monte Carlo p-value per coordinate.  A chi-square
test on binned ranks is reported beside it.

**Multiple testing.**  The band is simultaneous over the ECDF points of *one* site; across the
``S`` sites the verdict applies the Holm–Bonferroni step-down rule (``MULTIPLE_TESTING``) to the
ECDF p-values at the family-wise level ``alpha`` (default 0.01): a calibrated engine has *some*
site called miscalibrated at most 1% of the time, whatever ``S``.  The Holm-adjusted p-values
(``p_adjusted``; the chi-square ones too, ``chi2_p_adjusted``, reported only) are in the result,
``sbc.json``, the terminal table and the report; a site is rejected iff its adjusted p <= alpha.

**Power, and the verdict.**  A site is ``"MISCALIBRATED"`` when Holm rejects it, at any ``R``.
Otherwise it is ``"calibrated"`` only if ``R`` reaches :func:`min_replications`: the smallest
``R`` at which the test rejects a clearly miscalibrated belief with probability >= 0.8
(``POWER_TARGET``); below it the verdict is ``"inconclusive"`` (with 10 replications a posterior
with its sd halved is caught only ~27% of the time, so "no rejection" says nothing).  The
reference miscalibration is :class:`MiscalibratedEngine` ``(sd_factor=0.5)``: every posterior
sd halved about its mean.  Its power is computed by simulation in NumPy, without engines
(:func:`sbc_power`): if the exact posterior is ``N(m, s^2)`` the truth is ``m + s Z`` and the
belief ``N(m, (s/2)^2)``, so the truth's rank among ``L`` i.i.d. belief draws is
``Binomial(L, Phi(2 Z))``, ``Z ~ N(0, 1)``.  With one site so miscalibrated and the others
calibrated, Holm rejects it whenever its p <= alpha / S (and otherwise only when a calibrated
site is also rejected, probability < alpha), so the power is ``P(p <= alpha / S)``, estimated
from 4000 simulated rank sets per ``R`` (fixed seed) with the test's own null simulation; the
smallest ``R`` is found by doubling, then bisection (the power rises with ``R`` up to
discreteness wiggles of ~0.02).  At the defaults, ``L = 99``, ``alpha = 0.01``, ``S = 3``
(the paper's model): **MIN_REPLICATIONS = 34** -- power 0.81 at ``R = 34`` (0.80 +- 0.002 with
40 000 rank sets), 0.79 at 33, 0.76 at 32, 0.67 at 30, 0.56 at 20, 0.27 at 10, >= 0.97 from
``R = 50``.  Fewer draws need more replications (``L = 19``: 55; ``L = 9``: 81, 86 with 5
sites); :func:`min_replications` computes them the same way (a few seconds, cached), and the
result records the number used and the power of the run's own ``R``.

**Mode-locking.**  SBC has little power against an MCMC sampler whose chains each lock into one
of the two theta0 modes: pooled over chains, the draws still look like the posterior.  Each
replication therefore records, per chain (MCMC chains or independent replicates), the mass of
``theta0 > 0`` under that chain's weights (``chain_mode_mass (R, C)``).  The chains of a
replication *disagree* when the spread (max - min) of those masses exceeds
``MODE_SPREAD_MAX = 0.5`` (a chain with 100 effective draws has a Monte Carlo sd of at most
0.05 in that mass, so an exact sampler essentially never gets there); the run is flagged
(``mode_disagreement``) when more than ``MODE_DISAGREEMENT_SHARE_MAX = 10%`` of the
replications disagree (``mode_disagreement_share``).  A flagged run's overall verdict is at
best ``"inconclusive"``.  A one-chain belief records ``(R, 1)`` and the share is ``None``.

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

from probgrasp.inference.belief import Belief, flat_particles, normalise_log_weights
from probgrasp.models.grasp_model import GraspModel, joint_model, latent_sites, object_from_params
from probgrasp.models.grasp_model import tactile_model as gaussian_tactile_model
from probgrasp.models.observations import Observations
from probgrasp.models.registry import get_model
from probgrasp.models.scenario import Scenario
from probgrasp.sim.sensing import sense

__all__ = [
    "SBCResult",
    "run_sbc",
    "sbc_settings",
    "sbc_replications",
    "sbc_result",
    "simulate_dataset",
    "posterior_draws",
    "ranks_of_truth",
    "ecdf_uniformity_test",
    "rank_histogram",
    "sbc_records",
    "holm_adjust",
    "sbc_power",
    "min_replications",
    "site_verdicts",
    "MiscalibratedEngine",
    "DEFAULT_GRASPS",
    "MIN_REPLICATIONS",
    "MULTIPLE_TESTING",
    "POWER_TARGET",
    "POWER_SD_FACTOR",
    "MODE_SPREAD_MAX",
    "MODE_DISAGREEMENT_SHARE_MAX",
]

#: The attempt sequences measured for the report: one grasp at ``G = 0``, or ``G = 0`` then a
#: second fixed grasp near the paper's corrective motion (0.07, -0.32, -14.3) (Sec. IV-2).
DEFAULT_GRASPS = {
    "one": ((0.0, 0.0, 0.0),),
    "two": ((0.0, 0.0, 0.0), (0.0, -0.3, -15.0)),
}

#: Multiple-testing rule across sites (family-wise level ``alpha``): Holm–Bonferroni step-down.
MULTIPLE_TESTING = "holm"
MULTIPLE_TESTING_TEXT = "Holm–Bonferroni over the sites, family-wise"
#: The power that ``"calibrated"`` requires, against a belief with every sd times ``POWER_SD_FACTOR``.
POWER_TARGET = 0.8
POWER_SD_FACTOR = 0.5
#: :func:`min_replications` at ``L = 99``, ``alpha = 0.01``, 3 sites (derivation: module docstring).
MIN_REPLICATIONS = 34
#: Per-chain mode masses: spread above which a replication's chains disagree, and the share of
#: disagreeing replications above which the run is flagged.
MODE_SITE = "theta0"
MODE_SPREAD_MAX = 0.5
MODE_DISAGREEMENT_SHARE_MAX = 0.1
_BAND_SEED = 20221  # the null simulation of ecdf_uniformity_test


# --- result ----------------------------------------------------------------------------------


@dataclass
class SBCResult:
    """Ranks of the true values, the per-site verdicts and the per-chain mode masses.

    ``ranks[r, s]`` is the rank (in ``0..num_draws``) of the true value of ``sites[s]`` among
    the ``num_draws`` posterior draws of replication ``r``.  ``verdicts[site]`` is
    ``"calibrated"``, ``"inconclusive"`` (not rejected, but ``R < min_replications``) or
    ``"MISCALIBRATED"`` (rejected by Holm's rule at ``alpha``); ``passed[site]`` is "not
    rejected".  ``chain_mode_mass[r, c]`` is the mass of ``theta0 > 0`` in chain ``c`` of
    replication ``r`` (``None`` for a model without ``theta0``).
    """

    engine: str
    scenario: str
    model: str
    sites: tuple
    grasps: tuple
    replications: int
    num_draws: int
    ranks: np.ndarray  # (R, S) int
    alpha: float  # family-wise level of the verdict (Holm over the sites)
    p_values: dict  # site -> Monte Carlo p-value of the simultaneous ECDF test (unadjusted)
    passed: dict  # site -> bool: not rejected (Holm-adjusted p-value > alpha)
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
    p_adjusted: dict = field(default_factory=dict)  # site -> Holm-adjusted ECDF p-value
    chi2_p_adjusted: dict = field(default_factory=dict)  # site -> Holm-adjusted chi-square p-value
    verdicts: dict = field(default_factory=dict)  # site -> calibrated / inconclusive / MISCALIBRATED
    multiple_testing: str = MULTIPLE_TESTING
    min_replications: int | None = None  # None: the test cannot reach the power target here
    power: float = float("nan")  # power of this R against every sd times POWER_SD_FACTOR
    chain_mode_mass: np.ndarray | None = None  # (R, C) mass of theta0 > 0 per chain
    mode_disagreement_share: float | None = None  # share of replications whose chains disagree

    @property
    def mode_disagreement(self) -> bool:
        """More than ``MODE_DISAGREEMENT_SHARE_MAX`` of the replications have disagreeing chains."""
        share = self.mode_disagreement_share
        return share is not None and share > MODE_DISAGREEMENT_SHARE_MAX

    @property
    def verdict(self) -> str:
        """The run's verdict: any site rejected -> MISCALIBRATED; too few replications or
        disagreeing chains -> inconclusive; else calibrated."""
        values = set(self.verdicts.values())
        if "MISCALIBRATED" in values:
            return "MISCALIBRATED"
        if "inconclusive" in values or self.mode_disagreement:
            return "inconclusive"
        return "calibrated"

    @property
    def verdict_reasons(self) -> list[str]:
        """Why the run's verdict is what it is (empty for "calibrated")."""
        out = []
        failed = [s for s in self.sites if self.verdicts.get(s) == "MISCALIBRATED"]
        if failed:
            out.append(f"rejected by {MULTIPLE_TESTING_TEXT} at alpha = {self.alpha:g}: "
                       + ", ".join(failed))
        if "inconclusive" in self.verdicts.values():
            out.append("the test never reaches the power target at these settings"
                       if self.min_replications is None else
                       f"R = {self.replications} < {self.min_replications} replications "
                       f"(power {self.power:.2f} < {POWER_TARGET:g} against every sd times "
                       f"{POWER_SD_FACTOR:g})")
        if self.mode_disagreement:
            out.append(f"chains disagree on the {MODE_SITE} mode in "
                       f"{self.mode_disagreement_share:.0%} of the replications")
        return out

    @property
    def all_passed(self) -> bool:
        """Every site calibrated (with the power target met) and the chains agree."""
        return self.verdict == "calibrated"

    def to_dict(self) -> dict:
        """JSON-serialisable dict (ranks as nested lists; histogram data included for plots)."""
        hist = {s: rank_histogram(self.ranks[:, i], self.num_draws) for i, s in enumerate(self.sites)}
        cmm = self.chain_mode_mass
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
            "verdict": self.verdict,
            "verdict_reasons": self.verdict_reasons,
            "verdicts": dict(self.verdicts),
            "p_values": {k: float(v) for k, v in self.p_values.items()},
            "p_adjusted": {k: float(v) for k, v in self.p_adjusted.items()},
            "passed": {k: bool(v) for k, v in self.passed.items()},
            "all_passed": bool(self.all_passed),
            "chi2_p": {k: float(v) for k, v in self.chi2_p.items()},
            "chi2_p_adjusted": {k: float(v) for k, v in self.chi2_p_adjusted.items()},
            "multiple_testing": {
                "method": self.multiple_testing, "over": "sites", "alpha": float(self.alpha),
                "applies_to": "the ECDF p-values (the verdict); the chi-square ones are adjusted "
                              "the same way but reported only",
                "rule": f"{MULTIPLE_TESTING_TEXT} at alpha = {float(self.alpha):g}: a site is "
                        "MISCALIBRATED iff its adjusted ECDF p-value <= alpha",
            },
            "power": {
                "target": POWER_TARGET, "sd_factor": POWER_SD_FACTOR,
                "min_replications": self.min_replications,
                "at_replications": None if not np.isfinite(self.power) else float(self.power),
                "rule": f"not rejected and R < min_replications -> inconclusive; min_replications "
                        f"is the smallest R at which a belief with every sd times "
                        f"{POWER_SD_FACTOR:g} is rejected with probability >= {POWER_TARGET:g}",
            },
            "chain_mode_mass": None if cmm is None else np.asarray(cmm, float).tolist(),
            "mode_disagreement_share": (None if self.mode_disagreement_share is None
                                        else float(self.mode_disagreement_share)),
            "mode_disagreement": bool(self.mode_disagreement),
            "mode_rule": {
                "site": MODE_SITE, "spread_max": MODE_SPREAD_MAX,
                "share_max": MODE_DISAGREEMENT_SHARE_MAX,
                "rule": f"chains disagree in a replication when max - min of their masses of "
                        f"{MODE_SITE} > 0 exceeds {MODE_SPREAD_MAX:g}; flagged when more than "
                        f"{MODE_DISAGREEMENT_SHARE_MAX:.0%} of the replications disagree",
            },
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
        """The inverse of :meth:`to_dict`.  A record written before the verdicts were
        power-aware (no ``verdicts``) gets them recomputed from its p-values and ``R``."""
        sites = tuple(data["sites"])
        alpha, r = float(data["alpha"]), int(data["replications"])
        null_sims = int(data.get("null_sims", 5000))
        power = data.get("power") or {}
        if "verdicts" in data:
            verdicts = dict(data["verdicts"])
            adjusted = dict(data.get("p_adjusted") or {})
            min_r = power.get("min_replications")
        else:
            min_r = min_replications(int(data["num_draws"]), alpha, len(sites), null_sims=null_sims)
            adj, verdict_list = site_verdicts([data["p_values"][s] for s in sites], r, alpha, min_r)
            adjusted = dict(zip(sites, adj.tolist(), strict=True))
            verdicts = dict(zip(sites, verdict_list, strict=True))
        chi2_adj = data.get("chi2_p_adjusted")
        if chi2_adj is None:
            chi2_adj = dict(zip(sites, holm_adjust([data["chi2_p"][s] for s in sites]).tolist(),
                                strict=True))
        cmm = data.get("chain_mode_mass")
        at_r = power.get("at_replications")
        return cls(
            engine=data["engine"], scenario=data["scenario"], model=data["model"],
            sites=sites, grasps=tuple(tuple(g) for g in data["grasps"]),
            replications=r, num_draws=int(data["num_draws"]),
            ranks=np.asarray(data["ranks"], int).reshape(-1, len(sites)),
            alpha=alpha, p_values=dict(data["p_values"]),
            passed={s: verdicts[s] != "MISCALIBRATED" for s in sites},
            chi2_p=dict(data["chi2_p"]), gamma=float(data["gamma"]), collapsed=int(data["collapsed"]),
            mean_ess=float(data["mean_ess"]), simulator=data["simulator"], draws=data["draws"],
            seed=int(data["seed"]), wall_s=float(data["wall_s"]),
            null_sims=null_sims, notes=list(data.get("notes", [])),
            p_adjusted=adjusted, chi2_p_adjusted=dict(chi2_adj), verdicts=verdicts,
            multiple_testing=(data.get("multiple_testing") or {}).get("method", MULTIPLE_TESTING),
            min_replications=None if min_r is None else int(min_r),
            power=float("nan") if at_r is None else float(at_r),
            chain_mode_mass=None if cmm is None else np.asarray(cmm, float).reshape(r, -1),
            mode_disagreement_share=data.get("mode_disagreement_share"),
        )


def sbc_records(result: SBCResult) -> list[dict]:
    """One flat record per coordinate (for tables and ``comparison.json``-style listings)."""
    return [
        {
            "scenario": result.scenario, "engine": result.engine, "attempts": len(result.grasps),
            "site": s, "replications": result.replications, "num_draws": result.num_draws,
            "p_value": float(result.p_values[s]), "p_adjusted": float(result.p_adjusted[s]),
            "chi2_p": float(result.chi2_p[s]), "chi2_p_adjusted": float(result.chi2_p_adjusted[s]),
            "multiple_testing": result.multiple_testing, "verdict": result.verdicts[s],
            "passed": bool(result.passed[s]), "alpha": result.alpha, "collapsed": result.collapsed,
            "min_replications": result.min_replications,
            "mode_disagreement_share": result.mode_disagreement_share,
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
    """One SBC replication (traceable for jittable engines).

    Returns ``(ranks (S,), collapsed, ess, chain_mass (C,))``; ``chain_mass[c]`` is the mass of
    ``theta0 > 0`` under chain ``c``'s own weights (NaN for a model without ``theta0``).
    """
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
    if MODE_SITE in belief.particles:
        w = jnp.exp(normalise_log_weights(belief.log_weights))
        chain_mass = jnp.clip(jnp.sum(w * (belief.particles[MODE_SITE] > 0), -1), 0.0, 1.0)
    else:
        chain_mass = jnp.full(belief.shape[:1], jnp.nan)
    return ranks, jnp.any(belief.collapsed), ess, chain_mass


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
        Family-wise false-alarm rate of the verdict: Holm–Bonferroni over the sites applied to
        the simultaneous ECDF tests' p-values.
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
    how, simulator = sbc_settings(engine, model, draws, simulator)
    rng_key = jax.random.PRNGKey(scenario.seed) if rng_key is None else rng_key
    seed = int(jax.random.randint(rng_key, (), 0, 2**31 - 1))
    keys = jax.random.split(rng_key, replications)
    t0 = time.perf_counter()
    out = sbc_replications(engine, model, scenario, keys, grasps, num_draws, how, simulator,
                           chunk_size=chunk_size, progress=progress)
    wall = time.perf_counter() - t0
    return sbc_result(engine_name_or_factory, engine, model, scenario, grasps, out, num_draws=num_draws,
                      alpha=alpha, null_sims=null_sims, simulator=simulator, how=how, seed=seed,
                      wall=wall)


def sbc_settings(engine, model, draws: str = "auto", simulator: str = "auto") -> tuple[str, str]:
    """``(how, simulator)`` of :func:`run_sbc`: ``auto`` thins MCMC draws (``kind = "mcmc"``) and
    resamples the rest; ``auto`` simulates with ``sim`` for the Gaussian tactile model."""
    # autocorrelated MCMC draws are thinned; particle sets and exact draws are resampled
    how = draws if draws != "auto" else ("thin" if engine.kind == "mcmc" else "resample")
    if simulator == "auto":
        simulator = "sim" if model.tactile_model is gaussian_tactile_model else "model"
    return how, simulator


def sbc_replications(engine, model, scenario, keys, grasps, num_draws, how, simulator, *,
                     chunk_size: int | None = None, progress=None) -> tuple:
    """The replications of ``keys`` (any slice of :func:`run_sbc`'s ``split(rng_key, R)``):
    ``(ranks (n, S), collapsed (n,), ess (n,), chain_mass (n, C))``; each replication depends on
    its key alone, so slices computed apart (sweep units) concatenate to the whole run."""
    grasps = np.asarray(DEFAULT_GRASPS["one"] if grasps is None else grasps, float).reshape(-1, 3)
    g = jnp.asarray(grasps, jnp.float32)
    replications = int(keys.shape[0])
    out = []
    if engine.jittable:
        chunk = min(replications, chunk_size or 250)
        batched = _compiled_replications(engine, model, scenario, num_draws, how, simulator)
        for start in range(0, replications, chunk):
            ks = keys[start:start + chunk]
            n = ks.shape[0]
            if n < chunk:  # pad so the last chunk reuses the compiled function
                ks = jnp.concatenate([ks, jnp.repeat(ks[-1:], chunk - n, 0)])
            r, c, e, m = jax.device_get(batched(ks, g))
            out.append((r[:n], c[:n], e[:n], m[:n]))
            if progress is not None:
                progress(min(start + chunk, replications), replications)
    else:
        for i in range(replications):
            r, c, e, m = jax.device_get(_replication(keys[i], engine, model, scenario, g, num_draws,
                                                     how, simulator))
            out.append((np.asarray(r)[None], np.asarray(c)[None], np.asarray(e)[None],
                        np.asarray(m)[None]))
            if progress is not None:
                progress(i + 1, replications)
    return tuple(np.concatenate([o[k] for o in out]) for k in range(4))


def sbc_result(engine_name_or_factory, engine, model, scenario, grasps, out, *, num_draws: int,
               alpha: float = 0.01, null_sims: int = 5000, simulator: str, how: str, seed: int,
               wall: float) -> SBCResult:
    """The :class:`SBCResult` of replications ``out`` (:func:`sbc_replications`, in key order)."""
    grasps = np.asarray(DEFAULT_GRASPS["one"] if grasps is None else grasps, float).reshape(-1, 3)
    replications = int(np.asarray(out[0]).shape[0])
    out = [tuple(out)]
    ranks = np.concatenate([o[0] for o in out]).astype(int)
    collapsed = int(np.sum(np.concatenate([o[1] for o in out])))
    ess = float(np.mean(np.concatenate([o[2] for o in out])))
    sites = latent_sites(model, scenario)
    chain_mass = np.concatenate([o[3] for o in out]).astype(float).reshape(replications, -1)
    test = ecdf_uniformity_test(ranks, num_draws, alpha=alpha, n_sim=null_sims)
    min_r = min_replications(num_draws, alpha, len(sites), null_sims=null_sims)
    adjusted, verdicts = site_verdicts(test["p_value"], replications, alpha, min_r)
    power = sbc_power(replications, num_draws, alpha=alpha, n_sites=len(sites), null_sims=null_sims)
    notes = []
    if collapsed:
        notes.append(f"{collapsed} of {replications} final beliefs reported weight collapse")
    if min_r is None:
        notes.append(f"inconclusive: with {num_draws} draws and {len(sites)} sites the test never "
                     f"reaches power {POWER_TARGET:g} against a belief with every sd times "
                     f"{POWER_SD_FACTOR:g}")
    elif replications < min_r:
        notes.append(f"inconclusive: {replications} replications give power {power:.2f} against a "
                     f"belief with every sd times {POWER_SD_FACTOR:g}; 'calibrated' needs R >= "
                     f"{min_r} (power >= {POWER_TARGET:g})")
    if np.all(np.isnan(chain_mass)):
        chain_mass_out, share = None, None
    else:
        chain_mass_out = chain_mass
        share = None
        if chain_mass.shape[1] >= 2:
            spread = np.nanmax(chain_mass, 1) - np.nanmin(chain_mass, 1)
            share = float(np.mean(spread > MODE_SPREAD_MAX))
            if share > MODE_DISAGREEMENT_SHARE_MAX:
                notes.append(
                    f"chains disagree on the {MODE_SITE} mode: per-chain mass of {MODE_SITE} > 0 "
                    f"spreads by more than {MODE_SPREAD_MAX:g} in {share:.0%} of the replications "
                    f"(flagged above {MODE_DISAGREEMENT_SHARE_MAX:.0%}); the chains are mode-locked, "
                    "which SBC's pooled ranks hardly see")
    return SBCResult(
        engine=getattr(engine, "name", str(engine_name_or_factory)), scenario=scenario.name,
        model=model.name, sites=sites, grasps=tuple(map(tuple, grasps.tolist())),
        replications=replications, num_draws=num_draws, ranks=ranks, alpha=alpha,
        p_values=dict(zip(sites, test["p_value"].tolist(), strict=True)),
        passed={s: v != "MISCALIBRATED" for s, v in zip(sites, verdicts, strict=True)},
        chi2_p=dict(zip(sites, test["chi2_p"].tolist(), strict=True)), gamma=float(test["gamma"]),
        collapsed=collapsed, mean_ess=ess, simulator=simulator, draws=how, seed=seed, wall_s=wall,
        null_sims=null_sims, notes=notes,
        p_adjusted=dict(zip(sites, adjusted.tolist(), strict=True)),
        chi2_p_adjusted=dict(zip(sites, holm_adjust(test["chi2_p"]).tolist(), strict=True)),
        verdicts=dict(zip(sites, verdicts, strict=True)), multiple_testing=MULTIPLE_TESTING,
        min_replications=min_r, power=power, chain_mode_mass=chain_mass_out,
        mode_disagreement_share=share,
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


# --- multiple testing, power and the verdict ---------------------------------------------------


def holm_adjust(p_values) -> np.ndarray:
    """Holm–Bonferroni step-down adjusted p-values (reject site ``s`` at level ``alpha`` iff
    ``adjusted[s] <= alpha``; family-wise error <= ``alpha`` under any dependence)."""
    p = np.asarray(p_values, float).reshape(-1)
    m = p.size
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adj
    return out


def site_verdicts(p_values, replications: int, alpha: float, min_reps: int | None):
    """``(adjusted (S,), verdicts [S])``: Holm-rejected -> ``"MISCALIBRATED"``; otherwise
    ``"calibrated"`` when ``replications >= min_reps``, else ``"inconclusive"``."""
    adjusted = holm_adjust(p_values)
    powered = min_reps is not None and replications >= min_reps
    verdicts = ["MISCALIBRATED" if a <= alpha else ("calibrated" if powered else "inconclusive")
                for a in adjusted]
    return adjusted, verdicts


def sbc_power(replications: int, num_draws: int = 99, *, alpha: float = 0.01, n_sites: int = 3,
              sd_factor: float = POWER_SD_FACTOR, n_sim: int = 4000, null_sims: int = 5000,
              seed: int = 20240) -> float:
    """Probability that SBC at ``R = replications`` rejects a site whose belief has its sd times
    ``sd_factor`` (the others calibrated), under Holm over ``n_sites`` at ``alpha``.

    Simulated in NumPy without engines: the truth's rank among ``L`` i.i.d. draws of a belief
    ``N(m, (sd_factor s)^2)`` when the exact posterior is ``N(m, s^2)`` is
    ``Binomial(L, Phi(Z / sd_factor))``.  Holm rejects that site whenever its p <= alpha /
    n_sites (a lower bound, exact up to < alpha); the p-values are the test's own (same null
    simulation).  ``n_sim`` rank sets, fixed ``seed``: Monte Carlo sd <= 0.5 / sqrt(n_sim).
    """
    r, L = int(replications), int(num_draws)
    rng = np.random.default_rng([seed, r, L])
    ranks = rng.binomial(L, stats.norm.cdf(rng.standard_normal((n_sim, r)) / sd_factor))
    hist = np.bincount((ranks + (L + 1) * np.arange(n_sim)[:, None]).ravel(),
                       minlength=n_sim * (L + 1)).reshape(n_sim, L + 1)
    counts = np.cumsum(hist, -1)[:, :L]
    z = np.arange(1, L + 1) / (L + 1)
    null = _null_gammas(r, L, null_sims, _BAND_SEED)
    p = (1 + np.searchsorted(null, _gamma_of(counts, r, z), side="right")) / (1 + null_sims)
    return float(np.mean(p <= alpha / n_sites))


#: min_replications at settings already derived (checked against the simulation by a slow test)
_KNOWN_MIN_REPLICATIONS = {(99, 0.01, 3, POWER_SD_FACTOR, POWER_TARGET, 5000): MIN_REPLICATIONS}


@functools.lru_cache(maxsize=64)
def min_replications(num_draws: int = 99, alpha: float = 0.01, n_sites: int = 3, *,
                     sd_factor: float = POWER_SD_FACTOR, target: float = POWER_TARGET,
                     null_sims: int = 5000, max_replications: int = 4096) -> int | None:
    """Smallest ``R`` whose :func:`sbc_power` reaches ``target`` (doubling from 8, then bisection).

    ``None`` when even ``max_replications`` falls short (e.g. ``L = 1``: 0/1 ranks cannot see a
    narrow belief, or too few null simulations to resolve ``alpha / n_sites``).  Deterministic;
    the defaults give :data:`MIN_REPLICATIONS`.
    """
    key = (int(num_draws), float(alpha), int(n_sites), float(sd_factor), float(target), int(null_sims))
    if key in _KNOWN_MIN_REPLICATIONS:
        return _KNOWN_MIN_REPLICATIONS[key]
    return _search_min_replications(*key, max_replications)


def _search_min_replications(num_draws, alpha, n_sites, sd_factor, target, null_sims,
                             max_replications=4096):
    def ok(r):
        return sbc_power(r, num_draws, alpha=alpha, n_sites=n_sites, sd_factor=sd_factor,
                         null_sims=null_sims) >= target

    lo, hi = 1, 8
    while not ok(hi):
        if hi >= max_replications:
            return None
        lo, hi = hi, min(2 * hi, max_replications)
    while hi - lo > 1:  # ok(hi), not ok(lo) (lo = 1 stands for "R < 2 is not allowed")
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return max(hi, 2)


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
