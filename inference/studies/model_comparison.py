"""Which model explains the touches?  Model comparison by evidence and by PSIS-LOO.

Every model is fitted to the *same* observations ``(G_1:t, T_1:t)`` with one engine, and compared
two ways:

Evidence (Bayes factors)
    ``Z_m = p(T_1:t | G_1:t, m)`` integrates every latent variable of model ``m`` (pose, and the
    size or sensor offsets of the models that have them) over its prior, so models with
    different latents compare on the same footing.  The engine runs ``R`` independent replicates
    (vmapped for jittable engines) and each gives ``log Z_r``.  They are combined as
    ``log_evidence = log mean_r Z_r`` (log-mean-exp): for an engine whose ``Z_r`` is an unbiased
    estimate of ``Z`` (sequential Monte Carlo: resample-move SMC and the particle filter in
    Bayes mode; exactly so for a fixed tempering schedule, up to a bias that vanishes as ``N``
    grows for the adaptive one) the mean of the ``Z_r`` is unbiased too, while each ``log Z_r``
    is biased *low* (Jensen).  ``log_evidence_sd`` is the sd of ``log Z_r`` across replicates
    (the Monte Carlo error of one run) and ``log_evidence_se = sd / sqrt(R)`` that of the pooled
    value.  An ``exact`` engine (the dense grid) is deterministic: one run, sd 0, exact up to the
    lattice's midpoint-rule discretisation; it supports pose-only models only.  Engines that
    estimate no evidence (``has_evidence = False``: NUTS, the paper-mode filter) are refused.
    ``log_bayes_factor = log_evidence - max_m log_evidence`` (0 for the best model) and
    ``posterior_probability = softmax(log_evidence)`` under a uniform prior over the models.

PSIS-LOO (predictive accuracy)
    The posterior draws (``draws`` i.i.d. draws from each replicate's weighted particles, one
    chain per replicate) get a pointwise log-likelihood with **one point per attempt**:
    ``log p(T_t | G_t, O)`` summed over both fingers' touch flags and distances (and the
    attempt's observed stability outcome, where one was recorded), so the points sum to the
    model's log-likelihood.  ``arviz_stats.loo`` (``reff = 1``: the draws are i.i.d. given the
    particle set) gives ``elpd_loo``, its se and a Pareto ``k`` per attempt; ``arviz_stats.compare``
    the ranking table.  With the 2-6 attempts of a grasp episode LOO is weak: its se rests on a
    handful of points, a high ``k`` is likely when one attempt carries most of the information,
    and the evidence is the primary comparison.

The result is a :class:`ModelComparison`: one record per model (:data:`RECORD_KEYS` plus
extras), the ArviZ compare table and the per-model LOO objects.
"""

from __future__ import annotations

import functools
import math
import time
import warnings
import zlib
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp
from numpyro import handlers

from probgrasp.inference.belief import Belief
from probgrasp.inference.engines import make_engine
from probgrasp.inference.studies.common import iid_draws
from probgrasp.inference.studies.comparison import replicated
from probgrasp.models.grasp_model import GraspModel, joint_model, latent_sites, log_likelihood_fn
from probgrasp.models.observations import Observations
from probgrasp.models.scenario import Scenario

__all__ = [
    "ModelFit", "ModelComparison", "RECORD_KEYS", "simulate_observations", "fit_model",
    "compare_models", "combine_log_evidence", "evidence_note", "check_engine", "selection_study",
    "STUDY_GRASPS", "LOO_NOTE", "FEW_POINTS",
]

RECORD_KEYS = ("model", "log_evidence", "log_evidence_sd", "log_bayes_factor",
               "posterior_probability", "elpd_loo", "elpd_loo_se", "pareto_k_max")
