"""The faults, as real as they get: signals to the processes' pids (SIGKILL, SIGSTOP/SIGCONT),
restarts of the world, monitor and router processes (by the experiment, or by the launcher's
supervisor), a TCP proxy between one robot and the
router (`deploy.fault_proxy`), seeded message chaos inside the robots' transports
(``sweepteam robot --chaos``, `bus.chaos`), and garbage published onto the team's keys from the
experiment's own Zenoh session.

An injector waits for its fault time (drawn from the run's seed in the scenario's window), does
its fault and notes it (``faults.jsonl``); it stops early once the run is over.
"""

from __future__ import annotations

import asyncio
import contextlib
import subprocess

import numpy as np

from bus.codec import MAX_PAYLOAD_BYTES, encode
from bus.schemas import Pose, Status
from deploy.faults.model import FaultRun, Prepare, RunPlan
from deploy.faults.timing import (
    DUPLICATE_EXIT_S,
    FAULT_WINDOW,
    GARBAGE_PERIOD_S,
    GARBAGE_WINDOW,
    PARTITION_HOST_S,
    PARTITION_S,
    PAUSE_LONG_S,
    PAUSE_SHORT_S,
    RESTART_DOWN_S,
)
from deploy.launcher import ProcessInfo
from deploy.scenario import ScenarioError
from deploy.supervisor import RestartPolicy
from deploy.team_config import TeamConfig

__all__ = [
    "chaos_for_all",
    "garbage_payloads",
    "inject_crash_before_join",
    "inject_crash_monitor",
    "inject_crash_world",
    "inject_duplicate_id",
    "inject_garbage",
    "inject_kill_all",
    "inject_kill_all_but_one",
    "inject_kill_one",
    "inject_late_join",
    "inject_partition",
    "inject_partition_host",
    "inject_pause_long",
    "inject_pause_short",
    "inject_restart_monitor",
    "inject_restart_robot",
    "inject_restart_router",
    "inject_restart_world",
    "no_fault",
    "supervised",
    "through_proxy",
]


async def no_fault(run: FaultRun) -> None:
    """No fault at run time (the baseline; chaos scenarios set theirs up in `prepare`)."""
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


async def inject_kill_one(run: FaultRun) -> None:
    await _kill(run, [run.pick_robot()])


async def inject_kill_all_but_one(run: FaultRun) -> None:
    survivor = run.pick_robot()
    run.facts["survivor"] = survivor
    await _kill(run, [r for r in run.robots if r != survivor])


async def inject_kill_all(run: FaultRun) -> None:
    await run.sleep_until(run.fault_time())
    for robot in run.robots:
        goal = run.observer.goal_at(robot, run.observer.now())
        pid = run.team.kill(robot)
        run.note("kill", f"robot {robot}", robot=robot, pid=pid, goal=list(goal) if goal else None)


