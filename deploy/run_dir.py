"""What the readers of a run directory (an out dir of `sim` or `run`) share: where the map its
result.json names is looked for, which events start or end a robot's claim, and how a cell is
read (`event_cell`, the replay's and the checker's).

The replay (`deploy.view.replay`) and the MCAP export (`deploy.export_mcap`) read a run for
different ends and check it differently (the replay goes without result.json given --map; the
export reads the run as the checker does, `deploy.checker.read_run_dir`), so each keeps its own
checks and one-line errors; this is the part they do alike.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from agents.core.grid import Cell

if TYPE_CHECKING:
    from sim_world.maps import GridMap

# events.jsonl kinds that give a robot a claim (with `goal`, `waypoints`) or end it: the
# simulator's planner events and the monitor's `claim`/`release` in `run`
CLAIM_STARTS = ("backtrack", "claim")
CLAIM_ENDS = ("release", "goal_lost", "claim_lost", "arrived", "done")


def event_cell(value: object) -> Cell | None:
    """A cell `[row, col]` as events.jsonl and result.json write it (ints, as Python counts
    them: JSON's true and false too), else None."""
    if (
        isinstance(value, list | tuple)
        and len(value) == 2
        and all(isinstance(v, int) for v in value)
    ):
        return int(value[0]), int(value[1])
    return None


def map_specs(run_dir: Path, source: str) -> list[str]:
    """Where the map result.json names (`builtin:NAME` or a file) is looked for, in order: the
    name as written, then (a relative path) a file of that name beside the run."""
    source = source.removeprefix("builtin:")
    return [source] + ([str(run_dir / source)] if not Path(source).is_absolute() else [])


def first_map(
    specs: Iterable[str], errors: tuple[type[Exception], ...] = ()
) -> tuple[GridMap | None, str]:
    """The first of `specs` that loads, else (None, the last one's error). A map that does not
    load raises MapError, or one of `errors` if given."""
    from sim_world.maps import MapError, load_map

    error = ""
    for spec in specs:
        try:
            return load_map(spec), ""
        except (MapError, *errors) as err:
            error = str(err)
    return None, error
