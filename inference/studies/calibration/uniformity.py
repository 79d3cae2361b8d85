"""The uniformity test of SBC ranks, the multiple-testing rule across sites, and the power that
a "calibrated" verdict requires (the derivations: :mod:`probgrasp.inference.studies.calibration`).
"""

from __future__ import annotations

import functools

import numpy as np
from scipy import stats

__all__ = ["ecdf_uniformity_test", "rank_histogram", "holm_adjust", "site_verdicts", "sbc_power",
           "min_replications", "MIN_REPLICATIONS", "MULTIPLE_TESTING", "MULTIPLE_TESTING_TEXT",
           "POWER_TARGET", "POWER_SD_FACTOR"]

#: Multiple-testing rule across sites (family-wise level ``alpha``): Holm–Bonferroni step-down.
MULTIPLE_TESTING = "holm"
MULTIPLE_TESTING_TEXT = "Holm–Bonferroni over the sites, family-wise"
#: The power that ``"calibrated"`` requires, against a belief with every sd times ``POWER_SD_FACTOR``.
POWER_TARGET = 0.8
POWER_SD_FACTOR = 0.5
#: :func:`min_replications` at ``L = 99``, ``alpha = 0.01``, 3 sites (derivation: module docstring).
MIN_REPLICATIONS = 34
_BAND_SEED = 20221  # the null simulation of ecdf_uniformity_test


# --- uniformity ------------------------------------------------------------------------------


def _ecdf_counts(ranks, num_draws):
    """``#(rank < j)`` for ``j = 1..L``: the ECDF (times R) at ``z_j = j / (L + 1)``; ranks ``(..., R)``."""
    ranks = np.asarray(ranks, int)
    hist = np.apply_along_axis(np.bincount, -1, ranks, minlength=num_draws + 1)
    return np.cumsum(hist, -1)[..., :num_draws]


def _gamma_of(counts, r, z):
    """Smallest two-sided pointwise tail probability along the ECDF: in-band iff ``> gamma``."""
    lo = stats.binom.cdf(counts, r, z)
    hi = stats.binom.sf(counts - 1, r, z)
    return np.min(np.minimum(1.0, 2 * np.minimum(lo, hi)), -1)


