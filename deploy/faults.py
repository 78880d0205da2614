"""Fault-injection experiments on real teams: `sweepteam faults` (issue 4).

```
sweepteam faults --scenario kill-one --map office --robots 4 --seeds 3 --out out/faults
sweepteam faults --scenario all --out out/faults-all
```

Every run is a whole team of OS processes (`deploy.launcher.Team`), files under
``<out>/<scenario>/seed<k>/``, and the faults are as real as they get: signals to the processes'
pids (SIGKILL, SIGSTOP/SIGCONT), restarts of the world, monitor and router processes, a TCP
proxy between one robot and the router (`deploy.fault_proxy`), seeded message chaos inside the
robots' transports (``sweepteam robot --chaos``, `bus.chaos`), and garbage published onto the
team's keys from the experiment's own Zenoh session.

Timing. For each seed the baseline runs first; its makespan in wall time (from the first tick
the experiment sees to the tick of the last move) sets the window in which the faults of that
seed's other runs fall: each fault time is drawn from the run's seed (`numpy.random.default_rng`
seeded with the seed and the scenario's name) in the scenario's window (20-60 % of it for most;
0-20 % for the faults that start a robot process, which takes ~3 s), counted from the run's own
first tick. So the same seed gives the same fault plan. A run that ends before its fault could
happen (or before the process it started was up) is *not tested* (inconclusive), not a pass.

Measuring. The experiment's own Zenoh session (a client of the router, not through the proxy),
opened before any robot starts, records a timeline (``timeline.jsonl``): the world's ticks and
who takes part in them, liveliness tokens, incarnations, claims, granted moves and the verdict,
each with the time it was seen (seconds since the run started). The faults it injected go to
``faults.jsonl``. From these:

- *detect*: fault time -> the first sign that the team noticed: the robot's liveliness token
  gone (what the monitor logs as ``lost``) or the world leaving it out of a tick;
- *recover*: the scenario's sign of recovery, from the fault (kill, restart, join) or from its
  end (SIGCONT, heal): the dead robot's goal claimed by another robot (else the first move of a
  survivor once the ticks go on without it), a paused or cut-off robot back with a new
  incarnation (else its first pose), a restarted robot's or a late joiner's first move, the
  first move after a restarted world or router, the restarted monitor's token.

After each run the offline checker (`deploy.checker`) reads its files (``check.json``). Each
scenario states its pass criterion (`FaultScenario.criterion`, also in the report) and what must
have happened for the run to test it (preconditions); a row passes when all hold.
`report.md` and `report.json` go into ``--out``, the processes' own log lines into
``faults.log``; the exit code is 0 when every row passed, 1 otherwise, 2 on bad input.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import json
import logging
import statistics
import subprocess
import sys
import time
import zlib
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from bus.codec import MAX_PAYLOAD_BYTES, DropCounter, encode
from bus.keys import KeySpace
from bus.router import free_tcp_port
from bus.schemas import WORLD_ID, GoalClaim, Message, Pose, RunResult, Status, Tick, WorldLog
from deploy.checker import CheckerError, CheckReport, check_run
from deploy.fault_proxy import FaultProxy
from deploy.launcher import ProcessInfo, Team, TeamConfig
from deploy.scenario import ScenarioError, build_scenario

__all__ = [
    "FAULT_WINDOW",
    "SCENARIOS",
    "FaultsError",
    "Row",
    "format_report_md",
    "format_scenarios",
    "garbage_payloads",
    "run_faults",
    "run_faults_command",
]

log = logging.getLogger("sweepteam.faults")

FAULT_WINDOW = (0.2, 0.6)  # fraction of the baseline's clock time in which faults fall
GARBAGE_WINDOW = (0.2, 0.8)  # garbage-fuzz publishes over this part of it
PAUSE_SHORT_S = 1.0  # < the world's tick timeout (2 s) and the robot's fence bound (1.5 s)
PAUSE_LONG_S = 6.0  # > the world's presumed-dead bound (2 missed ticks x 2 s tick timeout)
PARTITION_S = 6.0  # blackhole this long, then heal
RESTART_DOWN_S = 1.0  # a killed robot stays dead this long before it is started again
PROCESS_START_S = 3.0  # a robot process starts in ~3 s on an idle machine (imports, warm-up)
HANG_BOUND_S = 30.0  # kill-all: the verdict must come this soon after the last kill
# duplicate-id: the second process must have exited by then (a loaded machine starts it slowly)
DUPLICATE_EXIT_S = 60.0
GARBAGE_PERIOD_S = 0.05
LATENCY_SPEC = "delay=0.02"  # a fixed 20 ms on every publication: ordered, as TCP latency is
DROP_SPEC = "drop=0.1,families=pose"
DUP_REORDER_SPEC = "dup=0.1,reorder=0.1,hold=0.02,families=pose+reserve"
DEFAULT_ACTIVE_S = 3.0  # when no baseline could be measured


class FaultsError(Exception):
    """Bad input for `sweepteam faults`; one line."""


# --- what the experiment sees: the timeline ---------------------------------------------------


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
            if self.result_s is None:
                self.result_s = self.now()
                self._record("result", reason=msg.reason, coverage=msg.coverage)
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

    def _on_alive(self, key: str, alive: bool) -> None:
        parsed = self.keys.parse_alive_key(key)
        if parsed is not None:
            self._record("alive" if alive else "lost", robot=parsed[0], zid=parsed[1])

    async def open(self, endpoint: str) -> None:
        from bus.transport import subscribe_messages
        from bus.zenoh_transport import open_zenoh

        for _ in range(50):
            try:
                self.transport = await open_zenoh(mode="client", connect=[endpoint], name="faults")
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


# --- one run ----------------------------------------------------------------------------------


@dataclass(slots=True)
class Fault:
    t_s: float
    fault: str
    target: str
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass(slots=True)
class FaultRun:
    """Everything one (scenario, seed) run has: the team, the observer, the plan, the record."""

    scenario: FaultScenario
    seed: int
    rng: np.random.Generator
    team: Team
    observer: Observer
    robots: list[int]
    window_s: tuple[float, float]  # absolute fault window (from the run's t0)
    out_dir: Path
    proxy: FaultProxy | None = None
    faults: list[Fault] = field(default_factory=list)
    facts: dict[str, Any] = field(default_factory=dict)
    busy_monitor: bool = False  # a monitor restart is under way: its exit is not the verdict
    stop: asyncio.Event = field(default_factory=asyncio.Event)

    def fault_time(self) -> float:
        lo, hi = self.window_s
        return float(lo + self.rng.random() * (hi - lo))

    def pick_robot(self) -> int:
        return int(self.robots[int(self.rng.integers(len(self.robots)))])

    def note(self, fault: str, target: str, **detail: Any) -> Fault:
        f = Fault(round(self.observer.now(), 4), fault, target, detail)
        f.detail.setdefault("tick", self.observer.last_tick)
        self.faults.append(f)
        log.info("%s: %s %s at %.2f s", self.scenario.name, fault, target, f.t_s)
        return f

    async def sleep_until(self, t_s: float) -> None:
        delay = t_s - self.observer.now()
        if delay > 0:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop.wait(), delay)


Injector = Callable[[FaultRun], Awaitable[None]]
Judge = Callable[["Row", FaultRun], tuple[list[tuple[str, bool]], list[tuple[str, bool]]]]
Prepare = Callable[[TeamConfig, "RunPlan"], None]


@dataclass(frozen=True, slots=True)
class FaultScenario:
    """A fault scenario: what is injected, how a run is judged."""

    name: str
    what: str  # the fault, in words
    criterion: str  # the pass criterion, in words (the judge checks exactly this)
    inject: Injector
    judge: Judge
    prepare: Prepare | None = None
    one_fewer_robot: bool = False  # late-join: the team starts without its last robot
    window: tuple[float, float] = FAULT_WINDOW  # of the baseline's makespan, in wall time


@dataclass(slots=True)
class RunPlan:
    """What `prepare` may change before the team starts."""

    seed: int
    robots: list[int]
    proxy: FaultProxy | None = None
    chaos_stats: dict[int, Path] = field(default_factory=dict)
    out_dir: Path = Path()
    partitioned: int | None = None  # the robot behind the fault proxy


# --- injectors --------------------------------------------------------------------------------


async def _no_fault(run: FaultRun) -> None:
    return None


async def _kill(run: FaultRun, victims: list[int]) -> None:
    times = sorted(run.fault_time() for _ in victims)
    for t, robot in zip(times, victims, strict=True):
        await run.sleep_until(t)
        if run.stop.is_set():
            return
        goal = run.observer.goal_at(robot, run.observer.now())
        pid = run.team.kill(robot)
        run.note("kill", f"robot {robot}", robot=robot, pid=pid, goal=list(goal) if goal else None)


async def _inject_kill_one(run: FaultRun) -> None:
    await _kill(run, [run.pick_robot()])


async def _inject_kill_all_but_one(run: FaultRun) -> None:
    survivor = run.pick_robot()
    run.facts["survivor"] = survivor
    await _kill(run, [r for r in run.robots if r != survivor])


async def _inject_kill_all(run: FaultRun) -> None:
    await run.sleep_until(run.fault_time())
    for robot in run.robots:
        goal = run.observer.goal_at(robot, run.observer.now())
        pid = run.team.kill(robot)
        run.note("kill", f"robot {robot}", robot=robot, pid=pid, goal=list(goal) if goal else None)


async def _pause(run: FaultRun, pause_s: float) -> None:
    robot = run.pick_robot()
    await run.sleep_until(run.fault_time())
    if run.stop.is_set():
        return
    goal = run.observer.goal_at(robot, run.observer.now())
    pid = run.team.stop(robot)
    run.note(
        "stop",
        f"robot {robot}",
        robot=robot,
        pid=pid,
        seconds=pause_s,
        goal=list(goal) if goal else None,
        inc=run.observer.incarnation.get(robot),
    )
    await asyncio.sleep(pause_s)  # not cut short: a frozen robot must be resumed
    run.team.resume(robot)
    run.note("cont", f"robot {robot}", robot=robot, pid=pid)


async def _inject_pause_short(run: FaultRun) -> None:
    await _pause(run, PAUSE_SHORT_S)


async def _inject_pause_long(run: FaultRun) -> None:
    await _pause(run, PAUSE_LONG_S)


async def _inject_restart_robot(run: FaultRun) -> None:
    robot = run.pick_robot()
    await run.sleep_until(run.fault_time())
    if run.stop.is_set():
        return
    goal = run.observer.goal_at(robot, run.observer.now())
    pid = run.team.kill(robot)
    run.note("kill", f"robot {robot}", robot=robot, pid=pid, goal=list(goal) if goal else None)
    await asyncio.sleep(RESTART_DOWN_S)
    info = await run.team.restart(robot)
    run.note("restart", f"robot {robot}", robot=robot, pid=info.pid)


async def _inject_late_join(run: FaultRun) -> None:
    robot = max(run.robots) + 1
    await run.sleep_until(run.fault_time())
    if run.stop.is_set():
        return
    wanted = run.facts["late_start"]
    start = _free_cell_near(
        run.team.config.scenario.grid_map.free, tuple(wanted), set(run.observer.positions.values())
    )
    info = run.team.add_robot(robot, start)
    run.facts["late_robot"] = robot
    run.note("join", f"robot {robot}", robot=robot, pid=info.pid, start=list(start))


async def _inject_duplicate_id(run: FaultRun) -> None:
    robot = run.pick_robot()
    await run.sleep_until(run.fault_time())
    if run.stop.is_set():
        return
    original = run.team.process("robot", robot)
    log_path = original.log_path.with_name(f"robot{robot}-duplicate.log")
    info = ProcessInfo("robot", robot, list(original.argv), log_path)
    run.team.spawn(info)
    # the original stays the one `team.process("robot", robot)` names
    run.team.processes.remove(info)
    run.team.processes.insert(run.team.processes.index(original), info)
    run.facts["duplicate"] = info
    run.note("duplicate", f"robot {robot}", robot=robot, pid=info.pid, original_pid=original.pid)
    assert info.popen is not None
    with contextlib.suppress(subprocess.TimeoutExpired):
        await asyncio.to_thread(info.popen.wait, DUPLICATE_EXIT_S)
    if info.returncode() is not None:
        run.note("duplicate_exit", f"robot {robot}", robot=robot, code=info.returncode())


async def _inject_restart_role(run: FaultRun, role: str) -> None:
    await run.sleep_until(run.fault_time())
    if run.stop.is_set():
        return
    old = run.team.process(role)
    run.busy_monitor = role == "monitor"
    try:
        run.note("restart", role, pid=old.pid)
        info = await run.team.restart(role=role)
    finally:
        run.busy_monitor = False
    run.note("started", role, pid=info.pid)


async def _inject_restart_world(run: FaultRun) -> None:
    await _inject_restart_role(run, "world")


async def _inject_restart_monitor(run: FaultRun) -> None:
    await _inject_restart_role(run, "monitor")


async def _inject_restart_router(run: FaultRun) -> None:
    await _inject_restart_role(run, "router")


async def _inject_partition(run: FaultRun) -> None:
    assert run.proxy is not None
    robot = run.facts["partitioned"]
    await run.sleep_until(run.fault_time())
    if run.stop.is_set():
        return
    goal = run.observer.goal_at(robot, run.observer.now())
    run.proxy.blackhole()
    run.note(
        "blackhole",
        f"robot {robot}",
        robot=robot,
        seconds=PARTITION_S,
        goal=list(goal) if goal else None,
        inc=run.observer.incarnation.get(robot),
    )
    await asyncio.sleep(PARTITION_S)
    run.proxy.heal()
    run.note("heal", f"robot {robot}", robot=robot, proxy=dict(run.proxy.stats))


async def _inject_garbage(run: FaultRun) -> None:
    from bus.zenoh_transport import open_zenoh

    lo, hi = run.window_s
    span = hi - lo
    start = lo + (GARBAGE_WINDOW[0] - FAULT_WINDOW[0]) * span / (FAULT_WINDOW[1] - FAULT_WINDOW[0])
    end = lo + (GARBAGE_WINDOW[1] - FAULT_WINDOW[0]) * span / (FAULT_WINDOW[1] - FAULT_WINDOW[0])
    await run.sleep_until(start)
    if run.stop.is_set():
        return
    client = await open_zenoh(mode="client", connect=[run.team.listen], name="garbage")
    keys = run.team.keys
    sent: dict[str, int] = {}
    try:
        run.note("garbage_start", "team", period_s=GARBAGE_PERIOD_S)
        round_ = 0
        while not run.stop.is_set() and run.observer.now() < end:
            robot = run.robots[round_ % len(run.robots)]
            impostor = run.robots[(round_ + 1) % len(run.robots)]
            round_ += 1
            targets = [
                keys.pose(robot),
                keys.claim(robot),
                keys.reserve(robot),
                keys.status(robot),
                keys.world_tick(),
                keys.monitor_result(),
            ]
            for name, payload in garbage_payloads(run.rng, robot, impostor).items():
                for key in targets:
                    if name == "oversize" and key != keys.pose(robot):
                        continue  # one big payload a round is plenty
                    if name == "wrong_sender" and keys.parse_robot_key(key) is None:
                        continue  # a sender mismatch needs a robot's key
                    await client.publish(key, payload)
                    sent[name] = sent.get(name, 0) + 1
            for key in (keys.world_move(), keys.world_sense()):  # garbage queries too
                await client.query(
                    key, bytes(run.rng.integers(0, 256, 32, dtype=np.uint8)), timeout_s=0.05
                )
                sent["query"] = sent.get("query", 0) + 1
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(run.stop.wait(), GARBAGE_PERIOD_S)
    finally:
        with contextlib.suppress(Exception):
            await asyncio.wait_for(client.close(), 3.0)
        run.facts["garbage"] = sent
        run.note("garbage_end", "team", sent=sum(sent.values()))


def garbage_payloads(rng: np.random.Generator, robot: int, impostor: int) -> dict[str, bytes]:
    """One payload of each kind the team must drop (and count) and survive, for robot `robot`'s
    keys: random bytes, truncated, oversized, unknown tag, bad version, missing field, wrong
    type, and a valid pose from another robot (`impostor`) on `robot`'s key."""
    pose = encode(Pose(robot=robot, seq=10**9, inc=0, tick=5, cell=(1, 1)))
    return {
        "random": bytes(rng.integers(0, 256, int(rng.integers(1, 200)), dtype=np.uint8)),
        "truncated": pose[: int(rng.integers(1, len(pose)))],
        "oversize": b"\x00" * (MAX_PAYLOAD_BYTES + 1),
        "unknown_tag": pose.replace(b"\xa4pose", b"\xa4xyzw", 1),
        "bad_version": pose.replace(b"\xa1v\x01", b"\xa1v\x00", 1),
        "missing_field": pose.replace(b"\xa4cell", b"\xa4cexl", 1),
        "wrong_type": pose.replace(b"\xa4tick\x05", b"\xa4tick\xc3", 1),
        "wrong_sender": encode(
            Status(
                robot=impostor,
                seq=10**9,
                tick=0,
                mode="done",
                cell=(1, 1),
                path_length=0.0,
                regions=0,
                backtracks=0,
                finished=True,
            )
        ),
    }


