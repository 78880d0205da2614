"""Pictures of maps and coverage runs (``coverage.png``; paper Figs. 5-6), as PNG, SVG or PDF
(the path's suffix says which).

Matplotlib's object API with the Agg canvas only (``Figure`` + ``FigureCanvasAgg``, never
``pyplot``): no global state is touched, no display is needed, and separate threads can render
separate figures. Coordinates follow docs/design.md section 4: a cell ``(row, col)`` is drawn
centred at x = col, y = row, row 0 at the top.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import matplotlib
import numpy as np
from matplotlib import colormaps
from matplotlib import patheffects as pe
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, PathPatch
from matplotlib.path import Path as MplPath

from sim_world.monitor_options import FIGURE_FORMATS
from sim_world.monitor_states import INTERRUPTED, TIMEOUT
from sim_world.render_geometry import (
    RGB,
    as_mask,
    clamp,
    darker,
    reachable_from,
    row_runs,
    style_runs,
)

OBSTACLE_RGB: RGB = (0.0, 0.0, 0.0)
# Cells the map itself does not know (a ROS map's unknown pixels): obstacles to the robots,
# drawn apart from the walls it does know.
UNKNOWN_RGB: RGB = (0.78, 0.84, 0.92)
FLOOR_RGB: RGB = (1.0, 1.0, 1.0)
COVERED_RGB: RGB = (0.93, 0.93, 0.93)
# Free cells no robot can reach: not part of the workspace, so not counted as missed.
UNREACHABLE_RGB: RGB = (0.55, 0.55, 0.55)
MISSED_RGB: RGB = (1.0, 0.82, 0.82)
MISSED_HATCH_RGB: RGB = (0.85, 0.1, 0.1)
DEAD_RGB: RGB = (0.9, 0.0, 0.0)
GRID_RGB: RGB = (0.78, 0.78, 0.78)

MAX_FIGURE_IN = 12.0  # longest side of the whole figure
MAX_MAP_IN = 10.0  # longest side of the map area
MIN_MAP_IN = 3.0
CELL_IN = 0.22  # a 30x30 map is 6.6 in wide, as large as a paper figure
GRID_MAX_CELLS = 60  # light cell grid on maps at most this wide or high
LABEL_MAX_ROBOTS = 16  # S_k / E_k text labels only for teams this small
# Boustrophedon line styles per cycle of 20 colours (backtracking is always dashed).
_SWEEP_STYLES: tuple[str | tuple[int, tuple[float, ...]], ...] = (
    "-",
    (0, (1.0, 1.2)),
    (0, (4.0, 1.2, 1.0, 1.2)),
)


@dataclass(frozen=True, slots=True, kw_only=True)
class RobotTrace:
    """One robot's coverage path as drawn.

    `points` are (row, col) cell centres in visiting order: every boustrophedon step and every
    backtracking waypoint. `backtrack_segments` are inclusive index ranges ``(i, j)`` into
    `points` whose segments belong to a backtracking path (drawn dashed).
    """

    robot: int
    points: Sequence[tuple[float, float]]
    backtrack_segments: Sequence[tuple[int, int]] = ()
    start: tuple[int, int]
    end: tuple[int, int]
    alive: bool = True


def robot_colors(n: int) -> list[RGB]:
    """Colours of a team of `n`; the i-th goes to the i-th robot by id (tab10; tab20; cycled)."""
    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    size = 10 if n <= 10 else 20
    return [tuple(float(v) for v in cmap(i % size)[:3]) for i in range(n)]  # type: ignore[misc]


@dataclass(frozen=True, slots=True)
class _Scale:
    """Sizes in points that follow the size of one cell on the page."""

    map_w_in: float
    map_h_in: float
    line_w: float
    marker: float
    font: float
    dash_on: float
    dash_off: float

    @classmethod
    def for_map(cls, rows: int, cols: int, *, max_map_in: float = MAX_MAP_IN) -> _Scale:
        long_cells = max(rows, cols)
        long_in = min(max(long_cells * CELL_IN, MIN_MAP_IN), max_map_in)
        cell_in = long_in / long_cells
        cell_pt = cell_in * 72.0
        return cls(
            map_w_in=cols * cell_in,
            map_h_in=rows * cell_in,
            line_w=clamp(0.12 * cell_pt, 0.45, 2.0),
            marker=clamp(0.62 * cell_pt, 3.0, 9.0),
            font=clamp(0.5 * cell_pt, 5.5, 8.5),
            dash_on=clamp(0.4 * cell_pt, 2.2, 5.0),
            dash_off=clamp(0.22 * cell_pt, 1.3, 2.6),
        )


def render_coverage(
    path: str | os.PathLike[str],
    free: np.ndarray,
    traces: Sequence[RobotTrace],
    *,
    covered: np.ndarray | None = None,
    reachable: np.ndarray | None = None,
    unknown: np.ndarray | None = None,
    title: str = "",
    missed_label: str = "missed",
    dpi: int = 150,
) -> None:
    """Draw `free` (True = floor) with every robot's path, as the paper's Figs. 5 and 6.

    With `covered`, covered floor is tinted and reachable floor that was missed is hatched red
    (`missed_label` in the legend: a partial run's are "not covered yet"). `reachable` defaults
    to the floor 4-connected to some trace's start (all floor without traces); free cells
    outside it are drawn gray, keyed "unreachable" and never called missed. `unknown` marks
    obstacle cells the map does not know: drawn pale blue, and the figure is cropped to the
    known cells' bounding box.
    """
    free = as_mask(free, "free")
    rows, cols = free.shape
    unknown = None if unknown is None else as_mask(unknown, "unknown", shape=free.shape) & ~free
    if covered is not None:
        covered = as_mask(covered, "covered", shape=free.shape)
    if reachable is None:
        reachable = reachable_from(free, [t.start for t in traces]) if traces else free
    else:
        reachable = as_mask(reachable, "reachable", shape=free.shape)
    order = sorted(range(len(traces)), key=lambda i: traces[i].robot)
    traces = [traces[i] for i in order]
    for trace in traces:
        _check_trace(trace)
    missed = None if covered is None else free & reachable & ~covered

    n = len(traces)
    labels = n <= LABEL_MAX_ROBOTS
    has_backtrack = any(t.backtrack_segments for t in traces)
    has_dead = any(not t.alive for t in traces)
    n_missed = 0 if missed is None else int(missed.sum())
    has_unknown = unknown is not None and bool(unknown.any())
    n_unreachable = int((free & ~reachable).sum())
    n_keys = 2 + int(has_backtrack) + int(has_dead) + int(n_missed > 0) + int(has_unknown)
    n_keys += int(n_unreachable > 0)
    view = _known_view(free, unknown)
    longest = max(len(f"{missed_label} ({n_missed})"), len(f"unreachable ({n_unreachable})"))
    fig, ax, scale = _new_figure(
        *view, title=title, legend_entries=n + n_keys + 1, legend_chars=longest
    )

    image = _map_image(free, unknown)
    if covered is not None:
        image[free & covered] = COVERED_RGB
    image[free & ~reachable] = UNREACHABLE_RGB
    if missed is not None:
        image[missed] = MISSED_RGB
    _draw_image(ax, image, scale)
    if missed is not None and n_missed:
        _draw_hatch(ax, missed, scale)

    colors = robot_colors(n)
    handles: list[Line2D | Patch] = []
    for i, trace in enumerate(traces):
        color = colors[i]
        sweep_style = _SWEEP_STYLES[(i // 20) % len(_SWEEP_STYLES)] if n > 20 else "-"
        _draw_trace(ax, trace, color, sweep_style, scale, labels=labels)
        handles.append(
            Line2D(
                [],
                [],
                color=color,
                lw=max(scale.line_w, 1.2),
                ls=sweep_style,
                label=f"R{trace.robot}",
            )
        )
    handles += _key_handles(
        scale,
        has_backtrack=has_backtrack,
        has_dead=has_dead,
        n_missed=n_missed,
        missed_label=missed_label,
    )
    if n_unreachable:
        label = f"unreachable ({n_unreachable})"
        handles.append(Patch(facecolor=UNREACHABLE_RGB, edgecolor="none", label=label))
    if has_unknown:
        handles.append(Patch(facecolor=UNKNOWN_RGB, edgecolor="none", label="unknown"))
    _add_legend(fig, ax, handles, scale)
    _save(fig, path, dpi)


def render_map(
    path: str | os.PathLike[str],
    free: np.ndarray,
    *,
    starts: Sequence[tuple[int, int]] = (),
    unknown: np.ndarray | None = None,
    title: str = "",
    dpi: int = 150,
) -> None:
    """Draw the map alone: obstacles black, floor white, `unknown` cells pale blue (cropped to
    the known cells, with a legend); `starts` marked S1, S2, ... in order (robot ids start at 1;
    0 is the world)."""
    free = as_mask(free, "free")
    unknown = None if unknown is None else as_mask(unknown, "unknown", shape=free.shape) & ~free
    keys: list[Line2D | Patch] = []
    if unknown is not None:
        keys = [
            Patch(facecolor=FLOOR_RGB, edgecolor="black", lw=0.4, label="free"),
            Patch(facecolor=OBSTACLE_RGB, edgecolor="none", label="occupied"),
            Patch(facecolor=UNKNOWN_RGB, edgecolor="none", label="unknown"),
        ]
    fig, ax, scale = _new_figure(*_known_view(free, unknown), title=title, legend_entries=len(keys))
    _draw_image(ax, _map_image(free, unknown), scale)
    if keys:
        _add_legend(fig, ax, keys, scale)
    colors = robot_colors(len(starts))
    for i, (r, c) in enumerate(starts):
        ax.plot(
            [c],
            [r],
            ls="none",
            marker="o",
            ms=scale.marker,
            mfc=colors[i],
            mec="black",
            mew=0.5,
            zorder=4,
        )
        if len(starts) <= LABEL_MAX_ROBOTS:
            _label(ax, f"S{i + 1}", (c, r), colors[i], scale, corner="upper left")
    _save(fig, path, dpi)


# --- drawing -------------------------------------------------------------------------------


def _new_figure(
    rows: int,
    cols: int,
    row0: int = 0,
    col0: int = 0,
    *,
    title: str,
    legend_entries: int,
    legend_chars: int = 0,
) -> tuple[Figure, Axes, _Scale]:
    """A figure sized in inches: the map's rows x cols cells from (row0, col0), a legend column
    on the right, a title on top."""
    margin = 0.12
    title_in = 0.0 if not title else 0.16 + 0.2 * (title.count("\n") + 1)
    scale = _Scale.for_map(rows, cols)
    legend_w, _ = _legend_size(legend_entries, scale, legend_chars)
    # Shrink the map until the whole figure fits in MAX_FIGURE_IN.
    room_w = MAX_FIGURE_IN - 2 * margin - legend_w
    room_h = MAX_FIGURE_IN - 2 * margin - title_in
    if scale.map_w_in > room_w or scale.map_h_in > room_h:
        fit = min(room_w / scale.map_w_in, room_h / scale.map_h_in)
        scale = _Scale.for_map(rows, cols, max_map_in=max(scale.map_w_in, scale.map_h_in) * fit)
        legend_w, _ = _legend_size(legend_entries, scale, legend_chars)
    _, legend_h = _legend_size(legend_entries, scale, legend_chars)
    fig_w = 2 * margin + scale.map_w_in + legend_w
    fig_h = 2 * margin + title_in + max(scale.map_h_in, legend_h if legend_entries else 0.0)
    fig = Figure(figsize=(fig_w, fig_h), facecolor="white")
    FigureCanvasAgg(fig)
    top = fig_h - margin - title_in
    ax = fig.add_axes(
        (
            margin / fig_w,
            (top - scale.map_h_in) / fig_h,
            scale.map_w_in / fig_w,
            scale.map_h_in / fig_h,
        )
    )
    ax.set_xlim(col0 - 0.5, col0 + cols - 0.5)
    ax.set_ylim(row0 + rows - 0.5, row0 - 0.5)  # row 0 at the top
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_linewidth(0.6)
    if title:
        fig.text(
            margin / fig_w,
            (fig_h - margin - 0.04) / fig_h,
            title,
            ha="left",
            va="top",
            fontsize=9.0,
            linespacing=1.3,
        )
    return fig, ax, scale


def _map_image(free: np.ndarray, unknown: np.ndarray | None) -> np.ndarray:
    image = np.empty((*free.shape, 3), dtype=float)
    image[...] = OBSTACLE_RGB
    image[free] = FLOOR_RGB
    if unknown is not None:
        image[unknown] = UNKNOWN_RGB
    return image


def _known_view(free: np.ndarray, unknown: np.ndarray | None) -> tuple[int, int, int, int]:
    """(rows, cols, row0, col0) drawn: the whole map, or the known cells' bounding box and a
    one-cell margin when some cells are unknown."""
    rows, cols = free.shape
    if unknown is None or not unknown.any():
        return rows, cols, 0, 0
    known_rows = np.flatnonzero((~unknown).any(axis=1))
    known_cols = np.flatnonzero((~unknown).any(axis=0))
    r0, r1 = max(int(known_rows[0]) - 1, 0), min(int(known_rows[-1]) + 2, rows)
    c0, c1 = max(int(known_cols[0]) - 1, 0), min(int(known_cols[-1]) + 2, cols)
    return r1 - r0, c1 - c0, r0, c0


def _draw_image(ax: Axes, image: np.ndarray, scale: _Scale) -> None:
    rows, cols = image.shape[:2]
    ax.imshow(
        image,
        extent=(-0.5, cols - 0.5, rows - 0.5, -0.5),
        interpolation="nearest",
        origin="upper",
        zorder=0,
    )
    if max(rows, cols) <= GRID_MAX_CELLS:
        xs = np.arange(cols + 1) - 0.5
        ys = np.arange(rows + 1) - 0.5
        segs = [((x, -0.5), (x, rows - 0.5)) for x in xs[1:-1]]
        segs += [((-0.5, y), (cols - 0.5, y)) for y in ys[1:-1]]
        ax.add_collection(LineCollection(segs, colors=[GRID_RGB], linewidths=0.35, zorder=1))


def _draw_hatch(ax: Axes, missed: np.ndarray, scale: _Scale) -> None:
    """Hatch missed cells: one patch whose path is a rectangle per horizontal run, so the hatch
    is drawn once (a patch per run costs ~5 ms each: a partial run on a maze has thousands)."""
    runs = row_runs(missed)
    verts = np.empty((len(runs), 5, 2))
    for i, (r, c0, c1) in enumerate(runs):
        x0, x1, y0, y1 = c0 - 0.5, c1 - 0.5, r - 0.5, r + 0.5
        verts[i] = ((x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0))
    codes = np.tile(
        [MplPath.MOVETO, MplPath.LINETO, MplPath.LINETO, MplPath.LINETO, MplPath.CLOSEPOLY],
        len(runs),
    )
    hatch = PathPatch(
        MplPath(verts.reshape(-1, 2), codes),
        facecolor="none",
        edgecolor=MISSED_HATCH_RGB,
        linewidth=0.0,
        hatch="////",
        zorder=1.5,
    )
    hatch.set_hatch_linewidth(clamp(scale.line_w * 0.5, 0.4, 0.8))
    ax.add_artist(hatch)  # not add_patch: the limits are set, and it walks every vertex


def _draw_trace(
    ax: Axes,
    trace: RobotTrace,
    color: RGB,
    sweep_style: str | tuple[int, tuple[float, ...]],
    scale: _Scale,
    *,
    labels: bool,
) -> None:
    lw = scale.line_w
    back_style = (0, (scale.dash_on / lw, scale.dash_off / lw))  # dashes scale with lw
    xy = np.asarray(trace.points, dtype=float).reshape(-1, 2)[:, ::-1]  # (col, row) = (x, y)
    runs = style_runs(len(xy), trace.backtrack_segments)
    # one collection per line style, not a line per run: a robot that backtracked a hundred
    # times drew two hundred lines
    for is_back, style in ((False, sweep_style), (True, back_style)):
        segments = [xy[a : b + 1] for a, b, back in runs if back == is_back]
        if segments:
            ax.add_collection(
                LineCollection(
                    segments,
                    colors=[color],
                    linewidths=lw,
                    linestyles=style,
                    capstyle="round" if style in ("-", "solid") else "butt",
                    joinstyle="round",
                    zorder=3,
                ),
                autolim=False,
            )
    (sr, sc), (er, ec) = trace.start, trace.end
    ax.plot(
        [sc],
        [sr],
        ls="none",
        marker="o",
        ms=scale.marker,
        mfc=color,
        mec="black",
        mew=0.5,
        zorder=4,
    )
    ax.plot(
        [ec],
        [er],
        ls="none",
        marker="s",
        ms=scale.marker * 0.85,
        mfc="white",
        mec=color,
        mew=max(lw, 1.0),
        zorder=4,
    )
    if not trace.alive:
        # A failure must jump out even where every other marker is tiny.
        ax.plot(
            [ec],
            [er],
            ls="none",
            marker="X",
            ms=max(scale.marker * 1.3, 9.0),
            mfc=DEAD_RGB,
            mec="white",
            mew=0.6,
            zorder=5,
        )
    if labels:
        _label(ax, f"S{trace.robot}", (sc, sr), color, scale, corner="upper left")
        _label(ax, f"E{trace.robot}", (ec, er), color, scale, corner="lower right")


def _label(
    ax: Axes, text: str, xy: tuple[float, float], color: RGB, scale: _Scale, *, corner: str
) -> None:
    off = scale.marker * 0.55
    dx, ha = (-off, "right") if "left" in corner else (off, "left")
    dy, va = (off, "bottom") if "upper" in corner else (-off, "top")
    ax.annotate(
        text,
        xy,
        xytext=(dx, dy),
        textcoords="offset points",
        ha=ha,
        va=va,
        fontsize=scale.font,
        fontweight="bold",
        color=darker(color),
        zorder=6,
        annotation_clip=False,
        path_effects=[pe.withStroke(linewidth=2.2, foreground="white")],
    )


def _key_handles(
    scale: _Scale, *, has_backtrack: bool, has_dead: bool, n_missed: int, missed_label: str
) -> list[Line2D | Patch]:
    gray = (0.35, 0.35, 0.35)
    lw = max(scale.line_w, 1.2)
    keys: list[Line2D | Patch] = [Line2D([], [], ls="none", label=" ")]  # spacer
    keys.append(
        Line2D([], [], ls="none", marker="o", ms=6, mfc=gray, mec="black", mew=0.5, label="start")
    )
    keys.append(
        Line2D([], [], ls="none", marker="s", ms=5, mfc="white", mec=gray, mew=1.2, label="end")
    )
    if has_backtrack:
        keys.append(Line2D([], [], color=gray, lw=lw, ls=(0, (3.5, 2.0)), label="backtracking"))
    if has_dead:
        keys.append(
            Line2D(
                [],
                [],
                ls="none",
                marker="X",
                ms=7,
                mfc=DEAD_RGB,
                mec="white",
                mew=0.5,
                label="failed",
            )
        )
    if n_missed:
        keys.append(
            Patch(
                facecolor=MISSED_RGB,
                edgecolor=MISSED_HATCH_RGB,
                hatch="////",
                lw=0.0,
                label=f"{missed_label} ({n_missed})",
            )
        )
    return keys


def _legend_col_in(chars: int) -> float:
    """A legend column's width in inches: its handle and a label of `chars` 7 pt characters."""
    return max(1.15, 0.3 + 0.058 * chars)


def _legend_size(entries: int, scale: _Scale, chars: int = 0) -> tuple[float, float]:
    """(width, height) in inches of the legend column for `entries` rows, split in columns."""
    if entries == 0:
        return 0.0, 0.0
    row_in = 7.0 * 1.55 / 72.0
    per_col = max(int((max(scale.map_h_in, 3.0) - 0.25) / row_in), 1)
    ncol = math.ceil(entries / per_col)
    rows = math.ceil(entries / ncol)
    return 0.15 + _legend_col_in(chars) * ncol, 0.25 + rows * row_in


def _add_legend(fig: Figure, ax: Axes, handles: list[Line2D | Patch], scale: _Scale) -> None:
    chars = max(len(str(h.get_label())) for h in handles)
    w, _ = _legend_size(len(handles), scale, chars)
    ncol = max(round((w - 0.15) / _legend_col_in(chars)), 1)
    fig_w = fig.get_figwidth()
    left = ax.get_position().x1 + 0.1 / fig_w
    fig.legend(
        handles=handles,
        loc="upper left",
        bbox_to_anchor=(left, ax.get_position().y1),
        ncols=ncol,
        fontsize=7.0,
        frameon=False,
        handlelength=2.2,
        borderaxespad=0.0,
        labelspacing=0.45,
        columnspacing=1.0,
        alignment="left",
    )


def _save(fig: Figure, path: str | os.PathLike[str], dpi: int) -> None:
    if dpi <= 0:
        raise ValueError(f"dpi must be positive, got {dpi}")
    fmt = os.path.splitext(os.fspath(path))[1].lstrip(".").lower()
    if fmt not in FIGURE_FORMATS:
        raise ValueError(f"a figure is {', '.join(FIGURE_FORMATS)}, not {os.fspath(path)!r}")
    software = f"sweepteam (matplotlib {matplotlib.__version__})"
    # Each format names its metadata differently; no dates, so that a run's figure is its own.
    metadata = {
        "png": {"Software": software},
        "svg": {"Creator": software, "Date": None},
        "pdf": {"Creator": software, "Producer": software, "CreationDate": None},
    }[fmt]
    fig.savefig(os.fspath(path), dpi=dpi, facecolor="white", format=fmt, metadata=metadata)


TITLE_MAX_LENGTHS = 8  # robots whose path lengths the title lists one by one


def coverage_title(result: dict) -> str:
    """The coverage figure's title from result.json: the team, the coverage (and a partial
    run's verdict), each robot's path length (in metres on a map with a scale), or their range
    and mean for a large team."""
    metres = "cell_size_m" in result
    each = [r["path_length_m" if metres else "path_length"] for r in result["robots"]]
    if len(each) > TITLE_MAX_LENGTHS:  # a long list runs off the figure: its range and mean
        lengths = f"{min(each):.1f} to {max(each):.1f} (mean {sum(each) / len(each):.1f})"
    else:
        lengths = ", ".join(f"{x:.1f}" for x in each)
    if metres:
        lengths += f" m ({result['cell_size_m']:g} m cells)"
    verdict = result.get("verdict")
    cut = f" ({verdict} at tick {result.get('ticks')})" if verdict in (INTERRUPTED, TIMEOUT) else ""
    return (
        f"{result['map']}: {len(result['robots'])} robots, "
        f"coverage {100 * result['coverage']:.1f}%{cut}, path lengths {lengths}"
    )


def is_partial(result: dict) -> bool:
    """A run a signal or a timeout cut short: its uncovered cells are not covered *yet*."""
    return result.get("verdict") in (INTERRUPTED, TIMEOUT)


# --- checks --------------------------------------------------------------------------------


def _check_trace(trace: RobotTrace) -> None:
    n = len(trace.points)
    for i, j in trace.backtrack_segments:
        if not 0 <= i < j < n:
            raise ValueError(
                f"robot {trace.robot}: backtrack segment ({i}, {j}) outside points[0..{n - 1}]"
            )
