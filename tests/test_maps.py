"""Map loader, file formats, built-in maps and start placement (sim_world.maps,
sim_world.map_files, sim_world.map_gen)."""

from __future__ import annotations

import hashlib
from collections import deque
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from sim_world import map_gen, maps_large
from sim_world.map_files import format_ascii_map, parse_ascii_map
from sim_world.maps import (
    GridMap,
    MapError,
    builtin_map_names,
    corner_starts,
    describe_builtin_maps,
    label_components,
    load_map,
    random_starts,
    reachable_mask,
    side_by_side_starts,
)

DRAWN = """\
#########
#...#...#
#.#.#.#.#
#.#...#.#
#...#...#
#########
"""
FREE = parse_ascii_map(DRAWN)


def _grey(free: np.ndarray, dark: int = 0, light: int = 255) -> np.ndarray:
    return np.where(free, light, dark).astype(np.uint8)


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def _pgm_p5(path: Path, pixels: np.ndarray, maxval: int = 255) -> Path:
    rows, cols = pixels.shape
    path.write_bytes(f"P5\n{cols} {rows}\n{maxval}\n".encode() + pixels.astype(np.uint8).tobytes())
    return path


def _ros_yaml(folder: Path, image: str = "floor.pgm", **overrides: object) -> Path:
    keys: dict[str, object] = {
        "image": image,
        "resolution": 0.05,
        "origin": "[-1.0, -2.0, 0.0]",
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
    }
    keys.update(overrides)
    text = "".join(f"{key}: {value}\n" for key, value in keys.items() if value is not None)
    return _write(folder / "floor.yaml", text)


# -- every format gives the same grid ------------------------------------------------------------


def _as_png_l(tmp: Path) -> Path:
    Image.fromarray(_grey(FREE), mode="L").save(tmp / "m.png")
    return tmp / "m.png"


def _as_png_rgb(tmp: Path) -> Path:
    rgb = np.zeros((*FREE.shape, 3), dtype=np.uint8)
    rgb[FREE] = (255, 255, 255)
    rgb[~FREE] = (200, 30, 30)  # luminance 81: dark
    Image.fromarray(rgb, mode="RGB").save(tmp / "m.png")
    return tmp / "m.png"


def _as_png_rgba(tmp: Path) -> Path:
    rgba = np.full((*FREE.shape, 4), 255, dtype=np.uint8)
    rgba[~FREE, 3] = 0  # white but fully transparent: obstacle
    Image.fromarray(rgba, mode="RGBA").save(tmp / "m.png")
    return tmp / "m.png"


def _as_png_16bit(tmp: Path) -> Path:
    pixels = np.where(FREE, 40000, 30000).astype(np.uint16)  # the threshold is 32767.5
    Image.fromarray(pixels).save(tmp / "m.png")
    return tmp / "m.png"


def _as_png_1bit(tmp: Path) -> Path:
    Image.fromarray(FREE).convert("1").save(tmp / "m.png")
    return tmp / "m.png"


def _as_pgm(tmp: Path) -> Path:
    Image.fromarray(_grey(FREE, dark=127, light=128), mode="L").save(tmp / "m.pgm")
    return tmp / "m.pgm"


def _as_plain_pgm_maxval_1(tmp: Path) -> Path:
    body = "\n".join(" ".join("1" if v else "0" for v in row) for row in FREE)
    return _write(tmp / "m.pgm", f"P2\n{FREE.shape[1]} {FREE.shape[0]}\n1\n{body}\n")


def _as_yaml(tmp: Path) -> Path:
    # 0.196 < p < 0.65 is unknown, and unknown is an obstacle: v=150 gives p=0.41.
    _pgm_p5(tmp / "floor.pgm", _grey(FREE, dark=150, light=254))
    return _ros_yaml(tmp)


def _as_yaml_negate(tmp: Path) -> Path:
    Image.fromarray(_grey(FREE, dark=255, light=0), mode="L").save(tmp / "floor.png")
    return _ros_yaml(tmp, image="floor.png", negate=1, mode="trinary")


