"""Engine comparison: offline (one recorded attempt sequence vs the grid) and closed loop.

Offline (:func:`compare_offline`): one sequence of attempts ``(G_t, T_t)`` simulated at the
scenario's true pose (:func:`offline_sequence`) is fed to every engine; after each attempt the
engine's belief is compared with the grid reference posterior (``inference.grid``): per-site
mean and sd error, mass of the ``theta0 > 0`` mode, energy distance to grid samples (sites
standardised by the grid sd), log-evidence error (engines that estimate it), ESS, R-hat across
chains (NUTS) or across independent replicates (PF and SMC run ``replicates`` times with
different keys; each replicate is resampled to equal weights and treated as a chain), and wall
time split into compile and run.  Models with more than three latent sites have no grid: their
grid metrics are recorded with ``value = None`` and the absolute moments let engines be
compared with each other.

Closed loop (:func:`compare_closed_loop`): each engine drives ``inference.loop`` over many seeds
(``run_episodes`` for jittable engines): attempts until stable, share of episodes whose final
grasp is truly stable, final pose error.

Records: ``{"scenario", "engine", "attempt", "metric", "value", "mode", "versions"}`` (plus
``"site"`` where a metric is per site).  ``progress(description, completed, total)`` is called
as work completes (the CLI shows a progress bar).

The test oracle with a closed-form posterior (``LINEAR_GAUSSIAN_MODEL``) lives in
:mod:`probgrasp.models.oracle`.
"""

from __future__ import annotations

import time
import zlib
from importlib import metadata

import jax
import jax.numpy as jnp
import numpy as np

from probgrasp.inference.belief import Belief, belief_summary, flat_particles
from probgrasp.inference.contract import INFO_FIELDS, sample_stats
from probgrasp.inference.engines import make_engine
from probgrasp.inference.studies.common import compile_clock, iid_draws
from probgrasp.inference.studies.reliability import final_p_stable, reliability, reliability_records
from probgrasp.models.grasp_model import latent_sites
from probgrasp.models.observations import Observations
from probgrasp.models.registry import get_model
from probgrasp.models.scenario import Scenario, load_scenario

__all__ = [
    "DEFAULT_OFFLINE_GRASPS", "offline_sequence", "offline_unit", "replicated", "compare_offline",
    "compare_closed_loop", "energy_distance", "versions", "reference_posteriors",
]

# G = 0, then the paper's corrective grasp (Sec. IV: (0.07, -0.32, -14.3) after the first attempt)
DEFAULT_OFFLINE_GRASPS = ((0.0, 0.0, 0.0), (0.07, -0.32, -14.3))
ENERGY_DRAWS = 1000  # draws per side of the energy distance (pairwise cost 1000^2)


def versions() -> str:
    """Short version string of the numerical stack, stored with every record."""
    names = ("jax", "numpyro", "blackjax", "arviz-stats", "numpy")
    out = []
    for n in names:
        try:
            out.append(f"{n}={metadata.version(n)}")
        except metadata.PackageNotFoundError:  # pragma: no cover
            out.append(f"{n}=?")
    return " ".join(out)


# --- the recorded sequence ------------------------------------------------------------------


def offline_sequence(scenario: Scenario, rng_key) -> Observations:
    """Attempts at ``scenario.offline_grasps`` (default :data:`DEFAULT_OFFLINE_GRASPS`).

    Each is sensed at the true pose with ``sim.sense`` (noise and touch-flag errors included).
    """
    grasps = scenario.offline_grasps or DEFAULT_OFFLINE_GRASPS
    cap = max(scenario.loop.max_attempts, len(grasps))
    obs = Observations.empty(cap)
    pose = jnp.asarray(scenario.object.true_pose)
    from probgrasp.sim import sense

    for t, g in enumerate(grasps):
        g = jnp.asarray(g, pose.dtype)
        d, touched = sense(jax.random.fold_in(rng_key, t), scenario.shape, scenario.gripper_model,
                           g, pose, scenario.sensor.noise_sd, scenario.sensor.contact_error)
        obs = obs.append(g, d, touched)
    return obs


# --- metrics ---------------------------------------------------------------------------------


