"""Planners and stop rules in the closed loop: ``.venv/bin/python -m benchmarks.planners``.

For each engine, true-pose setting (the paper's pose, poses drawn from the prior) and planner
(``planner.kind``) it runs the closed loop twice with the same episode keys and true poses:

* **full trajectories**: ``stability.threshold = 0.99`` (never reached: ``P(S)`` is capped near
  0.86 by the unobservable ``x0``), every attempt slot made.  The loop's attempt keys are
  ``fold_in(key, t)``, so attempt ``t`` is the same whatever the stop rule: the threshold rule at
  any ``tau`` is read off these trajectories exactly (first ``t`` with ``P(S)_t > tau``, else the
  cap), which gives the paper planner's threshold frontier at no extra cost.  Ground truth is
  always judged with the paper's tolerance (``threshold = 0.5``), recomputed from the grasps, so
  a stricter stop does not also move the goalposts;
* **decision stop**: ``stability.stop = "decision"`` at ``threshold = 0.5``, run directly.

``--check`` also runs the threshold-0.5 loop directly and asserts it equals the read-off.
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
from probgrasp.inference.planning import plan_grasp  # noqa: E402
from probgrasp.inference.studies.scale_study import _true_poses  # noqa: E402
from probgrasp.models import load_scenario  # noqa: E402
from probgrasp.models.registry import get_model  # noqa: E402

HERE = Path(__file__).resolve().parent
OUT_JSON = HERE / "planners.json"
OUT_MD = HERE / "planners.md"
FIGURE = HERE.parent / "docs" / "planning.png"
THRESHOLDS = (0.5, 0.6, 0.7, 0.8)
NEVER = 0.99


def _se(p, n):
    return math.sqrt(max(p * (1 - p), 0.0) / max(n, 1))


def _row(n_att, declared, truly):
    e = n_att.size
    fs = float(np.mean(declared & ~truly))
    ts = float(np.mean(truly))
    return {"episodes": int(e), "mean_attempts": float(np.mean(n_att)),
            "se_attempts": float(np.std(n_att, ddof=1) / math.sqrt(e)) if e > 1 else float("nan"),
            "share_truly_stable": ts, "se_truly_stable": _se(ts, e),
            "share_false_success": fs, "se_false_success": _se(fs, e),
            "share_declared": float(np.mean(declared))}


def read_off(p_stable, truth, tau, cap):
    """The threshold rule at ``tau`` on full trajectories: ``(n_attempts, declared, truly)``."""
    hit = p_stable > tau
    declared = hit.any(-1)
    n = np.where(declared, hit.argmax(-1) + 1, cap)
    truly = truth[np.arange(n.size), n - 1]
    return n, declared, truly


def _truth(sc, grasps, poses):
    tol = sim.stability_tolerance(sc.stability.widths, 0.5)
    return np.asarray(jax.vmap(lambda g, p: sim.grasp_outcome(sc.shape, sc.gripper_model, g, p, tol))(
        jnp.asarray(grasps), jnp.asarray(poses)[:, None, :]))


def _episodes(engine_name, sc, keys, poses, chunk):
    model = get_model(sc.model)
    engine = make_engine(engine_name, model, sc)
    out = {"n": [], "stable": [], "truly": [], "p": [], "grasp": []}
    for s in range(0, keys.shape[0], chunk):
        ep = run_episodes(keys[s:s + chunk], engine, model, sc, poses[s:s + chunk])
        out["n"].append(np.asarray(ep.n_attempts))
        out["stable"].append(np.asarray(ep.stable))
        out["truly"].append(np.asarray(ep.truly_stable))
        out["p"].append(np.asarray(ep.p_stable))
        out["grasp"].append(np.asarray(ep.grasp))
    return {k: np.concatenate(v) for k, v in out.items()}


def run_cell(engine_name, base, planner, pose, episodes, seed, chunk, check=False):
    model = get_model(base.model)
    sc = base.replace(**{"planner.kind": planner})
    k_pose, k_ep = jax.random.split(jax.random.PRNGKey(seed))
    poses = _true_poses(k_pose, model, sc, episodes, pose)
    keys = jax.random.split(k_ep, episodes)
    t0 = time.perf_counter()
    full = _episodes(engine_name, sc.replace(**{"stability.threshold": NEVER}), keys, poses, chunk)
    t_full = time.perf_counter() - t0
    truth = _truth(sc, full["grasp"], poses)
    cap = sc.loop.max_attempts
    rows = {}
    for tau in THRESHOLDS:
        rows[f"threshold {tau}"] = _row(*read_off(full["p"], truth, tau, cap))
    t0 = time.perf_counter()
    dec = _episodes(engine_name, sc.replace(**{"stability.stop": "decision"}), keys, poses, chunk)
    t_dec = time.perf_counter() - t0
    rows["decision"] = _row(dec["n"], dec["stable"], dec["truly"])
    out = {"engine": engine_name, "planner": planner, "pose": pose, "episodes": episodes,
           "seed": seed, "rows": rows, "wall_full_s": t_full, "wall_decision_s": t_dec,
           "cost_attempt": sc.stability.cost_attempt}
    if check:
        direct = _episodes(engine_name, sc, keys, poses, chunk)
        n, d, tr = read_off(full["p"], truth, 0.5, cap)
        assert np.array_equal(direct["n"], n) and np.array_equal(direct["stable"], d), "read-off"
        assert np.array_equal(direct["truly"], tr), "truth"
        out["checked"] = True
    return out


def planning_cost(base, engine_name="pf-paper", reps=20):
    """Wall time of one planner call (jitted, compiled) on the belief after the paper's first
    grasp at the paper's true pose, per planner; ratios to the paper planner."""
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
    out = {}
    for kind in ("paper", "info-gain", "lookahead"):
        sc = base.replace(**{"planner.kind": kind})
        f = jax.jit(lambda k, p, w, sc=sc: plan_grasp(k, model, sc, p, w))
        jax.block_until_ready(f(key, parts, lw))
        ts = []
        for i in range(reps):
            t0 = time.perf_counter()
            jax.block_until_ready(f(jax.random.PRNGKey(i), parts, lw))
            ts.append(time.perf_counter() - t0)
        out[kind] = float(np.median(ts))
    return {k: {"median_s": v, "ratio_to_paper": v / out["paper"]} for k, v in out.items()}


