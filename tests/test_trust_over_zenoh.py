"""A team of real processes over real Zenoh, without security, and an attacker on its router
speaking raw zenoh + msgpack (`deploy.attacks`, nothing of our codec): what the team believes
(docs/security.md).

The attacker forges a world tick from the future and one 10^6 ticks ahead, a "done" pose and
status per robot with an incarnation of 2^62 (issue 13's fake coverage), a move for robot 2
and a sense as robot 99, off the roster. The team must still cover the floor with no collision
and a true verdict, the checker must agree with result.json, and every forgery be counted.
"""

from __future__ import annotations

import asyncio
import re
import time
import uuid
from pathlib import Path

import pytest

from deploy.attacks import HUGE, RawAttacker, message, wall_ms
from deploy.checker import check_run, format_report
from deploy.launcher import launch_team

pytestmark = pytest.mark.integration

ROBOTS = 4


def _attack(endpoint: str, root: str) -> dict[str, list[dict]]:
    """Wait for the real world's ticks, then send every forgery once; the world's answers."""
    atk = RawAttacker(endpoint, root)
    try:
        deadline = time.monotonic() + 60
        while (atk.seen.tick() is None or atk.seen.latest(2, "pose") is None) and (
            time.monotonic() < deadline
        ):
            time.sleep(0.05)
        real, pose = atk.seen.tick(), atk.seen.latest(2, "pose")
        assert real is not None and pose is not None, "the team never started ticking"
        robots = list(range(1, ROBOTS + 1))
        for inc, at in ((HUGE, 10**6), (real["inc"], 10**6), (HUGE, real["tick"] + 1)):
            atk.put("world/tick", message("tick", 0, 10**9, inc, tick=at, robots=robots))
        for robot in robots:
            common = {"tick": 10**6, "mode": "done", "cell": [1, 1]}
            atk.put(
                f"robot/{robot}/pose",
                message("pose", robot, 10**9, HUGE, **common, settled=True),
            )
            atk.put(
                f"robot/{robot}/status",
                message(
                    "status",
                    robot,
                    10**9,
                    HUGE,
                    **common,
                    path_length=2.0**40,
                    regions=1,
                    backtracks=0,
                    finished=True,
                ),
            )
        cell = pose["cell"]
        move = message(
            "move", 2, 1, wall_ms(), tick=pose["tick"] + 1, src=cell, dst=[cell[0] + 1, cell[1]]
        )
        sense = message("sense", 99, 1, 0, start=[5, 5])
        return {
            "move": atk.ask("world/move/2", move, timeout_s=3.0),
            "sense": atk.ask("world/sense/99", sense, timeout_s=3.0),
        }
    finally:
        atk.close()


def _not_believed(log: Path) -> dict[str, int]:
    found = re.findall(r"not believed: (\{[^}]*\})", log.read_text())
    assert found, f"{log.name} says nothing of what it did not believe"
    return {k: int(v) for k, v in re.findall(r"'(\w+)': (\d+)", found[-1])}


@pytest.mark.timeout(180)
async def test_forged_ticks_poses_moves_and_a_phantom_are_counted_and_not_believed(
    tmp_path: Path,
) -> None:
    namespace = f"sweepteam-test-{uuid.uuid4().hex[:8]}"
    async with launch_team(
        map="fig6", robots=ROBOTS, out=tmp_path, namespace=namespace, timeout_s=150
    ) as team:
        answers = await asyncio.to_thread(_attack, team.listen, team.keys.root)
        outcome = await team.wait_done(timeout_s=150)
    (move,) = answers["move"]
    assert move["granted"] is False and move["reason"] == "robot 2 was placed by another session"
    (sense,) = answers["sense"]
    assert sense["error"] == "robot 99 is not on the world's roster"
    result = outcome.result
    assert result["verdict"] == "finished" and outcome.exit_code == 0
    assert outcome.coverage == 1.0 and outcome.collisions == 0
    assert [r["id"] for r in result["robots"]] == [1, 2, 3, 4]  # no phantom
    assert all(r["path_length"] < 1000 for r in result["robots"]), result["robots"]
    assert result["dropped"].get("implausible", 0) >= 2 * ROBOTS, result["dropped"]
    report = check_run(tmp_path)
    assert report.ok, format_report(report)
    world = _not_believed(tmp_path / "logs" / "world.log")
    assert world.get("not_its_session") == 1 and world.get("off_roster") == 1, world
    for robot in range(1, ROBOTS + 1):  # three forged ticks, none believed
        counts = _not_believed(tmp_path / "logs" / f"robot{robot}.log")
        assert counts.get("implausible", 0) >= 1, (robot, counts)
