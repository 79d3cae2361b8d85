"""What the benchmark groups measure on: the paper scenario, its observations, and the
accuracy yardstick (effective samples from the error against the grid posterior)."""

from __future__ import annotations

import numpy as np

from benchmarks import particles_env
from probgrasp.models import Observations, Scenario


def paper_scenario() -> Scenario:
    """The paper's scenario (the defaults)."""
    return Scenario()


def paper_observations(scenario, n_attempts):
    """``(Observations, arrays)`` of the paper's first ``n_attempts`` measurements
    (``particles_env.paper_observation``), the arrays as the baselines read them."""
    o = particles_env.paper_observation(scenario, n_attempts)
    return Observations.from_arrays(o["grasps"], o["distances"], o["touched"],
                                    capacity=scenario.loop.max_attempts), o


def accuracy(means, sds, ref_mean, ref_sd):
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
