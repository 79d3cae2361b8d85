"""Beliefs of every engine as ArviZ 1.x ``xarray.DataTree`` objects.

One DataTree per engine and attempt, with ArviZ's group names and named dims:

``posterior`` (chain, draw)
    honest, equally weighted draws of ``O``: MCMC draws as they are (in chain order), weighted
    particle sets resampled (multinomial, i.i.d. from the weighted particle measure) and
    equally weighted particle sets shuffled, so that ArviZ statistics (ESS, R-hat, HDI) see
    draws rather than weighted points in resampling order. Duplicated particles still count
    as draws: the Kish ESS in ``sample_stats`` is the measure of particle degeneracy.
``particles`` (chain, particle)
    the raw particles with their ``log_weight``, plus per-chain ``collapsed`` / ``log_evidence``.
``sample_stats``
    the engine's own statistics (``engine.sample_stats(state, info)``), the Kish ESS of the
    stored weights and, for NUTS, what ``arviz_base.from_numpyro`` finds.
``observed_data`` / ``constant_data`` (attempt, finger) / (attempt, pose)
    the tactile readings ``T_1:t`` and the grasps ``G_1:t``.
``log_likelihood`` (chain, draw, attempt, finger)
    pointwise ``log p(T_t | G_t, O)`` of the posterior draws, from the NumPyro model itself
    (``numpyro.infer.util.log_likelihood`` on :func:`models.joint_model`).
``prior`` / ``prior_predictive`` / ``posterior_predictive``
    through ``numpyro.infer.Predictive`` on the same model (``models.predictive``).

Independent replicates of the particle filter and SMC are the chains.
"""

from __future__ import annotations

import functools
import importlib.metadata
from typing import Any

import jax
import numpy as np
import xarray as xr
from numpyro.infer import Predictive
from numpyro.infer.util import log_likelihood as numpyro_log_likelihood

from probgrasp.inference.belief import Belief, ess_from_log_weights, normalise_log_weights
from probgrasp.models import Observations, Scenario, get_model, joint_model, latent_sites
from probgrasp.models.predictive import posterior_predictive
from probgrasp.models.registry import program_identity
from probgrasp.programs import stored

__all__ = [
    "belief_to_datatree",
    "episode_to_datatrees",
    "recorded_belief_datatree",
    "recorded_datatrees",
    "resample_equal_weights",
    "trim_observations",
    "package_versions",
    "POSE_DIMS",
]

POSE_DIMS = ("x", "y", "theta")
_VERSIONED = ("probgrasp", "jax", "numpyro", "blackjax", "arviz-base", "arviz-stats", "arviz-plots",
              "xarray", "numpy")
_TACTILE_SITES = ("distance", "touched")


@functools.cache
def package_versions() -> dict[str, str]:
    """Installed versions of the packages a result depends on (for the DataTree attributes)."""
    out = {}
    for name in _VERSIONED:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def resample_equal_weights(rng_key, log_weights, num_draws: int | None = None):
    """Indices ``(C, num_draws)``: i.i.d. multinomial draws from each chain's weighted particles.

    Multinomial rather than systematic resampling so consecutive draws are independent
    (systematic indices are sorted, which ArviZ's autocorrelation-based ESS would misread).
    """
    lw = _normalised(_on_device(log_weights))
    c, d = lw.shape
    num_draws = d if num_draws is None else num_draws
    keys = jax.random.split(rng_key, c)
    return jax.vmap(lambda k, l: jax.random.categorical(k, l, shape=(num_draws,)))(keys, lw)


def _on_device(x):
    """``x`` as a JAX array: ``jax.device_put`` (a copy), where ``jnp.asarray`` of a NumPy array
    runs an executable per shape (``lax.stage``), each loaded from the compilation cache."""
    return x if isinstance(x, jax.Array) else jax.device_put(np.asarray(x))


# one executable per shape instead of normalise_log_weights' ten operations dispatched one by
# one (each an executable loaded from the compilation cache: 0.17 s of a demo's belief trees)
_normalised = jax.jit(normalise_log_weights, static_argnames=("axis",))


def _is_uniform(log_weights) -> bool:
    lw = np.asarray(_normalised(_on_device(log_weights)))
    return bool(np.allclose(lw, lw[:, :1], atol=1e-6))


