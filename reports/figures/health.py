"""The health of each engine's beliefs: ESS (or distinct ancestors) per attempt and the
tempering schedule, read from the engine contract's sample stats, never engine names."""

from __future__ import annotations

import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np
from matplotlib.figure import Figure

from probgrasp.inference.contract import collapse_threshold
from probgrasp.models import POSE_SITES
from probgrasp.reports.belief_trees import is_exact
from probgrasp.reports.figures.style import engine_color
from probgrasp.reports.format import LABELS

_TEMPER_NAMES = ("tempering", "tempering_param", "lmbda", "lambda", "beta", "temperature",
                 "tempering_schedule")


def _stat_min(dt, key):
    if "sample_stats" not in dt.children or key not in dt["sample_stats"]:
        return None
    v = np.asarray(dt["sample_stats"][key].values, float)
    v = v[np.isfinite(v)]
    return float(v.min()) if v.size else None


def _ess_bulk(dt) -> float:
    import arviz_stats as azs

    ess = azs.ess(dt, var_names=[s for s in POSE_SITES if s in dt["posterior"]], method="bulk")
    return float(min(ess[v].values.min() for v in ess.data_vars))


def _ess_series(dt) -> dict:
    """``label -> value`` of what tells one belief's health (empty for exact engines and for
    the prior, which no update produced): the engine contract's ESS before resampling and
    distinct ancestors where recorded, else (MCMC) the arviz-stats bulk ESS, else the Kish ESS
    of the stored weights."""
    if is_exact(dt) or int(dt.attrs.get("attempt", 1)) == 0:
        return {}
    out = {}
    for key in ("ess_before_resampling", "distinct_ancestors"):
        v = _stat_min(dt, key)
        if v is not None:
            out[LABELS[key]] = v
    if not out:
        if str(dt.attrs.get("kind", "")) == "mcmc":
            out["bulk ESS"] = _ess_bulk(dt)
        elif int(dt.attrs.get("weighted", 0)) and "particles" in dt.children:
            lw = dt["particles"]["log_weight"].values
            out[LABELS["kish_ess"]] = float(np.min(1 / np.sum(np.exp(2 * lw), -1)))
    return out


def _tempering(dt):
    if "sample_stats" not in dt.children:
        return None
    ss = dt["sample_stats"]
    for key in _TEMPER_NAMES:
        if key in ss:
            v = np.asarray(ss[key].values, float)
            return v.reshape(-1, v.shape[-1])[0] if v.ndim > 1 else v.reshape(-1)
    return None


def ess_panels(runs: dict) -> tuple[bool, bool]:
    """``(has_ess, has_tempering)``: whether :func:`ess_tempering` has anything to draw in each
    panel (an ESS needs a non-exact engine with an attempt; a schedule a ``tempering``
    sample stat). Reads the trees' kinds and sample stats, never engine names."""
    has_ess = any(_ess_series(dt) for dts in runs.values() for dt in dts)
    has_temper = any(_tempering(dt) is not None for dts in runs.values() for dt in dts)
    return has_ess, has_temper


_ESS_STYLE = {LABELS["ess_before_resampling"]: "o-", LABELS["distinct_ancestors"]: "^:", "bulk ESS": "s--",
              LABELS["kish_ess"]: "d-"}


def ess_tempering(runs: dict) -> Figure:
    """ESS per attempt for every engine and the tempering schedule per attempt.

    ``runs``: engine name -> list of belief DataTrees ordered by attempt. Weighted engines
    show the ESS before resampling and the distinct ancestors they record (the Kish ESS of
    the stored, resampled weights is always N and says nothing); MCMC engines the arviz-stats
    bulk ESS (dashed); exact engines and the prior are left out. The schedule panel is drawn
    for every tree with a ``tempering`` sample stat (any engine); a panel with nothing to draw
    is left out (``ValueError`` when both are empty).
    """
    has_ess, has_temper = ess_panels(runs)
    if not (has_ess or has_temper):
        raise ValueError("ess_tempering: no engine recorded an ESS or a tempering schedule")
    n_panels = int(has_ess) + int(has_temper)
    fig, axes = plt.subplots(1, n_panels, figsize=(5 * n_panels, 3.4), squeeze=False)
    panels = list(axes[0])
    a = panels.pop(0) if has_ess else None
    b = panels.pop(0) if has_temper else None
    thresholds = set()
    for i, (name, dts) in enumerate(runs.items()):
        if a is not None:
            series: dict[str, tuple[list, list]] = {}
            for dt in dts:
                for label, v in _ess_series(dt).items():
                    ts, vs = series.setdefault(label, ([], []))
                    ts.append(int(dt.attrs.get("attempt", 0)))
                    vs.append(max(v, 0.5))  # log axis
            if series and any(str(dt.attrs.get("kind", "")) == "weighted" for dt in dts):
                thresholds |= {collapse_threshold(int(dt["particles"].sizes["particle"]))
                               for dt in dts if "particles" in dt.children}
            for label, (ts, vs) in series.items():
                a.plot(ts, vs, _ESS_STYLE.get(label, "o-"), color=engine_color(name, i),
                       label=f"{name}: {label}")
        if b is not None:
            for dt in dts:
                v = _tempering(dt)
                if v is not None and v.size:
                    tt = int(dt.attrs.get("attempt", 0))
                    b.plot(np.arange(1, v.size + 1), v, ".-", label=f"{name} attempt {tt}")
    if a is not None:
        for thr in sorted(thresholds):  # the engine contract's collapse threshold of N particles
            a.axhline(thr, color="grey", ls=":", label=f"collapse threshold {thr:g}")
        a.set_xlabel("attempt")
        a.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        a.set_ylabel("particles (min over replicates)")
        a.set_yscale("log")
        a.legend(fontsize=7)
        a.set_title("effective sample size")
    if b is not None:
        b.set_xlabel("tempering step")
        b.set_ylabel("inverse temperature")
        b.set_ylim(-0.02, 1.05)
        b.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        b.legend(fontsize=7)
        b.set_title("tempering schedule")
    fig.tight_layout()
    return fig
