"""Following a backtracking path: turn angle and distance per segment (paper Eq. 6-8).

Angles use x = col (east) and y = -row (north), so they grow counter-clockwise from east like the
paper's neighbour numbering. A segment of length d takes ceil(d) steps of one cell each, the last
one partial (docs/design.md section 4); `route_steps` gives the cell the robot occupies after each.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from agents.core.grid import Cell


def wrap_angle(angle: float) -> float:
    """Map an angle into (-pi, pi]."""
    wrapped = math.remainder(angle, 2.0 * math.pi)  # in [-pi, pi]
    return math.pi if wrapped == -math.pi else wrapped


def segment_heading(a: Cell, b: Cell) -> float:
    """Eq. 7: beta, the direction of the vector a -> b, in (-pi, pi]."""
    return wrap_angle(math.atan2(-(b[0] - a[0]), b[1] - a[1]))


def turn_angle(theta: float, a: Cell, b: Cell) -> float:
    """Eq. 6: alpha = beta - theta mapped into (-pi, pi], the turn at a before moving to b."""
    return wrap_angle(segment_heading(a, b) - theta)


def segment_distance(a: Cell, b: Cell) -> float:
    """Eq. 8: d = sqrt((x_b - x_a)^2 + (y_b - y_a)^2)."""
    return math.hypot(b[0] - a[0], b[1] - a[1])


@dataclass(frozen=True, slots=True)
class Step:
    """One step of a followed path: the cell occupied after it, the point reached, the length."""

    cell: Cell
    point: tuple[float, float]
    length: float
    waypoint: int  # index of the segment's end waypoint


def _cells_containing(x: float) -> list[int]:
    """Indices of the unit cells (centred on integers) whose closed extent contains x."""
    lo = math.floor(x + 0.5)
    if abs((x + 0.5) - lo) < 1e-9:
        return [lo, lo - 1]
    return [lo]


def route_steps(
    waypoints: Sequence[Cell], is_passable: Callable[[Cell], bool] | None = None
) -> list[Step]:
    """The steps that follow `waypoints` at one cell per step (docs/design.md section 4).

    After step k of a segment a -> b of length d the robot is at a + (b - a) * min(1, k / d) and
    occupies the cell containing that point; where the point lies on a cell boundary, the first
    passable of the touching cells is taken.
    """
    return list(RouteSteps(waypoints, is_passable))


class RouteSteps(Sequence[Step]):
    """`route_steps` made segment by segment as they are read: a robot that plans again every
    tick reads a few steps of a long route. `is_passable` must not change meanwhile (the caller
    passes a snapshot)."""

    def __init__(
        self, waypoints: Sequence[Cell], is_passable: Callable[[Cell], bool] | None = None
    ) -> None:
        self._waypoints = tuple(waypoints)
        self._passable = is_passable
        self._steps: list[Step] = []
        self._segment = 1  # the next segment to lay out
        self._len = sum(
            math.ceil(segment_distance(a, b) - 1e-9) for a, b in itertools.pairwise(self._waypoints)
        )

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            start, stop, step = index.indices(self._len)
            self._lay_out(max(start, stop) if step > 0 else self._len)
            return self._steps[index]
        self._lay_out(index + 1 if index >= 0 else self._len)
        return self._steps[index]

    def _lay_out(self, count: int) -> None:
        """Lay out segments until at least `count` steps are known."""
        steps, waypoints, is_passable = self._steps, self._waypoints, self._passable
        while len(steps) < count and self._segment < len(waypoints):
            i = self._segment
            self._segment += 1
            a, b = waypoints[i - 1], waypoints[i]
            d = segment_distance(a, b)
            n = math.ceil(d - 1e-9)
            travelled = 0.0
            for k in range(1, n + 1):
                f = min(1.0, k / d)
                pr, pc = a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f
                options = [(r, c) for r in _cells_containing(pr) for c in _cells_containing(pc)]
                cell = options[0]
                if is_passable is not None:
                    cell = next((o for o in options if is_passable(o)), cell)
                length = min(d, float(k)) - travelled
                travelled += length
                steps.append(Step(cell=cell, point=(pr, pc), length=length, waypoint=i))
