"""How much memory a run needs and how much there is: the commands refuse a run that would not
fit before any work (:func:`estimate_memory_bytes` against :func:`available_memory_bytes`)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["estimate_memory_bytes", "available_memory_bytes", "belief_size", "host_devices",
           "memory_shortfall"]


def estimate_memory_bytes(scenario, engine_name: str, n_particles: int, *, populations: int = 1,
                          planning: bool = True, draws: int = 0, beliefs: int | None = None) -> int:
    """An upper bound on the memory a run holds at once beyond the process's own, in bytes.

    ``N * P * (4 (M + 4 L + 2 A + 8 S + 8) + 56 B (S + 2))`` with

    * ``N`` particles of one population (``n_particles``: the size of the engine's belief, e.g.
      ``chains * samples`` draws for NUTS whatever the particle count), ``P`` populations
      held at once (``populations``: vmapped
      replicates or episodes side by side);
    * float32 device work arrays (4 bytes each): ``M = planner.n_particles`` when the run plans
      grasps (``planning``; Alg. 2 evaluates ``P(S|G, O)`` for its ``M`` candidates against
      every particle, an ``(M, N)`` array), ``4 L`` for ``L = draws`` posterior draws
      (categorical sampling holds ``(L, N)`` Gumbel noise and its arg-max work), and
      ``2 A + 8 S + 8`` for the engine itself (jitter, log-likelihoods, contact distances,
      resampling indices, proposals), ``A = loop.max_attempts``, ``S`` latent sites;
    * the ``B`` beliefs kept (``beliefs``, default ``A + 1``: the episode's), each ``S`` sites, a
      log-weight and an ancestor index per particle: float32 on the device and on the host and
      up to six float64 copies while they become DataTrees, files, figures and the report
      (``2 x 4 + 6 x 8 = 56`` bytes a value).

    Measured on the paper (``S = 3``, ``A = 6``, ``M = 500``): the compiled episodes of
    ``pf-paper``, ``pf-bayes`` and ``smc`` (RMH and HMC kernels; also the unknown-size model)
    hold 2.1-2.2 kB per particle (XLA's memory analysis: temporaries plus outputs), and
    ``probgrasp demo --particles 200000`` peaked 3.6 kB per particle above the 2000-particle run;
    the bound is 4.1 kB (``4 * 544 + 56 * 35 = 4136`` bytes).  The grid's lattice and NUTS's
    per-chain state do not scale with ``N`` and are left out.
    """
    from probgrasp.models import get_model, latent_sites

    s = len(latent_sites(get_model(scenario.model), scenario))
    a = scenario.loop.max_attempts
    b = a + 1 if beliefs is None else beliefs
    m = scenario.planner.n_particles if planning else 0
    per_particle = 4 * (m + 4 * draws + 2 * a + 8 * s + 8) + 56 * b * (s + 2)
    return int(n_particles) * int(populations) * per_particle


def available_memory_bytes() -> int | None:
    """Memory this process may still take: ``MemAvailable`` (``/proc/meminfo``, else free pages
    from ``sysconf``), capped by a cgroup limit less its usage; ``None`` when unknown."""
    found = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                found.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    if not found:
        try:
            found.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            pass
    for limit, usage in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                         ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                          "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            cap = int(Path(limit).read_text().strip())  # "max" (no limit) fails here
            if cap < 2**60:
                found.append(max(cap - int(Path(usage).read_text().strip()), 0))
        except (OSError, ValueError):
            pass
    return min(found) if found else None


def memory_shortfall(scenario, runs) -> str | None:
    """Why the runs would not fit, or None: ``runs`` is ``[(engine name, engine,
    estimate_memory_bytes keywords), ...]``; the largest estimate is compared with
    :func:`available_memory_bytes` (unknown: they fit).  The words name the particles, so that
    the caller prefixes the option or field that set them."""
    avail = available_memory_bytes()
    if avail is None:
        return None
    worst = None
    for name, engine, kw in runs:
        n = belief_size(engine)
        est = estimate_memory_bytes(scenario, name, n, **kw)
        if worst is None or est > worst[0]:
            worst = (est, name, n)
    if worst is None or worst[0] <= avail:
        return None
    est, name, n = worst
    return (f"{n} particles ({name}) need an estimated {est / 2**30:.1f} GiB of memory, but only "
            f"{avail / 2**30:.1f} GiB available; use fewer particles")


def belief_size(engine) -> int:
    """Particles (or draws) in the engine's belief, from its shape alone: ``jax.eval_shape``
    traces ``init``/``belief`` without allocating (asked of the engine, never by its name)."""
    import math

    import jax

    shape = jax.eval_shape(lambda: engine.belief(engine.init(jax.random.key(0))).log_weights).shape
    return math.prod(shape)


def host_devices() -> int:
    """Episodes a CPU closed loop runs side by side (the host device count in ``XLA_FLAGS``)."""
    from probgrasp.jaxconfig import DEVICE_FLAG

    for tok in os.environ.get("XLA_FLAGS", "").split():
        if tok.startswith(DEVICE_FLAG + "="):
            try:
                return max(int(tok.split("=", 1)[1]), 1)
            except ValueError:
                break
    return 1
