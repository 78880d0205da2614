"""Issue 13's flood, shortened, into a real team over a real router (docs/security.md, load
shedding): one raw Zenoh client (`deploy.faults.flood`, msgpack by hand) sends stale poses,
64 KiB junk, 16,384-cell reservations and fake liveliness tokens for a few seconds while a
lockstep team covers fig6. The team must keep ticking through it, cover the floor with no
collision and a true verdict, and every process must have counted what it shed.
"""

from __future__ import annotations

import asyncio
import re
import uuid
from pathlib import Path

import pytest

from bus.codec import MAX_LIST_LEN, MAX_PAYLOAD_BYTES, DecodeError, decode
from bus.schemas import Pose, Reserve
from bus.shedding import DEFAULT_LIMITS
from deploy.checker import check_run, format_report
from deploy.faults.flood import (
    MAX_CELLS,
    FloodSpec,
    flood_payloads,
    read_flood_report,
    start_flood_process,
)
from deploy.faults.tick_watch import TickWatcher, tick_at
from deploy.launcher import launch_team

ROBOTS = 4
# each reservation held back 20 ms (seeded chaos, which leaves lockstep paths as they are): the
# team ticks long enough for the flood to hit it mid-run
PACE = {r: ["--chaos", f"delay=0.02-0.02,families=reserve,seed={r}"] for r in range(1, 5)}
SPEC = FloodSpec(
    duration_s=3.0,
    robots=tuple(range(1, ROBOTS + 1)),
    poses_per_s=20_000.0,
    junk_per_s=100.0,
    reserves_per_s=100.0,
    tokens=100,
)


def _counts(log: Path, what: str) -> dict[str, int]:
    found = re.findall(rf"{what}: (\{{[^}}]*\}})", log.read_text())
    assert found, f"{log.name} says nothing of what it {what}"
    return {k: int(v) for k, v in re.findall(r"'(\w+)': (\d+)", found[-1])}


def test_the_flood_is_what_issue_13_says_and_each_payload_is_one_to_refuse() -> None:
    spec = FloodSpec()
    assert (spec.duration_s, spec.poses_per_s, spec.junk_bytes, spec.tokens) == (
        25.0,
        53_000.0,
        64 * 1024,
        500,
    )
    pools = flood_payloads(spec, "team/v1")
    for key, payload in pools["pose"]:
        pose = decode(payload, expect_robot=int(key.split("/")[-2]))
        assert isinstance(pose, Pose) and pose.inc == 1  # older than any real incarnation
    for key, payload in pools["reserve"]:
        reserve = decode(payload, expect_robot=int(key.split("/")[-2]))  # well-formed ...
        assert isinstance(reserve, Reserve) and len(reserve.ahead) == MAX_CELLS == MAX_LIST_LEN
        assert len(payload) > DEFAULT_LIMITS.max_bytes["reserve"]  # ... and shed undecoded
    for _key, payload in pools["junk"]:
        assert len(payload) == MAX_PAYLOAD_BYTES
        with pytest.raises(DecodeError):
            decode(payload)


@pytest.mark.integration
@pytest.mark.timeout(240)
async def test_a_flood_is_shed_and_the_team_ticks_through_it(tmp_path: Path) -> None:
    namespace = f"sweepteam-test-{uuid.uuid4().hex[:8]}"
    async with launch_team(
        map="fig6",
        robots=ROBOTS,
        out=tmp_path / "team",
        namespace=namespace,
        timeout_s=200,
        robot_args=PACE,
    ) as team:
        watcher = await asyncio.to_thread(TickWatcher, team.listen, team.keys.root)
        try:
            while not watcher.snapshot():
                assert not team.over, "the team ended before it ticked"
                await asyncio.sleep(0.05)
            log = tmp_path / "flood.log"
            flood = start_flood_process(team.listen, team.keys.root, SPEC, log_path=log)
            await asyncio.to_thread(flood.wait)
            report = read_flood_report(log)
            outcome = await team.wait_done(timeout_s=200)
            ticks = watcher.snapshot()
        finally:
            await asyncio.to_thread(watcher.close)
    assert flood.returncode == 0 and report["sent"]["pose"] > 0 and report["sent"]["reserve"] > 0
    during = tick_at(ticks, report["ended_wall"]) - tick_at(ticks, report["started_wall"])
    assert during > 0, "the team froze in the flood"
    result = outcome.result
    assert result["verdict"] == "finished" and outcome.exit_code == 0
    assert outcome.coverage == 1.0 and outcome.collisions == 0
    assert [r["id"] for r in result["robots"]] == [1, 2, 3, 4]
    report_check = check_run(tmp_path / "team")
    assert report_check.ok, format_report(report_check)
    # the monitor took the latest of the stale poses only, and never decoded the junk poses
    assert result["shed"]["superseded"] > 0 and result["shed"]["oversize"] > 0, result["shed"]
    assert result["dropped"]["oversize"] >= result["shed"]["oversize"]
    logs = tmp_path / "team" / "logs"
    for name in ("world", *(f"robot{r}" for r in range(1, ROBOTS + 1))):
        shed = _counts(logs / f"{name}.log", "load shed")
        assert shed["oversize"] > 0, (name, shed)  # the 16,384-cell reservations, undecoded
