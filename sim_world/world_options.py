"""The world's options, defined once (`sweepteam world --help`), and its roster of robot ids.

`WorldCore` (sim_world/world_core.py) runs on them; the world process generates its flags from
`WorldOptions` and the launcher turns an instance back into those flags (`bus.options`).
"""

from __future__ import annotations

from dataclasses import dataclass

from bus.options import OptionError, option
from bus.zones import ALL, EXCHANGES, MIN_ZONE_CELLS, ZONE_CELLS

LOCKSTEP, FREE = "lockstep", "free"
MAX_ROBOT_ID = 2**31 - 1  # ids on a roster, as the key space takes them


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldOptions:
    """The world's options, with their flags (`sweepteam world --help`)."""

    mode: str = option(LOCKSTEP, "--mode", "how robots move", choices=(LOCKSTEP, FREE))
    expected_robots: int = option(
        0,
        "--robots",
        "lockstep: wait for N robots before tick 0; without --roster the team is ids 1..N",
        minimum=0,
        metavar="N",
    )
    # The robots the world places (docs/security.md, enrollment); empty: 1..--robots, and
    # neither: any id.
    roster: tuple[int, ...] = option(
        (),
        "--roster",
        "the robot ids the world places, e.g. 1,2,5",
        metavar="IDS",
        parse=lambda text: parse_roster(text),
        show=lambda ids: ",".join(map(str, ids)) or "1..--robots",
    )
    join_timeout_s: float = option(
        60.0,
        "--join-timeout",
        "lockstep: longest wait for the team (s)",
        positive=True,
        metavar="S",
    )
    tick_timeout_s: float = option(
        2.0,
        "--tick-timeout",
        "lockstep: skip a robot silent this long in a tick (s)",
        positive=True,
        metavar="S",
    )
    tick_resend_s: float = option(
        0.25,
        "--tick-resend",
        "lockstep: re-publish the tick this often while waiting (s)",
        positive=True,
        metavar="S",
    )
    presume_dead_after: int = option(
        2,
        "--presume-dead-after",
        "lockstep: ticks missed in a row before a robot is left out",
        minimum=1,
        metavar="N",
    )
    quiet_start_s: float = option(
        3.0,
        "--quiet-start",
        "lockstep: start without the missing robots after this quiet (s)",
        positive=True,
        metavar="S",
    )
    max_ticks: int = option(
        0, "--max-ticks", "stop the clock after this many ticks (0: never)", minimum=0, metavar="N"
    )
    log_period_s: float = option(
        0.1,
        "--log-period",
        "free mode: publish the world's log this often (s)",
        positive=True,
        metavar="S",
    )
    # Robots are placed only once the monitor is watching, so that it sees every move from the
    # first; after this long without a monitor they are placed anyway (0: do not wait).
    monitor_wait_s: float = option(
        60.0,
        "--monitor-wait",
        "place robots once a monitor watches; wait at most this (s)",
        minimum=0,
        metavar="S",
    )

    exchange: str = option(
        ALL,
        "--exchange",
        "lockstep: all = every robot hears every reservation; near = only those in reach",
        choices=EXCHANGES,
    )
    zone_cells: int = option(
        ZONE_CELLS,
        "--zone-cells",
        "near exchange: the side of a zone, in cells (robots in touching zones are in reach)",
        minimum=MIN_ZONE_CELLS,
        metavar="N",
    )

    def __post_init__(self) -> None:
        if self.roster and self.expected_robots > len(self.roster):
            raise OptionError(
                f"--robots {self.expected_robots} is more than the --roster's"
                f" {len(self.roster)} ids"
            )

    @property
    def team_size(self) -> int:
        """How many robots lockstep waits for before tick 0 (0: any number)."""
        return self.expected_robots or len(self.roster)


def parse_roster(text: str) -> tuple[int, ...]:
    """`1,2,5` -> (1, 2, 5); argparse turns a ValueError into one line and exit 2."""
    try:
        ids = sorted({int(chunk) for chunk in text.split(",") if chunk.strip()})
    except ValueError:
        raise ValueError(f"not a list of robot ids: {text!r}") from None
    if not ids or ids[0] < 1 or ids[-1] > MAX_ROBOT_ID:
        raise ValueError(f"robot ids are 1..{MAX_ROBOT_ID}: {text!r}")
    return tuple(ids)


def roster_of(options: WorldOptions) -> frozenset[int] | None:
    """The ids the world enrolls: `--roster`, else 1..`--robots`; None: any id (neither)."""
    if options.roster:
        return frozenset(options.roster)
    if options.expected_robots:
        return frozenset(range(1, options.expected_robots + 1))
    return None