def energy_distance(x, y):
    """Energy distance ``2 E|X-Y| - E|X-X'| - E|Y-Y'|`` between samples ``(n, d)`` and ``(m, d)``."""
    x, y = jnp.asarray(x), jnp.asarray(y)

    def mean_dist(a, b):
        return jnp.mean(jnp.sqrt(jnp.sum(jnp.square(a[:, None] - b[None]), -1) + 1e-12))

    return float(2 * mean_dist(x, y) - mean_dist(x, x) - mean_dist(y, y))


def _stack_beliefs(beliefs: list[Belief]) -> Belief:
    return Belief(
        particles={k: jnp.concatenate([b.particles[k] for b in beliefs]) for k in beliefs[0].particles},
        log_weights=jnp.concatenate([b.log_weights for b in beliefs]),
        log_evidence=jnp.concatenate([b.log_evidence for b in beliefs]),
        collapsed=jnp.concatenate([b.collapsed for b in beliefs]),
    )


def _belief_metrics(rng_key, belief: Belief, sites, ref, ref_draws, has_evidence: bool):
    """Records ``(metric, value, site)`` of one belief against the grid reference (or None)."""
    from arviz_stats.base import array_stats

    out = []
    summ = belief_summary(belief)
    for s in sites:
        out.append(("mean", float(summ["mean"][s]), s))
        out.append(("sd", float(summ["sd"][s]), s))
        if ref is not None:
            out.append(("mean_error", float(summ["mean"][s]) - ref.mean[s], s))
            out.append(("sd_error", float(summ["sd"][s]) - ref.sd[s], s))
        else:
            out += [("mean_error", None, s), ("sd_error", None, s)]
    if "theta0" in sites:
        m = float(summ["mass_theta0_positive"])
        out.append(("mass_theta0_positive", m, None))
        out.append(("mass_error_theta0_positive",
                    None if ref is None else m - ref.mass_theta0_positive, None))
        w = jnp.exp(belief.log_weights)
        per_chain = np.asarray(jnp.sum(w * (belief.particles["theta0"] > 0), -1))
        for k, v in enumerate(per_chain):
            out.append((f"chain{k}_mass_theta0_positive", float(v), None))
        out.append(("chain_mass_theta0_positive_min", float(per_chain.min()), None))
        out.append(("chain_mass_theta0_positive_max", float(per_chain.max()), None))
    c, d = belief.shape
    draws = iid_draws(rng_key, belief, min(d, 1000))
    if c > 1:
        for s in sites:
            x = np.asarray(draws[s], np.float64)
            out.append(("rhat", float(array_stats.rhat(x, chain_axis=0, draw_axis=1)), s))
    ess = (float(jnp.mean(jnp.exp(-jax.scipy.special.logsumexp(2 * belief.log_weights, -1))) * c)
           if not _uniform(belief) else
           float(min(array_stats.ess(np.asarray(draws[s], np.float64), chain_axis=0, draw_axis=1)
                     for s in sites)))
    out.append(("ess", ess, None))
    if ref_draws is not None:
        scale = np.asarray([ref.sd[s] for s in sites])
        m = ENERGY_DRAWS
        pooled = iid_draws(jax.random.fold_in(rng_key, 1), _pool(belief), m)
        x = np.stack([np.asarray(pooled[s][0]) for s in sites], -1) / scale
        y = np.stack([np.asarray(ref_draws[s][:m]) for s in sites], -1) / scale
        out.append(("energy_distance", energy_distance(x, y), None))
    else:
        out.append(("energy_distance", None, None))
    if has_evidence:
        le = np.asarray(belief.log_evidence, np.float64)
        out.append(("log_evidence", float(le.mean()), None))
        out.append(("log_evidence_sd", float(le.std()), None))
        out.append(("log_evidence_error", None if ref is None else float(le.mean()) - ref.log_evidence,
                    None))
    out.append(("collapsed", float(jnp.any(belief.collapsed)), None))
    return out


def _uniform(belief: Belief) -> bool:
    lw = np.asarray(belief.log_weights)
    return bool(np.allclose(lw, lw[:, :1]))


