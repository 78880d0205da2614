"""The monitor's options, defined once (`sweepteam monitor --help`), and its start error.

`MonitorCore` (sim_world/monitor_core.py) and its process shell read them; the monitor's flags
are generated from `MonitorOptions` and the launcher turns an instance back into them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from agents.options import RobotOptions
from bus.options import default_of, option
from sim_world.world_options import parse_roster

# What coverage figures and map pictures may be written as (`sim_world.render`; matplotlib).
FIGURE_FORMATS = ("png", "svg", "pdf")


class MonitorStartError(Exception):
    """The monitor cannot start (no world, no map, a map of another shape); one line."""


@dataclass(frozen=True, slots=True, kw_only=True)
class MonitorOptions:
    """Every default of the monitor, once: `sweepteam monitor`'s flags are generated from it
    (`bus.options`), and the shell's timers and query timeouts read it."""

    out_dir: Path = option(Path("out/run"), "--out", "where the result files go", metavar="DIR")
    map_spec: str | None = option(
        None, "--map", "built-in name or map file; None: the one the world names", metavar="MAP"
    )
    timeout_s: float = option(
        0.0, "--timeout", "give up after this many seconds, 0: never", minimum=0, metavar="S"
    )
    expected_robots: int = option(
        0,
        "--robots",
        "wait until this many robots joined, 0: as the world says",
        minimum=0,
        metavar="N",
    )
    # The robots the run waits for: --roster, else ids 1..--robots (or the world's count), as
    # the world enrolls them; one not joined within --join-timeout is `absent`.
    roster: tuple[int, ...] = option(
        (),
        "--roster",
        "the robot ids of the team, as the world's --roster (default 1..N)",
        metavar="IDS",
        parse=lambda text: parse_roster(text),
        show=lambda ids: ",".join(map(str, ids)) or "1..N",
    )
    join_timeout_s: float = option(
        30.0,
        "--join-timeout",
        "a robot on the roster not joined this long after the world answered is absent (s)",
        positive=True,
        metavar="S",
    )
    world_wait_s: float = option(
        60.0, "--world-wait", "longest wait for the world (s)", positive=True, metavar="S"
    )
    quiet: bool = option(False, "--quiet", "no progress line (there is none off a terminal)")
    figure_format: str = option(
        "png",
        "--format",
        "the coverage figure: OUT/coverage.FORMAT",
        choices=FIGURE_FORMATS,
        metavar="FORMAT",
    )
    seed: int | None = option(None, "--seed", "recorded in result.json", metavar="N")
    placement: str | None = option(None, "--placement", "recorded in result.json", metavar="NAME")
    strategy: str = option(
        default_of(RobotOptions, "strategy"),
        "--strategy",
        "recorded in result.json",
        metavar="NAME",
    )
    # the world's moves as events (events.jsonl); an in-process run writes its own, from the log
    log_moves: bool = True
    dead_grace_s: float = 5.0  # "no live robot" must hold this long (a router restart is not it)
    # every live robot done but the world's log shows cells left: "finished" after this long
    done_grace_s: float = 10.0
    poll_period_s: float = 0.05  # how often the shell calls `poll`
    info_timeout_s: float = 1.0  # a query for the world's info, before it first answered
    info_retry_s: float = 0.2  # then the next one
    refresh_period_s: float = 0.25  # asking the world who joined where, at most this often
    refresh_timeout_s: float = 0.5
    log_timeout_s: float = 0.5  # a query for one tick's log
    # ... asked again while nobody answers (the question or the answer was lost on a congested
    # link, a flood) for this long; then the world is taken not to have it
    log_patience_s: float = 30.0
    model_timeout_s: float = 1.0  # reading the robots' models, per band
    max_refetch: int = 512  # ticks of the world's log asked for again at most, per gap
