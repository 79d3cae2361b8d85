"""Throughput of :func:`sim.contact` (issue #6): ``python -m benchmarks.bench_contact [--n 4000000]``.

A developer tool, not part of the package API (the benchmark suite is ``benchmarks/``).  Times
``jit(contact)`` over ``n`` object poses with one grasp, float32, ``block_until_ready``, and
reports the median over repeats in wall time and per CPU-second of this process (the latter is
steadier on a shared machine), against the vectorised NumPy baseline of ``benchmarks``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _time(fn, repeats):
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)), float(np.median(cpu)), float(np.min(wall))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4_000_000)
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from probgrasp.sim.contact import contact
    from probgrasp.sim.shapes import ConvexPolygon, ParallelJawGripper, Rectangle

    n = args.n
    rng = np.random.default_rng(0)
    poses_np = np.stack([rng.normal(0, 0.3, n), rng.normal(0, 0.3, n), rng.normal(0, 6, n)], -1)
    poses_np = poses_np.astype(np.float32)
    poses, grasp = jnp.asarray(poses_np), jnp.zeros(3, jnp.float32)
    grip = ParallelJawGripper(2.0, 4.0)
    rect = Rectangle(6.0, 2.0)
    poly = ConvexPolygon(tuple(map(tuple, np.asarray(rect.vertices()).tolist())))
    rows = []
    for name, shape in (("rectangle", rect), ("polygon (4 vertices)", poly)):
        f = jax.jit(lambda g, p, s=shape: contact(s, grip, g, p))
        jax.block_until_ready(f(grasp, poses))
        wall, cpu, best = _time(lambda f=f: jax.block_until_ready(f(grasp, poses)), args.repeats)
        rows.append((name, wall, cpu, best))
    try:
        from benchmarks import numpy_baseline as nb
        from probgrasp.models import Scenario

        params = nb.params_from_scenario(Scenario())
        m = min(n, 1_000_000)
        np_wall, np_cpu, _ = _time(lambda: nb.contact(params, np.zeros(3, np.float32), poses_np[:m]), 3)
        np_wall, np_cpu = np_wall * n / m, np_cpu * n / m
    except ImportError:
        np_wall = np_cpu = None
    print(f"contact throughput, n = {n:,} poses, one grasp, float32, median of {args.repeats}")
    for name, wall, cpu, best in rows:
        line = (f"  {name:22s} {n / wall / 1e6:8.1f} M/s wall (best {n / best / 1e6:6.1f})"
                f"  {n / cpu / 1e6:8.1f} M/cpu-s")
        if np_wall:
            line += f"   x{np_wall / wall:5.1f} NumPy"
        print(line)
    if np_wall:
        print(f"  {'numpy baseline':22s} {n / np_wall / 1e6:8.2f} M/s wall"
              f"{'':14s}  {n / np_cpu / 1e6:8.2f} M/cpu-s")


if __name__ == "__main__":
    main()
