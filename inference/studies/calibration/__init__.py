"""Simulation-based calibration (SBC) of the belief engines (Talts et al. 2018).

For each replication a true object ``O`` is drawn from the prior (``models.object_prior``), touches
are simulated at a fixed grasp sequence, the engine performs its updates and ``L`` posterior
draws are taken.  If the engine's belief is the exact posterior, the rank of the true value among
the ``L`` draws is uniform on ``{0, ..., L}`` for every latent site.  An over-confident belief
(too narrow) gives a U-shaped rank histogram, a biased one a sloped histogram.

Uniformity is judged per coordinate with a *simultaneous* ECDF band (Säilynoja, Bürkner and
Vehtari 2022, "Graphical test for discrete uniformity and its applications in goodness-of-fit
evaluation and multiple sample comparison", Stat. Comput. 32:32): the ECDF of the ranks is
compared with the uniform CDF at the ``L`` points ``j/(L+1)``; each point's count is
``Binomial(R, j/(L+1))`` under uniformity, and the band's per-point level ``gamma`` is chosen by
simulating uniform ranks (fixed seed) so that the whole ECDF stays inside with probability
``1 - alpha``.  The same simulation gives a Monte Carlo p-value per coordinate.  A chi-square
test on binned ranks is reported beside it.

**Multiple testing.**  The band is simultaneous over the ECDF points of *one* site; across the
``S`` sites the verdict applies the Holm–Bonferroni step-down rule (``MULTIPLE_TESTING``) to the
ECDF p-values at the family-wise level ``alpha`` (default 0.01): a calibrated engine has *some*
site called miscalibrated at most 1% of the time, whatever ``S``.  The Holm-adjusted p-values
(``p_adjusted``; the chi-square ones too, ``chi2_p_adjusted``, reported only) are in the result,
``sbc.json``, the terminal table and the report; a site is rejected iff its adjusted p <= alpha.

**Power, and the verdict.**  A site is ``"MISCALIBRATED"`` when Holm rejects it, at any ``R``.
Otherwise it is ``"calibrated"`` only if ``R`` reaches :func:`min_replications`: the smallest
``R`` at which the test rejects a clearly miscalibrated belief with probability >= 0.8
(``POWER_TARGET``); below it the verdict is ``"inconclusive"`` (with 10 replications a posterior
with its sd halved is caught only ~27% of the time, so "no rejection" says nothing).  The
reference miscalibration is every posterior sd halved about its mean (``POWER_SD_FACTOR``; the
tests wrap an engine so and check that SBC rejects it).  Its power is computed by simulation in
NumPy, without engines (:func:`sbc_power`): if the exact posterior is ``N(m, s^2)`` the truth is
``m + s Z`` and the belief ``N(m, (s/2)^2)``, so the truth's rank among ``L`` i.i.d. belief draws is
``Binomial(L, Phi(2 Z))``, ``Z ~ N(0, 1)``.  With one site so miscalibrated and the others
calibrated, Holm rejects it whenever its p <= alpha / S (and otherwise only when a calibrated
site is also rejected, probability < alpha), so the power is ``P(p <= alpha / S)``, estimated
from 4000 simulated rank sets per ``R`` (fixed seed) with the test's own null simulation; the
smallest ``R`` is found by doubling, then bisection (the power rises with ``R`` up to
discreteness wiggles of ~0.02).  At the defaults, ``L = 99``, ``alpha = 0.01``, ``S = 3``
(the paper's model): **MIN_REPLICATIONS = 34** -- power 0.81 at ``R = 34`` (0.80 +- 0.002 with
40 000 rank sets), 0.79 at 33, 0.76 at 32, 0.67 at 30, 0.56 at 20, 0.27 at 10, >= 0.97 from
``R = 50``.  Fewer draws need more replications (``L = 19``: 55; ``L = 9``: 81, 86 with 5
sites); :func:`min_replications` computes them the same way (a few seconds, cached), and the
result records the number used and the power of the run's own ``R``.

**Mode-locking.**  SBC has little power against an MCMC sampler whose chains each lock into one
of the two theta0 modes: pooled over chains, the draws still look like the posterior.  Each
replication therefore records, per chain (MCMC chains or independent replicates), the mass of
``theta0 > 0`` under that chain's weights (``chain_mode_mass (R, C)``).  The chains of a
replication *disagree* when the spread (max - min) of those masses exceeds
``MODE_SPREAD_MAX = 0.5`` (a chain with 100 effective draws has a Monte Carlo sd of at most
0.05 in that mass, so an exact sampler essentially never gets there); the run is flagged
(``mode_disagreement``) when more than ``MODE_DISAGREEMENT_SHARE_MAX = 10%`` of the
replications disagree (``mode_disagreement_share``).  A flagged run's overall verdict is at
best ``"inconclusive"``.  A one-chain belief records ``(R, 1)`` and the share is ``None``.

SBC tests *marginal* ranks averaged over data sets: a belief that ignores the data (the prior)
also passes.  It complements, not replaces, the comparison with the grid posterior.

Jittable engines (particle filters, SMC) run all replications as one ``jit(vmap(...))`` (in
chunks of equal size, so one compilation serves all); the others (NUTS) run in a Python loop
that reports progress.

The package's modules, one job each: :mod:`.uniformity` (the ECDF test, Holm's rule, the power
and ``min_replications``), :mod:`.result` (:class:`SBCResult` and its JSON form), :mod:`.runs`
(data sets, replications, :func:`run_sbc`, and a slice of replications as a sweep unit's tidy
rows).  Their public names are this package's.
"""

from probgrasp.inference.studies.calibration.result import (
    MODE_DISAGREEMENT_SHARE_MAX,
    MODE_SITE,
    MODE_SPREAD_MAX,
    SBCResult,
)
from probgrasp.inference.studies.calibration.runs import (
    DEFAULT_GRASPS,
    merge_replication_rows,
    posterior_draws,
    ranks_of_truth,
    replication_rows,
    result_records,
    run_sbc,
    sbc_replications,
    sbc_result,
    sbc_settings,
    simulate_dataset,
)
from probgrasp.inference.studies.calibration.uniformity import (
    MIN_REPLICATIONS,
    MULTIPLE_TESTING,
    POWER_SD_FACTOR,
    POWER_TARGET,
    ecdf_uniformity_test,
    holm_adjust,
    min_replications,
    rank_histogram,
    sbc_power,
    site_verdicts,
)

__all__ = [
    "SBCResult",
    "run_sbc",
    "sbc_settings",
    "sbc_replications",
    "sbc_result",
    "replication_rows",
    "merge_replication_rows",
    "result_records",
    "simulate_dataset",
    "posterior_draws",
    "ranks_of_truth",
    "ecdf_uniformity_test",
    "rank_histogram",
    "holm_adjust",
    "sbc_power",
    "min_replications",
    "site_verdicts",
    "DEFAULT_GRASPS",
    "MIN_REPLICATIONS",
    "MULTIPLE_TESTING",
    "POWER_TARGET",
    "POWER_SD_FACTOR",
    "MODE_SITE",
    "MODE_SPREAD_MAX",
    "MODE_DISAGREEMENT_SHARE_MAX",
]