def _pool(belief: Belief) -> Belief:
    parts, lw = flat_particles(belief)
    return Belief(particles={k: v[None] for k, v in parts.items()}, log_weights=lw[None],
                  log_evidence=belief.log_evidence[:1], collapsed=belief.collapsed[:1])


# --- offline ---------------------------------------------------------------------------------


def _scenario_and_model(scenario):
    scenario = load_scenario(scenario)
    return scenario, get_model(scenario.model)


def replicated(engine):
    """``init``/``update`` vmapped over replicate keys and jitted (jittable engines); a caller
    that keeps them (the sweep, per process) compiles once for every unit."""
    init = jax.jit(jax.vmap(engine.init))
    update = jax.jit(jax.vmap(engine.update, in_axes=(0, 0, None)))
    return init, update


def _belief_rows(engine, states, replicates) -> Belief:
    rows = [engine.belief(jax.tree.map(lambda x, r=r: x[r], states)) for r in range(replicates)]
    return _stack_beliefs(rows)


def offline_unit(name, engine, model, scenario, obs, references, *, seed: int = 0,
                 replicates: int = 4, functions=None, on_belief=None, progress=None) -> list[dict]:
    """One engine on one recorded sequence, scored against its grid references: the unit of
    the offline comparison (:func:`compare_offline` runs one per engine, the sweep one per
    sweep point, engine and seed).

    Parameters
    ----------
    name : str
        The engine's registry name; with ``seed`` it fixes the engine's keys.
    engine : Engine
    model, scenario : the model and scenario of ``obs``
    obs : Observations
        The sequence (:func:`offline_sequence` at ``fold_in(key(seed), 0)``).
    references : output of :func:`reference_posteriors` for ``obs``
    replicates : int
        Independent runs of a jittable engine, the chains of R-hat.
    functions : ``(init, update)`` of :func:`replicated`, optional
        Compiled once by a caller that runs many units; built here otherwise.
    on_belief, progress : callables ``(engine, attempt, belief, obs, sample_stats)`` and
        ``(attempt)``, optional

    Returns
    -------
    list of ``{"engine", "attempt", "metric", "value"}`` records (plus ``"site"``); ``compile_s``
    and ``run_s`` split each update's wall time (:func:`~.common.compile_clock`).
    """
    sites = latent_sites(model, scenario)
    refs, ref_draws = references
    n_att = int(obs.count)
    ekey = jax.random.fold_in(jax.random.key(seed), zlib.crc32(name.encode()) % 2**31)  # not hash()
    clock = compile_clock()
    records: list[dict] = []

    def rec(engine_name, attempt, metric, value, site=None):
        r = {"engine": engine_name, "attempt": attempt, "metric": metric,
             "value": None if value is None else float(value)}
        if site is not None:
            r["site"] = site
        records.append(r)

    def timed(update, *args):
        c0, t0 = clock.seconds, time.perf_counter()
        state, info = update(*args)
        jax.block_until_ready(state)
        wall = time.perf_counter() - t0
        compile_s = min(clock.seconds - c0, wall)
        return state, info, compile_s, wall - compile_s

    def score(t, belief, o, info, compile_s, run_s):
        if on_belief is not None:
            on_belief(name, t, belief, o, sample_stats(engine, info))
        _record_all(rec, name, t, belief, sites, refs[t], ref_draws[t], compile_s, run_s,
                    jax.random.fold_in(ekey, 77 + t), engine, info)
        if progress is not None:
            progress(t)

    if engine.jittable:
        keys = jax.random.split(ekey, replicates)
        init, update = functions if functions is not None else replicated(engine)
        states = init(keys)
        for t in range(1, n_att + 1):
            o = obs.upto(t)
            ukeys = jax.vmap(lambda k, t=t: jax.random.fold_in(k, t))(keys)
            states, info, compile_s, run_s = timed(update, ukeys, states, o)
            score(t, _belief_rows(engine, states, replicates), o, info, compile_s, run_s)
    else:
        state = engine.init(ekey)
        for t in range(1, n_att + 1):
            o = obs.upto(t)
            k = jax.random.fold_in(ekey, t)
            state, info, compile_s, run_s = timed(engine.update, k, state, o)
            if t == 1:
                # the first call compiles: update again, so that run_s is a run time (the state
                # and numbers are those of the second call, as they always were)
                state, info, _, run_s = timed(engine.update, k, state, o)
            score(t, engine.belief(state), o, info, compile_s, run_s)
    return records


