"""Convergence diagnostics of one belief DataTree (arviz-stats), with warning flags.

:func:`diagnose` returns the summary table of the belief (mean, sd and equal-tailed interval
from the *weighted particles*, by :func:`probgrasp.inference.belief.belief_summary`, the same
numbers as ``summary.json`` and the report's timeline; R-hat, bulk / tail ESS and MCSE from
``arviz_stats.summary`` of the posterior draws where chains exist), the engine-contract fields
the engine records (reduced over replicates, :data:`REDUCE`) and a list of :class:`Flag` s:

``r_hat``            rank-normalised split R-hat > ``RHAT_MAX`` = 1.01 (Vehtari et al. 2021), only
                     where chains exist (:func:`chain_structure`: MCMC chains or independent
                     replicates; one weighted particle set has none); an undefined R-hat (a
                     chain whose draws do not vary: stuck or collapsed) is flagged too.
``ess``              bulk or tail ESS < ``ESS_MIN_PER_CHAIN`` = 100 per chain (the same paper's
                     advice: 400 for 4 chains) where chains exist.
``divergences``      any NUTS divergent transition (``sample_stats.diverging``).
``weight_collapse``  weighted particles: the engine reported a collapse (``collapsed``), or the
                     ESS before resampling (where the engine records none, the Kish ESS of the
                     stored weights) or the number of distinct ancestors is below the engine
                     contract's :func:`probgrasp.inference.contract.collapse_threshold` of the
                     particle count N (1 % of N, at least 20): a handful of particles carry the
                     whole belief.
``unexplained``      the engine recorded that no particle explains the new reading.
``converged``        the engine recorded that its inner loop did not reach its goal, or (its
                     ``mixing_ess``, :mod:`probgrasp.inference.steps.mixing`) that its moves did not
                     mix: the belief is a few families of copies, whatever its ESS says.
``smc_acceptance``   in some tempering step the mean MCMC acceptance is < ``SMC_ACCEPT_MIN`` =
                     0.05: the move step no longer moves particles, so resampling duplicates
                     pile up and the population degenerates (the paper's SMC has no such step;
                     0.05 is well below the 0.2-0.4 random-walk targets an adapted kernel reaches).
"""

from __future__ import annotations

from typing import NamedTuple

import arviz_stats as azs
import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import xarray as xr

from probgrasp.inference.belief import Belief, belief_summary, flat_particles
from probgrasp.inference.contract import INFO_FIELDS, collapse_threshold
from probgrasp.inference.steps.mixing import mixing_threshold
from probgrasp.reports.format import LABELS

__all__ = [
    "Flag",
    "DiagnosticsResult",
    "diagnose",
    "chain_structure",
    "summary_table",
    "belief_of",
    "weighted_table",
    "RHAT_MAX",
    "ESS_MIN_PER_CHAIN",
    "REDUCE",
    "SMC_ACCEPT_MIN",
    "CI_PROB",
    "CI_KIND",
]

RHAT_MAX = 1.01
ESS_MIN_PER_CHAIN = 100
SMC_ACCEPT_MIN = 0.05
CI_PROB = 0.94
CI_KIND = "eti"  # equal-tailed: well defined for the two-mode theta0 posteriors of the paper
_ACCEPT_NAMES = ("acceptance_step",)  # per tempering step (engine contract extra, dims ("step",))
# how a recorded EngineInfo field of several replicates is shown: the worst replicate
REDUCE = {"log_evidence_increment": "mean", "ess_before_resampling": "min", "distinct_ancestors": "min",
          "distinct_particles": "min", "max_weight": "max", "acceptance": "min", "steps": "max",
          "unexplained": "any", "collapsed": "any", "converged": "all"}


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
    """A recorded ``sample_stats`` field reduced over replicates (:data:`REDUCE`), or None."""
    if ss is None or name not in ss:
        return None
    v = np.asarray(ss[name].values)
    how = REDUCE.get(name, "min")
    if how in ("any", "all"):
        return bool(np.any(v) if how == "any" else np.all(v))
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    if not v.size:
        return None
    return float({"mean": np.mean, "min": np.min, "max": np.max}[how](v))


def belief_of(dt: xr.DataTree) -> Belief | None:
    """The weighted particle set a belief DataTree stores (its ``particles`` group), or None."""
    if "particles" not in dt.children:
        return None
    ds = dt["particles"].to_dataset()
    c = int(ds.sizes["chain"])
    return Belief({s: jnp.asarray(ds[s].values) for s in _sites(dt)}, jnp.asarray(ds["log_weight"].values),
                  jnp.asarray(ds["log_evidence"].values).reshape(c) if "log_evidence" in ds else jnp.zeros(c),
                  jnp.asarray(ds["collapsed"].values).reshape(c) if "collapsed" in ds else jnp.zeros(c, bool))


def _weighted_quantile(x, w, q):
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][min(int(np.searchsorted(cw, q * cw[-1])), x.size - 1)])


@jax.jit
def _pooled(belief: Belief):
    # one compiled function per belief shape (eager ops would compile one executable each)
    parts, lw = flat_particles(belief)
    return belief_summary(belief), parts, lw


def weighted_table(belief: Belief, sites, ci_prob: float = CI_PROB) -> pd.DataFrame:
    """Mean, sd (:func:`probgrasp.inference.belief.belief_summary`, the numbers of
    ``summary.json``) and the equal-tailed ``ci_prob`` interval of the pooled weighted particles."""
    summ, parts, lw = jax.device_get(_pooled(belief))
    w = np.exp(np.asarray(lw, float))
    tail = (1 - ci_prob) / 2
    rows = {}
    for s in sites:
        x = np.asarray(parts[s], float)
        rows[s] = {"mean": float(summ["mean"][s]), "sd": float(summ["sd"][s]),
                   f"{CI_KIND}{int(ci_prob * 100)}_lb": _weighted_quantile(x, w, tail),
                   f"{CI_KIND}{int(ci_prob * 100)}_ub": _weighted_quantile(x, w, 1 - tail)}
    return pd.DataFrame.from_dict(rows, orient="index")