def table(results: dict) -> str:
    head = ["engine", "true pose", "planner", "stop", "episodes", "mean attempts",
            "truly stable", "declared stable but not"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key in sorted(results):
        if key == "planning_cost":
            continue
        r = results[key]
        for stop, v in r["rows"].items():
            lines.append("| " + " | ".join([
                r["engine"], r["pose"], r["planner"], stop, str(v["episodes"]),
                f"{v['mean_attempts']:.2f} ± {v['se_attempts']:.2f}",
                f"{v['share_truly_stable']:.1%} ± {v['se_truly_stable']:.1%}",
                f"{v['share_false_success']:.1%} ± {v['se_false_success']:.1%}"]) + " |")
    pc = results.get("planning_cost")
    if pc:
        lines += ["", "| planner | planning s per call (median) | ratio to paper |", "|---|---|---|"]
        lines += [f"| {k} | {v['median_s'] * 1e3:.1f} ms | {v['ratio_to_paper']:.2f} |"
                  for k, v in pc.items()]
    return "\n".join(lines)


def figure(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = [r for k, r in results.items() if k != "planning_cost"]
    combos = sorted({(r["engine"], r["pose"]) for r in cells})
    fig, axes = plt.subplots(1, len(combos), figsize=(4.2 * len(combos), 3.4), squeeze=False)
    marks = {"paper": "o", "info-gain": "s", "lookahead": "^"}
    for ax, (eng, pose) in zip(axes[0], combos, strict=True):
        for r in (r for r in cells if (r["engine"], r["pose"]) == (eng, pose)):
            th = [r["rows"][f"threshold {t}"] for t in THRESHOLDS]
            ax.errorbar([v["mean_attempts"] for v in th], [v["share_false_success"] for v in th],
                        yerr=[v["se_false_success"] for v in th], marker=marks[r["planner"]],
                        label=f"{r['planner']}, threshold", capsize=2, lw=1)
            for t, v in zip(THRESHOLDS, th, strict=True):
                ax.annotate(f"{t}", (v["mean_attempts"], v["share_false_success"]), fontsize=6,
                            xytext=(2, 2), textcoords="offset points")
            d = r["rows"]["decision"]
            ax.errorbar([d["mean_attempts"]], [d["share_false_success"]], yerr=[d["se_false_success"]],
                        marker=marks[r["planner"]], mfc="none", ls="none", capsize=2,
                        label=f"{r['planner']}, decision")
        ax.set_title(f"{eng}, {pose} pose", fontsize=9)
        ax.set_xlabel("mean attempts")
        ax.set_ylabel("declared stable but not")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=80)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="benchmarks.planners", description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--engines", default="pf-paper,smc")
    p.add_argument("--poses", default="prior,paper")
    p.add_argument("--planners", default="paper,info-gain,lookahead")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk", type=int, default=250)
    p.add_argument("--check", action="store_true")
    p.add_argument("--fresh", action="store_true")
    p.add_argument("--cost", action="store_true", help="time one planner call per planner")
    p.add_argument("--figure", action="store_true")
    a = p.parse_args(argv)
    base = load_scenario("paper")
    results = json.loads(OUT_JSON.read_text()) if OUT_JSON.exists() and not a.fresh else {}
    if a.cost:
        results["planning_cost"] = planning_cost(base)
        OUT_JSON.write_text(json.dumps(results, indent=1))
    for engine in [e for e in a.engines.split(",") if e]:
        for pose in a.poses.split(","):
            for planner in a.planners.split(","):
                key = f"{engine}/{pose}/{planner}/{a.episodes}/{a.seed}"
                if key in results:
                    print(f"{key}: done, skipped")
                    continue
                r = run_cell(engine, base, planner, pose, a.episodes, a.seed, min(a.chunk, a.episodes),
                             check=a.check)
                results[key] = r
                OUT_JSON.write_text(json.dumps(results, indent=1))
                OUT_MD.write_text(table(results) + "\n")
                print(f"{key}: {r['wall_full_s']:.0f} + {r['wall_decision_s']:.0f} s", flush=True)
    OUT_MD.write_text(table(results) + "\n")
    if a.figure:
        figure(results, FIGURE)
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
