"""Simulation-based calibration: rank histograms and ECDF-difference plots of an SBC result."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np


def plot_sbc(result, path, *, bins: int | None = None):
    """Rank histograms (top) and ECDF-difference plots with the simultaneous band (bottom).

    The histogram's grey band is the pointwise 99% binomial range of a bin count; the ECDF
    panel's band is the simultaneous ``1 - alpha`` band of one site.  Each title gives the
    site's verdict (Holm over the sites, inconclusive below the power minimum) with its raw and
    Holm-adjusted p-values.
    """
    from scipy import stats

    from probgrasp.inference.studies.calibration import SBCResult, ecdf_uniformity_test, rank_histogram

    if isinstance(result, dict):
        result = SBCResult.from_dict(result)
    sites = result.sites
    test = ecdf_uniformity_test(result.ranks, result.num_draws, alpha=result.alpha,
                                n_sim=result.null_sims)
    fig, axes = plt.subplots(2, len(sites), figsize=(3.2 * len(sites), 5.6), squeeze=False)
    r = result.replications
    for i, s in enumerate(sites):
        edges, counts, _ = rank_histogram(result.ranks[:, i], result.num_draws, bins)
        p_bin = np.diff(edges) / (result.num_draws + 1)
        lo, hi = stats.binom.ppf(0.005, r, p_bin), stats.binom.ppf(0.995, r, p_bin)
        ax = axes[0, i]
        ax.bar(edges[:-1], counts, width=np.diff(edges), align="edge", color="C0", alpha=0.8)
        ax.fill_between(edges, np.r_[lo, lo[-1]], np.r_[hi, hi[-1]], step="post", color="0.6",
                        alpha=0.35, lw=0)
        ax.set_title(f"{s}: {result.verdicts[s]}\n(p={result.p_values[s]:.3g}, "
                     f"Holm {result.p_adjusted[s]:.3g})", fontsize=9)
        ax.set_xlabel("rank of true value")
        ax = axes[1, i]
        z = test["z"]
        ax.fill_between(z, test["lower"] - z, test["upper"] - z, step="mid", color="0.6", alpha=0.35,
                        lw=0)
        ax.step(z, test["ecdf"][i] - z, where="mid",
                color="C3" if result.verdicts[s] == "MISCALIBRATED" else "C0")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel("fractional rank")
    axes[0, 0].set_ylabel("count")
    axes[1, 0].set_ylabel("ECDF - uniform")
    fig.suptitle(f"SBC {result.engine} on {result.scenario}, {len(result.grasps)} attempt(s), "
                 f"R={r}, L={result.num_draws}, {100 * (1 - result.alpha):g}% simultaneous band per "
                 f"site, Holm over sites; verdict {result.verdict}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
