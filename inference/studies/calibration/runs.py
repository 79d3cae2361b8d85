"""SBC runs: simulate a data set from the prior, update the engine, rank the truth among its
posterior draws (:func:`run_sbc`); a slice of replications (:func:`sbc_replications`) is the
unit that ``probgrasp calibrate`` and the sweep's ``calibrate`` task both compute."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp
from numpyro import handlers

from probgrasp.inference.belief import Belief, flat_particles, normalise_log_weights
from probgrasp.inference.studies.calibration.result import (
    MODE_DISAGREEMENT_SHARE_MAX,
    MODE_SITE,
    MODE_SPREAD_MAX,
    SBCResult,
)
from probgrasp.inference.studies.calibration.uniformity import (
    MULTIPLE_TESTING,
    POWER_SD_FACTOR,
    POWER_TARGET,
    ecdf_uniformity_test,
    holm_adjust,
    min_replications,
    sbc_power,
    site_verdicts,
)
from probgrasp.inference.studies.common import resolve_engine
from probgrasp.models.grasp_model import GraspModel, joint_model, latent_sites, object_from_params
from probgrasp.models.grasp_model import tactile_model as gaussian_tactile_model
from probgrasp.models.observations import Observations
from probgrasp.models.registry import get_model
from probgrasp.models.scenario import Scenario
from probgrasp.sim.sensing import sense

__all__ = ["run_sbc", "sbc_settings", "sbc_replications", "sbc_result", "simulate_dataset",
           "posterior_draws", "ranks_of_truth", "replication_rows", "merge_replication_rows",
           "result_records", "DEFAULT_GRASPS"]

#: The attempt sequences measured for the report: one grasp at ``G = 0``, or ``G = 0`` then a
#: second fixed grasp near the paper's corrective motion (0.07, -0.32, -14.3) (Sec. IV-2).
DEFAULT_GRASPS = {
    "one": ((0.0, 0.0, 0.0),),
    "two": ((0.0, 0.0, 0.0), (0.0, -0.3, -15.0)),
}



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
    engine = resolve_engine(engine_name_or_factory, model, scenario)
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
    ranks, collapsed, ess, chain_mass = (np.asarray(o) for o in out)
    replications = int(ranks.shape[0])
    ranks = ranks.astype(int)
    collapsed = int(np.sum(collapsed))
    ess = float(np.mean(ess))
    sites = latent_sites(model, scenario)
    chain_mass = chain_mass.astype(float).reshape(replications, -1)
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



# --- a slice's tidy rows and their merge (the sweep's calibrate units) ------------------------


def replication_rows(out, sites, start: int = 0) -> list[dict]:
    """The tidy rows ``{"episode", "metric", "site", "value"}`` of a slice of replications
    (:func:`sbc_replications`' output; its first replication is number ``start``, stored in
    ``episode``): ranks per site, collapse, ESS and the per-chain mode masses."""
    ranks, collapsed, ess, chain_mass = out
    chain_mass = np.asarray(chain_mass, float).reshape(len(ranks), -1)
    rows = []
    for i in range(len(ranks)):
        e = start + i
        for k, site in enumerate(sites):
            rows.append({"episode": e, "metric": "rank", "site": site, "value": float(ranks[i][k])})
        rows.append({"episode": e, "metric": "collapsed", "site": None, "value": float(collapsed[i])})
        rows.append({"episode": e, "metric": "ess", "site": None, "value": float(ess[i])})
        for c, m in enumerate(chain_mass[i]):
            rows.append({"episode": e, "metric": "chain_mass", "site": f"chain{c}", "value": float(m)})
    return rows


def merge_replication_rows(rows, sites) -> tuple:
    """:func:`replication_rows` of one run (slices in any order), back in replication order as
    :func:`sbc_replications`' ``(ranks, collapsed, ess, chain_mass)``."""
    by = {}
    for r in rows:
        site = r["site"] if isinstance(r["site"], str) else None  # None comes back from Parquet as NaN
        by.setdefault((r["metric"], site), {})[int(r["episode"])] = r["value"]
    order = sorted(by[("collapsed", None)])
    ranks = np.stack([[by[("rank", s)][i] for s in sites] for i in order]).astype(int)
    chains = sorted((k[1] for k in by if k[0] == "chain_mass"), key=lambda c: int(c[5:]))
    chain_mass = np.asarray([[by[("chain_mass", c)][i] for c in chains] for i in order], float)
    return (ranks, np.asarray([by[("collapsed", None)][i] for i in order], bool),
            np.asarray([by[("ess", None)][i] for i in order], float), chain_mass)


def result_records(res: SBCResult) -> list[dict]:
    """The tidy records ``{"metric", "site", "value"}`` of a run's result (the sweep's table)."""
    recs = []
    for s in res.sites:
        recs += [{"metric": "p_value", "site": s, "value": res.p_values[s]},
                 {"metric": "p_adjusted", "site": s, "value": res.p_adjusted[s]},
                 {"metric": "chi2_p", "site": s, "value": res.chi2_p[s]},
                 {"metric": "miscalibrated", "site": s, "value": float(res.verdicts[s] == "MISCALIBRATED")}]
    recs += [{"metric": "power", "site": None, "value": res.power},
             {"metric": "mean_ess", "site": None, "value": res.mean_ess},
             {"metric": "collapsed", "site": None, "value": float(res.collapsed)}]
    if res.mode_disagreement_share is not None:
        recs.append({"metric": "mode_disagreement_share", "site": None, "value": res.mode_disagreement_share})
    return recs
