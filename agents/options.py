"""A robot's options, defined once: the protocol, the planner and the process read them here,
and `sweepteam robot`'s flags are generated from them (`bus.options`)."""

from __future__ import annotations

from dataclasses import dataclass

from agents.core.backtracking import CORNER_RULES, RELAXED
from agents.strategies import STRATEGIES
from bus.options import option
from bus.zones import ALL, EXCHANGES, MIN_ZONE_CELLS, NEAR, ZONE_CELLS

LOCKSTEP, FREE = "lockstep", "free"


@dataclass(frozen=True, slots=True, kw_only=True)
class RobotOptions:
    mode: str = option(
        LOCKSTEP,
        "--mode",
        "lockstep: every robot steps on the world's ticks; free: each on its own clock",
        choices=(LOCKSTEP, FREE),
    )
    step_period_s: float = option(
        0.05, "--step-period", "free mode: seconds per step", positive=True, metavar="S"
    )
    corner_rule: str = option(
        RELAXED,
        "--corner-rule",
        "backtracking points: relaxed = mu(s) >= 1, strict = mu(s) > 1",
        choices=CORNER_RULES,
    )
    strategy: str = option("paper", "--strategy", "coverage strategy", choices=STRATEGIES)
    join_timeout_s: float = option(
        60.0, "--join-timeout", "longest wait for the world (s)", positive=True, metavar="S"
    )
    # lockstep: below the world's tick deadline (2 s), or a dead peer would make every survivor
    # miss the tick too
    phase_timeout_s: float = option(
        1.0,
        "--phase-timeout",
        "lockstep: leave a silent peer out of a phase after this (s); below --tick-timeout",
        positive=True,
        metavar="S",
    )
    chaos: str | None = option(
        None,
        "--chaos",
        'seeded chaos on what this robot publishes, e.g. "drop=0.1,families=pose,seed=3"',
        metavar="SPEC",
    )
    exchange: str = option(
        ALL,
        "--exchange",
        "lockstep: all = hear every peer's reservation; near = only those in reach (zones)",
        choices=EXCHANGES,
    )
    zone_cells: int = option(
        ZONE_CELLS,
        "--zone-cells",
        "near exchange: the side of a zone, in cells (as the world's)",
        minimum=MIN_ZONE_CELLS,
        metavar="N",
    )
    # -- the planner
    patience_ticks: int = 3  # bounded wait before a blocked robot yields or re-plans
    ahead_cells: int = 24  # how much of its route a robot announces in Reserve.ahead
    # -- the protocol
    status_every: int = 50  # ticks between Status messages (also sent on every mode change)
    resend_s: float = 0.1  # lockstep: re-publish this tick's pose and reservation this often
    # lockstep: a tick that comes before a peer's reservation of the tick it closes waits this
    # long for it (one router may pass on a reservation just after the tick it caused); 0: not
    late_reserve_s: float = 0.2
    world_silence_s: float = 1.0  # lockstep: no tick for this long -> tell the world where we are
    rejoin_after_ticks: int = 3  # left out of this many ticks in a row -> we were presumed dead
    fence_after_s: float = 1.5  # a loop stalled this long fences itself: drops claims and token
    fence_hold_s: float = 0.5  # how long a fenced robot stays without its token
    window_fraction: float = 0.4  # free mode: reservations settle for this part of a period
    peer_timeout_s: float = 2.0  # free mode: a peer silent this long no longer takes part
    # -- the process
    query_timeout_s: float = 1.0
    query_retries: int = 5
    join_retry_s: float = 0.2  # between two join queries the world did not answer
    # the longest the shell's clock sleeps between the protocol's deadlines: free mode steps on
    # it; lockstep's deadlines (re-sends, timeouts) are for lost messages and silent peers
    clock_period_s: float = 0.01
    lockstep_clock_period_s: float = 0.25

    @property
    def lockstep(self) -> bool:
        return self.mode == LOCKSTEP

    @property
    def near(self) -> bool:
        """Lockstep with the near exchange: reservations go to the robots in reach only."""
        return self.lockstep and self.exchange == NEAR