FEW_POINTS = 10  # LOO over fewer attempts than this is flagged as weak in every output
LOO_NOTE = ("PSIS-LOO here has one point per attempt; over 2-6 attempts its se rests on a handful "
            "of points and one attempt often carries most of the information (high Pareto k), so "
            "treat elpd_loo as a weak, secondary check and rank models by the evidence.")


def evidence_note(engine) -> str:
    """One sentence on what the engine's evidence estimate is (read off the engine contract)."""
    if engine.kind == "exact":
        return (f"{engine.name}: exact evidence up to the lattice discretisation (midpoint rule); "
                "deterministic, so one run and sd 0.")
    return (f"{engine.name}: each replicate's Z estimate is unbiased for Z (its log is biased low); "
            "the pooled log_evidence is the log of their mean, log_evidence_sd the sd of log Z "
            "across replicates.")


# --- data -----------------------------------------------------------------------------------


def simulate_observations(model: GraspModel, scenario: Scenario, grasps, rng_key, *,
                          pose=None) -> tuple[Observations, dict]:
    """Readings at ``grasps`` ``(A, 3)`` simulated from ``model`` (its own tactile noise).

    ``pose`` ``(3,)`` fixes the object pose (default: drawn from the prior); every other latent
    site of the model (size, sensor offsets) is drawn from its prior.  A touching finger reads its
    sampled distance clipped at 0, a missed one reads 0 (``sim.sense``'s convention).  Returns
    ``(observations, latents)`` -- the latent values used, site -> scalar.  Jittable and
    vmappable over ``rng_key`` and ``pose`` (``model``/``scenario`` static).
    """
    grasps = jnp.asarray(grasps, jnp.zeros(()).dtype)
    a = grasps.shape[0]
    full = Observations.empty(a)._replace(grasp=grasps, mask=jnp.ones((a,), bool))
    unobserved = full._replace(distance=None, touched=None, outcome=None, outcome_mask=None)
    data = {} if pose is None else {s: pose[i] for i, s in enumerate(("x0", "y0", "theta0"))}
    run = handlers.seed(handlers.condition(joint_model, data), rng_key)
    tr = handlers.trace(run).get_trace(model, scenario, unobserved)
    touched = tr["touched"]["value"] > 0.5
    distance = jnp.where(touched, jnp.maximum(tr["distance"]["value"], 0.0), 0.0)
    latents = {s: tr[s]["value"] for s in latent_sites(model, scenario)}
    return full._replace(distance=distance.astype(full.distance.dtype), touched=touched), latents


# --- fitting --------------------------------------------------------------------------------


@dataclass
class ModelFit:
    """One model fitted to the observations by one engine, ``R`` replicates."""

    model: str
    engine: str
    kind: str
    sites: tuple
    log_z: np.ndarray  # (R,) each replicate's log-evidence after all attempts
    log_z_by_attempt: np.ndarray  # (R, t) running log-evidence after attempts 1..t
    draws: dict  # site -> (R, D) i.i.d. posterior draws (one chain per replicate)
    pointwise: np.ndarray  # (R, D, t) log p(T_s | G_s, O) per draw and attempt
    collapsed: np.ndarray  # (R,) bool
    wall_s: float

    @property
    def evidence(self) -> dict:
        return combine_log_evidence(self.log_z)


def combine_log_evidence(log_z) -> dict:
    """``log mean_r Z_r`` (unbiased-Z pooling), the mean of ``log Z_r``, their sd and se."""
    lz = np.asarray(log_z, np.float64).reshape(-1)
    r = lz.size
    sd = float(np.std(lz, ddof=1)) if r > 1 else 0.0
    return {"log_evidence": float(logsumexp(jnp.asarray(lz)) - math.log(r)),
            "log_evidence_mean_of_logs": float(lz.mean()), "log_evidence_sd": sd,
            "log_evidence_se": sd / math.sqrt(r), "replicates": r}


