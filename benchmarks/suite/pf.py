"""Group ``pf``: one particle-filter update against the NumPy baseline, its cost slope in N,
and the paper-mode update to convergence."""

from __future__ import annotations

import jax
import numpy as np

from benchmarks import numpy_baseline as nb
from benchmarks.suite.inputs import paper_observations, paper_scenario
from benchmarks.timing import Figure, compile_and_time, figure, fit_slope, ratio, repeat
from probgrasp.inference.particle_filter import PaperFilterEngine
from probgrasp.models import get_model


def bench_pf(cfg) -> list[Figure]:
    sc = paper_scenario()
    model = get_model("paper")
    obs, o = paper_observations(sc, 1)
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
        figs.append(figure("pf", f"PF update (1 iteration), N={n:.0e}", "ms", ms, compile_s=comp))
        ns.append(n)
        meds.append(np.median(times))
        rng = np.random.default_rng(0)
        parts = np.column_stack([rng.normal(0, s, n) for s in params.prior_sd]).astype(np.float32)
        np_times = repeat(lambda parts=parts, rng=rng: nb.pf_update(
            rng, params, parts, o["grasps"][0], o["distances"][0], o["touched"][0]),
            3 if n >= 1_000_000 else max(3, cfg.repeats // 2), min_total_s=cfg.min_time / 2, max_repeats=50)
        np_med = float(np.median(np_times))
        figs.append(figure("pf", f"PF update NumPy baseline, N={n:.0e}", "ms", [t * 1e3 for t in np_times]))
        figs.append(ratio("pf", f"PF update, N={n:.0e}: NumPy time / JAX time",
                          np_med / float(np.median(times)), (">=", 15.0) if n >= 100_000 else None,
                          measured=f"{np.median(times) * 1e3:.3g} ms",
                          peer=f"NumPy {np_med * 1e3:.3g} ms"))
    big = [(n, t) for n, t in zip(ns, meds, strict=True) if n >= 10_000]
    if len(big) >= 2:
        k = fit_slope(*zip(*big, strict=True))
        figs.append(figure("pf", "PF update cost slope k (t ~ N^k, N >= 1e4)", "", [k], target=("<=", 1.15),
                           note="linear within noise: k <= 1.15"))
    # The paper-mode update as the loop runs it: iterate until converged (<= 20 iterations).
    n = sc.filter.n_particles
    eng = PaperFilterEngine(model, sc, n_particles=n)
    state = eng.init(jax.random.key(1))
    upd = jax.jit(eng.update)
    comp, times, compiled = compile_and_time(upd, (jax.random.key(3), state, obs), cfg.repeats,
                                             min_total_s=cfg.min_time)
    _, info = compiled(jax.random.key(3), state, obs)
    figs.append(figure("pf", f"PF paper-mode update to convergence, N={n}", "ms", [t * 1e3 for t in times],
                       compile_s=comp, note=f"{int(info.steps)} iterations"))
    return figs
