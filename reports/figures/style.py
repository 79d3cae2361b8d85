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
    """PNG of a matplotlib figure (or arviz-plots PlotCollection), cropped to what it draws
    (as ``savefig(bbox_inches="tight")``), written atomically."""
    if not isinstance(fig, Figure):
        fig = fig.viz["figure"].item() if hasattr(fig, "viz") else fig
    png = _tight_png(fig, dpi)
    plt.close(fig)
    return atomic_write_bytes(path, png)


def _tight_png(fig: Figure, dpi: int) -> bytes:
    """The figure drawn once and cropped to its tight box plus ``savefig.pad_inches``.

    ``savefig(bbox_inches="tight")`` draws it a second time on a canvas of the cropped size,
    whose new renderer measures every text again (a third of the demo's figure time).  Where
    something is drawn outside the canvas (a figure legend above the axes), only that second
    drawing shows it: then it is used."""
    import matplotlib as mpl
    import matplotlib.image as mimage

    crop = _drawn_once(fig, dpi)
    buf = io.BytesIO()
    if crop is None:
        fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    else:  # savefig's PNG metadata: the same file as savefig's for the same pixels
        software = f"Matplotlib version{mpl.__version__}, https://matplotlib.org/"
        mimage.imsave(buf, crop, format="png", dpi=dpi, metadata={"Software": software})
    return buf.getvalue()


def _drawn_once(fig: Figure, dpi: int):
    """The figure's RGBA pixels, drawn once on its canvas and cropped to its tight box, or None
    where savefig must draw it: another canvas or dpi, a matplotlibrc's ``savefig.*`` colours
    (savefig's to apply), something drawn outside the canvas."""
    import matplotlib as mpl
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    own = (mpl.rcParams["savefig.facecolor"] == "auto" and mpl.rcParams["savefig.edgecolor"] == "auto"
           and not mpl.rcParams["savefig.transparent"])
    if not isinstance(fig.canvas, FigureCanvasAgg) or fig.dpi != dpi or not own:
        return None
    canvas = fig.canvas
    canvas.draw()
    box = fig.get_tightbbox(canvas.get_renderer())
    w, h = fig.get_size_inches()
    if box.x0 < 0 or box.y0 < 0 or box.x1 > w or box.y1 > h:
        return None
    pad = float(mpl.rcParams["savefig.pad_inches"])
    rgba = np.asarray(canvas.buffer_rgba())
    rows, cols = rgba.shape[:2]
    top, bottom = int(round((h - box.y1 - pad) * dpi)), int(round((h - box.y0 + pad) * dpi))
    left, right = int(round((box.x0 - pad) * dpi)), int(round((box.x1 + pad) * dpi))
    # the padding that falls outside the canvas is the figure's background, as savefig's
    crop = np.empty((bottom - top, right - left, 4), np.uint8)
    crop[:] = np.round(np.asarray(mpl.colors.to_rgba(fig.get_facecolor())) * 255).astype(np.uint8)
    r0, c0 = max(top, 0), max(left, 0)
    r1, c1 = min(bottom, rows), min(right, cols)
    crop[r0 - top:r1 - top, c0 - left:c1 - left] = rgba[r0:r1, c0:c1]
    return crop


LEGEND_BAND_INCHES = 0.3  # the band above the axes that a figure legend of one row takes


def legend_above(fig: Figure, handles: dict, fontsize: int = 8):
    """Lay the figure out (``tight_layout``) below a band at its top and put one legend row of
    ``handles`` (label -> artist) there, inside the canvas (:func:`save_figure` crops what it
    draws once; a legend outside the canvas would need a second drawing).  Returns the legend."""
    band = min(0.3, LEGEND_BAND_INCHES / fig.get_size_inches()[1])
    fig.tight_layout(rect=(0, 0, 1, 1 - band))
    return fig.legend(list(handles.values()), list(handles.keys()), loc="upper center",
                      ncol=max(len(handles), 1), fontsize=fontsize, bbox_to_anchor=(0.5, 1.0),
                      frameon=False)


def unit_of(site: str) -> str:
    return ANGLE_UNIT if "theta" in site else LENGTH_UNIT


def axis_label(site: str) -> str:
    """Axis label of a latent site with its unit: ``x0 (units)``, ``theta0 (deg)``."""
    return f"{site} ({unit_of(site)})"


def engine_color(name, i):
    return ENGINE_COLORS.get(name, f"C{(4 + i) % 10}")