@functools.lru_cache(maxsize=32)
def _jitted(engine_name: str, model: GraspModel, scenario: Scenario, overrides: tuple):
    """The engine and its ``init``/``update`` vmapped over replicate keys and jitted (cached, so
    repeated fits of one model and scenario reuse the compilation)."""
    engine = make_engine(engine_name, model, scenario, **dict(overrides))
    return (engine, *replicated(engine))


def _pointwise_fn(model: GraspModel, scenario: Scenario):
    """``fn(params (D,), obs) -> (D, capacity)``: each attempt slot's log-likelihood alone."""
    loglik = log_likelihood_fn(model, scenario)

    def per_draw(params, obs):
        return jax.vmap(lambda t: loglik(params, obs.only(t)))(jnp.arange(obs.capacity))

    return jax.jit(jax.vmap(per_draw, in_axes=(0, None)))


_pointwise = functools.lru_cache(maxsize=32)(_pointwise_fn)


def check_engine(engine) -> None:
    """Refuse an engine whose contract declares no evidence estimate (one-line ``ValueError``)."""
    if not engine.has_evidence:
        raise ValueError(f"engine: {engine.name} estimates no evidence (has_evidence = False); "
                         "use smc (any model) or grid (pose-only models)")


def fit_model(model: GraspModel, scenario: Scenario, obs: Observations, engine_name: str = "smc", *,
              replicates: int = 4, rng_key=None, draws: int = 1000,
              engine_overrides: dict | None = None) -> ModelFit:
    """Fit ``model`` to ``obs`` with engine ``engine_name``: ``replicates`` independent runs.

    Jittable engines run their replicates side by side (``vmap``); an ``exact`` engine runs once.
    The attempts are assimilated one at a time so the running evidence after each attempt is
    recorded too (``ModelFit.log_z_by_attempt``).  Raises ``ValueError`` for an engine without
    evidence or one that refuses the model (the grid and a model with non-pose latents).
    """
    if replicates < 1:
        raise ValueError(f"replicates: must be >= 1, got {replicates}")
    rng_key = jax.random.key(0) if rng_key is None else rng_key
    overrides = tuple(sorted((engine_overrides or {}).items()))
    n_att = int(obs.count)
    if n_att < 1:
        raise ValueError("observations: no attempts to compare the models on")
    t0 = time.perf_counter()
    probe = make_engine(engine_name, model, scenario, **dict(overrides))
    check_engine(probe)
    sites = latent_sites(model, scenario)
    by_attempt = []
    if probe.jittable:
        engine, init, update = _jitted(engine_name, model, scenario, overrides)
        keys = jax.random.split(rng_key, replicates)
        states = init(keys)
        for t in range(1, n_att + 1):
            ukeys = jax.vmap(lambda k, t=t: jax.random.fold_in(k, t))(keys)
            states, _ = update(ukeys, states, obs.upto(t))
            # read through the contract's belief (a plugin's state need not name its fields)
            by_attempt.append(np.asarray(jax.vmap(engine.belief)(states).log_evidence).reshape(-1))
        rows = [engine.belief(jax.tree.map(lambda x, r=r: x[r], states)) for r in range(replicates)]
    else:
        engine = probe
        runs = 1 if engine.kind == "exact" else replicates
        rows, per_rep = [], []
        for r in range(runs):
            k = jax.random.fold_in(rng_key, r)
            state = engine.init(k)
            lz = []
            for t in range(1, n_att + 1):
                state, _ = engine.update(jax.random.fold_in(k, t), state, obs.upto(t))
                lz.append(float(np.asarray(engine.belief(state).log_evidence).reshape(-1)[0]))
            rows.append(engine.belief(state))
            per_rep.append(lz)
        by_attempt = list(np.asarray(per_rep).T)
    belief = Belief(
        particles={s: jnp.concatenate([b.particles[s] for b in rows]) for s in sites},
        log_weights=jnp.concatenate([b.log_weights for b in rows]),
        log_evidence=jnp.concatenate([jnp.reshape(b.log_evidence, (-1,)) for b in rows]),
        collapsed=jnp.concatenate([jnp.reshape(b.collapsed, (-1,)) for b in rows]),
    )
    post = iid_draws(jax.random.fold_in(rng_key, 10_007), belief, draws)
    c = belief.log_weights.shape[0]
    flat = {s: jnp.reshape(v, (-1,)) for s, v in post.items()}
    ll = _pointwise(model, scenario)(flat, obs)  # (C * D, capacity)
    ll = np.asarray(ll, np.float64).reshape(c, draws, -1)[..., :n_att]
    log_z_by_attempt = np.stack(by_attempt, -1).astype(np.float64)  # (R, t)
    return ModelFit(model=model.name, engine=engine_name, kind=engine.kind, sites=tuple(sites),
                    log_z=log_z_by_attempt[:, -1], log_z_by_attempt=log_z_by_attempt,
                    draws={s: np.asarray(v) for s, v in post.items()}, pointwise=ll,
                    collapsed=np.asarray(belief.collapsed, bool), wall_s=time.perf_counter() - t0)