def compare_offline(scenario, engines, *, replicates: int = 4, seed: int = 0, progress=None,
                    engine_overrides: dict | None = None, on_belief=None,
                    references=None) -> list[dict]:
    """Feed one recorded attempt sequence to every engine and score it against the grid
    (:func:`offline_unit` per engine).

    Parameters
    ----------
    scenario : Scenario or name
    engines : list of names from ``probgrasp.inference.engines.available_engines()``
    replicates : int
        Independent runs of each particle engine (PF, SMC), used as chains for R-hat.
    engine_overrides : dict name -> kwargs, optional
        Passed to ``make_engine`` (e.g. ``{"smc": {"n_particles": 500}}``).
    on_belief : callable ``(engine, attempt, belief, obs, sample_stats)``, optional
        Receives every engine's belief after each attempt (replicates as chains) so a caller
        can keep them (``probgrasp compare`` saves them as DataTrees).
    references : output of :func:`reference_posteriors`, optional
        The grid reference of this sequence, computed once by the caller and shared between
        calls (one call per engine in ``probgrasp compare``); computed here otherwise.
    """
    scenario, model = _scenario_and_model(scenario)
    overrides = engine_overrides or {}
    key = jax.random.key(seed)
    obs = offline_sequence(scenario, jax.random.fold_in(key, 0))
    n_att = int(obs.count)
    tag = {"scenario": scenario.name, "mode": "offline", "versions": versions()}
    records: list[dict] = []
    total = n_att * (len(engines) + 1)
    done = 0

    def tick(what):
        nonlocal done
        done += 1
        if progress is not None:
            progress(what, done, total)

    def rec(engine, attempt, metric, value, site=None):
        r = dict(tag, engine=engine, attempt=attempt, metric=metric,
                 value=None if value is None else float(value))
        if site is not None:
            r["site"] = site
        records.append(r)

    # reference posteriors (the dense grid, pose-only models): records under "reference"
    references = references if references is not None else reference_posteriors(
        model, scenario, obs, key, rec=rec)
    for t in range(1, n_att + 1):
        tick(f"{scenario.name}: reference attempt {t}")

    for name in engines:
        engine = make_engine(name, model, scenario, **overrides.get(name, {}))
        unit = offline_unit(name, engine, model, scenario, obs, references, seed=seed,
                            replicates=replicates, on_belief=on_belief,
                            progress=lambda t, name=name: tick(f"{scenario.name}: {name} attempt {t}"))
        records += [dict(tag, **r) for r in unit]
    return records


def reference_posteriors(model, scenario, obs, key, rec=None):
    """The dense-grid reference after each attempt of ``obs`` (``None`` for models that are not
    pose-only) and ``ENERGY_DRAWS`` draws from each; ``rec(engine, attempt, metric, value, site)``
    receives its records under the engine label ``"reference"``."""
    sites = latent_sites(model, scenario)
    n_att = int(obs.count)
    refs, ref_draws = [None] * (n_att + 1), [None] * (n_att + 1)
    if tuple(sites) != ("x0", "y0", "theta0"):
        return refs, ref_draws
    from probgrasp.inference.grid import grid_posterior

    for t in range(1, n_att + 1):
        t0 = time.perf_counter()
        refs[t] = grid_posterior(model, scenario, obs.upto(t))
        wall = time.perf_counter() - t0
        ref_draws[t] = refs[t].sample(jax.random.fold_in(key, 1000 + t), ENERGY_DRAWS)
        if rec is not None:
            rec("reference", t, "run_s", wall)
            rec("reference", t, "log_evidence", refs[t].log_evidence)
            rec("reference", t, "n_points", refs[t].n_points)
            rec("reference", t, "mass_theta0_positive", refs[t].mass_theta0_positive)
            for s in sites:
                rec("reference", t, "mean", refs[t].mean[s], s)
                rec("reference", t, "sd", refs[t].sd[s], s)
    return refs, ref_draws


