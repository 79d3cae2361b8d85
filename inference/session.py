"""Measurements from outside, one attempt at a time: the pure plan / observe step.

The paper's loop (Fig. 2) with the gripper outside the package: the planner proposes a grasp,
a real robot executes it and reports the finger readings, the belief is updated on them, and
the loop stops when the grasp just made is believed stable.  This module holds the steps only,
with no files: :func:`infer_recording` runs every attempt of a recording in order
(``probgrasp infer``); :func:`plan_attempt` and :func:`observe_attempt` are one step of a grasp
session, whose persistence (the session directory) is :mod:`probgrasp.session`.

Keys follow the closed loop (:func:`probgrasp.inference.loop.attempt_step`): from the seed's key
``k_init, k_loop = split(key)``, the prior is ``engine.init(k_init)`` and attempt ``t`` plans with
the first half of ``split(fold_in(k_loop, t))[0]`` and updates with ``split(fold_in(k_loop, t))[1]``,
so a session fed the simulator's readings plans the same grasps as ``find_stable_grasp``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from probgrasp.inference.belief import belief_summary, flat_particles
from probgrasp.inference.contract import check_belief, check_info, info_to_json
from probgrasp.inference.errors import SessionError
from probgrasp.inference.planner import expected_stability
from probgrasp.inference.planning import plan_grasp, stop_rule
from probgrasp.models import latent_sites
from probgrasp.models.observations import Observations, check_measurement
from probgrasp.models.physics import MeasurementError, check_observations, check_reading, stroke

__all__ = [
    "infer_recording", "RecordedRun", "attempt_keys", "session_keys", "built_engine",
    "belief_record", "plan_attempt", "observe_attempt",
]


# --- keys and the per-attempt step ------------------------------------------------------------


def session_keys(seed: int):
    """``(k_init, k_loop)`` of a run with ``seed`` (as the closed loop splits its key)."""
    return tuple(jax.random.split(jax.random.key(int(seed))))


def attempt_keys(k_loop, t: int):
    """``(k_plan, k_update)`` of attempt slot ``t`` (0-based), as :func:`loop.attempt_step`."""
    k_plan, k_upd = jax.random.split(jax.random.fold_in(k_loop, int(t)))
    return k_plan, k_upd


@functools.lru_cache(maxsize=16)
def built_engine(name: str, model, scenario):
    """One engine object per (name, model, scenario) in a process, so sessions of the same
    scenario share its compiled functions (engines hold configuration only, no state)."""
    from probgrasp.inference.engines import make_engine

    return make_engine(name, model, scenario)


@functools.lru_cache(maxsize=16)
def _updater(engine):
    """``engine.update`` compiled once per engine object (jittable engines); the data are
    arguments, so a new reading never recompiles."""
    return jax.jit(engine.update) if engine.jittable else engine.update


@functools.lru_cache(maxsize=16)
def _assessor(model, scenario):
    def assess(belief, grasp):
        parts, lw = flat_particles(belief)
        return expected_stability(model, scenario, parts, lw, grasp), belief_summary(belief)

    return jax.jit(assess)


def _believed_stable(model, scenario, belief, k_upd, p_stable, grasp) -> bool:
    """The scenario's stop rule (:func:`probgrasp.inference.planning.stop_rule`) on the grasp just
    made under the belief after it, with the attempt's update key (as the loop): the belief's
    verdict (an observed lift outcome overrides it: :func:`~probgrasp.inference.planning.lift_decision`)."""
    parts, lw = flat_particles(belief)
    stop, _ = _stop_rule(k_upd, model, scenario, parts, lw, jnp.asarray(p_stable, jnp.float32),
                         jnp.asarray(grasp, jnp.float32))
    return bool(stop)


_stop_rule = jax.jit(stop_rule, static_argnums=(1, 2))


@functools.lru_cache(maxsize=16)
def _planner(model, scenario):
    def plan(key, belief):
        parts, lw = flat_particles(belief)
        return plan_grasp(key, model, scenario, parts, lw)  # planner.kind (inference/planning.py)

    return jax.jit(plan)


def belief_record(engine, model, scenario, belief, grasp) -> dict:
    """Belief summary after an update and ``P(S|G, belief)`` of ``grasp`` (plain Python)."""
    sites = latent_sites(model, scenario)
    p, summ = _assessor(model, scenario)(belief, jnp.asarray(grasp, jnp.zeros(()).dtype))
    summ = jax.device_get(summ)
    rec = {
        "belief_mean": {s: float(summ["mean"][s]) for s in sites},
        "belief_sd": {s: float(summ["sd"][s]) for s in sites},
        "mass_theta0_positive": (float(summ["mass_theta0_positive"])
                                 if "mass_theta0_positive" in summ else None),
        "p_stable": float(p),
        "ess": float(summ["ess"]),
        "log_evidence": float(np.mean(np.asarray(belief.log_evidence))) if engine.has_evidence else None,
    }
    return rec


def _assimilate(engine, model, scenario, state, obs: Observations, t: int, k_upd):
    """Update ``state`` on attempt ``t`` of ``obs``; returns ``(state, info, belief, record)``
    (the record has the stop rule's verdict, ``believed_stable``)."""
    state, info = _updater(engine)(k_upd, state, obs.upto(t + 1))
    info = jax.device_get(info)
    belief = engine.belief(state)
    check_info(engine, info)  # an eager engine's update is first seen here (inference.contract)
    check_belief(engine, belief)
    if bool(np.any(np.asarray(belief.collapsed))) and not np.all(np.isfinite(np.asarray(belief.log_weights))):
        raise SessionError(f"attempt {t + 1}: the belief has no finite weights after the update")
    rec = belief_record(engine, model, scenario, belief, np.asarray(obs.grasp[t]))
    rec.update(info_to_json(info, records=engine.records))
    rec["collapsed"] = bool(np.any(np.asarray(belief.collapsed)))
    rec["believed_stable"] = _believed_stable(model, scenario, belief, k_upd, rec["p_stable"], obs.grasp[t])
    return state, info, belief, rec


def _attempt_row(obs: Observations, t: int) -> dict:
    def as_given(v) -> float:  # the shortest decimal of the float32: 0.948, not 0.9480000138282776
        return float(np.format_float_positional(np.float32(v), unique=True, trim="0"))

    o = jax.device_get(obs)
    return {
        "attempt": t + 1,
        "grasp": [as_given(v) for v in o.grasp[t]],
        "distance": [as_given(v) for v in o.distance[t]],
        "touched": [bool(v) for v in o.touched[t]],
        "observed_stable": int(o.outcome[t]) if bool(o.outcome_mask[t]) else None,
    }


# --- a recorded sequence ---------------------------------------------------------------------


class RecordedRun:
    """The beliefs after each attempt of a recording: ``beliefs[0]`` is the prior; ``infos[t-1]``
    the diagnostics of the update that made belief ``t``; ``attempts`` the per-attempt records
    (readings, belief summary, P(S), diagnostics) of ``summary.json``."""

    def __init__(self, engine, model, scenario, obs, seed, beliefs, infos, attempts, plans=None):
        self.engine, self.model, self.scenario, self.obs, self.seed = engine, model, scenario, obs, seed
        self.beliefs, self.infos, self.attempts = beliefs, infos, attempts
        self.plans = plans or [None] * len(beliefs)

    @property
    def final_belief(self):
        return self.beliefs[-1]


def infer_recording(recording, engine, model, scenario, *, seed: int, progress=None) -> RecordedRun:
    """Run ``engine`` over every attempt of ``recording`` in order (the belief after each).

    ``recording``: a :class:`probgrasp.models.Recording` (or an :class:`Observations` buffer).
    Observed ``stable`` outcomes condition the belief through the model's stability term.  A
    reading the scenario's gripper cannot make is refused first (:mod:`probgrasp.models.physics`).
    ``progress(done, total)`` is called after each attempt.
    """
    if isinstance(recording, Observations):
        check_observations(recording, stroke(scenario))
    else:
        recording.check_physics(scenario)  # FILE:LINE: column: what (its warnings are the CLI's)
    obs = recording if isinstance(recording, Observations) else recording.observations()
    n = int(obs.count)
    if n < 1:
        raise MeasurementError("observations: no attempts to assimilate")
    k_init, k_loop = session_keys(seed)
    state = engine.init(k_init)
    beliefs, infos, attempts = [engine.belief(state)], [], []
    for t in range(n):
        _, k_upd = attempt_keys(k_loop, t)
        state, info, belief, rec = _assimilate(engine, model, scenario, state, obs, t, k_upd)
        beliefs.append(belief)
        infos.append(info)
        attempts.append({**_attempt_row(obs, t), "planned": False, "planned_p_stable": None, **rec})
        if progress:
            progress(t + 1, n)
    return RecordedRun(engine, model, scenario, obs, seed, beliefs, infos, attempts)


# --- one step of a grasp session ----------------------------------------------------------------


def plan_attempt(model, scenario, belief, k_loop, t: int) -> dict:
    """Alg. 2 on ``belief`` for attempt slot ``t`` (0-based) with the loop's keys: ``{"attempt",
    "grasp", "p_stable", "stop", "reason", "iterations"}`` (plain Python)."""
    k_plan, _ = attempt_keys(k_loop, t)
    k_planner = jax.random.split(k_plan)[0]  # the loop's split: (planner, sensing)
    res = jax.device_get(_planner(model, scenario)(k_planner, belief))
    return {"attempt": t + 1, "grasp": [float(v) for v in res.grasp], "p_stable": float(res.p_stable),
            "stop": False, "reason": None, "iterations": int(res.iterations)}


def observe_attempt(engine, model, scenario, state, obs: Observations, k_loop, grasp, d1, d2, *,
                    touched1=True, touched2=True, stable=None, planned_p=None):
    """Update ``state`` on the readings of ``grasp`` as the next attempt of ``obs``.

    Returns ``(state, obs, info, row)``: the updated state and observations, the update's
    diagnostics and the attempt's record (readings, belief mean/sd, P(S) of the grasp,
    diagnostics; ``planned`` when ``planned_p`` is given).  Raises :class:`MeasurementError`
    for a malformed or impossible reading (:func:`probgrasp.models.physics.check_reading`) and
    :class:`SessionError` for a belief left with no finite weight.
    """
    t = int(obs.count)
    g, d, tch = check_measurement(grasp, [d1, d2], [touched1, touched2])
    check_reading(d, tch, stroke(scenario))
    if stable is not None and stable not in (0, 1, True, False):
        raise MeasurementError(f"stable: must be 0 or 1, got {stable!r}")
    obs = obs.append(g, d, tch, check=False)
    if stable is not None:
        obs = obs.with_outcome(t, float(stable))
    _, k_upd = attempt_keys(k_loop, t)
    state, info, _, rec = _assimilate(engine, model, scenario, state, obs, t, k_upd)
    row = {**_attempt_row(obs, t), "planned": planned_p is not None, "planned_p_stable": planned_p, **rec}
    return state, obs, info, row
