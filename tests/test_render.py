"""coverage.png / map pictures (sim_world.render): PNG, SVG and PDF, and their legends."""

from __future__ import annotations

import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import matplotlib
import numpy as np
import pytest
from PIL import Image

from sim_world.render import (
    RobotTrace,
    coverage_title,
    render_coverage,
    render_map,
    robot_colors,
)

# 10 rows x 20 cols: a wall all round, one block at rows 2-3 / cols 3-4 (upper left, so a flipped
# y axis would show), one at rows 6-7 / cols 13-14.
MAP = """
####################
#..................#
#..##..............#
#..##..............#
#..................#
#..................#
#............##....#
#............##....#
#..................#
####################
"""


def parse(ascii_map: str) -> np.ndarray:
    lines = [line for line in ascii_map.strip().splitlines()]
    return np.array([[ch == "." for ch in line] for line in lines], dtype=bool)


def serpentine(free: np.ndarray, cols: range) -> list[tuple[int, int]]:
    """Up-and-down sweep of the free cells of `cols` (obstacles skipped: a jump)."""
    points: list[tuple[int, int]] = []
    for i, c in enumerate(cols):
        rows = [r for r in range(free.shape[0]) if free[r, c]]
        points += [(r, c) for r in (rows if i % 2 == 0 else rows[::-1])]
    return points


def two_robot_traces(free: np.ndarray) -> list[RobotTrace]:
    left = serpentine(free, range(1, 10))
    right = serpentine(free, range(10, 19))
    # The jump over the upper-left block is a backtracking path.
    jumps = [
        (i, i + 1)
        for i in range(len(left) - 1)
        if abs(left[i][0] - left[i + 1][0]) + abs(left[i][1] - left[i + 1][1]) > 1
    ]
    return [
        RobotTrace(robot=1, points=left, backtrack_segments=jumps, start=left[0], end=left[-1]),
        RobotTrace(robot=2, points=right, start=right[0], end=right[-1]),
    ]


def load_rgb(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        assert im.format == "PNG"
        return np.asarray(im.convert("RGB")).astype(int)


def map_box(rgb: np.ndarray) -> tuple[int, int, int, int]:
    """(top, bottom, left, right) pixel box of a map with a closed wall: the outer wall rows and
    columns are the only lines of pixels that are dark almost all the way."""
    dark = rgb.max(axis=2) < 60
    col_counts, row_counts = dark.sum(axis=0), dark.sum(axis=1)
    cols = np.flatnonzero(col_counts > 0.9 * col_counts.max())
    rows = np.flatnonzero(row_counts > 0.9 * row_counts.max())
    return int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max())


def cell_pixels(rgb: np.ndarray, shape: tuple[int, int], cell: tuple[int, int]) -> np.ndarray:
    """Pixels of the upper-left inner part of `cell`: clear of the path drawn through its centre
    and of the grid lines on its edges."""
    top, bottom, left, right = map_box(rgb)
    h = (bottom - top + 1) / shape[0]
    w = (right - left + 1) / shape[1]
    r, c = cell
    y0, y1 = int(top + (r + 0.12) * h), int(top + (r + 0.38) * h)
    x0, x1 = int(left + (c + 0.12) * w), int(left + (c + 0.38) * w)
    return rgb[y0 : y1 + 1, x0 : x1 + 1].reshape(-1, 3)


def count_near(rgb: np.ndarray, color: tuple[float, float, float], tol: int = 25) -> int:
    target = np.array(color) * 255
    return int((np.abs(rgb - target).max(axis=2) <= tol).sum())


def test_coverage_png_shows_map_and_each_robot(tmp_path: Path) -> None:
    free = parse(MAP)
    traces = two_robot_traces(free)
    out = tmp_path / "coverage.png"
    render_coverage(out, free, traces, covered=free.copy(), title="R1: 60.0  R2: 58.0", dpi=100)

    rgb = load_rgb(out)
    top, bottom, left, right = map_box(rgb)
    aspect = (right - left + 1) / (bottom - top + 1)
    assert aspect == pytest.approx(20 / 10, rel=0.03)
    # Obstacles dark; row 0 at the top (the block is in the upper left, not the lower left).
    assert cell_pixels(rgb, free.shape, (2, 3)).mean() < 40
    assert cell_pixels(rgb, free.shape, (7, 3)).mean() > 200
    assert cell_pixels(rgb, free.shape, (6, 13)).mean() < 40
    for color in robot_colors(2):
        assert count_near(rgb, color) > 50


def test_missed_floor_is_marked_red(tmp_path: Path) -> None:
    free = parse(MAP)
    covered = free.copy()
    covered[4:6, 8:12] = False  # a hole no robot swept
    out = tmp_path / "coverage.png"
    render_coverage(out, free, two_robot_traces(free), covered=covered, dpi=100)

    rgb = load_rgb(out)
    missed = cell_pixels(rgb, free.shape, (4, 9)).mean(axis=0)
    swept = cell_pixels(rgb, free.shape, (8, 16)).mean(axis=0)
    assert missed[0] - missed[1] > 40  # red clearly above green
    assert abs(swept[0] - swept[1]) < 10  # gray


def test_dead_robot_and_unreachable_floor(tmp_path: Path) -> None:
    free = parse(MAP)
    free[1:9, 17] = False  # wall off column 18: free but unreachable
    traces = two_robot_traces(free)
    dead = RobotTrace(
        robot=2,
        points=traces[1].points[:5],
        start=traces[1].start,
        end=traces[1].points[4],
        alive=False,
    )
    out = tmp_path / "coverage.png"
    render_coverage(out, free, [traces[0], dead], covered=free, dpi=100)
    rgb = load_rgb(out)
    assert count_near(rgb, (0.9, 0.0, 0.0), tol=30) > 20  # the red X
    # Unreachable floor is gray, not hatched red, and not counted as missed.
    gray = cell_pixels(rgb, free.shape, (4, 18)).mean(axis=0)
    assert abs(gray[0] - gray[1]) < 10 and 80 < gray.mean() < 200


