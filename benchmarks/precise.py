"""Precise sensors: engines against the grid, and the closed loop (``docs/precise.md``).

``.venv/bin/python -m benchmarks.precise [--recordings R] [--episodes E] [--part table|loop|both]``

Table: for each noise in :data:`NOISES` (the ``precise-sensor`` scenario with ``sensor.noise_sd``
replaced; 0.05 is the paper's, 0.002 the shipped ``precise-2e-3``) and each of ``R`` held-out
recordings (true pose drawn from the prior, an off-centre first grasp and a second grasp near the
truth turned by ~90 degrees, all from seeds :data:`RECORDING_SEED` + r, which no test uses),
every engine assimilates the two attempts at the scenario's N = 2,000 and is scored after each
against the grid (:func:`probgrasp.inference.grid.grid_posterior`, its flags shown): mean error
in reference sd per coordinate, sd ratio, mode mass (``theta0 > 0``) difference, log-evidence difference,
ESS/N, seconds per update (compile excluded: one warm-up update per engine and noise first)
and flags.  Loop: ``E`` closed-loop episodes per engine at noise 0.01 and 0.002 with true poses
drawn from the prior (seeds :data:`EPISODE_SEED` + e): attempts, share truly stable, share of
episodes with a flagged update.  Writes ``benchmarks/precise.json``; prints the markdown tables.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

from probgrasp.jaxconfig import configure  # noqa: E402

configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.timing import git_commit  # noqa: E402
from probgrasp.inference.belief import belief_summary  # noqa: E402
from probgrasp.inference.engines import make_engine  # noqa: E402
from probgrasp.inference.grid import grid_posterior  # noqa: E402
from probgrasp.inference.loop import find_stable_grasp, narrative_stats, run_episodes  # noqa: E402
from probgrasp.models import POSE_SITES, Observations, get_model, load_scenario  # noqa: E402
from probgrasp.reports.datatree import package_versions  # noqa: E402
from probgrasp.sim import sense  # noqa: E402

HERE = Path(__file__).resolve().parent
OUT_JSON = HERE / "precise.json"
NOISES = (0.05, 0.01, 0.002, 0.0005)
LOOP_NOISES = (0.01, 0.002)
TABLE_ENGINES = ("manifold", "smc", "pf-bayes", "nuts")
LOOP_ENGINES = ("manifold", "smc", "grid")
RECORDING_SEED = 7100  # held-out: no test uses seeds in 7100..7199
EPISODE_SEED = 8100


def scenario_at(noise):
    return load_scenario("precise-sensor").replace(**{"sensor.noise_sd": float(noise)})


def recording(sc, r):
    """True pose, two grasps and their readings of recording ``r`` (same pose/grasps at every noise)."""
    key = jax.random.key(RECORDING_SEED + r)
    k_pose, k_g1, k_g2, k_s1, k_s2 = jax.random.split(key, 5)
    mu, sd = jnp.asarray(sc.prior.mean), jnp.asarray(sc.prior.sigma_init)
    pose = mu + sd * jax.random.normal(k_pose, (3,))
    g1 = mu + jnp.asarray([0.15, 0.15, 4.0]) * jax.random.normal(k_g1, (3,))  # off-centre
    # near the truth, turned by ~90 degrees: closing along the long axis pins x0, so the
    # posterior is a compact blob the grid can resolve (a grasp parallel to the first leaves a
    # thin ridge along x0 that no lattice of MAX_POINTS cells resolves at noise 0.002)
    g2 = pose + jnp.asarray([0.0, 0.0, 90.0]) + jnp.asarray([0.1, 0.1, 5.0]) * jax.random.normal(k_g2, (3,))
    obs = Observations.empty(sc.loop.max_attempts)
    for g, k in ((g1, k_s1), (g2, k_s2)):
        d, t = sense(k, sc.shape, sc.gripper_model, g, pose, sc.sensor.noise_sd, sc.sensor.contact_error)
        obs = obs.append(g, d, t)
    return pose, obs


def score(engine, state, info, post, dt):
    b = belief_summary(engine.belief(state))
    n = int(np.prod(engine.belief(state).log_weights.shape))
    out = {
        "err_sd": {s: float((b["mean"][s] - post.mean[s]) / post.sd[s]) for s in POSE_SITES},
        "sd_ratio": {s: float(b["sd"][s] / post.sd[s]) for s in POSE_SITES},
        "mode_mass_diff": float(b["mass_theta0_positive"] - post.mass_theta0_positive),
        "log_z_diff": float(b["log_evidence"] - post.log_evidence) if engine.has_evidence else None,
        "ess_frac": (float(info.ess_before_resampling) / n
                     if "ess_before_resampling" in engine.records else None),
        "seconds": dt,
        "collapsed": bool(np.any(np.asarray(info.collapsed))),
        "converged": bool(np.all(np.asarray(info.converged))),
    }
    return out


def run_table(recordings, engines, noises):
    rows = []
    for noise in noises:
        sc = scenario_at(noise)
        model = get_model(sc.model)
        recs = [recording(sc, r) for r in range(recordings)]
        refs = []
        for _, obs in recs:
            refs.append([grid_posterior(model, sc, obs.upto(t + 1)) for t in range(2)])
        for name in engines:
            engine = make_engine(name, model, sc)
            # warm-up (compile) on recording 0
            st = engine.init(jax.random.key(1))
            jax.block_until_ready(engine.update(jax.random.key(2), st, recs[0][1].upto(1))[0])
            for r, (_, obs) in enumerate(recs):
                st = engine.init(jax.random.key(100 + r))
                for t in range(2):
                    t0 = time.perf_counter()
                    st, info = engine.update(jax.random.key(200 + 10 * r + t), st, obs.upto(t + 1))
                    jax.block_until_ready(jax.tree.leaves(st))
                    dt = time.perf_counter() - t0
                    post = refs[r][t]
                    row = {"noise": noise, "recording": r, "attempt": t + 1, "engine": name,
                           **score(engine, st, info, post, dt),
                           "grid": {"resolution_limited": post.resolution_limited,
                                    "pass_cap_reached": post.pass_cap_reached,
                                    "n_points": post.n_points}}
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    return rows


def run_loop(episodes, engines, noises):
    rows = []
    for noise in noises:
        sc = scenario_at(noise)
        model = get_model(sc.model)
        keys = jax.random.split(jax.random.key(EPISODE_SEED), episodes)
        mu, sd = np.asarray(sc.prior.mean), np.asarray(sc.prior.sigma_init)
        poses = mu + sd * np.asarray(jax.random.normal(jax.random.key(EPISODE_SEED + 1), (episodes, 3)))
        for name in engines:
            engine = make_engine(name, model, sc)
            t0 = time.perf_counter()
            if engine.jittable:
                ep = run_episodes(keys, engine, model, sc, jnp.asarray(poses, jnp.float32))
                flagged = np.any(np.asarray(ep.collapsed) & np.asarray(ep.made), -1) | np.any(
                    ~np.asarray(ep.info.converged) & np.asarray(ep.made), -1)
                stats = narrative_stats(ep)
            else:
                eps = [find_stable_grasp(keys[e], engine, model, sc, jnp.asarray(poses[e], jnp.float32),
                                         keep_beliefs=False) for e in range(episodes)]
                n = np.asarray([int(e.n_attempts) for e in eps])
                stats = {"episodes": episodes, "mean_attempts": float(n.mean()),
                         "share_truly_stable": float(np.mean([bool(e.truly_stable) for e in eps]))}
                flagged = np.asarray([bool(np.any(~np.asarray(e.info.converged) & np.asarray(e.made)))
                                      for e in eps])
            row = {"noise": noise, "engine": name, "episodes": episodes,
                   "mean_attempts": stats["mean_attempts"],
                   "share_truly_stable": stats["share_truly_stable"],
                   "share_flagged": float(np.mean(flagged)), "seconds": time.perf_counter() - t0}
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def _fmt(x, spec=".2f"):
    return "–" if x is None else format(x, spec)


def table_markdown(rows):
    """One line per noise x attempt x engine: worst over the recordings (means for time)."""
    out = ["| noise | attempt | engine | max abs err / sd (x0, y0, θ0) | sd ratio range | "
           "max abs mode-mass diff | log Z diff range | min ESS/N | s / update | flagged |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["noise"], r["attempt"], r["engine"]) for r in rows},
                  key=lambda k: (-k[0], k[1], TABLE_ENGINES.index(k[2]) if k[2] in TABLE_ENGINES else 9))
    for noise, att, eng in keys:
        rs = [r for r in rows if (r["noise"], r["attempt"], r["engine"]) == (noise, att, eng)]
        err = "(" + ", ".join(f"{max(abs(r['err_sd'][s]) for r in rs):.2f}" for s in POSE_SITES) + ")"
        ratios = [r["sd_ratio"][s] for r in rs for s in POSE_SITES]
        lz = [r["log_z_diff"] for r in rs if r["log_z_diff"] is not None]
        ess = [r["ess_frac"] for r in rs if r["ess_frac"] is not None]
        flag = sum(r["collapsed"] or not r["converged"] for r in rs)
        grid_flag = sum(r["grid"]["resolution_limited"] or r["grid"]["pass_cap_reached"] for r in rs)
        out.append(
            f"| {noise:g} | {att} | {eng} | {err} | {min(ratios):.2f}–{max(ratios):.2f} | "
            f"{max(abs(r['mode_mass_diff']) for r in rs):.3f} | "
            + (f"{min(lz):+.2f}…{max(lz):+.2f}" if lz else "–") + " | "
            + (f"{min(ess):.2f}" if ess else "–")
            + f" | {np.mean([r['seconds'] for r in rs]):.2f} | {flag}/{len(rs)}"
            + (f" (grid limited {grid_flag})" if grid_flag else "") + " |")
    return "\n".join(out)


def loop_markdown(rows):
    out = ["| noise | engine | episodes | mean attempts | truly stable | episodes flagged | wall s |",
           "|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['noise']:g} | {r['engine']} | {r['episodes']} | {r['mean_attempts']:.2f} | "
                   f"{r['share_truly_stable']:.2f} | {r['share_flagged']:.2f} | {r['seconds']:.0f} |")
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--recordings", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--part", choices=("table", "loop", "both"), default="both")
    ap.add_argument("--engines", default=None, help="comma list (default: the part's engines)")
    ap.add_argument("--noises", default=None, help="comma list of noise sd")
    ap.add_argument("--out", type=Path, default=OUT_JSON)
    a = ap.parse_args(argv)
    result = json.loads(a.out.read_text()) if a.out.exists() else {}
    machine = f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores"
    result.update({"machine": machine, "commit": git_commit(mark_dirty=True),
                   "versions": package_versions()})

    def pick(s, d):
        return tuple(s.split(",")) if s else d

    noises = tuple(float(x) for x in a.noises.split(",")) if a.noises else None
    # a run replaces the rows of the engines and noises it ran and keeps the others
    for part, engines, run, render, default_noises, count in (
            ("table", TABLE_ENGINES, run_table, table_markdown, NOISES, a.recordings),
            ("loop", LOOP_ENGINES, run_loop, loop_markdown, LOOP_NOISES, a.episodes)):
        if a.part not in (part, "both"):
            continue
        engines, ns = pick(a.engines, engines), noises or default_noises
        old = [r for r in result.get(part, {}).get("rows", [])
               if not (r["engine"] in engines and r["noise"] in ns)]
        rows = old + run(count, engines, ns)
        result[part] = {"recordings" if part == "table" else "episodes": count, "rows": rows}
        print(render(rows))
        a.out.write_text(json.dumps(result, indent=1))
    a.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