def _free_cell_near(
    free: np.ndarray, wanted: tuple[int, int], occupied: set[tuple[int, int]]
) -> tuple[int, int]:
    """`wanted`, or the nearest free cell nobody stands on."""
    cells = np.argwhere(free)
    order = np.argsort(np.abs(cells - np.array(wanted)).sum(axis=1), kind="stable")
    for i in order:
        cell = (int(cells[i][0]), int(cells[i][1]))
        if cell not in occupied:
            return cell
    raise ScenarioError("no free cell left for a late joiner")


# --- preparations -----------------------------------------------------------------------------


def _chaos_for_all(spec: str) -> Prepare:
    def prepare(config: TeamConfig, plan: RunPlan) -> None:
        for robot in plan.robots:
            stats = plan.out_dir / "logs" / f"chaos-robot{robot}.json"
            plan.chaos_stats[robot] = stats
            full = f"{spec},seed={plan.seed * 1000 + robot},stats={stats}"
            config.robot_args[robot] = [*config.robot_args.get(robot, []), "--chaos", full]

    return prepare


def _through_proxy(config: TeamConfig, plan: RunPlan) -> None:
    assert plan.proxy is not None
    robot = plan.robots[int(np.random.default_rng((plan.seed, 99)).integers(len(plan.robots)))]
    config.robot_connect[robot] = plan.proxy.endpoint
    plan.partitioned = robot


