"""Every `sweepteam` command's flags: `build_parser` (the commands themselves are in `cli.py`).

A bad flag is a `UsageError` with one line; `deploy.cli.main` prints it and exits 2. Defaults
that belong to a role come from its options class, never restated here.
"""

from __future__ import annotations

import argparse
import importlib.metadata
from pathlib import Path

from agents.core.backtracking import CORNER_RULES
from agents.options import FREE, LOCKSTEP, RobotOptions
from agents.strategies import STRATEGIES
from bus.options import default_of
from bus.zones import EXCHANGES, MIN_ZONE_CELLS
from deploy import export_mcap
from deploy.scenario import PLACEMENTS
from deploy.supervisor import RESTART_POLICIES
from sim_world.monitor_options import FIGURE_FORMATS, MonitorOptions

# From this many robots on, `sweepteam sim` shares them between 2 processes unless told (a
# smaller team runs faster in one: the messages between processes cost more than they share).
SIM_SHARED_TEAM = 32

MODES = (LOCKSTEP, FREE)
DESCRIPTION = (
    "Online complete coverage of an unknown floor by a team of robots: in one process (sim)"
    " or as real processes over Eclipse Zenoh (run, or router/world/monitor/robot by hand)."
)


def package_version() -> str:
    """The installed package's version (pyproject.toml's), or "unknown" from a bare checkout."""
    try:
        return importlib.metadata.version("sweepteam")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