@functools.lru_cache(maxsize=32)
def _null_gammas(r: int, num_draws: int, n_sim: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    hist = rng.multinomial(r, np.full(num_draws + 1, 1.0 / (num_draws + 1)), size=n_sim)
    counts = np.cumsum(hist, -1)[:, :num_draws]
    z = np.arange(1, num_draws + 1) / (num_draws + 1)
    return np.sort(_gamma_of(counts, r, z))


def ecdf_uniformity_test(ranks, num_draws: int, *, alpha: float = 0.01, n_sim: int = 5000,
                         seed: int = 20221) -> dict:
    """Simultaneous ECDF test of discrete uniformity of ranks on ``{0..L}`` (Säilynoja et al. 2022).

    Parameters
    ----------
    ranks : array ``(R,)`` or ``(R, S)``
    num_draws : int
        ``L``.
    alpha : float
        Simultaneous false-alarm rate per column.
    n_sim, seed : int
        Uniform-rank simulations that calibrate the band (fixed seed: the band is reproducible).

    Returns
    -------
    dict with ``p_value (S,)`` (Monte Carlo, ``(1 + #null <= obs) / (1 + n_sim)``), ``gamma``
    (the per-point level giving ``1 - alpha`` simultaneous coverage), ``z (L,)``, band
    ``lower``/``upper (L,)`` as ECDF fractions, ``ecdf (S, L)`` and ``chi2_p (S,)``.
    """
    ranks = np.asarray(ranks, int)
    if ranks.ndim == 1:
        ranks = ranks[:, None]
    if ranks.min() < 0 or ranks.max() > num_draws:
        raise ValueError(f"ranks: must lie in 0..{num_draws}")
    r = ranks.shape[0]
    z = np.arange(1, num_draws + 1) / (num_draws + 1)
    counts = _ecdf_counts(ranks.T, num_draws)  # (S, L)
    obs_gamma = _gamma_of(counts, r, z)
    null = _null_gammas(r, num_draws, n_sim, seed)
    p_value = (1 + np.searchsorted(null, obs_gamma, side="right")) / (1 + n_sim)
    gamma = float(np.quantile(null, alpha))
    k = np.arange(r + 1)[None, :]
    inside = np.minimum(1.0, 2 * np.minimum(stats.binom.cdf(k, r, z[:, None]),
                                              stats.binom.sf(k - 1, r, z[:, None]))) > gamma
    lower = np.argmax(inside, 1) / r
    upper = (r - np.argmax(inside[:, ::-1], 1)) / r
    chi2_p = np.array([_chi2_binned(ranks[:, s], num_draws) for s in range(ranks.shape[1])])
    return {"p_value": p_value, "gamma": gamma, "z": z, "lower": lower, "upper": upper,
            "ecdf": counts / r, "chi2_p": chi2_p, "obs_gamma": obs_gamma}


def rank_histogram(ranks, num_draws: int, bins: int | None = None):
    """``(edges, counts, expected)``: ranks in ``bins`` near-equal groups of the ``L+1`` values.

    ``bins`` defaults to the largest divisor of ``L+1`` that is <= 20 and leaves >= 5 expected
    counts per bin when possible, so every bin covers the same number of rank values.
    """
    ranks = np.asarray(ranks, int)
    n_values = num_draws + 1
    if bins is None:
        divisors = [b for b in range(1, min(20, n_values) + 1) if n_values % b == 0]
        ok = [b for b in divisors if ranks.size / b >= 5]
        bins = max(ok or divisors[:1])
    edges = np.round(np.linspace(0, n_values, bins + 1)).astype(int)
    counts = np.array([np.sum((ranks >= a) & (ranks < b)) for a, b in zip(edges[:-1], edges[1:],
                                                                            strict=True)])
    expected = ranks.size / bins if n_values % bins == 0 else float("nan")
    return edges, counts, expected


def _chi2_binned(ranks, num_draws):
    edges, counts, _ = rank_histogram(ranks, num_draws)
    widths = np.diff(edges)
    expected = ranks.size * widths / (num_draws + 1)
    if len(counts) < 2:
        return 1.0
    return float(stats.chisquare(counts, expected).pvalue)


# --- multiple testing, power and the verdict ---------------------------------------------------


def holm_adjust(p_values) -> np.ndarray:
    """Holm–Bonferroni step-down adjusted p-values (reject site ``s`` at level ``alpha`` iff
    ``adjusted[s] <= alpha``; family-wise error <= ``alpha`` under any dependence)."""
    p = np.asarray(p_values, float).reshape(-1)
    m = p.size
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adj
    return out


def site_verdicts(p_values, replications: int, alpha: float, min_reps: int | None):
    """``(adjusted (S,), verdicts [S])``: Holm-rejected -> ``"MISCALIBRATED"``; otherwise
    ``"calibrated"`` when ``replications >= min_reps``, else ``"inconclusive"``."""
    adjusted = holm_adjust(p_values)
    powered = min_reps is not None and replications >= min_reps
    verdicts = ["MISCALIBRATED" if a <= alpha else ("calibrated" if powered else "inconclusive")
                for a in adjusted]
    return adjusted, verdicts


def sbc_power(replications: int, num_draws: int = 99, *, alpha: float = 0.01, n_sites: int = 3,
              sd_factor: float = POWER_SD_FACTOR, n_sim: int = 4000, null_sims: int = 5000,
              seed: int = 20240) -> float:
    """Probability that SBC at ``R = replications`` rejects a site whose belief has its sd times
    ``sd_factor`` (the others calibrated), under Holm over ``n_sites`` at ``alpha``.

    Simulated in NumPy without engines: the truth's rank among ``L`` i.i.d. draws of a belief
    ``N(m, (sd_factor s)^2)`` when the exact posterior is ``N(m, s^2)`` is
    ``Binomial(L, Phi(Z / sd_factor))``.  Holm rejects that site whenever its p <= alpha /
    n_sites (a lower bound, exact up to < alpha); the p-values are the test's own (same null
    simulation).  ``n_sim`` rank sets, fixed ``seed``: Monte Carlo sd <= 0.5 / sqrt(n_sim).
    """
    r, L = int(replications), int(num_draws)
    rng = np.random.default_rng([seed, r, L])
    ranks = rng.binomial(L, stats.norm.cdf(rng.standard_normal((n_sim, r)) / sd_factor))
    hist = np.bincount((ranks + (L + 1) * np.arange(n_sim)[:, None]).ravel(),
                       minlength=n_sim * (L + 1)).reshape(n_sim, L + 1)
    counts = np.cumsum(hist, -1)[:, :L]
    z = np.arange(1, L + 1) / (L + 1)
    null = _null_gammas(r, L, null_sims, _BAND_SEED)
    p = (1 + np.searchsorted(null, _gamma_of(counts, r, z), side="right")) / (1 + null_sims)
    return float(np.mean(p <= alpha / n_sites))


#: min_replications at settings already derived (checked against the simulation by a slow test)
_KNOWN_MIN_REPLICATIONS = {(99, 0.01, 3, POWER_SD_FACTOR, POWER_TARGET, 5000): MIN_REPLICATIONS}


@functools.lru_cache(maxsize=64)
def min_replications(num_draws: int = 99, alpha: float = 0.01, n_sites: int = 3, *,
                     sd_factor: float = POWER_SD_FACTOR, target: float = POWER_TARGET,
                     null_sims: int = 5000, max_replications: int = 4096) -> int | None:
    """Smallest ``R`` whose :func:`sbc_power` reaches ``target`` (doubling from 8, then bisection).

    ``None`` when even ``max_replications`` falls short (e.g. ``L = 1``: 0/1 ranks cannot see a
    narrow belief, or too few null simulations to resolve ``alpha / n_sites``).  Deterministic;
    the defaults give :data:`MIN_REPLICATIONS`.
    """
    key = (int(num_draws), float(alpha), int(n_sites), float(sd_factor), float(target), int(null_sims))
    if key in _KNOWN_MIN_REPLICATIONS:
        return _KNOWN_MIN_REPLICATIONS[key]
    return _search_min_replications(*key, max_replications)


def _search_min_replications(num_draws, alpha, n_sites, sd_factor, target, null_sims,
                             max_replications=4096):
    def ok(r):
        return sbc_power(r, num_draws, alpha=alpha, n_sites=n_sites, sd_factor=sd_factor,
                         null_sims=null_sims) >= target

    lo, hi = 1, 8
    while not ok(hi):
        if hi >= max_replications:
            return None
        lo, hi = hi, min(2 * hi, max_replications)
    while hi - lo > 1:  # ok(hi), not ok(lo) (lo = 1 stands for "R < 2 is not allowed")
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return max(hi, 2)

