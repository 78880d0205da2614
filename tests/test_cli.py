"""The command line as a user meets it (deploy.cli, the README's commands).

`sweepteam maps` lists the built-ins; `sweepteam sim` writes result.json, events.jsonl and
coverage.png and exits 0 (complete) / 1 (incomplete) / 2 (bad input, one stderr line naming the
problem, no traceback). Most runs call `deploy.cli.main` in-process; a few run the real module
in a subprocess to see what a shell sees.
"""

from __future__ import annotations

import io
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from deploy.cli import main
from sim_world.maps import (
    REAL_MAPS,
    builtin_map_names,
    corner_starts,
    load_map,
    random_starts,
)

ROOT = Path(__file__).resolve().parents[1]

RESULT_FIELDS = {
    "coverage",
    "reachable_cells",
    "covered_cells",
    "unreachable_cells",
    "total_path_length",
    "lower_bound",
    "overlap",
    "makespan",
    "collisions",
    "robots",
    "map",
    "seed",
    "mode",
    "wall_time_s",
    "messages",
}
ROBOT_FIELDS = {"id", "start", "end", "path_length", "regions", "backtracks", "alive"}


def run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def run_module(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "deploy.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
        stdin=subprocess.DEVNULL,
    )


# -- sweepteam maps --------------------------------------------------------------------------


def _check_maps_listing(out: str) -> None:
    builtins, real = out.strip().split("\n\n")  # the built-ins, then the shipped real maps
    lines = builtins.splitlines()
    names = builtin_map_names()
    assert len(lines) == len(names) + 1  # a header, then one line per map
    assert [ln.split()[0] for ln in real.splitlines()[1:]] == sorted(REAL_MAPS, key=str.lower)
    for name in names:
        grid = load_map(name)
        rows, cols = grid.free.shape
        line = next((ln for ln in lines if ln.split()[0] == name), None)
        assert line is not None, f"{name} missing from `sweepteam maps`"
        assert re.search(rf"\b{rows}\s*x\s*{cols}\b", line), line
        assert str(int(grid.free.sum())) in line.split()