def _as_yaml_scale(tmp: Path) -> Path:
    (tmp / "img").mkdir()
    _pgm_p5(tmp / "img" / "floor.pgm", _grey(FREE, dark=0, light=230))  # p(230) = 0.098
    return _ros_yaml(tmp, image="img/floor.pgm", mode="scale", occupied_thresh=0.9)


def _as_yaml_raw(tmp: Path) -> Path:
    _pgm_p5(tmp / "floor.pgm", _grey(FREE, dark=100, light=0))  # raw: occupancy = value
    return _ros_yaml(tmp, mode="raw")


def _as_movingai(tmp: Path) -> Path:
    body = DRAWN.replace("#", "@")
    body = body.replace("#########", "@@TTTTT@@", 1)
    rows = body.splitlines()
    rows[1] = "@GS.@...@"
    rows[4] = "@...W...@"
    text = "type octile\nheight 6\nwidth 9\nmap\n" + "\n".join(rows) + "\n"
    return _write(tmp / "m.map", text)


def _as_txt(tmp: Path) -> Path:
    # Trailing whitespace and trailing blank lines are ignored.
    text = "\n".join(line + "  " for line in DRAWN.splitlines()) + "\n\n   \n"
    return _write(tmp / "m.txt", text)


@pytest.mark.parametrize(
    "writer",
    [
        _as_png_l,
        _as_png_rgb,
        _as_png_rgba,
        _as_png_16bit,
        _as_png_1bit,
        _as_pgm,
        _as_plain_pgm_maxval_1,
        _as_yaml,
        _as_yaml_negate,
        _as_yaml_scale,
        _as_yaml_raw,
        _as_movingai,
        _as_txt,
    ],
)
def test_every_format_loads_the_same_grid(tmp_path: Path, writer) -> None:
    path = writer(tmp_path)
    grid = load_map(path)
    assert grid.free.dtype == bool
    np.testing.assert_array_equal(grid.free, FREE)
    assert grid.name == path.stem
    assert grid.source == str(path)
    assert load_map(str(path)).free.tolist() == FREE.tolist()


def test_ros_thresholds_and_trinary_alpha_follow_map_server(tmp_path: Path) -> None:
    # p = (255 - v) / 255: v=200 -> 0.216 (unknown at free_thresh 0.196, free at 0.25).
    pixels = np.array([[255, 200, 0]], dtype=np.uint8)
    _pgm_p5(tmp_path / "floor.pgm", pixels)
    _ros_yaml(tmp_path)
    assert load_map(tmp_path / "floor.yaml").free.tolist() == [[True, False, False]]
    _ros_yaml(tmp_path, free_thresh=0.25)
    assert load_map(tmp_path / "floor.yaml").free.tolist() == [[True, True, False]]
    # In trinary mode map_server averages alpha in with the colour: white at alpha 0 is
    # v = 191.25, p = 0.25: not free at 0.196. In scale mode alpha is left out: free.
    rgba = np.array([[[255, 255, 255, 255], [255, 255, 255, 0]]], dtype=np.uint8)
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "floor.png")
    _ros_yaml(tmp_path, image="floor.png")
    assert load_map(tmp_path / "floor.yaml").free.tolist() == [[True, False]]
    _ros_yaml(tmp_path, image="floor.png", mode="scale")
    assert load_map(tmp_path / "floor.yaml").free.tolist() == [[True, True]]


def test_image_threshold_is_half_the_maximum(tmp_path: Path) -> None:
    Image.fromarray(np.array([[127, 128, 0, 255]], dtype=np.uint8), mode="L").save(
        tmp_path / "t.png"
    )
    assert load_map(tmp_path / "t.png").free.tolist() == [[False, True, False, True]]


# -- malformed input: one-line MapError naming the problem ---------------------------------------


def _bad_txt_ragged(tmp: Path) -> Path:
    return _write(tmp / "bad.txt", "####\n#..#\n#...#\n####\n")


def _bad_txt_char(tmp: Path) -> Path:
    return _write(tmp / "bad.txt", "####\n#.x#\n####\n")


