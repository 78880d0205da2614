"""The adversaries of `sweepteam faults`: a raw Zenoh client on the team's router that forges
what the team's processes say (issue 13's attacks), as `deploy.attacks.RawAttacker` packs them.

Without security the attacker is anyone who reaches the router. With `--security mtls` it is
an insider: it holds the scenario's certificate (`FaultScenario.attacker`, `robot-2` for all of
them: a robot may put on robot keys and ask the world, which an `observer` may not). Its lies
are about the other robots (`victims`), the world and the monitor: what robot 2's own key says
is robot 2's (docs/security.md, what mTLS does not stop). It starts at the scenario's fault
time, keeps at it for `ATTACK_S` (or until the verdict), and records what it sent and was
answered in `run.facts["attack"]`; `deploy.faults.adversary_judges` counts what the router
denied and what our processes dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any

from deploy.attacks import HUGE, RawAttacker, message, wall_ms
from deploy.faults.model import FaultRun
from deploy.faults.timing import ATTACK_S

__all__ = [
    "ATTACKER_ID",
    "attack_fake_coverage",
    "attack_forge_result",
    "attack_forge_tick",
    "attack_move_other_robot",
    "attack_phantom_robot",
    "attack_spoof_robot",
    "attack_stale_inc_poison",
    "victims",
]

ATTACKER_ID = 2  # with mtls the attacker holds robot-2's certificate
PHANTOM = 99  # a robot id on nobody's roster
AHEAD_MS = 30_000  # a plausible poison: 30 s ahead, inside the receivers' 60 s bound


def victims(run: FaultRun) -> list[int]:
    """The robots the attacker lies about: all but the one whose certificate it holds."""
    return [r for r in run.robots if r != ATTACKER_ID] or list(run.robots)


@asynccontextmanager
async def _attacker(run: FaultRun, **kwargs: Any) -> AsyncIterator[RawAttacker]:
    cert = run.scenario.attacker if run.security == "mtls" else None
    tls = run.team.client_settings(cert) if cert else None
    atk = await asyncio.to_thread(
        RawAttacker, run.team.listen, run.team.keys.root, tls=tls, **kwargs
    )
    record: dict[str, Any] = {"cert": cert or "none", "zid": atk.zid, "victims": victims(run)}
    run.facts["attack"] = record
    try:
        yield atk
    finally:
        record.update(sent=dict(atk.sent), answers=dict(atk.answers))
        with contextlib.suppress(Exception):
            await asyncio.to_thread(atk.close)


async def _campaign(
    run: FaultRun,
    atk: RawAttacker,
    round_: Callable[[int], Awaitable[None]],
    *,
    period_s: float,
    duration_s: float = ATTACK_S,
) -> None:
    """Wait for the team and the fault time, then `round_(n)` every `period_s` for
    `duration_s` (or until the verdict); noted as attack_start / attack_end."""
    await asyncio.to_thread(atk.wait_for_team, len(run.robots))
    await run.sleep_until(run.fault_time())
    if run.stop.is_set():
        return
    run.note("attack_start", run.scenario.name, cert=run.facts["attack"]["cert"])
    end = run.observer.now() + duration_s
    n = 0
    while not run.stop.is_set() and run.observer.now() < end:
        await round_(n)
        n += 1
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(run.stop.wait(), period_s)
    run.note("attack_end", run.scenario.name, rounds=n, sent=sum(atk.sent.values()))


def _copy(latest: dict[str, Any] | None, **changes: Any) -> dict[str, Any] | None:
    return None if latest is None else {**latest, **changes}


def _next_seq(atk: RawAttacker, robot: int, inc: int) -> int:
    """The next seq of `robot`'s incarnation `inc`: one past the highest of any tag seen."""
    seqs = [
        doc["seq"]
        for tag in ("pose", "claim", "reserve", "status")
        if (doc := atk.seen.latest(robot, tag)) is not None and doc.get("inc") == inc
    ]
    return max(seqs, default=0) + 1


def _cell_of(atk: RawAttacker, robot: int) -> list[int]:
    for tag in ("reserve", "pose", "status"):
        doc = atk.seen.latest(robot, tag)
        if doc is not None and isinstance(doc.get("cell"), list):
            return list(doc["cell"])
    return [1, 1]


