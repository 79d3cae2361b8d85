"""Group ``engines``: SMC, NUTS and PF-bayes on the 2-attempt data, time per attempt and
effective samples per second at equal accuracy against the grid posterior, and the
``particles`` library's tempering SMC on the same likelihood (``suite.particles_lib``)."""

from __future__ import annotations

import time
import traceback

import jax
import numpy as np

from benchmarks.suite.inputs import accuracy, paper_observations, paper_scenario
from benchmarks.suite.particles_lib import bench_particles
from benchmarks.timing import Figure, figure, unavailable
from probgrasp.inference.engines import make_engine
from probgrasp.inference.grid import grid_posterior
from probgrasp.models import get_model


def _moments(belief):
    lw = np.asarray(belief.log_weights, np.float64)
    c = lw.shape[0]
    w = np.exp(lw - np.log(np.exp(lw).sum(-1, keepdims=True))).reshape(-1) / c
    x = np.stack([np.asarray(belief.particles[s], np.float64).reshape(-1)
                  for s in ("x0", "y0", "theta0")], -1)
    mean = w @ x
    return mean, np.sqrt(w @ (x - mean) ** 2)


def bench_engines(cfg) -> list[Figure]:
    sc = paper_scenario()
    model = get_model("paper")
    obs, o = paper_observations(sc, 2)
    figs = []
    # reference posterior
    t0 = time.perf_counter()
    g = grid_posterior(model, sc, obs)
    ref_mean = np.asarray([g.mean[s] for s in ("x0", "y0", "theta0")], float)
    ref_sd = np.asarray([g.sd[s] for s in ("x0", "y0", "theta0")], float)
    ref_name = f"inference.grid ({g.n_points} cells)"
    grid_s = time.perf_counter() - t0
    figs.append(figure("engines", "grid reference posterior (2 attempts)", "s", [grid_s], note=ref_name,
                       extra={"mean": ref_mean.tolist(), "sd": ref_sd.tolist()}))

    ours = {}
    for name in cfg.engines:
        figs += _bench_engine(cfg, name, model, sc, obs, ref_mean, ref_sd, ours)

    # the particles library on the same observation, same particle count and moves
    if cfg.particles:
        figs += bench_particles(cfg, sc, o, ref_mean, ref_sd, ours)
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
        eng = make_engine(name, model, sc)
    except Exception as e:  # noqa: BLE001 - an engine failing to build is reported, not fatal
        return [unavailable("engines", label, "ms", e, target=target)]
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
            st1, _ = jax.block_until_ready(upd(jax.random.key(1), state0, obs1))
            t0 = time.perf_counter()
            # attempt 2 has the same shapes; a state whose types differ would compile again here
            upd2 = jitted.lower(jax.random.key(1), st1, obs).compile() if eng.jittable else jitted
            comp_s += time.perf_counter() - t0
            for r in range(cfg.replicates + 1):
                k1, k2 = jax.random.split(jax.random.key(200 + r))
                t0 = time.perf_counter()
                st1, _ = jax.block_until_ready(upd(k1, state0, obs1))
                t1 = time.perf_counter()
                st2, _ = jax.block_until_ready(upd2(k2, st1, obs))
                t2 = time.perf_counter()
                if r == 0:
                    continue  # warm-up (allocator, caches)
                per_attempt += [t1 - t0, t2 - t1]
                totals.append(t2 - t0)
                m, s_ = _moments(eng.belief(st2))
                means.append(m)
                sds.append(s_)
            note_extra = ""
            if eng.jittable:
                figs += _bench_one_update(cfg, name, eng, jitted, state0, obs, ref_mean, ref_sd, ours)
        ess, err, sd_err = accuracy(means, sds, ref_mean, ref_sd)
        med = float(np.median(totals))
        ours.setdefault(name, {}).update(time=med, ess=ess)
        figs.append(figure("engines", label, "ms", [t * 1e3 for t in per_attempt], compile_s=comp_s,
                           target=target, extra=extra,
                           note=f"{len(means)} replicates; worst mean error {np.median(err):.2f} grid sd, "
                           f"sd error {np.median(sd_err):.0%}" + note_extra))
        if name != "nuts":
            figs.append(figure("engines", f"{name} posterior after 2 attempts (both updates)", "ms",
                               [t * 1e3 for t in totals]))
        figs.append(figure("engines", f"{name} effective samples/s vs grid", "1/s", [ess / med],
                           note=f"ESS_acc = min_site sd^2/MSE = {ess:.0f} over {len(means)} replicates",
                           extra={"ess_acc": ess, "err_sd": err.tolist(), "sd_rel_err": sd_err.tolist()}))
    except Exception as e:  # noqa: BLE001 - report, do not stop the suite
        figs.append(Figure("engines", label, "ms", status="ERROR", target=target,
                           note=f"{type(e).__name__}: {e}"[:300]))
        traceback.print_exc()
    return figs


def _bench_one_update(cfg, name, eng, jitted, state0, obs, ref_mean, ref_sd, ours) -> list[Figure]:
    """The posterior after 2 attempts from one update with both pending (a recording given at
    once, what the particles library computes): an engine with ``joint_pending`` tempers them
    in one schedule, the others loop over them inside the call."""
    t0 = time.perf_counter()
    upd = jitted.lower(jax.random.key(1), state0, obs).compile()
    comp_s = time.perf_counter() - t0
    jax.block_until_ready(upd(jax.random.key(1), state0, obs))  # warm-up
    totals, means, sds, steps = [], [], [], []
    for r in range(cfg.replicates):
        t0 = time.perf_counter()
        st, info = jax.block_until_ready(upd(jax.random.key(300 + r), state0, obs))
        totals.append(time.perf_counter() - t0)
        m, s_ = _moments(eng.belief(st))
        means.append(m)
        sds.append(s_)
        steps.append(int(info.steps))
    ess, err, _ = accuracy(means, sds, ref_mean, ref_sd)
    med = float(np.median(totals))
    ours.setdefault(name, {}).update(one_update_time=med, one_update_ess=ess)
    how = "one tempering schedule" if eng.joint_pending else "a loop over the attempts"
    return [figure("engines", f"{name} posterior after 2 attempts, one update (both pending)", "ms",
                   [t * 1e3 for t in totals], compile_s=comp_s,
                   note=f"{how}; {np.median(steps):.0f} steps; ESS_acc {ess:.0f}, worst mean error "
                   f"{np.median(err):.2f} grid sd",
                   extra={"ess_acc": ess, "err_sd": err.tolist()})]