def _record_all(rec, name, t, belief, sites, ref, ref_draws, compile_s, run_s, key, engine, info):
    for metric, value, site in _belief_metrics(key, belief, sites, ref, ref_draws, engine.has_evidence):
        rec(name, t, metric, value, site)
    rec(name, t, "compile_s", compile_s)
    rec(name, t, "run_s", run_s)
    # the engine's own diagnostics, as the contract records them (mean over replicates)
    for field in INFO_FIELDS:
        if field in engine.records and field != "log_evidence_increment":
            rec(name, t, f"info_{field}", float(np.mean(np.asarray(getattr(info, field), np.float64))))


# --- closed loop -----------------------------------------------------------------------------


def compare_closed_loop(scenario, engines, *, seeds=tuple(range(16)), progress=None,
                        engine_overrides: dict | None = None) -> list[dict]:
    """Each engine drives the closed loop (``inference.loop``) once per seed.

    Records per engine (``attempt = 0``): ``mean_attempts``, ``share_believed_stable`` (the stop rule
    fired: believed stable), ``share_truly_stable`` (the simulated lift at the final grasp held),
    ``mean_p_stable_final`` (the stated ``P(S)`` of the final grasp), the reliability table of
    the two (:mod:`~probgrasp.inference.studies.reliability`, records with a ``bin``),
    ``final_pose_error`` per site (mean absolute), ``wall_s``.
    """
    from probgrasp.inference.loop import find_stable_grasp, run_episodes

    scenario, model = _scenario_and_model(scenario)
    overrides = engine_overrides or {}
    sites = latent_sites(model, scenario)
    seeds = list(seeds)
    tag = {"scenario": scenario.name, "mode": "closed-loop", "versions": versions()}
    records: list[dict] = []
    for i, name in enumerate(engines):
        engine = make_engine(name, model, scenario, **overrides.get(name, {}))
        t0 = time.perf_counter()
        if engine.jittable:
            keys = jnp.stack([jax.random.key(s) for s in seeds])
            ep = run_episodes(keys, engine, model, scenario, batch_size=1)
            n_att, stable = np.asarray(ep.n_attempts), np.asarray(ep.believed_stable)
            truly, err = np.asarray(ep.truly_stable), np.asarray(ep.final_pose_error)
            p_final = final_p_stable(ep.p_stable, n_att)
        else:
            eps = []
            for j, s in enumerate(seeds):
                eps.append(find_stable_grasp(jax.random.key(s), engine, model, scenario,
                                             keep_beliefs=False))
                if progress is not None:
                    progress(f"{scenario.name}: closed loop {name} seed {s}",
                             i * len(seeds) + j + 1, len(engines) * len(seeds))
            n_att = np.asarray([e.n_attempts for e in eps])
            stable = np.asarray([e.believed_stable for e in eps])
            truly = np.asarray([e.truly_stable for e in eps])
            err = np.stack([np.asarray(e.final_pose_error) for e in eps])
            p_final = final_p_stable(np.stack([np.asarray(e.p_stable) for e in eps]), n_att)
        wall = time.perf_counter() - t0

        def rec(metric, value, site=None, name=name):
            r = dict(tag, engine=name, attempt=0, metric=metric, value=float(value))
            if site is not None:
                r["site"] = site
            records.append(r)

        rec("episodes", len(seeds))
        rec("mean_attempts", n_att.mean())
        rec("share_believed_stable", stable.mean())
        rec("share_truly_stable", truly.mean())
        rec("mean_p_stable_final", p_final.mean())
        records.extend(reliability_records(reliability(p_final, truly), **tag, engine=name, attempt=0))
        for k, s in enumerate(sites[: err.shape[-1]]):
            rec("final_pose_error", np.abs(err[:, k]).mean(), s)
        rec("wall_s", wall)
        if progress is not None:
            progress(f"{scenario.name}: closed loop {name}", (i + 1) * len(seeds),
                     len(engines) * len(seeds))
    return records
