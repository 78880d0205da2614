"""How a run is judged: each scenario's judge returns its preconditions (what must have
happened for the run to test the fault) and its checks (the scenario's pass criterion, exactly).
"""

from __future__ import annotations

import json

from deploy.faults.model import Checks, Fault, FaultRun, Row
from deploy.faults.timing import (
    DUPLICATE_EXIT_S,
    HANG_BOUND_S,
    JOIN_END_BOUND_S,
    LOST_BOUND_S,
    PRESUMED_DEAD_S,
    PROCESS_START_S,
)
from deploy.launcher import ProcessInfo

__all__ = [
    "judge_baseline",
    "judge_crash_before_join",
    "judge_crash_monitor_unsupervised",
    "judge_crash_role",
    "judge_crash_world_unsupervised",
    "judge_duplicate",
    "judge_garbage",
    "judge_kill",
    "judge_kill_all",
    "judge_late_join",
    "judge_partition",
    "judge_partition_host",
    "judge_pause_long",
    "judge_pause_short",
    "judge_restart_robot",
    "judge_restart_role",
    "team_completes",
]


def team_completes(row: Row, _run: FaultRun) -> Checks:
    """What every run that should end in 'finished' must show (the scenarios' _COMPLETES)."""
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


def judge_baseline(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    return [], team_completes(row, run)


def judge_kill(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    killed = [f.detail["robot"] for f in _faults(run, "kill")]
    expected = len(run.robots) - 1 if run.scenario.name == "kill-all-but-one" else 1
    return _injected(run, "kill", count=expected), [
        *team_completes(row, run),
        (
            "the killed robots are reported dead",
            bool(killed) and all(_alive_at_end(run, r) is False for r in killed),
        ),
    ]


def judge_kill_all(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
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


def judge_pause_short(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    stop = next(iter(_faults(run, "stop")), None)
    robot = stop.detail["robot"] if stop else None
    obs = run.observer
    lost_rec = obs.after("lost", stop.t_s, robot=robot) if stop is not None else None
    lost = lost_rec is not None and obs.before_result(lost_rec["t_s"])
    left_out = stop is not None and obs.before_result(obs.first_tick_without(robot, stop.t_s))
    return _injected(run, "stop", "cont"), [
        *team_completes(row, run),
        (
            "nothing reassigned: the paused robot never lost its token or a tick",
            not lost and not left_out,
        ),
    ]


def judge_pause_long(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    robot = next((f.detail["robot"] for f in _faults(run, "stop")), None)
    return _injected(run, "stop", "cont"), [
        *team_completes(row, run),
        ("the zombie rejoined with a new incarnation", row.recover_by == "new incarnation"),
        ("the zombie is alive at the end", _alive_at_end(run, robot) is True),
    ]


def judge_restart_robot(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    robot = next((f.detail["robot"] for f in _faults(run, "restart")), None)
    return [*_injected(run, "kill", "restart"), *_token_back(run, "restart")], [
        *team_completes(row, run),
        ("the restarted robot is alive at the end", _alive_at_end(run, robot) is True),
    ]


def judge_late_join(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    robot = run.facts.get("late_robot")
    return [*_injected(run, "join"), *_token_back(run, "join")], [
        *team_completes(row, run),
        ("the late joiner is alive at the end", _alive_at_end(run, robot) is True),
    ]


def judge_duplicate(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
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
        *team_completes(row, run),
        (f"the duplicate exits with code 2 within {DUPLICATE_EXIT_S:.0f} s", code == 2),
        (
            "with a one-line error naming the id",
            any(str(robot) in line for line in errors) and "Traceback" not in text,
        ),
        ("the original robot is alive at the end", _alive_at_end(run, robot) is True),
    ]


def _back_after_restart(row: Row, role: str) -> Checks:
    """A restarted monitor's token is back and robots kept moving meanwhile; robots move again
    after any other role's restart."""
    if role != "monitor":
        return [(f"robots moved again after the {role} restart", row.recover_s is not None)]
    moving = row.detail.get("moves_while_monitor_down")
    work_left = row.detail.get("work_left_at_restart", True)
    return [
        ("the new monitor came up (its token is back)", row.recover_s is not None),
        ("robots kept moving while the monitor was down", bool(moving) or not work_left),
    ]


def judge_restart_role(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    role = next((f.target for f in _faults(run, "restart")), "")
    checks = [*team_completes(row, run), *_back_after_restart(row, role)]
    return _injected(run, "restart", "started"), checks


def judge_partition(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    robot = run.facts.get("partitioned")
    return _injected(run, "blackhole", "heal"), [
        *team_completes(row, run),
        ("the cut-off robot is back after the heal", row.recover_s is not None),
        ("the cut-off robot is alive at the end", _alive_at_end(run, robot) is True),
    ]


def judge_partition_host(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    robots = run.facts.get("partitioned_robots") or []
    cut = next(iter(_faults(run, "partition")), None)
    heal = next(iter(_faults(run, "heal")), None)
    obs = run.observer
    others_moved = (
        cut is not None
        and heal is not None
        and any(
            r["what"] == "move" and cut.t_s <= r["t_s"] <= heal.t_s and r["robot"] not in robots
            for r in obs.records
        )
    )
    work_after_heal = heal is not None and obs.before_result(heal.t_s + 0.5)
    per_robot = row.detail.get("recover_by_robot") or {}
    return [
        *_injected(run, "partition", "heal"),
        ("the team still had work when the host came back", work_after_heal),
    ], [
        *team_completes(row, run),
        ("the rest went on without the cut-off robots", others_moved),
        (
            f"the cut-off robots were left out within 2 x the {PRESUMED_DEAD_S:g} s deadline",
            row.detect_s is not None and row.detect_s <= 2 * PRESUMED_DEAD_S,
        ),
        (
            "every cut-off robot rejoined with a new incarnation",
            bool(robots) and all(per_robot.get(str(r)) == "new incarnation" for r in robots),
        ),
        (
            "every cut-off robot is alive at the end",
            bool(robots) and all(_alive_at_end(run, r) is True for r in robots),
        ),
    ]


def judge_garbage(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    dropped = (run.facts.get("result") or {}).get("dropped") or {}
    sent = sum((run.facts.get("garbage") or {}).values())
    return [("garbage was published before the verdict", sent > 0)], [
        *team_completes(row, run),
        ("the monitor counted the garbage it dropped", sum(dropped.values()) > 0),
    ]


def judge_crash_before_join(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    killed = sorted(f.detail["robot"] for f in _faults(run, "kill"))
    obs = run.observer
    never_joined = bool(killed) and all(
        obs.after("alive", 0.0, robot=r) is None and not obs.pose_times.get(r) for r in killed
    )
    result = run.facts.get("result") or {}
    after = row.detail.get("verdict_after_s")
    return [
        *_injected(run, "kill"),
        ("the killed robots never joined (no token, no pose seen)", never_joined),
    ], [
        *team_completes(row, run),
        (
            "result.json lists the killed robots, and only them, as absent",
            result.get("absent") == killed,
        ),
        (
            f"no wait: the verdict within {JOIN_END_BOUND_S:.0f} s of the later of the last move "
            "and the join timeout",
            after is not None and after <= JOIN_END_BOUND_S,
        ),
    ]


def _restarts(run: FaultRun) -> list[str]:
    try:
        doc = json.loads((run.out_dir / "processes.json").read_text())
    except (OSError, json.JSONDecodeError):
        return []
    return [r["role"] for r in doc.get("restarts", [])]


def judge_crash_role(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    """A world or monitor killed under `--restart on-failure`: the supervisor brings it back."""
    role = next((f.target for f in _faults(run, "kill")), "")
    checks = [
        *team_completes(row, run),
        (f"the supervisor restarted the {role}, once", _restarts(run) == [role]),
        *_back_after_restart(row, role),
    ]
    return _injected(run, "kill", "started"), checks


def judge_crash_world_unsupervised(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    """Nothing moves a robot without the world: the team holds, safe, until the monitor's
    --timeout gives its verdict on what the world's log showed."""
    counts = row.detail.get("checker_counts") or {}
    result = run.facts.get("result") or {}
    return _injected(run, "kill"), [
        ("exit code 1 (coverage incomplete)", row.exit_code == 1),
        ("result.json with the monitor's verdict 'timeout'", row.verdict == "timeout"),
        (
            "coverage below 1.0, as the world's log showed it (checker: result.json = the world's)",
            row.coverage is not None and row.coverage < 1.0 and counts.get("authority") == 0,
        ),
        ("no world refusal", row.refusals == 0),
        (
            "checker: no collision, swap, ungranted move or goal held twice",
            row.collisions == 0 and row.ungranted == 0 and row.double_goals == 0,
        ),
        (
            "every robot still alive and waiting at the end (none presumed dead)",
            bool(result.get("robots"))
            and all(r.get("status") == "working" for r in result["robots"]),
        ),
    ]


def judge_crash_monitor_unsupervised(row: Row, run: FaultRun) -> tuple[Checks, Checks]:
    """Nobody judges the run once the monitor is gone: the launcher ends it at once and writes a
    result.json that claims no more than the world's moves showed."""
    result = run.facts.get("result") or {}
    after = row.detail.get("verdict_after_kill_s")
    starts = {tuple(r["start"]) for r in result.get("robots", []) if r.get("start")}
    entered = starts | {tuple(rec["dst"]) for rec in run.observer.records if rec["what"] == "move"}
    covered = result.get("covered_cells")
    return _injected(run, "kill"), [
        (
            "result.json by the launcher, verdict 'monitor-lost'",
            row.verdict == "monitor-lost" and result.get("written_by") == "launcher",
        ),
        ("a failing exit code (the monitor's: killed)", row.exit_code not in (0, None)),
        (
            f"the run ends within {LOST_BOUND_S:.0f} s of the kill (no wait for --timeout)",
            after is not None and after <= LOST_BOUND_S,
        ),
        (
            "its coverage is no more than the cells the world's moves entered",
            isinstance(covered, int) and covered <= len(entered),
        ),
        ("no world refusal up to the kill", run.observer.refusals == 0),
    ]