# --- judges -----------------------------------------------------------------------------------


@dataclass(slots=True)
class Row:
    """One line of the report."""

    scenario: str
    seed: int
    outcome: str = "FAIL"  # pass | FAIL | inconclusive (the fault could not be tested)
    exit_code: int | None = None
    verdict: str | None = None
    coverage: float | None = None
    makespan: int | None = None
    makespan_ratio: float | None = None
    refusals: int | None = None  # world refusals (result.json "collisions")
    collisions: int | None = None  # checker: bodies in one cell + swaps
    ungranted: int | None = None
    double_goals: int | None = None
    checker_ok: bool | None = None
    checker_violations: list[str] = field(default_factory=list)
    detect_s: float | None = None
    detect_by: str = ""
    recover_s: float | None = None
    recover_by: str = ""
    injector: str = "-"  # what the injector did: dropped / delayed / garbage counts
    injector_dropped: int | None = None
    clock_s: float | None = None  # first tick -> verdict
    active_s: float | None = None  # first tick -> the tick of the last move (the makespan)
    wall_s: float | None = None
    fault_window_s: list[float] = field(default_factory=list)  # from the run's first tick
    fault_times_s: list[float] = field(default_factory=list)  # from the run's first tick
    faults: list[dict[str, Any]] = field(default_factory=list)
    passed: bool = False
    checks: list[dict[str, Any]] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    unmet: list[str] = field(default_factory=list)  # preconditions that made it inconclusive
    error: str = ""
    out_dir: str = ""
    detail: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


Checks = list[tuple[str, bool]]


def _team_completes(row: Row, _run: FaultRun) -> Checks:
    return [
        ("exit code 0", row.exit_code == 0),
        ("the team ends the run itself (verdict 'finished')", row.verdict == "finished"),
        ("coverage 1.0", row.coverage is not None and row.coverage >= 1.0),
        ("no world refusal", row.refusals == 0),
        ("checker: no collision or swap", row.collisions == 0),
        ("checker: every move granted", row.ungranted == 0),
        ("checker: no goal held twice", row.double_goals == 0),
        ("checker: all invariants", bool(row.checker_ok)),
    ]


def _alive_at_end(run: FaultRun, robot: int | None) -> bool | None:
    result = run.facts.get("result") or {}
    for rec in result.get("robots", []):
        if rec.get("id") == robot:
            return bool(rec.get("alive"))
    return None


def _faults(run: FaultRun, kind: str) -> list[Fault]:
    return [f for f in run.faults if f.fault == kind]


def _injected(run: FaultRun, *kinds: str, count: int = 1) -> Checks:
    """Precondition: the fault happened (before the verdict, since injectors stop there)."""
    return [
        (f"the {kind} was injected before the verdict", len(_faults(run, kind)) >= count)
        for kind in kinds
    ]


def _token_back(run: FaultRun, kind: str) -> Checks:
    """Precondition: the robot a fault started (restart, join) was up before the verdict."""
    f = next(iter(_faults(run, kind)), None)
    back = run.observer.after("alive", f.t_s, robot=f.detail["robot"]) if f is not None else None
    up_in_time = back is not None and run.observer.before_result(back["t_s"])
    return [
        (
            f"the new robot process was up before the verdict (~{PROCESS_START_S:g} s to start "
            "when idle)",
            up_in_time,
        )
    ]