def trim_observations(obs: Observations, attempt: int | None = None) -> Observations:
    """The first ``n`` attempts only (capacity ``n``), ``n = min(count, attempt)``."""
    n = int(obs.count) if attempt is None else min(int(obs.count), int(attempt))
    # sliced in NumPy: a JAX slice is an executable per field and length (one cache load each)
    return Observations(*(None if f is None else _on_device(np.asarray(f)[:n]) for f in obs))


def _coords_attempt(n):
    return {"attempt": np.arange(1, n + 1), "finger": np.array([1, 2]), "pose": list(POSE_DIMS)}


def _variable(dims, values) -> xr.Variable:
    """A Variable of a NumPy array as xarray would make it from ``(dims, values)``, without
    the conversion pass that first imports ``dask.array`` (0.4 s of the demo's own process here,
    for an ``isinstance`` check): numbers and strings need no conversion."""
    a = np.asarray(values)
    if a.dtype.kind not in "biufcUS":  # objects, dates: xarray's own conversion
        return xr.Variable(dims, a)
    return xr.Variable(dims, a, fastpath=True)


def _dataset(variables: dict, coords: dict, attrs: dict | None = None) -> xr.Dataset:
    """A Dataset from ``name -> (dims, array)``, keeping only the coords its dims use."""
    used = {d for dims, _ in variables.values() for d in dims}
    ds = xr.Dataset(
        {k: _variable(dims, v) for k, (dims, v) in variables.items()},
        coords={k: _variable((k,), v) for k, v in coords.items() if k in used},
    )
    ds.attrs.update(attrs or {})
    return ds


def _sample_coords(c, d):
    return {"chain": np.arange(c), "draw": np.arange(d)}


def _site_dataset(samples: dict, sites, c, d, coords) -> xr.Dataset:
    """``site -> (C*D, ...)`` flat samples as a (chain, draw, ...) Dataset."""
    variables = {}
    for k in sites:
        v = np.asarray(samples[k])
        v = v.reshape((c, d) + v.shape[1:])
        extra = {0: (), 1: ("attempt",), 2: ("attempt", "finger")}[v.ndim - 2]
        variables[k] = (("chain", "draw") + extra, v)
    return _dataset(variables, {**_sample_coords(c, d), **coords})


def _trim(samples: dict, n: int) -> dict:
    """Keep the first ``n`` attempt slots of per-attempt sites (axis 1 of ``(S, A, ...)``)."""
    return {k: (np.asarray(v)[:, :n] if np.ndim(v) >= 2 else np.asarray(v)) for k, v in samples.items()}


def _pointwise_log_likelihood(model, scenario, post, obs):
    return _pointwise_fn(model, scenario)(post, obs)


@functools.lru_cache(maxsize=32)
def _pointwise_fn(model, scenario):
    fn = jax.jit(lambda post, obs: numpyro_log_likelihood(joint_model, post, model, scenario, obs,
                                                          parallel=True))
    return stored(fn, program_identity("reports.datatree.log_likelihood", model, scenario))


def _prior_draws(model, scenario, n_prior, key):
    return _prior_draws_fn(model, scenario, n_prior)(key)


@functools.lru_cache(maxsize=32)
def _prior_draws_fn(model, scenario, n_prior):
    draws = Predictive(model.object_prior, num_samples=n_prior, parallel=True)
    fn = jax.jit(lambda key: draws(key, scenario))
    return stored(fn, program_identity("reports.datatree.prior_draws", model, scenario, n_prior))


def _as_attr(v):
    if isinstance(v, bool | np.bool_):
        return int(v)
    if isinstance(v, np.generic):
        return v.item()
    return v