# --- comparison -----------------------------------------------------------------------------


def _datatree(fit: ModelFit):
    """The fit as a DataTree: posterior draws and a ``log_likelihood`` group with one variable
    ``attempts`` over dims ``(chain, draw, attempt)``."""
    import xarray as xr

    c, d, n = fit.pointwise.shape
    coords = {"chain": np.arange(c), "draw": np.arange(d), "attempt": np.arange(1, n + 1)}
    post = xr.Dataset({s: (("chain", "draw"), np.asarray(v, np.float64)) for s, v in fit.draws.items()},
                      coords={k: coords[k] for k in ("chain", "draw")})
    ll = xr.Dataset({"attempts": (("chain", "draw", "attempt"), fit.pointwise)}, coords=coords)
    return xr.DataTree.from_dict({"posterior": post, "log_likelihood": ll})


def _loo(fit: ModelFit):
    """``arviz_stats.loo`` on the per-attempt log-likelihood; ``(ELPDData, warnings)``."""
    import arviz_stats as azs

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = azs.loo(_datatree(fit), pointwise=True, var_name="attempts", reff=1.0)
    return res, sorted({str(w.message).splitlines()[0] for w in caught})


@dataclass
class ModelComparison:
    """Records (one per model, best evidence first), the ArviZ compare table and LOO objects."""

    records: list
    fits: dict
    loo: dict
    compare_table: object  # pandas.DataFrame or None
    compare_error: str | None
    engine: str
    notes: list = field(default_factory=list)

    def record(self, name: str) -> dict:
        return next(r for r in self.records if r["model"] == name)


