"""Who may speak for which robot in the world (docs/security.md): the roster the world enrolls,
and the session that placed each robot.

Pure: `WorldCore` (sim_world/world_core.py) passes each query's session in; every refusal is
counted in the core's `dropped`, under OFF_ROSTER or NOT_ITS_SESSION.
"""

from __future__ import annotations

import logging
from collections import Counter

from agents.core.grid import RobotId

OFF_ROSTER = "off_roster"  # a sense or move for a robot id the world does not enroll
NOT_ITS_SESSION = "not_its_session"  # a sense or move for a robot another session placed

log = logging.getLogger("sweepteam.world")


class Admission:
    """The world's roster (None: any id may join) and, per robot, the session (its querier id,
    `bus.transport.QUERIER`) that placed it: only it may move the robot, until that session's
    liveliness token goes."""

    def __init__(self, roster: frozenset[RobotId] | None, dropped: Counter[str]) -> None:
        self.roster = roster
        self.dropped = dropped  # the core's: refusals are counted there
        self._sessions: dict[RobotId, str] = {}

    def enrolled(self, robot: RobotId) -> bool:
        """Whether the world places `robot` (its roster); a refusal is counted."""
        if self.roster is None or robot in self.roster:
            return True
        return self._refuse(OFF_ROSTER, "robot %d is not on the roster: refused", robot)

    def may_speak_for(self, robot: RobotId, querier: str | None) -> bool:
        """Whether `querier` may speak for `robot`: the session that placed it, or any when it
        is not bound (yet, or its session is gone) or sessions cannot be told apart."""
        bound = self._sessions.get(robot)
        return querier is None or bound is None or bound == querier

    def same_session(self, robot: RobotId, querier: str | None) -> bool:
        """`may_speak_for`, and a refusal is counted."""
        if self.may_speak_for(robot, querier):
            return True
        return self._refuse(
            NOT_ITS_SESSION, "a session asks for robot %d, placed by another", robot
        )

    def _refuse(self, reason: str, what: str, robot: RobotId) -> bool:
        """Count a refusal under `reason`; the first of each reason is logged. False."""
        self.dropped[reason] += 1
        if self.dropped[reason] == 1:
            log.warning(what + " (logged once)", robot)
        return False

    def bind(self, robot: RobotId, querier: str | None) -> None:
        """`robot` (placed) is `querier`'s from now on, unless a session holds it already."""
        if querier is not None:
            self._sessions.setdefault(robot, querier)

    def session_gone(self, robot: RobotId, zid: str) -> None:
        """The liveliness token of `robot` held by session `zid` went: another may place it."""
        if self._sessions.get(robot) == zid:
            del self._sessions[robot]
