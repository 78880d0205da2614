"""What the experiment sees: its own Zenoh session records a timeline (``timeline.jsonl``).

The session is a client of the router (not through the fault proxy), opened before any robot
starts; it records the world's ticks and who takes part in them, liveliness tokens,
incarnations, claims, granted moves and the verdict, each with the time it was seen (seconds
since the run started).
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import json
import logging
import time
from pathlib import Path
from typing import Any

from bus.codec import DropCounter
from bus.keys import KeySpace
from bus.plausibility import RESULT_CONFIRM_S
from bus.schemas import WORLD_ID, GoalClaim, Message, Pose, RunResult, Tick, WorldLog

__all__ = ["Observer"]


class Observer:
    """The experiment's own Zenoh session: records what it sees, with the time it saw it."""

    def __init__(self, keys: KeySpace, t0: float) -> None:
        self.keys = keys
        self.t0 = t0
        self.records: list[dict[str, Any]] = []
        self.transport: Any = None
        self.drops = DropCounter(
            "faults observer", logger=logging.getLogger("sweepteam.faults.obs")
        )
        self.tick_seen: dict[int, float] = {}  # tick -> first time seen
        self.tick_robots: list[tuple[float, int, tuple[int, ...]]] = []
        self.last_tick = -1
        self.first_tick_s: float | None = None
        self.positions: dict[int, tuple[int, int]] = {}
        self.incarnation: dict[int, int] = {}
        self.pose_times: dict[int, list[float]] = {}
        self.result_s: float | None = None  # when the monitor's RunResult was seen
        self._pending_result: tuple[float, RunResult] | None = None
        self._monitors: set[str] = set()  # zids of the monitor's tokens now
        self.refusals = 0  # the world's count of refused moves, as its last log said
        self._regs: list[Any] = []

    def now(self) -> float:
        return time.monotonic() - self.t0

    def _record(self, what: str, **fields: Any) -> None:
        self.records.append(
            {"t_s": round(self.now(), 4), "tick": self.last_tick, "what": what, **fields}
        )

    def _see_tick(self, tick: int) -> None:
        if tick not in self.tick_seen:
            self.tick_seen[tick] = self.now()
            if self.first_tick_s is None:
                self.first_tick_s = self.now()
        self.last_tick = max(self.last_tick, tick)

    def _on_message(self, _key: str, msg: Message) -> None:
        if isinstance(msg, RunResult):
            # as the team does (bus.plausibility.ResultGate): the verdict is the result the
            # monitor leaves after; one heard while it stays is a forgery, recorded as such
            if self.result_s is None:
                self._pending_result = (self.now(), msg)
                if not self._monitors:
                    self._take_result()
            return
        if isinstance(msg, Pose):
            self.pose_times.setdefault(msg.robot, []).append(self.now())
        if isinstance(msg, Tick):
            fresh = msg.tick not in self.tick_seen
            self._see_tick(msg.tick)
            if fresh:
                self.tick_robots.append((self.now(), msg.tick, tuple(msg.robots)))
                self._record("tick", robots=list(msg.robots), world_inc=msg.inc)
        elif isinstance(msg, WorldLog):
            self._see_tick(msg.tick)
            self.refusals = max(self.refusals, msg.refusals)
            for robot, row, col in msg.positions:
                self.positions[robot] = (row, col)
            for robot, sr, sc, dr, dc in msg.moves:
                self._record("move", robot=robot, src=[sr, sc], dst=[dr, dc], at_tick=msg.tick)
        elif isinstance(msg, Pose):
            old = self.incarnation.get(msg.robot)
            if old is None or msg.inc > old:
                self.incarnation[msg.robot] = msg.inc
                self._record(
                    "incarnation",
                    robot=msg.robot,
                    inc=msg.inc,
                    cell=list(msg.cell),
                    first=old is None,
                )
        elif isinstance(msg, GoalClaim):
            self._record(
                "claim",
                robot=msg.robot,
                goal=list(msg.goal) if msg.goal else None,
                at_tick=msg.tick,
                inc=msg.inc,
                seq=msg.seq,
            )

    def _take_result(self) -> None:
        if self._pending_result is None or self.result_s is not None:
            return
        (seen_s, msg), self._pending_result = self._pending_result, None
        if self.now() - seen_s > RESULT_CONFIRM_S:
            self._record("unconfirmed_result", reason=msg.reason, coverage=msg.coverage)
            return
        self.result_s = seen_s
        self._record("result", reason=msg.reason, coverage=msg.coverage)

    def _on_alive(self, key: str, alive: bool) -> None:
        parsed = self.keys.parse_alive_key(key)
        if parsed is not None:
            self._record("alive" if alive else "lost", robot=parsed[0], zid=parsed[1])
            if parsed[0] == WORLD_ID:
                (self._monitors.add if alive else self._monitors.discard)(parsed[1])
                if not alive and not self._monitors:
                    self._take_result()

    async def open(self, endpoint: str, settings: dict[str, Any] | None = None) -> None:
        """Connect (with `settings`: TLS as the team's observer, `Team.client_settings`)."""
        from bus.transport import subscribe_messages
        from bus.zenoh_transport import open_zenoh

        for _ in range(50):
            try:
                self.transport = await open_zenoh(
                    mode="client", connect=[endpoint], name="faults", settings=settings
                )
                break
            except Exception:  # the router may still be coming up
                await asyncio.sleep(0.1)
        if self.transport is None:
            raise RuntimeError(f"the experiment cannot connect to the router at {endpoint}")
        keys = self.keys
        for keyexpr in (keys.world_tick(), keys.world_log(), keys.monitor_result()):
            self._regs.append(
                subscribe_messages(self.transport, keyexpr, self._on_message, drops=self.drops)
            )
        for kind in ("pose", "claim"):
            self._regs.append(
                subscribe_messages(
                    self.transport,
                    keys.all_of_kind(kind),
                    self._on_message,
                    drops=self.drops,
                    keys=keys,
                )
            )
        self._regs.append(self.transport.watch_liveliness(keys.all_alive(), self._on_alive))

    async def close(self) -> None:
        for reg in self._regs:
            with contextlib.suppress(Exception):
                reg.close()
        if self.transport is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.transport.close(), 3.0)

    # -- questions about the timeline

    def after(self, what: str, t_s: float, **match: Any) -> dict | None:
        """The first record of kind `what` at or after `t_s` whose fields match."""
        for rec in self.records:
            if (
                rec["what"] == what
                and rec["t_s"] >= t_s
                and all(rec.get(k) == v for k, v in match.items())
            ):
                return rec
        return None

    def pose_after(self, robot: int, t_s: float) -> float | None:
        """When the first pose of `robot` at or after `t_s` was seen."""
        times = self.pose_times.get(robot, [])
        i = bisect.bisect_left(times, t_s)
        return times[i] if i < len(times) else None

    def before_result(self, t_s: float | None) -> bool:
        """Whether `t_s` came before the run's end (robots stop once the verdict is out)."""
        return t_s is not None and (self.result_s is None or t_s < self.result_s)

    def first_tick_without(self, robot: int, t_s: float) -> float | None:
        for seen, _tick, robots in self.tick_robots:
            if seen >= t_s and robot not in robots:
                return seen
        return None

    def goal_at(self, robot: int, t_s: float) -> tuple[int, int] | None:
        """The goal `robot` held (its last claim seen before `t_s`)."""
        goal = None
        for rec in self.records:
            if rec["t_s"] > t_s:
                break
            if rec["what"] == "claim" and rec["robot"] == robot:
                goal = tuple(rec["goal"]) if rec["goal"] else None
        return goal  # type: ignore[return-value]

    def write(self, path: Path) -> None:
        with path.open("w") as fh:
            for rec in self.records:
                fh.write(json.dumps(rec, separators=(",", ":")) + "\n")
