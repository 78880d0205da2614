"""The world's log of moves (`world/log`, docs/wire.md): one `WorldLog` a tick, the last
LOG_HISTORY of them kept for a monitor that missed some (`logreq`).

Pure: `WorldCore` (sim_world/world_core.py) records each move as it is made and closes the
tick's entry with what only it knows (the tick, the positions, the clock).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping

from agents.core.grid import Cell, RobotId
from bus.schemas import WorldLog

LOG_HISTORY = 4096  # ticks of `worldlog` kept for a monitor that missed some

Move = tuple[int, int, int, int, int]  # (robot, src row, src col, dst row, dst col)


class MovesLog:
    """This tick's moves (applied and refused, with why) and the entries of the last ticks."""

    def __init__(self) -> None:
        self._moves: list[Move] = []
        self._refused: list[Move] = []
        self._reasons: list[str] = []
        self._logged: deque[WorldLog] = deque(maxlen=LOG_HISTORY)

    def record(self, robot: RobotId, src: Cell, dst: Cell, granted: bool, reason: str) -> None:
        entry = (robot, src[0], src[1], dst[0], dst[1])
        if granted:
            self._moves.append(entry)
        else:
            self._refused.append(entry)
            self._reasons.append(reason)

    def close(
        self,
        *,
        seq: int,
        inc: int,
        tick: int,
        refusals: int,
        positions: Mapping[RobotId, Cell],
        elapsed_s: float,
    ) -> WorldLog:
        """The tick's entry: its moves (applied and refused) and the positions after them."""
        entry = WorldLog(
            seq=seq,
            inc=inc,
            tick=tick,
            moves=tuple(self._moves),
            refused=tuple(self._refused),
            reasons=tuple(self._reasons),
            refusals=refusals,
            positions=tuple((r, c[0], c[1]) for r, c in sorted(positions.items())),
            elapsed_s=elapsed_s,
        )
        self._moves, self._refused, self._reasons = [], [], []
        self._logged.append(entry)
        return entry

    def find(self, tick: int) -> WorldLog | None:
        """The entry of `tick`, if it is still kept (the latest, should a tick be logged twice)."""
        return next((e for e in reversed(self._logged) if e.tick == tick), None)