async def inject_crash_before_join(run: FaultRun) -> None:
    """SIGKILL half the robots (at least one; chosen by the seed) the moment they are started:
    their processes never get as far as joining."""
    k = max(1, len(run.robots) // 2)
    for robot in sorted(int(r) for r in run.rng.choice(run.robots, size=k, replace=False)):
        pid = run.team.kill(robot)
        run.note("kill", f"robot {robot}", robot=robot, pid=pid, before_join=True)


async def _crash(run: FaultRun, role: str) -> None:
    """SIGKILL the world or the monitor; under supervision, note when the supervisor has
    started it again."""
    await run.sleep_until(run.fault_time())
    if run.stop.is_set():
        return
    pid = run.team.kill(role=role)
    run.note("kill", role, pid=pid)
    if run.team.config.restart.policy == "never":
        return
    while not run.stop.is_set():
        info = run.team.process(role)
        if info.pid != pid:
            run.note("started", role, pid=info.pid, by="supervisor")
            return
        await asyncio.sleep(0.05)


async def inject_crash_world(run: FaultRun) -> None:
    await _crash(run, "world")


async def inject_crash_monitor(run: FaultRun) -> None:
    await _crash(run, "monitor")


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


async def inject_pause_short(run: FaultRun) -> None:
    await _pause(run, PAUSE_SHORT_S)


async def inject_pause_long(run: FaultRun) -> None:
    await _pause(run, PAUSE_LONG_S)


async def inject_restart_robot(run: FaultRun) -> None:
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


async def inject_late_join(run: FaultRun) -> None:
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


async def inject_duplicate_id(run: FaultRun) -> None:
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


async def _restart_role(run: FaultRun, role: str) -> None:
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


async def inject_restart_world(run: FaultRun) -> None:
    await _restart_role(run, "world")


async def inject_restart_monitor(run: FaultRun) -> None:
    await _restart_role(run, "monitor")


async def inject_restart_router(run: FaultRun) -> None:
    await _restart_role(run, "router")


async def inject_partition(run: FaultRun) -> None:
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


async def inject_partition_host(run: FaultRun) -> None:
    """Cut off a host that runs robots only (chosen by the seed), heal it PARTITION_HOST_S
    later."""
    team, lab = run.team, run.lab
    placement = team.placement  # type: ignore[attr-defined]
    control = {placement.world, placement.monitor}
    hosts = [
        k
        for k in range(1, lab.hosts + 1)
        if k not in control and placement.robots_on(k, len(run.robots))
    ]
    if not hosts:
        raise ScenarioError("partition-host needs a host with robots and neither world nor monitor")
    host = hosts[int(run.rng.integers(len(hosts)))]
    robots = placement.robots_on(host, len(run.robots))
    run.facts["partitioned_host"], run.facts["partitioned_robots"] = host, robots
    await run.sleep_until(run.fault_time())
    if run.stop.is_set():
        return
    incs = {str(r): run.observer.incarnation.get(r) for r in robots}
    lab.partition(host)
    run.note(
        "partition", f"host{host}", host=host, robots=robots, seconds=PARTITION_HOST_S, incs=incs
    )
    await asyncio.sleep(PARTITION_HOST_S)  # not cut short: a cut host must be healed
    lab.heal(host)
    run.note("heal", f"host{host}", host=host, robots=robots)


async def inject_garbage(run: FaultRun) -> None:
    from bus.zenoh_transport import open_zenoh

    lo, hi = run.window_s
    span = hi - lo
    start = lo + (GARBAGE_WINDOW[0] - FAULT_WINDOW[0]) * span / (FAULT_WINDOW[1] - FAULT_WINDOW[0])
    end = lo + (GARBAGE_WINDOW[1] - FAULT_WINDOW[0]) * span / (FAULT_WINDOW[1] - FAULT_WINDOW[0])
    await run.sleep_until(start)
    if run.stop.is_set():
        return
    # with mtls: an insider's garbage (a robot's certificate; what is not its own is denied)
    insider = f"robot-{max(run.robots)}"
    settings = run.team.client_settings(insider) if run.security == "mtls" else None
    client = await open_zenoh(
        mode="client", connect=[run.team.listen], name="garbage", settings=settings
    )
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
            for key in (keys.world_move(robot), keys.world_sense(robot)):  # garbage queries too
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


# -- preparations: what a scenario changes before the team starts


def chaos_for_all(spec: str) -> Prepare:
    def prepare(config: TeamConfig, plan: RunPlan) -> None:
        for robot in plan.robots:
            stats = plan.out_dir / "logs" / f"chaos-robot{robot}.json"
            plan.chaos_stats[robot] = stats
            full = f"{spec},seed={plan.seed * 1000 + robot},stats={stats}"
            config.robot_args[robot] = [*config.robot_args.get(robot, []), "--chaos", full]

    return prepare


def supervised(config: TeamConfig, plan: RunPlan) -> None:
    """The launcher restarts a crashed world or monitor (`sweepteam run`'s default)."""
    config.restart = RestartPolicy("on-failure")


def through_proxy(config: TeamConfig, plan: RunPlan) -> None:
    assert plan.proxy is not None
    robot = plan.robots[int(np.random.default_rng((plan.seed, 99)).integers(len(plan.robots)))]
    config.robot_connect[robot] = plan.proxy.endpoint
    plan.partitioned = robot
