"""The closed grasp loop of the paper's Fig. 2 / Alg. 1, for any engine.

Engines are driven only through the engine contract (:mod:`probgrasp.inference.contract`):
``engine.jittable`` picks the driver, and the :class:`EngineInfo` of every update is recorded
in ``Episode.info`` (its fields stacked over the attempt axis).

One attempt (:func:`attempt_step`) is: plan (Alg. 2, phases 2/5) -> grasp at the *true* pose
with ``sim.sense`` (phase 3) -> append to the history -> ``engine.update`` -> ``P(S|G,O)`` of
the grasp just made under the updated belief (Alg. 1 line 13, phase 4) -> stop when it exceeds
``stability.threshold`` (line 14) or after ``loop.max_attempts``.  The simulated outcome of a
lift at every attempt's grasp (:func:`simulated_lift`: drawn from the scenario's declared outcome
model at the *true* pose, the event every stated ``P(S)`` predicts) is recorded but never shown to
the engine; the episode's ``truly_stable`` is that of the grasp it ends with.

The same step function drives a ``lax.scan`` over the attempt slots with a ``done`` flag when
``engine.jittable`` (attempts after the stop are skipped with ``lax.cond`` and marked
``made = False``), and an eager Python loop otherwise (NUTS); the history has a fixed capacity,
so no attempt recompiles anything.  :func:`run_episodes` is ``jit(vmap)`` of the scanned episode
over PRNG keys and true poses.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from probgrasp import sim
from probgrasp.inference.belief import Belief, belief_summary, flat_particles
from probgrasp.inference.contract import check_belief, check_info
from probgrasp.inference.engines import program_key
from probgrasp.inference.planner import PlanResult, expected_stability
from probgrasp.inference.planning import plan_grasp, stop_rule
from probgrasp.models import POSE_SITES, latent_sites
from probgrasp.models.observations import Observations
from probgrasp.models.registry import program_identity
from probgrasp.programs import stored

__all__ = [
    "Episode", "find_stable_grasp", "run_episodes", "default_batch_size", "default_devices",
    "attempt_step", "narrative_stats", "simulated_lift", "LIFT_KEY",
]

LIFT_KEY = 11  # fold_in of an attempt's update key: its simulated lift (the other draws unchanged)


def simulated_lift(update_key, scenario, grasp, true_pose):
    """The simulator's truth for a lift at ``grasp``: drawn from the declared outcome model
    (:func:`probgrasp.sim.lift_outcome`) at ``true_pose`` with the key ``fold_in(update_key,
    LIFT_KEY)``, so it never perturbs the engine's or the planner's draws."""
    return sim.lift_outcome(jax.random.fold_in(update_key, LIFT_KEY), scenario.stability, grasp,
                            true_pose)


class Episode(NamedTuple):
    """One closed-loop episode; attempt axis ``A = loop.max_attempts`` (padded, see ``made``).

    Sites of ``mean``/``sd`` follow ``models.latent_sites``.  ``p_stable`` is ``P(S|G_t, O)``
    of attempt ``t``'s grasp under the belief *after* its update; ``planned_p`` the planner's
    value before it.  ``info`` is the engine's :class:`EngineInfo` of each attempt's update
    (fields stacked over ``A``; ``extra`` is kept only with the beliefs).
    ``beliefs`` has a leading axis ``A + 1`` (index 0 = initial belief;
    slots after the stop repeat the final belief) or is ``None``.
    """

    grasp: jax.Array  # (A, 3)
    planned_p: jax.Array  # (A,)
    distance: jax.Array  # (A, 2)
    touched: jax.Array  # (A, 2)
    p_stable: jax.Array  # (A,)
    true_outcome: jax.Array  # (A,) bool
    mean: jax.Array  # (A, S)
    sd: jax.Array  # (A, S)
    mass_theta0_positive: jax.Array  # (A,)
    ess: jax.Array  # (A,) Kish ESS of the belief after the update (N after a resampling)
    collapsed: jax.Array  # (A,) bool
    made: jax.Array  # (A,) bool
    n_attempts: jax.Array  # ()
    believed_stable: jax.Array  # () bool: the stop rule fired at the last attempt (P(S) > threshold)
    truly_stable: jax.Array  # () bool: ground truth of the last attempt made
    final_pose_error: jax.Array  # (3,) final belief mean - true pose (angle wrapped)
    obs: Observations
    beliefs: Belief | None
    plans: PlanResult  # stacked over A
    info: object = None  # EngineInfo stacked over A
    p_next: jax.Array = None  # (A,) decision stop: expected best P(S) after one more touch (else NaN)


class _Carry(NamedTuple):
    state: object
    obs: Observations
    done: jax.Array


def _plan_and_grasp(rng_key, model, scenario, particles, log_weights, obs, true_pose):
    """Phases 2/5 and 3: plan a grasp, execute it at the true pose, record the reading."""
    k_plan, k_sense = jax.random.split(rng_key)
    plan = plan_grasp(k_plan, model, scenario, particles, log_weights)  # planner.kind
    s = scenario.sensor
    distance, touched = sim.sense(k_sense, scenario.shape, scenario.gripper_model, plan.grasp,
                                  true_pose, s.noise_sd, s.contact_error)
    obs = obs.append(plan.grasp, distance, touched, check=False)
    return plan, distance, touched, obs


def _assess(update_key, model, scenario, belief: Belief, grasp, true_pose):
    """Phase 4: ``P(S|G,O)`` of the grasp just made, the belief summary, the simulated lift."""
    parts, lw = flat_particles(belief)
    p = expected_stability(model, scenario, parts, lw, grasp)
    truth = simulated_lift(update_key, scenario, grasp, true_pose)
    summ = belief_summary(belief)
    sites = latent_sites(model, scenario)
    rec = {
        "p_stable": p,
        "true_outcome": truth,
        "mean": jnp.stack([summ["mean"][k] for k in sites]),
        "sd": jnp.stack([summ["sd"][k] for k in sites]),
        "mass_theta0_positive": summ.get("mass_theta0_positive", jnp.asarray(jnp.nan)),
        "ess": summ["ess"],
        "collapsed": jnp.any(belief.collapsed),
    }
    return rec


def _belief_fields(belief: Belief):
    return (belief.particles, belief.log_weights, belief.log_evidence, belief.collapsed)


def _info_record(info, keep_extra: bool):
    """The info fields the episode keeps: the contract's scalars, ``extra`` with the beliefs."""
    return info._replace(extra=info.extra if keep_extra else {})


