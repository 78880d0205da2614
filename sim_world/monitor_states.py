"""The monitor core's phases, their transition table, and what it leaves in its outbox.

`MonitorCore` (sim_world/monitor_core.py) moves between the phases only along `TRANSITIONS`;
its shell (sim_world/monitor_node.py) carries out what the outbox holds.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass

from bus.schemas import LogRequest, ModelRequest, RunResult, WorldInfo

# The reasons a run is over: result.json's `verdict`, the RunResult's `reason`.
FINISHED_VERDICT = "finished"
NO_LIVE_ROBOT = "no live robot"
TIMEOUT = "timeout"
INTERRUPTED = "interrupted"  # a signal (Ctrl-C, SIGTERM) ended it first: a partial result


class Phase(enum.Enum):
    WAITING_INFO = "waiting for world info"
    REBUILDING = "rebuilding"  # a restarted monitor reads the robots' models
    JOINING = "joining"  # watching, while robots on the roster may still join
    WATCHING = "watching"  # every robot on the roster joined, or the join timeout is over
    FINISHED = "finished"


# The phases as module names: on Python 3.11 an Enum member looked up through its class costs
# more than the rest of `handle`, which runs for every message.
WAITING_INFO, REBUILDING, JOINING, WATCHING, FINISHED = (
    Phase.WAITING_INFO,
    Phase.REBUILDING,
    Phase.JOINING,
    Phase.WATCHING,
    Phase.FINISHED,
)


class Step(enum.Enum):
    """What moves the core from one phase to the next."""

    INFO = "the world's info, at tick 0"
    INFO_MID_RUN = "the world's info, the run under way"
    MODEL = "the robots' models read (or nobody answered)"
    JOINED = "every robot on the roster joined"
    JOIN_TIMEOUT = "the join timeout is over: the robots not joined are absent"
    OVER = "finish: a verdict, or a signal"


TRANSITIONS: Mapping[tuple[Phase, Step], Phase] = {
    (Phase.WAITING_INFO, Step.INFO): Phase.JOINING,
    (Phase.WAITING_INFO, Step.INFO_MID_RUN): Phase.REBUILDING,
    (Phase.REBUILDING, Step.MODEL): Phase.JOINING,
    (Phase.REBUILDING, Step.OVER): Phase.FINISHED,
    (Phase.JOINING, Step.JOINED): Phase.WATCHING,
    (Phase.JOINING, Step.JOIN_TIMEOUT): Phase.WATCHING,
    (Phase.JOINING, Step.OVER): Phase.FINISHED,
    (Phase.WATCHING, Step.OVER): Phase.FINISHED,
}


@dataclass(frozen=True, slots=True)
class Publish:
    msg: RunResult


@dataclass(frozen=True, slots=True)
class Ask:
    """A query: WorldInfo (the world's info) and LogRequest (one tick's log), whose replies go to
    `MonitorCore.answer`; ModelRequest (the union of every robot's model, read band by band),
    whose result goes to `MonitorCore.on_model`."""

    msg: WorldInfo | LogRequest | ModelRequest
    timeout_s: float


@dataclass(frozen=True, slots=True)
class Note:
    """A warning for the process log (a part of the world's log is lost, robots are absent)."""

    text: str


Outgoing = Publish | Ask | Note