def compare_models(models, scenario: Scenario, obs: Observations, engine_name: str = "smc", *,
                   replicates: int = 4, seed: int = 0, draws: int = 1000,
                   engine_overrides: dict | None = None, progress=None) -> ModelComparison:
    """Fit every model in ``models`` (``GraspModel`` objects) to ``obs`` and compare them.

    ``progress(description, done, total)`` is called as each model finishes.  See the module
    docstring for what each number is.
    """
    import arviz_stats as azs

    models = list(models)
    names = [m.name for m in models]
    if len(set(names)) != len(names):
        raise ValueError(f"models: each model once, got {', '.join(names)}")
    key = jax.random.key(seed)
    fits, loos, loo_warn = {}, {}, {}
    for i, m in enumerate(models):
        if progress is not None:
            progress(f"fitting {m.name} with {engine_name}", i, len(models))
        k = jax.random.fold_in(key, zlib.crc32(m.name.encode()) % 2**31)
        fits[m.name] = fit_model(m, scenario, obs, engine_name, replicates=replicates, rng_key=k,
                                 draws=draws, engine_overrides=engine_overrides)
        loos[m.name], loo_warn[m.name] = _loo(fits[m.name])
    if progress is not None:
        progress("comparing", len(models), len(models))
    ev = {n: fits[n].evidence for n in names}
    le = np.array([ev[n]["log_evidence"] for n in names])
    best = int(np.argmax(le))
    prob = np.exp(le - logsumexp(jnp.asarray(le)))
    n_att = int(obs.count)
    records = []
    for j, n in enumerate(names):
        f, lo, e = fits[n], loos[n], ev[n]
        k = np.asarray(lo.pareto_k, np.float64).reshape(-1)
        se_best = ev[names[best]]["log_evidence_se"]
        rec = {
            "model": n,
            "log_evidence": e["log_evidence"],
            "log_evidence_sd": e["log_evidence_sd"],
            "log_bayes_factor": float(le[j] - le[best]),
            "posterior_probability": float(prob[j]),
            "elpd_loo": float(lo.elpd),
            "elpd_loo_se": _finite(lo.se),
            "pareto_k_max": float(np.max(k)),
            "log_evidence_se": e["log_evidence_se"],
            "log_evidence_mean_of_logs": e["log_evidence_mean_of_logs"],
            "log_bayes_factor_se": (0.0 if j == best else
                                    float(math.hypot(e["log_evidence_se"], se_best))),
            "log_evidence_replicates": [float(x) for x in f.log_z],
            "log_evidence_by_attempt": [combine_log_evidence(f.log_z_by_attempt[:, t])["log_evidence"]
                                        for t in range(n_att)],
            "p_loo": float(lo.p),
            "pareto_k": [float(x) for x in k],
            "pareto_k_good": float(lo.good_k),
            "loo_warnings": loo_warn[n],
            "latent_sites": list(f.sites),
            "engine": f.engine,
            "replicates": int(f.log_z.size),
            "collapsed_replicates": int(np.sum(f.collapsed)),
            "draws_per_replicate": int(f.pointwise.shape[1]),
            "wall_s": f.wall_s,
        }
        records.append(rec)
    records.sort(key=lambda r: -r["log_evidence"])
    table, err = None, None
    if len(models) >= 2:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                table = azs.compare(loos, round_to="none")  # the records' own elpd, unrounded
        except (ValueError, ZeroDivisionError, FloatingPointError, KeyError) as e:  # n = 1 attempt
            err = f"arviz_stats.compare failed: {e}"
    notes = [evidence_note(make_engine(engine_name, models[0], scenario,
                                       **(engine_overrides or {})))]
    if n_att < FEW_POINTS:
        notes.append(f"{n_att} attempt(s): " + LOO_NOTE)
    return ModelComparison(records=records, fits=fits, loo=loos, compare_table=table,
                           compare_error=err, engine=engine_name, notes=notes)


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


# --- simulation study: does the comparison pick the model that made the data? ----------------

# Six grasps that see the object from different sides: the paper's two (G = 0 and its correction),
# the short sides (90 deg: the only view of x0), corners (+-60 deg) and a 30 deg view.
STUDY_GRASPS = ((0.0, 0.0, 0.0), (0.07, -0.32, -14.3), (0.0, 0.0, 90.0), (0.0, 0.0, 60.0),
                (0.0, 0.0, -60.0), (0.0, 0.0, 30.0))


@functools.lru_cache(maxsize=16)
def _batched(model: GraspModel, scenario: Scenario, n_particles: int):
    """SMC ``init``/``update`` over (data set, replicate), each data set its own observations."""
    engine = make_engine("smc", model, scenario, n_particles=n_particles)
    init = jax.jit(jax.vmap(jax.vmap(engine.init)))
    upd = jax.vmap(jax.vmap(engine.update, in_axes=(0, 0, None)), in_axes=(0, 0, 0))

    @jax.jit
    def update(keys, states, obs):
        states, _ = upd(keys, states, obs)
        return states, jax.vmap(jax.vmap(engine.belief))(states).log_evidence[..., 0]

    return init, update


