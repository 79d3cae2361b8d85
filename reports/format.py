"""How numbers are written in reports, terminal tables and Markdown: one place, one 'missing' mark.

:data:`MISSING` is what every table shows for a value that was not recorded (``None``); a NaN
is written ``n/a`` (recorded, but not a number).
"""

from __future__ import annotations

import math

__all__ = ["MISSING", "LABELS", "num", "vec", "fixed", "format_value", "site_txt"]

MISSING = "—"

# one name per quantity, in every table, figure and flag: the engine contract's EngineInfo
# fields (``inference/contract.py``) and the few numbers the report layer computes itself
LABELS = {
    "log_evidence_increment": "log-evidence increment",
    "ess_before_resampling": "ESS before resampling",
    "distinct_ancestors": "distinct ancestors",
    "distinct_particles": "distinct particles",
    "max_weight": "max weight",
    "acceptance": "acceptance",
    "steps": "inner steps",
    "unexplained": "unexplained reading",
    "collapsed": "collapsed",
    "converged": "converged",
    "kish_ess": "Kish ESS of the stored weights",  # engines that record no ESS before resampling
    "min_smc_acceptance": "min acceptance (tempering step)",
    "divergences": "divergences",
    "ess_bulk": "ESS bulk",
    "ess_tail": "ESS tail",
}


def num(v, digits=3) -> str:
    """A number in at most ``digits`` decimals (scientific beyond 1e5 or below ``10**-digits``);
    booleans as yes/no; :data:`MISSING` for None."""
    if v is None:
        return MISSING
    if isinstance(v, bool):
        return "yes" if v else "no"
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    if math.isnan(f):
        return "n/a"
    if math.isinf(f):
        return "inf" if f > 0 else "-inf"
    if f != 0 and (abs(f) >= 1e5 or abs(f) < 10 ** -digits):
        return f"{f:.{digits - 1}e}"
    txt = f"{f:.{digits}f}"
    return txt.rstrip("0").rstrip(".") if "." in txt else txt


def vec(v, digits=3) -> str:
    """``(a, b, c)`` of :func:`num`."""
    return "(" + ", ".join(num(x, digits) for x in v) + ")"


def fixed(v, digits=3) -> str:
    """A number with exactly ``digits`` decimals (``.3g`` from 1e4); strings as they are;
    :data:`MISSING` for None or a non-finite value (model-comparison tables)."""
    if v is None:
        return MISSING
    if isinstance(v, str):
        return v
    f = float(v)
    if not math.isfinite(f):
        return MISSING
    return f"{f:.{digits}f}" if abs(f) < 1e4 else f"{f:.3g}"


def format_value(v) -> str:
    """How a comparison number is written, in the terminal, Markdown and HTML tables alike."""
    if v is None:
        return MISSING
    try:
        v = float(v)
    except (TypeError, ValueError):
        return str(v)
    if math.isnan(v):
        return "n/a"
    if abs(v) < 1e-12:
        return "0"
    if v.is_integer() and abs(v) < 1e6:  # counts (episodes, ancestors, ESS of N draws)
        return str(int(v))
    if math.isinf(v) or abs(v) >= 100 or abs(v) < 1e-3:
        return f"{v:.3g}"
    return f"{v:.3f}"


def site_txt(site: str) -> str:
    """A site name for display (``theta0`` -> ``θ0``)."""
    return site.replace("theta", "θ")