def attempt_step(rng_key, carry: _Carry, t, *, engine, model, scenario, true_pose,
                 plan_and_grasp=_plan_and_grasp, assess=_assess, keep_extra: bool = True):
    """One attempt of the loop (engine-agnostic).  Returns ``(carry, record)``.

    ``plan_and_grasp`` and ``assess`` are the pure pieces; the eager driver passes jitted
    versions of them, the scan traces them.  ``t`` is the attempt slot (``fold_in`` key).
    """
    k_plan, k_upd = jax.random.split(jax.random.fold_in(rng_key, t))
    belief = engine.belief(carry.state)
    parts, lw = flat_particles(belief)
    plan, distance, touched, obs = plan_and_grasp(k_plan, model, scenario, parts, lw, carry.obs,
                                                  true_pose)
    state, info = engine.update(k_upd, carry.state, obs)
    new_belief = engine.belief(state)
    check_info(engine, info)  # the contract (inference.contract); at trace time when scanned: free
    check_belief(engine, new_belief)
    rec = assess(k_upd, model, scenario, new_belief, plan.grasp, true_pose)
    new_parts, new_lw = flat_particles(new_belief)
    done, p_next = stop_rule(k_upd, model, scenario, new_parts, new_lw, rec["p_stable"], plan.grasp)
    rec = dict(rec, stop=done, p_next=p_next, grasp=plan.grasp, planned_p=plan.p_stable,
               distance=distance, touched=touched,
               plan=plan, made=jnp.ones((), bool), belief=_belief_fields(new_belief),
               info=_info_record(info, keep_extra))
    return _Carry(state, obs, done), rec


