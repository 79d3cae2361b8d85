"""Reliability of decisions in a report: stated ``P(S)`` of the final grasp against the share held.

Reads the reliability records of a closed loop (``reliability_<n|mean_p|share|se>`` with a
``bin``, :mod:`probgrasp.inference.studies.reliability`) and draws them as a table (one row per
engine and ``P(S)`` bin) and a reliability diagram (share held against mean ``P(S)`` per bin, with
2-se binomial error bars and the diagonal of a calibrated belief).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
from matplotlib.figure import Figure

from probgrasp.inference.studies.reliability import MIN_BIN_COUNT, SLACK, bin_gap
from probgrasp.reports.figures.style import ENGINE_COLORS
from probgrasp.reports.format import format_value
from probgrasp.reports.tables import _table

__all__ = ["reliability_by_engine", "reliability_table", "fig_reliability", "reliability_figure",
           "RELIABILITY_INTRO", "RELIABILITY_CAPTION"]

RELIABILITY_INTRO = (
    "Reliability of the stop decision (closed loop): per engine and bin of stated P(S), the "
    "episodes whose final grasp had a P(S) in the bin, their mean P(S) (under the final belief) "
    "and the share of simulated lifts there that held (drawn from the scenario's declared outcome "
    "model at the true pose, the event P(S) predicts), with 2 binomial se. A calibrated belief "
    f"puts the share within 2 se (+ {SLACK:g}) of the mean in every bin of at least "
    f"{MIN_BIN_COUNT} episodes.")
RELIABILITY_CAPTION = ("Share of lifts that held against the stated P(S) of the final grasp, per "
                       "P(S) bin (error bars: 2 binomial se); on the diagonal a stated probability "
                       "is the frequency of the event it predicts.")

_FIELDS = ("n", "mean_p", "share", "se")


def reliability_by_engine(records) -> dict:
    """``engine -> {bin label -> {"n", "mean_p", "share", "se"}}`` (``"overall"`` first), in
    record order; ``{}`` when the records hold no reliability table."""
    out: dict = {}
    for r in records:
        metric = r.get("metric", "")
        if not (isinstance(metric, str) and metric.startswith("reliability_") and "bin" in r):
            continue
        field = metric.removeprefix("reliability_")
        if field in _FIELDS:
            out.setdefault(r["engine"], {}).setdefault(r["bin"], {})[field] = r["value"]
    return out


def _verdict(b) -> str:
    judged, gap, ok = bin_gap(b)  # the studies' rule (inference/studies/reliability.py)
    if not judged:
        return "too few to judge"
    return "calibrated" if ok else f"off by {gap:.3f}"


def reliability_table(records) -> dict | None:
    """The reliability table (``reports.tables`` table format), or ``None`` without records."""
    data = reliability_by_engine(records)
    if not data:
        return None
    cols = [("", "engine"), ("", "P(S) bin"), ("", "episodes"), ("stated", "mean P(S)"),
            ("observed", "share held"), ("observed", "± 2 se"), ("", "verdict")]
    rows = []
    for engine, bins in data.items():
        for label, b in bins.items():
            n = int(b.get("n", 0))
            rows.append([engine, label, str(n),
                         format_value(b.get("mean_p") if n else None),
                         format_value(b.get("share") if n else None),
                         format_value(2 * b["se"] if n and b.get("se") is not None else None),
                         _verdict(b) if n else "—"])
    return _table(cols, rows, 2)


def fig_reliability(records) -> Figure | None:
    """Reliability diagram: per engine, share of lifts held against mean stated ``P(S)`` per bin."""
    data = reliability_by_engine(records)
    if not data:
        return None
    fig, ax = plt.subplots(figsize=(5.2, 4.6))
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="calibrated")
    for i, (engine, bins) in enumerate(data.items()):
        pts = [b for label, b in bins.items() if label != "overall" and b.get("n", 0) > 0]
        if not pts:
            continue
        x = [b["mean_p"] for b in pts]
        y = [b["share"] for b in pts]
        err = [2 * b["se"] for b in pts]
        ax.errorbar(x, y, yerr=err, fmt="o-", ms=4, capsize=3, lw=1.2,
                    color=ENGINE_COLORS.get(engine, f"C{i + 4}"), label=engine)
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("stated P(S) of the final grasp (bin mean)")
    ax.set_ylabel("share of lifts that held (± 2 se)")
    ax.set_title("Reliability of the stop decision")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return fig


def reliability_figure(records, fig_dir, *, force: bool = False):
    """``(path, caption)`` of the reliability diagram in ``fig_dir`` (drawn when missing or
    ``force``), or ``None`` when the records hold no reliability table."""
    from probgrasp.reports.figures.style import save_figure

    path = Path(fig_dir) / "reliability.png"
    if force or not path.exists():
        fig = fig_reliability(records)
        if fig is None:
            return None
        save_figure(fig, path)
    return path, RELIABILITY_CAPTION