def _judge_baseline(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    return [], _team_completes(row, run)


def _judge_kill(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    killed = [f.detail["robot"] for f in _faults(run, "kill")]
    expected = len(run.robots) - 1 if run.scenario.name == "kill-all-but-one" else 1
    return _injected(run, "kill", count=expected), [
        *_team_completes(row, run),
        (
            "the killed robots are reported dead",
            bool(killed) and all(_alive_at_end(run, r) is False for r in killed),
        ),
    ]


def _judge_kill_all(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    kills = [f.t_s for f in _faults(run, "kill")]
    verdict_at = run.facts.get("verdict_at_s")
    return _injected(run, "kill", count=len(run.robots)), [
        ("exit code 1", row.exit_code == 1),
        ("verdict 'no live robot'", row.verdict == "no live robot"),
        (
            f"no hang: verdict within {HANG_BOUND_S:.0f} s of the last kill",
            bool(kills) and verdict_at is not None and verdict_at - max(kills) <= HANG_BOUND_S,
        ),
        ("no world refusal", row.refusals == 0),
        ("checker: all invariants", bool(row.checker_ok)),
    ]


def _judge_pause_short(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    stop = next(iter(_faults(run, "stop")), None)
    robot = stop.detail["robot"] if stop else None
    obs = run.observer
    lost_rec = obs.after("lost", stop.t_s, robot=robot) if stop is not None else None
    lost = lost_rec is not None and obs.before_result(lost_rec["t_s"])
    left_out = stop is not None and obs.before_result(obs.first_tick_without(robot, stop.t_s))
    return _injected(run, "stop", "cont"), [
        *_team_completes(row, run),
        (
            "nothing reassigned: the paused robot never lost its token or a tick",
            not lost and not left_out,
        ),
    ]


def _judge_pause_long(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    robot = next((f.detail["robot"] for f in _faults(run, "stop")), None)
    return _injected(run, "stop", "cont"), [
        *_team_completes(row, run),
        ("the zombie rejoined with a new incarnation", row.recover_by == "new incarnation"),
        ("the zombie is alive at the end", _alive_at_end(run, robot) is True),
    ]


def _judge_restart_robot(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    robot = next((f.detail["robot"] for f in _faults(run, "restart")), None)
    return [*_injected(run, "kill", "restart"), *_token_back(run, "restart")], [
        *_team_completes(row, run),
        ("the restarted robot is alive at the end", _alive_at_end(run, robot) is True),
    ]


def _judge_late_join(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    robot = run.facts.get("late_robot")
    return [*_injected(run, "join"), *_token_back(run, "join")], [
        *_team_completes(row, run),
        ("the late joiner is alive at the end", _alive_at_end(run, robot) is True),
    ]


def _judge_duplicate(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    info: ProcessInfo | None = run.facts.get("duplicate")
    code = info.returncode() if info is not None else None
    text = (
        info.log_path.read_text(errors="replace")
        if info is not None and info.log_path.exists()
        else ""
    )
    robot = next((f.detail["robot"] for f in _faults(run, "duplicate")), None)
    errors = [line for line in text.splitlines() if "error" in line.lower()]
    # Precondition: two processes with one id were up at once (the original still ran when the
    # duplicate exited or showed its token), or the original went first and nothing was tested.
    spawned = next(iter(_faults(run, "duplicate")), None)
    original_gone = run.facts.get("original_exited_at_s")
    dup_seen = run.facts.get("duplicate_seen_at_s")
    overlap = spawned is not None and (
        original_gone is None or (dup_seen is not None and dup_seen < original_gone) or (code == 2)
    )
    return [
        *_injected(run, "duplicate"),
        ("the duplicate came up while the original still ran", bool(overlap)),
    ], [
        *_team_completes(row, run),
        (f"the duplicate exits with code 2 within {DUPLICATE_EXIT_S:.0f} s", code == 2),
        (
            "with a one-line error naming the id",
            any(str(robot) in line for line in errors) and "Traceback" not in text,
        ),
        ("the original robot is alive at the end", _alive_at_end(run, robot) is True),
    ]


def _judge_restart_role(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    role = next((f.target for f in _faults(run, "restart")), "")
    checks = _team_completes(row, run)
    if role == "monitor":
        checks.append(("the new monitor came up (its token is back)", row.recover_s is not None))
        moving = row.detail.get("moves_while_monitor_down")
        work_left = row.detail.get("work_left_at_restart", True)
        checks.append(
            ("robots kept moving while the monitor was down", bool(moving) or not work_left)
        )
    else:
        checks.append((f"robots moved again after the {role} restart", row.recover_s is not None))
    return _injected(run, "restart", "started"), checks


def _judge_partition(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    robot = run.facts.get("partitioned")
    return _injected(run, "blackhole", "heal"), [
        *_team_completes(row, run),
        ("the cut-off robot is back after the heal", row.recover_s is not None),
        ("the cut-off robot is alive at the end", _alive_at_end(run, robot) is True),
    ]


def _judge_garbage(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    dropped = (run.facts.get("result") or {}).get("dropped") or {}
    sent = sum((run.facts.get("garbage") or {}).values())
    return [("garbage was published before the verdict", sent > 0)], [
        *_team_completes(row, run),
        ("the monitor counted the garbage it dropped", sum(dropped.values()) > 0),
    ]


_COMPLETES = (
    "exit 0 with verdict 'finished' (the team ends the run itself, no monitor timeout), coverage "
    "1.0 (over the cells the survivors can reach), no world refusal, and the checker finds no "
    "collision, swap, ungranted move or goal held twice"
)
_EARLY = (0.0, 0.2)  # faults that start a process (~3 s to start): early, so it can take part

SCENARIOS: dict[str, FaultScenario] = {
    s.name: s
    for s in (
        FaultScenario("baseline", "no fault", _COMPLETES, _no_fault, _judge_baseline),
        FaultScenario(
            "kill-one",
            "SIGKILL one robot (chosen by the seed)",
            f"{_COMPLETES}; the killed robot reported dead",
            _inject_kill_one,
            _judge_kill,
        ),
        FaultScenario(
            "kill-all-but-one",
            "SIGKILL every robot but one, one after the other",
            f"{_COMPLETES}; the killed robots reported dead",
            _inject_kill_all_but_one,
            _judge_kill,
        ),
        FaultScenario(
            "kill-all",
            "SIGKILL every robot at once",
            f"verdict 'no live robot', exit 1, within {HANG_BOUND_S:.0f} s of the kill "
            "(no hang); no world refusal; the checker's invariants hold",
            _inject_kill_all,
            _judge_kill_all,
        ),
        FaultScenario(
            "pause-short",
            f"SIGSTOP one robot for {PAUSE_SHORT_S:g} s, then SIGCONT",
            f"{_COMPLETES}; nothing reassigned (its token stays, the world never "
            "leaves it out of a tick)",
            _inject_pause_short,
            _judge_pause_short,
        ),
        FaultScenario(
            "pause-long",
            f"SIGSTOP one robot for {PAUSE_LONG_S:g} s (past the "
            "presumed-dead bound of 2 missed ticks x 2 s), then SIGCONT: a zombie",
            f"{_COMPLETES}; the zombie comes back with a new incarnation and is alive at the end",
            _inject_pause_long,
            _judge_pause_long,
        ),
        FaultScenario(
            "restart-robot",
            f"SIGKILL one robot, start it again {RESTART_DOWN_S:g} s "
            "later (same id, no start cell)",
            f"{_COMPLETES}; the restarted robot is alive at the end",
            _inject_restart_robot,
            _judge_restart_robot,
            window=_EARLY,
        ),
        FaultScenario(
            "late-join",
            "start the team one robot short; start the last one mid-run "
            "(at the corner it would have started from, or the nearest free cell)",
            f"{_COMPLETES}; the late joiner is alive at the end",
            _inject_late_join,
            _judge_late_join,
            one_fewer_robot=True,
            window=_EARLY,
        ),
        FaultScenario(
            "duplicate-id",
            "start a second process with a running robot's id (and argv)",
            f"{_COMPLETES}; the duplicate exits with code 2 and a one-line error naming "
            "the id; the original stays alive",
            _inject_duplicate_id,
            _judge_duplicate,
            window=_EARLY,
        ),
        FaultScenario(
            "restart-world",
            "SIGKILL the world and start it again at once",
            f"{_COMPLETES}; robots move again after the restart",
            _inject_restart_world,
            _judge_restart_role,
        ),
        FaultScenario(
            "restart-monitor",
            "SIGKILL the monitor and start it again at once",
            f"{_COMPLETES} (from the new monitor's files); robots keep moving while it "
            "is down; its token comes back",
            _inject_restart_monitor,
            _judge_restart_role,
        ),
        FaultScenario(
            "restart-router",
            "SIGKILL the router and start it again at once (same port)",
            f"{_COMPLETES}; robots move again after the restart",
            _inject_restart_router,
            _judge_restart_role,
        ),
        FaultScenario(
            "partition-robot",
            "one robot reaches the router through a TCP fault proxy: "
            f"blackhole {PARTITION_S:g} s, then heal",
            f"{_COMPLETES}; the cut-off robot is back after the heal and alive at the end",
            _inject_partition,
            _judge_partition,
            prepare=_through_proxy,
        ),
        FaultScenario(
            "latency",
            f"every robot's publications delayed ({LATENCY_SPEC}, bus.chaos)",
            _COMPLETES,
            _no_fault,
            _judge_baseline,
            prepare=_chaos_for_all(LATENCY_SPEC),
        ),
        FaultScenario(
            "drop-10",
            f"10 % of every robot's poses dropped ({DROP_SPEC})",
            _COMPLETES,
            _no_fault,
            _judge_baseline,
            prepare=_chaos_for_all(DROP_SPEC),
        ),
        FaultScenario(
            "dup-reorder",
            f"poses and reservations duplicated and reordered ({DUP_REORDER_SPEC})",
            _COMPLETES,
            _no_fault,
            _judge_baseline,
            prepare=_chaos_for_all(DUP_REORDER_SPEC),
        ),
        FaultScenario(
            "garbage-fuzz",
            "random, truncated, oversized, unknown-tag, bad-version, "
            "missing-field, wrong-type and wrong-sender payloads on the team's keys "
            f"every {GARBAGE_PERIOD_S * 1000:.0f} ms (and garbage queries to the world), "
            "from the experiment's own Zenoh session",
            f"{_COMPLETES}; the monitor counted the garbage it dropped",
            _inject_garbage,
            _judge_garbage,
            window=GARBAGE_WINDOW,
        ),
    )
}


def format_scenarios() -> str:
    lines = []
    for s in SCENARIOS.values():
        lo, hi = s.window
        lines.append(f"{s.name:<17} {s.what}")
        lines.append(f"{'':<17} faults at {lo:.0%}-{hi:.0%} of the baseline's makespan (wall time)")
        lines.append(f"{'':<17} pass: {s.criterion}")
    return "\n".join(lines)


# --- measuring a run ---------------------------------------------------------------------------


def _measure(row: Row, run: FaultRun) -> None:
    """detect_s / recover_s from the timeline and the faults (module docstring)."""
    obs = run.observer
    name = run.scenario.name
    faults = run.faults
    if not faults:
        return
    first = faults[0]
    if name in (
        "kill-one",
        "kill-all-but-one",
        "kill-all",
        "pause-long",
        "pause-short",
        "partition-robot",
        "restart-robot",
    ):
        detects, recovers = [], []
        for f in (f for f in faults if f.fault in ("kill", "stop", "blackhole")):
            robot = f.detail["robot"]
            lost = obs.after("lost", f.t_s, robot=robot)
            if lost is not None and not obs.before_result(lost["t_s"]):
                lost = None  # that is the end of the run, not a detection
            excluded = obs.first_tick_without(robot, f.t_s)
            if not obs.before_result(excluded):
                excluded = None
            candidates = [(rec["t_s"], "token lost") for rec in (lost,) if rec is not None]
            if excluded is not None:
                candidates.append((excluded, "left out of a tick"))
            if candidates and name != "pause-short":
                t, by = min(candidates)
                detects.append((t - f.t_s, by))
            if name in ("kill-one", "kill-all-but-one"):
                goal = f.detail.get("goal")
                taken = None
                if goal:
                    taken = next(
                        (
                            rec
                            for rec in obs.records
                            if rec["what"] == "claim"
                            and rec["t_s"] >= f.t_s
                            and rec["robot"] != robot
                            and rec["goal"] == goal
                        ),
                        None,
                    )
                if taken is not None:
                    recovers.append((taken["t_s"] - f.t_s, "goal reassigned"))
                elif excluded is not None:
                    moved = next(
                        (
                            rec
                            for rec in obs.records
                            if rec["what"] == "move"
                            and rec["t_s"] >= excluded
                            and rec["robot"] != robot
                        ),
                        None,
                    )
                    if moved is not None:
                        recovers.append((moved["t_s"] - f.t_s, "ticks resumed without it"))
        if detects:
            row.detect_s, row.detect_by = max(detects)
            row.detail["detect_all_s"] = [round(d, 3) for d, _ in detects]
        if recovers:
            row.recover_s, row.recover_by = max(recovers)
            row.detail["recover_all_s"] = [round(r, 3) for r, _ in recovers]
    if name in ("pause-short", "pause-long", "partition-robot"):
        start = next(f for f in faults if f.fault in ("stop", "blackhole"))
        end = next((f for f in faults if f.fault in ("cont", "heal")), None)
        robot = start.detail["robot"]
        if end is not None:
            old_inc = start.detail.get("inc")
            back = obs.after("incarnation", start.t_s, robot=robot)
            moved = obs.after("move", end.t_s, robot=robot)
            contact = obs.pose_after(robot, end.t_s)
            if back is not None and old_inc is not None and back["inc"] > old_inc:
                row.recover_s, row.recover_by = back["t_s"] - end.t_s, "new incarnation"
            elif contact is not None and obs.before_result(contact):
                row.recover_s, row.recover_by = contact - end.t_s, "back in contact"
            if moved is not None:
                row.detail["moved_again_s"] = round(moved["t_s"] - end.t_s, 3)
    elif name in ("restart-robot", "late-join"):
        f = next((f for f in faults if f.fault in ("restart", "join")), None)
        if f is not None:
            moved = obs.after("move", f.t_s, robot=f.detail["robot"])
            back = obs.after("alive", f.t_s, robot=f.detail["robot"])
            if moved is not None and obs.before_result(moved["t_s"]):
                row.recover_s, row.recover_by = moved["t_s"] - f.t_s, "first move"
            elif back is not None and obs.before_result(back["t_s"]):
                row.recover_s, row.recover_by = back["t_s"] - f.t_s, "token back (no move)"
    elif name in ("restart-world", "restart-router"):
        f = next((f for f in faults if f.fault == "started"), None)
        if f is not None:
            moved = obs.after("move", f.t_s)
            if moved is not None:
                row.recover_s, row.recover_by = moved["t_s"] - first.t_s, "first move after restart"
    elif name == "restart-monitor":
        f = next((f for f in faults if f.fault == "started"), None)
        if f is not None:
            back = obs.after("alive", f.t_s, robot=WORLD_ID)
            if back is not None:
                row.recover_s, row.recover_by = back["t_s"] - first.t_s, "monitor token back"
            up_again = back["t_s"] if back is not None else float("inf")
            down = [
                r for r in obs.records if r["what"] == "move" and first.t_s <= r["t_s"] <= up_again
            ]
            row.detail["moves_while_monitor_down"] = len(down)
            row.detail["monitor_down_s"] = round(up_again - first.t_s, 3) if back else None
            row.detail["work_left_at_restart"] = obs.after("move", first.t_s) is not None
    elif name == "duplicate-id":
        spawned = next((f for f in faults if f.fault == "duplicate"), None)
        f = next((f for f in faults if f.fault == "duplicate_exit"), None)
        if f is not None and spawned is not None:
            row.detect_s, row.detect_by = f.t_s - spawned.t_s, "duplicate exited"
        if spawned is not None:
            robot = spawned.detail["robot"]
            first_alive = next(
                (r for r in obs.records if r["what"] == "alive" and r["robot"] == robot), None
            )
            zid = first_alive["zid"] if first_alive else None
            gone = next(
                (
                    r
                    for r in obs.records
                    if r["what"] == "lost"
                    and r["robot"] == robot
                    and r["zid"] == zid
                    and r["t_s"] >= spawned.t_s
                ),
                None,
            )
            dup = next(
                (
                    r
                    for r in obs.records
                    if r["what"] == "alive"
                    and r["robot"] == robot
                    and r["zid"] != zid
                    and r["t_s"] >= spawned.t_s
                ),
                None,
            )
            run.facts["original_exited_at_s"] = gone["t_s"] if gone else None
            run.facts["duplicate_seen_at_s"] = dup["t_s"] if dup else None


def _read_chaos_stats(paths: dict[int, Path]) -> dict[str, int] | None:
    totals: dict[str, int] = {}
    found = False
    for path in paths.values():
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        found = True
        for key, value in (doc.get("stats", {}).get("total") or {}).items():
            totals[key] = totals.get(key, 0) + int(value)
    return totals if found else None


def _fill_row(
    row: Row,
    run: FaultRun,
    report: CheckReport | None,
    result: dict,
    baseline: dict[str, Any] | None,
    plan: RunPlan,
) -> None:
    row.verdict = result.get("verdict")
    row.coverage = result.get("coverage")
    row.makespan = result.get("makespan")
    row.refusals = result.get("collisions")
    if run.scenario.name == "baseline" and row.makespan:
        row.makespan_ratio = 1.0
    elif baseline and baseline.get("makespan") and row.makespan is not None:
        row.makespan_ratio = round(row.makespan / baseline["makespan"], 3)
    if report is not None:
        row.checker_ok = report.ok
        row.collisions = report.count("collision") + report.count("swap")
        row.ungranted = report.count("ungranted")
        row.double_goals = report.count("double_goal")
        row.checker_violations = [f"{v.invariant}: {v.detail}" for v in report.violations[:5]]
        row.detail["checker_notes"] = report.notes[:5]
    stats = _read_chaos_stats(plan.chaos_stats)
    name = run.scenario.name
    if stats is not None:
        row.injector_dropped = stats.get("dropped", 0)
        parts = [f"dropped {stats.get('dropped', 0)}"]
        for key in ("duplicated", "reordered", "delayed"):
            if stats.get(key):
                parts.append(f"{key} {stats[key]}")
        row.injector = ", ".join(parts)
        row.detail["chaos"] = stats
    elif plan.chaos_stats:
        row.injector = "n/a (no chaos stats written)"
    elif name == "garbage-fuzz":
        sent = run.facts.get("garbage") or {}
        row.injector = f"garbage {sum(sent.values())}"
        row.detail["garbage"] = sent
        row.detail["monitor_dropped"] = result.get("dropped")
    elif name == "partition-robot" and run.proxy is not None:
        row.injector = f"proxy held {run.proxy.stats.get('accepted', 0)} conn"
        row.detail["proxy"] = dict(run.proxy.stats)
    row.faults = [
        {"t_s": f.t_s, "fault": f.fault, "target": f.target, **f.detail} for f in run.faults
    ]


# --- running -----------------------------------------------------------------------------------


@dataclass(slots=True)
class Settings:
    map_name: str
    robots: int
    placement: str
    seeds: int
    out: Path
    timeout_s: float
    mode: str = "lockstep"
    quiet: bool = False


def _fault_rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng((seed, zlib.crc32(name.encode())))


async def run_one(
    scenario: FaultScenario,
    seed: int,
    settings: Settings,
    baseline: dict[str, Any] | None,
    *,
    progress: Any = None,
) -> tuple[Row, dict[str, Any]]:
    """One run of `scenario` with `seed`; the row and what a baseline needs (clock, makespan)."""
    out_dir = settings.out / scenario.name / f"seed{seed}"
    if out_dir.exists():
        for path in sorted(out_dir.rglob("*"), reverse=True):
            if path.is_file() or path.is_symlink():
                path.unlink()
            elif path.is_dir():
                path.rmdir()
    out_dir.mkdir(parents=True, exist_ok=True)
    row = Row(scenario=scenario.name, seed=seed, out_dir=str(out_dir))
    n = settings.robots - (1 if scenario.one_fewer_robot else 0)
    if n < 1:
        row.error = "needs at least 2 robots"
        return row, {}
    team_scenario = build_scenario(
        settings.map_name, robots=n, placement=settings.placement, seed=seed
    )
    robots = list(range(1, n + 1))
    router_port = free_tcp_port()
    listen = f"tcp/127.0.0.1:{router_port}"
    plan = RunPlan(seed=seed, robots=robots, out_dir=out_dir)
    proxy: FaultProxy | None = None
    if scenario.prepare is _through_proxy:
        proxy = await FaultProxy(0, "127.0.0.1", router_port).start()
        plan.proxy = proxy
    config = TeamConfig(
        scenario=team_scenario,
        out_dir=out_dir,
        mode=settings.mode,
        listen=listen,
        timeout_s=settings.timeout_s,
        log_level="INFO",
    )
    if scenario.prepare is not None:
        scenario.prepare(config, plan)
    t0 = time.monotonic()
    team = Team(config)
    observer = Observer(team.keys, t0)
    active = (baseline or {}).get("active_s") or DEFAULT_ACTIVE_S
    rng = _fault_rng(seed, scenario.name)
    run = FaultRun(
        scenario=scenario,
        seed=seed,
        rng=rng,
        team=team,
        observer=observer,
        robots=robots,
        window_s=(0.0, 0.0),
        out_dir=out_dir,
        proxy=proxy,
    )
    if scenario.one_fewer_robot:
        full = build_scenario(
            settings.map_name, robots=settings.robots, placement=settings.placement, seed=seed
        )
        run.facts["late_start"] = full.starts[-1]
    if proxy is not None:
        run.facts["partitioned"] = plan.partitioned
    inject: asyncio.Task[None] | None = None
    result: dict[str, Any] = {}
    try:
        # The router first, then our observer, then the rest: so that the observer's
        # liveliness watcher is there before any robot declares its token.
        await team.start(order=["router"])
        await observer.open(team.listen)
        for role in ("world", "monitor", "robot"):
            for info in team.planned():
                if info.role == role:
                    team.spawn(info)
        # the fault window counts from the first tick of this run
        deadline = time.monotonic() + 60.0
        while observer.first_tick_s is None and time.monotonic() < deadline:
            if team.monitor.returncode() is not None:
                break
            await asyncio.sleep(0.02)
        start_s = observer.first_tick_s if observer.first_tick_s is not None else observer.now()
        lo, hi = scenario.window
        run.window_s = (start_s + lo * active, start_s + hi * active)
        row.fault_window_s = [round(lo * active, 3), round(hi * active, 3)]
        inject = asyncio.create_task(scenario.inject(run))
        limit = time.monotonic() + settings.timeout_s + 20.0
        free_cells = team_scenario.grid_map.free_cells
        while time.monotonic() < limit:
            if team.monitor.returncode() is not None and not run.busy_monitor:
                break
            if inject.done() and inject.exception() is not None:
                break
            if progress is not None:
                progress.update(
                    int(team.coverage * free_cells),
                    t=f"{observer.now():.0f}s",
                    tick=observer.last_tick,
                )
            await asyncio.sleep(0.05)
        run.facts["verdict_at_s"] = observer.now()
        monitor = team.monitor
        if monitor.returncode() is None:
            row.error = f"no verdict within {settings.timeout_s + 20:.0f} s (hang)"
        row.exit_code = monitor.returncode()
        run.stop.set()
        if inject is not None:
            try:
                await asyncio.wait_for(inject, PAUSE_LONG_S + 10)
            except TimeoutError:
                inject.cancel()
            except Exception as exc:  # an injector bug: the row says so
                row.error = row.error or f"injector failed: {type(exc).__name__}: {exc}"
                log.exception("injector of %s failed", scenario.name)
    except (ScenarioError, OSError, RuntimeError) as exc:
        row.error = row.error or f"{type(exc).__name__}: {exc}"
    finally:
        run.stop.set()
        if inject is not None and not inject.done():
            inject.cancel()
            with contextlib.suppress(BaseException):
                await inject
        await observer.close()
        await team.close()
        if proxy is not None:
            await proxy.stop()
    row.wall_s = round(time.monotonic() - t0, 3)
    first_tick = observer.first_tick_s
    if first_tick is not None and "verdict_at_s" in run.facts:
        row.clock_s = round(run.facts["verdict_at_s"] - first_tick, 3)
    observer.write(out_dir / "timeline.jsonl")
    with (out_dir / "faults.jsonl").open("w") as fh:
        for f in run.faults:
            fh.write(
                json.dumps({"t_s": f.t_s, "fault": f.fault, "target": f.target, **f.detail}) + "\n"
            )
    result_path = out_dir / "result.json"
    if result_path.exists():
        with contextlib.suppress(OSError, json.JSONDecodeError):
            result = json.loads(result_path.read_text())
    run.facts["result"] = result
    report: CheckReport | None = None
    try:
        report = check_run(out_dir)
    except CheckerError as err:
        row.checker_violations = [f"unreadable: {err}"]
    _fill_row(row, run, report, result, baseline, plan)
    if first_tick is not None and row.makespan:
        seen = [t for tick, t in observer.tick_seen.items() if tick <= row.makespan]
        if seen:
            row.active_s = round(max(seen) - first_tick, 3)
        row.fault_times_s = [round(f.t_s - first_tick, 3) for f in run.faults]
    _measure(row, run)
    preconditions, checks = scenario.judge(row, run)
    if row.error:
        checks.append((f"no error ({row.error})", False))
    row.checks = [{"check": text, "ok": ok, "precondition": True} for text, ok in preconditions]
    row.checks += [{"check": text, "ok": ok} for text, ok in checks]
    row.unmet = [text for text, ok in preconditions if not ok]
    row.failed = [text for text, ok in checks if not ok]
    row.passed = not row.failed and not row.unmet
    basic = {text for text, _ in _team_completes(row, run)}
    if row.passed:
        row.outcome = "pass"
    elif row.unmet and not row.error and not (set(row.failed) & basic):
        row.outcome = "inconclusive"  # the fault could not be tested, and nothing basic broke
    else:
        row.outcome = "FAIL"
    if report is not None:
        (out_dir / "check.json").write_text(json.dumps(report.as_dict(), indent=1) + "\n")
    return row, {"active_s": row.active_s, "makespan": row.makespan}


def _selected(names: list[str]) -> list[FaultScenario]:
    wanted: list[str] = []
    for item in names:
        for name in (part.strip() for part in item.split(",")):
            if not name:
                continue
            if name == "all":
                wanted.extend(SCENARIOS)
            elif name in SCENARIOS:
                wanted.append(name)
            else:
                raise FaultsError(
                    f"unknown scenario {name!r}; expected all or one of {', '.join(SCENARIOS)}"
                )
    if not wanted:
        raise FaultsError("no scenario given")
    seen: list[str] = []
    for name in wanted:
        if name not in seen:
            seen.append(name)
    return [SCENARIOS[name] for name in seen]


async def run_faults(scenarios: list[str], settings: Settings) -> list[Row]:
    """Every selected scenario for seeds 0..K-1 (each seed's baseline first); the rows."""
    from sim_world.progress import Progress

    selected = _selected(scenarios)
    if "baseline" not in [s.name for s in selected]:
        selected = [SCENARIOS["baseline"], *selected]  # the fault windows need it
    else:
        selected = [SCENARIOS["baseline"], *[s for s in selected if s.name != "baseline"]]
    rows: list[Row] = []
    total = len(selected) * settings.seeds
    free_cells = build_scenario(
        settings.map_name, robots=settings.robots, placement=settings.placement
    ).grid_map.free_cells
    done = 0
    for seed in range(settings.seeds):
        baseline: dict[str, Any] | None = None
        for scenario in selected:
            done += 1
            label = f"[{done}/{total}] {scenario.name} seed{seed}"
            with Progress(
                free_cells, label=label, enabled=False if settings.quiet else None
            ) as bar:
                row, measured = await run_one(scenario, seed, settings, baseline, progress=bar)
            if scenario.name == "baseline":
                baseline = measured if measured.get("active_s") else None
            rows.append(row)
            if not settings.quiet:
                print(
                    f"{label}: {row.outcome}  {_row_summary(row)}",
                    file=sys.stderr,
                    flush=True,
                )
    return rows


def _row_summary(row: Row) -> str:
    bits = [f"coverage {_fmt(row.coverage)}", f"exit {row.exit_code}"]
    if row.detect_s is not None:
        bits.append(f"detect {row.detect_s:.2f}s")
    if row.recover_s is not None:
        bits.append(f"recover {row.recover_s:.2f}s")
    if row.unmet:
        bits.append("not tested: " + "; ".join(row.unmet))
    if row.failed:
        bits.append("failed: " + "; ".join(row.failed))
    return ", ".join(bits)


# --- the report --------------------------------------------------------------------------------


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}g}" if abs(value) < 1000 else f"{value:.0f}"
    return str(value)


def _seconds(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def summarise(rows: list[Row]) -> dict[str, Any]:
    """Outcomes, and detection and recovery times (p50 and max), per scenario over seeds."""
    out: dict[str, Any] = {}
    for name in dict.fromkeys(r.scenario for r in rows):
        mine = [r for r in rows if r.scenario == name]
        entry: dict[str, Any] = {
            "runs": len(mine),
            "passed": sum(r.outcome == "pass" for r in mine),
            "failed": sum(r.outcome == "FAIL" for r in mine),
            "inconclusive": sum(r.outcome == "inconclusive" for r in mine),
        }
        for what in ("detect_s", "recover_s"):
            values = [getattr(r, what) for r in mine if getattr(r, what) is not None]
            if values:
                entry[what] = {
                    "p50": round(statistics.median(values), 3),
                    "max": round(max(values), 3),
                }
        out[name] = entry
    return out


_OUTCOME_MD = {"pass": "pass", "FAIL": "**FAIL**", "inconclusive": "*not tested*"}


def format_report_md(rows: list[Row], settings: Settings, command: str) -> str:
    counts = {k: sum(r.outcome == k for r in rows) for k in ("pass", "FAIL", "inconclusive")}
    lines = [
        "# sweepteam faults",
        "",
        f"`{command}`",
        "",
        f"Map {settings.map_name}, {settings.robots} robots ({settings.placement}), "
        f"{settings.mode} mode, seeds 0..{settings.seeds - 1}: {counts['pass']} passed, "
        f"{counts['FAIL']} failed, {counts['inconclusive']} not tested (the fault could not "
        "happen before the run was over).",
        "",
        "Each fault falls in its scenario's window (below) of the seed's baseline makespan, in "
        "wall time from the first tick, drawn from the seed. *detect*: fault -> its token lost or "
        "the world leaving it out of a tick (`by` says which when there is no recovery); "
        "*recover*: the scenario's sign of recovery (`by`). *collisions* (bodies in one cell, "
        "swaps) and *double goals* come from the offline checker (`sweepteam check`), "
        "*refusals* from the world; *makespan x* is relative to the seed's baseline.",
        "",
        "| scenario | seed | outcome | exit | verdict | coverage | makespan x | collisions "
        "| refusals | double goals | detect s | recover s | by | injector |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        by = r.recover_by or r.detect_by or "-"
        lines.append(
            f"| {r.scenario} | {r.seed} | {_OUTCOME_MD[r.outcome]} | {_fmt(r.exit_code)} "
            f"| {r.verdict or '-'} | {_fmt(r.coverage, 4)} | {_fmt(r.makespan_ratio)} "
            f"| {_fmt(r.collisions)} | {_fmt(r.refusals)} | {_fmt(r.double_goals)} "
            f"| {_seconds(r.detect_s)} | {_seconds(r.recover_s)} | {by} | {r.injector} |"
        )
    summary = summarise(rows)
    lines += [
        "",
        "## Detection and recovery (p50 / max over seeds, seconds)",
        "",
        "| scenario | runs | pass | fail | not tested | detect p50 | detect max | recover p50 "
        "| recover max |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, e in summary.items():
        d, rc = e.get("detect_s", {}), e.get("recover_s", {})
        lines.append(
            f"| {name} | {e['runs']} | {e['passed']} | {e['failed']} | {e['inconclusive']} "
            f"| {_seconds(d.get('p50'))} | {_seconds(d.get('max'))} "
            f"| {_seconds(rc.get('p50'))} | {_seconds(rc.get('max'))} |"
        )
    bad = [r for r in rows if r.outcome != "pass"]
    if bad:
        lines += ["", "## Failures and untested runs", ""]
        for r in bad:
            why = [*(f"not tested: {u}" for u in r.unmet), *r.failed]
            lines.append(f"- **{r.scenario} seed{r.seed}** ({r.outcome}): " + "; ".join(why))
            for v in r.checker_violations[:3]:
                lines.append(f"  - checker: {v}")
            lines.append(f"  - files: `{r.out_dir}`")
    lines += ["", "## Scenarios and their pass criteria", ""]
    for name in dict.fromkeys(r.scenario for r in rows):
        sc = SCENARIOS[name]
        lo, hi = sc.window
        when = "" if sc.inject is _no_fault else f" At {lo:.0%}-{hi:.0%} of the makespan."
        lines.append(f"- **{sc.name}**: {sc.what}.{when} Pass: {sc.criterion}.")
    return "\n".join(lines) + "\n"


def run_faults_command(
    *,
    scenarios: list[str],
    map_name: str,
    robots: int,
    placement: str,
    seeds: int,
    out: Path,
    timeout_s: float,
    mode: str = "lockstep",
    quiet: bool = False,
) -> int:
    """`sweepteam faults`: run, write report.md and report.json, print the table; exit code 0
    when every row passed, 1 otherwise (a failure or an untested fault), 2 on bad input."""
    if seeds < 1:
        raise FaultsError(f"--seeds must be at least 1, got {seeds}")
    if robots < 1:
        raise FaultsError(f"--robots must be at least 1, got {robots}")
    if not timeout_s > 0:
        raise FaultsError(f"--timeout must be positive, got {timeout_s}")
    selected = _selected(scenarios)
    try:
        build_scenario(map_name, robots=robots, placement=placement)
    except ScenarioError as err:
        raise FaultsError(str(err)) from None
    if robots < 2 and any(s.name in ("kill-all-but-one", "late-join") for s in selected):
        raise FaultsError("kill-all-but-one and late-join need --robots 2 or more")
    settings = Settings(
        map_name=map_name,
        robots=robots,
        placement=placement,
        seeds=seeds,
        out=out,
        timeout_s=timeout_s,
        mode=mode,
        quiet=quiet,
    )
    out.mkdir(parents=True, exist_ok=True)
    command = "sweepteam faults " + " ".join(
        [
            f"--scenario {','.join(s.name for s in selected)}",
            f"--map {map_name}",
            f"--robots {robots}",
            f"--seeds {seeds}",
            f"--out {out}",
            f"--timeout {timeout_s:g}",
        ]
        + ([f"--mode {mode}"] if mode != "lockstep" else [])
    )
    # What the processes of this experiment log (drop counters, warnings) goes to a file, not
    # over the progress lines.
    handler = logging.FileHandler(out / "faults.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    old_level = root.level
    root.setLevel(logging.INFO)
    try:
        rows = asyncio.run(run_faults([s.name for s in selected], settings))
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        handler.close()
    text = format_report_md(rows, settings, command)
    (out / "report.md").write_text(text)
    doc = {
        "command": command,
        "map": map_name,
        "robots": robots,
        "placement": placement,
        "mode": mode,
        "seeds": seeds,
        "scenarios": {
            s.name: {"what": s.what, "criterion": s.criterion, "window": list(s.window)}
            for s in SCENARIOS.values()
            if s.name in {r.scenario for r in rows}
        },
        "rows": [r.as_dict() for r in rows],
        "summary": summarise(rows),
    }
    (out / "report.json").write_text(json.dumps(doc, indent=1, default=str) + "\n")
    if not quiet:
        print(text)
    counts = {k: sum(r.outcome == k for r in rows) for k in ("pass", "FAIL", "inconclusive")}
    print(
        f"report: {out / 'report.md'} ({counts['pass']} passed, {counts['FAIL']} failed, "
        f"{counts['inconclusive']} not tested, of {len(rows)})"
    )
    return 0 if all(r.passed for r in rows) else 1
