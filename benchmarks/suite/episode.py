"""Group ``episode``: the paper episode end to end, against its own filter updates, and
1,000 episodes batched."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.suite.inputs import paper_scenario
from benchmarks.timing import Figure, figure, ratio, repeat
from probgrasp.inference.loop import default_batch_size, find_stable_grasp, run_episodes
from probgrasp.inference.particle_filter import PaperFilterEngine
from probgrasp.models import get_model


def bench_episode(cfg) -> list[Figure]:
    sc = paper_scenario()
    model = get_model("paper")
    eng = PaperFilterEngine(model, sc, n_particles=2000)
    t0 = time.perf_counter()
    ep = jax.block_until_ready(find_stable_grasp(jax.random.key(0), eng, model, sc))
    first = time.perf_counter() - t0
    keys = iter(jax.random.split(jax.random.key(1), 10_000))
    times = repeat(lambda: jax.block_until_ready(find_stable_grasp(next(keys), eng, model, sc)), cfg.repeats,
                   warmup=1, min_total_s=cfg.min_time)
    figs = [figure("episode", "paper episode end to end (pf-paper, N=2000, random keys)", "ms",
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
        out = jax.block_until_ready(run_episodes(ks, eng, model, sc, poses))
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
    figs.append(figure("episode", "1,000 episodes batched (run_episodes, pf-paper N=2000)", "s", samples,
                       compile_s=compile_s,
                       note=note + f"prior poses, batch_size={default_batch_size()}; truly stable "
                       f"{success:.0%}, mean attempts {attempts:.2f}"))
    return figs


def _episode_vs_updates(cfg, eng, model, sc, ep) -> list[Figure]:
    """One episode (fixed key) against its own filter updates, replayed on its recorded
    observations: what the loop adds to the filter (planning, sensing, assessment, control)."""
    n_att = int(ep.n_attempts)
    ep_times = repeat(lambda: jax.block_until_ready(find_stable_grasp(jax.random.key(0), eng, model, sc)),
                      cfg.repeats, warmup=1, min_total_s=cfg.min_time)
    upd = jax.jit(eng.update)
    # the episode's own keys (inference.loop: init from k_init, attempt t updates with the second
    # half of split(fold_in(k_loop, t))), so the replay repeats its updates exactly
    k_init, k_loop = jax.random.split(jax.random.key(0))
    state = eng.init(k_init)
    upd_medians, steps = [], []
    for t in range(n_att):
        obs_t = ep.obs.upto(t + 1)
        key = jax.random.split(jax.random.fold_in(k_loop, t))[1]
        jax.block_until_ready(upd(key, state, obs_t))
        ts = repeat(lambda key=key, state=state, obs_t=obs_t: jax.block_until_ready(upd(key, state, obs_t)),
                    cfg.repeats, warmup=1, min_total_s=cfg.min_time / 2)
        upd_medians.append(float(np.median(ts)))
        state, info = upd(key, state, obs_t)
        steps.append(int(info.steps))
    t_ep, t_upd = float(np.median(ep_times)), float(sum(upd_medians))
    same = steps == [int(s) for s in np.asarray(ep.info.steps)[:n_att]]
    per = (" + ".join(f"{u * 1e3:.2g}" for u in upd_medians) + " ms (Alg. 1 iterations "
           + "/".join(map(str, steps)) + ("" if same else ", differ from the episode's") + ")")
    return [
        figure("episode", f"paper episode, key 0 ({n_att} attempts)", "ms", [t * 1e3 for t in ep_times]),
        ratio("episode", "paper episode / its own PF updates to convergence", t_ep / t_upd, ("<=", 8.0),
              measured=f"episode {t_ep * 1e3:.3g} ms", peer=f"its {n_att} updates {per}"),
    ]