def _episode_scan(rng_key, true_pose, *, engine, model, scenario, keep_beliefs):
    """The whole episode as one traced function (jittable engines)."""
    a = scenario.loop.max_attempts
    k_init, k_loop = jax.random.split(rng_key)
    state0 = engine.init(k_init)
    belief0 = engine.belief(state0)
    carry0 = _Carry(state0, Observations.empty(a), jnp.zeros((), bool))
    step = functools.partial(attempt_step, engine=engine, model=model, scenario=scenario,
                             true_pose=true_pose, keep_extra=keep_beliefs)

    rec_shape = jax.eval_shape(lambda c: step(k_loop, c, 0)[1], carry0)

    def body(carry, t):
        def do(c):
            return step(k_loop, c, t)

        def skip(c):
            zero = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), rec_shape)
            # a skipped slot repeats the current belief so beliefs[t] is always meaningful
            zero["belief"] = _belief_fields(engine.belief(c.state))
            return c, zero

        carry, rec = jax.lax.cond(carry.done, skip, do, carry)
        if not keep_beliefs:
            rec.pop("belief")
        return carry, rec

    carry, recs = jax.lax.scan(body, carry0, jnp.arange(a))
    return _finish(recs, carry, belief0, model, scenario, true_pose, keep_beliefs)


def _finish(recs, carry, belief0, model, scenario, true_pose, keep_beliefs):
    made = recs["made"]
    n = jnp.sum(made)
    last = jnp.maximum(n - 1, 0)
    sites = latent_sites(model, scenario)
    pose_idx = [sites.index(s) for s in POSE_SITES]
    final_mean = recs["mean"][last][jnp.asarray(pose_idx)]
    err = final_mean - jnp.asarray(true_pose)
    err = err.at[2].set(sim.wrap_deg(err[2]))
    beliefs = None
    if keep_beliefs:
        parts, lw, le, col = recs["belief"]
        p0, lw0, le0, col0 = _belief_fields(belief0)
        beliefs = (
            {k: jnp.concatenate([p0[k][None], parts[k]]) for k in p0},
            jnp.concatenate([lw0[None], lw]),
            jnp.concatenate([le0[None], le]),
            jnp.concatenate([col0[None], col]),
        )
    return dict(
        grasp=recs["grasp"], planned_p=recs["planned_p"], distance=recs["distance"],
        touched=recs["touched"], p_stable=recs["p_stable"], true_outcome=recs["true_outcome"],
        mean=recs["mean"], sd=recs["sd"], mass_theta0_positive=recs["mass_theta0_positive"],
        ess=recs["ess"], collapsed=recs["collapsed"], made=made, n_attempts=n,
        believed_stable=recs["stop"][last] & (n > 0),  # the stop rule fired (stability.stop)
        truly_stable=recs["true_outcome"][last] & (n > 0),
        final_pose_error=err, obs=carry.obs, beliefs=beliefs, plans=recs["plan"], info=recs["info"],
        p_next=recs["p_next"],
    )


def _to_episode(out: dict) -> Episode:
    out = dict(out)
    if out["beliefs"] is not None:
        out["beliefs"] = Belief(*out["beliefs"])
    return Episode(**out)


