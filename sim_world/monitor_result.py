"""result.json of a run over the bus: the model's figures, the run's, and every robot's status.

`MonitorCore.result` (sim_world/monitor_core.py) builds it here; the fields are listed in the
README (Outputs, A team over Zenoh).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from typing import TYPE_CHECKING

from agents.core.grid import RobotId
from sim_world.maps import add_metres
from sim_world.monitor_states import FINISHED_VERDICT

if TYPE_CHECKING:
    from sim_world.monitor_core import MonitorCore

# A robot's `status`: it finished, still worked at the end, was lost, or never joined (on the
# roster, not placed by the world within the join timeout).
FINISHED_ROBOT, WORKING, DEAD, ABSENT = "finished", "working", "dead", "absent"


def run_result(core: MonitorCore, reason: str, now: float, dropped: Mapping[str, int]) -> dict:
    """result.json for `reason` at `now` (`dropped`: what the transport refused)."""
    assert core.info is not None and core.grid_map is not None and core.model is not None
    refused = Counter(dropped)
    refused.update(core.dropped)
    elapsed = core.world_elapsed_s
    result = core.summary(
        collisions=core.collisions,
        refusals=core.refusals,
        ticks=core.last_tick,
        finished=reason == FINISHED_VERDICT,
        verdict=reason,
        map=core.info.map_name,
        map_source=core.info.map_source,
        mode=core.info.mode,
        wall_time_s=round(now - core.started, 3),
        world_elapsed_s=round(elapsed, 3),
        ticks_per_s=round(core.last_tick / elapsed, 1) if elapsed else None,
        dropped=dict(sorted(refused.items())),
        seed=core.options.seed,
        placement=core.options.placement,
        strategy=core.options.strategy,
    )
    if not core.model.robots:  # nobody joined: nothing was covered (not "all of nothing")
        result.update(coverage=0.0, overlap=0.0)
    add_roster(result, core.absent(), core.options.join_timeout_s)
    return add_metres(result, core.grid_map)


def robot_status(rec: Mapping[str, object]) -> str:
    """The `status` of one of result.json's robots (from its `alive` and `finished`)."""
    if not rec.get("alive", True):
        return DEAD
    return FINISHED_ROBOT if rec.get("finished") else WORKING


def add_roster(result: dict, absent: list[RobotId], join_timeout_s: float) -> dict:
    """Each robot's `status`, `absent` (ids), and `roster`: every id with its status."""
    for rec in result["robots"]:
        rec["status"] = robot_status(rec)
    statuses = {rec["id"]: rec["status"] for rec in result["robots"]}
    statuses.update(dict.fromkeys(absent, ABSENT))
    result["absent"] = list(absent)
    result["roster"] = [{"id": r, "status": statuses[r]} for r in sorted(statuses)]
    result["join_timeout_s"] = join_timeout_s
    return result
