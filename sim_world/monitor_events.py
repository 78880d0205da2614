"""The lines of events.jsonl that the monitor writes (README, Outputs), one constructor a kind.

`MonitorCore` (sim_world/monitor_core.py) calls them as it learns of a move, a robot's mode or
claim, a token that came or went, a world or monitor restart, or robots that never joined; the
simulator writes its moves with `move_event` too. Keys keep this order in the file.
"""

from __future__ import annotations

from agents.core.grid import Cell, RobotId
from bus.schemas import WORLD_ID, GoalClaim


def move_event(
    tick: int, robot: RobotId, src: Cell, dst: Cell, *, granted: bool, reason: str = ""
) -> dict:
    """The events.jsonl line of one move the world applied or refused (sim and run alike)."""
    return {
        "tick": tick,
        "robot": robot,
        "event": "move",
        "src": list(src),
        "dst": list(dst),
        "granted": granted,
        "reason": reason,
    }


def mode_event(tick: int, robot: RobotId, mode: str) -> dict:
    """A robot's Pose shows another mode than its last one."""
    return {"tick": tick, "robot": robot, "event": "mode", "to": mode}


def claim_event(msg: GoalClaim, t_s: float) -> dict:
    """A robot's GoalClaim: a goal claimed (with its waypoints), or released (no goal)."""
    return {
        "tick": msg.tick,
        "robot": msg.robot,
        "event": "claim" if msg.goal else "release",
        "goal": list(msg.goal) if msg.goal else None,
        "waypoints": [list(w) for w in msg.path],
        "seq": msg.seq,
        "inc": msg.inc,
        "t_s": t_s,
    }


def alive_event(tick: int, robot: RobotId, alive: bool, zid: str, t_s: float) -> dict:
    """A robot's liveliness token (held by session `zid`) appeared or vanished."""
    return {
        "tick": tick,
        "robot": robot,
        "event": "alive" if alive else "lost",
        "zid": zid,
        "t_s": t_s,
    }


def rebuilt_event(tick: int, covered: int) -> dict:
    """A restarted monitor merged the robots' models: `covered` cells known since."""
    return {"tick": tick, "robot": WORLD_ID, "event": "monitor_rebuilt", "covered": covered}


def world_restarted_event(tick: int, t_s: float, positions: dict[RobotId, Cell]) -> dict:
    """A world of a new incarnation logged tick `tick`, finding the robots at `positions`."""
    return {
        "tick": tick,
        "robot": WORLD_ID,
        "event": "world_restarted",
        "t_s": t_s,
        "positions": [[r, *cell] for r, cell in sorted(positions.items())],
    }


def absent_event(tick: int, absent: list[RobotId], t_s: float) -> dict:
    """The join timeout is over: the robots on the roster that never joined."""
    return {"tick": tick, "robot": WORLD_ID, "event": "absent", "absent": absent, "t_s": t_s}
