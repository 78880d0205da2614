"""Encode and decode time per message of `bus.codec`: `python -m deploy.bench_codec [TREE ...]`.

With no TREE it measures the code it runs with. Given source trees (checkouts of this project),
it measures each in its own process with PYTHONPATH=TREE, the trees taking turns round after
round (this VM's speed drifts, so only interleaved runs compare), and prints the median of the
rounds per tree: CPU microseconds per `encode` and per `decode` (with the sender check receivers
do); CPU time, not wall time, so that the other processes of a loaded machine count less.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
import timeit
from pathlib import Path
from typing import Any

ROUNDS = 5
LOOPS = 2000  # calls per timing; the best of REPEATS timings counts
REPEATS = 7


def sample_messages() -> dict[str, Any]:
    """Typical messages of a lockstep tick of 4 robots (and a robot's first sensing)."""
    from bus.schemas import MoveReply, Pose, Reserve, SenseReply, Tick

    trail = ((3, 1), (3, 2), (3, 3), (3, 4))
    moved = tuple(
        MoveReply(
            robot=r,
            seq=100 + r,
            inc=1_715_000_000_000 + r,
            tick=99,
            granted=True,
            cell=(3, r),
            obstacles=((2, r),),
            occupied=((4, r),),
        )
        for r in (1, 2, 3, 4)
    )
    return {
        "Reserve": Reserve(
            robot=1,
            seq=100,
            inc=1_715_000_000_001,
            tick=100,
            cell=(3, 4),
            next=(3, 5),
            goal=(10, 12),
            ahead=((3, 5), (3, 6)),
            obstacles=((1, 2),),
            trail=trail,
        ),
        "Pose": Pose(
            robot=1,
            seq=101,
            inc=1_715_000_000_001,
            tick=100,
            cell=(3, 4),
            heading=1.5707963267948966,
            goal=(10, 12),
            obstacles=((1, 2), (2, 3)),
            trail=trail,
            path_length=123.5,
        ),
        "Tick (4 robots, moved)": Tick(seq=100, tick=100, robots=(1, 2, 3, 4), moved=moved),
        "SenseReply": SenseReply(
            robot=1,
            seq=1,
            cell=(3, 4),
            obstacles=((2, 3), (2, 4), (2, 5)),
            occupied=((4, 4),),
            shape=(64, 96),
            tick=100,
        ),
    }


def measure() -> dict[str, dict[str, float]]:
    """Microseconds per encode and per decode of each sample message, in this process."""
    from bus.codec import decode, encode

    out: dict[str, dict[str, float]] = {}
    for name, msg in sample_messages().items():
        raw = encode(msg)
        assert decode(raw, expect_robot=msg.robot) == msg
        times = {}
        for op, call in (
            ("encode", lambda m=msg: encode(m)),
            ("decode", lambda r=raw, m=msg: decode(r, expect_robot=m.robot)),
        ):
            best = min(timeit.repeat(call, number=LOOPS, repeat=REPEATS, timer=time.process_time))
            times[op] = best / LOOPS * 1e6
        out[name] = times | {"bytes": len(raw)}
    return out


def compare(trees: list[Path], rounds: int) -> None:
    runs: dict[Path, list[dict[str, dict[str, float]]]] = {tree: [] for tree in trees}
    for _ in range(rounds):
        for tree in trees:
            env = dict(os.environ, PYTHONPATH=str(tree))
            done = subprocess.run(
                [sys.executable, __file__, "--json"],
                env=env,
                cwd="/",
                capture_output=True,
                text=True,
                check=True,
            )
            runs[tree].append(json.loads(done.stdout))
    names = list(runs[trees[0]][0])
    print(
        f"CPU us per call, median of {rounds} interleaved rounds (best of {REPEATS}x{LOOPS} each)"
    )
    print(
        f"{'message':<24}{'bytes':>6}"
        + "".join(f"{t.name + ' ' + op:>22}" for t in trees for op in ("encode", "decode"))
    )
    for name in names:
        row = f"{name:<24}{int(runs[trees[0]][0][name]['bytes']):>6}"
        for tree in trees:
            for op in ("encode", "decode"):
                row += f"{statistics.median(r[name][op] for r in runs[tree]):>22.2f}"
        print(row)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("trees", nargs="*", type=Path, help="source trees to compare")
    parser.add_argument("--rounds", type=int, default=ROUNDS)
    parser.add_argument("--json", action="store_true", help="one measurement as JSON")
    args = parser.parse_args(argv)
    if args.json or not args.trees:
        result = measure()
        if args.json:
            print(json.dumps(result))
        else:
            for name, times in result.items():
                print(
                    f"{name:<24} encode {times['encode']:6.2f} us  decode {times['decode']:6.2f} us"
                )
        return 0
    compare([tree.resolve() for tree in args.trees], args.rounds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