@functools.lru_cache(maxsize=32)
def _compiled(engine, model, scenario, keep_beliefs: bool, batched, n_devices: int = 1):
    """``batched``: False (one episode), True (vmap) or a chunk size (lax.map of vmaps).

    ``n_devices > 1`` (``lax.map`` only): the episode axis is split over that many local
    devices with ``shard_map``, each device mapping over its share.
    """
    fn = functools.partial(_episode_scan, engine=engine, model=model, scenario=scenario,
                           keep_beliefs=keep_beliefs)
    # its traced program is loaded from the store (probgrasp.programs) instead of traced again
    # in a later process, keyed by the engine's key and by the model and scenario the episode
    # is traced with (a caller may pass others than the engine's)
    key = program_key(engine)
    traced = program_identity("inference.loop.episode", model, scenario, keep_beliefs, batched)
    identity = None if key is None or traced is None else (*traced, *key)
    if batched is False:
        return stored(jax.jit(fn), identity)
    if batched is True:
        return stored(jax.jit(jax.vmap(fn)), identity)
    # batch_size=1 maps without vmap, so lax.cond and while loops really exit early
    bs = None if int(batched) == 1 else int(batched)

    def mapped(k, p):
        return jax.lax.map(lambda a: fn(*a), (k, p), batch_size=bs)

    if n_devices == 1:
        return stored(jax.jit(mapped), identity)
    from jax.sharding import Mesh, PartitionSpec

    mesh = Mesh(np.asarray(jax.local_devices()[:n_devices]), ("episodes",))
    spec = PartitionSpec("episodes")
    # check_vma=False: the per-episode loops start from unsharded constants (the carry of a
    # while loop would otherwise need an explicit pcast); every episode is independent
    return jax.jit(jax.shard_map(mapped, mesh=mesh, in_specs=(spec, spec), out_specs=spec,
                                 check_vma=False))


def default_devices() -> int:
    """Devices :func:`run_episodes` spreads a ``lax.map`` batch over by default: every local
    device on a CPU (``--xla_force_host_platform_device_count``, set by
    :func:`probgrasp.jaxconfig.configure`), one on an accelerator (where ``vmap`` is the default)."""
    return len(jax.local_devices()) if jax.default_backend() == "cpu" else 1


@functools.lru_cache(maxsize=32)
def _eager_pieces(model, scenario):
    plan = jax.jit(_plan_and_grasp, static_argnums=(1, 2))
    assess = jax.jit(_assess, static_argnums=(1, 2))
    return plan, assess


def find_stable_grasp(rng_key, engine, model, scenario, true_pose=None, *,
                      keep_beliefs: bool = True) -> Episode:
    """Run one closed-loop episode (Alg. 1 ``find stable grasp``) with any engine.

    Parameters
    ----------
    rng_key : PRNG key
    engine : Engine
        Jittable engines run the scanned, compiled episode; others an eager loop.
    model, scenario : GraspModel, Scenario
    true_pose : (3,), optional
        The object's true pose; default ``scenario.object.true_pose``.
    keep_beliefs : bool
        Record the belief after every attempt (``Episode.beliefs``).
    """
    true_pose = jnp.asarray(scenario.object.true_pose if true_pose is None else true_pose,
                            jnp.zeros(()).dtype)
    if true_pose.shape != (3,):
        raise ValueError(f"true_pose: expected shape (3,), got {true_pose.shape}")
    if engine.jittable:
        out = _compiled(engine, model, scenario, keep_beliefs, False)(rng_key, true_pose)
        return _to_episode(out)
    return _eager_episode(rng_key, engine, model, scenario, true_pose, keep_beliefs)


def _eager_episode(rng_key, engine, model, scenario, true_pose, keep_beliefs):
    """The eager driver: same step function, Python loop over attempts (non-jittable engines)."""
    a = scenario.loop.max_attempts
    plan, assess = _eager_pieces(model, scenario)
    k_init, k_loop = jax.random.split(rng_key)
    state = engine.init(k_init)
    belief0 = engine.belief(state)
    carry = _Carry(state, Observations.empty(a), jnp.zeros((), bool))
    recs = []
    for t in range(a):
        carry, rec = attempt_step(k_loop, carry, t, engine=engine, model=model, scenario=scenario,
                                  true_pose=true_pose, plan_and_grasp=plan, assess=assess,
                                  keep_extra=keep_beliefs)
        recs.append(rec)
        if bool(carry.done):
            break
    blank = jax.tree.map(jnp.zeros_like, recs[-1])
    blank["belief"] = recs[-1]["belief"]
    recs += [blank] * (a - len(recs))
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *recs)
    if not keep_beliefs:
        stacked.pop("belief")
    out = _finish(stacked, carry, belief0, model, scenario, true_pose, keep_beliefs)
    return _to_episode(out)


