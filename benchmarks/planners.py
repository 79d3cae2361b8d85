"""Planners and stop rules in the closed loop: ``.venv/bin/python -m benchmarks.planners``.

For each engine, true-pose setting (the paper's pose, poses drawn from the prior) and planner
(``planner.kind``) it runs the closed loop once, with **full trajectories**: the decision stop
with ``cost_fail = 1e9`` never lifts, so every attempt slot is made and each records ``P(S)`` of
its grasp and ``p_next`` (the decision stop's expected best ``P(S)`` after one more touch).  The
loop's attempt keys are ``fold_in(key, t)``, so attempt ``t`` is the same whatever the stop rule:
the threshold rule at any ``tau`` (first ``t`` with ``P(S)_t > tau``, else the cap) and the
decision rule at any costs are read off these trajectories exactly, which gives the paper
planner's threshold frontier at no extra cost.  Ground truth is the loop's simulated lift at the
true pose, drawn from the scenario's declared outcome model (``stability.outcome``; the event each
stated ``P(S)`` predicts) whatever ``tau`` is, so a stricter stop does not also move the goalposts.
Each row also gives the mean stated ``P(S)`` at the stop beside the share truly stable.

``--check`` also runs the threshold-0.5 and the default decision loops directly and asserts that
they equal the read-off.
Writes ``benchmarks/planners.json`` (resumable: finished cells are skipped) and
``benchmarks/planners.md``; ``--figure`` writes ``docs/planning.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from probgrasp.jaxconfig import configure  # noqa: E402

configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from probgrasp import sim  # noqa: E402
from probgrasp.inference.engines import make_engine  # noqa: E402
from probgrasp.inference.loop import run_episodes  # noqa: E402
from probgrasp.inference.planning import decision_stop, expected_next_stability, plan_grasp  # noqa: E402
from probgrasp.inference.studies.scale_study import episode_inputs  # noqa: E402
from probgrasp.models import load_scenario  # noqa: E402
from probgrasp.models.registry import get_model  # noqa: E402

HERE = Path(__file__).resolve().parent
OUT_JSON = HERE / "planners.json"
OUT_MD = HERE / "planners.md"
FIGURE = HERE.parent / "docs" / "planning.png"
THRESHOLDS = (0.5, 0.6, 0.7, 0.8)
COST_ATTEMPT = (0.02, 0.05, 0.1)  # decision stop, reward = cost_fail = 1
NEVER = {"stability.stop": "decision", "stability.cost_fail": 1e9}


def _se(p, n):
    return math.sqrt(max(p * (1 - p), 0.0) / max(n, 1))


def _row(n_att, declared, truly, p_stop, x_only=None):
    e = n_att.size
    fs = float(np.mean(declared & ~truly))
    ts = float(np.mean(truly))
    extra = {}
    if x_only is not None:  # false successes that a known x0 would have saved
        xs = x_only[np.arange(e), n_att - 1] & declared & ~truly
        extra = {"share_false_success_x0_only": float(np.mean(xs))}
    return {**extra, "episodes": int(e), "mean_attempts": float(np.mean(n_att)),
            "se_attempts": float(np.std(n_att, ddof=1) / math.sqrt(e)) if e > 1 else float("nan"),
            "share_truly_stable": ts, "se_truly_stable": _se(ts, e),
            "mean_p_stable": float(np.mean(p_stop)),
            "share_false_success": fs, "se_false_success": _se(fs, e),
            "share_declared": float(np.mean(declared))}


def read_off(hit, truth, p, cap):
    """A stop rule's first firing ``hit (E, A)`` on full trajectories: ``(n, declared, truly,
    P(S) at the stop)``."""
    declared = hit.any(-1)
    n = np.where(declared, hit.argmax(-1) + 1, cap)
    idx = np.arange(n.size), n - 1
    return n, declared, truth[idx], p[idx]


def _x0_only(sc, grasps, poses):
    """``(E, A)``: the grasp lies outside the tolerance ellipsoid, but would lie inside with its
    x offset (along the object's long side, which long-side touches cannot observe) zeroed."""
    rel = np.asarray(sim.relative_pose(jnp.asarray(grasps), jnp.asarray(poses)[:, None, :]))
    w = sc.stability.widths
    no_x = rel.copy()
    no_x[..., 0] = 0.0
    return ~np.asarray(sim.inside_tolerance(rel, w)) & np.asarray(sim.inside_tolerance(no_x, w))


def _episodes(engine_name, sc, keys, poses, chunk):
    model = get_model(sc.model)
    engine = make_engine(engine_name, model, sc)
    out = {"n": [], "stable": [], "truly": [], "p": [], "p_next": [], "truth": [], "grasp": []}
    for s in range(0, keys.shape[0], chunk):
        ep = run_episodes(keys[s:s + chunk], engine, model, sc, poses[s:s + chunk])
        out["n"].append(np.asarray(ep.n_attempts))
        out["stable"].append(np.asarray(ep.believed_stable))
        out["truly"].append(np.asarray(ep.truly_stable))
        out["p"].append(np.asarray(ep.p_stable))
        out["p_next"].append(np.asarray(ep.p_next))
        out["truth"].append(np.asarray(ep.true_outcome))
        out["grasp"].append(np.asarray(ep.grasp))
    return {k: np.concatenate(v) for k, v in out.items()}


def run_cell(engine_name, base, planner, pose, episodes, seed, chunk, check=False):
    model = get_model(base.model)
    sc = base.replace(**{"planner.kind": planner})
    keys, poses = episode_inputs(model, sc, episodes, pose, seed)  # closed_loop_study's episodes
    t0 = time.perf_counter()
    full = _episodes(engine_name, sc.replace(**NEVER), keys, poses, chunk)
    t_full = time.perf_counter() - t0
    truth, cap = full["truth"], sc.loop.max_attempts
    x_only = _x0_only(sc, full["grasp"], poses)
    rows = {}
    for tau in THRESHOLDS:
        rows[f"threshold {tau}"] = _row(*read_off(full["p"] > tau, truth, full["p"], cap), x_only)
    for ca in COST_ATTEMPT:
        dec = sc.replace(**{"stability.cost_attempt": ca})
        hit = decision_stop(dec, full["p"], full["p_next"])
        rows[f"decision c={ca}"] = _row(*read_off(hit, truth, full["p"], cap), x_only)
    out = {"outcome": sc.stability.outcome, "engine": engine_name, "planner": planner, "pose": pose,
           "episodes": episodes,
           "seed": seed, "rows": rows, "wall_s": t_full, "attempts_run": int(episodes * cap)}
    if check:
        for name, changes, hit in [
            ("threshold", {}, full["p"] > 0.5),
            ("decision", {"stability.stop": "decision"}, decision_stop(sc, full["p"], full["p_next"])),
        ]:
            direct = _episodes(engine_name, sc.replace(**changes), keys, poses, chunk)
            n, d, tr, _ = read_off(hit, truth, full["p"], cap)
            assert np.array_equal(direct["n"], n), (name, direct["n"], n)
            assert np.array_equal(direct["stable"], d) and np.array_equal(direct["truly"], tr), name
        out["checked"] = True
    return out


def planning_cost(base, engine_name="pf-paper", reps=60):
    """Wall time of one planner call (jitted, compiled) on the belief after the paper's first
    grasp at the paper's true pose, per planner and for the decision stop's ``p_next``; calls
    interleaved with the same keys; ratios of the means to the paper planner's."""
    model = get_model(base.model)
    engine = make_engine(engine_name, model, base)
    from probgrasp.inference.belief import flat_particles
    from probgrasp.models.observations import Observations

    key = jax.random.PRNGKey(0)
    state = engine.init(key)
    g = jnp.zeros(3)
    d, t = sim.sense(key, base.shape, base.gripper_model, g, jnp.asarray(base.object.true_pose),
                     base.sensor.noise_sd, base.sensor.contact_error)
    obs = Observations.empty(base.loop.max_attempts).append(g, d, t, check=False)
    state, _ = engine.update(key, state, obs)
    parts, lw = flat_particles(engine.belief(state))
    fns = {}
    for kind in ("paper", "info-gain", "lookahead"):
        sc = base.replace(**{"planner.kind": kind})
        fns[kind] = jax.jit(lambda k, p, w, sc=sc: plan_grasp(k, model, sc, p, w))
    sc = base.replace(**{"stability.stop": "decision"})
    fns["decision stop (p_next)"] = jax.jit(
        lambda k, p, w: expected_next_stability(k, model, sc, p, w, g))
    for f in fns.values():
        jax.block_until_ready(f(key, parts, lw))
    ts = {k: [] for k in fns}
    for i in range(reps):  # interleaved, same keys: every planner sees the same machine load
        for k, f in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(jax.random.PRNGKey(i), parts, lw))
            ts[k].append(time.perf_counter() - t0)
    ref = float(np.mean(ts["paper"]))
    return {k: {"mean_s": float(np.mean(v)), "median_s": float(np.median(v)),
                "ratio_to_paper": float(np.mean(v)) / ref, "calls": reps} for k, v in ts.items()}


