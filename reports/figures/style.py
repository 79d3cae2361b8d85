"""What every figure shares: units and axis labels, engine colours, saving a PNG atomically."""

from __future__ import annotations

import io
from pathlib import Path
from typing import NamedTuple

import matplotlib.pyplot as plt
from matplotlib.figure import Figure

from probgrasp.reports.io import atomic_write_bytes

AXIS_STYLE = {"x": dict(color="red", ls="-"), "y": dict(color="green", ls="--"),
              "theta": dict(color="blue", ls="-")}
ENGINE_COLORS = {"pf-paper": "C0", "pf-bayes": "C1", "smc": "C2", "nuts": "C3", "grid": "0.45"}
LENGTH_UNIT = "units"  # scenarios give lengths in one unnamed unit (the paper's rectangle is 6 x 2)
ANGLE_UNIT = "deg"


class FigureInfo(NamedTuple):
    name: str
    path: Path
    caption: str


def save_figure(fig, path, dpi: int = 100) -> Path:
    """PNG of a matplotlib figure (or arviz-plots PlotCollection), written atomically."""
    if not isinstance(fig, Figure):
        fig = fig.viz["figure"].item() if hasattr(fig, "viz") else fig
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def unit_of(site: str) -> str:
    return ANGLE_UNIT if "theta" in site else LENGTH_UNIT


def axis_label(site: str) -> str:
    """Axis label of a latent site with its unit: ``x0 (units)``, ``theta0 (deg)``."""
    return f"{site} ({unit_of(site)})"


def engine_color(name, i):
    return ENGINE_COLORS.get(name, f"C{(4 + i) % 10}")