def selection_study(generators, candidates, scenario: Scenario, *, n_datasets: int = 50,
                    attempts=(1, 2, 4, 6), grasps=STUDY_GRASPS, replicates: int = 2,
                    n_particles: int = 300, seed: int = 0, progress=None) -> dict:
    """Share of simulated data sets on which the generating model has the highest evidence.

    For each generating model, ``n_datasets`` data sets: an object pose (and the model's other
    latents) drawn from its prior, readings simulated from that model at ``grasps``.  Every
    candidate is fitted by SMC (``replicates`` runs of ``n_particles``, all data sets and
    replicates vmapped in one batch); after ``t`` attempts the evidence of each candidate is the
    log-mean-exp over the replicates, and the data set counts as a hit when the generator has the
    largest (= the highest posterior probability under a uniform model prior).  Returns
    ``{"share": {generator: {t: share}}, "mean_probability": {generator: {t: mean P(generator)}},
    "counts", "n_datasets", ..., "wall_s"}``.
    """
    t0 = time.perf_counter()
    grasps = jnp.asarray(grasps, jnp.zeros(()).dtype)
    attempts = tuple(int(t) for t in attempts)
    if max(attempts) > grasps.shape[0]:
        raise ValueError(f"attempts: at most {grasps.shape[0]} (the grasps given), got {attempts}")
    key = jax.random.key(seed)
    obs_parts = []
    for i, g in enumerate(generators):
        keys = jax.random.split(jax.random.fold_in(key, i), n_datasets)
        sim = jax.jit(jax.vmap(lambda k, g=g: simulate_observations(g, scenario, grasps, k)[0]))
        obs_parts.append(sim(keys))
    obs = jax.tree.map(lambda *a: jnp.concatenate(a), *obs_parts)  # (G * D, A, ...)
    n_total = len(generators) * n_datasets
    log_z = np.zeros((len(candidates), n_total, len(attempts)))
    for j, m in enumerate(candidates):
        if progress is not None:
            progress(f"fitting {m.name}", j, len(candidates))
        init, update = _batched(m, scenario, n_particles)
        k = jax.random.fold_in(key, 1000 + j)
        keys = jax.random.split(k, n_total * replicates).reshape(n_total, replicates)
        states = init(keys)
        for t in range(1, max(attempts) + 1):
            ukeys = jax.vmap(jax.vmap(lambda kk, t=t: jax.random.fold_in(kk, t)))(keys)
            states, lz = update(ukeys, states, obs.upto(t))
            if t in attempts:
                pooled = logsumexp(jnp.asarray(lz, jnp.float32), -1) - math.log(replicates)
                log_z[j, :, attempts.index(t)] = np.asarray(pooled, np.float64)
    prob = np.exp(log_z - np.asarray(logsumexp(jnp.asarray(log_z), 0))[None])
    winner = np.argmax(log_z, 0)  # (G * D, T)
    names = [c.name for c in candidates]
    share, mean_p, counts = {}, {}, {}
    for i, g in enumerate(generators):
        rows = slice(i * n_datasets, (i + 1) * n_datasets)
        gi = names.index(g.name)
        share[g.name] = {t: float(np.mean(winner[rows, k] == gi)) for k, t in enumerate(attempts)}
        mean_p[g.name] = {t: float(np.mean(prob[gi, rows, k])) for k, t in enumerate(attempts)}
        counts[g.name] = {t: {names[c]: int(np.sum(winner[rows, k] == c)) for c in range(len(names))}
                          for k, t in enumerate(attempts)}
    return {"share": share, "mean_probability": mean_p, "counts": counts, "n_datasets": n_datasets,
            "attempts": list(attempts), "candidates": names, "generators": [g.name for g in generators],
            "replicates": replicates, "n_particles": n_particles, "grasps": np.asarray(grasps).tolist(),
            "scenario": scenario.name, "seed": seed, "wall_s": time.perf_counter() - t0}
