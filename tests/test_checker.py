"""`deploy.checker` / `sweepteam check`: a real simulated run passes; hand-made event files with
each kind of violation fail, naming it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deploy.checker import CheckerError, CheckReport, check_run, format_report
from deploy.cli import main

CORRIDOR = """\
#########
#.......#
#########
"""

ROOM = """\
#######
#.....#
#.#...#
#.....#
#######
"""


def write_run(
    tmp_path: Path,
    events: list[dict],
    *,
    grid: str = ROOM,
    starts: dict[int, tuple[int, int]],
    coverage: float = 1.0,
    alive: dict[int, bool] | None = None,
    name: str = "run",
    extra: dict | None = None,
) -> Path:
    """A run directory; each robot's end is where its last granted move took it."""
    run = tmp_path / name
    run.mkdir()
    (run / "map.txt").write_text(grid)
    alive = alive or {}
    ends = dict(starts)
    for e in events:
        if e["event"] == "move" and e["granted"]:
            ends[e["robot"]] = tuple(e["dst"])
    result = {
        "coverage": coverage,
        "collisions": 0,
        "unreachable_cells": 0,
        "map": "test",
        "map_source": str(run / "map.txt"),
        "mode": "lockstep",
        "robots": [
            {"id": r, "start": list(c), "end": list(ends[r]), "alive": alive.get(r, True)}
            for r, c in sorted(starts.items())
        ],
        **(extra or {}),
    }
    (run / "result.json").write_text(json.dumps(result))
    (run / "events.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    return run


def move(
    tick: int, robot: int, src: tuple[int, int], dst: tuple[int, int], granted: bool = True
) -> dict:
    return {
        "tick": tick,
        "robot": robot,
        "event": "move",
        "src": list(src),
        "dst": list(dst),
        "granted": granted,
        "reason": "" if granted else "occupied",
    }


def claim(tick: int, robot: int, goal: tuple[int, int] | None, **extra: object) -> dict:
    return {
        "tick": tick,
        "robot": robot,
        "event": "claim" if goal else "release",
        "goal": list(goal) if goal else None,
        "waypoints": [],
        **extra,
    }


def alive(tick: int, robot: int, up: bool = True, **extra: object) -> dict:
    return {"tick": tick, "robot": robot, "event": "alive" if up else "lost", **extra}


def holds(report: CheckReport) -> bool:
    """Every invariant but `authority` holds (see `violated`)."""
    return all(v.invariant == "authority" for v in report.violations)


def violated(run: Path, *, authority: bool = False, **kwargs: int) -> dict[str, int]:
    """The invariants violated; `authority` (result.json against the moves) only if asked: the
    runs here are a few moves on a room their result.json calls covered."""
    report = check_run(run, **kwargs)
    counts = report.as_dict()["counts"]
    return {k: v for k, v in counts.items() if v and (authority or k != "authority")}


# --- a real run --------------------------------------------------------------------------------


def test_a_real_sim_run_passes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sim"
    assert main(["sim", "--map", "fig6", "--robots", "4", "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["check", str(out)]) == 0
    text = capsys.readouterr().out
    assert "verdict: all invariants hold" in text
    assert len(text.splitlines()) <= 24  # one screen
    report = check_run(out)
    assert report.ok and report.source == "sim"
    assert report.facts["granted_moves"] > 500 and report.facts["claims"] > 5
    assert report.facts["coverage"]["unexplained"] == 0


HALL = "####\n#..#\n####\n"  # two cells: a start and one move cover it


def test_json_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    events = [alive(0, 1), move(0, 1, (1, 1), (1, 2))]
    run = write_run(tmp_path, events, grid=HALL, starts={1: (1, 1)})
    assert main(["check", str(run), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["ok"] is True and doc["counts"]["collision"] == 0


# --- each kind of violation ------------------------------------------------------------------


def test_two_robots_in_one_cell_is_a_collision(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    events = [alive(0, 1), alive(0, 2), move(0, 2, (1, 3), (1, 2)), move(1, 1, (1, 1), (1, 2))]
    run = write_run(tmp_path, events, starts={1: (1, 1), 2: (1, 3)})
    assert violated(run) == {"collision": 1}
    assert main(["check", str(run)]) == 1
    text = capsys.readouterr().out
    assert "FAIL no two robots in one cell" in text and "robots 1, 2 in cell (1, 2)" in text
    assert "verdict: VIOLATED collision" in text


def test_a_body_left_by_a_dead_robot_still_counts(tmp_path: Path) -> None:
    events = [alive(0, 1), alive(0, 2), alive(3, 2, up=False), move(5, 1, (1, 2), (1, 3))]
    run = write_run(tmp_path, events, starts={1: (1, 2), 2: (1, 3)}, alive={2: False})
    assert "collision" in violated(run)


def test_a_swap_is_named(tmp_path: Path) -> None:
    events = [move(4, 1, (1, 1), (1, 2)), move(4, 2, (1, 2), (1, 1))]
    run = write_run(tmp_path, events, starts={1: (1, 1), 2: (1, 2)})
    report = check_run(run)
    assert violated(run) == {"swap": 1}
    assert "swapped (1, 1) <-> (1, 2)" in format_report(report)


def test_a_refusal_listed_after_a_move_of_its_period_moves_nothing(tmp_path: Path) -> None:
    """Free mode: a world log lists a period's refusals after its moves, so a refusal's src can
    be where the robot stood before a granted move of the same period."""
    events = [move(3, 1, (1, 1), (1, 2)), move(3, 1, (1, 1), (3, 1), granted=False)]
    events.append(move(4, 1, (1, 2), (1, 3)))
    run = write_run(tmp_path, events, starts={1: (1, 1)})
    assert violated(run) == {}


def test_following_in_one_tick_is_not_a_collision(tmp_path: Path) -> None:
    events = [move(4, 2, (1, 2), (1, 3)), move(4, 1, (1, 1), (1, 2))]
    run = write_run(tmp_path, events, starts={1: (1, 1), 2: (1, 2)})
    assert violated(run) == {}


@pytest.mark.parametrize(
    ("moves", "words"),
    [
        pytest.param(
            [move(0, 1, (1, 1), (1, 2)), move(1, 1, (1, 4), (1, 5))],
            "moves from (1, 4) but the replay has it at (1, 2)",
            id="teleport",
        ),
        pytest.param([move(0, 1, (1, 1), (1, 3))], "jumps (1, 1) -> (1, 3)", id="jump"),
        pytest.param([move(0, 1, (1, 1), (0, 1))], "enters (0, 1), an obstacle", id="wall"),
        pytest.param(
            [move(0, 1, (1, 1), (2, 1)), move(1, 1, (2, 1), (2, 2))],
            "enters (2, 2), an obstacle",
            id="obstacle",
        ),
        pytest.param(
            [move(0, 1, (1, 1), (1, 2), granted=False), move(1, 1, (1, 2), (1, 3))],
            "moves from (1, 2) but the replay has it at (1, 1)",
            id="refused_then_moved",
        ),
    ],
)
def test_a_cell_entered_without_a_grant(tmp_path: Path, moves: list[dict], words: str) -> None:
    run = write_run(tmp_path, moves, starts={1: (1, 1)})
    report = check_run(run)
    assert report.count("ungranted") == 1, format_report(report)
    assert words in format_report(report)


def test_a_goal_held_twice_beyond_the_window(tmp_path: Path) -> None:
    events = [
        alive(0, 1),
        alive(0, 2),
        claim(10, 1, (3, 5)),
        claim(12, 2, (3, 5)),
        move(19, 1, (1, 1), (1, 2)),
        claim(20, 2, None),
    ]
    run = write_run(tmp_path, events, starts={1: (1, 1), 2: (1, 3)})
    report = check_run(run)
    assert violated(run) == {"double_goal": 1}
    assert "goal (3, 5) held by robots 1 and 2 for 8 ticks (window 3)" in format_report(report)
    assert violated(run, window_ticks=8) == {}


def test_a_brief_double_hold_within_the_window_passes(tmp_path: Path) -> None:
    events = [claim(10, 1, (3, 5)), claim(10, 2, (3, 5)), claim(10, 2, None), claim(30, 1, None)]
    run = write_run(tmp_path, events, starts={1: (1, 1), 2: (1, 3)})
    report = check_run(run)
    assert holds(report) and report.facts["brief_double_holds"] == 1


def test_a_next_claim_or_a_lost_robot_ends_a_hold(tmp_path: Path) -> None:
    events = [
        alive(0, 1),
        alive(0, 2),
        alive(0, 3),
        claim(10, 1, (3, 5)),
        claim(11, 1, (1, 5)),  # robot 1 moved on to another goal
        claim(12, 2, (3, 5)),
        alive(15, 2, up=False),  # robot 2 died holding it
        claim(16, 3, (3, 5)),
        claim(40, 3, None),  # ... and robot 3 took it over
    ]
    run = write_run(tmp_path, events, starts={1: (1, 1), 2: (1, 3), 3: (3, 1)}, alive={2: False})
    assert violated(run) == {}


def test_a_zombie_that_keeps_its_stale_claim_is_caught(tmp_path: Path) -> None:
    base = [
        alive(0, 1, zid="aa"),
        alive(0, 2, zid="bb"),
        claim(5, 2, (3, 5)),
        alive(10, 2, up=False, zid="bb"),
        claim(12, 1, (3, 5)),
        alive(30, 2, zid="bb"),
    ]
    run = write_run(tmp_path, [*base, claim(50, 1, None)], starts={1: (1, 1), 2: (1, 3)})
    assert violated(run) == {"double_goal": 1}  # 2 came back at 30 still holding (3, 5)
    fixed = write_run(
        tmp_path,
        [*base, claim(31, 2, None), claim(50, 1, None)],
        starts={1: (1, 1), 2: (1, 3)},
        name="fixed",
    )
    assert violated(fixed) == {}  # it dropped its stale claim a tick after coming back
    restarted = [*base[:-1], alive(30, 2, zid="cc"), claim(50, 1, None)]  # a new process
    assert violated(write_run(tmp_path, restarted, starts={1: (1, 1), 2: (1, 3)}, name="new")) == {}


def test_stale_claim_events_are_ignored_by_seq(tmp_path: Path) -> None:
    # robot 2's release overtook its claim on the way to the monitor
    events = [
        claim(10, 2, None, seq=8, inc=1),
        claim(10, 2, (3, 5), seq=7, inc=1),
        claim(12, 1, (3, 5), seq=3, inc=1),
        claim(40, 1, None, seq=9, inc=1),
    ]
    run = write_run(tmp_path, events, starts={1: (1, 1), 2: (1, 3)})
    report = check_run(run)
    assert holds(report) and report.facts["stale_claim_events"] == 1


def test_the_simulators_backtrack_events_are_claims(tmp_path: Path) -> None:
    def backtrack(tick: int, robot: int, start: tuple[int, int], goal: tuple[int, int]) -> dict:
        return {
            "tick": tick,
            "robot": robot,
            "event": "backtrack",
            "goal": list(goal),
            "waypoints": [list(start), list(goal)],
        }

    events = [
        {"tick": 0, "robot": 1, "event": "start", "cell": [1, 1]},
        {"tick": 0, "robot": 2, "event": "start", "cell": [1, 3]},
        backtrack(10, 1, (1, 1), (3, 5)),
        backtrack(11, 2, (1, 3), (3, 5)),
        {"tick": 30, "robot": 2, "event": "arrived", "goal": [3, 5]},
    ]
    run = write_run(tmp_path, events, starts={1: (1, 1), 2: (1, 3)})
    assert violated(run) == {"double_goal": 1}
    released = [
        *events[:3],
        {"tick": 12, "robot": 1, "event": "mode", "frm": "backtracking", "to": "idle"},
        *events[3:],
    ]
    assert violated(write_run(tmp_path, released, starts={1: (1, 1), 2: (1, 3)}, name="r")) == {}


def test_windows_survive_a_world_restart(tmp_path: Path) -> None:
    # the world restarts at tick 100: its clock starts at 0 again
    events = [
        move(99, 1, (1, 1), (1, 2)),
        claim(99, 1, (3, 5)),
        move(0, 1, (1, 2), (1, 3)),
        claim(1, 2, (3, 5)),
        move(2, 2, (1, 5), (1, 4)),
        claim(3, 2, None),
    ]
    run = write_run(tmp_path, events, starts={1: (1, 1), 2: (1, 5)})
    report = check_run(run)
    assert holds(report), format_report(report)  # (overlap of 2 ticks, not 97)
    assert report.facts["world_restarts"] == 1


def test_uncovered_cells_a_survivor_can_reach_fail(tmp_path: Path) -> None:
    events = [move(0, 1, (1, 1), (1, 2))]
    run = write_run(tmp_path, events, grid=CORRIDOR, starts={1: (1, 1)}, coverage=0.3)
    report = check_run(run)
    assert violated(run) == {"coverage": 1}
    assert "5 cells the survivors can reach were never covered" in format_report(report)


def test_cells_cut_off_by_a_dead_body_are_explained(tmp_path: Path) -> None:
    events = [move(0, 1, (1, 1), (1, 2)), alive(3, 2, up=False)]
    run = write_run(
        tmp_path,
        events,
        grid=CORRIDOR,
        starts={1: (1, 1), 2: (1, 3)},
        coverage=0.43,
        alive={2: False},
    )
    report = check_run(run)
    assert holds(report), format_report(report)
    assert report.facts["coverage"]["explained_by_bodies_or_no_survivor"] == 4


def test_no_survivor_explains_everything(tmp_path: Path) -> None:
    events = [alive(0, 1), alive(2, 1, up=False)]
    run = write_run(
        tmp_path, events, grid=CORRIDOR, starts={1: (1, 1)}, coverage=0.14, alive={1: False}
    )
    assert violated(run) == {}


# --- unreadable directories ----------------------------------------------------------------------


def test_unreadable_directories_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["check", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a directory" in err
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckerError, match="no result.json"):
        check_run(tmp_path / "empty")
    run = write_run(tmp_path, [move(0, 1, (1, 1), (1, 2))], starts={1: (1, 1)})
    (run / "events.jsonl").write_text('{"event": "move"}\nnot json\n{"event": "x"}\n')
    with pytest.raises(CheckerError, match=r"events.jsonl:2: not a JSON object"):
        check_run(run)
    (run / "result.json").write_text("{")
    assert main(["check", str(run)]) == 2
    assert "result.json: not valid JSON" in capsys.readouterr().err


def test_a_truncated_last_line_is_a_note(tmp_path: Path) -> None:
    run = write_run(tmp_path, [move(0, 1, (1, 1), (1, 2))], starts={1: (1, 1)})
    with (run / "events.jsonl").open("a") as fh:
        fh.write('{"tick": 1, "robot": 1, "ev')
    report = check_run(run)
    assert holds(report) and any("truncated" in n for n in report.notes)


def test_a_negative_window_is_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = write_run(tmp_path, [], starts={1: (1, 1)})
    assert main(["check", str(run), "--window-ticks", "-1"]) == 2
    assert "--window-ticks" in capsys.readouterr().err


def test_a_restarted_monitors_file_is_replayed_from_its_rebuild(tmp_path: Path) -> None:
    # the first monitor saw ticks 0..40 and died; this file is the new one's, from tick 41 on
    events = [
        {"tick": 41, "robot": 0, "event": "monitor_rebuilt", "covered": 9},
        alive(41, 1),
        alive(41, 2),
        move(42, 1, (3, 3), (3, 4)),
        move(42, 2, (1, 5), (1, 4)),
        move(43, 2, (1, 4), (1, 3)),
    ]
    run = write_run(tmp_path, events, starts={1: (1, 1), 2: (1, 3)})
    report = check_run(run)
    assert holds(report), format_report(report)
    assert any("restarted monitor" in n for n in report.notes)
    # ... but from the rebuild on, a move that does not start where the robot is still fails
    bad = write_run(
        tmp_path, [*events, move(44, 2, (2, 2), (2, 3))], starts={1: (1, 1), 2: (1, 3)}, name="bad"
    )
    assert violated(bad) == {"ungranted": 1}
    # with the positions in the rebuild event, those are where the replay starts
    exact = [
        {"tick": 41, "robot": 0, "event": "monitor_rebuilt", "positions": [[1, 3, 3], [2, 1, 4]]},
        move(42, 1, (3, 3), (3, 4)),
        move(42, 2, (1, 4), (1, 5)),
    ]
    assert violated(write_run(tmp_path, exact, starts={1: (1, 1), 2: (1, 3)}, name="x")) == {}
    collide = [exact[0], move(42, 1, (3, 3), (2, 4)), move(43, 1, (2, 4), (1, 4))]
    assert violated(write_run(tmp_path, collide, starts={1: (1, 1), 2: (1, 3)}, name="y")) == {
        "collision": 1
    }


def test_a_world_restart_event_with_positions_resynchronises(tmp_path: Path) -> None:
    # the old world granted (1, 2) -> (1, 3) but died before its log went out
    lost_log = [move(5, 1, (1, 1), (1, 2)), move(7, 1, (1, 3), (1, 4))]
    assert violated(write_run(tmp_path, lost_log, starts={1: (1, 1)}, name="a")) == {"ungranted": 1}
    logged = [
        lost_log[0],
        {"tick": 7, "robot": 0, "event": "world_restarted", "positions": [[1, 1, 3]]},
        lost_log[1],
    ]
    report = check_run(write_run(tmp_path, logged, starts={1: (1, 1)}, name="b"))
    assert holds(report) and any("restarted world" in n for n in report.notes)


# --- authority: result.json against the world's moves ------------------------------------------


def test_a_result_the_worlds_moves_bear_out_holds(tmp_path: Path) -> None:
    events = [alive(0, 1), move(0, 1, (1, 1), (1, 2))]
    extra = {"covered_cells": 2, "makespan": 1}
    extra["robots"] = [{"id": 1, "start": [1, 1], "end": [1, 2], "path_length": 1.0}]
    run = write_run(tmp_path, events, grid=HALL, starts={1: (1, 1)}, extra=extra)
    assert violated(run, authority=True) == {}


@pytest.mark.parametrize(
    ("lie", "detail"),
    [
        ({"coverage": 1.0}, "result.json says coverage 1.0; no granted move entered 1 cells"),
        (
            {"covered_cells": 9},
            "result.json says 9 covered cells; the world's granted moves entered 2",
        ),
        ({"makespan": 122}, "makespan 122 after the last granted move (tick 0)"),
        (
            {"robots": [{"id": 1, "start": [1, 1], "end": [3, 5], "path_length": 1.0}]},
            "robot 1: result.json end (3, 5), the world's moves (1, 2)",
        ),
        (
            {"robots": [{"id": 1, "start": [1, 1], "end": [1, 2], "path_length": 2**40}]},
            "robot 1: path length 1099511627776 > 2.4142, the most its 1 granted moves allow",
        ),
    ],
)
def test_a_covered_cell_end_makespan_or_path_the_moves_do_not_bear_out_fails(
    tmp_path: Path, lie: dict, detail: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 13's fake coverage: poses and statuses claimed what no granted move did."""
    events = [alive(0, 1), move(0, 1, (1, 1), (1, 2))]
    hall = "#####\n#...#\n#####\n"
    run = write_run(tmp_path, events, grid=hall, starts={1: (1, 1)}, coverage=0.67, extra=lie)
    report = check_run(run)
    assert [v.detail for v in report.violations if v.invariant == "authority"] == [detail]
    assert main(["check", str(run)]) == 1
    assert "FAIL result.json = the world's" in capsys.readouterr().out
