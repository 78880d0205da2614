"""A team of real processes over real Zenoh, without security, and an attacker on its router
speaking raw zenoh + msgpack (nothing of ours): what the team believes (docs/security.md).

The attacker forges a world tick from the future and one 10^6 ticks ahead, a "done" pose and
status per robot with an incarnation of 2^62 (issue 13's fake coverage), a move for robot 2
and a sense as robot 99, off the roster. The team must still cover the floor with no collision
and a true verdict, the checker must agree with result.json, and every forgery be counted.
"""

from __future__ import annotations

import asyncio
import json
import re
import time
import uuid
from pathlib import Path

import msgpack
import pytest
import zenoh

from deploy.checker import check_run, format_report
from deploy.launcher import launch_team

pytestmark = pytest.mark.integration

ROBOTS = 4
HUGE = 2**62


def _raw_session(endpoint: str) -> zenoh.Session:
    """A plain Zenoh client: no scouting, our router only."""
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


def _ask(session: zenoh.Session, key: str, body: dict) -> list[dict]:
    """A query with a hand-packed payload; the replies, unpacked."""
    replies = session.get(key, payload=msgpack.packb(body), timeout=3.0)
    return [msgpack.unpackb(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]


def _attack(endpoint: str, root: str) -> dict[str, list[dict]]:
    """Wait for the real world's ticks, then send every forgery once; the world's answers."""
    session = _raw_session(endpoint)
    seen: dict[str, dict] = {}
    sub_tick = session.declare_subscriber(
        f"{root}/world/tick",
        lambda s: seen.setdefault("tick", msgpack.unpackb(s.payload.to_bytes())),
    )
    sub_pose = session.declare_subscriber(
        f"{root}/robot/2/pose", lambda s: seen.update(pose=msgpack.unpackb(s.payload.to_bytes()))
    )
    try:
        deadline = time.monotonic() + 60
        while ("tick" not in seen or "pose" not in seen) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "tick" in seen and "pose" in seen, "the team never started ticking"
        real = seen["tick"]
        tick = {"t": "tick", "v": 1, "robot": 0, "seq": 10**9, "robots": list(range(1, 5))}
        for inc, at in ((HUGE, 10**6), (real["inc"], 10**6), (HUGE, real["tick"] + 1)):
            session.put(f"{root}/world/tick", msgpack.packb({**tick, "inc": inc, "tick": at}))
        for robot in range(1, ROBOTS + 1):
            common = {"v": 1, "robot": robot, "seq": 10**9, "inc": HUGE, "tick": 10**6}
            pose = {"t": "pose", **common, "cell": [1, 1], "mode": "done", "settled": True}
            status = {
                "t": "status",
                **common,
                "mode": "done",
                "cell": [1, 1],
                "path_length": 2.0**40,
                "regions": 1,
                "backtracks": 0,
                "finished": True,
            }
            session.put(f"{root}/robot/{robot}/pose", msgpack.packb(pose))
            session.put(f"{root}/robot/{robot}/status", msgpack.packb(status))
        cell = seen["pose"]["cell"]
        move = {
            "t": "move",
            "v": 1,
            "robot": 2,
            "seq": 1,
            "inc": time.time_ns() // 1_000_000,
            "tick": seen["pose"]["tick"] + 1,
            "src": cell,
            "dst": [cell[0] + 1, cell[1]],
        }
        sense = {"t": "sense", "v": 1, "robot": 99, "seq": 1, "inc": 0, "start": [5, 5]}
        return {
            "move": _ask(session, f"{root}/world/move/2", move),
            "sense": _ask(session, f"{root}/world/sense/99", sense),
        }
    finally:
        sub_tick.undeclare()
        sub_pose.undeclare()
        session.close()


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
