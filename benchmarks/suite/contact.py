"""Group ``contact``: contact distances per second, JAX against the NumPy baseline."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import numpy_baseline as nb
from benchmarks.suite.inputs import paper_scenario
from benchmarks.timing import Figure, compile_and_time, figure, ratio, repeat


def bench_contact(cfg) -> list[Figure]:
    from probgrasp.sim import contact

    sc = paper_scenario()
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
    speedup = float(np.median(rates) / np.median(np_rates))
    return [
        figure("contact", f"contact evals/s (JAX jit, float32, {n:.0e} poses)", "M/s",
               [r / 1e6 for r in rates], compile_s=comp),
        figure("contact", "contact evals/s (NumPy baseline)", "M/s", [r / 1e6 for r in np_rates]),
        ratio("contact", "contact distances: JAX / NumPy evaluations per second", speedup, (">=", 40.0),
              measured=f"{np.median(rates) / 1e6:.1f} M/s",
              peer=f"NumPy {np.median(np_rates) / 1e6:.2f} M/s"),
    ]