def _bad_txt_comment(tmp: Path) -> Path:
    return _write(tmp / "bad.txt", "; a comment\n####\n")


def _bad_txt_empty(tmp: Path) -> Path:
    return _write(tmp / "bad.txt", "\n  \n")


def _bad_txt_no_free(tmp: Path) -> Path:
    return _write(tmp / "bad.txt", "###\n###\n")


def _bad_txt_not_utf8(tmp: Path) -> Path:
    (tmp / "bad.txt").write_bytes(b"##\n#\xff\n")
    return tmp / "bad.txt"


def _bad_map_header(tmp: Path) -> Path:
    return _write(tmp / "bad.map", "type octile\nwidth 2\nheight 2\nmap\n..\n..\n")


def _bad_map_type(tmp: Path) -> Path:
    return _write(tmp / "bad.map", "type hex\nheight 2\nwidth 2\nmap\n..\n..\n")


def _bad_map_no_map_line(tmp: Path) -> Path:
    return _write(tmp / "bad.map", "type octile\nheight 2\nwidth 2\n..\n..\n")


def _bad_map_line_count(tmp: Path) -> Path:
    return _write(tmp / "bad.map", "type octile\nheight 3\nwidth 2\nmap\n..\n..\n")


def _bad_map_line_length(tmp: Path) -> Path:
    return _write(tmp / "bad.map", "type octile\nheight 2\nwidth 2\nmap\n..\n...\n")


def _bad_map_no_free(tmp: Path) -> Path:
    return _write(tmp / "bad.map", "type octile\nheight 1\nwidth 2\nmap\n@T\n")


def _bad_yaml_missing_key(tmp: Path) -> Path:
    _pgm_p5(tmp / "floor.pgm", _grey(FREE))
    return _ros_yaml(tmp, free_thresh=None)


def _bad_yaml_threshold(tmp: Path) -> Path:
    _pgm_p5(tmp / "floor.pgm", _grey(FREE))
    return _ros_yaml(tmp, occupied_thresh="high")


def _bad_yaml_threshold_range(tmp: Path) -> Path:
    _pgm_p5(tmp / "floor.pgm", _grey(FREE))
    return _ros_yaml(tmp, free_thresh=1.5)


def _bad_yaml_negate(tmp: Path) -> Path:
    _pgm_p5(tmp / "floor.pgm", _grey(FREE))
    return _ros_yaml(tmp, negate=2)


def _bad_yaml_mode(tmp: Path) -> Path:
    _pgm_p5(tmp / "floor.pgm", _grey(FREE))
    return _ros_yaml(tmp, mode="fancy")


def _bad_yaml_origin(tmp: Path) -> Path:
    _pgm_p5(tmp / "floor.pgm", _grey(FREE))
    return _ros_yaml(tmp, origin="[1.0, 2.0]")


def _bad_yaml_missing_image(tmp: Path) -> Path:
    return _ros_yaml(tmp, image="nowhere.pgm")


def _bad_yaml_syntax(tmp: Path) -> Path:
    return _write(tmp / "bad.yaml", "image: [unclosed\nresolution: 0.05\n")


def _bad_yaml_not_mapping(tmp: Path) -> Path:
    return _write(tmp / "bad.yml", "- image\n- resolution\n")


def _bad_yaml_image_garbage(tmp: Path) -> Path:
    (tmp / "floor.pgm").write_bytes(b"this is not a picture\n")
    return _ros_yaml(tmp)


