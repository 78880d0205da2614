"""A robot's modes and its protocol's phases, with the transitions the protocol may make.

Modes are what a robot tells its peers (`Pose.mode`, `Reserve.mode`: the wire strings of
`bus.schemas`). Phases are where one robot's protocol stands in a tick (docs/design.md
section 3); `TRANSITIONS` lists every change of phase `agents.protocol` makes, and it makes no
other (it raises `ProtocolError`).
"""

from __future__ import annotations

from enum import StrEnum

from bus import schemas


class Mode(StrEnum):
    SWEEPING = schemas.SWEEPING  # boustrophedon motion (Alg. 2)
    BACKTRACKING = schemas.BACKTRACKING  # following a Theta* path to a claimed goal
    YIELDING = schemas.YIELDING  # stepping out of a higher-priority robot's way
    IDLE = schemas.IDLE  # no candidate; waits while anyone works (Alg. 3, step 3.2 i)
    DONE = schemas.DONE  # the team has finished (Alg. 3, step 3.2 ii)


class Phase(StrEnum):
    CATCHING_UP = "catching_up"  # M is rebuilt from a snapshot; what arrives is held
    WAIT_TICK = "wait_tick"  # the last step is done; waiting for the next tick (free: step)
    RESERVES = "reserves"  # our reservation is out; waiting for the peers' (free: the window)
    HOLDING_TICK = "holding_tick"  # lockstep: the next tick came before a peer's reservation
    MOVING = "moving"  # committed; waiting for the world's outcome of the move
    ASKING_WORLD = "asking_world"  # lockstep: no tick told the outcome; the world is asked


P = Phase
TRANSITIONS: dict[Phase, frozenset[Phase]] = {
    # the snapshot is in (or none came): the joining robot waits for its first tick
    P.CATCHING_UP: frozenset({P.WAIT_TICK}),
    # a tick (free: a step) we take part in starts: decide and reserve
    P.WAIT_TICK: frozenset({P.RESERVES}),
    P.RESERVES: frozenset(
        {
            P.MOVING,  # every reservation is in (or the phase timed out): committed
            P.HOLDING_TICK,  # lockstep: the next tick waits a moment for a late reservation
            P.WAIT_TICK,  # a newer world, the world left us out, or we rejoin
        }
    ),
    P.HOLDING_TICK: frozenset({P.MOVING, P.WAIT_TICK}),  # committed, or we rejoin
    P.MOVING: frozenset(
        {
            P.WAIT_TICK,  # the outcome came (a reply, or the next tick), or we rejoin
            P.ASKING_WORLD,  # lockstep: a tick that cannot tell it (one was lost, new world)
        }
    ),
    P.ASKING_WORLD: frozenset({P.WAIT_TICK}),  # the answer came, or none did
}
del P


class ProtocolError(RuntimeError):
    """The protocol tried a change of phase that `TRANSITIONS` does not list (a bug)."""
