"""Measuring a run: its row's figures from the timeline, the faults, the result and the checker.

- *detect*: fault time -> the first sign that the team noticed: the robot's liveliness token
  gone (what the monitor logs as ``lost``) or the world leaving it out of a tick;
- *recover*: the scenario's sign of recovery, from the fault (kill, restart, join) or from its
  end (SIGCONT, heal): the dead robot's goal claimed by another robot (else the first move of a
  survivor once the ticks go on without it), a paused or cut-off robot back with a new
  incarnation (else its first pose), a restarted robot's or a late joiner's first move, the
  first move after a restarted world or router, the restarted monitor's token.

Crashes the team is not meant to recover from get figures of how the run ended instead: for
crash-before-join, how long after the later of the last move and the join timeout the verdict
came; for an unsupervised world or monitor, how long after the kill, and the moves since.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from bus.schemas import WORLD_ID
from deploy.checker import INVARIANTS, CheckReport
from deploy.faults.model import FaultRun, Row, RunPlan

__all__ = ["fill_row", "measure_times"]


def measure_times(row: Row, run: FaultRun) -> None:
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
    elif name == "partition-host":
        _measure_partition_host(row, run)
    elif name in ("restart-robot", "late-join"):
        f = next((f for f in faults if f.fault in ("restart", "join")), None)
        if f is not None:
            moved = obs.after("move", f.t_s, robot=f.detail["robot"])
            back = obs.after("alive", f.t_s, robot=f.detail["robot"])
            if moved is not None and obs.before_result(moved["t_s"]):
                row.recover_s, row.recover_by = moved["t_s"] - f.t_s, "first move"
            elif back is not None and obs.before_result(back["t_s"]):
                row.recover_s, row.recover_by = back["t_s"] - f.t_s, "token back (no move)"
    elif name in ("restart-world", "restart-router", "crash-world"):
        f = next((f for f in faults if f.fault == "started"), None)
        if f is not None:
            moved = obs.after("move", f.t_s)
            if moved is not None:
                row.recover_s, row.recover_by = moved["t_s"] - first.t_s, "first move after restart"
    elif name in ("restart-monitor", "crash-monitor"):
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
    elif name == "crash-before-join":
        _measure_join_end(row, run)
    elif name in ("crash-world-unsupervised", "crash-monitor-unsupervised"):
        verdict_at = run.facts.get("verdict_at_s")
        if verdict_at is not None:
            row.detail["verdict_after_kill_s"] = round(verdict_at - first.t_s, 3)
        row.detail["moves_after_kill"] = sum(
            1 for r in obs.records if r["what"] == "move" and r["t_s"] > first.t_s
        )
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


def _measure_partition_host(row: Row, run: FaultRun) -> None:
    """Per cut-off robot: detect = partition -> left out of a tick (or its token lost);
    recover = heal -> its new incarnation (or its first pose); the row has the slowest."""
    obs = run.observer
    cut = next((f for f in run.faults if f.fault == "partition"), None)
    heal = next((f for f in run.faults if f.fault == "heal"), None)
    if cut is None:
        return
    detects, recovers, how = {}, {}, {}
    for robot in cut.detail["robots"]:
        excluded = obs.first_tick_without(robot, cut.t_s)
        lost = obs.after("lost", cut.t_s, robot=robot)
        candidates = [(excluded, "left out of a tick")] if obs.before_result(excluded) else []
        if lost is not None and obs.before_result(lost["t_s"]):
            candidates.append((lost["t_s"], "token lost"))
        if candidates:
            t, by = min(candidates)
            detects[str(robot)] = (round(t - cut.t_s, 3), by)
        if heal is None:
            continue
        old = cut.detail["incs"].get(str(robot))
        back = obs.after("incarnation", heal.t_s, robot=robot)
        contact = obs.pose_after(robot, heal.t_s)
        if back is not None and old is not None and back["inc"] > old:
            recovers[str(robot)] = round(back["t_s"] - heal.t_s, 3)
            how[str(robot)] = "new incarnation"
        elif contact is not None and obs.before_result(contact):
            recovers[str(robot)] = round(contact - heal.t_s, 3)
            how[str(robot)] = "back in contact"
    if detects:
        row.detect_s, row.detect_by = max(detects.values())
    if recovers:
        slowest = max(recovers, key=recovers.__getitem__)
        row.recover_s, row.recover_by = recovers[slowest], how[slowest]
    row.detail.update(
        detect_by_robot={r: d for r, (d, _) in detects.items()},
        recover_s_by_robot=recovers,
        recover_by_robot=how,
        partitioned_host=cut.detail["host"],
    )
    row.injector = f"host{cut.detail['host']} cut {cut.detail['seconds']:g} s"


def _measure_join_end(row: Row, run: FaultRun) -> None:
    """When the run could end: the last move, and the join timeout counted from the monitor's
    token (it watches, and robots may join, from then); the verdict's delay after the later."""
    obs = run.observer
    moves = [r["t_s"] for r in obs.records if r["what"] == "move"]
    watching = obs.after("alive", 0.0, robot=WORLD_ID)
    verdict_at = run.facts.get("verdict_at_s")
    if not moves or watching is None or verdict_at is None:
        return
    join_close = watching["t_s"] + run.team.config.join_timeout_s
    row.detail["last_move_s"] = round(max(moves), 3)
    row.detail["join_close_s"] = round(join_close, 3)
    row.detail["verdict_after_s"] = round(verdict_at - max(max(moves), join_close), 3)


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


def fill_row(
    row: Row,
    run: FaultRun,
    report: CheckReport | None,
    result: dict,
    baseline: dict[str, Any] | None,
    plan: RunPlan,
) -> None:
    """The row's figures from result.json, the checker's report and what the injector did."""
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
        row.detail["checker_counts"] = {name: report.count(name) for name in INVARIANTS}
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
    row.faults = [f.as_dict() for f in run.faults]
