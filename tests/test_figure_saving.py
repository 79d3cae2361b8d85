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


def _figure(legend: str | None = None, titles: bool = True):
    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    for i, ax in enumerate(axes):
        ax.plot(np.linspace(0, 1, 50), np.sin(np.linspace(0, 6, 50) + i), label=f"curve {i}")
        ax.set_xlabel("x (units)")
        if titles:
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
    return np.asarray(Image.open(buf).convert("RGB"), float)


def _saved(fig, tmp_path) -> np.ndarray:
    return np.asarray(Image.open(save_figure(fig, tmp_path / "f.png")).convert("RGB"), float)


def _ink(a: np.ndarray) -> tuple[int, int, int, int]:
    """Rows and columns of the first and last non-white pixel: where the drawing sits."""
    rows, cols = np.nonzero(a.min(-1) < 250)
    return rows.min(), rows.max(), cols.min(), cols.max()


def _same_picture(a: np.ndarray, b: np.ndarray) -> None:
    """The same size and the drawing at the same place, to a pixel of rounding; the same ink."""
    assert abs(a.shape[0] - b.shape[0]) <= 1 and abs(a.shape[1] - b.shape[1]) <= 1, (a.shape, b.shape)
    assert np.max(np.abs(np.subtract(_ink(a), _ink(b)))) <= 1, (_ink(a), _ink(b))
    assert abs(np.mean(a < 128) - np.mean(b < 128)) < 0.002  # as many dark pixels


def test_a_figure_inside_its_canvas_is_the_tight_png(tmp_path):
    _same_picture(_saved(_figure(), tmp_path), _tight(_figure()))


def test_a_legend_above_the_axes_stays_in_the_one_drawing(tmp_path):
    got = _saved(_figure("above", titles=False), tmp_path)
    _same_picture(got, _tight(_figure("above", titles=False)))
    bare = _saved(_figure(None, titles=False), tmp_path)
    # the legend is ink well above the panels' top frame (a long dark row); without it, none
    assert _ink_above_frames(got) and not _ink_above_frames(bare)


def _ink_above_frames(a: np.ndarray) -> bool:
    dark = a.min(-1) < 128
    frame_top = int(np.nonzero(dark.mean(1) > 0.3)[0][0])  # the axes' top spines
    return bool(dark[: max(frame_top - 10, 0)].any())


def test_something_drawn_outside_the_canvas_is_kept(tmp_path):
    got = _saved(_figure("outside", titles=False), tmp_path)
    bare = _saved(_figure(None, titles=False), tmp_path)
    assert got.shape[0] > bare.shape[0] + 10  # the legend row above the panels is in the file
    assert _ink_above_frames(got)
    _same_picture(got, _tight(_figure("outside", titles=False)))
