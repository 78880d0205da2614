"""Supervision of a team's world and monitor (`sweepteam run --restart on-failure`).

A world that exits non-zero or is killed while the run goes on, or a monitor that does so without
writing its result.json, is started again with the same flags: at most `retries` times per role,
after `backoff_s` doubling each time. Both recover their state after a restart (docs/faults.md).
A monitor's exit 1 after its result.json is a verdict (coverage incomplete), not a crash.

A monitor gone for good without a result.json (`--restart never`, or its restarts used up) still
leaves one: the launcher writes it (`lost_monitor_result`), with verdict `monitor-lost`.
"""

from __future__ import annotations

import asyncio
import sys
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from deploy.launcher import ProcessInfo, Team

RESTART_POLICIES = ("on-failure", "never")
MONITOR_LOST = "monitor-lost"  # the verdict of a run whose monitor died and stayed down
SUPERVISED_ROLES = ("world", "monitor")


@dataclass(frozen=True, slots=True)
class RestartPolicy:
    policy: str = "never"  # the library's default; `sweepteam run` defaults to on-failure
    retries: int = 3  # per role
    backoff_s: float = 0.5  # before the first restart; doubles after each

    def __post_init__(self) -> None:
        if self.policy not in RESTART_POLICIES:
            raise ValueError(f"--restart must be on-failure or never, not {self.policy!r}")


class Supervisor:
    """Watches a Team's world and monitor and restarts them when they crash."""

    def __init__(self, team: Team, policy: RestartPolicy, period_s: float = 0.1) -> None:
        self.team = team
        self.policy = policy
        self.period_s = period_s
        self.restarts: dict[str, int] = dict.fromkeys(SUPERVISED_ROLES, 0)
        self.history: list[dict] = []  # one row per restart, for processes.json
        self.closing = False

    def crashed(self, info: ProcessInfo) -> bool:
        code = info.returncode()
        if code is None or code == 0:
            return False
        if info.role == "monitor":  # its verdict is in result.json, whatever its exit code
            result = self.team.out_dir / "result.json"
            return not (result.exists() and result.stat().st_mtime >= info.started_at)
        return True

    def will_restart(self, info: ProcessInfo) -> bool:
        """Whether `info`, exited, is (about to be) started again."""
        return (
            self.policy.policy == "on-failure"
            and not self.closing
            and info.role in SUPERVISED_ROLES
            and self.restarts[info.role] < self.policy.retries
            and self.crashed(info)
            and (info.role == "monitor" or not self.team.over)
        )

    async def run(self) -> None:
        while not self.closing:
            for role in SUPERVISED_ROLES:
                try:
                    info = self.team.process(role)
                except KeyError:  # not started yet (a caller that starts the roles in turn)
                    continue
                if info.returncode() is not None and self.will_restart(info):
                    await self._restart(info)
            await asyncio.sleep(self.period_s)

    async def _restart(self, info: ProcessInfo) -> None:
        role, attempt = info.role, self.restarts[info.role] + 1
        delay = self.policy.backoff_s * 2 ** (attempt - 1)
        code = info.returncode()
        line = (
            f"sweepteam run: the {role} (pid {info.pid}) {how_it_ended(code)}; restarting it in "
            f"{delay:g} s (restart {attempt} of {self.policy.retries})"
        )
        print(line, file=sys.stderr, flush=True)
        with info.log_path.open("a") as log:
            log.write(line + "\n")
        await asyncio.sleep(delay)
        if self.closing:
            return
        new = await self.team.restart(role=role)
        self.restarts[role] = attempt
        self.history.append(
            {"role": role, "old_pid": info.pid, "exit": code, "pid": new.pid, "at": time.time()}
        )
        self.team.write_processes()


def how_it_ended(code: int | None) -> str:
    return f"was killed by signal {-code}" if code is not None and code < 0 else f"exited {code}"


def lost_monitor_result(team: Team) -> dict:
    """result.json of a run whose monitor is gone for good without one: verdict `monitor-lost`,
    the coverage the monitor last served (its model snapshot, which the launcher follows), the
    scenario, and each robot process as the launcher saw it. No figure the world's log would
    give (path lengths, makespan, collisions): nobody kept that log."""
    from sim_world.maps import reachable_mask

    c, s = team.config, team.config.scenario
    monitor = team.process("monitor")
    covered, seen_at = team.covered_seen
    reachable = int(reachable_mask(s.grid_map.free, s.starts).sum())
    code = monitor.returncode()
    began = team.processes[0].started_at
    restarts = team.supervisor.restarts["monitor"]
    why = f"after {restarts} restarts" if restarts else f"--restart {c.restart.policy}"
    latest = {p.robot: p for p in team.processes if p.role == "robot" and p.robot is not None}
    return {
        "verdict": MONITOR_LOST,
        "finished": False,
        "written_by": "launcher",
        "note": f"the monitor (pid {monitor.pid}) {how_it_ended(code)} and was not restarted "
        f"({why}); coverage is the last the monitor served",
        "coverage": round(covered / reachable, 6) if reachable else 0.0,
        "covered_cells": covered,
        "reachable_cells": reachable,
        "coverage_seen_at_s": round(seen_at - began, 3) if seen_at else None,
        "monitor": {
            "pid": monitor.pid,
            "exit": code,
            "restarts": restarts,
            "log": str(monitor.log_path),
        },
        "robots": [
            {
                "id": k,
                "start": list(s.starts[k - 1]) if k <= len(s.starts) else None,
                "pid": info.pid,
                "running": info.returncode() is None,
            }
            for k, info in sorted(latest.items())
        ],
        "map": s.grid_map.name,
        "map_source": s.grid_map.source,
        "mode": c.mode,
        "seed": s.seed,
        "placement": s.placement,
        "strategy": c.strategy,
        "join_timeout_s": c.join_timeout_s,
        "wall_time_s": round(time.time() - began, 3),
    }
