"""A robot on the roster that never joins: after `--join-timeout` it is reported `absent` and the
team finishes without it, with a true verdict (docs/faults.md, "Supervision").

Real processes over real Zenoh on 127.0.0.1, each test on its own port and namespace; the robot
is killed by pid right after it is started, before it can join.
"""

from __future__ import annotations

import json
import os
import signal
import uuid
from pathlib import Path

import pytest

from deploy.checker import check_run
from deploy.launcher import Team
from deploy.scenario import build_scenario
from deploy.supervisor import RestartPolicy
from deploy.team_config import TeamConfig

pytestmark = pytest.mark.integration

ROBOTS = 3
KILLED = 2
# A room of 294 free cells: the two robots left cover it in ~10 s of free mode (fig6: ~22 s);
# what is checked is the roster, not the floor.
ROOM = """\
########################
#......................#
#......................#
#......................#
#.......####...........#
#.......####...........#
#......................#
#......................#
#...............###....#
#...............###....#
#......................#
#......................#
#......................#
#......................#
#......................#
########################
"""


@pytest.fixture
def room(tmp_path: Path) -> str:
    path = tmp_path / "room.txt"
    path.write_text(ROOM)
    return str(path)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("mode", ["free", "lockstep"])
async def test_a_robot_killed_before_it_joins_is_absent_and_the_team_finishes(
    tmp_path: Path, room: str, mode: str
) -> None:
    config = TeamConfig(
        scenario=build_scenario(room, robots=ROBOTS),
        out_dir=tmp_path,
        mode=mode,
        step_period_s=0.05,
        namespace=f"sweepteam-test-{uuid.uuid4().hex[:8]}",
        timeout_s=240,
        join_timeout_s=3.0,
    )
    team = Team(config)
    try:
        await team.start(order=["router", "world", "monitor"])
        for info in team.planned():
            if info.role == "robot":
                team.spawn(info)
                if info.robot == KILLED:  # before its interpreter is even up
                    os.kill(info.pid, signal.SIGKILL)  # type: ignore[arg-type]
        outcome = await team.wait_done(timeout_s=260)
    finally:
        await team.close()
    result = outcome.result
    assert " at (" not in (tmp_path / "logs" / f"robot{KILLED}.log").read_text()  # never joined
    assert result["verdict"] == "finished", result["verdict"]
    assert outcome.exit_code == 0
    assert result["absent"] == [KILLED]
    assert result["roster"] == [
        {"id": 1, "status": "finished"},
        {"id": 2, "status": "absent"},
        {"id": 3, "status": "finished"},
    ]
    assert outcome.coverage == 1.0 and result["unreachable_cells"] == 0
    assert outcome.collisions == 0
    assert [r["id"] for r in result["robots"]] == [1, 3]
    report = check_run(tmp_path)
    assert report.ok, report.violations


@pytest.mark.timeout(300)
async def test_a_monitor_restarted_mid_run_still_reports_the_absent_robot(
    tmp_path: Path, room: str
) -> None:
    """kill -9 of the monitor under --restart on-failure: the new one learns who joined from the
    world and counts the join timeout from the world's clock, so robot 2 is absent at once."""
    config = TeamConfig(
        scenario=build_scenario(room, robots=ROBOTS),
        out_dir=tmp_path,
        mode="free",
        step_period_s=0.05,
        namespace=f"sweepteam-test-{uuid.uuid4().hex[:8]}",
        timeout_s=240,
        join_timeout_s=3.0,
        restart=RestartPolicy("on-failure"),
    )
    team = Team(config)
    try:
        await team.start(order=["router", "world", "monitor"])
        for info in team.planned():
            if info.role == "robot":
                team.spawn(info)
                if info.robot == KILLED:
                    os.kill(info.pid, signal.SIGKILL)  # type: ignore[arg-type]
        await team.wait_until(coverage=0.3, timeout_s=200)
        old = team.kill(role="monitor")
        outcome = await team.wait_done(timeout_s=260)
    finally:
        await team.close()
    result = outcome.result
    assert team.process("monitor").pid != old
    assert result["verdict"] == "finished" and outcome.exit_code == 0
    assert result["absent"] == [KILLED] and outcome.coverage == 1.0
    events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    kinds = [e["event"] for e in events if e["event"] in ("monitor_rebuilt", "absent")]
    assert kinds == ["monitor_rebuilt", "absent"]  # the new monitor's own events
    assert check_run(tmp_path).ok
