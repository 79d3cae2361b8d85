"""``summary.json``: the machine-readable record of a run, built in one place.

:func:`build_summary` is the one builder; the workflows (``demo``, ``compare``, ``infer``, grasp
sessions) compute their attempt records and kind-specific fields and hand them to it.  The
fields are documented in ``docs/run-directory.md`` and checked by the JSON Schema
``docs/run-directory.schema.json`` (the tests validate every command's output against it).
"""

from __future__ import annotations

from typing import Any, NotRequired, TypedDict

__all__ = ["Summary", "AttemptRecord", "FinalBelief", "SummaryError", "SUMMARY_KINDS", "build_summary",
           "recorded_summary"]

# the kinds of run that write a summary.json (calibrate, compare-models and sweep write their
# own record instead: rundir.KINDS)
SUMMARY_KINDS = ("demo", "compare", "infer", "session")


class FinalBelief(TypedDict):
    """Mean and sd per latent site of the belief after the last attempt."""

    mean: dict[str, float | None]
    sd: dict[str, float | None]


class AttemptRecord(TypedDict, total=False):
    """One attempt: the grasp, its readings, the belief after it and the engine's diagnostics
    (``docs/run-directory.md`` lists every field)."""

    attempt: int
    grasp: list[float]
    distance: list[float]
    touched: list[bool]
    planned_p_stable: float | None
    belief_mean: dict[str, float | None]
    belief_sd: dict[str, float | None]
    mass_theta0_positive: float | None
    p_stable: float | None
    ess: float | None
    collapsed: bool
    true_outcome: bool  # simulated runs (demo, compare)
    observed_stable: int | None  # measurements from outside: the lift outcome observed, when lifted
    planned: bool
    log_evidence: float | None
    believed_stable: bool


class Summary(TypedDict):
    """The fields every ``summary.json`` has, then those of one kind."""

    kind: str
    scenario_name: str
    model: str
    engine: str
    seed: int
    versions: dict[str, str]
    sites: list[str]
    n_attempts: int
    max_attempts: int
    believed_stable: bool  # the belief's stop-rule verdict on the last attempt (never an observation)
    attempts: list[AttemptRecord]
    final_belief: FinalBelief | None
    # demo, compare (simulated ground truth)
    true_pose: NotRequired[list[float]]
    truly_stable: NotRequired[bool]
    # demo
    planner: NotRequired[str]
    stop_rule: NotRequired[str]
    final_pose_error: NotRequired[list[float]]
    # compare
    note: NotRequired[str]
    # infer, session (measurements from outside)
    has_evidence: NotRequired[bool]
    threshold: NotRequired[float]
    observations_file: NotRequired[str | None]
    log_evidence: NotRequired[float | None]
    # session
    status: NotRequired[dict[str, Any]]
    pending_plan: NotRequired[dict[str, Any] | None]


_RECORDED = ("has_evidence", "threshold", "observations_file", "log_evidence")
_KIND_FIELDS = {
    "demo": ("true_pose", "truly_stable", "planner", "stop_rule", "final_pose_error"),
    "compare": ("true_pose", "truly_stable", "note"),
    "infer": _RECORDED,
    "session": (*_RECORDED, "status", "pending_plan"),
}


# engine kinds (inference/contract.py KINDS) whose beliefs have a sampling ESS: a weighted set's
# Kish ESS of its weights; an exact engine's draws and MCMC draws have none (``ess`` is null)
_ESS_KINDS = ("weighted",)


class SummaryError(ValueError):
    """A summary is built with an unknown kind or without a field its kind needs."""


def build_summary(kind: str, scenario, *, engine: str, seed: int, sites, attempts: list[AttemptRecord],
                  believed_stable: bool, versions: dict | None, engine_kind: str | None = None,
                  **fields) -> Summary:
    """The ``summary.json`` of a run of ``kind`` (one of :data:`SUMMARY_KINDS`).

    ``fields``: exactly the kind's own fields (``_KIND_FIELDS``); ``final_belief`` is the last
    attempt's belief (None without attempts).  ``engine_kind``: the engine contract's ``kind``
    where known; an attempt's ``ess`` is null for an engine without a sampling ESS (exact, MCMC).
    Raises :class:`SummaryError` naming a missing or unexpected field.
    """
    if kind not in _KIND_FIELDS:
        raise SummaryError(f"kind: expected one of {', '.join(SUMMARY_KINDS)}, got {kind!r}")
    want = set(_KIND_FIELDS[kind])
    if want - set(fields):
        raise SummaryError(f"{kind} summary: missing {', '.join(sorted(want - set(fields)))}")
    if set(fields) - want:
        raise SummaryError(f"{kind} summary: unexpected {', '.join(sorted(set(fields) - want))}")
    if engine_kind is not None and engine_kind not in _ESS_KINDS:
        attempts = [{**a, "ess": None} for a in attempts]
    last = attempts[-1] if attempts else None
    out: Summary = {
        "kind": kind,
        "scenario_name": scenario.name,
        "model": scenario.model,
        "engine": engine,
        "seed": int(seed),
        "versions": dict(versions or {}),
        "sites": list(sites),
        "n_attempts": len(attempts),
        "max_attempts": scenario.loop.max_attempts,
        "believed_stable": bool(believed_stable),
        "attempts": attempts,
        "final_belief": ({"mean": dict(last["belief_mean"]), "sd": dict(last["belief_sd"])}
                         if last is not None else None),
    }
    out.update(fields)
    return out


def recorded_summary(kind: str, engine, scenario, seed, sites, attempts, *, versions=None,
                     observations_file=None, **session_fields) -> Summary:
    """The ``summary.json`` of measurements from outside (``infer``, ``session``): no ground truth.

    ``believed_stable``: the stop rule's verdict on the last attempt (recorded by
    :func:`probgrasp.inference.session.infer_recording` and the session for every attempt).
    """
    last = attempts[-1] if attempts else None
    believed = bool(last is not None and last["believed_stable"])
    return build_summary(kind, scenario, engine=engine.name, seed=seed, sites=sites, attempts=attempts,
                         believed_stable=believed, versions=versions, engine_kind=engine.kind,
                         has_evidence=bool(engine.has_evidence),
                         threshold=scenario.stability.threshold,
                         observations_file=None if observations_file is None else str(observations_file),
                         log_evidence=last["log_evidence"] if last else None, **session_fields)