def test_maps_lists_every_builtin_with_its_size(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(["maps"], capsys)
    assert code == 0
    assert err == ""
    _check_maps_listing(out)
    assert {"fig5", "fig6"} <= set(builtin_map_names())


def test_maps_json(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run_cli(["maps", "--json"], capsys)
    assert code == 0
    listing = json.loads(out)
    assert [m["name"] for m in listing] == builtin_map_names()
    for m in listing:
        free = load_map(m["name"]).free
        assert (m["rows"], m["cols"], m["free_cells"]) == (*free.shape, int(free.sum()))


def test_maps_as_a_real_process(tmp_path: Path) -> None:
    proc = run_module(["maps"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    _check_maps_listing(proc.stdout)


# -- sweepteam sim: outputs ------------------------------------------------------------------


def _load_outputs(out: Path) -> tuple[dict, list[dict]]:
    result = json.loads((out / "result.json").read_text())
    events = []
    for number, line in enumerate((out / "events.jsonl").read_text().splitlines(), start=1):
        event = json.loads(line)  # every line valid JSON on its own
        assert isinstance(event, dict), f"line {number}"
        assert {"tick", "robot", "event"} <= set(event), f"line {number}: {event}"
        events.append(event)
    return result, events


def test_sim_fig6_writes_the_three_outputs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    code, stdout, err = run_cli(
        ["sim", "--map", "fig6", "--robots", "4", "--placement", "corners", "--out", str(out)],
        capsys,
    )
    assert code == 0, err
    assert err == ""  # no progress when stderr is not a terminal
    assert str(out) in stdout
    result, events = _load_outputs(out)

    assert RESULT_FIELDS <= set(result), RESULT_FIELDS - set(result)
    assert result["map"] == "fig6" and result["seed"] == 0 and result["mode"] == "sim"
    assert result["coverage"] == 1.0
    assert result["covered_cells"] == result["reachable_cells"] == int(load_map("fig6").free.sum())
    assert result["unreachable_cells"] == 0
    assert result["collisions"] == 0
    assert result["lower_bound"] == result["reachable_cells"] - 4
    assert result["overlap"] == pytest.approx(
        result["total_path_length"] / result["lower_bound"], abs=1e-3
    )
    assert result["makespan"] > 0 and isinstance(result["makespan"], int)
    assert isinstance(result["wall_time_s"], int | float) and result["wall_time_s"] >= 0
    assert isinstance(result["messages"], dict) and result["messages"]
    assert all(isinstance(k, str) and isinstance(v, int) for k, v in result["messages"].items())

    robots = result["robots"]
    assert [r["id"] for r in robots] == [1, 2, 3, 4]
    expected_starts = corner_starts(load_map("fig6").free, 4)
    for rec, start in zip(robots, expected_starts, strict=True):
        assert ROBOT_FIELDS <= set(rec), ROBOT_FIELDS - set(rec)
        assert rec["start"] == list(start)
        assert len(rec["end"]) == 2 and all(isinstance(x, int) for x in rec["end"])
        assert rec["alive"] is True
        assert rec["path_length"] >= 0 and rec["regions"] >= 1 and rec["backtracks"] >= 0
    assert result["total_path_length"] == pytest.approx(
        sum(r["path_length"] for r in robots), abs=1e-3
    )

    assert events[-1]["event"] == "end"
    starts = [e for e in events if e["event"] == "start"]
    assert [e["cell"] for e in starts] == [list(s) for s in expected_starts]
    moves = [e for e in events if e["event"] == "move"]
    assert moves and all(e["granted"] for e in moves)
    # the last cell of every robot in the events is its "end" in result.json
    final = {e["robot"]: e["cell"] for e in starts}
    for e in moves:
        final[e["robot"]] = e["dst"]
    assert [final[r["id"]] for r in robots] == [r["end"] for r in robots]

    with Image.open(out / "coverage.png") as image:
        image.verify()
    with Image.open(out / "coverage.png") as image:
        assert image.format == "PNG"
        assert image.size[0] > 30 and image.size[1] > 30


def test_sim_with_explicit_starts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "explicit"
    code, _, err = run_cli(
        ["sim", "--map", "fig5", "--starts", "1,1; 28,28", "--out", str(out)], capsys
    )
    assert code == 0, err
    result, events = _load_outputs(out)
    assert [r["start"] for r in result["robots"]] == [[1, 1], [28, 28]]
    assert [e["cell"] for e in events if e["event"] == "start"] == [[1, 1], [28, 28]]
    assert result["coverage"] == 1.0
    assert result["lower_bound"] == result["reachable_cells"] - 2


def _random_starts_of(
    seed: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> list[list[int]]:
    out = tmp_path / f"random{seed}-{len(list(tmp_path.iterdir()))}"
    args = ["sim", "--map", "fig6", "--robots", "3", "--placement", "random", "--seed", str(seed)]
    code, _, err = run_cli([*args, "--out", str(out), "--quiet"], capsys)
    assert code == 0, err
    result, _ = _load_outputs(out)
    assert result["seed"] == seed
    return [r["start"] for r in result["robots"]]


def test_random_placement_is_repeatable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    first = _random_starts_of(7, tmp_path, capsys)
    second = _random_starts_of(7, tmp_path, capsys)
    assert first == second
    expected = random_starts(load_map("fig6").free, 3, np.random.default_rng(7))
    assert first == [list(c) for c in expected]
    assert len({tuple(c) for c in first}) == 3
    assert _random_starts_of(8, tmp_path, capsys) != first


def test_quiet_prints_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run_cli(
        [
            "sim",
            "--map",
            "fig5",
            "--robots",
            "2",
            "--placement",
            "side-by-side",
            "--quiet",
            "--out",
            str(tmp_path / "q"),
        ],
        capsys,
    )
    assert (code, out, err) == (0, "", "")
    result = json.loads((tmp_path / "q" / "result.json").read_text())
    for key in ("coverage", "total_path_length", "overlap", "wall_time_s"):
        assert math.isfinite(result[key])


def test_too_few_ticks_exits_1_and_still_writes_results(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "short"
    code, _, err = run_cli(["sim", "--map", "fig6", "--max-ticks", "5", "--out", str(out)], capsys)
    assert code == 1, err
    result, _ = _load_outputs(out)
    assert 0 < result["coverage"] < 1.0
    assert result["covered_cells"] < result["reachable_cells"]
    assert "Traceback" not in err


# -- progress only on a terminal -------------------------------------------------------------


class _FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_is_drawn_only_on_a_terminal(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    args = ["sim", "--map", "fig6", "--robots", "4"]
    pipe = io.StringIO()
    monkeypatch.setattr(sys, "stdout", io.StringIO())
    monkeypatch.setattr(sys, "stderr", pipe)
    assert main([*args, "--out", str(tmp_path / "pipe")]) == 0
    assert pipe.getvalue() == ""
    terminal = _FakeTerminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    assert main([*args, "--out", str(tmp_path / "tty")]) == 0
    drawn = terminal.getvalue()
    assert "\r" in drawn and drawn.endswith("\n")  # the same run does report on a terminal
    last = drawn.rsplit("\r", 1)[-1]  # ends on the reachable cells, as the summary does
    assert re.search(r"100%\|.*\| 614/614 \[\d\d:\d\d<00:00, +[\d.]+cells/s", last), last


def test_sim_as_a_real_process_keeps_stderr_clean(tmp_path: Path) -> None:
    proc = run_module(
        ["sim", "--map", "fig5", "--robots", "2", "--out", str(tmp_path / "p")], tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert (tmp_path / "p" / "events.jsonl").is_file()


# -- exit 2: bad input -----------------------------------------------------------------------


def _write_bad_maps(folder: Path) -> dict[str, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    files = {
        "ragged.txt": "#####\n#...#\n#..#\n#####\n",
        "badchar.txt": "#####\n#.x.#\n#####\n",
        "truncated.map": "type octile\nheight 4\nwidth 4\nmap\n@@@@\n@..@\n",
        "noimage.yaml": "resolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n",
    }
    paths = {}
    for name, text in files.items():
        paths[name] = folder / name
        paths[name].write_text(text)
    paths["corrupt.png"] = folder / "corrupt.png"
    paths["corrupt.png"].write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 3)
    return paths


BAD_INPUTS = [
    pytest.param(["--map", "no_such_map"], "no_such_map", id="unknown_map"),
    pytest.param(["--map", "fig6", "--starts", "0,0"], "obstacle", id="start_on_obstacle"),
    pytest.param(["--map", "fig6", "--starts", "1,1;40,3"], "outside", id="start_outside_map"),
    pytest.param(["--map", "fig6", "--starts=-1,3"], "outside", id="start_negative"),
    pytest.param(["--map", "fig6", "--starts", "1,1;2,2;1,1"], "(1,1)", id="two_robots_one_cell"),
    pytest.param(["--map", "fig6", "--starts", "1,1;x"], "--starts", id="malformed_starts_item"),
    pytest.param(["--map", "fig6", "--starts", "1;2"], "--starts", id="malformed_starts_pair"),
    pytest.param(["--map", "fig6", "--starts", ";"], "--starts", id="empty_starts"),
    pytest.param(
        ["--map", "fig6", "--robots", "3", "--starts", "1,1"], "--robots", id="robots_vs_starts"
    ),
    pytest.param(["--map", "fig6", "--robots", "0"], "--robots", id="zero_robots"),
    pytest.param(["--map", "fig6", "--bogus-flag"], "--bogus-flag", id="bad_flag"),
    pytest.param(["--map", "fig6", "--robots", "many"], "--robots", id="bad_flag_value"),
    pytest.param(["--map", "fig6", "--placement", "diagonal"], "--placement", id="bad_placement"),
    pytest.param(
        ["--map", "fig6", "--corner-rule", "loose"], "--corner-rule", id="bad_corner_rule"
    ),
    pytest.param(["--map", "fig6", "--max-ticks", "0"], "--max-ticks", id="zero_max_ticks"),
    pytest.param(["--map", "fig6", "--timeout", "0"], "--timeout", id="zero_timeout"),
    pytest.param(["--map", "fig6", "--timeout", "soon"], "--timeout", id="bad_timeout"),
    pytest.param(["--map", "fig6", "--format", "gif"], "--format", id="bad_format"),
    pytest.param(["--map", "fig6", "--progress", "--quiet"], "--progress", id="progress_quiet"),
    pytest.param(["--map", "{dir}/missing.txt"], "missing.txt", id="missing_map_file"),
    pytest.param(["--map", "{dir}/ragged.txt"], "ragged.txt", id="ragged_txt"),
    pytest.param(["--map", "{dir}/badchar.txt"], "badchar.txt", id="txt_bad_character"),
    pytest.param(["--map", "{dir}/truncated.map"], "truncated.map", id="truncated_movingai_map"),
    pytest.param(["--map", "{dir}/noimage.yaml"], "image", id="yaml_missing_image"),
    pytest.param(["--map", "{dir}/corrupt.png"], "corrupt.png", id="corrupt_png"),
]


@pytest.mark.parametrize(("args", "names"), BAD_INPUTS)
def test_bad_input_exits_2_with_one_line(
    args: list[str], names: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    maps = tmp_path / "maps"
    _write_bad_maps(maps)
    out = tmp_path / "out"
    argv = ["sim", *[a.replace("{dir}", str(maps)) for a in args], "--out", str(out)]
    code, stdout, err = run_cli(argv, capsys)
    assert code == 2
    assert "Traceback" not in err
    lines = err.strip("\n").splitlines()
    assert len(lines) == 1, err
    assert names in lines[0], lines[0]
    assert "error" in lines[0]
    assert stdout == ""
    assert not (out / "result.json").exists()


def test_bad_map_file_errors_name_the_problem(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    paths = _write_bad_maps(tmp_path)
    problems = {
        "ragged.txt": "line 3",  # the short row
        "badchar.txt": "'x'",
        "truncated.map": "height",
        "noimage.yaml": "image",
        "corrupt.png": "image",
    }
    for name, problem in problems.items():
        code, _, err = run_cli(
            ["sim", "--map", str(paths[name]), "--out", str(tmp_path / "o")], capsys
        )
        assert code == 2
        assert name in err and problem in err, err


@pytest.mark.parametrize(
    "args",
    [
        pytest.param(["sim", "--map", "no_such_map"], id="unknown_map"),
        pytest.param(["sim", "--nope"], id="bad_flag"),
        pytest.param(["nope"], id="bad_command"),
        pytest.param(["sim", "--map", "{dir}/corrupt.png"], id="corrupt_png"),
    ],
)
def test_bad_input_as_a_real_process(args: list[str], tmp_path: Path) -> None:
    _write_bad_maps(tmp_path)
    proc = run_module([a.replace("{dir}", str(tmp_path)) for a in args], tmp_path)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert proc.stdout == ""


@pytest.mark.parametrize(
    "command",
    [
        ["sim", "--map", "fig6"],
        ["run", "--map", "fig6"],
        ["faults", "--scenario", "kill-one"],
        ["experiment", "sweep"],
        ["experiment", "paper"],
        ["monitor"],
    ],
    ids=lambda c: " ".join(c[:2]),
)
def test_out_blocked_by_a_file_is_bad_input_before_any_work(
    command: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blocker = tmp_path / "taken"
    blocker.write_text("not a directory")
    for out in (blocker, blocker / "below"):
        code, _, err = run_cli([*command, "--out", str(out)], capsys)
        assert code == 2
        assert err.count("\n") == 1 and str(out) in err, err
    assert blocker.read_text() == "not a directory"


def test_run_refuses_a_lockstep_team_too_big_for_a_tick_before_starting_anything(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from sim_world.world_node import MAX_LOCKSTEP_TEAM

    out = tmp_path / "big"
    too_many = str(MAX_LOCKSTEP_TEAM + 1)
    code, _, err = run_cli(
        ["run", "--map", "cave", "--robots", too_many, "--out", str(out)], capsys
    )
    assert code == 2
    assert err == (
        f"sweepteam: error: a lockstep team has at most {MAX_LOCKSTEP_TEAM} robots, not"
        f" {too_many} (--mode free has no such limit)\n"
    )
    assert not out.exists()


@pytest.mark.parametrize(
    "endpoint", ["garbage", "udp/127.0.0.1:7447", "tcp/127.0.0.1", "tcp/:7447", "tcp/h:99999"]
)
def test_run_refuses_a_listen_endpoint_it_cannot_wait_for_in_one_line(
    endpoint: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    code, _, err = run_cli(
        ["run", "--map", "fig6", "--listen", endpoint, "--out", str(out)], capsys
    )
    assert code == 2
    assert err == (
        f"sweepteam: error: --listen {endpoint!r}: expected tcp/HOST:PORT or unixsock-stream/PATH\n"
    )
    assert not out.exists()