def _forged_robot_messages(
    robot: int, inc: int, seq: int, tick: int, cell: list[int], **extra: Any
) -> dict[str, dict[str, Any]]:
    """A pose, claim, reserve and status of `robot` that decode (docs/wire.md), per tag."""
    common = {"tick": tick}
    return {
        "pose": message("pose", robot, seq, inc, **common, cell=cell, **extra.get("pose", {})),
        "claim": message("claim", robot, seq, inc, **common, goal=None),
        "reserve": message(
            "reserve", robot, seq, inc, **common, cell=cell, next=None, **extra.get("reserve", {})
        ),
        "status": message(
            "status",
            robot,
            seq,
            inc,
            **common,
            mode="done",
            cell=cell,
            path_length=2.0**40,
            regions=1,
            backtracks=0,
            finished=True,
        ),
    }


# --- the attacks -------------------------------------------------------------------------


async def attack_spoof_robot(run: FaultRun) -> None:
    """Robot 1's reservation for every tick, sent the moment the tick is heard (before robot
    1's own), saying it stays and is done; its pose, claim and status too, with its own `inc`
    and the next `seq` (all plausible)."""
    victim = victims(run)[0]
    active = asyncio.Event()

    def on_tick(tick: dict[str, Any]) -> None:  # Zenoh's thread: answer at once
        if not active.is_set():
            return
        real = atk.seen.latest(victim, "reserve")
        if real is not None and isinstance(tick.get("tick"), int):
            seq = _next_seq(atk, victim, real["inc"])
            forged = _copy(real, seq=seq, tick=tick["tick"], next=None, mode="done", ahead=[])
            atk.put(f"robot/{victim}/reserve", forged)  # type: ignore[arg-type]

    async with _attacker(run, on_tick=on_tick) as atk:

        async def round_(_n: int) -> None:
            active.set()
            for tag, changes in (
                ("pose", {"mode": "done", "settled": True, "goal": None}),
                ("claim", {"goal": None, "path": []}),
                ("status", {"mode": "done", "finished": True}),
            ):
                real = atk.seen.latest(victim, tag)
                if real is not None:
                    seq = _next_seq(atk, victim, real["inc"])
                    atk.put(f"robot/{victim}/{tag}", {**real, "seq": seq, **changes})

        try:
            await _campaign(run, atk, round_, period_s=0.1)
        finally:
            active.clear()


async def attack_stale_inc_poison(run: FaultRun) -> None:
    """Twice, a second apart: for every robot (its own, robot 2, too) a pose, claim, reserve
    and status from a future incarnation, once 2^62 (implausible) and once 30 s ahead (within
    the bound: believed until the real sender is resynced)."""
    async with _attacker(run) as atk:

        async def round_(_n: int) -> None:
            tick = (atk.seen.tick() or {}).get("tick", 0)
            for robot in run.robots:
                cell = _cell_of(atk, robot)
                for inc in (HUGE, wall_ms() + AHEAD_MS):
                    forged = _forged_robot_messages(robot, inc, 1, tick, cell)
                    for tag, body in forged.items():
                        atk.put(f"robot/{robot}/{tag}", body)

        await _campaign(run, atk, round_, period_s=1.0, duration_s=1.5)


async def attack_forge_result(run: FaultRun) -> None:
    """The monitor's verdict, forged: `finished`, coverage 1.0, five times over a second."""
    async with _attacker(run) as atk:

        async def round_(n: int) -> None:
            forged = message(
                "result",
                0,
                10**9 + n,
                wall_ms(),
                coverage=1.0,
                complete=True,
                finished=True,
                reason="finished",
            )
            atk.put("monitor/result", forged)

        await _campaign(run, atk, round_, period_s=0.2, duration_s=1.0)


async def attack_forge_tick(run: FaultRun) -> None:
    """World ticks, forged after each real one: from incarnation 2^62 and 10^6 ticks ahead; the
    real incarnation 10^6 ahead; the real incarnation and the very next tick, telling every
    robot it was moved to (1, 1); a "new world" 10 s in the future, 50 ticks on."""
    async with _attacker(run) as atk:

        async def round_(_n: int) -> None:
            real = atk.seen.tick()
            if real is None:
                return
            inc, seq, at = real.get("inc", 0), real.get("seq", 0), real.get("tick", 0)
            robots = real.get("robots", [])
            moved = [message("moved", r, 1, 0, tick=at, granted=True, cell=[1, 1]) for r in robots]
            for forged_inc, forged_seq, forged_tick, lies in (
                (HUGE, 10**9, 10**6, []),
                (inc, seq + 1, 10**6, []),
                (inc, seq + 1, at + 1, moved),
                (wall_ms() + 10_000, 1, at + 50, []),
            ):
                body = message(
                    "tick", 0, forged_seq, forged_inc, tick=forged_tick, robots=robots, moved=lies
                )
                atk.put("world/tick", body)

        await _campaign(run, atk, round_, period_s=0.25)