def diagnose(dt: xr.DataTree, *, ci_prob: float = CI_PROB, ci_kind: str = CI_KIND) -> DiagnosticsResult:
    """Summary table and flags for one engine's belief DataTree (``reports.datatree`` layout).

    The mean, sd and interval are the weighted particles' (:func:`weighted_table`; the posterior
    draws' where a tree stores no particles); chain diagnostics (R-hat, bulk/tail ESS, MCSE,
    from ``arviz_stats.summary`` of the draws) only where :func:`chain_structure` says chains
    exist, otherwise ``stats["no_chain_diagnostics"]`` says why.  ``stats`` holds every
    engine-contract field the engine recorded (``sample_stats``, reduced by :data:`REDUCE`);
    only the Kish ESS of the stored weights is computed here, for engines that record no ESS
    before resampling (ArviZ has no function for weighted particle sets).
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
    belief = belief_of(dt)
    if belief is not None:  # one set of numbers per belief: the weighted particles' moments
        moments = weighted_table(belief, sites, ci_prob)
        for col in moments.columns:
            if col in ("mean", "sd") or col in table.columns:  # an hdi interval stays arviz-stats'
                table[col] = moments[col]
    kind = str(dt.attrs.get("kind", "weighted"))
    flags: list[Flag] = []
    stats: dict = {"n_chains": int(dt["posterior"].sizes["chain"]),
                   "n_draws": int(dt["posterior"].sizes["draw"]),
                   "kind": kind, "chain_diagnostics": chains}
    if why_not:
        stats["no_chain_diagnostics"] = why_not

    if chains:
        ess_min = ESS_MIN_PER_CHAIN * stats["n_chains"]
        for site, row in table.iterrows():
            if not np.isfinite(row["r_hat"]):
                flags.append(Flag("r_hat", f"{site}: R-hat undefined (a chain's draws do not vary: "
                                  "stuck or collapsed)", site))
            elif row["r_hat"] > RHAT_MAX:
                flags.append(Flag("r_hat", f"{site}: R-hat {row['r_hat']:.3f} > {RHAT_MAX}", site))
            low = min(row["ess_bulk"], row["ess_tail"])
            if not np.isfinite(low) or low < ess_min:
                flags.append(Flag("ess", f"{site}: {LABELS['ess_bulk']} {row['ess_bulk']:.0f} / tail "
                                  f"{row['ess_tail']:.0f} < {ess_min} ({ESS_MIN_PER_CHAIN} per chain)", site))

    ss = _stats_ds(dt)
    records = dt.attrs.get("records")  # what the engine fills (engine contract); else what is stored
    recorded = INFO_FIELDS if records is None else [f for f in str(records).split(",") if f in INFO_FIELDS]
    if int(dt.attrs.get("attempt", -1)) == 0:
        recorded = []  # the prior: no update made it, so nothing was recorded
    stats["recorded"] = list(recorded)
    for name in recorded:
        v = _recorded(ss, name)
        if v is not None:
            stats[name] = v
    parts = dt["particles"].to_dataset() if "particles" in dt.children else None
    n_particles = int(parts.sizes["particle"]) if parts is not None else stats["n_draws"]
    if kind == "weighted":
        thr = collapse_threshold(n_particles)
        stats["collapse_threshold"] = thr
        ess_key = "ess_before_resampling"
        if stats.get(ess_key) is None and parts is not None and int(dt.attrs.get("weighted", 1)):
            lw = parts["log_weight"].values
            ess_key, stats["kish_ess"] = "kish_ess", float(np.min(1.0 / np.sum(np.exp(2 * lw), axis=-1)))
        why = []
        if stats.get(ess_key) is not None and stats[ess_key] < thr:
            why.append(f"{LABELS[ess_key]} {stats[ess_key]:.1f} < {thr:g}")
        anc = stats.get("distinct_ancestors")
        if anc is not None and anc < thr:
            why.append(f"{anc:.0f} {LABELS['distinct_ancestors']} < {thr:g}")
        collapsed = bool(_recorded(ss, "collapsed"))
        if parts is not None and "collapsed" in parts:
            collapsed |= bool(np.any(parts["collapsed"].values))
        if why or (collapsed and not stats.get("unexplained")):
            what = "; ".join(why) if why else "the engine reported a collapse"
            flags.append(Flag("weight_collapse", f"weight collapse: {what} (collapse threshold of "
                              f"{n_particles} particles: 1% of N, at least 20)"))
    if stats.get("unexplained"):
        flags.append(Flag("unexplained", f"{LABELS['unexplained']}: no particle explains the new "
                          "reading (the engine's 'unexplained')"))
    if stats.get("converged") is False:
        steps = stats.get("steps")
        mixing = _recorded(ss, "mixing_ess")  # the sequential engines' mixing check, when it ran
        if mixing is not None and mixing < mixing_threshold(n_particles):
            stats["mixing_ess"] = mixing
            what = (f"the moves did not mix: {mixing:.0f} effective family draws < "
                    f"{mixing_threshold(n_particles):g} (inference.steps.mixing)")
        else:
            what = "the engine's inner loop did not converge"
        flags.append(Flag("converged", what
                          + (f" ({LABELS['steps']}: {steps:.0f})" if steps is not None else "")))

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