def test_bad_backtrack_segment_is_an_error(tmp_path: Path) -> None:
    free = parse(MAP)
    trace = RobotTrace(
        robot=1, points=[(1, 1), (1, 2)], backtrack_segments=[(0, 5)], start=(1, 1), end=(1, 2)
    )
    with pytest.raises(ValueError, match="robot 1"):
        render_coverage(tmp_path / "x.png", free, [trace])


def test_many_robots_on_a_big_map(tmp_path: Path) -> None:
    free = np.ones((256, 256), dtype=bool)
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
    free[100:140, 60:200] = False
    traces = []
    for k in range(25):
        c = 5 + 10 * k
        pts = [(1, c), (99, c), (99, c + 1), (1, c + 1)]
        traces.append(
            RobotTrace(
                robot=k + 1,
                points=pts,
                backtrack_segments=[(1, 2)],
                start=pts[0],
                end=pts[-1],
                alive=k != 3,
            )
        )
    out = tmp_path / "big.png"
    render_coverage(out, free, traces, title="256x256, 25 robots", dpi=80)
    with Image.open(out) as im:
        width, height = im.size
    assert max(width, height) <= 12 * 80 + 1  # the figure is capped at 12 in


def test_render_map(tmp_path: Path) -> None:
    free = parse(MAP)
    out = tmp_path / "map.png"
    render_map(out, free, starts=[(1, 1), (8, 18)], title="drawn", dpi=100)
    rgb = load_rgb(out)
    top, bottom, left, right = map_box(rgb)
    assert (right - left + 1) / (bottom - top + 1) == pytest.approx(2.0, rel=0.03)
    assert cell_pixels(rgb, free.shape, (2, 3)).mean() < 40
    assert cell_pixels(rgb, free.shape, (5, 9)).mean() > 200
    for color in robot_colors(2):
        assert count_near(rgb, color) > 10


def test_render_does_not_import_pyplot() -> None:
    code = "import sys, sim_world.render; sys.exit('matplotlib.pyplot' in sys.modules)"
    root = Path(__file__).resolve().parents[1]
    assert subprocess.run([sys.executable, "-c", code], cwd=root).returncode == 0


def _svg_texts(path: Path) -> list[str]:
    return [t.text or "" for t in ET.parse(path).iter("{http://www.w3.org/2000/svg}text")]


def _legend_svg(tmp_path: Path, free: np.ndarray, **kwargs: object) -> list[str]:
    """The texts of an SVG coverage figure, drawn with text kept as text (not as paths)."""
    out = tmp_path / "coverage.svg"
    with matplotlib.rc_context({"svg.fonttype": "none"}):
        render_coverage(out, free, two_robot_traces(free), **kwargs)  # type: ignore[arg-type]
    return _svg_texts(out)


def test_unreachable_floor_has_a_legend_entry(tmp_path: Path) -> None:
    free = parse(MAP)
    assert not any("unreachable" in t for t in _legend_svg(tmp_path, free, covered=free))
    free[1:9, 17] = False  # wall off column 18: 8 free cells no start reaches
    texts = _legend_svg(tmp_path, free, covered=free)
    assert "unreachable (8)" in texts, texts
    assert not any(t.startswith("missed") for t in texts)


def test_a_partial_runs_uncovered_floor_is_not_called_missed(tmp_path: Path) -> None:
    free = parse(MAP)
    covered = free.copy()
    covered[4:6, 8:12] = False
    texts = _legend_svg(tmp_path, free, covered=covered, missed_label="not covered yet")
    assert "not covered yet (8)" in texts and not any(t.startswith("missed") for t in texts)
    assert "missed (8)" in _legend_svg(tmp_path, free, covered=covered)


@pytest.mark.parametrize(("suffix", "magic"), [(".svg", b"<?xml"), (".pdf", b"%PDF-")])
def test_figures_as_svg_and_pdf(tmp_path: Path, suffix: str, magic: bytes) -> None:
    free = parse(MAP)
    covered = free.copy()
    covered[4:6, 8:12] = False
    out = tmp_path / f"coverage{suffix}"
    render_coverage(out, free, two_robot_traces(free), covered=covered, title="a run")
    render_map(tmp_path / f"map{suffix}", free, title="a map")
    for path in (out, tmp_path / f"map{suffix}"):
        data = path.read_bytes()
        assert data.startswith(magic), data[:20]
        assert b"CreationDate" not in data  # no date: the same run draws the same file
    if suffix == ".svg":
        assert ET.parse(out).getroot().tag == "{http://www.w3.org/2000/svg}svg"


def test_a_figure_in_another_format_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="png, svg, pdf"):
        render_map(tmp_path / "map.gif", parse(MAP))


def test_the_title_lists_a_small_teams_paths_and_sums_up_a_large_ones() -> None:
    small = {"map": "fig6", "coverage": 1.0, "robots": [{"path_length": x} for x in (1, 2.25)]}
    assert coverage_title(small) == "fig6: 2 robots, coverage 100.0%, path lengths 1.0, 2.2"
    large = {
        "map": "cave",
        "coverage": 0.5,
        "verdict": "interrupted",
        "ticks": 40,
        "cell_size_m": 0.05,
        "robots": [{"path_length_m": 10.0 + x} for x in range(32)],
    }
    assert coverage_title(large) == (
        "cave: 32 robots, coverage 50.0% (interrupted at tick 40), path lengths 10.0 to 41.0"
        " (mean 25.5) m (0.05 m cells)"
    )
