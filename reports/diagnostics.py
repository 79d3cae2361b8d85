"""Convergence diagnostics of one belief DataTree (arviz-stats), with warning flags.

:func:`diagnose` returns the ``arviz_stats.summary`` table of the posterior draws (mean, sd,
equal-tailed interval, R-hat, bulk / tail ESS, MCSE) and a list of :class:`Flag` s:

``r_hat``            rank-normalised split R-hat > ``RHAT_MAX`` = 1.01 (Vehtari et al. 2021), only
                     where chains exist (:func:`chain_structure`: MCMC chains or independent
                     replicates; one weighted particle set has none); an undefined R-hat (a
                     chain whose draws do not vary: stuck or collapsed) is flagged too.
``ess``              bulk or tail ESS < ``ESS_MIN`` = 400 (100 per chain for 4 chains, the same
                     paper's advice) where chains exist; for weighted particles the ESS before
                     resampling, or the number of distinct ancestors, below it.
``divergences``      any NUTS divergent transition (``sample_stats.diverging``).
``weight_collapse``  the engine reported a collapse (``collapsed``) or the Kish ESS of its
                     weights fell below ``COLLAPSE_FRACTION`` = 1 % of the particles (at least
                     ``COLLAPSE_MIN`` = 5): a handful of particles carry the whole belief.
``smc_acceptance``   in some tempering step the mean MCMC acceptance is < ``SMC_ACCEPT_MIN`` =
                     0.05: the move step no longer moves particles, so resampling duplicates
                     pile up and the population degenerates (the paper's SMC has no such step;
                     0.05 is well below the 0.2-0.4 random-walk targets an adapted kernel reaches).
"""

from __future__ import annotations

from typing import NamedTuple

import arviz_stats as azs
import numpy as np
import pandas as pd
import xarray as xr

__all__ = [
    "Flag",
    "DiagnosticsResult",
    "diagnose",
    "chain_structure",
    "summary_table",
    "RHAT_MAX",
    "ESS_MIN",
    "COLLAPSE_FRACTION",
    "COLLAPSE_MIN",
    "SMC_ACCEPT_MIN",
    "CI_PROB",
    "CI_KIND",
]

RHAT_MAX = 1.01
ESS_MIN = 400
COLLAPSE_FRACTION = 0.01
COLLAPSE_MIN = 5
SMC_ACCEPT_MIN = 0.05
CI_PROB = 0.94
CI_KIND = "eti"  # equal-tailed: well defined for the two-mode theta0 posteriors of the paper
_ACCEPT_NAMES = ("acceptance_step",)  # per tempering step (engine contract extra, dims ("step",))


class Flag(NamedTuple):
    """One warning: ``code`` (see module doc), a human-readable ``message``, the ``site`` or None."""

    code: str
    message: str
    site: str | None = None


class DiagnosticsResult(NamedTuple):
    """``summary``: one row per latent site; ``flags``; ``stats``: engine-level numbers."""

    engine: str
    attempt: int
    summary: pd.DataFrame
    flags: list
    stats: dict

    @property
    def ok(self) -> bool:
        return not self.flags

    def codes(self) -> set[str]:
        return {f.code for f in self.flags}


def _sites(dt: xr.DataTree) -> list[str]:
    sites = dt.attrs.get("sites")
    if sites is None:
        return list(dt["posterior"].data_vars)
    return [str(s) for s in np.atleast_1d(sites)]


def _stats_ds(dt: xr.DataTree) -> xr.Dataset | None:
    return dt["sample_stats"].to_dataset() if "sample_stats" in dt.children else None


def chain_structure(dt: xr.DataTree) -> tuple[bool, str | None]:
    """Whether R-hat / bulk ESS / trace plots apply to this belief, and if not, why.

    They need chains: MCMC chains (``kind = "mcmc"``) or independent replicates of a weighted
    engine (``chain`` > 1).  One weighted particle set has no Markov chain (its storage order is
    the resampling's, copies side by side), and exact draws need no chain diagnostic.
    """
    kind = str(dt.attrs.get("kind", "weighted"))
    n_chains = int(dt["posterior"].sizes.get("chain", 1))
    if kind == "exact":
        return False, "exact reference draws (dense grid): independent by construction"
    if kind == "mcmc":
        return (n_chains > 1, None if n_chains > 1 else "one MCMC chain: R-hat needs two or more")
    if n_chains > 1:
        return True, None
    return False, ("one weighted particle set: no chains (R-hat and bulk ESS would read the "
                   "storage order of resampled particles); its health is the ESS before "
                   "resampling and the number of distinct ancestors")


def _recorded(ss, name):
    if ss is None or name not in ss:
        return None
    v = np.asarray(ss[name].values, float)
    v = v[np.isfinite(v)]
    return float(np.min(v)) if v.size else None


