"""Reliability of decisions: the stated ``P(S)`` of a grasp against the share of its lifts that held.

Every closed-loop output (``compare``, the closed-loop study and sweep, ``benchmarks/planners.py``)
scores the grasp an episode ends with: its ``P(S)`` under the final belief (the probability the
package states) against the simulated lift at the true pose (:func:`probgrasp.inference.loop.simulated_lift`,
drawn from the same declared outcome model).  If the belief is the posterior, the lift holds with
probability ``P(S)`` whatever rule chose to stop there, so in every bin of stated ``P(S)`` the share
that held should match the bin's mean ``P(S)`` within its binomial error.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["RELIABILITY_EDGES", "reliability", "reliability_records", "miscalibrated_bins",
           "bin_gap", "final_p_stable", "MIN_BIN_COUNT", "SLACK"]

#: P(S) bins: everything below the paper's 0.5 threshold in one, then bins of 0.1
RELIABILITY_EDGES = (0.0, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
MIN_BIN_COUNT = 40  # bins with fewer episodes are shown but not judged
SLACK = 0.02  # allowed |share - mean P(S)| beyond 2 binomial se (the belief is approximate)


def final_p_stable(p_stable, n_attempts):
    """``P(S)`` of each episode's final grasp: ``p_stable (E, A)`` at attempt ``n_attempts - 1``."""
    p, n = np.asarray(p_stable, float), np.asarray(n_attempts, int)
    return p[np.arange(n.size), np.maximum(n - 1, 0)]


def _bin(p, held):
    n = int(p.size)
    if n == 0:  # None, not NaN: the records and summaries are strict JSON
        return {"n": 0, "mean_p": None, "share": None, "se": None}
    share = float(np.mean(held))
    mean_p = float(np.mean(p))
    # the binomial se of the share at the stated probability (the null: calibrated)
    se = math.sqrt(max(mean_p * (1 - mean_p), 1e-12) / n)
    return {"n": n, "mean_p": mean_p, "share": share, "se": se}


def reliability(p_stated, held, edges=RELIABILITY_EDGES) -> dict:
    """``{"overall": bin, "bins": [bin ...]}`` with ``bin = {"lo", "hi", "n", "mean_p", "share",
    "se"}``: per bin of stated ``P(S)`` the number of episodes, their mean ``P(S)``, the share whose
    lift held and the binomial se of that share."""
    p, h = np.asarray(p_stated, float).ravel(), np.asarray(held, bool).ravel()
    if p.shape != h.shape:
        raise ValueError(f"reliability: {p.size} stated probabilities for {h.size} outcomes")
    idx = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, len(edges) - 2)
    bins = [{"lo": edges[i], "hi": edges[i + 1], **_bin(p[idx == i], h[idx == i])}
            for i in range(len(edges) - 1)]
    return {"overall": _bin(p, h), "bins": bins}


def bin_gap(b: dict, *, min_count: int = MIN_BIN_COUNT, slack: float = SLACK):
    """``(judged, gap, ok)`` of one bin: judged when it holds at least ``min_count`` episodes;
    ``gap = |share - mean P(S)|``; ok when the gap is at most ``2 se + slack``."""
    if not b.get("n") or b["n"] < min_count:
        return False, None, None
    gap = abs(b["share"] - b["mean_p"])
    return True, gap, gap <= 2 * b["se"] + slack


def miscalibrated_bins(table: dict, *, min_count: int = MIN_BIN_COUNT, slack: float = SLACK,
                       overall_tol: float = 0.03) -> list[str]:
    """The bins (and ``"overall"``) whose share misses the mean ``P(S)`` by more than ``2 se +
    slack`` (bins of at least ``min_count`` episodes, :func:`bin_gap`) or ``overall_tol``
    (overall); ``[]`` when calibrated."""
    verdicts = [(b, bin_gap(b, min_count=min_count, slack=slack)) for b in table["bins"]]
    bad = [f"{b['lo']:.1f}-{b['hi']:.1f}" for b, (judged, _, ok) in verdicts if judged and not ok]
    o = table["overall"]
    if o["n"] and abs(o["share"] - o["mean_p"]) > overall_tol:
        bad.append("overall")
    return bad


def reliability_records(table: dict, **tag) -> list[dict]:
    """The table as tidy records ``{**tag, "metric": "reliability_<field>", "bin": "lo-hi",
    "value"}`` (``bin = "overall"`` for all episodes), as the comparison records its metrics."""
    out = []
    for b in [{"label": "overall", **table["overall"]}] + [
            {"label": f"{b['lo']:.1f}-{b['hi']:.1f}", **b} for b in table["bins"]]:
        for f in ("n", "mean_p", "share", "se"):
            if b[f] is not None:  # an empty bin records its count only
                out.append({**tag, "metric": f"reliability_{f}", "bin": b["label"], "value": float(b[f])})
    return out
