"""Charts of experiment results: grouped bars (paper Fig. 7) and line panels with a spread band.

Like `sim_world.render`, matplotlib's object API with the Agg canvas only (``Figure`` +
``FigureCanvasAgg``, never ``pyplot``): no global state, no display, safe from several threads
or processes. The functions take plain numbers and draw them; what to plot is decided by the
caller (`deploy.experiment_paper`, `deploy.experiment_sweep`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import FixedLocator, NullLocator

RGB = tuple[float, float, float]

FONT_PT = 8.0
TITLE_PT = 9.0
REFERENCE_RGB: RGB = (0.35, 0.35, 0.35)
GRID_RGB: RGB = (0.88, 0.88, 0.88)
HIGHLIGHT_RGB: RGB = (0.94, 0.94, 0.94)
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")


@dataclass(frozen=True, slots=True, kw_only=True)
class LineSeries:
    """One line: `y` over `x`, with an optional band from `lo` to `hi` (e.g. min-max over seeds)."""

    label: str
    x: Sequence[float]
    y: Sequence[float]
    lo: Sequence[float] | None = None
    hi: Sequence[float] | None = None
    color: RGB | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class LinePanel:
    """One set of axes. `reference` draws a dashed horizontal line (a bound, the ideal)."""

    title: str
    xlabel: str
    ylabel: str
    series: Sequence[LineSeries]
    reference: float | None = None
    reference_label: str = ""
    log2_x: bool = False  # team sizes 1, 2, 4, 8 sit evenly on a log2 axis


def render_line_panels(
    path: str | os.PathLike[str],
    panels: Sequence[LinePanel],
    *,
    title: str = "",
    note: str = "",
    dpi: int = 150,
) -> None:
    """Panels side by side sharing one legend below them (same series labels in every panel)."""
    if not panels:
        raise ValueError("render_line_panels needs at least one panel")
    n = len(panels)
    panel_w, panel_h = 3.3, 2.6
    top_in = 0.62 if title else 0.35  # the figure title, then each panel's title
    bottom_in = 0.95 + (0.2 if note else 0.0)
    fig_w = 0.7 + n * panel_w + (n - 1) * 0.65 + 0.2
    fig_h = top_in + panel_h + bottom_in
    fig = Figure(figsize=(fig_w, fig_h), facecolor="white")
    FigureCanvasAgg(fig)
    handles: dict[str, Line2D | Patch] = {}
    for i, panel in enumerate(panels):
        left_in = 0.7 + i * (panel_w + 0.65)
        ax = fig.add_axes((left_in / fig_w, bottom_in / fig_h, panel_w / fig_w, panel_h / fig_h))
        _style_axes(ax)
        _draw_panel(ax, panel, handles)
    if title:
        fig.text(0.12 / fig_w, 1 - 0.1 / fig_h, title, ha="left", va="top", fontsize=TITLE_PT)
    fig.legend(
        handles=list(handles.values()),
        loc="lower center",
        bbox_to_anchor=(0.5, (0.08 + (0.2 if note else 0.0)) / fig_h),
        ncols=min(len(handles), 5),
        fontsize=FONT_PT,
        frameon=False,
        handlelength=2.6,
        columnspacing=1.6,
    )
    if note:
        fig.text(
            0.5,
            0.06 / fig_h,
            note,
            ha="center",
            va="bottom",
            fontsize=FONT_PT - 1,
            color=REFERENCE_RGB,
        )
    _save(fig, path, dpi)


def _draw_panel(ax: Axes, panel: LinePanel, handles: dict[str, Line2D | Patch]) -> None:
    xs_all: list[float] = []
    for k, s in enumerate(panel.series):
        x = np.asarray(s.x, dtype=float)
        y = np.asarray(s.y, dtype=float)
        if x.shape != y.shape:
            raise ValueError(f"series {s.label!r}: x and y differ in length")
        xs_all += x.tolist()
        color = s.color if s.color is not None else _default_color(k)
        marker = MARKERS[k % len(MARKERS)]
        if s.lo is not None and s.hi is not None:
            lo, hi = np.asarray(s.lo, dtype=float), np.asarray(s.hi, dtype=float)
            ax.fill_between(x, lo, hi, color=color, alpha=0.16, lw=0, zorder=1)
            ax.plot(x, lo, color=color, lw=0.5, alpha=0.5, zorder=1.5)
            ax.plot(x, hi, color=color, lw=0.5, alpha=0.5, zorder=1.5)
        ax.plot(x, y, color=color, lw=1.5, marker=marker, ms=4.5, mec="white", mew=0.6, zorder=3)
        if s.label not in handles:
            handles[s.label] = Line2D(
                [],
                [],
                color=color,
                lw=1.5,
                marker=marker,
                ms=4.5,
                mec="white",
                mew=0.6,
                label=s.label,
            )
    if panel.reference is not None:
        ax.axhline(panel.reference, color=REFERENCE_RGB, lw=0.9, ls=(0, (4, 2.5)), zorder=2)
        if panel.reference_label and panel.reference_label not in handles:
            handles[panel.reference_label] = Line2D(
                [],
                [],
                color=REFERENCE_RGB,
                lw=0.9,
                ls=(0, (4, 2.5)),
                label=panel.reference_label,
            )
    if any(s.lo is not None for s in panel.series) and "_band" not in handles:
        handles["_band"] = Patch(
            facecolor=REFERENCE_RGB, alpha=0.25, lw=0, label="min-max over seeds"
        )
    ticks = sorted(set(xs_all))
    if panel.log2_x and ticks and min(ticks) > 0:
        ax.set_xscale("log", base=2)
        ax.xaxis.set_minor_locator(NullLocator())
    if ticks:
        ax.xaxis.set_major_locator(FixedLocator(ticks))
        ax.set_xticklabels([_format_tick(t) for t in ticks])
        if len(ticks) > 1:
            lo_x, hi_x = ticks[0], ticks[-1]
            if panel.log2_x and lo_x > 0:
                pad = (math.log2(hi_x) - math.log2(lo_x)) * 0.06
                ax.set_xlim(lo_x / 2**pad, hi_x * 2**pad)
            else:
                pad = (hi_x - lo_x) * 0.06
                ax.set_xlim(lo_x - pad, hi_x + pad)
    ax.set_title(panel.title, fontsize=FONT_PT + 0.5, loc="left")
    ax.set_xlabel(panel.xlabel, fontsize=FONT_PT)
    ax.set_ylabel(panel.ylabel, fontsize=FONT_PT)
    _include_reference(ax, panel.reference)


def render_grouped_bars(
    path: str | os.PathLike[str],
    groups: Sequence[str],
    values: Sequence[Sequence[float]],
    *,
    bar_labels: Sequence[str],
    colors: Sequence[RGB],
    title: str = "",
    xlabel: str = "",
    ylabel: str = "",
    reference: float | None = None,
    reference_label: str = "",
    highlight: Sequence[int] = (),
    group_notes: Sequence[str] = (),
    dpi: int = 150,
) -> None:
    """`values[g][b]`: bar b of group g (as paper Fig. 7: one group per run, one bar per robot).

    Groups whose index is in `highlight` get a light background band (e.g. the corner run);
    `group_notes[g]`, when given, is written small above group g (e.g. its total).
    """
    n_groups = len(groups)
    if n_groups == 0 or len(values) != n_groups:
        raise ValueError("render_grouped_bars needs one row of values per group")
    n_bars = len(bar_labels)
    if any(len(row) != n_bars for row in values) or len(colors) < n_bars:
        raise ValueError("every group needs one value (and one colour) per bar label")
    data = np.asarray(values, dtype=float)
    width = 0.8 / n_bars
    longest = max([len(s) for s in bar_labels] + [len(reference_label)])
    left_in, right_in, bottom_in = 0.7, 0.55 + 0.065 * longest, 0.55
    top_in = 0.2 + (0.3 if title else 0.0)
    fig_w = left_in + right_in + max(3.5, n_groups * (0.11 * n_bars + 0.16))
    fig_h = 3.2 + (0.3 if title else 0.0)
    fig = Figure(figsize=(fig_w, fig_h), facecolor="white")
    FigureCanvasAgg(fig)
    ax = fig.add_axes(
        (
            left_in / fig_w,
            bottom_in / fig_h,
            (fig_w - left_in - right_in) / fig_w,
            (fig_h - bottom_in - top_in) / fig_h,
        )
    )
    _style_axes(ax)
    ax.grid(axis="x", visible=False)
    centres = np.arange(n_groups, dtype=float)
    for g in highlight:
        ax.axvspan(g - 0.5, g + 0.5, color=HIGHLIGHT_RGB, lw=0, zorder=0)
    handles: list[Line2D | Patch] = []
    for b in range(n_bars):
        offset = (b - (n_bars - 1) / 2) * width
        ax.bar(centres + offset, data[:, b], width * 0.92, color=colors[b], lw=0, zorder=2)
        handles.append(Patch(facecolor=colors[b], lw=0, label=bar_labels[b]))
    if reference is not None:
        ax.axhline(reference, color=REFERENCE_RGB, lw=0.9, ls=(0, (4, 2.5)), zorder=3)
        if reference_label:
            handles.append(
                Line2D([], [], color=REFERENCE_RGB, lw=0.9, ls=(0, (4, 2.5)), label=reference_label)
            )
    ax.set_xticks(centres)
    ax.set_xticklabels(list(groups))
    ax.set_xlim(-0.5, n_groups - 0.5)
    top = float(np.nanmax(data)) if data.size else 1.0
    ax.set_ylim(0, top * 1.12)
    for g, note in enumerate(group_notes):
        ax.text(
            g,
            float(np.nanmax(data[g])) + top * 0.015,
            note,
            ha="center",
            va="bottom",
            fontsize=FONT_PT - 1.5,
            color=REFERENCE_RGB,
            zorder=4,
        )
    ax.set_xlabel(xlabel, fontsize=FONT_PT)
    ax.set_ylabel(ylabel, fontsize=FONT_PT)
    if title:
        fig.text(left_in / fig_w, 1 - 0.1 / fig_h, title, ha="left", va="top", fontsize=TITLE_PT)
    fig.legend(
        handles=handles,
        loc="upper left",
        bbox_to_anchor=((fig_w - right_in + 0.12) / fig_w, 1 - top_in / fig_h),
        fontsize=FONT_PT,
        frameon=False,
        handlelength=1.4,
    )
    _save(fig, path, dpi)


# --- shared -----------------------------------------------------------------------------------


def _style_axes(ax: Axes) -> None:
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    for side in ("left", "bottom"):
        ax.spines[side].set_linewidth(0.6)
    ax.tick_params(labelsize=FONT_PT - 0.5, width=0.6, length=3)
    ax.grid(axis="both", color=GRID_RGB, lw=0.5, zorder=0)
    ax.set_axisbelow(True)


def _include_reference(ax: Axes, reference: float | None) -> None:
    """Keep the reference line in view with a little room above and below the data."""
    lo, hi = ax.get_ylim()
    if reference is not None:
        lo, hi = min(lo, reference), max(hi, reference)
    pad = (hi - lo) * 0.04 or 0.05
    ax.set_ylim(lo - pad, hi + pad)


def _default_color(k: int) -> RGB:
    from matplotlib import colormaps

    return tuple(float(v) for v in colormaps["tab10"](k % 10)[:3])  # type: ignore[return-value]


def _format_tick(t: float) -> str:
    return str(int(t)) if float(t).is_integer() else f"{t:g}"


def _save(fig: Figure, path: str | os.PathLike[str], dpi: int) -> None:
    fig.savefig(os.fspath(path), dpi=dpi, facecolor="white")
