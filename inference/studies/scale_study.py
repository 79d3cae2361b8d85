"""The closed grasp loop at scale: how many attempts, how often truly stable, how often it fails.

The paper reports one run and says the system "will usually make two or three grasps before
finding a stable grasp" (Sec. IV-2).  :func:`closed_loop_study` runs many episodes of the closed
loop (``inference.loop``; batched ``jit(vmap)`` for jittable engines) at the paper's true pose or
at true poses drawn from the prior, and summarises:

* the distribution of attempts until the loop stops on ``P(S) > threshold`` (``1..max_attempts``)
  and the episodes that never get there within the cap;
* the share of final grasps that are *truly* stable at the true pose (``sim.grasp_outcome``),
  and the share the loop declared stable but that were not (false successes);
* failures: episodes with a weight collapse, episodes that hit the attempt cap;
* mean and sd of the final pose error (belief mean - true pose, angle wrapped).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from numpyro import handlers

from probgrasp.inference.studies.common import resolve_engine
from probgrasp.inference.studies.reliability import final_p_stable, reliability, reliability_records
from probgrasp.models.grasp_model import POSE_SITES
from probgrasp.models.registry import get_model
from probgrasp.models.scenario import Scenario

__all__ = ["closed_loop_study", "run_episode_chunk", "episode_inputs", "true_poses", "EPISODE_FIELDS",
           "summarise_episodes", "episode_rows", "summarise_episode_rows", "PAPER_CLAIM"]

PAPER_CLAIM = "the system will thus usually make two or three grasps before finding a stable grasp"


#: The per-episode arrays a chunk of episodes returns (:func:`run_episode_chunk`).
EPISODE_FIELDS = ("n_attempts", "believed_stable", "truly_stable", "final_pose_error", "collapsed", "made",
                  "true_outcome", "p_stable")


def true_poses(rng_key, model, scenario, episodes, true_pose):
    """``(episodes, 3)`` true poses: ``"paper"`` (the scenario's), ``"prior"`` (one draw of
    ``model.object_prior`` per episode, from ``rng_key``) or a fixed ``(x, y, theta)``."""
    if true_pose == "paper":
        return jnp.broadcast_to(jnp.asarray(scenario.object.true_pose, jnp.float32), (episodes, 3))
    if true_pose == "prior":
        def one(k):
            tr = handlers.trace(handlers.seed(model.object_prior, k)).get_trace(scenario)
            return jnp.stack([tr[s]["value"] for s in POSE_SITES])

        return jax.vmap(one)(jax.random.split(rng_key, episodes))
    pose = np.asarray(true_pose, float)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"true_pose: expected 'paper', 'prior' or (x, y, theta); got {true_pose!r}")
    return jnp.broadcast_to(jnp.asarray(pose, jnp.float32), (episodes, 3))


def episode_inputs(model, scenario, episodes: int, true_pose, seed: int):
    """``(keys (episodes,), poses (episodes, 3))`` of a study at root ``seed``: episode ``i``
    always gets ``keys[i]`` and ``poses[i]``, so any slice of episodes computed apart (a sweep
    unit) gives the numbers it has in the whole study."""
    k_pose, k_ep = jax.random.split(jax.random.PRNGKey(seed))
    return jax.random.split(k_ep, episodes), true_poses(k_pose, model, scenario, episodes, true_pose)


def run_episode_chunk(engine, model, scenario, keys, poses, *, pad_to: int | None = None) -> dict:
    """Episodes ``keys[i]`` at true pose ``poses[i]``: the unit of the closed-loop study.

    A jittable engine runs them as one batched ``run_episodes`` call, padded (repeating the
    last episode) to ``pad_to`` episodes so that every chunk of a study has one shape and one
    compilation; the others run ``find_stable_grasp`` one episode at a time.  Returns
    :data:`EPISODE_FIELDS` as arrays with a leading episode axis (padding dropped).
    """
    from probgrasp.inference.loop import find_stable_grasp, run_episodes

    n = keys.shape[0]
    if engine.jittable:
        if pad_to is not None and n < pad_to:
            keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad_to - n, 0)])
            poses = jnp.concatenate([poses, jnp.repeat(poses[-1:], pad_to - n, 0)])
        ep = run_episodes(keys, engine, model, scenario, poses)
        return {f: np.asarray(getattr(ep, f))[:n] for f in EPISODE_FIELDS}
    eps = [find_stable_grasp(keys[i], engine, model, scenario, poses[i], keep_beliefs=False)
           for i in range(n)]
    return {f: np.stack([np.asarray(getattr(e, f)) for e in eps]) for f in EPISODE_FIELDS}


def closed_loop_study(engine_name, scenario: Scenario, *, episodes: int = 1000, true_pose="paper",
                      seed: int = 0, model=None, chunk_size: int = 250,
                      time_budget_s: float | None = None,
                      progress: Callable | None = None) -> dict:
    """Run ``episodes`` closed-loop episodes and summarise them (JSON-serialisable dict).

    Parameters
    ----------
    engine_name : str, Engine or callable ``(model, scenario) -> Engine``
    scenario : Scenario
    episodes : int
    true_pose : "paper", "prior" or (x, y, theta)
        ``paper``: every episode at ``scenario.object.true_pose``; ``prior``: one true pose per
        episode drawn from ``model.object_prior``.
    seed : int
        Root seed of the episode keys and of the prior poses.
    model : GraspModel or str, optional
        Default ``scenario.model``.
    chunk_size : int
        Episodes per ``jit(vmap)`` call (bounded memory; one compilation for all chunks).
    time_budget_s : float, optional
        Non-jittable engines (NUTS) only: stop starting new episodes after this many seconds;
        ``episodes_run`` says how many were run.
    progress : callable ``(done, total)``, optional
    """
    model = get_model(model or scenario.model) if not hasattr(model, "object_prior") else model
    if not (isinstance(episodes, int) and episodes >= 1):
        raise ValueError(f"episodes: must be an integer >= 1, got {episodes!r}")
    engine = resolve_engine(engine_name, model, scenario)
    keys, poses = episode_inputs(model, scenario, episodes, true_pose, seed)
    t0 = time.perf_counter()
    parts = []
    # a jittable engine runs chunks of one shape; the others one episode at a time, so that the
    # time budget is checked between episodes
    chunk = min(chunk_size, episodes) if engine.jittable else 1
    for start in range(0, episodes, chunk):
        if (not engine.jittable and time_budget_s is not None
                and time.perf_counter() - t0 > time_budget_s):
            break
        parts.append(run_episode_chunk(engine, model, scenario, keys[start:start + chunk],
                                       poses[start:start + chunk], pad_to=chunk))
        if progress is not None:
            progress(min(start + chunk, episodes), episodes)
    wall = time.perf_counter() - t0
    data = {f: np.concatenate([p[f] for p in parts]) for f in EPISODE_FIELDS}
    out = summarise_episodes(data, scenario)
    out.update({
        "engine": getattr(engine, "name", str(engine_name)), "scenario": scenario.name,
        "model": model.name, "true_pose": true_pose if isinstance(true_pose, str) else list(true_pose),
        "episodes_requested": episodes, "seed": seed, "wall_s": wall,
        "paper_claim": PAPER_CLAIM,
    })
    return out


def summarise_episodes(data: dict, scenario: Scenario) -> dict:
    """Summary figures of a batch of episodes (arrays with a leading episode axis)."""
    a = scenario.loop.max_attempts
    n = np.asarray(data["n_attempts"], int)
    stable = np.asarray(data["believed_stable"], bool)
    truly = np.asarray(data["truly_stable"], bool)
    err = np.asarray(data["final_pose_error"], float)
    made = np.asarray(data["made"], bool)
    collapsed = np.any(np.asarray(data["collapsed"], bool) & made, -1)
    e = n.size
    hist = {str(k): int(np.sum(stable & (n == k))) for k in range(1, a + 1)}
    first_unstable = ~np.asarray(data["true_outcome"], bool)[:, 0]
    share = (lambda m: float(np.mean(m))) if e else (lambda m: float("nan"))
    p_final = (np.asarray(data["final_p_stable"], float) if "final_p_stable" in data
               else final_p_stable(data["p_stable"], n))
    return {
        "episodes_run": int(e),
        "max_attempts": a,
        "attempts_histogram": hist,  # episodes that stopped stable after k attempts
        "never_stable": int(np.sum(~stable)),  # cap reached without P(S) > threshold
        "share_2_or_3": share(stable & ((n == 2) | (n == 3))),
        "share_1": share(stable & (n == 1)),
        "share_more_than_3": share(stable & (n > 3)),
        "mean_attempts": float(np.mean(n)) if e else float("nan"),
        "mean_attempts_if_stable": float(np.mean(n[stable])) if stable.any() else float("nan"),
        "share_declared_stable": share(stable),
        "share_truly_stable": share(truly),
        "share_false_success": share(stable & ~truly),  # declared stable, truly not
        "mean_p_stable_final": float(np.mean(p_final)) if e else float("nan"),  # stated P(S) at the end
        "reliability": reliability(p_final, truly),
        "share_first_grasp_unstable": share(first_unstable),
        "collapsed_episodes": int(np.sum(collapsed)),
        "cap_reached": int(np.sum(~stable & (n >= a))),
        "final_error_mean": np.mean(err, 0).tolist() if e else [float("nan")] * 3,
        "final_error_sd": np.std(err, 0).tolist() if e else [float("nan")] * 3,
        "final_error_abs_mean": np.mean(np.abs(err), 0).tolist() if e else [float("nan")] * 3,
    }


# --- a chunk's tidy rows and their merge (the sweep's closed-loop units) ---------------------


def episode_rows(data: dict, start: int = 0) -> list[dict]:
    """The tidy rows ``{"episode", "metric", "site", "value"}`` of a chunk of episodes
    (:func:`run_episode_chunk`'s arrays; its first episode is number ``start``); what
    :func:`summarise_episode_rows` needs, one row per episode and figure."""
    made = np.asarray(data["made"], bool)
    collapsed = np.any(np.asarray(data["collapsed"], bool) & made, -1)
    first = np.asarray(data["true_outcome"], bool).reshape(len(collapsed), -1)[:, 0]
    err = np.asarray(data["final_pose_error"], float)
    rows = []
    for i in range(len(collapsed)):
        e = start + i
        for f, v in (("n_attempts", data["n_attempts"][i]), ("believed_stable", data["believed_stable"][i]),
                     ("truly_stable", data["truly_stable"][i]), ("collapsed", collapsed[i]),
                     ("first_true_outcome", first[i]),
                     ("final_p_stable", final_p_stable(data["p_stable"], data["n_attempts"])[i])):
            rows.append({"episode": e, "metric": f, "site": None, "value": float(v)})
        for k, site in enumerate(POSE_SITES[: err.shape[-1]]):
            rows.append({"episode": e, "metric": "final_pose_error", "site": site,
                         "value": float(err[i, k])})
    return rows


def summarise_episode_rows(rows, scenario: Scenario) -> tuple[dict, list[dict]]:
    """:func:`episode_rows` of one study (chunks in any order), merged in episode order and
    summarised as :func:`closed_loop_study` summarises its episodes.

    Returns ``(summary dict, records)``: the summary (``reports.sweep.study_table`` row material) and tidy
    records ``{"metric", "site", "value"}``.
    """
    by = {}
    for r in rows:
        site = r["site"] if isinstance(r["site"], str) else None  # None comes back from Parquet as NaN
        by.setdefault((r["metric"], site), {})[int(r["episode"])] = r["value"]
    order = sorted(by[("n_attempts", None)])
    col = {k: np.asarray([v[e] for e in order]) for k, v in by.items()}
    err = np.stack([col[("final_pose_error", s)] for s in POSE_SITES if ("final_pose_error", s) in col], -1)
    data = {"n_attempts": col[("n_attempts", None)].astype(int),
            "believed_stable": col[("believed_stable", None)].astype(bool),
            "truly_stable": col[("truly_stable", None)].astype(bool),
            "final_pose_error": err,
            "collapsed": col[("collapsed", None)].astype(bool)[:, None],
            "made": np.ones((len(order), 1), bool),
            "true_outcome": col[("first_true_outcome", None)].astype(bool)[:, None],
            "final_p_stable": col[("final_p_stable", None)]}
    s = summarise_episodes(data, scenario)
    out = []
    for k, v in s.items():
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out.append({"metric": k, "site": None, "value": float(v)})
    for k, n in s["attempts_histogram"].items():
        out.append({"metric": f"stopped_after_{k}", "site": None, "value": float(n)})
    for name in ("final_error_mean", "final_error_sd", "final_error_abs_mean"):
        for site, v in zip(POSE_SITES, s[name], strict=False):
            out.append({"metric": name, "site": site, "value": float(v)})
    # the results table has no bin column: a reliability bin rides in ``site`` ("0.5-0.6", "overall")
    out += [{"metric": r["metric"], "site": r["bin"], "value": r["value"]}
            for r in reliability_records(s["reliability"])]
    return s, out
