"""Zones: the spatial key space of the near exchange (docs/wire.md, "The near exchange").

With `--exchange near` the floor is cut into square zones of `size` cells; a robot's `reserve`
of tick t goes on the key of the zone it stands in at the start of t. Two robots are *in reach*
at tick t when their zones touch (equal or 8-neighbours); reach is symmetric and every process
computes it alike from the cells the tick names (`Tick.team`), so each robot settles the tick on
the reservations of exactly the robots in its reach, and the world settles it the same way.

A robot can only meet, in one tick, a robot at most 2 cells away (each moves one cell), and any
two robots at most `size` cells apart are in reach: so `size` >= 2 (`MIN_ZONE_CELLS`).

A robot listens to more zones than its reach: those of every cell it may stand on at the start
of the next tick (`listen_zones`), so that a peer's next reservation never precedes its
subscription.
"""

from __future__ import annotations

from collections.abc import Mapping

Cell = tuple[int, int]
Zone = tuple[int, int]

ALL, NEAR = "all", "near"
EXCHANGES = (ALL, NEAR)
ZONE_CELLS = 8  # the default zone side, in cells
MIN_ZONE_CELLS = 2


def check_zone_cells(size: int) -> int:
    """`size` itself, or ValueError: zones narrower than 2 cells would miss a contested cell."""
    if isinstance(size, bool) or not isinstance(size, int) or size < MIN_ZONE_CELLS:
        raise ValueError(f"a zone is at least {MIN_ZONE_CELLS} cells wide, not {size!r}")
    return size


def zone_of(cell: Cell, size: int) -> Zone:
    """The zone holding `cell` (zones count from the map's top-left corner, row-major)."""
    return (cell[0] // size, cell[1] // size)


def zones_touch(a: Zone, b: Zone) -> bool:
    return abs(a[0] - b[0]) <= 1 and abs(a[1] - b[1]) <= 1


def in_reach(a: Cell, b: Cell, size: int) -> bool:
    """Whether robots at `a` and `b` are in reach of each other (their zones touch)."""
    return zones_touch(zone_of(a, size), zone_of(b, size))


def around(zone: Zone) -> list[Zone]:
    """`zone` and its 8 neighbours that exist (no negative index), row-major."""
    zr, zc = zone
    return [(r, c) for r in (zr - 1, zr, zr + 1) for c in (zc - 1, zc, zc + 1) if r >= 0 and c >= 0]


_PAIRWISE_UP_TO = 8  # robots: comparing every pair is cheaper than indexing by zone


def reach(positions: Mapping[int, Cell], size: int) -> dict[int, frozenset[int]]:
    """For every robot of `positions`, the other robots in its reach (a robot's own zone and
    its neighbours count only where they exist: off the floor, zone numbers are negative)."""
    if len(positions) <= _PAIRWISE_UP_TO:
        return _reach_pairwise(positions, size)
    by_zone: dict[Zone, list[int]] = {}
    zones = {}
    for robot, cell in positions.items():
        zones[robot] = z = zone_of(cell, size)
        by_zone.setdefault(z, []).append(robot)
    out: dict[int, frozenset[int]] = {}
    for robot, z in zones.items():
        near = [q for n in around(z) for q in by_zone.get(n, ())]
        out[robot] = frozenset(near) - {robot}
    return out


def _reach_pairwise(positions: Mapping[int, Cell], size: int) -> dict[int, frozenset[int]]:
    """`reach` for a few robots, pair by pair: q is in r's reach when q's zone is one of the
    zones `around` r's (so not negative)."""
    zones = [(robot, cell[0] // size, cell[1] // size) for robot, cell in positions.items()]
    return {
        r: frozenset(
            q
            for q, qr, qc in zones
            if q != r and qr >= 0 and qc >= 0 and -1 <= qr - zr <= 1 and -1 <= qc - zc <= 1
        )
        for r, zr, zc in zones
    }


def reach_of(robot: int, cell: Cell, positions: Mapping[int, Cell], size: int) -> frozenset[int]:
    """The robots of `positions` in reach of `robot` at `cell` (`robot` itself left out)."""
    zr, zc = cell[0] // size, cell[1] // size
    return frozenset(
        q
        for q, (r, c) in positions.items()
        if -1 <= r // size - zr <= 1 and -1 <= c // size - zc <= 1 and q != robot
    )


def listen_zones(cell: Cell, size: int) -> frozenset[Zone]:
    """The zones a robot at `cell` subscribes to: the zones around each cell it may stand on
    at the start of the next tick (its own and its 8 neighbours, clamped at 0). Those cells'
    zones form a block of at most 2x2, so it is that block grown by a zone on every side."""
    r, c = cell
    rows = range(max(max(r - 1, 0) // size - 1, 0), max(r + 1, 0) // size + 2)
    cols = range(max(max(c - 1, 0) // size - 1, 0), max(c + 1, 0) // size + 2)
    return frozenset((zr, zc) for zr in rows for zc in cols)