class UsageError(Exception):
    """Bad flags; the message is printed as one line and the exit code is 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not usage + message
        raise UsageError(f"{self.prog}: error: {message}")


def _add_scenario_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--map", default="fig6", help="built-in map name or a map file (default fig6)")
    p.add_argument(
        "--robots", type=int, default=None, help="team size (default 4, or len(--starts))"
    )
    p.add_argument("--placement", choices=PLACEMENTS, default="corners", help="where robots start")
    p.add_argument("--starts", default=None, help='explicit start cells "row,col;row,col;..."')
    p.add_argument(
        "--starts-from",
        type=Path,
        default=None,
        metavar="FILE.scen",
        help="starts from a Moving AI .scen file: the first --robots (default 4) distinct "
        "start cells, in file order, that are free and in the largest connected region",
    )
    _add_cell_size_flag(p)
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice (default 0)")
    p.add_argument(
        "--corner-rule",
        choices=CORNER_RULES,
        default=default_of(RobotOptions, "corner_rule"),
        help="backtracking points: relaxed = mu(s) >= 1 (default), strict = mu(s) > 1",
    )
    p.add_argument(
        "--strategy",
        choices=STRATEGIES,
        default=default_of(RobotOptions, "strategy"),
        help="paper (default), greedy (baseline: nearest uncovered cell), improved (ours)",
    )
    p.add_argument("--out", type=Path, default=None, help="output directory (default out/<map>)")
    p.add_argument("--max-ticks", type=int, default=None, help="give up after this many steps")
    export_mcap.add_record_flag(p)


def _add_exchange_flags(p: argparse.ArgumentParser) -> None:
    """sim and run (lockstep): who hears whose reservations (docs/wire.md, the near exchange)."""
    p.add_argument(
        "--exchange",
        choices=EXCHANGES,
        default=default_of(RobotOptions, "exchange"),
        help="all (default): every robot hears every reservation; near: only the robots in "
        "reach (zones), the rest once per tick from the world",
    )
    p.add_argument(
        "--zone-cells",
        type=int,
        default=default_of(RobotOptions, "zone_cells"),
        metavar="N",
        help=f"--exchange near: the side of a zone in cells (>= {MIN_ZONE_CELLS}, "
        "default %(default)s)",
    )


def _add_output_flags(p: argparse.ArgumentParser) -> None:
    """sim and run: what they print and draw."""
    p.add_argument("--quiet", action="store_true", help="no progress and no summary line")
    p.add_argument(
        "--json",
        action="store_true",
        help="print the summary as one JSON line on stdout, and nothing else there",
    )
    p.add_argument(
        "--progress",
        action="store_true",
        help="draw the progress bar even when stderr is not a terminal (a line every 5 s)",
    )
    _add_format_flag(p, "the coverage figure: OUT/coverage.FORMAT")


def _add_format_flag(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--format", choices=FIGURE_FORMATS, default="png", help=f"{what} (default png)")


def _add_join_timeout_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--join-timeout",
        type=float,
        default=default_of(MonitorOptions, "join_timeout_s"),
        metavar="SECONDS",
        help="a robot not joined this long after the start is reported absent and the team "
        "finishes without it (default %(default)g)",
    )


def _add_cell_size_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cell-size",
        type=float,
        default=None,
        metavar="METRES",
        help="ROS YAML maps: the robot's footprint, a whole multiple of the map's resolution "
        "(default: one pixel). A cell is free only if every pixel in it is free (a robot "
        "there covers them all), occupied if any is occupied, else unknown",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="sweepteam", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"sweepteam {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("maps", help="list the built-in and shipped real maps")
    p.add_argument(
        "--render",
        type=Path,
        default=None,
        help="also draw each built-in map (or only --map) as DIR/<name>.png",
    )
    p.add_argument("--map", default=None, help="with --render: draw this map (a name or a file)")
    _add_cell_size_flag(p)
    _add_format_flag(p, "with --render: the pictures' format, DIR/<name>.FORMAT")
    p.add_argument("--json", action="store_true", help="print JSON (one line) instead of a table")

    p = sub.add_parser("sim", help="run a whole team in one process (deterministic, no bus)")
    _add_scenario_flags(p)
    _add_exchange_flags(p)
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="share the robots among N processes (this one and N-1 workers): the same run, "
        f"faster for large teams (default: 2 from {SIM_SHARED_TEAM} robots on 2 or more cores, "
        "else 1)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=None,
        metavar="S",
        help="stop after this many seconds, with a partial result (verdict timeout)",
    )
    _add_output_flags(p)

    p = sub.add_parser("run", help="a whole team as separate processes over Zenoh on this machine")
    _add_scenario_flags(p)
    _add_exchange_flags(p)
    p.add_argument("--mode", choices=MODES, default=default_of(RobotOptions, "mode"))
    p.add_argument(
        "--step-period",
        type=float,
        default=default_of(RobotOptions, "step_period_s"),
        help="free mode: seconds per step",
    )
    p.add_argument(
        "--listen", default=None, help="router endpoint (default tcp/127.0.0.1:<free port>)"
    )
    p.add_argument("--namespace", default=None, help="key prefix (default: a unique one)")
    p.add_argument("--zenoh-config", default=None, help="Zenoh json5 config for every process")
    p.add_argument(
        "--zenoh-mode",
        choices=("client", "peer"),
        default=None,
        help="how world, monitor and robots join the router (default client: all traffic via it)",
    )
    p.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds")
    p.add_argument(
        "--security",
        choices=("none", "mtls"),
        default="none",
        help="mtls: a throw-away PKI in OUT/pki, TLS and the router's access control",
    )
    p.add_argument(
        "--restart",
        choices=RESTART_POLICIES,
        default="on-failure",
        help="on-failure (default): start a crashed world or monitor again, up to 3 times, "
        "0.5 s backoff doubling; never: leave it down (docs/faults.md, Supervision)",
    )
    _add_join_timeout_flag(p)
    _add_output_flags(p)
    p.add_argument(
        "--view",
        nargs="?",
        const="127.0.0.1:0",
        default=None,
        metavar="HOST:PORT",
        help="serve a live page of the team (default 127.0.0.1, a free port) and print its URL",
    )
    _add_pki_parser(sub)
    _add_lab_parser(sub)

    for name, what in NODE_COMMANDS.items():
        sub.add_parser(name, help=what, add_help=False)

    p = sub.add_parser("check", help="check a run directory's invariants offline (events.jsonl)")
    p.add_argument("run_dir", type=Path, help="a directory written by sim, run or faults")
    p.add_argument(
        "--window-ticks",
        type=int,
        default=None,
        help="longest a goal may be held by two live robots (default 3 ticks)",
    )
    p.add_argument("--json", action="store_true", help="print the report as one JSON line")
    export_mcap.add_export_parser(sub)

    p = sub.add_parser("faults", help="fault-injection experiments on real processes (report.md)")
    p.add_argument(
        "--scenario",
        action="append",
        default=None,
        metavar="NAME",
        help="a scenario, 'all', or a comma-separated list (repeatable; default all)",
    )
    p.add_argument("--map", default="fig6", help="built-in map name or a map file (default fig6)")
    p.add_argument("--robots", type=int, default=4, help="team size (default 4)")
    p.add_argument("--placement", choices=PLACEMENTS, default="corners", help="where robots start")
    p.add_argument(
        "--seeds", type=int, default=1, help="runs per scenario: seeds 0..K-1 (default 1)"
    )
    p.add_argument("--out", type=Path, default=Path("out/faults"), help="output directory")
    p.add_argument("--timeout", type=float, default=120.0, help="longest one run may take (s)")
    p.add_argument("--mode", choices=MODES, default=default_of(RobotOptions, "mode"))
    p.add_argument(
        "--security",
        choices=("none", "mtls", "both"),
        default="none",
        help="the team's security; both: every scenario once with each (docs/security.md)",
    )
    p.add_argument("--list", action="store_true", help="list the scenarios and their criteria")
    p.add_argument("--quiet", action="store_true", help="no progress lines")

    p = sub.add_parser("bench", help="measure the planner, the simulator's scale and the bus")
    p.add_argument(
        "what",
        nargs="?",
        choices=("planner", "sim", "bus", "exchange", "all"),
        default="all",
        help="which section (default all)",
    )
    p.add_argument("--quick", action="store_true", help="small sizes only (well under a minute)")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="write DIR/bench.json (a path ending in .json is written as is)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="simulation cases run at a time")
    p.add_argument(
        "--teams",
        default=None,
        metavar="N,N",
        help="bus: only the teams of these sizes (of 4,16,32,64)",
    )
    p.add_argument(
        "--exchange",
        default=None,
        metavar="all,near",
        help="bus: only the cases of these exchanges (default both)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument(
        "--scale",
        action="store_true",
        help="sim: 128^2..1024^2 and the 1024^2 built-ins, 4 and 64 robots (64 also with the "
        "near exchange), all to completion (hours: measure it in pieces with --cases and --cache)",
    )
    p.add_argument(
        "--cases",
        default="",
        metavar="LIST",
        help="with --scale: only these cases, e.g. 1024x4,office1024x64,1024x64near",
    )
    p.add_argument(
        "--cache",
        type=Path,
        default=None,
        metavar="DIR",
        help="with --scale: keep each case's result in DIR and reuse those found there",
    )
    _add_experiment_parser(sub)

    p = sub.add_parser("kernels", help="compile the planner's kernels ahead of time (lean robots)")
    p.add_argument("--build", action="store_true", help="compile them now if they are missing")
    return parser


def _add_lab_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "lab", help="a team over emulated hosts: network namespaces, a router each (root)"
    )
    _add_scenario_flags(p)
    p.add_argument("--hosts", type=int, default=3, help="emulated hosts (default 3)")
    p.add_argument("--mode", choices=MODES, default=default_of(RobotOptions, "mode"))
    p.add_argument(
        "--step-period",
        type=float,
        default=default_of(RobotOptions, "step_period_s"),
        help="free mode: seconds per step",
    )
    p.add_argument(
        "--place",
        default=None,
        metavar="ROLE=HOST,...",
        help="e.g. world=host2,monitor=host3,robot4=host1 (default: world and monitor on "
        "host1, robot k on host (k mod N)+1)",
    )
    p.add_argument(
        "--partition",
        action="append",
        default=[],
        metavar="HOST@T:D",
        help="cut HOST's link T s after the first tick, for D s (repeatable)",
    )
    p.add_argument(
        "--slow",
        action="append",
        default=[],
        metavar="HOST[:MS]",
        help="HOST's router-to-router links through the TCP fault proxy, MS ms each way "
        "(default 50; repeatable)",
    )
    p.add_argument("--security", choices=("none", "mtls"), default="none")
    p.add_argument("--restart", choices=RESTART_POLICIES, default="on-failure")
    _add_join_timeout_flag(p)
    p.add_argument("--timeout", type=float, default=600.0, help="give up after this many seconds")
    p.add_argument("--quiet", action="store_true", help="no progress and no summary line")


def _add_pki_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pki", help="the team's certificates for --security mtls")
    pki = p.add_subparsers(dest="pki_command", required=True, parser_class=_Parser)
    q = pki.add_parser("init", help="a team CA and one key + certificate per process")
    q.add_argument("--robots", type=int, required=True, help="robots 1..N get a certificate")
    q.add_argument("--out", type=Path, default=Path("pki"), help="directory (default pki/)")
    q.add_argument(
        "--router-host",
        action="append",
        default=[],
        metavar="HOST",
        help="a name or IP clients reach the router by, besides localhost (repeatable)",
    )
    q.add_argument("--days", type=int, default=365, help="validity (default 365 days)")
    q.add_argument("--force", action="store_true", help="replace a PKI already in --out")


def _add_experiment_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment", help="reproduce the paper's section 4; compare strategies")
    exp = p.add_subparsers(dest="experiment", required=True, parser_class=_Parser)
    q = exp.add_parser("paper", help="Figs. 5, 6, 7 of the paper on fig5/fig6, and paper.md")
    q.add_argument(
        "--out",
        type=Path,
        default=Path("out") / "paper",
        help="output directory (default out/paper)",
    )
    q.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the runs; Fig. 7 uses seeds SEED..SEED+9 (default 0)",
    )
    q.add_argument("--runs", type=int, default=10, help="random placements in Fig. 7 (10)")
    q.add_argument("--workers", type=int, default=2, help="simulations run at a time")
    q.add_argument("--quiet", action="store_true", help="no progress and no summary line")
    q.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    q = exp.add_parser("sweep", help="every (map, team size, seed, strategy): runs.csv, plots")
    q.add_argument(
        "--maps",
        default="office,warehouse,cave",
        help="comma-separated map names (default office,warehouse,cave)",
    )
    q.add_argument(
        "--robots", default="1,2,4,8", help="comma-separated team sizes (default 1,2,4,8)"
    )
    q.add_argument(
        "--seeds",
        type=int,
        default=10,
        help="seeds 0..N-1: 0 = corner placement, s >= 1 = random with seed s",
    )
    q.add_argument(
        "--strategies",
        default=None,
        help=f"comma-separated (default: every strategy: {','.join(STRATEGIES)})",
    )
    q.add_argument(
        "--corner-rule",
        choices=CORNER_RULES,
        default=default_of(RobotOptions, "corner_rule"),
        help="relaxed = mu(s) >= 1 (default), strict = mu(s) > 1",
    )
    q.add_argument(
        "--out",
        type=Path,
        default=Path("out") / "sweep",
        help="output directory (default out/sweep)",
    )
    q.add_argument("--workers", type=int, default=2, help="simulations run at a time")
    q.add_argument("--quiet", action="store_true", help="no progress and no summary line")
    q.add_argument("--json", action="store_true", help="print the summary as one JSON line")


NODE_COMMANDS = {
    "router": "a Zenoh router (Python, no zenohd needed)",
    "world": "the world process (ground truth, sensors, moves, lockstep clock)",
    "monitor": "the monitor process (global model, metrics, verdict, result files)",
    "robot": "one robot process",
    "view": "watch a team live in the browser, or replay a run (docs/view.md)",
}
