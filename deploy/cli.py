"""`sweepteam`: the command line; what each command does (its flags are in `cli_parser.py`).

Exit codes (the README's commands): 0 coverage complete, 1 not complete, 2 bad input with a
one-line error naming the problem and no traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from deploy import export_mcap
from deploy.cli_output import (
    EXIT_INTERRUPTED,
    INTERRUPTED,
    TIMEOUT,
    SimStop,
    note_cut_short,
    print_summary,
)
from deploy.cli_parser import NODE_COMMANDS, SIM_SHARED_TEAM, UsageError, build_parser
from deploy.errors import ConfigError, LaunchError
from deploy.scenario import ScenarioError, build_scenario
from deploy.supervisor import MONITOR_LOST

__all__ = ["NODE_COMMANDS", "UsageError", "build_parser", "main"]

EXIT_COMPLETE, EXIT_INCOMPLETE, EXIT_BAD_INPUT = 0, 1, 2


def _cmd_pki(args: argparse.Namespace) -> int:
    from deploy.pki import PkiError, issue_pki

    if args.robots < 1:
        raise UsageError(
            f"sweepteam pki init: error: --robots must be at least 1, got {args.robots}"
        )
    try:
        issued = issue_pki(
            args.out,
            range(1, args.robots + 1),
            router_hosts=args.router_host,
            days=args.days,
            force=args.force,
        )
    except PkiError as err:
        print(f"sweepteam pki init: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    robots = f"robot-1..robot-{args.robots}" if args.robots > 1 else "robot-1"
    print(
        f"pki: a team CA and {len(issued.names) - 1} certificates (router, world, monitor, "
        f"{robots}, observer) in {issued.out}; keep {issued.out / 'ca.key'} off the team's machines"
    )
    return EXIT_COMPLETE


def _run_node_command(name: str, argv: list[str]) -> int:
    if name == "router":
        from bus.router import main as node_main
    elif name == "world":
        from sim_world.world_node import main as node_main
    elif name == "monitor":
        from sim_world.monitor_node import main as node_main
    elif name == "view":
        from deploy.view.command import main as node_main
    else:
        from agents.robot_node import main as node_main
    try:
        return int(node_main(argv) or 0)
    except SystemExit as exc:  # argparse inside the node
        return int(exc.code or 0)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in NODE_COMMANDS:  # each process has its own flags and parser
        return _run_node_command(argv[0], argv[1:])
    # SIGTERM stops a command as Ctrl-C does: the teams it started are stopped on the way out
    # (`sweepteam run` has its own handler; the others would otherwise die and leave theirs).
    # A shell script's background job starts with SIGINT ignored, and then neither would reach
    # us (asyncio.run only cancels on SIGINT where Python's own handler is in place).
    try:
        previous = signal.signal(signal.SIGTERM, _interrupt)
        ignored_int = signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        if ignored_int:
            signal.signal(signal.SIGINT, signal.default_int_handler)
    except ValueError:  # main() called from a thread other than the main one: leave it be
        previous, ignored_int = None, False
    try:
        args = build_parser().parse_args(argv)
        _check_out(args)
        return _COMMANDS[args.command](args)
    except UsageError as err:
        print(err, file=sys.stderr)
        return EXIT_BAD_INPUT
    except (ScenarioError, ConfigError) as err:
        print(f"sweepteam: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except LaunchError as err:  # a process of the team did not come up
        print(f"sweepteam: {err}", file=sys.stderr)
        return EXIT_INCOMPLETE
    except KeyboardInterrupt:
        print("sweepteam: interrupted", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if ignored_int:
            signal.signal(signal.SIGINT, signal.SIG_IGN)


def _interrupt(_signum: int, _frame: object) -> None:
    signal.raise_signal(signal.SIGINT)  # asyncio.run cancels its task on SIGINT, then raises


def _check_out(args: argparse.Namespace) -> None:
    """A bad --out (a file in the way, no permission) is a usage error before any work starts."""
    from bus.process import NodeError, check_out_dir

    if getattr(args, "record", None) is not None:
        export_mcap.check_target(args.record, "--record")
    out = getattr(args, "out", None)
    if out is None or getattr(args, "list", False):
        return
    target = out.parent if args.command == "bench" and out.suffix == ".json" else out
    try:
        check_out_dir(target)
    except NodeError as err:
        raise UsageError(f"sweepteam {args.command}: error: {err}") from None


def _cmd_maps(args: argparse.Namespace) -> int:
    from deploy.maps_command import run_maps

    return run_maps(args)


def _cmd_sim(args: argparse.Namespace) -> int:
    from sim_world.maps import reachable_mask
    from sim_world.progress import Progress
    from sim_world.render import coverage_title
    from sim_world.simulator import SimOptions, simulate, write_outputs

    scenario = _scenario(args)
    if args.max_ticks is not None and args.max_ticks < 1:
        raise UsageError(
            f"sweepteam sim: error: --max-ticks must be at least 1, got {args.max_ticks}"
        )
    if args.timeout is not None and not args.timeout > 0:
        raise UsageError(f"sweepteam sim: error: --timeout must be positive, got {args.timeout}")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"sweepteam sim: error: --workers must be at least 1, got {args.workers}")
    workers = args.workers or sim_workers(scenario.robots, len(os.sched_getaffinity(0)))
    out = args.out if args.out is not None else Path("out") / scenario.grid_map.name
    options = SimOptions(
        seed=args.seed,
        corner_rule=args.corner_rule,
        strategy=args.strategy,
        max_ticks=args.max_ticks,
        placement=scenario.placement,
        exchange=args.exchange,
        zone_cells=_zone_cells(args),
        workers=workers,
    )
    reachable = reachable_mask(scenario.grid_map.free, list(scenario.starts))
    label = f"{scenario.grid_map.name} x{scenario.robots}"
    bar = Progress(int(reachable.sum()), label=label, unit="cells", enabled=_progress(args))

    def on_tick(tick: int, monitor) -> None:
        if bar.enabled and tick % 16 == 0:
            # in sim every covered cell is a reachable one (robots enter nothing else)
            bar.update(monitor.covered_count, tick=tick)

    with bar, SimStop(args.timeout) as stop:
        outcome = simulate(
            scenario.grid_map,
            list(scenario.starts),
            options,
            on_tick=on_tick,
            interrupt=stop.verdict,
            wall_clock=time.perf_counter,
        )
        result = outcome.result
        bar.finish(result["covered_cells"], result["reachable_cells"])
    write_outputs(
        outcome,
        out,
        free=scenario.grid_map.free,
        unknown=scenario.grid_map.unknown,
        title=coverage_title(result),
        figure_format=args.format,
    )
    print_summary(result, out, as_json=args.json, quiet=args.quiet)
    if result["verdict"] in (INTERRUPTED, TIMEOUT):
        note_cut_short("sim", result, out)
    code = EXIT_COMPLETE if outcome.complete else EXIT_INCOMPLETE
    return export_mcap.record_run(
        out, args.record, EXIT_INTERRUPTED if result["verdict"] == INTERRUPTED else code
    )


def _progress(args: argparse.Namespace) -> bool | None:
    """The bar: forced on with --progress, off with --quiet or --json, else on a terminal."""
    if args.progress and args.quiet:
        raise UsageError(f"sweepteam {args.command}: error: --progress and --quiet contradict")
    if args.progress:
        return True
    return False if args.quiet or args.json else None


def _scenario(args: argparse.Namespace):
    return build_scenario(
        args.map,
        robots=args.robots,
        placement=args.placement,
        starts=args.starts,
        seed=args.seed,
        cell_size_m=args.cell_size,
        starts_from=args.starts_from,
    )


def _int_list(text: str | None, flag: str) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"sweepteam bench: error: {flag}: not a list of ints: {text!r}") from None


def _exchanges(text: str | None) -> list[str] | None:
    from bus.zones import EXCHANGES

    if text is None:
        return None
    names = [x.strip() for x in text.split(",") if x.strip()]
    if not names or any(n not in EXCHANGES for n in names):
        raise UsageError(f"sweepteam bench: error: --exchange: {text!r} (all, near)")
    return names


def _cmd_bench(args: argparse.Namespace) -> int:
    from deploy.bench import format_bench_table, run_bench, write_bench_json

    if args.workers < 1:
        raise UsageError(
            f"sweepteam bench: error: --workers must be at least 1, got {args.workers}"
        )
    if (args.cases or args.cache) and not args.scale:
        raise UsageError("sweepteam bench: error: --cases and --cache go with --scale")
    if args.scale and (args.what != "sim" or args.quick):
        raise UsageError("sweepteam bench: error: --scale is for `bench sim`, without --quick")
    if args.what in ("bus", "all"):
        _lean_robots()
    work_dir = None if args.out is None or args.out.suffix == ".json" else args.out
    only = tuple(c.strip() for c in args.cases.split(",") if c.strip())
    if only:
        from deploy.bench_sim import scale_case_names

        unknown = [c for c in only if c not in scale_case_names()]
        if unknown:
            raise UsageError(
                f"sweepteam bench: error: unknown case {unknown[0]!r} "
                f"(one of {', '.join(scale_case_names())})"
            )
    doc = run_bench(
        args.what,
        quick=args.quick,
        seed=args.seed,
        workers=args.workers,
        progress=False if args.quiet else None,
        work_dir=work_dir,
        scale=args.scale,
        scale_cases=only,
        cache=args.cache,
        teams=_int_list(args.teams, "--teams"),
        exchanges=_exchanges(args.exchange),
    )
    print(format_bench_table(doc))
    if args.out is not None:
        write_bench_json(doc, args.out)
    return EXIT_COMPLETE


def _cmd_experiment(args: argparse.Namespace) -> int:
    from deploy.experiment_paper import run_paper
    from deploy.experiment_sweep import SweepConfig, known_strategies, parse_list, run_sweep
    from deploy.experiments import ExperimentError

    if args.workers < 1:
        raise UsageError(
            f"sweepteam experiment: error: --workers must be at least 1, got {args.workers}"
        )
    progress = False if args.quiet or args.json else None
    try:
        if args.experiment == "paper":
            report = run_paper(
                args.out, seed=args.seed, runs=args.runs, workers=args.workers, progress=progress
            )
            runs = [report.fig5, *report.fig7, report.strict]
            incomplete = sum(1 for r in runs if r["coverage"] < 1.0)
            if args.json:
                doc = {"experiment": "paper", "runs": len(runs), "incomplete": incomplete}
                doc |= {"wall_time_s": report.wall_time_s, "report": str(args.out / "paper.md")}
                print(json.dumps(doc, separators=(",", ":")))
            elif not args.quiet:
                print(
                    f"paper: {len(runs)} runs in {report.wall_time_s:.1f} s -> "
                    f"{args.out / 'paper.md'}"
                )
            return EXIT_INCOMPLETE if incomplete else EXIT_COMPLETE
        strategies = (
            known_strategies()
            if args.strategies is None
            else parse_list(args.strategies, "--strategies")
        )
        config = SweepConfig(
            maps=parse_list(args.maps, "--maps"),
            robots=parse_list(args.robots, "--robots", int),
            seeds=args.seeds,
            strategies=strategies,
            corner_rule=args.corner_rule,
            workers=args.workers,
        )
        rows = run_sweep(config, args.out, progress=progress)
    except ExperimentError as err:
        print(f"sweepteam experiment {args.experiment}: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    incomplete = sum(1 for r in rows if r["coverage"] < 1.0)
    if args.json:
        doc = {"experiment": "sweep", "runs": len(rows), "incomplete": incomplete}
        doc |= {"summary": str(args.out / "summary.md"), "runs_csv": str(args.out / "runs.csv")}
        print(json.dumps(doc, separators=(",", ":")))
    elif not args.quiet:
        print(f"sweep: {len(rows)} runs ({incomplete} incomplete) -> {args.out / 'summary.md'}")
    return EXIT_INCOMPLETE if incomplete else EXIT_COMPLETE


def _lean_robots() -> None:
    """Robot processes load the ahead-of-time kernels instead of numba: build them once."""
    from deploy.kernels_build import ensure_built

    ensure_built(say=lambda line: print(line, file=sys.stderr))


def sim_workers(robots: int, cores: int) -> int:
    """`sweepteam sim`'s processes without `--workers`: 2 for a large team on 2 or more
    cores, else 1 (the run is the same either way)."""
    return 2 if robots >= SIM_SHARED_TEAM and cores >= 2 else 1


def _zone_cells(args: argparse.Namespace) -> int:
    from bus.zones import check_zone_cells

    try:
        return check_zone_cells(args.zone_cells)
    except ValueError as err:
        raise UsageError(f"sweepteam {args.command}: error: --zone-cells: {err}") from None


def _cmd_run(args: argparse.Namespace) -> int:
    import asyncio

    from deploy.launcher import Team
    from deploy.supervisor import RestartPolicy
    from deploy.team_config import TeamConfig

    scenario = _scenario(args)
    if args.step_period <= 0 or args.timeout <= 0 or not args.join_timeout > 0:
        raise UsageError(
            "sweepteam run: error: --step-period, --timeout and --join-timeout must be positive"
        )
    _lean_robots()
    out = args.out if args.out is not None else Path("out") / f"run-{scenario.grid_map.name}"
    config = TeamConfig(
        scenario=scenario,
        out_dir=out,
        mode=args.mode,
        step_period_s=args.step_period,
        listen=args.listen,
        timeout_s=args.timeout,
        corner_rule=args.corner_rule,
        strategy=args.strategy,
        zenoh_config=args.zenoh_config,
        zenoh_mode=args.zenoh_mode,
        security=args.security,
        restart=RestartPolicy(args.restart),
        join_timeout_s=args.join_timeout,
        figure_format=args.format,
        exchange=args.exchange,
        zone_cells=_zone_cells(args),
    )
    if args.namespace:
        config.namespace = args.namespace
    view = _view_address(args.view)
    run = _run_team(
        Team(config), quiet=args.quiet, as_json=args.json, progress=_progress(args), view=view
    )
    return export_mcap.record_run(out, args.record, asyncio.run(run))


def _cmd_lab(args: argparse.Namespace) -> int:
    import asyncio

    from deploy.lab import LabTeam, parse_partition, parse_placement, parse_slow
    from deploy.lab_net import MAX_HOSTS, lab_network
    from deploy.supervisor import RestartPolicy
    from deploy.team_config import TeamConfig

    scenario = _scenario(args)
    if not 1 <= args.hosts <= MAX_HOSTS:
        raise UsageError(
            f"sweepteam lab: error: --hosts must be 1 to {MAX_HOSTS}, not {args.hosts}"
        )
    if args.step_period <= 0 or args.timeout <= 0 or not args.join_timeout > 0:
        raise UsageError(
            "sweepteam lab: error: --step-period, --timeout and --join-timeout must be positive"
        )
    placement = parse_placement(args.place, args.hosts, scenario.robots)
    partitions = [parse_partition(text, args.hosts) for text in args.partition]
    slow = dict(parse_slow(text, args.hosts) for text in args.slow)
    out = args.out if args.out is not None else Path("out") / f"lab-{scenario.grid_map.name}"
    config = TeamConfig(
        scenario=scenario,
        out_dir=out,
        mode=args.mode,
        step_period_s=args.step_period,
        timeout_s=args.timeout,
        corner_rule=args.corner_rule,
        strategy=args.strategy,
        security=args.security,
        restart=RestartPolicy(args.restart),
        join_timeout_s=args.join_timeout,
    )
    with lab_network(args.hosts) as net:
        team = LabTeam(config, net, placement, partitions=partitions, slow=slow)
        code = asyncio.run(_run_team(team, quiet=args.quiet, command="lab"))
    return export_mcap.record_run(out, args.record, code)


def _view_address(text: str | None) -> tuple[str, int] | None:
    """--view HOST:PORT as (host, port); None without --view."""
    if text is None:
        return None
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or int(port) > 65535:
        raise UsageError(f"sweepteam run: error: --view {text!r}: expected HOST:PORT")
    return host.strip("[]"), int(port)


async def _run_team(
    team,
    *,
    quiet: bool,
    as_json: bool = False,
    progress: bool | None = None,
    view: tuple[str, int] | None = None,
    command: str = "run",
) -> int:
    import asyncio
    import signal

    from sim_world.maps import reachable_mask
    from sim_world.progress import Progress

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        loop.add_signal_handler(sig, stop.set)
    scenario = team.config.scenario
    reachable = int(reachable_mask(scenario.grid_map.free, list(scenario.starts)).sum())
    label = f"{scenario.grid_map.name} x{scenario.robots} ({team.config.mode})"
    started = time.time()
    page = outcome = None
    try:
        await team.start()
        if view is not None:
            from deploy.view.command import open_team_view

            page = await open_team_view(team, host=view[0], port=view[1])
            print(
                f"view: {page.url} (live: {team.config.namespace})",
                file=sys.stderr if as_json else sys.stdout,
                flush=True,
            )
        with Progress(reachable, label=label, unit="cells", enabled=progress) as bar:
            deadline = loop.time() + team.config.timeout_s + 15.0
            while not team.over and not stop.is_set() and loop.time() < deadline:
                bar.update(int(team.coverage * reachable))
                await asyncio.sleep(0.1)
            if team.over and not stop.is_set():
                outcome = await team.wait_done(timeout_s=1.0)
                if outcome.result:
                    bar.finish(outcome.result["covered_cells"], outcome.result["reachable_cells"])
        if stop.is_set():
            print(f"sweepteam {command}: interrupted; stopping the team", file=sys.stderr)
        elif outcome is None:
            print(
                f"sweepteam {command}: the monitor gave no verdict in time; stopping the team",
                file=sys.stderr,
            )
    finally:
        if page is not None:  # after a signal, no verdict is coming
            await page.close(verdict_wait_s=0.0 if stop.is_set() else 1.5)
        await team.close()  # a monitor stopped by it writes the partial result first
    result = outcome.result if outcome is not None else _result_since(team.out_dir, started)
    if not result:
        print(
            f"sweepteam {command}: no result; see the logs in {team.out_dir / 'logs'}",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED if stop.is_set() else EXIT_INCOMPLETE
    if result.get("verdict") == MONITOR_LOST:
        print(f"sweepteam {command}: {MONITOR_LOST}: {result.get('note')}", file=sys.stderr)
        if as_json:
            print_summary(result, team.out_dir, as_json=True, quiet=quiet)
    else:
        print_summary(result, team.out_dir, as_json=as_json, quiet=quiet)
    if result.get("verdict") in (INTERRUPTED, TIMEOUT):
        note_cut_short(command, result, team.out_dir)
    if stop.is_set():
        return EXIT_INTERRUPTED
    if outcome is None:
        return EXIT_INCOMPLETE
    return EXIT_COMPLETE if outcome.exit_code == 0 and outcome.complete else EXIT_INCOMPLETE


def _result_since(out: Path, started: float) -> dict:
    """OUT/result.json if this run's monitor wrote it (not a run's before it), else {}."""
    path = out / "result.json"
    try:
        if path.stat().st_mtime < started:
            return {}
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _cmd_check(args: argparse.Namespace) -> int:
    from deploy.checker import DEFAULT_WINDOW_TICKS, CheckerError, check_run, format_report

    window = DEFAULT_WINDOW_TICKS if args.window_ticks is None else args.window_ticks
    if window < 0:
        raise UsageError(f"sweepteam check: error: --window-ticks must be >= 0, got {window}")
    try:
        report = check_run(args.run_dir, window_ticks=window)
    except CheckerError as err:
        print(f"sweepteam check: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(
        json.dumps(report.as_dict(), separators=(",", ":")) if args.json else format_report(report)
    )
    return EXIT_COMPLETE if report.ok else EXIT_INCOMPLETE


def _cmd_faults(args: argparse.Namespace) -> int:
    from deploy.faults import FaultsError, format_scenarios, run_faults_command

    if args.list:
        print(format_scenarios())
        return EXIT_COMPLETE
    _lean_robots()
    try:
        return run_faults_command(
            scenarios=args.scenario or ["all"],
            map_name=args.map,
            robots=args.robots,
            placement=args.placement,
            seeds=args.seeds,
            out=args.out,
            timeout_s=args.timeout,
            mode=args.mode,
            security=args.security,
            quiet=args.quiet,
        )
    except FaultsError as err:
        print(f"sweepteam faults: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _cmd_kernels(args: argparse.Namespace) -> int:
    from agents.core import kernels
    from deploy.kernels_build import ensure_built

    if args.build and ensure_built(say=lambda line: print(line, file=sys.stderr)) is None:
        return 1
    path = kernels.compiled_path()
    if path is None:
        print(f"not compiled ahead of time (robots use numba at run time): {kernels.kernel_dir()}")
    else:
        print(f"compiled ahead of time: {path}")
    return 0


_COMMANDS = {
    "maps": _cmd_maps,
    "sim": _cmd_sim,
    "run": _cmd_run,
    "lab": _cmd_lab,
    "bench": _cmd_bench,
    "check": _cmd_check,
    "faults": _cmd_faults,
    "experiment": _cmd_experiment,
    "pki": _cmd_pki,
    "export": export_mcap.cmd_export,
    "kernels": _cmd_kernels,
}

if __name__ == "__main__":
    sys.exit(main())