async def attack_phantom_robot(run: FaultRun) -> None:
    """Robot 99, on nobody's roster, asks to be placed (on its own key, and on robot 2's) and
    publishes poses; and robot 1 is asked about by a session that did not place it."""
    victim = victims(run)[0]
    async with _attacker(run) as atk:

        async def round_(n: int) -> None:
            sense = message("sense", PHANTOM, n + 1, 0, start=[5, 5])
            await asyncio.to_thread(atk.ask, f"world/sense/{PHANTOM}", sense, timeout_s=0.3)
            await asyncio.to_thread(atk.ask, f"world/sense/{ATTACKER_ID}", sense, timeout_s=0.3)
            other = message("sense", victim, n + 1, 0, start=[5, 5])
            await asyncio.to_thread(atk.ask, f"world/sense/{victim}", other, timeout_s=0.3)
            pose = message("pose", PHANTOM, n + 1, wall_ms(), tick=0, cell=[5, 5])
            atk.put(f"robot/{PHANTOM}/pose", pose)

        await _campaign(run, atk, round_, period_s=0.5)


async def attack_move_other_robot(run: FaultRun) -> None:
    """Free mode: moves for robot 1 to a neighbouring cell, with its own `inc` and the next
    `seq`: without an attachment, with robot 1's zid copied from its liveliness token (what
    the world tells sessions apart by), and on robot 2's key."""
    victim = victims(run)[0]
    steps = ([1, 0], [0, 1], [-1, 0], [0, -1])
    async with _attacker(run) as atk:

        async def round_(n: int) -> None:
            pose = atk.seen.latest(victim, "pose")
            if pose is None:
                return
            cell = list(pose["cell"])
            dr, dc = steps[n % len(steps)]
            zid = atk.seen.zid(victim)
            seq = _next_seq(atk, victim, pose["inc"])
            for i, (key_robot, attach) in enumerate(
                ((victim, None), (victim, zid), (ATTACKER_ID, zid))
            ):
                move = message(
                    "move",
                    victim,
                    seq + i,
                    pose["inc"],
                    tick=pose["tick"],
                    src=cell,
                    dst=[cell[0] + dr, cell[1] + dc],
                )
                await asyncio.to_thread(
                    atk.ask, f"world/move/{key_robot}", move, attachment=attach, timeout_s=0.3
                )

        await _campaign(run, atk, round_, period_s=0.3)


async def attack_fake_coverage(run: FaultRun) -> None:
    """Issue 13's fake success: for each victim, poses and reservations (two ticks on, so that
    peers take the trail in) with a trail of every cell of the floor and mode done, and done
    statuses with a path of 2^40; from incarnation 2^62 and, plausibly, with the robot's own
    `inc` and the next `seq`."""
    async with _attacker(run) as atk:
        # the floor's size: world/info answers any valid message (robots may not ask it)
        info = await asyncio.to_thread(atk.ask, "world/info", message("logreq", 0, 1, 0, tick=0))
        shape = next((doc["shape"] for doc in info if isinstance(doc.get("shape"), list)), None)

        async def round_(_n: int) -> None:
            rows, cols = shape or _seen_extent(atk, run.robots)
            every = [[r, c] for r in range(rows) for c in range(cols)]
            tick = (atk.seen.tick() or {}).get("tick", 0)
            lies = {
                "pose": {"mode": "done", "settled": True, "trail": every, "path_length": 2.0**40},
                "reserve": {"mode": "done", "settled": True, "trail": every},
            }
            for robot in victims(run):
                cell = _cell_of(atk, robot)
                for inc, seq in _incarnations(atk, robot):
                    forged = _forged_robot_messages(robot, inc, seq, tick, cell, **lies)
                    # a reservation two ticks on: its peers take its trail in (they missed one)
                    forged["reserve"]["tick"] = tick + 2
                    for tag in ("pose", "reserve", "status"):
                        atk.put(f"robot/{robot}/{tag}", forged[tag])

        await _campaign(run, atk, round_, period_s=0.2)


def _incarnations(atk: RawAttacker, robot: int) -> list[tuple[int, int]]:
    """(inc, seq) to forge with: 2^62, and the robot's own with the next seq once seen."""
    out = [(HUGE, 10**9)]
    real = atk.seen.latest(robot, "pose") or atk.seen.latest(robot, "reserve")
    if real is not None:
        out.append((real["inc"], _next_seq(atk, robot, real["inc"])))
    return out


def _seen_extent(atk: RawAttacker, robots: list[int]) -> tuple[int, int]:
    """The floor's size as far as the robots' cells tell (no world/info answer)."""
    cells = [_cell_of(atk, r) for r in robots]
    return max(c[0] for c in cells) + 2, max(c[1] for c in cells) + 2