def belief_to_datatree(
    belief: Belief,
    *,
    engine,
    scenario: Scenario,
    kind: str | None = None,
    has_evidence: bool | None = None,
    info=None,
    obs: Observations,
    attempt: int,
    seed: int,
    sample_stats: dict | None = None,
    model=None,
    rng_key=None,
    mcmc=None,
    plan=None,
    n_prior: int | None = None,
    extra_attrs: dict[str, Any] | None = None,
    true_pose: Any = "scenario",
) -> xr.DataTree:
    """One engine's belief after ``attempt`` attempts as an ArviZ 1.x DataTree.

    Parameters
    ----------
    belief : Belief
        The engine's belief, leading shape ``(C, D)``; chains are independent replicates.
    engine : engine object or str
        The engine (its ``name``, ``kind`` and ``has_evidence`` are read through the engine
        contract), or just its name (then give ``kind`` and ``has_evidence``).  The name is
        stored as an attribute, never interpreted.
    kind : {"weighted", "mcmc", "exact"}, optional
        The engine's ``kind`` (default: ``engine.kind``, else ``"weighted"``): MCMC draws keep
        their chain order in ``posterior``; weighted and exact particle sets are resampled
        i.i.d. or shuffled.
    has_evidence : bool, optional
        Whether ``belief.log_evidence`` is an estimate (default: ``engine.has_evidence``, else False).
    info : EngineInfo, optional
        The update's info; with an engine object its recorded fields become ``sample_stats``
        (:func:`probgrasp.inference.contract.sample_stats`) unless ``sample_stats`` is given.
    scenario : Scenario
        Stored as TOML text (``scenario.to_toml()``) in the attributes.
    obs : Observations
        The measurement history; only the first ``attempt`` attempts are used.
    attempt : int
        Number of attempts this belief has seen (0 = prior).
    seed : int
        The run's seed (attribute; also seeds resampling and predictive draws by default).
    sample_stats : dict, optional
        :func:`probgrasp.inference.contract.sample_stats` of the update: ``name -> (dims, array)``.
    model : GraspModel, optional
        Defaults to ``get_model(scenario.model)``.
    rng_key : jax.Array, optional
        Key for resampling and predictive draws; default ``fold_in(PRNGKey(seed), attempt)``.
    mcmc : numpyro.infer.MCMC, optional
        For NUTS: the posterior (and NUTS sample stats) come from ``arviz_base.from_numpyro``.
    plan : PlanResult, optional
        The planner's result for the next grasp (``candidates`` (M, 3), ``candidate_p`` (M,),
        ``grasp``, ``p_stable``): stored in a ``planner`` group (paper Fig. 4d).
    n_prior : int, optional
        Number of prior / prior-predictive draws (one chain); default: as many as posterior draws.
    extra_attrs : dict, optional
        More root attributes (numbers or strings).
    true_pose : (3,), "scenario" or None
        The object's true pose, stored in ``constant_data`` (default: the scenario's, for
        simulated runs).  ``None`` for measurements from outside: no true pose is stored and the
        tree's ``data_source`` attribute is ``"recorded"`` (figures then draw no truth).
    """
    records = None
    if not isinstance(engine, str):  # an engine object: read the contract
        if info is not None and sample_stats is None:
            from probgrasp.inference.contract import sample_stats as info_stats

            sample_stats = info_stats(engine, info)
        kind = engine.kind if kind is None else kind
        has_evidence = engine.has_evidence if has_evidence is None else has_evidence
        records = ",".join(sorted(engine.records))
        engine = engine.name
    kind = "weighted" if kind is None else kind
    has_evidence = bool(has_evidence)
    model = get_model(scenario.model) if model is None else model
    sites = latent_sites(model, scenario)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), attempt) if rng_key is None else rng_key
    k_resample, k_prior, k_pred = jax.random.split(key, 3)
    c, d = belief.shape
    lw = np.asarray(_normalised(_on_device(belief.log_weights)))
    missing = [s for s in sites if s not in belief.particles]
    if missing:
        raise ValueError(f"belief.particles: missing sites {missing} of model {model.name!r}")

    # posterior: honest equally weighted draws
    groups: dict[str, xr.Dataset] = {}
    sstats: dict[str, tuple] = {}
    if mcmc is not None:
        import arviz_base as azb

        nuts_dt = azb.from_numpyro(mcmc)
        post = nuts_dt["posterior"].to_dataset()[list(sites)]
        groups["posterior"] = post.drop_attrs()
        if "sample_stats" in nuts_dt.children:
            for name, da in nuts_dt["sample_stats"].to_dataset().data_vars.items():
                sstats[name] = (da.dims, da.values)
        pc, pd_ = post.sizes["chain"], post.sizes["draw"]
        flat_post = {s: post[s].values.reshape(pc * pd_) for s in sites}
    else:
        uniform = _is_uniform(lw)
        if uniform and kind == "mcmc":
            # MCMC draws: their order is the chain's, and ArviZ's ESS must see it
            draws = {s: np.asarray(belief.particles[s]) for s in sites}
        else:
            # particle sets: the order is an artefact (resampled particles sit next to their
            # copies), so uniform sets are shuffled and weighted ones resampled i.i.d.
            if uniform:
                keys = jax.random.split(k_resample, c)
                idx = np.asarray(jax.vmap(lambda k: jax.random.permutation(k, d))(keys))
            else:
                idx = np.asarray(resample_equal_weights(k_resample, lw))
            draws = {s: np.take_along_axis(np.asarray(belief.particles[s]), idx, 1) for s in sites}
        pc, pd_ = c, d
        groups["posterior"] = _dataset(
            {s: (("chain", "draw"), draws[s]) for s in sites}, _sample_coords(c, d)
        )
        flat_post = {s: draws[s].reshape(c * d) for s in sites}

    # particles: the raw weighted set
    groups["particles"] = _dataset(
        {
            **{s: (("chain", "particle"), np.asarray(belief.particles[s])) for s in sites},
            "log_weight": (("chain", "particle"), lw),
            "collapsed": (("chain",), np.asarray(belief.collapsed, bool).reshape(c)),
            "log_evidence": (("chain",), np.asarray(belief.log_evidence, float).reshape(c)),
        },
        {"chain": np.arange(c), "particle": np.arange(d)},
    )

    # sample_stats: engine's own + Kish ESS of the stored weights
    for name, (dims, value) in (sample_stats or {}).items():
        sstats.setdefault(name, (tuple(dims), np.asarray(value)))
    if not _is_uniform(lw):  # Kish ESS of the stored weights (after the update's resampling)
        sstats.setdefault("ess", (("chain",), np.asarray(ess_from_log_weights(_on_device(lw)))))
    sstats.setdefault("collapsed", (("chain",), np.asarray(belief.collapsed, bool).reshape(c)))
    if has_evidence:
        sstats.setdefault("log_evidence", (("chain",), np.asarray(belief.log_evidence).reshape(c)))
    stat_coords = {"chain": np.arange(pc), "draw": np.arange(pd_)}
    for dims, value in sstats.values():
        for dim, n in zip(dims, np.shape(value), strict=False):
            if dim not in stat_coords:
                stat_coords[dim] = np.arange(n)
    groups["sample_stats"] = _dataset(sstats, stat_coords)

    # data: the attempts made so far
    t_obs = trim_observations(obs, attempt)
    n = t_obs.capacity
    # the model sees the full fixed-capacity buffer (masked), so one compilation serves every
    # attempt; outputs are trimmed to the n attempts made
    full_obs = obs.upto(n)
    coords = _coords_attempt(n)
    constant = {"grasp": (("attempt", "pose"), np.asarray(t_obs.grasp, float).reshape(n, 3))}
    if isinstance(true_pose, str) and true_pose == "scenario":
        true_pose = scenario.object.true_pose
    if true_pose is not None:
        constant["true_pose"] = (("pose",), np.asarray(true_pose, float).reshape(3))
    groups["constant_data"] = _dataset(constant, coords)
    if n > 0:
        observed = {
            "distance": (("attempt", "finger"), np.asarray(t_obs.distance, float)),
            "touched": (("attempt", "finger"), np.asarray(t_obs.touched, bool)),
        }
        if bool(np.any(t_obs.outcome_mask)):
            observed["stable"] = (("attempt",), np.where(t_obs.outcome_mask, t_obs.outcome, np.nan))
        groups["observed_data"] = _dataset(observed, coords)

        # log_likelihood: pointwise, from the NumPyro model
        post_j = {s: _on_device(v) for s, v in flat_post.items()}
        ll = _trim(_pointwise_log_likelihood(model, scenario, post_j, full_obs), n)
        keep = [k for k in ll if k in _TACTILE_SITES or (k == "stable" and "stable" in observed)]
        groups["log_likelihood"] = _site_dataset(ll, keep, pc, pd_, coords)
        pp = _trim(posterior_predictive(model, scenario, full_obs, post_j, k_pred), n)
        groups["posterior_predictive"] = _site_dataset(pp, _TACTILE_SITES, pc, pd_, coords)

    # prior draws: as many as posterior draws, so the predictive shares one compilation
    n_prior = pc * pd_ if n_prior is None else int(n_prior)
    k_prior, k_prior_pred = jax.random.split(k_prior)
    prior = _prior_draws(model, scenario, n_prior, k_prior)
    groups["prior"] = _site_dataset(prior, sites, 1, n_prior, coords)
    if n > 0:
        prior_pp = _trim(posterior_predictive(model, scenario, full_obs, prior, k_prior_pred), n)
        groups["prior_predictive"] = _site_dataset(prior_pp, _TACTILE_SITES, 1, n_prior, coords)

    if plan is not None:
        cand = np.asarray(plan.candidates, float).reshape(-1, 3)
        groups["planner"] = _dataset(
            {
                "candidates": (("candidate", "pose"), cand),
                "candidate_p": (("candidate",), np.asarray(plan.candidate_p, float).reshape(-1)),
                "grasp": (("pose",), np.asarray(plan.grasp, float).reshape(3)),
                "p_stable": ((), np.asarray(plan.p_stable, float)),
                "iterations": ((), np.asarray(plan.iterations, int)),
            },
            {"candidate": np.arange(cand.shape[0]), "pose": list(POSE_DIMS)},
        )

    attrs = {
        "engine": engine,
        "scenario": scenario.to_toml(),
        "scenario_name": scenario.name,
        "model": model.name,
        "seed": int(seed),
        "attempt": int(attempt),
        "sites": list(sites),
        "has_evidence": int(bool(has_evidence)),
        "kind": str(kind),
        "log_evidence": float(np.mean(np.asarray(belief.log_evidence))),
        "weighted": int(not _is_uniform(lw)),
        "data_source": "simulated" if true_pose is not None else "recorded",
        **({} if records is None else {"records": records}),  # EngineInfo fields it fills, comma-separated
        **{f"version_{k}": v for k, v in package_versions().items()},
    }
    attrs.update({k: _as_attr(v) for k, v in (extra_attrs or {}).items()})
    dt = xr.DataTree.from_dict(groups)
    dt.attrs.update(attrs)
    return dt


