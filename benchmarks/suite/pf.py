"""Group ``pf``: one particle-filter update against its own floor (the likelihood evaluations
and resampling it needs) and against the NumPy baseline, its cost slope in N, and the
paper-mode update to convergence."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import numpy_baseline as nb
from benchmarks.suite.inputs import paper_observations, paper_scenario
from benchmarks.timing import Figure, compile_and_time, figure, fit_slope, ratio, repeat
from probgrasp.inference.particle_filter import PaperFilterEngine
from probgrasp.inference.steps.jitter import jitter
from probgrasp.inference.steps.paper import site_moments, weigh_uniform
from probgrasp.inference.steps.resample import distinct_ancestors
from probgrasp.inference.steps.weigh import collapse_exponent, log_potentials
from probgrasp.models import get_model

FLOOR_TARGET = 2.5  # issue 27: the update within 2.5x of the likelihood and resampling it needs


def pf_parts(eng: PaperFilterEngine, state, obs) -> dict:
    """The parts of one Alg. 1 iteration of ``eng`` as ``name -> (jitted fn, args)``, each
    the step's own code (:mod:`probgrasp.inference.steps.paper`) run on ``state``'s population.

    ``likelihood`` and ``resample`` are the floor; the rest is what the update adds to it.
    The observations are an argument, as in the update: closed over, XLA folds them in as
    constants and the likelihood measured 3x slower than inside the update.
    """
    n, sites, fk = eng.n_particles, eng.sites, eng.fk
    lik = jax.jit(lambda p, o: log_potentials(fk, p, o, 0))
    ll = lik(state.particles, obs)
    _, w, _, _ = jax.jit(lambda ll: weigh_uniform(ll, 1.0, n))(ll)
    key = jax.random.key(0)
    idx = eng.resampler(key, w, n)

    def weigh_and_test(lw, ll, p, w_prev):
        _, beta, ll = collapse_exponent(lw, ll)
        _, w, ess, _ = weigh_uniform(ll, beta, n)
        m_old, _ = site_moments(p, w_prev, sites)
        m, sd = site_moments(p, w, sites)
        return jnp.all(jnp.abs(m - m_old) <= sd / jnp.sqrt(ess)), jnp.max(w)

    return {
        "likelihood": (lik, (state.particles, obs)),
        "resample": (jax.jit(lambda k, w, p: {s: p[s][eng.resampler(k, w, n)] for s in sites}),
                     (key, w, state.particles)),
        "weigh, ESS, convergence-test moments": (jax.jit(weigh_and_test),
                                                (state.log_weights, ll, state.particles, w)),
        "jitter (16-bit normals)": (jax.jit(lambda k, p: jitter(k, p, eng.scales, sites)),
                                    (key, state.particles)),
        "diagnostics (distinct ancestors)": (jax.jit(lambda i: distinct_ancestors(i, n)), (idx,)),
    }


def interleaved_medians(calls: dict, rounds: int) -> dict:
    """Median wall time (s) of each ``name -> (fn, args)``, the calls interleaved round by
    round so that the drift of a shared CPU hits every part alike."""
    for fn, args in calls.values():
        jax.block_until_ready(fn(*args))
    times = {k: [] for k in calls}
    for _ in range(rounds):
        for k, (fn, args) in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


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
        comp, times, compiled = compile_and_time(upd, (key, state, obs), cfg.repeats,
                                                 min_total_s=cfg.min_time)
        ms = [t * 1e3 for t in times]
        figs.append(figure("pf", f"PF update (1 iteration), N={n:.0e}", "ms", ms, compile_s=comp))
        ns.append(n)
        meds.append(np.median(times))
        if n >= 100_000:
            figs += _floor_figures(cfg, eng, compiled, key, state, obs, n)
        rng = np.random.default_rng(0)
        parts = np.column_stack([rng.normal(0, s, n) for s in params.prior_sd]).astype(np.float32)
        np_times = repeat(lambda parts=parts, rng=rng: nb.pf_update(
            rng, params, parts, o["grasps"][0], o["distances"][0], o["touched"][0]),
            3 if n >= 1_000_000 else max(3, cfg.repeats // 2), min_total_s=cfg.min_time / 2, max_repeats=50)
        np_med = float(np.median(np_times))
        figs.append(figure("pf", f"PF update NumPy baseline, N={n:.0e}", "ms", [t * 1e3 for t in np_times]))
        figs.append(ratio("pf", f"PF update, N={n:.0e}: NumPy time / JAX time",
                          np_med / float(np.median(times)), None,
                          measured=f"{np.median(times) * 1e3:.3g} ms",
                          peer=f"NumPy {np_med * 1e3:.3g} ms", note="information: NumPy is vectorised too"))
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


def _floor_figures(cfg, eng, compiled, key, state, obs, n) -> list[Figure]:
    """``PF update / likelihood floor``: the update's time over its Alg. 1 iterations x (one
    N-particle likelihood evaluation + one resampling), all timed interleaved in this run, and
    the parts of the rest; the likelihood-only ratio as information."""
    _, info = compiled(key, state, obs)
    iters = int(info.steps)
    calls = {"update": (compiled, (key, state, obs)), **pf_parts(eng, state, obs)}
    med = interleaved_medians(calls, max(5, cfg.repeats))
    floor = iters * (med["likelihood"] + med["resample"])
    rest = med["update"] - floor
    parts = {k: v * 1e3 for k, v in med.items() if k not in ("update", "likelihood", "resample")}
    profile = ", ".join(f"{k} {v:.2f} ms" for k, v in parts.items())
    figs = [ratio("pf", f"PF update / likelihood floor, N={n:.0e}", med["update"] / floor,
                  ("<=", FLOOR_TARGET), measured=f"update {med['update'] * 1e3:.3g} ms",
                  peer=f"{iters} x (likelihood {med['likelihood'] * 1e3:.3g} ms + resampling "
                  f"{med['resample'] * 1e3:.3g} ms)",
                  note=f"rest {rest * 1e3:.2f} ms; parts alone: {profile}"),
            ratio("pf", f"PF update / likelihood alone, N={n:.0e}",
                  med["update"] / (iters * med["likelihood"]), None,
                  measured=f"update {med['update'] * 1e3:.3g} ms",
                  peer=f"{iters} x likelihood {med['likelihood'] * 1e3:.3g} ms", note="information")]
    figs[0].extra.update({f"part_ms:{k}": v for k, v in parts.items()})
    return figs
