"""Where the benchmark figures' time goes: ``.venv/bin/python -m benchmarks.profile [--only NAME]``.

Each part of a figure is timed on its own, jitted, median over repeats, in one process so that
the parts add up against the whole measured in the same run (benchmarks/README.md, *Where the
time goes*, is written from its output).  Parts (``--only``, comma-separated):

* ``episode``: one paper episode (pf-paper, N = 2000, key 0) against its plans (Alg. 2), its
  PF updates and one evaluation of the planner's objective (500 x 2,000 grasp-particle pairs);
* ``pf``: one Alg. 1 iteration at N = 1e5 against its parts (``benchmarks.suite.pf.pf_parts``:
  the likelihood and resampling of its floor, the weighing with the convergence test's moments,
  the jitter, the genealogy count);
* ``smc``: one SMC attempt (N = 2000) against its tempering steps x moves, the model's
  log-density of the population and the random numbers of one random-walk move, plus the
  update time at N = 500 ... 32,000 (the slope says whether the cost is per particle);
* ``demo``: ``probgrasp demo`` (warm cache) by phase, from its ``timings.json``, and the report's
  figures one by one (cProfile-free: each figure builder is timed in-process).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from probgrasp.jaxconfig import configure  # noqa: E402

configure(cache=False)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.suite.inputs import paper_observations  # noqa: E402

PARTS = ("episode", "pf", "smc", "demo")
ROOT = Path(__file__).resolve().parents[1]


def _ms(fn, *args, n=20):
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)) * 1e3


def _row(name, ms, whole=None):
    share = f"{100 * ms / whole:5.1f} %" if whole else ""
    print(f"  {name:58s} {ms:9.3f} ms  {share}")


def profile_episode():
    from probgrasp.inference.belief import flat_particles
    from probgrasp.inference.loop import find_stable_grasp
    from probgrasp.inference.particle_filter import PaperFilterEngine
    from probgrasp.inference.planner import _objective, plan_relative_motion
    from probgrasp.models import Scenario, get_model

    sc, model = Scenario(), get_model("paper")
    eng = PaperFilterEngine(model, sc, n_particles=2000)
    ep = find_stable_grasp(jax.random.key(0), eng, model, sc)
    n = int(ep.n_attempts)
    whole = _ms(lambda k: find_stable_grasp(k, eng, model, sc).p_stable, jax.random.key(0))
    print(f"episode: pf-paper, N=2000, key 0, {n} attempts")
    _row("whole episode (find_stable_grasp)", whole, whole)
    upd = jax.jit(eng.update)
    plan = jax.jit(lambda k, p, lw: plan_relative_motion(k, model, sc, p, lw))
    obj = jax.jit(lambda p, w, g: _objective(model, sc, p, w, g))
    # the episode's own keys (inference.loop), so its plans and updates are replayed exactly
    k_init, k_loop = jax.random.split(jax.random.key(0))
    state = eng.init(k_init)
    plans = updates = 0.0
    for t in range(n):
        k_plan, k_upd = jax.random.split(jax.random.fold_in(k_loop, t))
        k_plan = jax.random.split(k_plan)[0]
        parts, lw = flat_particles(eng.belief(state))
        r = plan(k_plan, parts, lw)
        p_ms = _ms(plan, k_plan, parts, lw)
        w = jnp.exp(lw - jax.scipy.special.logsumexp(lw))
        g = jnp.broadcast_to(r.grasp, (sc.planner.n_particles, 3))
        o_ms = _ms(obj, parts, w, g)
        _row(f"plan {t + 1} (Alg. 2, {int(r.iterations)} iterations of {o_ms:.2f} ms objective)", p_ms, whole)
        obs_t = ep.obs.upto(t + 1)
        u_ms = _ms(upd, k_upd, state, obs_t)
        state, info = upd(k_upd, state, obs_t)
        _row(f"PF update {t + 1} to convergence ({int(info.steps)} Alg. 1 iterations)", u_ms, whole)
        plans, updates = plans + p_ms, updates + u_ms
    rest = whole - plans - updates
    if rest >= 0:
        _row("rest (sensing, assessment, belief summaries, scan control)", rest, whole)
    else:  # inside the episode's one compiled scan the parts overlap and share dispatch
        print(f"  (the parts timed alone add up to {plans + updates:.1f} ms, more than the whole: each "
              "standalone call pays its own dispatch and memory traffic)")


def profile_pf(n=100_000):
    from benchmarks.suite.pf import interleaved_medians, pf_parts
    from probgrasp.inference.particle_filter import PaperFilterEngine
    from probgrasp.models import Scenario, get_model

    sc = Scenario().replace(**{"filter.max_iterations": 1})
    model = get_model("paper")
    obs, _ = paper_observations(sc, 1)
    eng = PaperFilterEngine(model, sc, n_particles=n)
    st = eng.init(jax.random.key(1))
    calls = {"whole update (max_iterations = 1)": (jax.jit(eng.update), (jax.random.key(2), st, obs)),
             **pf_parts(eng, st, obs)}
    med = interleaved_medians(calls, 20)
    whole = med.pop("whole update (max_iterations = 1)") * 1e3
    print(f"pf: one Alg. 1 iteration, N={n:.0e} (parts timed interleaved with the whole)")
    _row("whole update (max_iterations = 1)", whole, whole)
    for k, v in med.items():
        _row(k + (" (floor)" if k in ("likelihood", "resample") else ""), v * 1e3, whole)


def profile_smc():
    from probgrasp.inference.engines import make_engine
    from probgrasp.models import Scenario, attempt_slice, get_model

    sc, model = Scenario(), get_model("paper")
    obs, _ = paper_observations(sc, 2)
    print("smc: attempt 1 of the paper's two, RMH moves")
    for n in (500, 2000, 8000, 32000):
        eng = make_engine("smc", model, sc.replace(**{"smc.n_particles": n}))
        st0 = eng.init(jax.random.key(0))
        upd = jax.jit(eng.update)
        ms = _ms(upd, jax.random.key(1), st0, obs.upto(1), n=10)
        _, info = upd(jax.random.key(1), st0, obs.upto(1))
        steps = int(info.steps)
        moves = steps * sc.smc.mcmc_steps
        _row(f"N={n}: update, {steps} tempering steps x {sc.smc.mcmc_steps} moves = {moves} moves; "
             f"{1e6 * ms / moves / n:.0f} ns per particle-move", ms)
        if n == 2000:
            per_move, eng2000 = ms / moves, eng
    z = eng2000.unconstrain(eng2000.init(jax.random.key(0)).particles)
    obs_t = attempt_slice(obs, 0)

    def dens(z):
        p, lj = eng2000.constrain(z)
        return eng2000.fk.log_prior(p) + lj + eng2000.fk.log_lik(p, obs_t)

    moves = 35
    vdens = jax.vmap(dens)

    # each part in a loop of ``moves`` trips inside one jitted call, so that a standalone call's
    # dispatch cost does not count as the part's own
    @jax.jit
    def dens_loop(z):
        return jax.lax.fori_loop(0, moves, lambda i, acc: acc + jnp.sum(vdens(z + 1e-3 * i)), 0.0)

    @jax.jit
    def rand_loop(key):
        def body(i, acc):
            k1, k2, k3 = jax.random.split(jax.random.fold_in(key, i), 3)
            return (acc + jnp.sum(jax.random.normal(k1, (2000, 3))) + jnp.sum(jax.random.uniform(k2, (2000,)))
                    + jnp.sum(jax.random.randint(k3, (2000,), 0, 3)))
        return jax.lax.fori_loop(0, moves, body, 0.0)

    d_ms = _ms(dens_loop, z, n=30) / moves
    r_ms = _ms(rand_loop, jax.random.key(0), n=30) / moves
    print(f"  per move at N=2000: {per_move:.3f} ms")
    _row("log-density of the population (prior + attempt 1)", d_ms, per_move)
    _row("random numbers of one move (threefry: normals, uniform, scale index)", r_ms, per_move)
    _row("rest (MH step, resampling, tempering solve, BlackJAX kernel, loop control)",
         per_move - d_ms - r_ms, per_move)


def profile_demo():
    import probgrasp.reports.figures.run as run_figures
    from probgrasp.rundir import RunDir

    env = dict(os.environ)
    cache = tempfile.mkdtemp(prefix="probgrasp-profile-cache-")
    env["PROBGRASP_CACHE_DIR"] = cache
    env.pop("XLA_FLAGS", None)
    out = Path(tempfile.mkdtemp(prefix="probgrasp-profile-demo-")) / "run"
    exe = [sys.executable, "-m", "probgrasp", "demo", "--out", str(out), "--force"]
    subprocess.run(exe, env=env, check=True, capture_output=True)  # fills the cache
    t0 = time.perf_counter()
    subprocess.run(exe, env=env, check=True, capture_output=True)
    wall = time.perf_counter() - t0
    phases = json.loads((out / "timings.json").read_text())
    print("demo: probgrasp demo, warm persistent cache")
    _row("whole process", wall * 1e3, wall * 1e3)
    for k, v in phases.items():
        _row(f"phase {k.removesuffix('_s')}", v * 1e3, wall * 1e3)
    _row("start-up and imports (wall - phases; episode is inside inference_and_save)",
         (wall - phases["inference_and_save_s"] - phases["figures_s"] - phases["report_s"]) * 1e3, wall * 1e3)
    # the figures one by one, in this process (its JAX cache is cold: grid_references compiles)
    times: dict = {}

    def timed(name):
        fn = getattr(run_figures, name)

        @functools.wraps(fn)
        def wrapper(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                times[name] = times.get(name, 0.0) + time.perf_counter() - t

        setattr(run_figures, name, wrapper)

    for name in ("fig3_likelihoods", "fig4_particle_clouds", "fig4d_planner", "stability_landscape",
                 "grid_references", "marginals_overlay", "ess_tempering", "arviz_trace", "arviz_rank",
                 "arviz_pair", "arviz_energy", "save_figure"):
        timed(name)
    # warm-up: compiles, fills font caches
    run = RunDir(out)
    run_figures.generate_run_figures(run.figures_dir, run.read_scenario(), run.beliefs_by_engine(),
                                     force=True)
    times.clear()
    t = time.perf_counter()
    beliefs = run.beliefs_by_engine()
    times["load_beliefs"] = time.perf_counter() - t
    run_figures.generate_run_figures(run.figures_dir, run.read_scenario(), beliefs, force=True)
    total = time.perf_counter() - t
    print("  figures in-process (second call):")
    _row("all figures", total * 1e3, total * 1e3)
    for k, v in sorted(times.items(), key=lambda kv: -kv[1]):
        _row(("  " + k + (" (PNG rendering)" if k == "save_figure" else "")), v * 1e3, total * 1e3)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.profile", description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=",".join(PARTS), help=f"comma-separated parts: {', '.join(PARTS)}")
    args = ap.parse_args(argv)
    parts = [p.strip() for p in args.only.split(",") if p.strip()]
    bad = [p for p in parts if p not in PARTS]
    if bad:
        ap.error(f"--only: unknown part(s) {', '.join(bad)}; choose from {', '.join(PARTS)}")
    print(f"probgrasp profile, {time.strftime('%Y-%m-%d %H:%M')}, load average {os.getloadavg()[0]:.1f}")
    for p in parts:
        {"episode": profile_episode, "pf": profile_pf, "smc": profile_smc, "demo": profile_demo}[p]()
    return 0


if __name__ == "__main__":
    sys.exit(main())