def _bad_png_garbage(tmp: Path) -> Path:
    (tmp / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really\n")
    return tmp / "bad.png"


def _bad_png_empty(tmp: Path) -> Path:
    (tmp / "bad.png").write_bytes(b"")
    return tmp / "bad.png"


def _bad_png_all_dark(tmp: Path) -> Path:
    Image.fromarray(np.zeros((4, 4), dtype=np.uint8), mode="L").save(tmp / "bad.png")
    return tmp / "bad.png"


def _bad_pgm_truncated(tmp: Path) -> Path:
    (tmp / "bad.pgm").write_bytes(b"P5\n4 4\n255\n\x00\x01")
    return tmp / "bad.pgm"


def _bad_extension(tmp: Path) -> Path:
    return _write(tmp / "bad.csv", "0,1\n1,0\n")


def _bad_not_found(tmp: Path) -> Path:
    return tmp / "missing.txt"


def _bad_directory(tmp: Path) -> Path:
    (tmp / "folder.txt").mkdir()
    return tmp / "folder.txt"


@pytest.mark.parametrize(
    ("writer", "expected"),
    [
        (_bad_txt_ragged, "line 3, column 5"),
        (_bad_txt_char, "line 2, column 3: unexpected character 'x'"),
        (_bad_txt_comment, "line 1, column 1: unexpected character ';'"),
        (_bad_txt_empty, "map is empty"),
        (_bad_txt_no_free, "no free cell"),
        (_bad_txt_not_utf8, "not UTF-8"),
        (_bad_map_header, "line 2: expected 'height"),
        (_bad_map_type, "unsupported map type 'hex'"),
        (_bad_map_no_map_line, "line 4: expected 'map'"),
        (_bad_map_line_count, "header says height 3, file has 2 map lines"),
        (_bad_map_line_length, "line 6: 3 characters, header says width 2"),
        (_bad_map_no_free, "no free cell"),
        (_bad_yaml_missing_key, "missing required key(s): free_thresh"),
        (_bad_yaml_threshold, "'occupied_thresh' must be a number, got 'high'"),
        (_bad_yaml_threshold_range, "'free_thresh' must be in [0, 1]"),
        (_bad_yaml_negate, "'negate' must be 0 or 1"),
        (_bad_yaml_mode, "'mode' must be one of trinary, scale, raw"),
        (_bad_yaml_origin, "'origin' must be a list [x, y, yaw]"),
        (_bad_yaml_missing_image, "image 'nowhere.pgm' not found"),
        (_bad_yaml_syntax, "invalid YAML"),
        (_bad_yaml_not_mapping, "must be a mapping"),
        (_bad_yaml_image_garbage, "not an image"),
        (_bad_png_garbage, "cannot read image: Truncated"),
        (_bad_png_empty, "not an image"),
        (_bad_png_all_dark, "no free cell"),
        (_bad_pgm_truncated, "cannot read image"),
        (_bad_extension, "unknown map extension '.csv'"),
        (_bad_not_found, "file not found"),
        (_bad_directory, "not a regular file"),
    ],
)
def test_malformed_map_raises_one_line_map_error(tmp_path: Path, writer, expected: str) -> None:
    path = writer(tmp_path)
    with pytest.raises(MapError) as info:
        load_map(path)
    message = str(info.value)
    assert expected in message
    assert "\n" not in message
    assert message.startswith(str(path)) or message.startswith(str(tmp_path))
    assert isinstance(info.value, ValueError)


def test_unknown_builtin_lists_the_known_names() -> None:
    with pytest.raises(MapError) as info:
        load_map("fig7")
    message = str(info.value)
    assert message.startswith("fig7: ")
    assert "no such built-in map" in message
    assert ", ".join(builtin_map_names()) in message
    assert "\n" not in message


def test_grid_map_owns_a_read_only_copy() -> None:
    free = FREE.copy()
    grid = GridMap(name="drawn", free=free, source="test")
    free[1, 1] = False
    assert grid.free[1, 1]
    with pytest.raises(ValueError):
        grid.free[1, 1] = False
    with pytest.raises(MapError):
        GridMap(name="flat", free=np.ones(3, dtype=bool), source="test")


# -- built-in maps -------------------------------------------------------------------------------

SIZES = {
    "cave": (128, 128),
    "cave1024": (1024, 1024),
    "fig5": (30, 30),
    "fig6": (30, 30),
    "maze": (256, 256),
    "office": (80, 120),
    "office1024": (1024, 1024),
    "open256": (256, 256),
    "warehouse": (100, 160),
}


def test_builtin_names_are_sorted_and_complete() -> None:
    assert builtin_map_names() == sorted(SIZES)


@pytest.mark.parametrize("name", sorted(SIZES))
def test_builtin_map_loads_closed_and_connected(name: str) -> None:
    grid = load_map(name)
    assert grid.name == name
    assert grid.source == f"builtin:{name}"
    assert grid.free.shape == SIZES[name]
    assert grid.description and "\n" not in grid.description
    assert not grid.free[[0, -1], :].any() and not grid.free[:, [0, -1]].any()
    _, sizes = label_components(grid.free)
    assert len(sizes) == 1  # every free cell reachable from every other


def test_describe_builtin_maps_matches_the_maps() -> None:
    rows = describe_builtin_maps()
    assert [row["name"] for row in rows] == sorted(SIZES)
    for row in rows:
        grid = load_map(row["name"])
        assert (row["rows"], row["cols"]) == SIZES[row["name"]]
        assert row["free_cells"] == int(grid.free.sum()) > 0
        assert row["description"] == grid.description


def test_builtin_files_are_exactly_what_the_generator_writes() -> None:
    texts = map_gen.generate_all()
    for name, text in texts.items():
        committed = (map_gen.MAPS_DIR / f"{name}.txt").read_text(encoding="utf-8")
        assert committed == text, f"{name}.txt is stale: run python -m sim_world.map_gen"


# sha256 of the packed cells: a change to a generator (or to numpy's generator) shows here
GENERATED_DIGESTS = {"cave1024": "c58b748964a00db2", "office1024": "0a9bc9716122a00c"}


@pytest.mark.parametrize("name", sorted(maps_large.GENERATED))
def test_generated_builtins_are_the_same_grid_every_time(name: str) -> None:
    # generated when loaded from a fixed seed: a fresh generation gives the very same cells
    fresh = maps_large.GENERATED[name]()
    assert np.array_equal(fresh, load_map(name).free)
    assert fresh.sum() > 0.6 * fresh.size
    assert hashlib.sha256(np.packbits(fresh).tobytes()).hexdigest()[:16] == GENERATED_DIGESTS[name]


def test_paper_workspaces_fit_their_placements() -> None:
    fig5 = load_map("fig5").free
    assert side_by_side_starts(fig5, 2) == [(1, 1), (1, 2)]
    fig6 = load_map("fig6").free
    assert corner_starts(fig6, 4) == [(1, 1), (1, 28), (28, 1), (28, 28)]


# -- connectivity --------------------------------------------------------------------------------

POCKET = """\
#######
#...#.#
#...##.
#.....#
#######
"""  # (1, 5) and (2, 6) touch the room only at corners


def test_reachable_mask_leaves_out_a_diagonal_pocket() -> None:
    free = parse_ascii_map(POCKET)
    reach = reachable_mask(free, [(1, 1)])
    assert reach[1:4, 1:4].all() and reach[3, 4:6].all()
    assert not reach[1, 5] and not reach[2, 6]
    assert int(reach.sum()) == int(free.sum()) - 2
    both = reachable_mask(free, [(1, 1), (1, 5)])
    assert both[1, 5] and not both[2, 6]
    assert not reachable_mask(free, []).any()


def test_reachable_mask_rejects_bad_starts() -> None:
    free = parse_ascii_map(POCKET)
    with pytest.raises(ValueError, match="obstacle"):
        reachable_mask(free, [(0, 0)])
    with pytest.raises(ValueError, match="outside"):
        reachable_mask(free, [(9, 9)])


def _bfs_reach(free: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    seen = np.zeros_like(free)
    seen[start] = True
    queue = deque([start])
    while queue:
        r, c = queue.popleft()
        for nr, nc in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if 0 <= nr < free.shape[0] and 0 <= nc < free.shape[1] and free[nr, nc]:
                if not seen[nr, nc]:
                    seen[nr, nc] = True
                    queue.append((nr, nc))
    return seen


grids = st.integers(1, 9).flatmap(
    lambda rows: st.integers(1, 9).flatmap(
        lambda cols: st.lists(st.booleans(), min_size=rows * cols, max_size=rows * cols).map(
            lambda cells: np.array(cells, dtype=bool).reshape(rows, cols)
        )
    )
)


@settings(max_examples=150, deadline=None)
@given(grids)
def test_components_agree_with_breadth_first_search(free: np.ndarray) -> None:
    labels, sizes = label_components(free)
    assert int(sizes.sum()) == int(free.sum())
    for r, c in np.argwhere(free):
        start = (int(r), int(c))
        expected = _bfs_reach(free, start)
        np.testing.assert_array_equal(reachable_mask(free, [start]), expected)
        assert sizes[labels[start]] == int(expected.sum())
    assert parse_ascii_map(format_ascii_map(free)).tolist() == free.tolist()


# -- placement -----------------------------------------------------------------------------------

TWO_ROOMS = """\
###########
#..#......#
#..#......#
####......#
#.........#
###########
"""  # the 2x2 room at the top-left is sealed off; the big room is the largest component


def _assert_good_placement(free: np.ndarray, cells: list[tuple[int, int]], n: int) -> None:
    assert len(cells) == n == len(set(cells))
    assert all(type(r) is int and type(c) is int for r, c in cells)
    assert all(free[cell] for cell in cells)
    if cells:
        assert reachable_mask(free, cells[:1])[tuple(np.array(cells).T)].all()


@pytest.mark.parametrize("n", [0, 1, 2, 4, 5, 8, 20])
@pytest.mark.parametrize("name", ["fig5", "fig6", "office"])
def test_placements_give_distinct_cells_in_one_component(name: str, n: int) -> None:
    free = load_map(name).free
    rng = np.random.default_rng(7)
    for cells in (
        corner_starts(free, n),
        side_by_side_starts(free, n),
        random_starts(free, n, rng),
    ):
        _assert_good_placement(free, cells, n)


def test_placements_use_the_largest_component() -> None:
    free = parse_ascii_map(TWO_ROOMS)
    big = reachable_mask(free, [(4, 5)])
    assert corner_starts(free, 1) == [(1, 4)]  # not (1, 1): that room is sealed off
    assert side_by_side_starts(free, 3) == [(1, 4), (1, 5), (1, 6)]
    cells = random_starts(free, 10, np.random.default_rng(1))
    assert all(big[cell] for cell in cells)


def test_corner_starts_spread_further_robots_along_the_border() -> None:
    free = load_map("fig5").free
    cells = corner_starts(free, 8)
    assert cells[:4] == [(1, 1), (1, 28), (28, 1), (28, 28)]
    # Then the middles of the top, right, bottom and left edges.
    assert cells[4:] == [(1, 14), (14, 28), (28, 14), (14, 1)]


def test_side_by_side_falls_back_to_a_compact_cluster() -> None:
    free = parse_ascii_map("#####\n#..##\n#...#\n#####\n")
    cells = side_by_side_starts(free, 5)
    _assert_good_placement(free, cells, 5)
    assert cells[0] == (1, 1)


def test_random_starts_repeat_with_the_same_seed() -> None:
    free = load_map("fig6").free
    first = random_starts(free, 6, np.random.default_rng(42))
    again = random_starts(free, 6, np.random.default_rng(42))
    other = random_starts(free, 6, np.random.default_rng(43))
    assert first == again
    assert first != other


def test_too_many_robots_is_a_one_line_error() -> None:
    free = parse_ascii_map(TWO_ROOMS)
    size = int(reachable_mask(free, [(4, 5)]).sum())
    for place in (
        lambda: corner_starts(free, size + 1),
        lambda: side_by_side_starts(free, size + 1),
        lambda: random_starts(free, size + 1, np.random.default_rng(0)),
    ):
        with pytest.raises(ValueError, match=f"cannot place {size + 1} robots") as info:
            place()
        assert "\n" not in str(info.value)
    assert len(random_starts(free, size, np.random.default_rng(0))) == size
