"""What `sim` and `run` say when they are done: the summary line, or one JSON line with --json;
and how a Ctrl-C or a timeout of `sweepteam sim` ends the run at a tick with a partial result.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path
from types import FrameType, TracebackType

from sim_world.monitor_states import INTERRUPTED, TIMEOUT

EXIT_INTERRUPTED = 130  # as a shell reports a command ended by SIGINT
# The summary's fields, in result.json's names, as `--json` prints them.
SUMMARY_FIELDS = (
    "map",
    "verdict",
    "coverage",
    "covered_cells",
    "reachable_cells",
    "unreachable_cells",
    "total_path_length",
    "total_path_length_m",
    "cell_size_m",
    "overlap",
    "makespan",
    "ticks",
    "collisions",
    "wall_time_s",
    "absent",
)


def summary_line(result: dict, out: Path) -> str:
    metres = f"paths {result['total_path_length_m']:g} m, " if "cell_size_m" in result else ""
    verdict, absent = result.get("verdict"), result.get("absent")
    cut = f" ({verdict} at tick {result.get('ticks')})" if verdict in (INTERRUPTED, TIMEOUT) else ""
    return (
        f"{result['map']}: coverage {100 * result['coverage']:.1f}% "
        f"({result['covered_cells']}/{result['reachable_cells']} cells){cut}, "
        f"overlap {result['overlap']:.3f}, makespan {result['makespan']} steps, {metres}"
        f"{result['collisions']} collisions, {result['wall_time_s']:.2f} s"
        + (f", absent robots {', '.join(map(str, absent))}" if absent else "")
        + f" -> {out}"
    )


def summary_json(result: dict, out: Path) -> str:
    """One line: the summary's figures, the team size and where the files are."""
    doc = {k: result[k] for k in SUMMARY_FIELDS if k in result}
    doc["robots"] = len(result.get("robots", ()))
    doc["out"] = str(out)
    return json.dumps(doc, separators=(",", ":"))


def print_summary(result: dict, out: Path, *, as_json: bool, quiet: bool) -> None:
    if as_json:
        print(summary_json(result, out), flush=True)
    elif not quiet:
        print(summary_line(result, out), flush=True)


class SimStop:
    """While in the block, SIGINT (and SIGTERM, which `deploy.cli.main` turns into SIGINT) asks
    the simulation to stop at its next tick instead of raising; a second one raises as usual.
    `verdict()` is the simulator's `interrupt`: "interrupted", "timeout" past `timeout_s`."""

    def __init__(self, timeout_s: float | None = None) -> None:
        self.timeout_s = timeout_s
        self.signalled = False
        self._deadline: float | None = None
        self._previous: object = None

    def verdict(self) -> str | None:
        if self.signalled:
            return INTERRUPTED
        if self._deadline is not None and time.monotonic() > self._deadline:
            return TIMEOUT
        return None

    def _on_signal(self, _signum: int, _frame: FrameType | None) -> None:
        self.signalled = True
        signal.signal(signal.SIGINT, signal.default_int_handler)  # the next one is not polite

    def __enter__(self) -> SimStop:
        if self.timeout_s is not None:
            self._deadline = time.monotonic() + self.timeout_s
        try:
            self._previous = signal.signal(signal.SIGINT, self._on_signal)
        except ValueError:  # not the main thread: Ctrl-C is not ours to take
            self._previous = None
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)  # type: ignore[arg-type]


def note_cut_short(command: str, result: dict, out: Path) -> None:
    """The stderr line of a run that a signal or a timeout ended before its end."""
    print(
        f"sweepteam {command}: {result.get('verdict')} at tick {result.get('ticks')}; "
        f"the partial result is in {out}",
        file=sys.stderr,
        flush=True,
    )
