"""``save_figure`` draws a figure once and crops it to what it draws: the PNG that
``savefig(bbox_inches="tight")`` writes (to a pixel of rounding), and nothing drawn is lost."""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from probgrasp.reports.figures.style import legend_above, save_figure  # noqa: E402


def _figure(legend: str | None = None):
    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    for i, ax in enumerate(axes):
        ax.plot(np.linspace(0, 1, 50), np.sin(np.linspace(0, 6, 50) + i), label=f"curve {i}")
        ax.set_xlabel("x (units)")
        ax.set_title(f"panel {i}")
    handles = {lab: h for ax in axes for h, lab in zip(*ax.get_legend_handles_labels(), strict=True)}
    if legend == "above":
        legend_above(fig, handles)
    else:
        fig.tight_layout()
        if legend == "outside":  # drawn beyond the canvas's top edge
            fig.legend(handles.values(), handles.keys(), loc="lower center", bbox_to_anchor=(0.5, 1.0))
    return fig


def _tight(fig) -> np.ndarray:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return np.asarray(Image.open(buf).convert("RGBA"), float)


def _saved(fig, tmp_path) -> np.ndarray:
    return np.asarray(Image.open(save_figure(fig, tmp_path / "f.png")).convert("RGBA"), float)


def _close_to(a: np.ndarray, b: np.ndarray) -> None:
    assert abs(a.shape[0] - b.shape[0]) <= 1 and abs(a.shape[1] - b.shape[1]) <= 1, (a.shape, b.shape)
    r, c = min(a.shape[0], b.shape[0]), min(a.shape[1], b.shape[1])
    # subpixel placement moves antialiased edges by at most a pixel: a small mean difference
    assert np.mean(np.abs(a[:r, :c] - b[:r, :c])) < 4.0


def test_a_figure_inside_its_canvas_is_the_tight_png(tmp_path):
    _close_to(_saved(_figure(), tmp_path), _tight(_figure()))


def test_a_legend_above_the_axes_stays_in_the_one_drawing(tmp_path):
    got = _saved(_figure("above"), tmp_path)
    _close_to(got, _tight(_figure("above")))
    # the legend's text is there: dark pixels in the band above the panels' titles
    band = got[: int(0.25 * 100)]
    assert (band[..., :3].min(-1) < 100).any()


def test_something_drawn_outside_the_canvas_is_kept(tmp_path):
    got = _saved(_figure("outside"), tmp_path)
    want = _tight(_figure("outside"))
    assert got.shape[0] > 3 * 100 - 40  # taller than the cropped panels: the legend is in it
    assert (got[:30, :, :3].min(-1) < 100).any()  # its text, above the panels
    _close_to(got, want)
