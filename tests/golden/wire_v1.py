"""The golden wire payloads: one or more messages of every tag, as the codec wrote them in v1.

`wire_v1.json` holds their bytes (hex) as the hand-written msgpack codec of commit 3a6eaaa
wrote them, before bus.codec moved to msgspec; tests/test_golden_wire.py checks that the codec
of today decodes each to the same message and encodes that message to the same bytes. The
values are picked to reach every msgpack width: fixint, uint8..uint64, negative ints, float64
(-0.0, subnormal), nil, fixstr, str8, str16, non-ASCII text, fixarray and array16.

To write the file again, from the old codec (never from the one under test):
    git worktree add /tmp/wire-v1 3a6eaaa
    cd /tmp && PYTHONPATH=/tmp/wire-v1 python /path/to/tests/golden/wire_v1.py
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from bus.schemas import (
    BACKTRACKING,
    DONE,
    IDLE,
    YIELDING,
    GoalClaim,
    LogRequest,
    ModelRequest,
    ModelSnapshot,
    MoveReply,
    MoveRequest,
    Pose,
    Reserve,
    RunResult,
    SenseReply,
    SenseRequest,
    Status,
    Tick,
    WorldInfo,
    WorldLog,
)

FIXTURE = Path(__file__).with_name("wire_v1.json")
INC = 1_715_000_000_123  # a robot's incarnation: milliseconds since the epoch (uint64)


def _moved(robot: int, granted: bool, reason: str = "") -> MoveReply:
    return MoveReply(
        robot=robot,
        seq=1000 + robot,
        inc=INC + robot,
        tick=299,
        granted=granted,
        cell=(10 + robot, 20 + robot),
        reason=reason,
        obstacles=((9 + robot, 20 + robot),),
        occupied=((11 + robot, 21 + robot),) if robot % 2 else (),
    )


def messages() -> dict[str, Any]:
    """Every golden case by name; each tag at least once, most with every field set."""
    moved = tuple(
        _moved(r, r != 3, "" if r != 3 else "cell (13, 23) is taken by robot 2")
        for r in (1, 2, 3, 4)
    )
    return {
        "pose": Pose(
            robot=3,
            seq=70_000,
            inc=INC,
            tick=300,
            cell=(12, 255),
            heading=-1.5707963267948966,
            mode=BACKTRACKING,
            goal=(0, 128),
            obstacles=((11, 255), (13, 254)),
            trail=((12, 251), (12, 252), (12, 253), (12, 254)),
            point=(12.25, 254.5),
            path_length=1234.5678,
            settled=False,
        ),
        "pose_minimal": Pose(robot=1, seq=1, tick=0, cell=(0, 0)),
        "claim": GoalClaim(
            robot=2, seq=5, inc=7, tick=40, goal=(9, 9), path=((1, 1), (5, 5), (9, 9))
        ),
        "claim_release": GoalClaim(robot=2, seq=6, tick=41, goal=None),
        "reserve": Reserve(
            robot=4,
            seq=301,
            inc=INC,
            tick=300,
            cell=(3, 4),
            next=(3, 5),
            goal=(30, 40),
            mode=YIELDING,
            ahead=((3, 5), (3, 6), (4, 7)),
            goal_cost=17.3,
            obstacles=((2, 4),),
            trail=((3, 1), (3, 2), (3, 3), (3, 4)),
            settled=True,
        ),
        "reserve_stay": Reserve(robot=1, seq=2, tick=1, cell=(0, 0), next=None, goal_cost=1e300),
        "status": Status(
            robot=2,
            seq=40,
            inc=INC,
            tick=250,
            mode=IDLE,
            cell=(7, 8),
            path_length=0.0,
            regions=3,
            backtracks=2,
            fallbacks=1,
            waits=128,
            yields=65_536,
            finished=True,
        ),
        "status_extreme_ints": Status(
            robot=2**63 - 1,
            seq=-(2**63),
            inc=2**64 - 1,
            tick=-32_769,
            mode=DONE,
            cell=(-1, -129),
            path_length=-0.0,
            regions=-33,
            backtracks=2**32,
            fallbacks=-(2**31) - 1,
            finished=False,
        ),
        "tick": Tick(seq=300, inc=INC, tick=300, robots=(1, 2, 3, 4), moved=moved),
        "tick_first": Tick(seq=1, tick=0, robots=()),
        "sense": SenseRequest(robot=4, seq=1, inc=INC, start=(5, 6), tick=12),
        "sense_minimal": SenseRequest(robot=1, seq=1),
        "sensed": SenseReply(
            robot=4,
            seq=2,
            inc=9,
            cell=(5, 6),
            obstacles=((4, 5), (4, 6), (4, 7)),
            occupied=((6, 6),),
            shape=(30, 40),
            tick=12,
        ),
        "sensed_error": SenseReply(
            robot=4,
            seq=3,
            cell=(5, 6),
            obstacles=(),
            shape=(30, 40),
            error="start cell (5, 6) is an obstacle \u2014 choisissez-en une autre",
        ),
        "move": MoveRequest(robot=2, seq=17, inc=INC, tick=16, src=(1, 1), dst=(1, 2)),
        "move_stay": MoveRequest(robot=2, seq=18, tick=17, src=(1, 2), dst=None),
        "moved": _moved(2, False, "stale tick 299 (now 300)"),
        "world": WorldInfo(
            seq=1,
            inc=INC,
            map_name="office",
            map_source="/home/user/sweepteam/sim_world/maps/office_floor_3.png",
            shape=(64, 96),
            mode="lockstep",
            tick=0,
            robots=(1, 2, 3, 4),
            expected_robots=4,
            starts=((1, 2, 3), (2, 2, 60), (3, 50, 3), (4, 50, 60)),
        ),
        "worldlog": WorldLog(
            seq=300,
            inc=INC,
            tick=300,
            moves=((1, 2, 3, 2, 4), (2, 5, 5, 6, 5)),
            refused=((3, 7, 7, 7, 8),),
            reasons=("cell (7, 8) is taken by robot 1",),
            refusals=12,
            positions=((1, 2, 4), (2, 6, 5), (3, 7, 7), (4, 9, 9)),
            elapsed_s=1e-310,
        ),
        "result": RunResult(
            seq=2,
            inc=INC,
            coverage=0.9731,
            complete=False,
            finished=True,
            reason="timeout",
            out="/tmp/" + "sweepteam-run-" * 20 + "result.json",
        ),
        "logreq": LogRequest(seq=3, tick=77),
        "modelreq": ModelRequest(robot=2, seq=4, row_from=0, row_to=64),
        "model": ModelSnapshot(
            robot=0,
            seq=9,
            inc=INC,
            shape=(64, 96),
            row_from=0,
            row_to=64,
            covered=tuple(range(1, 41)),
            obstacles=(96, 3, 1, 200, 5),
        ),
    }


def main() -> None:
    from bus import codec

    cases = {name: codec.encode(msg).hex() for name, msg in messages().items()}
    FIXTURE.write_text(json.dumps(cases, indent=1) + "\n")
    print(f"{FIXTURE}: {len(cases)} payloads from {codec.__file__}")


if __name__ == "__main__":
    main()