def episode_to_datatrees(episode, *, engine, scenario: Scenario, seed: int, model=None,
                         sample_stats=None) -> list[xr.DataTree]:
    """DataTrees of an ``inference.loop.Episode``'s beliefs, attempt 0 (prior) to ``n_attempts``.

    ``episode.beliefs`` (leading axis ``A + 1``) must be present. Belief ``t`` carries the plan
    made from it (``episode.plans`` index ``t``, the grasp of attempt ``t + 1``) when that
    attempt was made.  ``engine`` is the engine object (its ``name``, ``kind`` and
    ``has_evidence`` are read); belief ``t >= 1`` carries the ``sample_stats`` of the update that
    produced it (``episode.info``, through the engine contract) unless ``sample_stats`` (a list,
    one dict per belief) is given.
    """
    from probgrasp.inference.contract import sample_stats as info_stats

    if episode.beliefs is None:
        raise ValueError("episode.beliefs: the episode was run without keeping its beliefs")
    n = int(episode.n_attempts)
    made = np.asarray(episode.made)
    # the stacks in NumPy once: indexing a JAX array eagerly is an executable per field and
    # shape (39 for the paper's demo, each loaded from the compilation cache); the same values
    eb, plans, info = jax.device_get((episode.beliefs, episode.plans, episode.info))
    out = []
    for t in range(n + 1):
        b = jax.device_put(Belief({k: v[t] for k, v in eb.particles.items()}, eb.log_weights[t],
                                  eb.log_evidence[t], eb.collapsed[t]))
        plan = None
        if t < made.shape[0] and made[t] and plans is not None:
            plan = jax.tree_util.tree_map(lambda x, t=t: np.asarray(x[t]), plans)
        if sample_stats is not None:
            stats = sample_stats[t]
        elif t >= 1 and info is not None:
            stats = info_stats(engine, jax.tree_util.tree_map(lambda x, t=t: np.asarray(x[t - 1]), info))
        else:
            stats = None
        out.append(belief_to_datatree(
            b, engine=engine.name, kind=engine.kind, has_evidence=engine.has_evidence,
            scenario=scenario, obs=episode.obs, attempt=t, seed=seed, model=model,
            plan=plan, sample_stats=stats, extra_attrs={"records": ",".join(sorted(engine.records))}))
    return out


def recorded_belief_datatree(engine, model, scenario, obs, t, seed, belief, info=None, plan=None):
    """The belief after ``t`` attempts of measurements from outside as a DataTree (no true pose)."""
    return belief_to_datatree(belief, engine=engine, scenario=scenario, info=info, obs=obs, attempt=t,
                              seed=seed, model=model, plan=plan, true_pose=None)


def recorded_datatrees(run) -> list[xr.DataTree]:
    """One DataTree per belief of an ``inference.session.RecordedRun`` (attempt 0 = prior), with
    the update's diagnostics."""
    return [recorded_belief_datatree(run.engine, run.model, run.scenario, run.obs, t, run.seed, b,
                                     run.infos[t - 1] if t else None, run.plans[t])
            for t, b in enumerate(run.beliefs)]