def _cells(results: dict) -> list[dict]:
    """One cell per (engine, pose, planner): the one with the most episodes."""
    best = {}
    for k, r in results.items():
        if k == "planning_cost":
            continue
        c = (r["outcome"], r["engine"], r["pose"], r["planner"])
        if c not in best or r["episodes"] > best[c]["episodes"]:
            best[c] = r
    return [best[c] for c in sorted(best)]


def table(results: dict) -> str:
    head = ["outcome", "engine", "true pose", "planner", "stop", "episodes", "mean attempts",
            "mean stated P(S)", "truly stable", "declared stable but not"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in _cells(results):
        for stop, v in r["rows"].items():
            lines.append("| " + " | ".join([
                r["outcome"], r["engine"], r["pose"], r["planner"], stop, str(v["episodes"]),
                f"{v['mean_attempts']:.2f} ± {v['se_attempts']:.2f}", f"{v['mean_p_stable']:.3f}",
                f"{v['share_truly_stable']:.1%} ± {v['se_truly_stable']:.1%}",
                f"{v['share_false_success']:.1%} ± {v['se_false_success']:.1%}"]) + " |")
    pc = results.get("planning_cost")
    if pc:
        lines += ["", "| planner | ms per call (mean) | median | ratio to paper (mean) |",
                  "|---|---|---|---|"]
        lines += [f"| {k} | {v['mean_s'] * 1e3:.1f} | {v['median_s'] * 1e3:.1f} | {v['ratio_to_paper']:.2f} |"
                  for k, v in pc.items()]
    return "\n".join(lines)


def figure(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = _cells(results)
    combos = sorted({(r["outcome"], r["engine"], r["pose"]) for r in cells})  # a panel per outcome model
    fig, axes = plt.subplots(1, len(combos), figsize=(4.2 * len(combos), 3.4), squeeze=False)
    marks = {"paper": "o", "info-gain": "s", "lookahead": "^"}
    colours = {"paper": "C0", "info-gain": "C2", "lookahead": "C3"}
    for ax, (outcome, eng, pose) in zip(axes[0], combos, strict=True):
        for r in (r for r in cells if (r["outcome"], r["engine"], r["pose"]) == (outcome, eng, pose)):
            th = [r["rows"][f"threshold {t}"] for t in THRESHOLDS]
            ax.errorbar([v["mean_attempts"] for v in th], [v["share_false_success"] for v in th],
                        yerr=[v["se_false_success"] for v in th], marker=marks[r["planner"]],
                        color=colours[r["planner"]], label=f"{r['planner']}, threshold", capsize=2, lw=1)
            for t, v in zip(THRESHOLDS, th, strict=True):
                ax.annotate(f"{t}", (v["mean_attempts"], v["share_false_success"]), fontsize=6,
                            xytext=(2, 2), textcoords="offset points")
            d = [r["rows"][f"decision c={c}"] for c in COST_ATTEMPT]
            ax.errorbar([v["mean_attempts"] for v in d], [v["share_false_success"] for v in d],
                        yerr=[v["se_false_success"] for v in d], marker=marks[r["planner"]],
                        color=colours[r["planner"]], mfc="none", ls=":", capsize=2, lw=1,
                        label=f"{r['planner']}, decision")
        ref = [r for r in cells if (r["outcome"], r["engine"], r["pose"], r["planner"])
               == (outcome, eng, pose, "paper")]
        if ref:  # the must-show target: half the paper planner's share at threshold 0.5
            v = ref[0]["rows"]["threshold 0.5"]
            ax.axhline(v["share_false_success"] / 2, color="grey", ls="--", lw=0.8)
            ax.axvline(v["mean_attempts"], color="grey", ls="--", lw=0.8)
        n = sorted({r["episodes"] for r in cells
                    if (r["outcome"], r["engine"], r["pose"]) == (outcome, eng, pose)})
        ax.set_title(f"{outcome} outcome, {eng}, {pose} pose ({'/'.join(map(str, n))} episodes a point)",
                     fontsize=9)
        ax.set_xlabel("mean attempts")
        ax.set_ylabel("declared stable but not")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=64)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks.planners", description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--engines", default="pf-paper,smc")
    p.add_argument("--poses", default="prior,paper")
    p.add_argument("--planners", default="paper,info-gain,lookahead")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenario", default="paper", help="shipped scenario (its outcome model is the truth)")
    p.add_argument("--chunk", type=int, default=250)
    p.add_argument("--check", action="store_true")
    p.add_argument("--fresh", action="store_true")
    p.add_argument("--cost", action="store_true", help="time one planner call per planner")
    p.add_argument("--figure", action="store_true")
    a = p.parse_args(argv)
    base = load_scenario(a.scenario)
    results = json.loads(OUT_JSON.read_text()) if OUT_JSON.exists() and not a.fresh else {}
    if a.cost:
        results["planning_cost"] = planning_cost(base)
        OUT_JSON.write_text(json.dumps(results, indent=1))
    for engine in [e for e in a.engines.split(",") if e]:
        for pose in a.poses.split(","):
            for planner in a.planners.split(","):
                key = f"{base.stability.outcome}/{engine}/{pose}/{planner}/{a.episodes}/{a.seed}"
                if key in results:
                    print(f"{key}: done, skipped")
                    continue
                r = run_cell(engine, base, planner, pose, a.episodes, a.seed, min(a.chunk, a.episodes),
                             check=a.check)
                results[key] = r
                OUT_JSON.write_text(json.dumps(results, indent=1))
                OUT_MD.write_text(table(results) + "\n")
                print(f"{key}: {r['wall_s']:.0f} s", flush=True)
    OUT_MD.write_text(table(results) + "\n")
    if a.figure:
        figure(results, FIGURE)
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