def default_batch_size() -> int | None:
    """``batch_size`` of :func:`run_episodes` when none is given: 1 on a CPU, ``None`` (one
    ``vmap`` over all episodes) on an accelerator."""
    return 1 if jax.default_backend() == "cpu" else None


def run_episodes(rng_keys, engine, model, scenario, true_poses=None, *,
                 keep_beliefs: bool = False, batch_size: int | None | str = "auto",
                 devices: int | str = "auto") -> Episode:
    """``E`` episodes at once: ``jit(vmap)`` of the scanned episode (``engine.jittable``).

    Parameters
    ----------
    rng_keys : (E,) PRNG keys
    true_poses : (E, 3), optional
        Default: ``scenario.object.true_pose`` for every episode.
    keep_beliefs : bool
        Off by default: ``E x (A+1) x N`` particles are large.
    batch_size : int, None or "auto"
        ``None``: one ``vmap`` over all episodes (best on an accelerator).  An integer runs
        ``lax.map`` over chunks of that many vmapped episodes: under ``vmap`` every episode
        pays for the slowest (all attempt slots, the longest inner loops), so on a CPU a small
        ``batch_size`` (1) is faster because stopped episodes and converged loops exit early
        (64 prior-pose paper episodes on 2 cores: 18.6 ms an episode at 1, 71 ms at 4, 93 ms
        at 16).  ``"auto"`` (default): :func:`default_batch_size`.
    devices : int or "auto"
        With an integer ``batch_size``: split the episodes over this many local devices
        (``shard_map``; the batch is padded to a multiple and the padding dropped).  On the
        2-core CPU with two host devices, two episode streams run side by side: 20 instead of
        35 ms an episode (64 prior-pose episodes, loaded machine).  ``"auto"``:
        :func:`default_devices`.
    """
    if not engine.jittable:
        raise ValueError(f"engine: run_episodes needs a jittable engine; {engine.name!r} is not")
    keys = jnp.asarray(rng_keys)
    e = keys.shape[0]
    if true_poses is None:
        true_poses = jnp.broadcast_to(jnp.asarray(scenario.object.true_pose), (e, 3))
    true_poses = jnp.asarray(true_poses, jnp.zeros(()).dtype)
    if true_poses.shape != (e, 3):
        raise ValueError(f"true_poses: expected shape ({e}, 3), got {true_poses.shape}")
    if batch_size == "auto":
        batch_size = default_batch_size()
    n_dev = default_devices() if devices == "auto" else int(devices)
    if not 1 <= n_dev <= len(jax.local_devices()):
        raise ValueError(f"devices: must be between 1 and {len(jax.local_devices())}, got {devices!r}")
    n_dev = 1 if batch_size is None else min(n_dev, e)
    pad = (-e) % n_dev
    if pad:  # repeat the last episode; its copies are dropped below
        keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, 0)])
        true_poses = jnp.concatenate([true_poses, jnp.repeat(true_poses[-1:], pad, 0)])
    out = _compiled(engine, model, scenario, keep_beliefs, batch_size or True, n_dev)(keys, true_poses)
    if pad:
        out = jax.tree.map(lambda a: a[:e], out)
    return _to_episode(out)


def narrative_stats(ep: Episode) -> dict:
    """Shares over a batch of episodes (the paper's narrative: 2-3 attempts, then stable)."""
    n = np.asarray(ep.n_attempts)
    return {
        "episodes": int(n.size),
        "share_1": float(np.mean(n == 1)),
        "share_2": float(np.mean(n == 2)),
        "share_3": float(np.mean(n == 3)),
        "share_2_or_3": float(np.mean((n == 2) | (n == 3))),
        "share_more": float(np.mean(n > 3)),
        "mean_attempts": float(np.mean(n)),
        "share_believed_stable": float(np.mean(np.asarray(ep.believed_stable))),
        "share_truly_stable": float(np.mean(np.asarray(ep.truly_stable))),
        "share_first_unstable": float(np.mean(~np.asarray(ep.true_outcome)[..., 0])),
    }