def diagnose(dt: xr.DataTree, *, ci_prob: float = CI_PROB, ci_kind: str = CI_KIND) -> DiagnosticsResult:
    """Summary table and flags for one engine's belief DataTree (``reports.datatree`` layout).

    Chain diagnostics (R-hat, bulk/tail ESS, MCSE, from ``arviz_stats.summary``) only where
    :func:`chain_structure` says chains exist; otherwise the table holds the statistics alone and
    ``stats["no_chain_diagnostics"]`` says why.  The weighted-particle numbers come from the
    engine contract's ``sample_stats`` (``ess_before_resampling``, ``distinct_ancestors``,
    ``max_weight``, ``collapsed``); only the Kish ESS of the stored weights is computed here
    (ArviZ has no function for weighted particle sets).
    """
    if "posterior" not in dt.children:
        raise ValueError("datatree: no 'posterior' group")
    sites = _sites(dt)
    chains, why_not = chain_structure(dt)
    # a chain whose draws do not vary makes arviz-stats divide by zero; the NaN it returns is
    # turned into a flag below, so NumPy's warning would only repeat it without the site
    with np.errstate(divide="ignore", invalid="ignore"):
        table = azs.summary(dt, var_names=sites, ci_prob=ci_prob, ci_kind=ci_kind, round_to="none",
                            kind="all" if chains else "stats")
    table = pd.DataFrame(table)
    flags: list[Flag] = []
    stats: dict = {"n_chains": int(dt["posterior"].sizes["chain"]),
                   "n_draws": int(dt["posterior"].sizes["draw"]),
                   "kind": str(dt.attrs.get("kind", "weighted")),
                   "chain_diagnostics": chains}
    if why_not:
        stats["no_chain_diagnostics"] = why_not

    if chains:
        for site, row in table.iterrows():
            if not np.isfinite(row["r_hat"]):
                flags.append(Flag("r_hat", f"{site}: R-hat undefined (a chain's draws do not vary: "
                                  "stuck or collapsed)", site))
            elif row["r_hat"] > RHAT_MAX:
                flags.append(Flag("r_hat", f"{site}: R-hat {row['r_hat']:.3f} > {RHAT_MAX}", site))
            low = min(row["ess_bulk"], row["ess_tail"])
            if not np.isfinite(low) or low < ESS_MIN:
                flags.append(Flag("ess", f"{site}: ESS bulk {row['ess_bulk']:.0f} / tail "
                                  f"{row['ess_tail']:.0f} < {ESS_MIN}", site))

    ss = _stats_ds(dt)
    parts = dt["particles"].to_dataset() if "particles" in dt.children else None
    n_particles = int(parts.sizes["particle"]) if parts is not None else stats["n_draws"]
    kish = []
    ess_before = _recorded(ss, "ess_before_resampling")
    if ess_before is not None:
        kish.append(ess_before)
        stats["ess_before_resampling"] = ess_before
    elif ss is not None and "ess" in ss:
        kish.append(float(np.nanmin(ss["ess"].values)))
    if parts is not None and "log_weight" in parts and int(dt.attrs.get("weighted", 1)):
        lw = parts["log_weight"].values
        kish.append(float(np.min(1.0 / np.sum(np.exp(2 * lw), axis=-1))))
    for name in ("distinct_ancestors", "distinct_particles", "max_weight"):
        v = _recorded(ss, name)
        if v is not None:
            stats[name] = v if name != "max_weight" else float(np.nanmax(ss[name].values))
    if kish:
        stats["min_kish_ess"] = min(kish)
        if min(kish) < ESS_MIN:
            what = ("ESS before resampling" if ess_before is not None and min(kish) == ess_before
                    else "Kish ESS of the weights")
            flags.append(Flag("ess", f"{what} {min(kish):.0f} < {ESS_MIN}"))
    anc = stats.get("distinct_ancestors")
    if anc is not None and anc < ESS_MIN:
        flags.append(Flag("ess", f"only {anc:.0f} distinct ancestors of {n_particles} particles"))

    collapsed = False
    for ds in (ss, parts):
        if ds is not None and "collapsed" in ds:
            collapsed |= bool(np.any(ds["collapsed"].values))
    floor = max(COLLAPSE_MIN, COLLAPSE_FRACTION * n_particles)
    if collapsed or (kish and min(kish) < floor):
        why = "engine reported a collapse" if collapsed else f"Kish ESS {min(kish):.1f} < {floor:g}"
        flags.append(Flag("weight_collapse", f"weight collapse: {why}"))
    stats["collapsed"] = collapsed

    if ss is not None and "diverging" in ss:
        n_div = int(np.sum(ss["diverging"].values))
        stats["divergences"] = n_div
        if n_div > 0:
            flags.append(Flag("divergences", f"{n_div} divergent transitions"))

    engine = str(dt.attrs.get("engine", ""))
    if ss is not None:
        for name in _ACCEPT_NAMES:
            if name not in ss or "step" not in ss[name].dims:
                continue
            da = ss[name]
            per_step = da.mean([d for d in da.dims if d != "step"]) if "step" in da.dims else da.mean()
            low = float(np.nanmin(np.atleast_1d(per_step.values)))
            stats["min_smc_acceptance"] = low
            if low < SMC_ACCEPT_MIN:
                flags.append(Flag("smc_acceptance",
                                  f"SMC acceptance {low:.3f} < {SMC_ACCEPT_MIN} in some tempering step"))
            break

    return DiagnosticsResult(engine, int(dt.attrs.get("attempt", -1)), table, flags, stats)


def summary_table(results) -> pd.DataFrame:
    """Long table: one row per (engine, attempt, site) with the summary columns and flag codes."""
    rows = []
    for r in results:
        for site, row in r.summary.iterrows():
            codes = sorted({f.code for f in r.flags if f.site in (None, site)})
            rows.append({"engine": r.engine, "attempt": r.attempt, "site": site, **row.to_dict(),
                         "flags": ", ".join(codes)})
    return pd.DataFrame(rows)
