"""The probgrasp benchmark suite: ``.venv/bin/python -m benchmarks.run [--quick] [--only NAME]``.

Prints a table and writes ``benchmarks/results.json`` (machine, versions, date, and every
figure as median and spread over repeats, compile time apart from run time).  Baselines are
measured in the same run: a vectorised NumPy implementation of the contact model and the
particle-filter update (``benchmarks.numpy_baseline``) and the ``particles`` library's
adaptive-tempering SMC on the same likelihood (``benchmarks.particles_worker``, in its own
environment).  A missed target is printed and marked MISSED, never hidden; an engine that is
not available yet is marked UNAVAILABLE.

Groups (``--only``, comma-separated): contact, pf, episode, engines, demo.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

# Device count (NUTS chains in parallel) before JAX starts; no persistent cache in the suite
# itself, so compile times are real XLA compilations (the demo figure measures the cache).
from probgrasp.jaxconfig import configure  # noqa: E402

configure(cache=False)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import numpy_baseline as nb  # noqa: E402
from benchmarks import particles_env  # noqa: E402
from benchmarks.timing import Figure, compile_and_time, fit_slope, git_commit, repeat, stats  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results.json"
GROUPS = ("contact", "pf", "episode", "engines", "demo")


# --- helpers ---------------------------------------------------------------------------------


def _fig(group, name, unit, samples=None, *, compile_s=None, target=None, note="", extra=None,
         status=None):
    f = Figure(group, name, unit, compile_s=compile_s, target=target, note=note, extra=extra or {})
    if samples is not None:
        for k, v in stats(samples).items():
            setattr(f, k, v)
    if status:
        f.status = status
        return f
    return f.judge()


def _ratio(group, name, value, target, *, measured: str, peer: str, note=""):
    """A figure that is a ratio against its peer measured in the same run (``extra`` keeps
    both sides for the peer table)."""
    return _fig(group, name, "x", [value], target=target, note=note or f"{measured} vs {peer}",
                extra={"measured": measured, "peer": peer, "ratio": True})


def _unavailable(group, name, unit, err, target=None):
    return Figure(group, name, unit, target=target, status="UNAVAILABLE", note=f"{type(err).__name__}: {err}")


def _scenario():
    from probgrasp.models import Scenario

    return Scenario()


def _observations(scenario, n_attempts):
    from probgrasp.models import Observations

    o = particles_env.paper_observation(scenario, n_attempts)
    return Observations.from_arrays(o["grasps"], o["distances"], o["touched"],
                                    capacity=scenario.loop.max_attempts), o


def _block(x):
    return jax.block_until_ready(x)


# --- 1. contact distances ------------------------------------------------------------------


def bench_contact(cfg) -> list[Figure]:
    from probgrasp.sim import contact

    sc = _scenario()
    shape, gripper = sc.shape, sc.gripper_model
    n = cfg.contact_n
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.normal(0, 0.3, n), rng.normal(-0.3, 0.3, n),
                             rng.normal(0, 6, n)]).astype(np.float32)
    grasp = np.asarray([0.05, -0.2, -5.0], np.float32)
    # What the likelihood consumes: one grasp against many object poses (particles).

    @jax.jit
    def f(grasp, poses):
        c = contact(shape, gripper, grasp, poses)
        return c.distance, c.touched

    g, p = jnp.asarray(grasp), jnp.asarray(poses)
    comp, times, _ = compile_and_time(f, (g, p), cfg.repeats, min_total_s=cfg.min_time)
    rates = [n / t for t in times]
    params = nb.params_from_scenario(sc)
    np_times = repeat(lambda: nb.contact(params, grasp, poses), 3, max_repeats=3)
    np_rates = [n / t for t in np_times]
    ratio = float(np.median(rates) / np.median(np_rates))
    return [
        _fig("contact", f"contact evals/s (JAX jit, float32, {n:.0e} poses)", "M/s",
             [r / 1e6 for r in rates], compile_s=comp),
        _fig("contact", "contact evals/s (NumPy baseline)", "M/s", [r / 1e6 for r in np_rates]),
        _ratio("contact", "contact distances: JAX / NumPy evaluations per second", ratio, (">=", 40.0),
               measured=f"{np.median(rates) / 1e6:.1f} M/s",
               peer=f"NumPy {np.median(np_rates) / 1e6:.2f} M/s"),
    ]


# --- 2. particle-filter update ---------------------------------------------------------------


def bench_pf(cfg) -> list[Figure]:
    try:
        from probgrasp.inference.particle_filter import PaperFilterEngine
        from probgrasp.models import get_model
    except ImportError as e:
        return [_unavailable("pf", "PF update", "ms", e)]
    sc = _scenario()
    model = get_model("paper")
    obs, o = _observations(sc, 1)
    params = nb.params_from_scenario(sc)
    # One Alg. 1 inner iteration (weigh + resample + jitter): filter.max_iterations = 1.
    sc1 = sc.replace(**{"filter.max_iterations": 1})
    figs, ns, meds = [], [], []
    for n in cfg.pf_ns:
        eng = PaperFilterEngine(model, sc1, n_particles=int(n))
        state = eng.init(jax.random.key(1))
        upd = jax.jit(eng.update)
        key = jax.random.key(2)
        comp, times, _ = compile_and_time(upd, (key, state, obs), cfg.repeats, min_total_s=cfg.min_time)
        ms = [t * 1e3 for t in times]
        figs.append(_fig("pf", f"PF update (1 iteration), N={n:.0e}", "ms", ms, compile_s=comp))
        ns.append(n)
        meds.append(np.median(times))
        rng = np.random.default_rng(0)
        parts = np.column_stack([rng.normal(0, s, n) for s in params.prior_sd]).astype(np.float32)
        np_times = repeat(lambda parts=parts, rng=rng: nb.pf_update(
            rng, params, parts, o["grasps"][0], o["distances"][0], o["touched"][0]),
            3 if n >= 1_000_000 else max(3, cfg.repeats // 2), min_total_s=cfg.min_time / 2, max_repeats=50)
        np_med = float(np.median(np_times))
        figs.append(_fig("pf", f"PF update NumPy baseline, N={n:.0e}", "ms", [t * 1e3 for t in np_times]))
        figs.append(_ratio("pf", f"PF update, N={n:.0e}: NumPy time / JAX time",
                           np_med / float(np.median(times)), (">=", 15.0) if n >= 100_000 else None,
                           measured=f"{np.median(times) * 1e3:.3g} ms",
                           peer=f"NumPy {np_med * 1e3:.3g} ms"))
    big = [(n, t) for n, t in zip(ns, meds, strict=True) if n >= 10_000]
    if len(big) >= 2:
        k = fit_slope(*zip(*big, strict=True))
        figs.append(_fig("pf", "PF update cost slope k (t ~ N^k, N >= 1e4)", "", [k], target=("<=", 1.15),
                         note="linear within noise: k <= 1.15"))
    # The paper-mode update as the loop runs it: iterate until converged (<= 20 iterations).
    n = sc.filter.n_particles
    eng = PaperFilterEngine(model, sc, n_particles=n)
    state = eng.init(jax.random.key(1))
    upd = jax.jit(eng.update)
    comp, times, compiled = compile_and_time(upd, (jax.random.key(3), state, obs), cfg.repeats,
                                             min_total_s=cfg.min_time)
    _, info = compiled(jax.random.key(3), state, obs)
    figs.append(_fig("pf", f"PF paper-mode update to convergence, N={n}", "ms", [t * 1e3 for t in times],
                     compile_s=comp, note=f"{int(info.steps)} iterations"))
    return figs


# --- 3. episodes ------------------------------------------------------------------------------


def bench_episode(cfg) -> list[Figure]:
    try:
        from probgrasp.inference.loop import default_batch_size, find_stable_grasp, run_episodes
        from probgrasp.inference.particle_filter import PaperFilterEngine
        from probgrasp.models import get_model
    except ImportError as e:
        return [_unavailable("episode", "paper episode", "ms", e, target=("<=", 20.0))]
    sc = _scenario()
    model = get_model("paper")
    eng = PaperFilterEngine(model, sc, n_particles=2000)
    t0 = time.perf_counter()
    ep = _block(find_stable_grasp(jax.random.key(0), eng, model, sc))
    first = time.perf_counter() - t0
    keys = iter(jax.random.split(jax.random.key(1), 10_000))
    times = repeat(lambda: _block(find_stable_grasp(next(keys), eng, model, sc)), cfg.repeats,
                   warmup=1, min_total_s=cfg.min_time)
    figs = [_fig("episode", "paper episode end to end (pf-paper, N=2000, random keys)", "ms",
                 [t * 1e3 for t in times], compile_s=max(first - float(np.median(times)), 0.0),
                 note="compile = first call - median")]
    figs += _episode_vs_updates(cfg, eng, model, sc, ep)
    # Batch: a probe batch first (compiles and times the vmapped episode); the full 1,000 only
    # when the probe says they fit the time budget, else the probe's time scaled to 1,000.
    rng = np.random.default_rng(5)
    mu, sd = np.asarray(sc.prior.mean), np.asarray(sc.prior.sigma_init)

    def batch(e, seed):
        poses = jnp.asarray(mu + sd * rng.standard_normal((e, 3)), jnp.float32)
        ks = jax.random.split(jax.random.key(seed), e)
        t0 = time.perf_counter()
        out = _block(run_episodes(ks, eng, model, sc, poses))
        return time.perf_counter() - t0, out

    e = cfg.episodes_probe
    first, _ = batch(e, 7)
    t_probe, out = batch(e, 8)
    compile_s = max(first - t_probe, 0.0)
    if t_probe / e * 1000 <= cfg.batch_budget_s:
        e = 1000
        first, _ = batch(e, 9)
        t_full, out = batch(e, 10)
        samples, note = [t_full], ""
        compile_s = max(first - t_full, 0.0)
    else:
        samples = [t_probe * 1000 / e]
        note = (f"extrapolated from a batch of {e} ({t_probe:.1f} s; 1,000 would exceed the "
                f"{cfg.batch_budget_s:.0f} s budget); ")
    success = float(np.mean(np.asarray(out.truly_stable)))
    attempts = float(np.mean(np.asarray(out.n_attempts)))
    figs.append(_fig("episode", "1,000 episodes batched (run_episodes, pf-paper N=2000)", "s", samples,
                     compile_s=compile_s,
                     note=note + f"prior poses, batch_size={default_batch_size()}; truly stable "
                     f"{success:.0%}, mean attempts {attempts:.2f}"))
    return figs


def _episode_vs_updates(cfg, eng, model, sc, ep) -> list[Figure]:
    """One episode (fixed key) against its own filter updates, replayed on its recorded
    observations: what the loop adds to the filter (planning, sensing, assessment, control)."""
    from probgrasp.inference.loop import find_stable_grasp

    n_att = int(ep.n_attempts)
    ep_times = repeat(lambda: _block(find_stable_grasp(jax.random.key(0), eng, model, sc)), cfg.repeats,
                      warmup=1, min_total_s=cfg.min_time)
    upd = jax.jit(eng.update)
    # the episode's own keys (inference.loop: init from k_init, attempt t updates with the second
    # half of split(fold_in(k_loop, t))), so the replay repeats its updates exactly
    k_init, k_loop = jax.random.split(jax.random.key(0))
    state = eng.init(k_init)
    upd_medians, steps = [], []
    for t in range(n_att):
        obs_t = ep.obs.upto(t + 1)
        key = jax.random.split(jax.random.fold_in(k_loop, t))[1]
        _block(upd(key, state, obs_t))
        ts = repeat(lambda key=key, state=state, obs_t=obs_t: _block(upd(key, state, obs_t)),
                    cfg.repeats, warmup=1, min_total_s=cfg.min_time / 2)
        upd_medians.append(float(np.median(ts)))
        state, info = upd(key, state, obs_t)
        steps.append(int(info.steps))
    t_ep, t_upd = float(np.median(ep_times)), float(sum(upd_medians))
    same = steps == [int(s) for s in np.asarray(ep.info.steps)[:n_att]]
    per = (" + ".join(f"{u * 1e3:.2g}" for u in upd_medians) + " ms (Alg. 1 iterations "
           + "/".join(map(str, steps)) + ("" if same else ", differ from the episode's") + ")")
    return [
        _fig("episode", f"paper episode, key 0 ({n_att} attempts)", "ms", [t * 1e3 for t in ep_times]),
        _ratio("episode", "paper episode / its own PF updates to convergence", t_ep / t_upd, ("<=", 8.0),
               measured=f"episode {t_ep * 1e3:.3g} ms", peer=f"its {n_att} updates {per}"),
    ]


# --- 4. SMC / NUTS / PF-bayes / particles: time per attempt and ESS/s at equal accuracy ----------


def _moments(belief):
    lw = np.asarray(belief.log_weights, np.float64)
    c = lw.shape[0]
    w = np.exp(lw - np.log(np.exp(lw).sum(-1, keepdims=True))).reshape(-1) / c
    x = np.stack([np.asarray(belief.particles[s], np.float64).reshape(-1)
                  for s in ("x0", "y0", "theta0")], -1)
    mean = w @ x
    return mean, np.sqrt(w @ (x - mean) ** 2)


def _make_engine(name, model, sc):
    try:
        from probgrasp.inference.engines import make_engine

        return make_engine(name, model, sc)
    except ImportError:
        pass
    if name.startswith("pf-"):
        from probgrasp.inference.particle_filter import BayesFilterEngine, PaperFilterEngine

        return (PaperFilterEngine if name == "pf-paper" else BayesFilterEngine)(model, sc)
    if name == "smc":
        from probgrasp.inference.smc import SMCEngine

        return SMCEngine(model, sc)
    if name == "nuts":
        from probgrasp.inference.nuts import NUTSEngine

        return NUTSEngine(model, sc)
    raise ImportError(name)


def _accuracy(means, sds, ref_mean, ref_sd):
    """Effective sample size from the error of the posterior mean against the grid.

    ``ESS_site = sd_grid^2 / MSE(mean)`` over replicates (the number of exact draws whose sample
    mean would be as accurate); the minimum over sites is reported.
    """
    means, sds = np.asarray(means), np.asarray(sds)
    mse = np.mean((means - ref_mean) ** 2, 0)
    ess = ref_sd**2 / np.maximum(mse, 1e-300)
    err = np.max(np.abs(means - ref_mean) / ref_sd, 1)  # per replicate, worst site, in grid sd
    sd_err = np.max(np.abs(sds / ref_sd - 1), 1)
    return float(ess.min()), err, sd_err


def bench_engines(cfg) -> list[Figure]:
    from probgrasp.models import get_model

    sc = _scenario()
    model = get_model("paper")
    obs, o = _observations(sc, 2)
    figs = []
    # reference posterior
    t0 = time.perf_counter()
    try:
        from probgrasp.inference.grid import grid_posterior

        g = grid_posterior(model, sc, obs)
        ref_mean = np.asarray([g.mean[s] for s in ("x0", "y0", "theta0")], float)
        ref_sd = np.asarray([g.sd[s] for s in ("x0", "y0", "theta0")], float)
        ref_name = f"inference.grid ({g.n_points} cells)"
    except ImportError:
        gm = nb.grid_moments(nb.params_from_scenario(sc), o["grasps"], o["distances"], o["touched"])
        ref_mean, ref_sd = np.asarray(gm["mean"]), np.asarray(gm["sd"])
        ref_name = "NumPy dense grid (inference.grid not available)"
    grid_s = time.perf_counter() - t0
    figs.append(_fig("engines", "grid reference posterior (2 attempts)", "s", [grid_s], note=ref_name,
                     extra={"mean": ref_mean.tolist(), "sd": ref_sd.tolist()}))

    ours = {}
    for name in cfg.engines:
        figs += _bench_engine(cfg, name, model, sc, obs, ref_mean, ref_sd, ours)

    # the particles library on the same observation, same particle count and moves
    if cfg.particles:
        figs += _bench_particles(cfg, sc, o, ref_mean, ref_sd, ours)
    return figs


def _bench_engine(cfg, name, model, sc, obs, ref_mean, ref_sd, ours) -> list[Figure]:
    """Update time per attempt and accuracy-based ESS/s of one engine on the 2-attempt data.

    Sequential engines (particle filters, SMC) assimilate attempt 1 then attempt 2 from their
    initial population; the total is the cost of the posterior after 2 attempts (what the
    particles library does in one tempering run).  NUTS restarts on the whole history, so one
    run on the 2-attempt history is its cost.
    """
    obs1 = obs.upto(1)
    target = ("<=", 50.0) if name == "smc" else None
    label = f"{name} update per attempt"
    try:
        eng = _make_engine(name, model, sc)
    except Exception as e:  # noqa: BLE001 - engine not there yet, or failing to build
        return [_unavailable("engines", label, "ms", e, target=target)]
    figs = []
    try:
        state0 = eng.init(jax.random.key(0))
        per_attempt, totals, means, sds, extra = [], [], [], [], {}
        if name == "nuts":
            t0 = time.perf_counter()
            st, info = eng.update(jax.random.key(100), state0, obs)
            first = time.perf_counter() - t0
            results = [(st, info)]
            for r in range(cfg.nuts_replicates - 1):
                t0 = time.perf_counter()
                results.append(eng.update(jax.random.key(101 + r), state0, obs))
                per_attempt.append(time.perf_counter() - t0)
            totals = list(per_attempt)
            comp_s = max(first - float(np.median(per_attempt)), 0.0) if per_attempt else None
            if not per_attempt:
                per_attempt = totals = [first]
            for st, _ in results:
                m, s_ = _moments(eng.belief(st))
                means.append(m)
                sds.append(s_)
            ess_bulk = [float(i.extra["ess_bulk_min"]) for _, i in results]
            steps = [float(np.mean(i.extra["n_steps"])) for _, i in results]
            extra = {"ess_bulk_min": ess_bulk, "leapfrog_steps_mean": steps}
            note_extra = (f"; numpyro ESS_bulk {np.median(ess_bulk):.0f} "
                          f"({np.median(ess_bulk) / np.median(totals):.0f}/s), "
                          f"{np.mean(steps):.0f} leapfrog/draw")
        else:
            jitted = jax.jit(eng.update) if eng.jittable else eng.update
            t0 = time.perf_counter()
            upd = jitted.lower(jax.random.key(1), state0, obs1).compile() if eng.jittable else jitted
            comp_s = time.perf_counter() - t0
            st1, _ = _block(upd(jax.random.key(1), state0, obs1))
            t0 = time.perf_counter()
            # attempt 2 has the same shapes; a state whose types differ would compile again here
            upd2 = jitted.lower(jax.random.key(1), st1, obs).compile() if eng.jittable else jitted
            comp_s += time.perf_counter() - t0
            for r in range(cfg.replicates + 1):
                k1, k2 = jax.random.split(jax.random.key(200 + r))
                t0 = time.perf_counter()
                st1, _ = _block(upd(k1, state0, obs1))
                t1 = time.perf_counter()
                st2, _ = _block(upd2(k2, st1, obs))
                t2 = time.perf_counter()
                if r == 0:
                    continue  # warm-up (allocator, caches)
                per_attempt += [t1 - t0, t2 - t1]
                totals.append(t2 - t0)
                m, s_ = _moments(eng.belief(st2))
                means.append(m)
                sds.append(s_)
            note_extra = ""
        ess, err, sd_err = _accuracy(means, sds, ref_mean, ref_sd)
        med = float(np.median(totals))
        ours[name] = {"time": med, "ess": ess}
        figs.append(_fig("engines", label, "ms", [t * 1e3 for t in per_attempt], compile_s=comp_s,
                         target=target, extra=extra,
                         note=f"{len(means)} replicates; worst mean error {np.median(err):.2f} grid sd, "
                         f"sd error {np.median(sd_err):.0%}" + note_extra))
        if name != "nuts":
            figs.append(_fig("engines", f"{name} posterior after 2 attempts (both updates)", "ms",
                             [t * 1e3 for t in totals]))
        figs.append(_fig("engines", f"{name} effective samples/s vs grid", "1/s", [ess / med],
                         note=f"ESS_acc = min_site sd^2/MSE = {ess:.0f} over {len(means)} replicates",
                         extra={"ess_acc": ess, "err_sd": err.tolist(), "sd_rel_err": sd_err.tolist()}))
    except Exception as e:  # noqa: BLE001 - report, do not stop the suite
        figs.append(Figure("engines", label, "ms", status="ERROR", target=target,
                           note=f"{type(e).__name__}: {e}"[:300]))
        traceback.print_exc()
    return figs


def _bench_particles(cfg, sc, o, ref_mean, ref_sd, ours) -> list[Figure]:
    label = "particles lib AdaptiveTempering, attempts 1-2 (ms)"
    try:
        t0 = time.perf_counter()
        python = particles_env.ensure_env()
        env_s = time.perf_counter() - t0
    except Exception as e:  # noqa: BLE001
        return [Figure("engines", label, "ms", status="UNAVAILABLE", note=f"environment: {e}"[:300])]
    n = sc.smc.n_particles
    with tempfile.TemporaryDirectory() as tmp:
        inp, out = Path(tmp) / "in.json", Path(tmp) / "out.json"
        inp.write_text(json.dumps({"params": nb.params_from_scenario(sc).to_json(), **o, "n_particles": n,
                                   "mcmc_steps": sc.smc.mcmc_steps, "target_ess": sc.smc.target_ess,
                                   "replicates": cfg.replicates, "seed": 0}))
        subprocess.run([str(python), str(Path(__file__).parent / "particles_worker.py"), str(inp), str(out)],
                       check=True, timeout=900)
        res = json.loads(out.read_text())
    reps = res["replicates"]
    times = [r["wall_s"] for r in reps]
    ess, err, sd_err = _accuracy([r["mean"] for r in reps], [r["sd"] for r in reps], ref_mean, ref_sd)
    med = float(np.median(times))
    figs = [
        _fig("engines", label, "ms", [t * 1e3 for t in times],
             note=f"particles {res['particles_version']}, NumPy {res['numpy_version']}, N={n}, "
             f"{sc.smc.mcmc_steps} RW moves/step, "
             f"{np.median([r['steps'] for r in reps]):.0f} tempering steps; "
             f"env ready in {env_s:.0f} s",
             extra={"err_sd": err.tolist(), "sd_rel_err": sd_err.tolist()}),
        _fig("engines", "particles lib effective samples/s vs grid", "1/s", [ess / med],
             note=f"ESS_acc = {ess:.0f} over {len(reps)} replicates"),
    ]
    if "smc" in ours:
        s = ours["smc"]
        figs.append(_ratio("engines", "SMC, 2 attempts, N=2000: particles time / our time", med / s["time"],
                           None, measured=f"{s['time'] * 1e3:.3g} ms",
                           peer=f"particles AdaptiveTempering {med * 1e3:.3g} ms"))
        figs.append(_ratio("engines", "SMC, 2 attempts, N=2000: our ESS/s / particles ESS/s (equal accuracy)",
                           (s["ess"] / s["time"]) / (ess / med), (">=", 10.0),
                           measured=f"{s['ess'] / s['time']:,.0f} ESS/s",
                           peer=f"particles {ess / med:,.0f} ESS/s"))
    else:
        figs.append(Figure("engines", "speed-up our SMC / particles lib", "x", target=(">=", 10.0),
                           status="UNAVAILABLE", note="our SMC engine did not run"))
    return figs


# --- 5. the demo as a whole process ------------------------------------------------------------


# A small launcher process: a child forked straight from this (large) benchmark process would
# inherit its resident-set high-water mark (Linux keeps it across exec), so the demo is started
# from a fresh interpreter and its own peak RSS read with wait4.
_LAUNCHER = """
import json, os, subprocess, sys, time
t0 = time.perf_counter()
p = subprocess.Popen(sys.argv[2:], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
out = p.stdout.read()
_, status, ru = os.wait4(p.pid, 0)
p.returncode = os.waitstatus_to_exitcode(status)
wall = time.perf_counter() - t0
json.dump({"wall_s": wall, "maxrss_kib": ru.ru_maxrss, "rc": os.waitstatus_to_exitcode(status),
           "output": out.decode(errors="replace")[-4000:]}, open(sys.argv[1], "w"))
"""


def _run_child(cmd, env):
    """``(wall_s, peak_rss_mib, returncode, output)`` of ``cmd`` run as a separate process."""
    with tempfile.TemporaryDirectory() as tmp:
        res = Path(tmp) / "rusage.json"
        subprocess.run([sys.executable, "-I", "-c", _LAUNCHER, str(res), *cmd], env=env, cwd=ROOT,
                       check=True)
        r = json.loads(res.read_text())
    return r["wall_s"], r["maxrss_kib"] / 1024, r["rc"], r["output"]


# The libraries the demo process imports (its floor): JAX and NumPyro for the episode, xarray with
# h5netcdf (and distributed: xarray's netCDF writer asks dask for its scheduler whenever dask is
# installed) for the beliefs, ArviZ, matplotlib and SciPy for the report, typer and rich for the CLI.
DEMO_LIBRARIES = ("jax", "jax.numpy", "numpyro", "xarray", "h5netcdf", "distributed", "arviz_base",
                  "arviz_stats", "arviz_plots", "matplotlib.pyplot", "scipy.stats", "typer", "rich")


def bench_demo(cfg) -> list[Figure]:
    exe = ROOT / ".venv" / "bin" / "probgrasp"
    if not exe.exists():
        exe_cmd = [sys.executable, "-m", "probgrasp.cli"]
    else:
        exe_cmd = [str(exe)]
    figs = []
    cache = Path(tempfile.mkdtemp(prefix="probgrasp-bench-cache-"))
    outdir = Path(tempfile.mkdtemp(prefix="probgrasp-bench-demo-"))
    env = dict(os.environ, PROBGRASP_CACHE_DIR=str(cache))
    env.pop("XLA_FLAGS", None)
    try:
        floor = []
        for _ in range(3):
            imports = "import " + ", ".join(DEMO_LIBRARIES)
            wall, _, rc, output = _run_child([sys.executable, "-c", imports], env)
            if rc != 0:
                raise RuntimeError(f"import floor: {output.strip()[-200:]}")
            floor.append(wall)
        figs.append(_fig("demo", "import floor: a process importing the demo's libraries", "s", floor,
                         note=", ".join(DEMO_LIBRARIES)))
        floor_s = float(np.median(floor))
        runs, phases = [], []
        for label in ("first run (empty compilation cache)", "second run (warm persistent cache)"):
            cmd = exe_cmd + ["demo", "--out", str(outdir / "run"), "--force"]
            wall, rss, rc, output = _run_child(cmd, env)
            runs.append(wall)
            try:
                ph = json.loads((outdir / "run" / "timings.json").read_text())
            except (OSError, ValueError):
                ph = {}
            phases.append(ph)
            status = None if rc == 0 else "ERROR"
            split = ", ".join(f"{k.removesuffix('_s')} {v:.1f} s" for k, v in ph.items())
            figs.append(_fig("demo", f"`probgrasp demo` wall, {label}", "s", [wall], status=status,
                             extra={"peak_rss_mib": rss, "returncode": rc, "phases_s": ph},
                             note=f"peak RSS {rss:.0f} MiB; {split}" + ("" if rc == 0 else f"; exit {rc}: "
                                                                       + output.strip()[-200:])))
        n_entries = sum(1 for p in cache.rglob("*") if p.is_file())
        figs.append(_fig("demo", "demo speed-up second / first run", "x", [runs[0] / runs[1]],
                         target=(">=", 2.0), note=f"{n_entries} cache files written"
                         + ("" if n_entries else " (the demo did not enable the cache: "
                                                 "jaxconfig.configure())")))
        for label, wall, goal in (("warm cache", runs[1], 1.5), ("cold cache", runs[0], 3.0)):
            figs.append(_ratio("demo", f"`probgrasp demo`, {label} / import floor", wall / floor_s,
                               ("<=", goal), measured=f"demo {wall:.1f} s",
                               peer=f"import floor {floor_s:.1f} s"))
    finally:
        shutil.rmtree(cache, ignore_errors=True)
        shutil.rmtree(outdir, ignore_errors=True)
    return figs


# --- driver ------------------------------------------------------------------------------------


class Config:
    def __init__(self, quick: bool, particles: bool):
        self.quick = quick
        self.particles = particles
        self.repeats = 5 if quick else 15
        self.min_time = 0.3 if quick else 1.0
        self.contact_n = 1_000_000
        self.pf_ns = (1_000, 10_000, 100_000) if quick else (1_000, 10_000, 100_000, 1_000_000)
        self.episodes_probe = 8
        self.batch_budget_s = 30.0 if quick else 90.0
        # NUTS (~30 s per run on 2 cores) and the demo (two whole processes) only in the full run
        self.engines = ("smc", "pf-bayes") if quick else ("smc", "pf-bayes", "nuts")
        self.replicates = 4 if quick else 10
        self.nuts_replicates = 2


BENCHES = {"contact": bench_contact, "pf": bench_pf, "episode": bench_episode, "engines": bench_engines,
           "demo": bench_demo}


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "numpy", "numpyro", "blackjax", "scipy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def _machine() -> dict:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = round(int(line.split()[1]) / 1024**2, 1)
    except OSError:
        pass
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        affinity = os.cpu_count()
    return {"cpu": model, "cores": os.cpu_count(), "usable_cores": affinity, "memory_gib": mem,
            "platform": platform.platform(), "jax_devices": [str(d) for d in jax.devices()],
            "load_avg_at_start": list(os.getloadavg())}


def _fmt(v, unit=""):
    if v is None:
        return "-"
    if abs(v) >= 1000:
        return f"{v:,.0f}"
    if abs(v) >= 100:
        return f"{v:.0f}"
    if abs(v) >= 10:
        return f"{v:.1f}"
    return f"{v:.3g}"


def print_table(figs, title):
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title, show_lines=False)
    for col, kw in (("group", {}), ("figure", {}), ("median", {"justify": "right"}),
                    ("IQR", {"justify": "right"}), ("min-max", {"justify": "right"}), ("unit", {}),
                    ("compile s", {"justify": "right"}), ("target", {}), ("status", {}), ("note", {})):
        t.add_column(col, **kw)
    colour = {"PASS": "green", "MISSED": "bold red", "INFO": "cyan", "UNAVAILABLE": "yellow",
              "SKIPPED": "dim", "ERROR": "bold red"}
    for f in figs:
        iqr = f"{_fmt(f.q25)}-{_fmt(f.q75)}" if f.n > 1 else ""
        mm = f"{_fmt(f.min)}-{_fmt(f.max)}" if f.n > 1 else ""
        tgt = f"{f.target[0]} {f.target[1]:g}" if f.target else ""
        t.add_row(f.group, f.name, _fmt(f.median), iqr, mm, f.unit, _fmt(f.compile_s), tgt,
                  f"[{colour.get(f.status, 'white')}]{f.status}[/]", f.note)
    Console(width=220).print(t)


def print_ratios(figs):
    """The figures measured against a peer in this run: measured, peer, ratio, goal, status."""
    from rich.console import Console
    from rich.table import Table

    rows = [f for f in figs if f.extra.get("ratio")]
    if not rows:
        return
    t = Table(title="Ratios against peers measured in this run (the figures that count; absolute "
                    "times move 2x between runs)")
    for col in ("figure", "measured", "peer", "ratio", "goal", "status"):
        t.add_column(col, justify="right" if col == "ratio" else "left")
    colour = {"PASS": "green", "MISSED": "bold red", "INFO": "cyan"}
    for f in rows:
        goal = f"{f.target[0]} {f.target[1]:g}x" if f.target else ""
        t.add_row(f.name, f.extra["measured"], f.extra["peer"], f"{_fmt(f.median)}x", goal,
                  f"[{colour.get(f.status, 'white')}]{f.status}[/]")
    Console(width=220).print(t)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="fewer repeats and sizes, no NUTS and no demo (a few minutes)")
    ap.add_argument("--only", action="append", default=[],
                    help=f"run only these groups (repeatable or comma-separated): {', '.join(GROUPS)}")
    ap.add_argument("--no-particles", action="store_true", help="skip the particles-library baseline")
    ap.add_argument("--out", default=str(RESULTS), help="results JSON (default benchmarks/results.json)")
    ap.add_argument("--strict", action="store_true", help="exit 1 when a target is MISSED or a figure errs")
    args = ap.parse_args(argv)
    only = [g.strip() for s in args.only for g in s.split(",") if g.strip()]
    skipped = []
    if not only:
        only = list(GROUPS)
        if args.quick:
            only.remove("demo")
            skipped.append(Figure("demo", "`probgrasp demo` cold/warm", "s", status="SKIPPED",
                                  note="--quick: run the full suite or --only demo"))
    bad = [g for g in only if g not in GROUPS]
    if bad:
        ap.error(f"--only: unknown group(s) {', '.join(bad)}; choose from {', '.join(GROUPS)}")
    cfg = Config(args.quick, not args.no_particles)
    started = time.perf_counter()
    date = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    figs: list[Figure] = []
    group_time = {}
    for g in only:
        t0 = time.perf_counter()
        print(f"[bench] {g} ...", file=sys.stderr, flush=True)
        try:
            figs += BENCHES[g](cfg)
        except Exception as e:  # noqa: BLE001 - one failing group must not hide the others
            traceback.print_exc()
            figs.append(Figure(g, f"{g} (group failed)", "", status="ERROR",
                               note=f"{type(e).__name__}: {e}"[:300]))
        group_time[g] = round(time.perf_counter() - t0, 1)
        print(f"[bench] {g} done in {group_time[g]} s", file=sys.stderr, flush=True)
    if args.quick and "engines" in only:
        skipped.append(Figure("engines", "nuts update per attempt", "ms", status="SKIPPED",
                              note="--quick: NUTS runs in the full suite"))
    figs += skipped
    total = time.perf_counter() - started
    results = {
        "date": date, "quick": args.quick, "groups": only, "git_commit": git_commit(),
        "machine": _machine(), "versions": _versions(), "wall_s": round(total, 1),
        "group_wall_s": group_time,
        "peak_rss_mib_self": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "compile_s": {f.name: f.compile_s for f in figs if f.compile_s is not None},
        "figures": [f.to_json() for f in figs],
    }
    Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    print_table(figs, f"probgrasp benchmarks ({'quick' if args.quick else 'full'}), {date}, "
                      f"{results['machine']['cpu']} x{results['machine']['cores']}, {total:.0f} s")
    print_ratios(figs)
    missed = [f for f in figs if f.status in ("MISSED", "ERROR")]
    print(f"{len(figs)} figures, {sum(f.status == 'PASS' for f in figs)} PASS, "
          f"{sum(f.status == 'MISSED' for f in figs)} MISSED, "
          f"{sum(f.status == 'ERROR' for f in figs)} ERROR, "
          f"{sum(f.status == 'UNAVAILABLE' for f in figs)} UNAVAILABLE; results in {args.out}")
    return 1 if (args.strict and missed) else 0


if __name__ == "__main__":
    sys.exit(main())
